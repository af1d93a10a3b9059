"""Set-up calibration (``armtrack calibrate-setup``): the sensor's mounting on the humerus, the
camera's clock offset and the band's offset up the forearm, from a stretch of free exercise.

The unknowns, solved jointly by Levenberg–Marquardt (optimistix) on the calibrations' shared
problem (:mod:`estimator.calibrate.problem`, which :mod:`estimator.calibrate.selfcal` uses for the
camera pose):

- the set-up parameters named in ``params`` (:data:`PARAMETERS`): the mounting as a rotation vector
  ``m`` (the humerus' orientation is the sensor's ``R Exp(m)ᵀ``, as ``estimator.fusion.inputs.prepare``
  applies it), the camera's clock offset ``τ`` (s: a frame stamped ``t`` was captured at ``t - τ``;
  the IMU's orientation is interpolated there, so ``τ`` is differentiable through the upper arm's
  motion) and the band offset ``b`` (m, up the forearm from the wrist joint);
- the elbow's flexion at every frame, as a piecewise-linear curve (``problem.knot_basis``) under a
  weak acceleration prior: the forearm moves freely, no motion model biases the clock offset;
- a constant out-of-plane angle of the forearm (the carrying angle, rad; reported, not written:
  the filters with ``forearm_deviation`` follow it), so that the mounting does not absorb it.

The residuals are the fusion modes' own pixel model (``models.measurements.WristPixel``, whitened
and made robust by its noise object ``Robust(Cauchy, Isotropic)`` per pixel axis) and Gaussian
priors on the set-up parameters about the session's current values (:data:`PRIOR_STD`).

What the data can tell (reported, not hidden): each parameter's posterior standard deviation from
the Gauss–Newton Hessian at the solution; a parameter whose posterior std is more than
:data:`DETERMINED_RATIO` of its prior std is *not determined* by this stretch of data and keeps
its prior (the session's value). What it cannot tell in any session: the camera sees the band, at
``FL - b`` from the elbow, so only that difference is measured; the forearm length stays the
session's (a tape measure's) and ``b`` carries the difference. A carrying angle that changes
with flexion looks, to one camera, partly like the mounting's roll about the humerus.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from estimator.calibrate.problem import (
    PixelFit,
    covariance,
    fit,
    grid_flexion,
    knot_basis,
    pixel_errors,
    result_text,
)
from models import so3
from models.camera import PinholeCamera
from models.measurements import WristPixel
from models.noise import Cauchy, Isotropic, Robust

__all__ = [
    "PARAMETERS",
    "PRIOR_STD",
    "DETERMINED_RATIO",
    "AGREEMENT",
    "MIN_SPAN_S",
    "MIN_ARM_SPEED_DEG_S",
    "SetupCalibration",
    "calibrate_setup",
    "calibrate_session_setup",
]

PARAMETERS = ("mounting", "time_offset", "band_offset")
# prior standard deviations about the session's values: per mounting axis (rad), clock (s), band (m)
PRIOR_STD = {"mounting": math.radians(5.0), "time_offset": 0.05, "band_offset": 0.03}
CARRYING_PRIOR_STD = math.radians(15.0)
DETERMINED_RATIO = 0.5
# how closely the window's two halves, fitted alone, must agree for a parameter to count as
# determined: the precision a fusion needs (per mounting axis deg, s, m)
AGREEMENT = {"mounting": 1.0, "time_offset": 0.01, "band_offset": 0.01}
# the least span of tracked frames (s) to fit: on 3.5 s real-motion trials (virtual sensors, camera
# 25 ms late) the clock came out 34-49 ms early, the halves apart by up to 200 ms
MIN_SPAN_S = 10.0
# below this rms angular speed of the upper arm (deg/s, over 0.1 s steps) the clock offset counts
# as undetermined: it is seen only through the upper arm's motion. Not enough on its own: on the
# simulated elbow-flexion exercise (25 deg/s) the sensor's wobble on the skin, driven by the
# forearm, still biases it by about 100 ms (docs/tutorials/motion-capture.md, "Set-up calibration")
MIN_ARM_SPEED_DEG_S = 15.0


@dataclass
class SetupCalibration:
    """Result of :func:`calibrate_setup`: the set-up block's values (``mounting_deg`` a rotation
    vector in degrees, ``time_offset_s``, ``band_offset_m``), each estimated one's posterior std
    (``std``, same units; per axis for the mounting) and whether the data determined it."""

    mounting_deg: np.ndarray
    time_offset_s: float
    band_offset_m: float
    carrying_angle_deg: float
    std: dict
    determined: dict  # name -> bool, for the estimated parameters
    frames: int
    window: tuple[float, float]
    rms_px: float  # over inliers (error < 3 loss scales)
    inliers: int
    converged: bool
    result: str
    steps: int
    prior: dict = field(default_factory=dict)  # the session's values the fit started from
    halves: list = field(default_factory=list)  # the estimates from each half of the window alone
    arm_speed_deg_s: float = float("nan")  # the upper arm's rms angular speed over the window

    @property
    def undetermined(self) -> list[str]:
        return [name for name, ok in self.determined.items() if not ok]

    def setup_values(self) -> dict:
        """The ``setup`` block's fields this calibration sets: the determined parameters' estimates,
        the undetermined ones' prior values (unchanged)."""
        out = {}
        for name, key, value in (
            ("mounting", "mounting_deg", [float(v) for v in self.mounting_deg]),
            ("time_offset", "time_offset_s", float(self.time_offset_s)),
            ("band_offset", "band_offset_m", float(self.band_offset_m)),
        ):
            if name in self.determined:
                prior = self.prior[key]
                out[key] = value if self.determined[name] else (np.asarray(prior, float).tolist())
        return out

    def to_json(self) -> dict:
        return {
            "method": "set-up calibration",
            "mounting_deg": [float(v) for v in self.mounting_deg],
            "time_offset_s": float(self.time_offset_s),
            "band_offset_m": float(self.band_offset_m),
            "carrying_angle_deg": float(self.carrying_angle_deg),
            "std": {k: (np.asarray(v).tolist()) for k, v in self.std.items()},
            "determined": dict(self.determined),
            "halves": self.halves,
            "arm_speed_deg_s": self.arm_speed_deg_s,
            "frames": self.frames,
            "window_s": [float(self.window[0]), float(self.window[1])],
            "rms_px": self.rms_px,
            "inliers": self.inliers,
            "converged": self.converged,
            "result": self.result,
            "steps": self.steps,
        }


