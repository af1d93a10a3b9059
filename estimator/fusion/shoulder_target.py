"""A second colour target on the shoulder (camera.csv's ``shoulder_u,shoulder_v``), seen by the
same camera: it places the moving shoulder joint across the camera's ray."""

from __future__ import annotations

import equinox as eqx
import numpy as np

from estimator.core.kalman import Stream
from estimator.fusion.base import AbstractSensor, SensorStream, with_gate
from estimator.fusion.shoulder import ShoulderMotion
from models.measurements import ShoulderPixel

__all__ = ["ShoulderTargetSensor"]


class ShoulderTargetSensor(AbstractSensor):
    """The shoulder target's pixel (px) at the camera's frame times, through ``model``
    (``ShoulderPixel``: the state's shoulder joint projected); empty cells are frames where it was
    not seen. The shoulder joint moves by ``motion``."""

    name = "shoulder_target"
    model: ShoulderPixel = ShoulderPixel()
    motion: ShoulderMotion = ShoulderMotion()

    def columns(self):
        return "camera.csv's columns shoulder_u,shoulder_v (px)"

    def read(self, session, context):
        cam = session.require_camera()
        if "shoulder_u" not in cam:
            return None
        uv = np.asarray(cam.stack("shoulder_u", "shoulder_v"), context.dtype)
        return SensorStream.from_host(
            context.camera_times(session), uv, ~np.isnan(uv).any(axis=1), context.dtype
        )

    def stream(self, inputs):
        s = self.recorded(inputs)
        K = np.asarray(inputs.camera.K)
        return Stream(s.t, np.nan_to_num(np.asarray(s.z)), K[:2, 2], s.valid)

    def measurement(self, inputs, gate_probability):
        model = eqx.tree_at(lambda m: m.camera, self.model, inputs.camera, is_leaf=lambda v: v is None)
        return with_gate(model, gate_probability)

    def state_parts(self):
        return (self.motion,)
