"""The ``ekf`` and ``ukf`` fusion modes: the 4-DOF arm filter on the session's event stream.

State: upper-arm orientation on SO(3), flexion, their rates, and (by default) the IMU heading bias,
which the camera makes observable so that vision corrects the inertial drift. Measurements: the
IMU orientation (``models.measurements.ImuOrientation``) and the camera through a swappable model,
``pixel`` (tight: the projected wrist) or ``ray_sphere`` (loose: the paper's geometry as a 3-D wrist
pseudo-measurement). Flexion limits: estimate projection after every update (the state space's
``BoxLimits`` constraint).
Camera updates are gated at the ``gate_probability`` quantile of the chi-square distribution.
Options: ``shoulder="free"`` adds the shoulder joint's motion to the state (the accelerometer moved
to the joint and a shoulder target drive it); ``imu_model="both"`` adds the raw gyroscope (with a
bias block) and the accelerometer (the tilt) to the device's orientation, ``imu_model="raw"`` uses them
instead of it (no device orientation at all); with either, imu.csv's magnetometer columns add the
field's heading (``magnetometer``).
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass, replace
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PyTree

from models.arm import elbow_of, flexion_from_wrist, wrist_of
from models.dynamics import ConstantRateArm, JointProcess, RandomWalk
from models.inertial import GYRO_BIAS, Accelerometer, Gyroscope, MagnetometerHeading, MeanRevertingTranslation
from models.measurements import (
    AbstractCameraMeasurement,
    ImuOrientation,
    RaySphereWrist,
    ShoulderPixel,
    WristPixel,
)
from models.noise import AbstractGaussian, Isotropic, Robust
from models.state import (
    ANGULAR_VELOCITY,
    FLEXION,
    FLEXION_RATE,
    FOREARM_DEVIATION,
    HEADING_BIAS,
    ORIENTATION,
    SHOULDER_ACCELERATION,
    SHOULDER_POSITION,
    SHOULDER_VELOCITY,
    StateSpace,
    VectorBlock,
    arm_space,
)
from sensors.rotations import rotvec_to_matrix

from .branches import BranchRun, BranchSettings, run_branch_filter, smoothing_history
from .geometric import GeometricMode, cut_rows, geometric_fusion
from .inputs import FusionInputs, is_traced
from .kalman import (
    EKF,
    UKF,
    Events,
    FilterResult,
    MerweScaledSigmaPoints,
    Stream,
    System,
    bucket_length,
    merge_streams,
    pad_events,
    run_filter,
)
from .modes import FusionMode, ModeParameterError, Parameter, choose, register_mode
from .results import FusionResult
from .smoother import SmootherResult, rts_smoother, sample_smoothed

__all__ = [
    "ArmFilterMode",
    "EKFMode",
    "UKFMode",
    "RTSMode",
    "FilterRun",
    "SmootherRun",
    "ARM_PARAMETERS",
    "CAMERA_MODELS",
    "arm_system",
    "session_events",
    "initial_state",
    "InitialState",
    "filter_session",
    "smooth_session",
    "posterior_samples",
    "camera_frame_result",
    "IMU",
    "CAMERA",
    "SHOULDERS",
    "IMU_MODELS",
    "branch_diagnostics",
]

IMU, CAMERA = 0, 1  # the event kinds of the orientation and the wrist; the others follow (_extra_sensors)
SHOULDERS = ("fixed", "free")
IMU_MODELS = ("euler", "both", "raw")
CAMERA_MODELS = {"pixel": WristPixel, "ray_sphere": RaySphereWrist}


def session_events(inputs: FusionInputs, mode: ArmFilterMode | None = None) -> tuple[Events, np.ndarray]:
    """Merge the IMU and camera streams (and the raw inertial and shoulder-target streams a
    ``mode`` uses: a free shoulder, ``imu_model="both"``) into one time-ordered event sequence (IMU
    first at equal times). Returns the events and the event index of every camera frame."""
    dtype = inputs.imu_R.dtype
    K = np.asarray(inputs.camera.K)
    imu = Stream(inputs.imu_t, inputs.imu_R, np.eye(3))
    if mode is not None and mode.imu_model == "raw":  # no device orientation: an empty stream of its kind
        imu = Stream(np.asarray(inputs.imu_t)[:0], np.asarray(inputs.imu_R)[:0], np.eye(3))
    # filler: the principal point keeps masked camera maths finite
    cam = Stream(inputs.cam_t, np.nan_to_num(np.asarray(inputs.cam_uv)), K[:2, 2], inputs.cam_valid)
    extra = [stream for stream, _ in _extra_sensors(inputs, mode)] if mode is not None else []
    events, indices = merge_streams([imu, cam, *extra], dtype)
    return events, indices[1]


def _extra_sensors(inputs: FusionInputs, mode: ArmFilterMode) -> list:
    """The ``(stream, measurement model)`` pairs beyond the IMU orientation and the wrist pixel, in
    the order of the system's measurements: the accelerometer moved to the shoulder joint (a free
    shoulder, or ``imu_model`` ``both``/``raw``), the shoulder target (a free shoulder), the
    gyroscope and, where imu.csv has its columns and ``magnetometer`` is on, the magnetometer's
    heading (``imu_model`` ``both``/``raw``)."""
    free, raw = mode.shoulder == "free", mode.imu_model in ("both", "raw")
    if free and inputs.acc_t is None and inputs.shoulder_uv is None:
        raise ModeParameterError(
            "shoulder=free needs the accelerometer (imu.csv columns acc_x,acc_y,acc_z in m/s² and"
            " gyr_x,gyr_y,gyr_z in rad/s) or a shoulder target (camera.csv columns shoulder_u,shoulder_v)"
        )
    if raw and inputs.acc_t is None:
        raise ModeParameterError(
            f"imu_model={mode.imu_model} needs imu.csv's columns gyr_x,gyr_y,gyr_z (rad/s) and"
            " acc_x,acc_y,acc_z (m/s²)"
        )
    out = []
    K = np.asarray(inputs.camera.K)
    if inputs.acc_t is not None and (free or raw):
        f = np.asarray(inputs.acc_f)
        up = inputs.acc_up if is_traced(inputs) else tuple(float(u) for u in np.asarray(inputs.acc_up))
        acc = eqx.tree_at(lambda a: a.up, mode.accelerometer, up)
        acc = eqx.tree_at(lambda a: a.gate, acc, chi2_quantile(mode.gate_probability, 3))
        out.append((Stream(inputs.acc_t, inputs.acc_f, np.asarray([0.0, 0.0, 9.81], f.dtype)), acc))
    if inputs.shoulder_uv is not None and free:
        uv = np.asarray(inputs.shoulder_uv)
        target = eqx.tree_at(
            lambda m: m.camera, mode.shoulder_target, inputs.camera, is_leaf=lambda v: v is None
        )
        target = eqx.tree_at(lambda m: m.gate, target, chi2_quantile(mode.gate_probability, 2))
        out.append((Stream(inputs.cam_t, np.nan_to_num(uv), K[:2, 2], ~np.isnan(uv).any(axis=1)), target))
    if raw:
        w = np.asarray(inputs.acc_w)
        out.append((Stream(inputs.acc_t, inputs.acc_w, np.zeros(3, w.dtype)), mode.gyroscope))
        if inputs.mag is not None and mode.magnetometer:
            m = np.asarray(inputs.mag)
            ok = np.isfinite(m).all(axis=1)
            ref = inputs.mag_reference
            mag = eqx.tree_at(lambda a: a.reference, mode.magnetometer_model, ref, is_leaf=_none)
            mag = eqx.tree_at(lambda a: a.gate, mag, chi2_quantile(mode.gate_probability, 1))
            filler = np.asarray([0.0, 1.0, 0.0], m.dtype)
            out.append((Stream(inputs.acc_t, np.where(ok[:, None], m, filler), filler, ok), mag))
    return out


def _none(v):
    return v is None


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of the chi-square distribution with ``dof`` degrees of freedom. Two, the
    pixel camera's, in closed form (``-2 ln(1 - p)``); others through scipy (whose stats module
    costs a second of start-up, so it is imported only then). ``p = 1`` gives infinity: no gate."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"gate probability must lie in [0, 1], got {p}")
    if p == 1.0:
        return math.inf
    if dof == 2:
        return float(-2.0 * math.log1p(-p))
    from scipy.special import chdtri

    return float(chdtri(dof, 1.0 - p))


def arm_system(inputs: FusionInputs, mode: ArmFilterMode) -> System:
    """The mode's models bound to a session: the arm state (flexion limits from the subject), the
    process model, the IMU model and the camera model with the session's camera and the mode's
    chi-square gate."""
    geom = inputs.geometry
    free = mode.shoulder == "free"
    space = arm_space(
        (geom.flexion_min, geom.flexion_max),
        heading_bias=mode.heading_bias and mode.imu_model != "raw",  # the device's heading drift
        forearm_deviation=mode.forearm_deviation,
        free_shoulder=free,
        extra_blocks=(VectorBlock(GYRO_BIAS, 3),) if mode.imu_model != "euler" else (),
    )
    camera = mode.camera
    gate = chi2_quantile(mode.gate_probability, camera.dim)
    camera = camera.bind(inputs.camera, geom, gate, inputs.band_offset)
    extra = [model for _, model in _extra_sensors(inputs, mode)]
    process = mode.process
    if free:
        process = JointProcess((process, _shoulder_process(mode, inputs)))
    if mode.imu_model != "euler":
        process = JointProcess((process, RandomWalk(GYRO_BIAS, q=mode.q_gyro_bias)))
    return System(space, process, (mode.imu, camera, *extra))


def _shoulder_process(mode: ArmFilterMode, inputs: FusionInputs) -> MeanRevertingTranslation:
    """The mode's shoulder motion with its spread along the camera's optical axis held to
    ``shoulder_depth_std_m``: one camera sees the shoulder's depth only through the arm's apparent
    size, which a heading error changes as well (see the README's free-shoulder section)."""
    p = mode.shoulder_process
    n = jnp.asarray(inputs.camera.R)[2]  # the optical axis in S
    k2 = (jnp.asarray(mode.shoulder_depth_std_m) / jnp.asarray(p.position_std)) ** 2
    shape = jnp.eye(3, dtype=n.dtype) - (1.0 - k2) * jnp.outer(n, n)
    return eqx.tree_at(lambda q: q.shape, p, shape.astype(n.dtype), is_leaf=lambda v: v is None)


def _initial_flexion(inputs: FusionInputs):
    """Flexion at the first frame the paper's geometric method resolves (mid-range if none)."""
    g = geometric_fusion(inputs, GeometricMode.epsilon, GeometricMode.arc_tolerance)
    geom = inputs.geometry
    wrist, R = np.asarray(g.wrist), np.asarray(g.R)  # the frame is picked on the host
    has = ~np.isnan(wrist).any(axis=1)
    if not has.any():
        return jnp.asarray(0.5 * (geom.flexion_min + geom.flexion_max), R.dtype)
    k = int(np.argmax(has))
    return _clipped_flexion(jax.device_put(R[k]), jax.device_put(wrist[k]), geom)


@jax.jit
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
    inputs: FusionInputs, mode: ArmFilterMode, search_s: float = 5.0, max_frames: int = 24
) -> RawStart:
    """The start of the raw-IMU filter, on the host. Tilt: the mean of the first 5 accelerometer
    samples (at rest the specific force points up). Heading about S's vertical: the magnetometer's
    (where ``magnetometer`` is on and imu.csv has it), else from the camera: over up to
    ``max_frames`` frames in the first ``search_s`` seconds, with the orientation carried from the
    start by the gyroscope, the heading (5° grid) under which every frame's pixel has a band
    position (2° grid of flexion) projecting nearest it (a frame no heading explains within 30 px
    counts 30 px); else 0 with a heading unknown (π). The flexion: the first frame's best at that
    heading (the heading held where the magnetometer gave it), else mid-range."""
    t_acc = np.asarray(inputs.acc_t, float)
    f = np.asarray(inputs.acc_f, float)
    up = np.asarray(inputs.acc_up, float)
    t0 = float(np.asarray(inputs.imu_t)[0])

    def tilt(i):
        g = f[i : i + 5].mean(axis=0)
        return _rotation_between(g / np.linalg.norm(g), up)

    R0 = tilt(int(min(np.searchsorted(t_acc, t0), len(t_acc) - 1)))
    psi, source, std = np.radians(np.arange(0.0, 360.0, 5.0)), "camera", math.radians(15.0)
    if inputs.mag is not None and mode.magnetometer:
        m = np.asarray(inputs.mag, float)
        ok = np.flatnonzero(np.isfinite(m).all(axis=1))
        if ok.size:
            from models.inertial import heading_correction

            ref = np.asarray(inputs.mag_reference, float)
            declination = mode.magnetometer_model.declination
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
    w = np.asarray(inputs.acc_w, float)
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
    from models.camera import project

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


