"""The calibrations' one least-squares problem: the arm's wrist pixel under unknown set-up or pose.

Both calibrations (:mod:`estimator.calibrate.selfcal`, the camera's pose; :mod:`estimator.calibrate.setup`,
the sensor's mounting, the camera's clock, the band's offset) fit the same thing: the tracked wrist
pixels of a stretch of camera frames, through the fusion modes' own measurement model
(``models.measurements.WristPixel`` and its noise object), with the elbow's flexion at every frame
as a piecewise-linear curve of knots (:func:`knot_basis`) under a weak angular-acceleration prior.
What differs is which quantities are unknown and how they enter the arm's state or the camera:
a subclass of :class:`PixelFit` says that in :meth:`PixelFit.states` and :meth:`PixelFit.model`,
and adds Gaussian priors (:meth:`PixelFit.priors`) where it has them. The rest is shared:

- the residuals: the pixel errors whitened and made robust by the noise object, per pixel axis
  (``Robust(Cauchy, Isotropic)``'s square-root cost, so Levenberg–Marquardt sees a plain
  least-squares problem and a few outlier pixels barely pull), the flexion smoothness prior, the
  priors;
- the start of the flexion (a 1° grid per frame, :func:`grid_flexion`, then the knots nearest it);
- the solve, :func:`fit`: optimistix's Levenberg–Marquardt in a continuation over the robust loss'
  scale (a wide loss first, where a poor start makes many frames look like outliers; the flexion
  re-seeded under the improved unknowns, since a frame's ray-sphere branch may change);
- the posterior covariance at the solution, :func:`covariance`.

The unknowns are global (a pose, a clock offset) and couple every frame, so the whole-session
solver's block-tridiagonal descent (:mod:`estimator.core.batch`) does not apply: the problems are
small (tens of knots and a few parameters) and optimistix's dense Levenberg–Marquardt solves them.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax
import jax.flatten_util
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from models.arm import ArmGeometry
from models.measurements import WristPixel
from models.noise import Robust
from models.state import arm_space

__all__ = [
    "PixelFit",
    "knot_basis",
    "knot_logits",
    "grid_flexion",
    "solve",
    "fit",
    "covariance",
    "pixel_errors",
    "result_text",
]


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


class PixelFit(eqx.Module):
    """The wrist pixels of ``m`` camera frames under unknowns ``y`` (a dict of arrays; ``y["s"]``
    the flexion knots' unconstrained parameters, the rest the subclass's).

    The flexion is bounded by parameterisation, ``α = lo + (hi - lo) sigmoid(s)`` with the
    geometry's flexion limits, and interpolated to the frames by ``W``; its angular acceleration
    between knots has a white-noise prior of ``accel_sigma`` (rad/s², per √s)."""

    uv: jax.Array  # (m, 2) the tracked pixels (px)
    W: jax.Array  # (m, knots) the flexion knots' weights at the frames
    knot_h: jax.Array  # the knot spacing (s)
    geometry: ArmGeometry
    noise: Robust  # of one pixel coordinate
    accel_sigma: jax.Array

    @abc.abstractmethod
    def states(self, y, flexion=None) -> dict:
        """The arm state at every frame (``orientation`` (m, 3, 3), ``flexion`` (m,), ...); with
        ``flexion`` given (rad, per frame), that flexion instead of the knots'."""

    @abc.abstractmethod
    def model(self, y) -> WristPixel:
        """The pixel model under the unknowns ``y``."""

    def priors(self, y) -> tuple[jax.Array, ...]:
        """Whitened prior residuals on the subclass's unknowns (none by default)."""
        return ()

    def flexion(self, s):
        lo, hi = self.geometry.flexion_min, self.geometry.flexion_max
        return lo + (hi - lo) * jax.nn.sigmoid(s)

    def frame_flexion(self, y):
        """The flexion at the frames (rad)."""
        return self.W @ self.flexion(y["s"])

    def pixels(self, y, flexion=None):
        """The predicted wrist pixels ``(m, 2)``."""
        model, space = self.model(y), arm_space(None)
        return jax.vmap(lambda x: model.predict(space, x))(self.states(y, flexion))

    def robust_pixels(self, y, flexion=None):
        """The whitened, robust pixel residuals ``(m, 2)`` (the noise object's, per axis)."""
        model, space = self.model(y), arm_space(None)
        r = jax.vmap(lambda x, z: model.residual(space, x, z))(self.states(y, flexion), self.uv)
        return jax.vmap(jax.vmap(lambda e: model.noise.sqrt_cost(e[None])[0]))(r)

    def smoothness(self, y):
        """The flexion knots' second differences, whitened by the acceleration prior."""
        a = self.flexion(y["s"])
        acc = (a[2:] - 2.0 * a[1:-1] + a[:-2]) / self.knot_h**2
        return acc * jnp.sqrt(self.knot_h) / self.accel_sigma

    def __call__(self, y, args):
        return self.robust_pixels(y), self.smoothness(y), *self.priors(y)