_KEYS = {"mounting": "mounting_deg", "time_offset": "time_offset_s", "band_offset": "band_offset_m"}


class _SetupFit(PixelFit):
    """The set-up parameters named in ``free`` (the rest at the session's values, ``prior``) and a
    constant carrying angle (``carrying``, rad)."""

    imu_t: jax.Array  # (n,) s
    imu_R: jax.Array  # (n, 3, 3) the sensor's orientation as recorded (no set-up applied)
    cam_t: jax.Array  # (m,) s, the frames' stamps
    camera: PinholeCamera
    prior: dict  # name -> the session's value (rad rotation vector, s, m)
    prior_std: dict
    free: tuple = eqx.field(static=True)
    hand_cover: jax.Array | float = 0.0  # m: a tracker's pixels (models.arm.hand_cover_shift)

    def value(self, y, name):
        return y[name] if name in self.free else self.prior[name]

    def states(self, y, flexion=None):
        M = so3.exp(self.value(y, "mounting"))
        R = so3.interpolate(self.cam_t - self.value(y, "time_offset"), self.imu_t, self.imu_R) @ M.T
        a = self.frame_flexion(y) if flexion is None else flexion
        return {"orientation": R, "flexion": a, "forearm_deviation": jnp.broadcast_to(y["carrying"], a.shape)}

    def model(self, y) -> WristPixel:
        return WristPixel(
            camera=self.camera,
            geometry=self.geometry,
            noise=self.noise,
            band_offset=self.value(y, "band_offset"),
            hand_cover=self.hand_cover,
        )

    def priors(self, y):
        priors = [jnp.atleast_1d((y[n] - self.prior[n]) / self.prior_std[n]) for n in self.free]
        priors.append(jnp.atleast_1d(y["carrying"] / CARRYING_PRIOR_STD))
        return (jnp.concatenate(priors),)

    def free_values(self, y):
        """The free parameters, flattened in the order of ``free``."""
        return jnp.concatenate([jnp.atleast_1d(y[n]) for n in self.free])


