"""Where the band can be in the image: the arm's reach from the IMU, to bound the tracker.

The wrist lies on the sphere of forearm length around the elbow (the paper's geometry), and the IMU
gives the elbow: ``R_SM [UL, 0, 0]`` with the session's set-up applied. The band can therefore
only be inside the image of that sphere, grown by ``margin_m`` for what the elbow's position does
not know (the shoulder's motion, the lengths by tape measure, the IMU's orientation error, the
band's width). :class:`ArmReach` gives that region per frame time as a convex polygon in pixels;
``sensors.camshift`` cuts the tracker's search to it (``armtrack track`` does so wherever the
session has ``imu.csv``), so that an object of the band's colour out of the arm's reach is never
taken for the band.

Frames: the IMU and the sphere in S (m), the polygon in raw (distorted) pixels of the session's
camera; times on the session's clock (s), the camera's clock offset of a calibrated set-up taken
out as :func:`estimator.fusion.inputs.prepare` does.
"""

from __future__ import annotations

import cv2
import numpy as np

from estimator.fusion.inputs import imu_rotations, setup_parts
from models.arm import elbow_position

__all__ = ["ArmReach", "ReachRegion", "DEFAULT_MARGIN_M"]

DEFAULT_MARGIN_M = 0.08  # the shoulder's 1-3 cm, lengths by tape +-1.5 cm, a few degrees of IMU error


def _sphere_directions(n: int) -> np.ndarray:
    """``n`` unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


class ReachRegion:
    """The image of the sphere of ``forearm_length + margin_m`` (m) around an elbow: ``polygon(elbow)``
    is a convex polygon ``(k, 2)`` (px) for an elbow in S (m), or None where the sphere reaches
    the camera's plane (no bound). ``points`` sample the sphere."""

    def __init__(self, camera, forearm_length: float, margin_m: float = DEFAULT_MARGIN_M, points: int = 96):
        if not margin_m >= 0.0:
            raise ValueError(f"reach margin: expected metres >= 0, got {margin_m!r}")
        self.margin_m = float(margin_m)
        self.radius_m = float(forearm_length) + self.margin_m
        self._K, self._dist = np.asarray(camera.K, float), np.asarray(camera.dist, float)
        self._R, self._tc = np.asarray(camera.R, float), np.asarray(camera.t, float)
        self._dirs = _sphere_directions(points)
        # Beyond the image's corners radial distortion folds back: normalized points are held to
        # just outside the corners' radius (the region inside the image is unchanged).
        # (OpenCV's undistortion of the same model: no JAX program to compile, so that a live run
        # can make its region after the sensors have started)
        w, h = float(camera.width), float(camera.height)
        corners = np.array([[[0.0, 0.0]], [[w, 0.0]], [[0.0, h]], [[w, h]]])
        normalized = cv2.undistortPoints(corners, self._K, self._dist).reshape(-1, 2)
        self._r_max = 1.05 * float(np.max(np.linalg.norm(normalized, axis=1)))

    def polygon(self, elbow) -> np.ndarray | None:
        X = (
            np.asarray(elbow, float) + self.radius_m * self._dirs
        ) @ self._R.T + self._tc  # camera coordinates
        if np.any(X[:, 2] <= 0.05):  # the sphere reaches the camera's plane: no bound
            return None
        r = np.linalg.norm(X[:, :2] / X[:, 2:3], axis=1, keepdims=True)
        X[:, :2] *= np.minimum(1.0, self._r_max / np.maximum(r, 1e-12))
        # OpenCV's projection of the same camera model as models.camera.project (no JAX dispatch
        # per frame: a tenth of a millisecond)
        uv, _ = cv2.projectPoints(X.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), self._K, self._dist)
        return cv2.convexHull(uv.reshape(-1, 2).astype(np.float32)).reshape(-1, 2)


class ArmReach:
    """The image region the band can occupy at a time in a session: ``reach(t)`` is a convex
    polygon ``(k, 2)`` (px), or None where it cannot be bounded (outside the IMU's time span, or
    the sphere reaching behind the camera). ``margin_m`` (m) grows the sphere of forearm length
    around the IMU's elbow (:class:`ReachRegion`)."""

    def __init__(self, session, margin_m: float = DEFAULT_MARGIN_M, points: int = 96):
        geometry, mount, time_offset, _band = setup_parts(session)
        self.region = ReachRegion(session.camera_model, geometry.forearm_length, margin_m, points)
        self.margin_m = self.region.margin_m
        R = imu_rotations(session, np.float64) @ mount.T  # the mounting taken out, as prepare does
        self._t = np.asarray(session.imu["t"], float)
        self._elbow = np.asarray(elbow_position(R, geometry), float)
        self._time_offset = time_offset

    def elbow(self, t: float) -> np.ndarray | None:
        """The IMU's elbow (m, S) at frame time ``t`` (s), or None outside the IMU's time span."""
        t = float(t) - self._time_offset
        if not np.isfinite(t) or t < self._t[0] or t > self._t[-1]:
            return None
        return np.array([np.interp(t, self._t, self._elbow[:, i]) for i in range(3)])

    def __call__(self, t: float) -> np.ndarray | None:
        elbow = self.elbow(t)
        return None if elbow is None else self.region.polygon(elbow)