@eqx.filter_jit
def _prior(space: StateSpace, R0, flexion, sig: dict):
    """The prior's mean and diagonal covariance: one compiled program instead of a dozen small ones."""
    return space.make(R0.dtype, orientation=R0, flexion=flexion), space.diagonal(sig, R0.dtype)


class InitialState(eqx.Module):
    """The filters' prior: mean, covariance (tangent layout) and time (s)."""

    mean: PyTree
    covariance: Float[Array, "n n"]
    time: Float[Array, ""]


def initial_state(inputs: FusionInputs, system: System, mode: ArmFilterMode, flexion=None) -> InitialState:
    """Mean, covariance and time at the first IMU sample; documented prior widths (rad, rad/s). The
    flexion is ``flexion`` (rad) if given, else the mode's ``initial_flexion_deg`` if set, else the
    geometric method's at its first resolved frame. Blocks beyond the arm's start at zero with a
    unit standard deviation (a model that adds one sets its own prior through ``system``)."""
    space: StateSpace = system.space
    traced = is_traced(inputs)
    # the first sample taken on the host: no program per session length
    R0 = inputs.imu_R[0] if traced else jax.device_put(np.asarray(inputs.imu_R)[0])
    raw = None
    if mode.imu_model == "raw":
        if traced:
            raise ModeParameterError("imu_model=raw picks its start on the host: run it session by session")
        raw = raw_start(inputs, mode)
        R0 = jax.device_put(np.asarray(raw.orientation, R0.dtype))
        if flexion is None and mode.initial_flexion_deg is None:
            geom = inputs.geometry
            mid = 0.5 * (float(geom.flexion_min) + float(geom.flexion_max))
            flexion = jnp.asarray(mid if raw.flexion is None else raw.flexion, R0.dtype)
    if flexion is None and mode.initial_flexion_deg is not None:
        flexion = jnp.asarray(math.radians(mode.initial_flexion_deg), R0.dtype)
    flexion = _initial_flexion(inputs) if flexion is None else flexion
    sig = {name: _PRIOR_SIGMA.get(name, 1.0) for name in space.names}
    if HEADING_BIAS in space:
        sig[HEADING_BIAS] = math.radians(mode.heading_prior_deg)
    if FOREARM_DEVIATION in space:
        sig[FOREARM_DEVIATION] = mode.process.deviation_std  # its stationary spread (rad)
    if GYRO_BIAS in space:
        sig[GYRO_BIAS] = 0.01  # rad/s
    x0, P0 = _prior(space, R0, flexion, sig)
    if raw is not None:  # the heading's own spread, about S's vertical (in the body tangent: R0ᵀ up)
        i = space.index(ORIENTATION)
        u = np.asarray(R0).T @ np.asarray(inputs.acc_up, float)
        extra = raw.heading_std**2 - sig[ORIENTATION] ** 2
        P0 = P0.at[i, i].add(jnp.asarray(extra * np.outer(u, u), R0.dtype))
    if mode.shoulder == "free":  # the shoulder's stationary spread about its rest point
        shape = _shoulder_process(mode, inputs).shape
        for block, std in zip(
            (SHOULDER_POSITION, SHOULDER_VELOCITY, SHOULDER_ACCELERATION),
            mode.shoulder_process.stationary_std(R0.dtype),
            strict=True,
        ):
            i = space.index(block)
            P0 = P0.at[i, i].set(std**2 * shape)
    t0 = inputs.imu_t[0] if traced else jax.device_put(np.asarray(inputs.imu_t)[0])
    return InitialState(x0, P0, t0)