@eqx.filter_jit
def grid_flexion(problem: PixelFit, y) -> jax.Array:
    """Per-frame flexion (rad) with the smallest pixel error under the unknowns ``y``, on a 1°
    grid over the flexion range (it picks a ray–sphere branch per frame; the joint solve refines it)."""
    geom = problem.geometry
    grid = jnp.linspace(geom.flexion_min, geom.flexion_max, 150)
    m = problem.uv.shape[0]
    px = jax.vmap(lambda a: problem.pixels(y, jnp.full((m,), a, problem.uv.dtype)))(grid)
    return grid[jnp.argmin(jnp.sum((px - problem.uv[None]) ** 2, -1), axis=0)]


@eqx.filter_jit
def solve(problem: PixelFit, y0, rtol, atol, max_steps: int):
    """optimistix's Levenberg–Marquardt from ``y0``; the result code is returned, never thrown."""
    solver = optx.LevenbergMarquardt(rtol=rtol, atol=atol)
    return optx.least_squares(problem, solver, y0, max_steps=max_steps, throw=False)


def fit(problem: PixelFit, y, loss_scales, tol: float, max_steps: int):
    """Solve ``problem`` from ``y`` in a continuation over the robust loss' scales ``loss_scales``
    (px, one solve each, the flexion re-seeded on the grid before each): the final problem (at the
    last scale), the solution, the total step count and the last solve's result."""
    dtype = problem.uv.dtype
    W = np.asarray(problem.W)
    lo, hi = float(problem.geometry.flexion_min), float(problem.geometry.flexion_max)
    steps, result = 0, None
    for scale in loss_scales:
        problem = eqx.tree_at(lambda p: p.noise.loss.threshold, problem, jnp.asarray(scale, dtype))
        frame_alpha = np.asarray(grid_flexion(problem, y))
        y = dict(y, s=jnp.asarray(knot_logits(W, frame_alpha, lo, hi), dtype))
        sol = solve(problem, y, tol, tol, max_steps)
        y, result = sol.value, sol.result
        steps += int(sol.stats["num_steps"])
    return problem, y, steps, result


@eqx.filter_jit
def covariance(problem: PixelFit, y, quantities):
    """The posterior covariance of ``quantities(y)`` (a vector) at the solution ``y``:
    ``G (JᵀJ)⁻¹ Gᵀ`` of the whitened residuals, priors included, with every other unknown
    marginalised (``G`` the Jacobian of the quantities); the pixel part scaled by its mean square
    per degree of freedom where that exceeds 1 (so the spread is the data's when the data is worse
    than the assumed noise, and never below what the assumed noise gives)."""
    flat, unravel = jax.flatten_util.ravel_pytree(y)

    def pixel_and_rest(f):
        robust, *rest = problem(unravel(f), None)
        return robust.ravel(), jnp.concatenate([jnp.ravel(r) for r in rest])

    (rp, _), (Jp, Jr) = pixel_and_rest(flat), jax.jacfwd(pixel_and_rest)(flat)
    s2 = jnp.maximum(rp @ rp / jnp.maximum(rp.size - flat.size, 1), 1.0)
    H = Jp.T @ Jp / s2 + Jr.T @ Jr + 1e-12 * jnp.eye(flat.size, dtype=flat.dtype)
    G = jax.jacfwd(lambda f: quantities(unravel(f)))(flat)
    return G @ jnp.linalg.solve(H, G.T)


def pixel_errors(problem: PixelFit, y, inlier_px: float):
    """Each frame's reprojection error (px) at ``y``, which frames are inliers (error under
    ``inlier_px``), and the inliers' rms (nan where there are none)."""
    err = np.linalg.norm(np.asarray(problem.pixels(y)) - np.asarray(problem.uv), axis=1)
    inlier = err < inlier_px
    rms = float(np.sqrt(np.mean(err[inlier] ** 2))) if inlier.any() else float("nan")
    return err, inlier, rms


def result_text(result) -> str:
    """optimistix's result as the calibrations report it: ``"successful"`` or its message."""
    return "successful" if result == optx.RESULTS.successful else str(optx.RESULTS[result])
