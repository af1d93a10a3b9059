"""The ``ekf`` and ``ukf`` fusion modes: the 4-DOF arm filter on the session's event stream.

State: upper-arm orientation on SO(3), flexion, their rates, and (by default) the IMU heading bias,
which the camera makes observable so that vision corrects the inertial drift. Measurements: the
IMU orientation (``models.measurements.ImuOrientation``) and the camera through a swappable model,
``pixel`` (tight: the projected wrist) or ``ray_sphere`` (loose: the paper's geometry as a 3-D wrist
pseudo-measurement). Flexion limits: estimate projection after every update (``ArmStateSpace``).
Camera updates are gated at the ``gate_probability`` quantile of the chi-square distribution.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np
from scipy.stats import chi2

from models.arm import flexion_from_wrist
from models.dynamics import ConstantRateArm
from models.measurements import ImuOrientation, RaySphereWrist, WristPixel
from models.state import ArmStateSpace

from .geometric import GeometricMode, geometric_fusion
from .inputs import FusionInputs
from .kalman import EKF, UKF, Events, FilterResult, MerweScaledSigmaPoints, System, run_filter
from .modes import FusionMode, register_mode
from .results import FusionResult
from .smoother import SmootherResult, rts_smoother

__all__ = [
    "ArmFilterMode",
    "EKFMode",
    "UKFMode",
    "arm_system",
    "session_events",
    "initial_state",
    "IMU",
    "CAMERA",
]

IMU, CAMERA = 0, 1
CAMERA_MODELS = ("pixel", "ray_sphere")


def session_events(inputs: FusionInputs) -> tuple[Events, np.ndarray]:
    """Merge the IMU and camera streams into one time-ordered event sequence (IMU first at equal
    times). Returns the events and the event index of every camera frame."""
    imu_t, cam_t = np.asarray(inputs.imu_t), np.asarray(inputs.cam_t)
    t = np.concatenate([imu_t, cam_t])
    kind = np.concatenate([np.full(len(imu_t), IMU), np.full(len(cam_t), CAMERA)])
    order = np.lexsort((kind, t))
    n = len(t)
    dtype = inputs.imu_R.dtype
    z_imu = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    z_imu[: len(imu_t)] = np.asarray(inputs.imu_R)
    K = np.asarray(inputs.camera.K)
    z_cam = np.tile(K[:2, 2], (n, 1))  # filler: the principal point keeps masked maths finite
    cam_valid = np.asarray(inputs.cam_valid)
    uv = np.asarray(inputs.cam_uv)
    z_cam[len(imu_t) :] = np.where(cam_valid[:, None], uv, K[:2, 2])
    valid = np.concatenate([np.ones(len(imu_t), bool), cam_valid])
    cam_index = np.argsort(order)[len(imu_t) :]
    events = Events(
        jnp.asarray(t[order], dtype),
        jnp.asarray(kind[order]),
        (jnp.asarray(z_imu[order], dtype), jnp.asarray(z_cam[order], dtype)),
        jnp.asarray(valid[order]),
    )
    return events, cam_index


def arm_system(inputs: FusionInputs, mode: ArmFilterMode) -> System:
    space = ArmStateSpace(inputs.geometry, heading_bias=mode.heading_bias)
    process = ConstantRateArm(
        mode.q_rotation, mode.q_flexion, mode.q_heading, mode.flexion_rate_time_constant
    )
    imu = ImuOrientation(math.radians(mode.imu_noise_deg))
    gate = float(chi2.ppf(mode.gate_probability, 3 if mode.camera_model == "ray_sphere" else 2))
    if mode.camera_model == "pixel":
        camera = WristPixel(inputs.camera, mode.pixel_noise_px, gate)
    else:
        camera = RaySphereWrist(inputs.camera, mode.pixel_noise_px, mode.epsilon, gate=gate)
    return System(space, process, (imu, camera))


def _initial_flexion(inputs: FusionInputs):
    """Flexion at the first frame the paper's geometric method resolves (mid-range if none)."""
    _, wrist, R, _ = geometric_fusion(inputs, GeometricMode.epsilon, GeometricMode.arc_tolerance)
    geom = inputs.geometry
    has = ~jnp.isnan(wrist).any(axis=1)
    k = jnp.argmax(has)
    a, _ = flexion_from_wrist(R[k], wrist[k], geom)
    a = jnp.where(has[k], a, 0.5 * (geom.flexion_min + geom.flexion_max))
    return jnp.clip(a, geom.flexion_min, geom.flexion_max)


def initial_state(inputs: FusionInputs, system: System, mode: ArmFilterMode, flexion=None):
    """Mean and covariance at the first IMU sample; documented prior widths (rad, rad/s). The
    flexion is ``flexion`` (rad) if given, else the mode's ``initial_flexion_deg`` if set, else the
    geometric method's at its first resolved frame."""
    space = system.space
    R0 = inputs.imu_R[0]
    if flexion is None and mode.initial_flexion_deg is not None:
        flexion = jnp.asarray(math.radians(mode.initial_flexion_deg), R0.dtype)
    x0 = space.make(R0, _initial_flexion(inputs) if flexion is None else flexion)
    sig = [math.radians(3.0)] * 3 + [math.radians(15.0)] + [0.5] * 3 + [1.0]
    if space.heading_bias:
        sig.append(math.radians(mode.heading_prior_deg))
    P0 = jnp.diag(jnp.asarray(sig, R0.dtype) ** 2)
    return x0, P0, inputs.imu_t[0]