class FilterRun(eqx.Module):
    """A filter over one session: the bound system, the events, the result and the event index
    of each camera frame; with ``branches=2`` also the two-hypothesis run (``filtered`` is then its
    better hypothesis after each event)."""

    system: System
    events: Events
    filtered: FilterResult
    camera_index: np.ndarray
    branch_run: BranchRun | None = None


class SmootherRun(eqx.Module):
    """:class:`FilterRun` followed by the RTS smoother."""

    run: FilterRun
    smoothed: SmootherResult


def _gaussian(noise):
    return noise.base if isinstance(noise, Robust) else noise


def _camera_model(name, mode):
    cls = choose("camera_model", name, CAMERA_MODELS)
    old = mode.camera
    return cls(noise=old.noise, reset_after=old.reset_after)


def _camera_model_name(camera):
    return next(k for k, cls in CAMERA_MODELS.items() if isinstance(camera, cls))


def _epsilon(camera):
    if not isinstance(camera, RaySphereWrist):
        raise ModeParameterError("epsilon applies to the ray_sphere camera model only")
    return camera.epsilon


# name -> where it lives in an arm mode's model objects, in the units the user gives
ARM_PARAMETERS = {
    "camera_model": Parameter("camera", None, _camera_model, _camera_model_name, "pixel or ray_sphere"),
    "imu_noise_deg": Parameter(
        "imu", lambda m: _gaussian(m.noise).sigma, lambda v, _: v * (math.pi / 180.0), math.degrees, "deg"
    ),
    "pixel_noise_px": Parameter("camera", lambda m: _gaussian(m.noise).sigma, doc="px"),
    "q_rotation": Parameter("process", lambda p: p.q_rotation, doc="rad²/s³"),
    "q_flexion": Parameter("process", lambda p: p.q_flexion, doc="rad²/s³"),
    "q_heading": Parameter("process", lambda p: p.q_heading, doc="rad²/s"),
    "flexion_rate_time_constant": Parameter("process", lambda p: p.flexion_rate_time_constant, doc="s"),
    "max_prediction_s": Parameter("process", lambda p: p.max_prediction_s, doc="s"),
    "heading_bias": Parameter("heading_bias", to_model=lambda v, _: bool(v)),
    "heading_prior_deg": Parameter("heading_prior_deg"),
    "forearm_deviation": Parameter("forearm_deviation", to_model=lambda v, _: bool(v)),
    "deviation_std_deg": Parameter(
        "process", lambda p: p.deviation_std, lambda v, _: v * (math.pi / 180.0), math.degrees, "deg"
    ),
    "deviation_time_constant": Parameter("process", lambda p: p.deviation_time_constant, doc="s"),
    "initial_flexion_deg": Parameter("initial_flexion_deg"),
    "shoulder": Parameter("shoulder", to_model=lambda v, _: choose("shoulder", v, {k: k for k in SHOULDERS})),
    "shoulder_std_m": Parameter("shoulder_process", lambda p: p.position_std, doc="m"),
    "shoulder_hold_s": Parameter("shoulder_process", lambda p: p.hold_time_constant, doc="s"),
    "shoulder_depth_std_m": Parameter("shoulder_depth_std_m", doc="m"),
    "acc_noise_m_s2": Parameter("accelerometer", lambda m: m.noise.sigma, doc="m/s²"),
    "shoulder_pixel_noise_px": Parameter("shoulder_target", lambda m: m.noise.sigma, doc="px"),
    "imu_model": Parameter(
        "imu_model", to_model=lambda v, _: choose("imu_model", v, {k: k for k in IMU_MODELS})
    ),
    "gyro_noise_rad_s": Parameter("gyroscope", lambda m: m.noise.sigma, doc="rad/s"),
    "magnetometer": Parameter("magnetometer", to_model=lambda v, _: bool(v), doc="use imu.csv's mag_*"),
    "mag_noise_deg": Parameter(
        "magnetometer_model",
        lambda m: m.noise.sigma,
        lambda v, _: v * (math.pi / 180.0),
        math.degrees,
        "deg (the magnetometer's heading)",
    ),
    "q_gyro_bias": Parameter("q_gyro_bias", doc="(rad/s)²/s"),
    "gate_probability": Parameter("gate_probability"),
    "noise_adaptation": Parameter(
        "camera",
        lambda m: m.adaptation,
        lambda v, mode: replace(mode.camera.adaptation, enabled=bool(v)),
        lambda a: a.enabled,
        "learn the camera noise's scale from the innovations",
    ),
    "noise_adaptation_window": Parameter("camera", lambda m: m.adaptation.window, doc="frames"),
    "noise_scale_max": Parameter("camera", lambda m: m.adaptation.scale_max, doc="of the variance"),
    "epsilon": Parameter("camera", _epsilon, doc="m (ray_sphere)"),
    "branches": Parameter(
        "branches", to_model=lambda v, _: int(v), doc="1, or 2: hold both ray-sphere branches"
    ),
    "branch_prior": Parameter("branch_settings", lambda b: b.prior, doc="a second branch's starting weight"),
    "branch_separation_deg": Parameter("branch_settings", lambda b: b.min_separation_deg, doc="deg"),
    "branch_swap_margin": Parameter("branch_settings", lambda b: b.swap_margin, doc="log weight"),
}

