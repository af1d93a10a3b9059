"""Camera-to-shoulder pose from a short calibration motion (self-calibration).

Given a few seconds of free arm movement — IMU orientations and tracked wrist pixels — the camera
pose ``X_C = R X_S + t`` is the one under which the arm model's wrist projects onto the tracked
pixels. The unknowns are the pose (a rotation increment ``δ`` on the initial guess, ``R = R0
exp(δ)``, and ``t``), one elbow flexion per camera frame (the IMU on the upper arm does not see it;
bounded parameterisation ``α = lo + (hi - lo) sigmoid(s)`` keeps it inside the flexion limits),
optionally the forearm length, and optionally a heading drift rate of the IMU (a rotation about the
shoulder's vertical growing linearly in time). The pixels are the fusion modes' own measurement
model (``models.measurements.WristPixel``) and are weighed by its noise object,
``Robust(Cauchy(loss_scale), Isotropic(pixel_noise_px))`` applied per pixel axis, as a residual
transformation so that Levenberg–Marquardt (optimistix) sees a plain least-squares problem; a few
outlier pixels then barely pull the solution.

What the data cannot tell, and is therefore not estimated:

- the overall scale when both segment lengths are free (pixels are unchanged when the arm and the
  camera distance scale together): the upper-arm length, measured with a tape, fixes the scale and
  only the forearm length can be estimated;
- a constant IMU heading offset, which is the same as a camera rotation about the vertical: the
  recovered pose is the camera pose *in the IMU's reference frame*, which is what fusion needs.

The problem is the calibrations' shared one (:mod:`estimator.calibrate.problem`): flexion is
initialised per frame by a grid search under the initial pose, then everything is solved jointly.
The optimistix result code is returned (``converged``); nothing is hidden when it fails.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from estimator.calibrate.problem import (
    PixelFit,
    covariance,
    fit,
    knot_basis,
    pixel_errors,
    result_text,
)
from estimator.fusion.inputs import FusionInputs
from models import so3
from models.arm import ArmGeometry
from models.camera import PinholeCamera
from models.measurements import WristPixel
from models.noise import Cauchy, Isotropic, Robust

__all__ = ["PoseCalibration", "self_calibrate", "calibrate_session_pose"]


@dataclass
class PoseCalibration:
    """Result of :func:`self_calibrate`. Angles in rad unless named ``_deg``; lengths in m."""

    R: np.ndarray
    t: np.ndarray
    forearm_length: float
    heading_rate_deg_per_s: float
    flexion: np.ndarray  # (frames,) rad, at the used camera frames
    frame_t: np.ndarray  # (frames,) s
    residual_px: np.ndarray  # (frames,) reprojection error after the fit
    rms_px: float  # over inliers (error < 3 loss scales)
    inliers: int
    converged: bool
    result: str
    steps: int
    # 1-sigma, from the fit (Gauss-Newton at the solution, the pixels' part scaled by their mean
    # square where it exceeds the assumed noise's, estimator.calibrate.problem.covariance): the camera
    # centre in S (m) and the rotation about S's x, y, z (deg); statistical only, a constant IMU
    # heading offset (not observable, see the module's notes) is not in them
    centre_std_m: np.ndarray = None
    rotation_std_deg: np.ndarray = None
    forearm_length_std_m: float | None = None

    @property
    def centre(self) -> np.ndarray:
        """The camera centre in S (m): ``-Rᵀ t``."""
        return -self.R.T @ self.t

    def to_json(self) -> dict:
        return {
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "centre_std_m": None if self.centre_std_m is None else self.centre_std_m.tolist(),
            "rotation_std_deg": None if self.rotation_std_deg is None else self.rotation_std_deg.tolist(),
            "forearm_length": self.forearm_length,
            "forearm_length_std_m": self.forearm_length_std_m,
            "heading_rate_deg_per_s": self.heading_rate_deg_per_s,
            "rms_px": self.rms_px,
            "frames": int(len(self.frame_t)),
            "inliers": self.inliers,
            "converged": self.converged,
            "result": self.result,
            "steps": self.steps,
        }


class _PoseFit(PixelFit):
    """The camera's pose (a rotation increment ``delta`` on ``R0``, the translation ``t``), optionally
    the forearm length (``log_fl``) and the heading drift rate (``rate``, rad/s)."""

    R_imu: jax.Array  # (m, 3, 3) at the frames
    dt: jax.Array  # (m,) s from the window's middle
    R0: jax.Array
    K: jax.Array
    dist: jax.Array
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    with_forearm: bool = eqx.field(static=True)
    with_heading: bool = eqx.field(static=True)
    hand_cover: jax.Array | float = 0.0  # m: a tracker's pixels (models.arm.hand_cover_shift)

    def unpack(self, y):
        R = self.R0 @ so3.exp(y["delta"])
        fl = jnp.exp(y["log_fl"]) if self.with_forearm else self.geometry.forearm_length
        rate = y["rate"] if self.with_heading else jnp.zeros((), self.R0.dtype)
        return R, y["t"], fl, rate

    def model(self, y) -> WristPixel:
        R, t, fl, _ = self.unpack(y)
        cam = PinholeCamera(self.K, self.dist, R, t, self.width, self.height)
        geom = ArmGeometry(
            self.geometry.upper_arm_length, fl, self.geometry.flexion_min, self.geometry.flexion_max
        )
        return WristPixel(camera=cam, geometry=geom, noise=self.noise, hand_cover=self.hand_cover)

    def states(self, y, flexion=None):
        """The arm state at each frame (orientation with the heading drift removed, flexion)."""
        _, _, _, rate = self.unpack(y)
        z = jnp.zeros_like(self.dt)
        R_corr = so3.exp(jnp.stack([z, z, -rate * self.dt], -1)) @ self.R_imu
        return {"orientation": R_corr, "flexion": self.frame_flexion(y) if flexion is None else flexion}

    def pose_quantities(self, y):
        """The rotation increment (rad), the camera centre in S (m) and the log forearm length."""
        R, t, fl, _ = self.unpack(y)
        return jnp.concatenate([y["delta"], -R.T @ t, jnp.log(fl)[None]])


def self_calibrate(
    inputs: FusionInputs,
    window: tuple[float, float] | None = None,
    estimate_forearm: bool = False,
    estimate_heading_rate: bool = True,
    pixel_noise_px: float = 3.0,
    flexion_accel_rad_s2: float = 10.0,
    knot_spacing_s: float = 0.25,
    loss_scale: float = 2.0,
    max_steps: int = 400,
) -> PoseCalibration:
    """Estimate the camera pose from the camera frames in ``window`` (s; default: all).

    The initial guess is the session's camera pose (``inputs.camera.R, t``); the intrinsics are kept.
    Needs at least 20 tracked frames with the upper arm moving (a still arm leaves the pose
    undetermined along the viewing rays).
    """
    t_cam = np.asarray(inputs.cam_t)
    valid = np.asarray(inputs.cam_valid) & np.isfinite(np.asarray(inputs.cam_uv)).all(1)
    if window is not None:
        valid &= (t_cam >= window[0]) & (t_cam <= window[1])
    if valid.sum() < 20:
        raise ValueError(f"only {int(valid.sum())} tracked camera frames in the window; need at least 20")
    dtype = inputs.imu_R.dtype
    ft = jnp.asarray(t_cam[valid], dtype)
    R_imu = so3.interpolate(ft, inputs.imu_t, inputs.imu_R)
    cam = inputs.camera
    W = knot_basis(np.asarray(ft), knot_spacing_s)
    problem = _PoseFit(
        uv=jnp.asarray(np.asarray(inputs.cam_uv)[valid], dtype),
        W=jnp.asarray(W, dtype),
        knot_h=jnp.asarray(knot_spacing_s, dtype),
        geometry=inputs.geometry,
        noise=Robust(Cauchy(jnp.asarray(loss_scale, dtype)), Isotropic(jnp.asarray(pixel_noise_px, dtype))),
        accel_sigma=jnp.asarray(flexion_accel_rad_s2, dtype),
        R_imu=R_imu,
        dt=ft - 0.5 * (ft[0] + ft[-1]),
        R0=jnp.asarray(cam.R, dtype),
        K=jnp.asarray(cam.K, dtype),
        dist=jnp.asarray(cam.dist, dtype),
        width=cam.width,
        height=cam.height,
        with_forearm=estimate_forearm,
        with_heading=estimate_heading_rate,
        hand_cover=inputs.hand_cover,
    )
    y = {"delta": jnp.zeros(3, dtype), "t": jnp.asarray(cam.t, dtype), "s": jnp.zeros(W.shape[1], dtype)}
    if estimate_forearm:
        y["log_fl"] = jnp.log(jnp.asarray(inputs.geometry.forearm_length, dtype))
    if estimate_heading_rate:
        y["rate"] = jnp.zeros((), dtype)
    tol = 1e-6 if dtype == jnp.float64 else 1e-4
    # a wide loss first (a poor initial pose makes many frames look like outliers), then the requested
    problem, y, steps, result = fit(problem, y, (1e3 * loss_scale, loss_scale), tol, max_steps)
    R, t, fl, rate = (np.asarray(x) for x in problem.unpack(y))
    err, inlier, rms = pixel_errors(problem, y, 3.0 * loss_scale * pixel_noise_px)
    std = np.sqrt(np.maximum(np.diag(np.asarray(covariance(problem, y, problem.pose_quantities))), 0.0))
    return PoseCalibration(
        R=R,
        t=t,
        forearm_length=float(fl),
        heading_rate_deg_per_s=float(np.degrees(rate)),
        flexion=np.asarray(problem.frame_flexion(y)),
        frame_t=np.asarray(ft),
        residual_px=err,
        rms_px=rms,
        inliers=int(inlier.sum()),
        converged=bool(result == optx.RESULTS.successful),
        result=result_text(result),
        steps=steps,
        centre_std_m=std[3:6],
        rotation_std_deg=np.degrees(std[0:3]),
        forearm_length_std_m=float(std[6] * fl) if estimate_forearm else None,
    )


def calibrate_session_pose(session, window=None, estimate_forearm: bool = False):
    """:func:`self_calibrate` on a session (its ``session.json`` pose as the start), and the
    provenance block for ``session.json`` (method, fit, convergence). A session that cannot be
    calibrated (too few tracked frames) raises ``SessionError`` naming the session."""
    from estimator.fusion.inputs import prepare
    from sensors.session import SessionError

    try:
        res = self_calibrate(prepare(session), window=window, estimate_forearm=estimate_forearm)
    except ValueError as exc:
        raise SessionError(f"{session.path}: {exc}") from None
    provenance = {"method": "self-calibration", **res.to_json()}
    provenance.pop("R"), provenance.pop("t")
    return res, provenance
