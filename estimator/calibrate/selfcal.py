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

Flexion is initialised per frame by a grid search under the initial pose, then everything is solved
jointly. The optimistix result code is returned (``converged``); nothing is hidden when it fails.
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from estimator.fusion.inputs import FusionInputs
from models import so3
from models.arm import ArmGeometry, wrist_position
from models.camera import PinholeCamera, project
from models.measurements import WristPixel
from models.noise import Cauchy, Isotropic, Robust
from models.state import arm_space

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
    # 1-sigma, from the fit (Gauss-Newton at the solution, scaled by its residuals): the camera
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


class _Problem(eqx.Module):
    R_imu: jax.Array  # (m, 3, 3) at the frames
    dt: jax.Array  # (m,) s from the window's middle
    uv: jax.Array  # (m, 2)
    W: jax.Array  # (m, knots): linear interpolation of the flexion knots at the frames
    knot_h: jax.Array  # knot spacing (s)
    R0: jax.Array
    geometry: ArmGeometry
    K: jax.Array
    dist: jax.Array
    noise: Robust  # of one pixel coordinate
    accel_sigma: jax.Array
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    with_forearm: bool = eqx.field(static=True)
    with_heading: bool = eqx.field(static=True)

    def flexion(self, s):
        lo, hi = self.geometry.flexion_min, self.geometry.flexion_max
        return lo + (hi - lo) * jax.nn.sigmoid(s)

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
        return WristPixel(camera=cam, geometry=geom, noise=self.noise)

    def states(self, y):
        """The arm state at each frame (orientation with the heading drift removed, flexion)."""
        _, _, _, rate = self.unpack(y)
        z = jnp.zeros_like(self.dt)
        R_corr = so3.exp(jnp.stack([z, z, -rate * self.dt], -1)) @ self.R_imu
        return {"orientation": R_corr, "flexion": self.W @ self.flexion(y["s"])}

    def pixels(self, y):
        model, space = self.model(y), arm_space(None)
        return jax.vmap(lambda x: model.predict(space, x), in_axes=({"orientation": 0, "flexion": 0},))(
            self.states(y)
        )

    def __call__(self, y, args):
        model, space = self.model(y), arm_space(None)
        r = jax.vmap(lambda x, z: model.residual(space, x, z), in_axes=({"orientation": 0, "flexion": 0}, 0))(
            self.states(y), self.uv
        )
        # Smooth flexion: a weak white-noise angular acceleration prior on the knots.
        a = self.flexion(y["s"])
        acc = (a[2:] - 2.0 * a[1:-1] + a[:-2]) / self.knot_h**2
        robust = jax.vmap(jax.vmap(lambda e: model.noise.sqrt_cost(e[None])[0]))(r)  # per pixel axis
        return robust, acc * jnp.sqrt(self.knot_h) / self.accel_sigma


@eqx.filter_jit
def _grid_flexion(problem: _Problem, y0) -> jax.Array:
    """Per-frame flexion (rad) minimising the pixel error under the initial pose, on a 1° grid."""
    geom = problem.geometry
    grid = jnp.linspace(geom.flexion_min, geom.flexion_max, 150)
    R, t, fl, _ = problem.unpack(y0)
    cam = PinholeCamera(problem.K, problem.dist, R, t, problem.width, problem.height)
    g = ArmGeometry(geom.upper_arm_length, fl, geom.flexion_min, geom.flexion_max)
    px = jax.vmap(lambda a: project(cam, wrist_position(problem.R_imu, jnp.full(problem.dt.shape, a), g)))(
        grid
    )
    err = jnp.sum((px - problem.uv[None]) ** 2, -1)  # (grid, m)
    return grid[jnp.argmin(err, axis=0)]


@eqx.filter_jit
def _pose_covariance(problem: _Problem, y):
    """The covariance of (rotation δ, camera centre, log forearm length) at the solution ``y``:
    ``s² (JᵀJ)⁻¹`` over every unknown (flexion knots and drift included, then marginalised), with
    ``J`` the Jacobian of the whitened robust residuals and ``s²`` their mean square per degree of
    freedom (so the spread is the data's, not the assumed pixel noise's)."""
    flat, unravel = jax.flatten_util.ravel_pytree(y)

    def residuals(f):
        robust, acc = problem(unravel(f), None)
        return jnp.concatenate([robust.ravel(), acc])

    def quantities(f):
        v = unravel(f)
        R, t, fl, _ = problem.unpack(v)
        return jnp.concatenate([v["delta"], -R.T @ t, jnp.log(fl)[None]])

    r, J = residuals(flat), jax.jacfwd(residuals)(flat)
    s2 = r @ r / jnp.maximum(r.size - flat.size, 1)
    G = jax.jacfwd(quantities)(flat)  # (7, unknowns)
    H = J.T @ J + 1e-12 * jnp.eye(flat.size, dtype=flat.dtype)
    return s2 * G @ jnp.linalg.solve(H, G.T)