_SIGMA_POINT_PARAMETERS = {
    "sigma_alpha": Parameter("points", lambda p: p.alpha),
    "sigma_beta": Parameter("points", lambda p: p.beta),
    "sigma_kappa": Parameter("points", lambda p: p.kappa),
}


@dataclass(frozen=True)
class ArmFilterMode(FusionMode):
    """What the arm modes share: the model objects (process, IMU and camera measurement models with
    their noise objects) and the filter settings. Settings by name: :data:`ARM_PARAMETERS`."""

    probabilistic: ClassVar[bool] = True
    vectorised: ClassVar[bool] = True  # replay_many runs it as one vmapped filter (and smoother)
    smoothed: ClassVar[bool] = False  # replay_many smooths the vectorised filter's result
    online: ClassVar[bool] = False  # runs live, one event at a time (armtrack live)
    process: ConstantRateArm = ConstantRateArm()
    imu: ImuOrientation = ImuOrientation()
    camera: AbstractCameraMeasurement = WristPixel()
    heading_bias: bool = True
    heading_prior_deg: float = 5.0
    forearm_deviation: bool = False  # the forearm may leave the sensor's flexion plane (a 5th DOF)
    initial_flexion_deg: float | None = None  # start flexion; None: the geometric method picks it
    gate_probability: float = 0.999
    # "free": the shoulder joint moves (position, velocity, acceleration in the state), held near
    # its rest point by shoulder_process and driven by the accelerometer moved to the joint
    shoulder: str = "fixed"
    shoulder_process: MeanRevertingTranslation = MeanRevertingTranslation(
        position_std=0.03,
        hold_time_constant=1.5,
        acceleration_time_constant=0.1,
        blocks=(SHOULDER_POSITION, SHOULDER_VELOCITY, SHOULDER_ACCELERATION),
    )
    accelerometer: Accelerometer = Accelerometer(
        noise=Isotropic(0.1), acceleration_gain=0.0, acceleration_block=SHOULDER_ACCELERATION
    )
    shoulder_target: ShoulderPixel = ShoulderPixel()
    shoulder_depth_std_m: float = 0.01  # the shoulder's spread along the camera's optical axis
    # "both": the device's orientation and the raw gyroscope (with a bias in the state) and
    # accelerometer (moved to the shoulder joint: the tilt, and a free shoulder's acceleration)
    # "raw": the gyroscope and accelerometer instead of the device's orientation (none is used)
    imu_model: str = "euler"
    gyroscope: Gyroscope = Gyroscope()
    # with imu_model both/raw, imu.csv's mag_* columns: the field's heading in the device's
    # reference frame (z up, magnetic north +y; S through imu.reference_to_shoulder)
    magnetometer: bool = True
    magnetometer_model: MagnetometerHeading = MagnetometerHeading()
    q_gyro_bias: float = 1e-8  # (rad/s)²/s: the gyroscope bias's random walk
    # 2: hold the other ray-sphere branch as a second hypothesis where one exists (estimator.branches)
    branches: int = 1
    branch_settings: BranchSettings = BranchSettings()

    def __post_init__(self):
        if not isinstance(self.camera, AbstractCameraMeasurement):
            raise ValueError(f"camera must be a camera measurement model, got {type(self.camera).__name__}")
        if not isinstance(_gaussian(self.camera.noise), AbstractGaussian):
            raise ValueError("the camera noise must be Gaussian or Robust(loss, Gaussian)")
        if self.shoulder not in SHOULDERS:
            raise ValueError(f"shoulder must be one of {', '.join(SHOULDERS)}, got {self.shoulder!r}")
        if self.imu_model not in IMU_MODELS:
            raise ValueError(f"imu_model must be one of {', '.join(IMU_MODELS)}, got {self.imu_model!r}")
        if self.branches not in (1, 2):
            raise ValueError(f"branches must be 1 or 2, got {self.branches!r}")

    @abc.abstractmethod
    def filter_algorithm(self):
        """The filter object (``EKF()`` or ``UKF(points)``)."""

    def diagnostics(self, res: FilterResult, cam_index) -> dict:
        """Camera update counts, the log-likelihood and the mean camera NIS of a filter run, and
        the re-initialisations: where ``camera.reset_after`` frames in a row failed the gate (the
        innovations said the state had diverged from what the camera sees), the filter re-seeded
        its state from the frame's geometric solution (:func:`estimator.kalman.step`).
        ``camera_reinitialized`` counts them, ``camera_reinitialized_frames`` gives the first 20
        frame indices (a replay adds their times, ``camera_reinitialized_t``).
        ``camera_mean_nis`` averages the NIS of every valid frame the model could use (outliers
        included), ``camera_mean_nis_accepted`` of the frames the gate let through. With
        ``noise_adaptation``, ``camera_noise_scale`` gives the learnt scale of the camera's noise
        variance at the last frame and its median over the frames, and ``camera_noise_px`` the
        pixel noise (standard deviation) that scale makes of ``pixel_noise_px``."""
        nis = np.asarray(res.nis)[cam_index]
        accepted = np.asarray(res.accepted)[cam_index]
        valid = accepted | np.asarray(res.rejected)[cam_index]
        resets = _reinitializations(accepted, valid, self.camera.reset_after)
        return {
            "camera_updates": int(accepted.sum()),
            "camera_rejected": int((valid & ~accepted).sum()),
            "camera_reinitialized": int(resets.size),
            "camera_reinitialized_frames": resets[:20].tolist(),
            "log_likelihood": float(res.log_likelihood),
            "camera_mean_nis": float(np.nanmean(nis[np.isfinite(nis)])) if np.isfinite(nis).any() else None,
            "camera_mean_nis_accepted": float(np.mean(nis[accepted])) if accepted.any() else None,
            **self._adaptation_diagnostics(res, cam_index),
        }

    def _adaptation_diagnostics(self, res: FilterResult, cam_index) -> dict:
        if not self.camera.adaptation.enabled or res.noise_scale is None or len(cam_index) == 0:
            return {}
        scale = np.asarray(res.noise_scale)[cam_index]
        sigma = float(_gaussian(self.camera.noise).sigma)
        last, median = float(scale[-1]), float(np.median(scale))
        return {
            "camera_noise_scale": {"last": last, "median": median},
            "camera_noise_px": {"last": sigma * math.sqrt(last), "median": sigma * math.sqrt(median)},
        }


