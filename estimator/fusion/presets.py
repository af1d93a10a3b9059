"""The built-in sensors' registration: which streams a session is read for, the settings the
sensors bring to the arm modes (:class:`SensorSettings`, :data:`SENSOR_PARAMETERS`), and the arm
modes' settings as sensor compositions (what the flags users know, ``imu_model``, ``shoulder``,
``magnetometer``, ``heading_bias``, ..., build)."""

from __future__ import annotations

from dataclasses import dataclass

from estimator.errors import ModeParameterError
from estimator.fusion.accelerometer import AccelerometerSensor
from estimator.fusion.base import AbstractSensor
from estimator.fusion.gyroscope import GyroBias, GyroscopeSensor
from estimator.fusion.magnetometer import MagnetometerSensor
from estimator.fusion.orientation import HeadingBias, OrientationSensor
from estimator.fusion.shoulder import (
    FreeShoulderSettings,
    ShoulderMotion,
    ShoulderTargetSensor,
    accelerometer_at_joint,
    free_shoulder_sensors,
    wrist_camera,
)
from estimator.fusion.wrist import WristBandSensor

# the built-in sensors and the state parts they bring: what estimator.fusion re-exports (arm_sensors,
# SensorSettings and the rest are this module's own)
__all__ = [
    "OrientationSensor",
    "HeadingBias",
    "WristBandSensor",
    "AccelerometerSensor",
    "ShoulderMotion",
    "ShoulderTargetSensor",
    "GyroscopeSensor",
    "GyroBias",
    "MagnetometerSensor",
]
BUILT_IN = tuple(__all__)

# the built-in sensors whose streams every session is read for (estimator.fusion.inputs.prepare, where the
# session has their columns); a mode's own sensors add theirs (FusionMode.sensors_to_read)
STANDARD_READERS = (AccelerometerSensor(), ShoulderTargetSensor(), GyroscopeSensor(), MagnetometerSensor())


@dataclass(frozen=True)
class SensorSettings(FreeShoulderSettings):
    """The settings that built-in sensors bring to an arm filter mode (``ArmFilterMode`` is one of
    these): each sensor file's settings class is a base here, its parameters in
    :data:`SENSOR_PARAMETERS`."""


SENSOR_PARAMETERS = {**FreeShoulderSettings.PARAMETERS}


def arm_sensors(mode, inputs) -> tuple[AbstractSensor, ...]:
    """The sensors an arm filter mode fuses on a session, in their event order: the device's
    orientation (with its heading drift; none with ``imu_model="raw"``), the wristband, then with a
    free shoulder (``shoulder="free"``) the accelerometer at the joint and the shoulder target
    where the session has them, with ``imu_model`` ``both``/``raw`` the accelerometer (the tilt),
    the gyroscope (with its bias) and, where imu.csv has it and ``magnetometer`` is on, the
    magnetometer; then the mode's ``extra_sensors``."""
    raw = mode.imu_model in ("both", "raw")
    has = inputs.streams
    motion, shoulder_target = free_shoulder_sensors(mode, has)
    if raw and "accelerometer" not in has:
        raise ModeParameterError(
            f"imu_model={mode.imu_model} needs imu.csv's columns gyr_x,gyr_y,gyr_z (rad/s) and"
            " acc_x,acc_y,acc_z (m/s²)"
        )
    out: list[AbstractSensor] = []
    if mode.imu_model != "raw":
        out.append(
            OrientationSensor(mode.imu, HeadingBias(mode.heading_prior_deg) if mode.heading_bias else None)
        )
    out.append(WristBandSensor(wrist_camera(mode)))
    if "accelerometer" in has and (motion is not None or raw):
        model, bias = accelerometer_at_joint(mode, mode.accelerometer, motion)
        out.append(AccelerometerSensor(model, motion, bias))
    out.extend(shoulder_target)
    if raw:
        out.append(GyroscopeSensor(mode.gyroscope, GyroBias(mode.q_gyro_bias)))
        if "magnetometer" in has and mode.magnetometer:
            out.append(MagnetometerSensor(mode.magnetometer_model))
    return (*out, *mode.extra_sensors)
