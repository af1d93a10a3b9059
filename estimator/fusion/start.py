"""Where the arm filters start: the prior at the first IMU sample.

The orientation is the device's first sample (with an ``orientation`` sensor) or, without one,
the accelerometer's tilt and a heading from the magnetometer or the camera (:func:`raw_start`); the
flexion is the paper's geometric method's at its first resolved frame; the sensors' state parts
give their own priors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PyTree

from estimator.core.kalman import System, is_traced
from estimator.core.stored import stored_jit
from estimator.errors import ModeParameterError
from estimator.fusion.base import AbstractSensor, MissingStreamError
from estimator.fusion.geometric import ARC_TOLERANCE, EPSILON, geometric_fusion
from estimator.fusion.magnetometer import MagnetometerSensor
from estimator.fusion.orientation import OrientationSensor
from estimator.fusion.system import state_parts
from models.arm import flexion_from_wrist
from models.camera import project
from models.dynamics import ConstantRateArm
from models.inertial import heading_correction
from models.state import ANGULAR_VELOCITY, FLEXION, FLEXION_RATE, FOREARM_DEVIATION, ORIENTATION, StateSpace
from sensors.rotations import rotvec_to_matrix

if TYPE_CHECKING:
    from estimator.fusion.inputs import FusionInputs

__all__ = ["InitialState", "RawStart", "initial_state", "raw_start", "initial_flexion"]


def initial_flexion(inputs: FusionInputs):
    """Flexion at the first frame the paper's geometric method resolves (mid-range if none)."""
    g = geometric_fusion(inputs, EPSILON, ARC_TOLERANCE)
    geom = inputs.geometry
    wrist, R = np.asarray(g.wrist), np.asarray(g.R)  # the frame is picked on the host
    has = ~np.isnan(wrist).any(axis=1)
    if not has.any():
        return jnp.asarray(0.5 * (geom.flexion_min + geom.flexion_max), R.dtype)
    k = int(np.argmax(has))
    return _clipped_flexion(jax.device_put(R[k]), jax.device_put(wrist[k]), geom)


@stored_jit(semantics="jit")
def _clipped_flexion(R, wrist, geom):
    a, _ = flexion_from_wrist(R, wrist, geom)
    return jnp.clip(a, geom.flexion_min, geom.flexion_max)


def _rotation_between(a, b) -> np.ndarray:
    """The smallest rotation taking the unit vector ``a`` to ``b``."""
    axis = np.cross(a, b)
    angle = math.atan2(float(np.linalg.norm(axis)), float(np.dot(a, b)))
    n = np.linalg.norm(axis)
    return rotvec_to_matrix(axis / n * angle) if n > 1e-12 else np.eye(3)


def _about(axis, angle) -> np.ndarray:
    return rotvec_to_matrix(np.asarray(axis, float) * angle)


class RawStart(eqx.Module):
    """Where ``imu_model="raw"`` starts (no device orientation): the upper arm's orientation from
    the accelerometer's tilt and a heading, the flexion, and how well the heading is known (rad)."""

    orientation: np.ndarray
    flexion: float | None
    heading_std: float
    source: str  # "magnetometer", "camera" or "none"