@partial(jax.jit, static_argnums=1)
def _smoothed(R, half: int):
    """Each orientation replaced by the mean of the ``2 half + 1`` about it (on the tangent space
    at it): the sensor's sample-by-sample noise ripples the pixel cost in the clock offset."""
    n = R.shape[0]
    idx = jnp.clip(jnp.arange(n)[:, None] + jnp.arange(-half, half + 1)[None], 0, n - 1)
    d = so3.log(jnp.swapaxes(R, -1, -2)[:, None] @ R[idx])  # (n, 2 half + 1, 3)
    return R @ so3.exp(d.mean(1))


@eqx.filter_jit
def _profile(problem: _SetupFit, y, offsets) -> jax.Array:
    """The robust pixel cost at each clock offset in ``offsets`` (s), flexion per frame on a grid."""

    def cost(tau):
        v = dict(y, time_offset=tau)
        return jnp.sum(problem.robust_pixels(v, grid_flexion(problem, v)) ** 2)

    return jax.lax.map(cost, offsets)


def _clock_start(problem: _SetupFit, y, mean, std: float, step: float = 0.005):
    span = 3.0 * std
    offsets = mean + jnp.arange(-span, span + 0.5 * step, step, dtype=mean.dtype)
    return offsets[jnp.argmin(_profile(problem, y, offsets))]


def _fit(inputs, R_imu, frames, mean, free, options, knots=None):
    """The joint solve on the camera frames ``frames`` (a boolean mask; ``knots``: at least that
    many flexion knots): the problem, the solution and the solver's step count and result."""
    dtype = inputs.imu_R.dtype
    ft = np.asarray(inputs.cam_t, float)[frames]
    W = knot_basis(ft, options["knot_spacing_s"], knots)
    loss_scale = options["loss_scale"]
    problem = _SetupFit(
        uv=jnp.asarray(np.asarray(inputs.cam_uv)[frames], dtype),
        W=jnp.asarray(W, dtype),
        knot_h=jnp.asarray(options["knot_spacing_s"], dtype),
        geometry=inputs.geometry,
        noise=Robust(
            Cauchy(jnp.asarray(1e3 * loss_scale, dtype)),
            Isotropic(jnp.asarray(options["pixel_noise_px"], dtype)),
        ),
        accel_sigma=jnp.asarray(options["flexion_accel_rad_s2"], dtype),
        imu_t=inputs.imu_t,
        imu_R=R_imu,
        cam_t=jnp.asarray(ft, dtype),
        camera=inputs.camera,
        prior=mean,
        prior_std={k: jnp.asarray(v, dtype) for k, v in PRIOR_STD.items()},
        free=free,
        hand_cover=inputs.hand_cover,
    )
    y = {n: mean[n] for n in free}
    y.update(s=jnp.zeros(W.shape[1], dtype), carrying=jnp.zeros((), dtype))
    if "time_offset" in free:
        # The pixel cost has local minima in the clock offset (the sensor's noise, sample by
        # sample, even smoothed): a profile over a grid of offsets (flexion per frame on a grid,
        # the rest at the prior) picks the start, the joint solve refines it.
        y["time_offset"] = _clock_start(problem, y, mean["time_offset"], PRIOR_STD["time_offset"])
    tol = 1e-7 if dtype == jnp.float64 else 1e-4
    # a wide loss first (the session's set-up may put many frames far off), the flexion re-seeded
    # under the improved set-up (a frame's branch may change), then the requested loss
    return fit(problem, y, (1e3 * loss_scale, loss_scale, loss_scale), tol, options["max_steps"])


def _values(problem, y) -> dict:
    """The free parameters in the result's units (deg rotation vector, s, m)."""
    out = {}
    for name in problem.free:
        v = np.asarray(problem.value(y, name), float)
        out[name] = np.degrees(v) if name == "mounting" else float(v)
    return out


