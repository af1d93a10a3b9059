"""The built-in sensors' registration: which streams a session is read for, and the arm modes'
settings as sensor compositions (what the flags users know, ``imu_model``, ``shoulder``,
``magnetometer``, ``heading_bias``, ..., build)."""

from __future__ import annotations

from estimator.errors import ModeParameterError
from estimator.fusion.accelerometer import AccelerometerSensor
from estimator.fusion.base import AbstractSensor
from estimator.fusion.gyroscope import GyroBias, GyroscopeSensor
from estimator.fusion.magnetometer import MagnetometerSensor
from estimator.fusion.orientation import HeadingBias, OrientationSensor
from estimator.fusion.shoulder import ShoulderMotion, ShoulderTargetSensor
from estimator.fusion.wrist import WristBandSensor

__all__ = ["arm_sensors", "STANDARD_READERS"]

# the built-in sensors whose streams every session is read for (estimator.fusion.inputs.prepare, where the
# session has their columns); a mode's own sensors add theirs (FusionMode.sensors_to_read)
STANDARD_READERS = (AccelerometerSensor(), ShoulderTargetSensor(), GyroscopeSensor(), MagnetometerSensor())


def arm_sensors(mode, inputs) -> tuple[AbstractSensor, ...]:
    """The sensors an arm filter mode fuses on a session, in their event order: the device's
    orientation (with its heading drift; none with ``imu_model="raw"``), the wristband, then with a
    free shoulder (``shoulder="free"``) the accelerometer at the joint and the shoulder target
    where the session has them, with ``imu_model`` ``both``/``raw`` the accelerometer (the tilt),
    the gyroscope (with its bias) and, where imu.csv has it and ``magnetometer`` is on, the
    magnetometer; then the mode's ``extra_sensors``."""
    free, raw = mode.shoulder == "free", mode.imu_model in ("both", "raw")
    has = inputs.streams
    if free and "accelerometer" not in has and "shoulder_target" not in has:
        raise ModeParameterError(
            "shoulder=free needs the accelerometer (imu.csv columns acc_x,acc_y,acc_z in m/s² and"
            " gyr_x,gyr_y,gyr_z in rad/s) or a shoulder target (camera.csv columns shoulder_u,shoulder_v)"
        )
    if raw and "accelerometer" not in has:
        raise ModeParameterError(
            f"imu_model={mode.imu_model} needs imu.csv's columns gyr_x,gyr_y,gyr_z (rad/s) and"
            " acc_x,acc_y,acc_z (m/s²)"
        )
    motion = ShoulderMotion(mode.shoulder_process, mode.shoulder_depth_std_m) if free else None
    out: list[AbstractSensor] = []
    if mode.imu_model != "raw":
        out.append(
            OrientationSensor(mode.imu, HeadingBias(mode.heading_prior_deg) if mode.heading_bias else None)
        )
    out.append(WristBandSensor(mode.camera))
    if "accelerometer" in has and (free or raw):
        out.append(AccelerometerSensor(mode.accelerometer, motion))
    if "shoulder_target" in has and free:
        out.append(ShoulderTargetSensor(mode.shoulder_target, motion))
    if raw:
        out.append(GyroscopeSensor(mode.gyroscope, GyroBias(mode.q_gyro_bias)))
        if "magnetometer" in has and mode.magnetometer:
            out.append(MagnetometerSensor(mode.magnetometer_model))
    return (*out, *mode.extra_sensors)
