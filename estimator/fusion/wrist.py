"""The wristband's pixel (camera.csv's ``u,v``), through a pixel or ray-sphere camera model."""

from __future__ import annotations

import numpy as np

from estimator.core.kalman import Stream
from estimator.fusion.base import AbstractSensor, chi2_quantile
from models.measurements import AbstractCameraMeasurement, WristPixel

__all__ = ["WristBandSensor"]


class WristBandSensor(AbstractSensor):
    """The tracked band, ``inputs.cam_uv`` at ``inputs.cam_t`` (read with the session's core
    streams; lost frames are masked), through ``model``: ``WristPixel`` (the band projected, px)
    or ``RaySphereWrist`` (the paper's ray-sphere point, m), bound to the session's camera,
    subject and band offset."""

    name = "wrist"
    model: AbstractCameraMeasurement = WristPixel()

    def columns(self):
        return "camera.csv's u,v (px)"

    def stream(self, inputs):
        K = np.asarray(inputs.camera.K)
        # filler: the principal point keeps masked camera maths finite
        return Stream(inputs.cam_t, np.nan_to_num(np.asarray(inputs.cam_uv)), K[:2, 2], inputs.cam_valid)

    def measurement(self, inputs, gate_probability):
        gate = chi2_quantile(gate_probability, self.model.dim)
        return self.model.bind(inputs.camera, inputs.geometry, gate, inputs.band_offset, inputs.hand_cover)