def calibrate_setup(
    inputs,
    prior: dict,
    params=PARAMETERS,
    window: tuple[float, float] | None = None,
    pixel_noise_px: float = 3.0,
    flexion_accel_rad_s2: float = 30.0,
    knot_spacing_s: float = 0.1,
    loss_scale: float = 2.0,
    max_steps: int = 300,
    smoothing_s: float = 0.1,
) -> SetupCalibration:
    """Estimate the set-up parameters ``params`` (a subset of :data:`PARAMETERS`) from the camera
    frames in ``window`` (s on the inputs' clock; default: all).

    ``inputs`` are a session's :class:`~estimator.fusion.inputs.FusionInputs` *as recorded*
    (``prepare(session, setup=False)``, but with the set-up's lengths in ``inputs.geometry``);
    ``prior`` holds the session's current values (``mounting_deg``, ``time_offset_s``,
    ``band_offset_m``), the start and the priors' means. Needs at least 100 tracked frames over
    :data:`MIN_SPAN_S` or more; the upper arm should move (the clock offset is seen through its
    motion) and the elbow flex over a range (the mounting's roll is seen through the flexion plane).

    A parameter is *determined* when its posterior std is at most :data:`DETERMINED_RATIO` of its
    prior's and the two halves of the window, fitted alone, agree on it within
    :data:`AGREEMENT` (or three combined stds, if larger); otherwise it keeps its prior."""
    unknown = [p for p in params if p not in PARAMETERS]
    if unknown:
        raise ValueError(f"unknown set-up parameter {unknown[0]!r}; choose from {', '.join(PARAMETERS)}")
    if not params:
        raise ValueError("no set-up parameter to estimate")
    t_cam = np.asarray(inputs.cam_t)
    valid = np.asarray(inputs.cam_valid) & np.isfinite(np.asarray(inputs.cam_uv)).all(1)
    imu_t = np.asarray(inputs.imu_t)
    valid &= (t_cam > imu_t[0] + 0.2) & (t_cam < imu_t[-1] - 0.2)  # room for the clock offset
    if window is not None:
        valid &= (t_cam >= window[0]) & (t_cam <= window[1])
    if valid.sum() < 100:
        raise ValueError(f"only {int(valid.sum())} tracked camera frames in the window; need at least 100")
    span = float(t_cam[valid][-1] - t_cam[valid][0])
    if span < MIN_SPAN_S:
        raise ValueError(
            f"the tracked frames in the window span {span:.1f} s; "
            f"need at least {MIN_SPAN_S:g} s of free exercise"
        )
    dtype = inputs.imu_R.dtype
    options = dict(
        pixel_noise_px=pixel_noise_px,
        flexion_accel_rad_s2=flexion_accel_rad_s2,
        knot_spacing_s=knot_spacing_s,
        loss_scale=loss_scale,
        max_steps=max_steps,
    )
    mean = {
        "mounting": jnp.asarray(np.radians(np.asarray(prior["mounting_deg"], float)), dtype),
        "time_offset": jnp.asarray(prior["time_offset_s"], dtype),
        "band_offset": jnp.asarray(prior["band_offset_m"], dtype),
    }
    free = tuple(p for p in PARAMETERS if p in params)
    half = int(round(0.5 * smoothing_s / float(np.median(np.diff(imu_t)))))
    R_imu = _smoothed(inputs.imu_R, half) if half > 0 else inputs.imu_R
    problem, y, steps, result = _fit(inputs, R_imu, valid, mean, free, options)
    ft_all = np.asarray(t_cam, float)[valid]
    err, inlier, rms = pixel_errors(problem, y, 3.0 * loss_scale * pixel_noise_px)
    sd = np.sqrt(np.maximum(np.diag(np.asarray(covariance(problem, y, problem.free_values))), 0.0))
    # the two halves of the frames, each alone, in one shape (as many frames and knots: one
    # compilation serves both; an odd middle frame is left out)
    idx = np.flatnonzero(valid)
    h = len(idx) // 2
    parts = (idx[:h], idx[-h:])
    t_all = np.asarray(t_cam, float)
    knots = max(knot_basis(t_all[part], knot_spacing_s).shape[1] for part in parts)
    halves = []
    for part in parts:
        mask = np.zeros_like(valid)
        mask[part] = True
        p_h, y_h, _, _ = _fit(inputs, R_imu, mask, mean, free, options, knots)
        sd_h = np.sqrt(np.maximum(np.diag(np.asarray(covariance(p_h, y_h, p_h.free_values))), 0.0))
        halves.append((_values(p_h, y_h), sd_h))
    # the clock offset is seen only through the upper arm's own motion: its rms angular speed
    # (over 0.1 s steps: sample to sample, the sensor's noise would pass for motion)
    R_w = np.asarray(so3.interpolate(np.arange(ft_all[0], ft_all[-1], 0.1), imu_t, R_imu))
    turn = np.asarray(so3.log(np.swapaxes(R_w[:-1], -1, -2) @ R_w[1:]))
    arm_speed = float(np.degrees(np.sqrt(np.mean(np.sum(turn**2, -1)))) / 0.1)
    std, determined, i = {}, {}, 0
    for name in free:
        k = 3 if name == "mounting" else 1
        s, s0, s1 = sd[i : i + k], halves[0][1][i : i + k], halves[1][1][i : i + k]
        i += k
        unit = np.degrees if name == "mounting" else (lambda v: v)
        gap = np.abs(np.atleast_1d(halves[0][0][name]) - np.atleast_1d(halves[1][0][name]))
        allowed = np.maximum(3.0 * unit(np.hypot(s0, s1)), AGREEMENT[name])
        determined[name] = bool(np.all(s <= DETERMINED_RATIO * PRIOR_STD[name]) and np.all(gap <= allowed))
        if name == "time_offset" and arm_speed < MIN_ARM_SPEED_DEG_S:
            determined[name] = False
        std[_KEYS[name]] = unit(s) if name == "mounting" else float(s[0])
    value = {n: np.asarray(problem.value(y, n), float) for n in PARAMETERS}
    ft = ft_all
    return SetupCalibration(
        mounting_deg=np.degrees(value["mounting"]),
        time_offset_s=float(value["time_offset"]),
        band_offset_m=float(value["band_offset"]),
        carrying_angle_deg=float(np.degrees(np.asarray(y["carrying"]))),
        std=std,
        determined=determined,
        frames=int(valid.sum()),
        window=(float(ft[0]), float(ft[-1])),
        rms_px=rms,
        inliers=int(inlier.sum()),
        converged=bool(result == optx.RESULTS.successful),
        result=result_text(result),
        steps=steps,
        prior={k: prior[k] for k in ("mounting_deg", "time_offset_s", "band_offset_m")},
        arm_speed_deg_s=arm_speed,
        halves=[{_KEYS[n]: np.asarray(v).tolist() for n, v in h[0].items()} for h in halves],
    )


