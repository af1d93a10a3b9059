"""The raw gyroscope (imu.csv's ``gyr_*``), with its bias in the state."""

from __future__ import annotations

import numpy as np

from estimator.core.kalman import Stream
from estimator.fusion.base import AbstractSensor, AbstractStatePart
from estimator.fusion.imu_columns import RAW_COLUMNS_TEXT, inertial_rows, inertial_stream
from models.dynamics import RandomWalk
from models.inertial import GYRO_BIAS, Gyroscope
from models.state import VectorBlock

__all__ = ["GyroscopeSensor", "GyroBias"]


class GyroBias(AbstractStatePart):
    """The gyroscope's bias (rad/s, sensor frame): a random walk of ``q`` ((rad/s)²/s), prior
    ``prior_std`` (rad/s) on each axis."""

    name = "gyro_bias"
    q: float = 1e-8
    prior_std: float = 0.01

    def blocks(self):
        return (VectorBlock(GYRO_BIAS, 3),)

    def process(self, inputs):
        return RandomWalk(GYRO_BIAS, q=self.q)

    def prior_sigma(self, inputs):
        return {GYRO_BIAS: self.prior_std}


class GyroscopeSensor(AbstractSensor):
    """The rate of turn (rad/s, sensor frame) at the accelerometer's rows, through ``model``
    (``models.inertial.Gyroscope``: the state's angular velocity plus the bias)."""

    name = "gyroscope"
    model: Gyroscope = Gyroscope()
    bias: GyroBias = GyroBias()

    def columns(self):
        return RAW_COLUMNS_TEXT

    def read(self, session, context):
        rows = inertial_rows(session, context.mounting)
        if rows is None:
            return None
        t, rate, _, _ = rows
        return inertial_stream(t, rate, context)

    def stream(self, inputs):
        s = self.recorded(inputs)
        return Stream(s.t, s.z, np.zeros(3, np.asarray(s.z).dtype))

    def measurement(self, inputs, gate_probability):
        return self.model  # its own gate (none by default)

    def state_parts(self):
        return (self.bias,)