def _reinitializations(accepted: np.ndarray, valid: np.ndarray, reset_after: int) -> np.ndarray:
    """Indices of the measurements at which the filter re-seeded from them: the rule of
    :func:`estimator.kalman.step` (a valid measurement after ``reset_after`` valid ones in a row
    that the gate refused) replayed on its accepted/valid flags."""
    if reset_after <= 0:
        return np.zeros(0, int)
    out, streak = [], 0
    for i in np.flatnonzero(valid):
        if streak >= reset_after:
            out.append(i)
        streak = 0 if accepted[i] else streak + 1
    return np.asarray(out, int)


def filter_session(mode: ArmFilterMode, inputs: FusionInputs, bucket: bool = True) -> FilterRun:
    """Run ``mode``'s filter over a session. With ``bucket`` the events are padded to
    :func:`estimator.kalman.bucket_length` with masked events (the results at the real events are
    the same), so that sessions of different lengths share one compiled filter."""
    system = arm_system(inputs, mode)
    events, cam_index = session_events(inputs, mode)
    if bucket:
        events = pad_events(events, bucket_length(int(events.t.shape[0])))
    start = initial_state(inputs, system, mode)
    x0, P0, t0 = start.mean, start.covariance, start.time
    if mode.branches == 2:
        br = run_branch_filter(
            mode.filter_algorithm(), system, events, x0, P0, t0, CAMERA, mode.branch_settings
        )
        return FilterRun(system, events, br.filtered, cam_index, br)
    return FilterRun(
        system, events, run_filter(mode.filter_algorithm(), system, events, x0, P0, t0), cam_index
    )


