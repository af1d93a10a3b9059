"""The accelerometer moved to the shoulder joint (imu.csv's ``acc_*``, with ``gyr_*`` for the lever
arm): the upper arm's tilt, and a free shoulder's acceleration."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from estimator.core.kalman import Stream, is_traced
from estimator.fusion.base import AbstractSensor, AbstractStatePart, with_gate
from estimator.fusion.imu_columns import RAW_COLUMNS_TEXT, inertial_rows, inertial_stream
from models.inertial import Accelerometer, lever_arm_force
from models.noise import Isotropic
from models.state import SHOULDER_ACCELERATION

__all__ = ["AccelerometerSensor", "shoulder_specific_force"]


def shoulder_specific_force(t, gyr, acc, lever_arm, smooth: int = 5) -> np.ndarray:
    """Accelerometer samples (m/s², sensor frame) moved to the shoulder joint: less the centripetal
    and tangential terms of a sensor ``lever_arm`` (m, sensor frame) from it
    (:func:`models.inertial.lever_arm_force`), with the gyroscope's rate (rad/s) for ω and its
    central difference, averaged over ``smooth`` samples, for α."""
    t, gyr = np.asarray(t, float), np.asarray(gyr, float)
    alpha = np.gradient(gyr, t, axis=0) if len(t) > 2 else np.zeros_like(gyr)
    if smooth > 1 and len(t) > smooth:
        kernel = np.ones(smooth) / smooth
        alpha = np.stack([np.convolve(alpha[:, i], kernel, mode="same") for i in range(3)], -1)
    r = np.asarray(lever_arm, float)
    return np.asarray(acc, float) - np.asarray(lever_arm_force(gyr, alpha, r[None, :]), float)


class AccelerometerSensor(AbstractSensor):
    """Specific force at the shoulder joint (m/s², sensor frame): imu.csv's accelerometer less the
    lever arm's centripetal and tangential terms (the sensor's lever arm is session.json's
    ``imu.lever_arm_m``, m in the sensor frame, by default half the upper arm along its x axis).
    Through ``model`` (``models.inertial.Accelerometer``: gravity along S's vertical, plus the
    shoulder's acceleration where the state has it). With ``motion`` the shoulder joint moves (the
    free shoulder's state part), and with ``bias`` as well their slow error at the joint (the
    model's ``bias_block``); without, the samples give the tilt only."""

    name = "accelerometer"
    model: Accelerometer = Accelerometer(
        noise=Isotropic(0.1), acceleration_gain=0.0, acceleration_block=SHOULDER_ACCELERATION
    )
    motion: AbstractStatePart | None = None  # the free shoulder's (estimator.fusion.shoulder)
    bias: AbstractStatePart | None = None  # with motion: the samples' slow error at the joint

    def columns(self):
        return RAW_COLUMNS_TEXT

    def read(self, session, context):
        rows = inertial_rows(session, context.mounting)
        if rows is None:
            return None
        t, rate, acc, _ = rows
        default = [0.5 * float(session.geometry.upper_arm_length), 0.0, 0.0]
        lever = np.asarray(session.meta["imu"].get("lever_arm_m", default), float)
        force = shoulder_specific_force(t, rate, acc, context.mounting @ lever)
        return inertial_stream(t, force, context)

    def stream(self, inputs):
        s = self.recorded(inputs)
        return Stream(s.t, s.z, np.asarray([0.0, 0.0, 9.81], np.asarray(s.z).dtype))

    def measurement(self, inputs, gate_probability):
        up = inputs.reference[:, 2]  # S's vertical (gravity is -9.81 up)
        up = up if is_traced(inputs) else tuple(float(u) for u in np.asarray(up))
        return with_gate(eqx.tree_at(lambda a: a.up, self.model, up), gate_probability)

    def state_parts(self):
        if self.motion is None:
            return ()
        return (self.motion,) if self.bias is None else (self.motion, self.bias)
