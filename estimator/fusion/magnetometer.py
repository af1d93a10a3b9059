"""The magnetometer (imu.csv's ``mag_*``): the field's heading about S's vertical."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from estimator.core.kalman import Stream, is_traced
from estimator.fusion.base import AbstractSensor, with_gate
from estimator.fusion.imu_columns import inertial_rows, inertial_stream
from models.inertial import MagnetometerHeading

__all__ = ["MagnetometerSensor", "field_reference", "REFERENCE_SAMPLES"]


REFERENCE_SAMPLES = 100  # the session's first samples, whose field is the undisturbed one's


def field_reference(mag, acc, valid, xp=np):
    """The undisturbed field's norm (its unit) and dip (rad, down from the horizontal) from the
    first :data:`REFERENCE_SAMPLES` samples: the mean norm of the valid ones, and the angle between
    their mean field and the plane normal to their mean specific force (m/s², up at rest)."""
    k = min(REFERENCE_SAMPLES, mag.shape[0])
    m, a, w = mag[:k], acc[:k], xp.asarray(valid[:k], mag.dtype)
    count = xp.maximum(w.sum(), 1.0)
    norm = (xp.linalg.norm(m, axis=1) * w).sum() / count
    mean_m, mean_a = (m * w[:, None]).sum(0) / count, (a * w[:, None]).sum(0) / count
    cos = xp.dot(mean_m, mean_a) / xp.maximum(xp.linalg.norm(mean_m) * xp.linalg.norm(mean_a), 1e-12)
    return norm, xp.arcsin(xp.clip(-cos, -1.0, 1.0))


class MagnetometerSensor(AbstractSensor):
    """The field (any unit, sensor frame; empty cells: no sample) at the accelerometer's rows,
    through ``model`` (``MagnetometerHeading``), read in the device's reference frame (z up,
    magnetic north along +y; S through ``imu.reference_to_shoulder``).

    A disturbed sample (a magnet, steel nearby) is refused: where the model has no reference of
    its own (``field_norm`` 0) and a ``norm_tolerance`` above 0, the undisturbed field is the
    session's first samples' (:func:`field_reference`), and a sample whose norm is off it by more
    than ``norm_tolerance`` (a fraction) or whose dip, under the state's orientation, is off by more
    than ``dip_tolerance`` (rad) is not used, as ``armtrack orient`` does."""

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
        acc = inputs.streams.get("accelerometer")
        if float(self.model.field_norm) <= 0 and float(self.model.norm_tolerance) > 0 and acc is not None:
            s = self.recorded(inputs)
            xp = jnp if is_traced(inputs) else np
            norm, dip = field_reference(xp.asarray(s.z), xp.asarray(acc.z), xp.asarray(s.valid), xp)
            if xp is np:
                norm, dip = float(norm), float(dip)
            model = eqx.tree_at(lambda a: (a.field_norm, a.dip), model, (norm, dip))
        return with_gate(model, gate_probability)