def smooth_session(mode: ArmFilterMode, inputs: FusionInputs, bucket: bool = True) -> SmootherRun:
    """``mode``'s filter followed by the RTS smoother of the same filter object (``bucket``: see
    :func:`filter_session`; a masked event after the last real one leaves the smoothed states
    unchanged)."""
    run = filter_session(mode, inputs, bucket)
    # two branches: the final better hypothesis's own history, back to where it started
    history = run.filtered if run.branch_run is None else smoothing_history(run.branch_run)
    return SmootherRun(run, rts_smoother(mode.filter_algorithm(), run.system, run.events, history))


def posterior_samples(mode: ArmFilterMode, inputs: FusionInputs, n: int = 100, seed: int = 0):
    """``n`` draws of the elbow and wrist trajectories (m, S) at the camera frame times from the
    RTS smoother's posterior of ``mode``'s filter (:func:`estimator.smoother.sample_smoothed`):
    arrays ``(n, frames, 3)``. What the clinical measures' intervals are computed from."""
    if not isinstance(mode, ArmFilterMode):
        raise TypeError(f"posterior samples need a filter mode (ekf, ukf, rts), not {mode.name!r}")
    r = smooth_session(mode, inputs)
    states = sample_smoothed(r.run.system.space, r.smoothed, jax.random.PRNGKey(seed), int(n))
    idx = jnp.asarray(r.run.camera_index)
    states = jax.tree_util.tree_map(lambda a: a[:, idx], states)
    elbow, wrist = _sampled_joints(states, inputs.geometry)
    return np.asarray(elbow), np.asarray(wrist)