def calibrate_session_setup(session, params=PARAMETERS, window=None, **options):
    """:func:`calibrate_setup` on a session (its current ``setup`` block, or the defaults, as the
    prior; ``window`` in s of the session's own clock) and the new ``setup`` block: the previous
    block with the determined parameters replaced, their posterior std under ``std`` and the fit's
    provenance under ``calibration``. A session that cannot be calibrated (too few tracked frames)
    raises ``SessionError`` naming the session."""
    from estimator.fusion.inputs import jax_tree_astype, prepare, setup_parts, time_origin
    from sensors.session import SessionError

    inputs = prepare(session, setup=False)
    geometry, _, _, _ = setup_parts(session)  # the set-up's lengths, if it has any
    inputs = eqx.tree_at(lambda v: v.geometry, inputs, jax_tree_astype(geometry, inputs.imu_R.dtype))
    origin = time_origin(session)
    win = None if window is None else (window[0] - origin, window[1] - origin)
    try:
        res = calibrate_setup(inputs, session.setup, params, win, **options)
    except ValueError as exc:
        raise SessionError(f"{session.path}: {exc}") from None
    res.window = (res.window[0] + origin, res.window[1] + origin)
    block = dict(session.meta.get("setup") or {})
    block.update(res.setup_values())
    fitted = {_KEYS[n]: np.asarray(res.std[_KEYS[n]]).tolist() for n, ok in res.determined.items() if ok}
    block["std"] = {**(block.get("std") or {}), **fitted}  # the written estimates' (a kept prior's stays)
    block["calibration"] = res.to_json()
    return res, block