def raw_start(
    inputs: FusionInputs,
    magnetometer: MagnetometerSensor | None = None,
    search_s: float = 5.0,
    max_frames: int = 24,
) -> RawStart:
    """The start of the raw-IMU filter, on the host. Tilt: the mean of the first 5 accelerometer
    samples (at rest the specific force points up). Heading about S's vertical: the
    ``magnetometer``'s (where one is given and imu.csv has its columns), else from the camera: over up to
    ``max_frames`` frames in the first ``search_s`` seconds, with the orientation carried from the
    start by the gyroscope, the heading (5° grid) under which every frame's pixel has a band
    position (2° grid of flexion) projecting nearest it (a frame no heading explains within 30 px
    counts 30 px); else 0 with a heading unknown (π). The flexion: the first frame's best at that
    heading (the heading held where the magnetometer gave it), else mid-range."""
    acc = inputs.streams.get("accelerometer")
    gyr = inputs.streams.get("gyroscope")
    if acc is None or gyr is None:
        raise MissingStreamError(
            "without the device's orientation the filter starts from imu.csv's columns"
            " gyr_x,gyr_y,gyr_z (rad/s) and acc_x,acc_y,acc_z (m/s²)"
        )
    t_acc = np.asarray(acc.t, float)
    f = np.asarray(acc.z, float)
    up = np.asarray(inputs.reference, float)[:, 2]
    t0 = float(np.asarray(inputs.imu_t)[0])

    def tilt(i):
        g = f[i : i + 5].mean(axis=0)
        return _rotation_between(g / np.linalg.norm(g), up)

    R0 = tilt(int(min(np.searchsorted(t_acc, t0), len(t_acc) - 1)))
    psi, source, std = np.radians(np.arange(0.0, 360.0, 5.0)), "camera", math.radians(15.0)
    mag = inputs.streams.get("magnetometer") if magnetometer is not None else None
    if mag is not None:
        m = np.asarray(mag.z, float)
        ok = np.flatnonzero(np.isfinite(m).all(axis=1))
        if ok.size:
            ref = np.asarray(inputs.reference, float).T
            declination = magnetometer.model.declination
            psi = np.asarray([float(heading_correction(ref @ R0, m[ok[:5]].mean(axis=0), declination))])
            source, std = "magnetometer", math.radians(5.0)
    cam_t, valid = np.asarray(inputs.cam_t, float), np.asarray(inputs.cam_valid)
    frames = np.flatnonzero(valid & (cam_t <= t0 + search_s))
    if not frames.size:
        if source == "magnetometer":
            return RawStart(_about(up, psi[0]) @ R0, None, std, source)
        return RawStart(R0, None, math.pi, "none")
    frames = frames[np.linspace(0, frames.size - 1, min(frames.size, max_frames)).round().astype(int)]
    # the orientation at each frame up to the heading: the gyroscope's from R0 (a rotation about
    # S's vertical before it is one after it, so the heading can be tried afterwards)
    i0 = int(min(np.searchsorted(t_acc, t0), len(t_acc) - 1))
    at = np.clip(np.searchsorted(t_acc, cam_t[frames]), i0, len(t_acc) - 1)
    w = np.asarray(gyr.z, float)
    R_frames, R = [], R0
    for i in range(i0, int(at.max()) + 1):
        while len(R_frames) < len(at) and at[len(R_frames)] == i:
            R_frames.append(R)
        if i + 1 < len(t_acc):
            R = R @ rotvec_to_matrix(w[i] * (t_acc[i + 1] - t_acc[i]))
    geom = inputs.geometry
    ul, fl = float(geom.upper_arm_length), float(geom.forearm_length)
    band = fl - float(inputs.band_offset)
    alpha = np.arange(float(geom.flexion_min), float(geom.flexion_max) + 1e-9, math.radians(2.0))
    arm_M = np.stack([ul + band * np.cos(alpha), np.zeros_like(alpha), band * np.sin(alpha)], -1)  # (a, 3)
    turns = np.stack([_about(up, p) for p in psi])  # (h, 3, 3)
    points = np.einsum("hij,kjl,al->khai", turns, np.stack(R_frames), arm_M)  # (k, h, a, 3) in S
    if geom.shoulder_rhythm is not None:  # the joint moves with the humerus
        u = np.einsum("hij,kj->khi", turns, np.stack(R_frames)[:, :, 0])  # (k, h, 3)
        moved = geom.shoulder_rhythm.displacement(u, xp=np)  # on the host: no program per shape
        points = points + moved[:, :, None, :]
    cam = inputs.camera
    depth = np.einsum("j,khaj->kha", np.asarray(cam.R, float)[2], points) + float(np.asarray(cam.t)[2])
    uv = np.asarray(project(cam, jnp.asarray(points.reshape(-1, 3), inputs.cam_uv.dtype)), float)
    seen = np.asarray(inputs.cam_uv, float)[frames, None, None]
    err = np.linalg.norm(uv.reshape(*points.shape[:3], 2) - seen, axis=-1)
    err = np.where(np.isfinite(err) & (depth > 0), err, np.inf)
    best = err.min(axis=2)  # (k, h): each frame's best flexion per heading
    score = (np.minimum(best, 30.0) ** 2).sum(axis=0)  # a frame no heading explains counts 30 px
    h = int(np.argmin(score))
    return RawStart(_about(up, psi[h]) @ R0, float(alpha[int(np.argmin(err[0, h]))]), std, source)


