"""The magnetometer (imu.csv's ``mag_*``): the field's heading about S's vertical."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from estimator.core.kalman import Stream
from estimator.fusion.base import AbstractSensor, with_gate
from estimator.fusion.imu_columns import inertial_rows, inertial_stream
from models.inertial import MagnetometerHeading

__all__ = ["MagnetometerSensor"]


class MagnetometerSensor(AbstractSensor):
    """The field (any unit, sensor frame; empty cells: no sample) at the accelerometer's rows,
    through ``model`` (``MagnetometerHeading``), read in the device's reference frame (z up,
    magnetic north along +y; S through ``imu.reference_to_shoulder``)."""

    name = "magnetometer"
    model: MagnetometerHeading = MagnetometerHeading()

    def columns(self):
        return "imu.csv's columns mag_x,mag_y,mag_z with gyr_* (rad/s) and acc_* (m/s²)"

    def read(self, session, context):
        rows = inertial_rows(session, context.mounting)
        if rows is None or rows[3] is None:
            return None
        t, _, _, mag = rows
        m = np.asarray(mag, context.dtype)
        return inertial_stream(t, m, context, np.isfinite(m).all(axis=1))

    def stream(self, inputs):
        s = self.recorded(inputs)
        m = np.asarray(s.z)
        filler = np.asarray([0.0, 1.0, 0.0], m.dtype)
        ok = np.asarray(s.valid)
        return Stream(s.t, np.where(ok[:, None], m, filler), filler, ok)

    def measurement(self, inputs, gate_probability):
        ref = inputs.reference.T  # S to the device's reference frame
        model = eqx.tree_at(lambda a: a.reference, self.model, ref, is_leaf=lambda v: v is None)
        return with_gate(model, gate_probability)