@eqx.filter_jit
def _solve(problem: _Problem, y0, rtol: float, atol: float, max_steps: int):
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    return optx.least_squares(problem, solver, y0, max_steps=max_steps, throw=False)


def knot_basis(t: np.ndarray, spacing_s: float, count: int | None = None) -> np.ndarray:
    """``(frames, knots)`` weights of a piecewise-linear curve with knots every ``spacing_s`` from
    ``t[0]``, at the times ``t`` (s): far fewer unknowns than frames (a dense least-squares step
    stays cheap) and smooth by construction. ``count``: that many knots (at least enough to cover
    ``t``), so that fits over windows of slightly different spans share one shape."""
    need = len(np.arange(t[0], t[-1] + spacing_s, spacing_s))
    knots = t[0] + spacing_s * np.arange(max(need, count or 0))
    j = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, len(knots) - 2)
    w1 = (t - knots[j]) / spacing_s
    W = np.zeros((len(t), len(knots)))
    W[np.arange(len(t)), j] = 1.0 - w1
    W[np.arange(len(t)), j + 1] = w1
    return W


def knot_logits(W: np.ndarray, frame_alpha: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """The knots' unconstrained parameters (``α = lo + (hi - lo) sigmoid(s)``) of the curve
    ``W s`` nearest the per-frame flexion ``frame_alpha`` (rad), kept off the limits."""
    knot_alpha = np.linalg.lstsq(W + 1e-6, frame_alpha, rcond=None)[0]
    u = np.clip((knot_alpha - lo) / (hi - lo), 0.02, 0.98)
    return np.log(u) - np.log1p(-u)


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
    problem = _Problem(
        R_imu,
        ft - 0.5 * (ft[0] + ft[-1]),
        jnp.asarray(np.asarray(inputs.cam_uv)[valid], dtype),
        jnp.asarray(W, dtype),
        jnp.asarray(knot_spacing_s, dtype),
        jnp.asarray(cam.R, dtype),
        inputs.geometry,
        jnp.asarray(cam.K, dtype),
        jnp.asarray(cam.dist, dtype),
        Robust(Cauchy(jnp.asarray(1e3 * loss_scale, dtype)), Isotropic(jnp.asarray(pixel_noise_px, dtype))),
        jnp.asarray(flexion_accel_rad_s2, dtype),
        cam.width,
        cam.height,
        estimate_forearm,
        estimate_heading_rate,
    )
    y = {"delta": jnp.zeros(3, dtype), "t": jnp.asarray(cam.t, dtype), "s": jnp.zeros(W.shape[1], dtype)}
    if estimate_forearm:
        y["log_fl"] = jnp.log(jnp.asarray(inputs.geometry.forearm_length, dtype))
    if estimate_heading_rate:
        y["rate"] = jnp.zeros((), dtype)
    geom = inputs.geometry
    lo, hi = float(geom.flexion_min), float(geom.flexion_max)
    eps = 1e-6 if dtype == jnp.float64 else 1e-4
    steps = 0
    # Continuation: a wide loss first (a poor initial pose makes many frames look like outliers),
    # then the flexion re-seeded under the improved pose, then the requested loss.
    for scale in (1e3 * loss_scale, loss_scale):
        problem = eqx.tree_at(lambda p: p.noise.loss.threshold, problem, jnp.asarray(scale, dtype))
        frame_alpha = np.asarray(_grid_flexion(problem, y))
        y = dict(y, s=jnp.asarray(knot_logits(W, frame_alpha, lo, hi), dtype))
        sol = _solve(problem, y, eps, eps, max_steps)
        y = sol.value
        steps += int(sol.stats["num_steps"])
    R, t, fl, rate = (np.asarray(x) for x in problem.unpack(y))
    err = np.linalg.norm(np.asarray(problem.pixels(y)) - np.asarray(problem.uv), axis=1)
    inlier = err < 3.0 * loss_scale * pixel_noise_px
    converged = bool(sol.result == optx.RESULTS.successful)
    std = np.sqrt(np.maximum(np.diag(np.asarray(_pose_covariance(problem, y))), 0.0))
    return PoseCalibration(
        R=R,
        t=t,
        forearm_length=float(fl),
        heading_rate_deg_per_s=float(np.degrees(rate)),
        flexion=np.asarray(problem.W @ problem.flexion(y["s"])),
        frame_t=np.asarray(ft),
        residual_px=err,
        rms_px=float(np.sqrt(np.mean(err[inlier] ** 2))) if inlier.any() else float("nan"),
        inliers=int(inlier.sum()),
        converged=converged,
        result="successful" if converged else str(optx.RESULTS[sol.result]),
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