# prior standard deviations of the blocks at the first IMU sample (rad, rad/s)
_PRIOR_SIGMA = {
    ORIENTATION: math.radians(3.0),
    FLEXION: math.radians(15.0),
    ANGULAR_VELOCITY: 0.5,
    FLEXION_RATE: 1.0,
}


@stored_jit
def _prior(space: StateSpace, R0, flexion, sig: dict):
    """The prior's mean and diagonal covariance: one compiled program instead of a dozen small ones."""
    return space.make(R0.dtype, orientation=R0, flexion=flexion), space.diagonal(sig, R0.dtype)


class InitialState(eqx.Module):
    """The filters' prior: mean, covariance (tangent layout) and time (s)."""

    mean: PyTree
    covariance: Float[Array, "n n"]
    time: Float[Array, ""]


def initial_state(
    inputs: FusionInputs,
    system: System,
    sensors: Sequence[AbstractSensor],
    arm_process: ConstantRateArm,
    initial_flexion_deg: float | None = None,
    flexion=None,
) -> InitialState:
    """Mean, covariance and time at the first IMU sample; documented prior widths (rad, rad/s). The
    flexion is ``flexion`` (rad) if given, else ``initial_flexion_deg`` if set, else the geometric
    method's at its first resolved frame. The sensors' state parts give their own priors (blocks
    they leave start at zero with a unit standard deviation). Without an ``orientation`` sensor the
    orientation is the accelerometer's tilt and a heading searched on the host (:func:`raw_start`)."""
    space: StateSpace = system.space
    traced = is_traced(inputs)
    # the first sample taken on the host: no program per session length
    R0 = inputs.imu_R[0] if traced else jax.device_put(np.asarray(inputs.imu_R)[0])
    raw = None
    if not any(isinstance(s, OrientationSensor) for s in sensors):
        if traced:
            raise ModeParameterError(
                "without the device's orientation (imu_model=raw) the start is picked on the host:"
                " run it session by session"
            )
        raw = raw_start(inputs, next((s for s in sensors if isinstance(s, MagnetometerSensor)), None))
        R0 = jax.device_put(np.asarray(raw.orientation, R0.dtype))
        if flexion is None and initial_flexion_deg is None:
            geom = inputs.geometry
            mid = 0.5 * (float(geom.flexion_min) + float(geom.flexion_max))
            flexion = jnp.asarray(mid if raw.flexion is None else raw.flexion, R0.dtype)
    if flexion is None and initial_flexion_deg is not None:
        flexion = jnp.asarray(math.radians(initial_flexion_deg), R0.dtype)
    flexion = initial_flexion(inputs) if flexion is None else flexion
    parts = state_parts(sensors)
    sig = {name: _PRIOR_SIGMA.get(name, 1.0) for name in space.names}
    for part in parts:
        sig.update(part.prior_sigma(inputs))
    if FOREARM_DEVIATION in space:
        sig[FOREARM_DEVIATION] = arm_process.deviation_std  # its stationary spread (rad)
    x0, P0 = _prior(space, R0, flexion, sig)
    if raw is not None:  # the heading's own spread, about S's vertical (in the body tangent: R0ᵀ up)
        i = space.index(ORIENTATION)
        u = np.asarray(R0).T @ np.asarray(inputs.reference, float)[:, 2]
        extra = raw.heading_std**2 - sig[ORIENTATION] ** 2
        P0 = P0.at[i, i].add(jnp.asarray(extra * np.outer(u, u), R0.dtype))
    for part in parts:
        P0 = part.prior_covariance(inputs, space, P0)
    t0 = inputs.imu_t[0] if traced else jax.device_put(np.asarray(inputs.imu_t)[0])
    return InitialState(x0, P0, t0)