@dataclass(frozen=True)
class ArmFilterMode(FusionMode):
    """Shared settings of the arm filters (noise in the units named; spectral densities rad²/s³)."""

    probabilistic: ClassVar[bool] = True
    vectorised: ClassVar[bool] = True  # replay_many runs it as one vmapped filter (and smoother)
    camera_model: str = "pixel"
    imu_noise_deg: float = 1.0
    pixel_noise_px: float = 1.5
    q_rotation: float = 5.0
    q_flexion: float = 10.0
    q_heading: float = 1e-5
    flexion_rate_time_constant: float = 0.5
    heading_bias: bool = True
    heading_prior_deg: float = 5.0
    initial_flexion_deg: float | None = None  # start flexion; None: the geometric method picks it
    gate_probability: float = 0.999
    epsilon: float = 0.03

    def __post_init__(self):
        if self.camera_model not in CAMERA_MODELS:
            raise ValueError(
                f"camera_model {self.camera_model!r}: expected one of {', '.join(CAMERA_MODELS)}"
            )

    @abc.abstractmethod
    def filter_algorithm(self):
        """The filter object (``EKF()`` or ``UKF(points)``)."""

    def filter(self, inputs: FusionInputs) -> tuple[System, Events, FilterResult, np.ndarray]:
        """Run the filter over the session: ``(system, events, result, camera event indices)``."""
        system = arm_system(inputs, self)
        events, cam_index = session_events(inputs)
        x0, P0, t0 = initial_state(inputs, system, self)
        return system, events, run_filter(self.filter_algorithm(), system, events, x0, P0, t0), cam_index

    def run(self, inputs: FusionInputs) -> FusionResult:
        system, _, res, cam_index = self.filter(inputs)
        diagnostics = self._diagnostics(res, cam_index)
        return camera_frame_result(
            system, res.filtered_means, res.filtered_covariances, cam_index, inputs.cam_t, diagnostics
        )

    def _diagnostics(self, res: FilterResult, cam_index) -> dict:
        nis = np.asarray(res.nis)[cam_index]
        return {
            "camera_updates": int(np.asarray(res.accepted)[cam_index].sum()),
            "camera_rejected": int(np.asarray(res.rejected)[cam_index].sum()),
            "log_likelihood": float(res.log_likelihood),
            "camera_mean_nis": float(np.nanmean(nis[np.isfinite(nis)])) if np.isfinite(nis).any() else None,
        }


@jax.jit
def _positions_and_covariances(space: ArmStateSpace, means, covs):
    def one(x, P):
        zero = jnp.zeros(space.dim, P.dtype)
        Je = jax.jacfwd(lambda d: space.elbow(space.boxplus(x, d)))(zero)
        Jw = jax.jacfwd(lambda d: space.wrist(space.boxplus(x, d)))(zero)
        return space.elbow(x), space.wrist(x), Je @ P @ Je.T, Jw @ P @ Jw.T

    return jax.vmap(one)(means, covs)


def camera_frame_result(system: System, means, covs, cam_index, cam_t, diagnostics) -> FusionResult:
    """A posterior (filtered or smoothed, one row per event) at the camera frame times."""
    idx = jnp.asarray(cam_index)
    means = jax.tree_util.tree_map(lambda a: a[idx], means)
    covs = covs[idx]
    elbow, wrist, elbow_cov, wrist_cov = _positions_and_covariances(system.space, means, covs)
    std = lambda c: jnp.sqrt(jnp.trace(c, axis1=1, axis2=2))  # noqa: E731
    return FusionResult(
        cam_t,
        elbow,
        wrist,
        means.R,
        means.v[:, 0],
        std(elbow_cov),
        std(wrist_cov),
        elbow_cov,
        wrist_cov,
        diagnostics,
    )


@register_mode
@dataclass(frozen=True)
class EKFMode(ArmFilterMode):
    """Error-state EKF on the 4-DOF arm (Jacobians by JAX)."""

    name: ClassVar[str] = "ekf"

    def filter_algorithm(self):
        return EKF()


@register_mode
@dataclass(frozen=True)
class UKFMode(ArmFilterMode):
    """Unscented filter on the same models (Merwe scaled sigma points)."""

    name: ClassVar[str] = "ukf"
    sigma_alpha: float = 0.5
    sigma_beta: float = 2.0
    sigma_kappa: float = 0.0

    def filter_algorithm(self):
        return UKF(MerweScaledSigmaPoints(self.sigma_alpha, self.sigma_beta, self.sigma_kappa))


@register_mode
@dataclass(frozen=True)
class RTSMode(ArmFilterMode):
    """The filter followed by a Rauch-Tung-Striebel smoother (offline): extended by default,
    unscented with ``unscented=True``."""

    name: ClassVar[str] = "rts"
    unscented: bool = False
    sigma_alpha: float = 0.5
    sigma_beta: float = 2.0
    sigma_kappa: float = 0.0

    def filter_algorithm(self):
        if self.unscented:
            return UKF(MerweScaledSigmaPoints(self.sigma_alpha, self.sigma_beta, self.sigma_kappa))
        return EKF()

    def smooth(self, inputs: FusionInputs) -> tuple[System, Events, FilterResult, SmootherResult, np.ndarray]:
        system, events, res, cam_index = self.filter(inputs)
        return system, events, res, rts_smoother(self.filter_algorithm(), system, events, res), cam_index

    def run(self, inputs: FusionInputs) -> FusionResult:
        system, _, res, sm, cam_index = self.smooth(inputs)
        diagnostics = self._diagnostics(res, cam_index)
        return camera_frame_result(
            system, sm.smoothed_means, sm.smoothed_covariances, cam_index, inputs.cam_t, diagnostics
        )