@jax.jit
def _sampled_joints(states, geometry):
    """Elbow and wrist of states stacked ``(draws, frames, ...)``; compiled once per shape."""
    one = lambda x: (elbow_of(x, geometry), wrist_of(x, geometry))  # noqa: E731
    return jax.vmap(jax.vmap(one))(states)


def _filtered_result(mode: ArmFilterMode, inputs: FusionInputs) -> FusionResult:
    """A causal filter mode's result: the filtered posterior at the camera frames."""
    r = filter_session(mode, inputs)
    f = r.filtered
    diag = {**mode.diagnostics(f, r.camera_index), **branch_diagnostics(r)}
    return camera_frame_result(
        inputs, r.system, f.filtered_means, f.filtered_covariances, r.camera_index, diag
    )


def branch_diagnostics(run: FilterRun) -> dict:
    """With two branches: the camera frames at which both were held, the hypotheses started, and
    the switches (the better one changed: the estimate went over to the other branch). Empty for
    one branch."""
    br = run.branch_run
    if br is None:
        return {}
    idx = np.asarray(run.camera_index)
    active, swapped = np.asarray(br.active), np.asarray(br.swapped)
    return {
        "branch_frames_two": int(active[idx].sum()),
        "branch_started": int(np.asarray(br.started).sum()),
        "branch_switches": int(swapped.sum()),
    }


