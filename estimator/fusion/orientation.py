"""The IMU's own orientation (imu.csv's Euler angles, mapped to S), with its heading drift."""

from __future__ import annotations

import math

import numpy as np

from estimator.core.kalman import Stream
from estimator.fusion.base import AbstractSensor, AbstractStatePart
from models.measurements import ImuOrientation
from models.state import HEADING_BIAS, VectorBlock

__all__ = ["OrientationSensor", "HeadingBias"]


class HeadingBias(AbstractStatePart):
    """The device's heading drift about S's vertical (rad), which the camera makes observable. Its
    random walk is the arm process's ``q_heading`` (``models.dynamics.ConstantRateArm`` covers a
    ``heading_bias`` block when the state has one)."""

    name = "heading_bias"
    prior_deg: float = 5.0

    def blocks(self):
        return (VectorBlock(HEADING_BIAS),)

    def prior_sigma(self, inputs):
        return {HEADING_BIAS: math.radians(self.prior_deg)}


class OrientationSensor(AbstractSensor):
    """The device's orientation, ``inputs.imu_R`` at ``inputs.imu_t`` (read with the session's core
    streams), through ``model`` (``ImuOrientation``: rotation residual, rad); with
    ``heading_bias`` the state gains the device's heading drift."""

    name = "orientation"
    model: ImuOrientation = ImuOrientation()
    heading_bias: HeadingBias | None = HeadingBias()

    def columns(self):
        return "imu.csv's roll,pitch,yaw (deg)"

    def stream(self, inputs):
        return Stream(inputs.imu_t, inputs.imu_R, np.eye(3))

    def measurement(self, inputs, gate_probability):
        return self.model  # its own gate (none by default): the orientation is not gated

    def state_parts(self):
        return () if self.heading_bias is None else (self.heading_bias,)