@jax.jit
def _positions_and_covariances(space, geometry, means, covs, idx):
    """The joints and their covariances at the events ``idx``, and the means there (one program:
    the gathers too)."""
    means = jax.tree_util.tree_map(lambda a: a[idx], means)

    def one(x, P):
        zero = jnp.zeros(space.dim, P.dtype)
        Je = jax.jacfwd(lambda d: elbow_of(space.boxplus(x, d), geometry))(zero)
        Jw = jax.jacfwd(lambda d: wrist_of(space.boxplus(x, d), geometry))(zero)
        Ce, Cw = Je @ P @ Je.T, Jw @ P @ Jw.T
        Ce, Cw = 0.5 * (Ce + Ce.T), 0.5 * (Cw + Cw.T)  # symmetric to the last bit (float32: 5e-5)
        return (
            elbow_of(x, geometry),
            wrist_of(x, geometry),
            Ce,
            Cw,
            jnp.sqrt(jnp.trace(Ce)),
            jnp.sqrt(jnp.trace(Cw)),
        )

    return jax.vmap(one)(means, covs[idx]), means


def camera_frame_result(
    inputs: FusionInputs, system: System, means, covs, cam_index, diagnostics
) -> FusionResult:
    """A posterior (filtered or smoothed, one row per event) at the camera frame times. The frames
    are padded to :func:`estimator.kalman.bucket_length` for the compiled joint positions (one
    program serves sessions of different lengths) and cut back."""
    m = len(cam_index)
    idx = np.asarray(cam_index)
    if m:
        idx = np.concatenate([idx, np.full(bucket_length(m) - m, idx[-1])])
    joints, means = _positions_and_covariances(
        system.space, inputs.geometry, means, covs, jax.device_put(idx)
    )
    elbow, wrist, elbow_cov, wrist_cov, elbow_std, wrist_std = cut_rows(joints, m)
    means = cut_rows(means, m)
    return FusionResult(
        inputs.cam_t,
        elbow,
        wrist,
        means[ORIENTATION],
        means[FLEXION],
        elbow_std,
        wrist_std,
        elbow_cov,
        wrist_cov,
        diagnostics,
        means.get(SHOULDER_POSITION),
    )


@register_mode
@dataclass(frozen=True)
class EKFMode(ArmFilterMode):
    """Error-state EKF on the 4-DOF arm (Jacobians by JAX)."""

    name: ClassVar[str] = "ekf"
    online: ClassVar[bool] = True
    PARAMETERS: ClassVar = ARM_PARAMETERS

    def filter_algorithm(self):
        return EKF()

    def run(self, inputs: FusionInputs) -> FusionResult:
        return _filtered_result(self, inputs)


@register_mode
@dataclass(frozen=True)
class UKFMode(ArmFilterMode):
    """Unscented filter on the same models (Merwe scaled sigma points)."""

    name: ClassVar[str] = "ukf"
    online: ClassVar[bool] = True
    PARAMETERS: ClassVar = {**ARM_PARAMETERS, **_SIGMA_POINT_PARAMETERS}
    points: MerweScaledSigmaPoints = MerweScaledSigmaPoints()

    def filter_algorithm(self):
        return UKF(self.points)

    def run(self, inputs: FusionInputs) -> FusionResult:
        return _filtered_result(self, inputs)


@register_mode
@dataclass(frozen=True)
class RTSMode(ArmFilterMode):
    """The filter followed by a Rauch-Tung-Striebel smoother (offline): extended by default,
    unscented with ``unscented=True``."""

    name: ClassVar[str] = "rts"
    smoothed: ClassVar[bool] = True
    PARAMETERS: ClassVar = {
        **ARM_PARAMETERS,
        "unscented": Parameter("unscented", to_model=lambda v, _: bool(v)),
        **_SIGMA_POINT_PARAMETERS,
    }
    unscented: bool = False
    points: MerweScaledSigmaPoints = MerweScaledSigmaPoints()

    def filter_algorithm(self):
        return UKF(self.points) if self.unscented else EKF()

    def run(self, inputs: FusionInputs) -> FusionResult:
        r = smooth_session(self, inputs)
        sm, f = r.smoothed, r.run
        diag = {**self.diagnostics(f.filtered, f.camera_index), **branch_diagnostics(f)}
        return camera_frame_result(
            inputs, f.system, sm.smoothed_means, sm.smoothed_covariances, f.camera_index, diag
        )
