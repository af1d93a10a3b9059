"""The ``batch`` mode: the maximum a posteriori trajectory of a whole session, with optimistix.

Unknowns: the arm state at every event, as tangent offsets ``δ_k`` from a reference trajectory (the
RTS solution, which also starts the solve): ``x_k = x_ref,k ⊞ δ_k``. Residuals, all whitened:

- prior on the first state (the filter's initial mean and covariance);
- process: ``Q_k^{-1/2} (x_k+1 ⊟ f(x_k, dt_k))`` between consecutive events (the same process model
  as the filters);
- IMU orientation residuals and camera residuals (the ``pixel`` model, whatever camera model the
  RTS start used) at their events, the camera ones through a robust loss (``robust_loss``: Cauchy by
  default, or Huber; threshold ``robust_threshold`` standard deviations of the pixel noise), as the
  square-root-of-cost residual ``r sqrt(ρ(|r|²)) / |r|`` so that Gauss-Newton steps apply;
- the flexion limits as an exterior penalty: a hinge residual ``max(0, α - max, min - α) / 1 mrad``
  (zero inside the range, so it biases nothing there; a violation of 1 mrad costs as much as a
  one-sigma measurement), after which the final estimate is projected onto the limits. A bounded
  parameterisation was not used: the RTS start can sit exactly on a limit (the filters project
  onto it), where a saturating map has no gradient and Gauss-Newton steps out of it overshoot.

Each residual touches one state or two consecutive ones, so the Gauss-Newton matrix ``JᵀJ`` is
block tridiagonal. The solver is optimistix's Gauss-Newton family (:class:`optx.AbstractGaussNewton`
with its classical trust region, i.e. Levenberg-Marquardt), with a descent that knows this
structure: at every accepted point it forms the blocks of ``JᵀJ`` and ``Jᵀr`` from per-residual
Jacobians (``jax.jacfwd`` of the same residual functions, mapped over the events), and each
damped step ``(JᵀJ + λI) Δ = Jᵀr`` is a block Cholesky elimination over the states (a ``lax.scan``):
the cost per iteration is linear in session length. The same factorisation at the solution gives
the diagonal blocks of ``(JᵀJ)⁻¹``, the posterior covariance behind the ``*_std`` columns.
optimistix's result status is reported (``batch_status``), never hidden. The solve runs in float64
whatever the caller's precision (process residuals between events a few ms apart are stiff).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Float

from models.measurements import WristPixel
from models.robust import ROBUST_LOSSES, robust_sqrt

from .filters import RTSMode, camera_frame_result, initial_state
from .inputs import FusionInputs, jax_tree_astype
from .kalman import value_and_jacfwd
from .modes import register_mode
from .results import FusionResult

__all__ = [
    "BatchMode",
    "BlockTridiagonalLM",
    "BlockTridiagonalDampedNewton",
    "NormalBlocks",
    "block_tridiagonal_factor",
    "block_tridiagonal_solve",
    "block_tridiagonal_inverse_diagonal",
]

# --- Block-tridiagonal algebra ------------------------------------------------------------------


def block_tridiagonal_factor(D, U):
    """Block Cholesky elimination of the SPD block-tridiagonal matrix with diagonal blocks ``D``
    (N, n, n) and upper blocks ``U`` (N-1, n, n): the Cholesky factors ``L_m`` of the Schur
    complements ``C_0 = D_0``, ``C_m = D_m - U_m-1ᵀ C_m-1⁻¹ U_m-1``."""

    def fwd(C_prev, x):
        D_m, U_prev = x
        L_prev = jnp.linalg.cholesky(C_prev)
        X = jax.scipy.linalg.solve_triangular(L_prev, U_prev, lower=True)  # L⁻¹ U
        C = D_m - X.T @ X
        return 0.5 * (C + C.T), L_prev

    C_last, L_head = jax.lax.scan(fwd, D[0], (D[1:], U))
    return jnp.concatenate([L_head, jnp.linalg.cholesky(C_last)[None]])


def block_tridiagonal_solve(L, U, b):
    """Solve ``A x = b`` (``b``: (N, n)) given the factors ``L`` of :func:`block_tridiagonal_factor`
    and the upper blocks ``U``: a forward and a backward sweep."""

    def fwd(y_prev, x):
        L_prev, U_prev, b_m = x
        y = b_m - U_prev.T @ jax.scipy.linalg.cho_solve((L_prev, True), y_prev)
        return y, y_prev

    y_last, y_head = jax.lax.scan(fwd, b[0], (L[:-1], U, b[1:]))
    y = jnp.concatenate([y_head, y_last[None]])

    def bwd(x_next, xs):
        L_m, U_m, y_m = xs
        x = jax.scipy.linalg.cho_solve((L_m, True), y_m - U_m @ x_next)
        return x, x

    x_last = jax.scipy.linalg.cho_solve((L[-1], True), y[-1])
    _, x_head = jax.lax.scan(bwd, x_last, (L[:-1], U, y[:-1]), reverse=True)
    return jnp.concatenate([x_head, x_last[None]])


def block_tridiagonal_inverse_diagonal(L, U):
    """Diagonal blocks of ``A⁻¹``: ``S_N-1 = C_N-1⁻¹``, ``S_m = C_m⁻¹ + G_m S_m+1 G_mᵀ`` with
    ``G_m = C_m⁻¹ U_m`` (the backward recursion of an RTS smoother)."""
    n = L.shape[-1]
    eye = jnp.eye(n, dtype=L.dtype)
    Cinv = jax.vmap(lambda l: jax.scipy.linalg.cho_solve((l, True), eye))(L)

    def bwd(S_next, xs):
        Ci, U_m = xs
        G = Ci @ U_m
        S = Ci + G @ S_next @ G.T
        S = 0.5 * (S + S.T)
        return S, S

    _, S_head = jax.lax.scan(bwd, Cinv[-1], (Cinv[:-1], U), reverse=True)
    return jnp.concatenate([S_head, Cinv[-1:]])


class NormalBlocks(eqx.Module):
    """``JᵀJ`` as diagonal blocks ``D`` (N, n, n) and upper blocks ``U`` (N-1, n, n), and ``Jᵀr``."""

    D: Float[Array, "N n n"]
    U: Float[Array, "N-1 n n"]
    g: Float[Array, "N n"]


# --- The optimistix solver ------------------------------------------------------------------------


class _DescentState(eqx.Module):
    blocks: NormalBlocks


class BlockTridiagonalDampedNewton(optx.AbstractDescent):
    """The damped Newton (Levenberg-Marquardt) descent of optimistix, for problems whose unknowns are
    a chain of states (N, n) with residuals coupling consecutive states only.

    ``normal_blocks(y)`` gives the blocks of ``JᵀJ`` and ``Jᵀr`` at ``y`` (:class:`NormalBlocks`);
    each step solves ``(JᵀJ + λ I) Δ = Jᵀr`` with ``λ = 1 / step_size`` (optimistix's convention,
    the step size being the trust region's) by block Cholesky elimination, linear in N. A
    factorisation that breaks down (a non-finite step) is reported as
    optimistix's ``singular`` result."""

    normal_blocks: Callable[[Any], NormalBlocks]

    def init(self, y, f_info_struct):
        del f_info_struct
        N, n = y.shape
        z = jnp.zeros((N, n, n), y.dtype)
        return _DescentState(NormalBlocks(z, z[:-1], jnp.zeros_like(y)))

    def query(self, y, f_info, state):
        del f_info, state
        return _DescentState(self.normal_blocks(y))

    def step(self, step_size, state):
        blocks = state.blocks
        ok = step_size > jnp.finfo(step_size.dtype).eps
        lam = jnp.where(ok, 1.0 / jnp.where(ok, step_size, 1.0), 1e30)
        D = blocks.D + lam * jnp.eye(blocks.D.shape[-1], dtype=blocks.D.dtype)
        x = block_tridiagonal_solve(block_tridiagonal_factor(D, blocks.U), blocks.U, blocks.g)
        finite = jnp.all(jnp.isfinite(x))
        result = optx.RESULTS.where(finite, optx.RESULTS.successful, optx.RESULTS.singular)
        return -jnp.where(finite, x, 0.0), result


class BlockTridiagonalLM(optx.AbstractGaussNewton):
    """Levenberg-Marquardt (optimistix's Gauss-Newton iteration and classical trust region) with the
    block-tridiagonal damped Newton descent above."""

    rtol: float
    atol: float
    descent: BlockTridiagonalDampedNewton
    norm: Callable = optx.max_norm
    search: optx.ClassicalTrustRegion = optx.ClassicalTrustRegion()
    verbose: Callable = eqx.field(static=True, default=lambda **kw: None)


# --- The session problem -------------------------------------------------------------------------


def _map_events(f, *xs):
    """``vmap(f)`` over the leading (event) axis, in chunks that stay in cache (a third faster
    than one vmap over a 10-minute session)."""
    return jax.lax.map(lambda a: f(*a), xs, batch_size=_CHUNK)


_CHUNK = 2048


class _Problem(eqx.Module):
    """The whole-session least-squares problem (see the module docstring); ``delta``: (N, n)."""

    system: Any
    camera: WristPixel
    events: Any
    x_ref: Any
    x0: Any
    P0_chol: jax.Array
    Wq: jax.Array  # (N-1, n, n) inverse Cholesky factors of the process noise of each step
    robust_threshold: float
    limit_scale: float
    robust_loss: str = eqx.field(static=True, default="cauchy")

    def prior(self, d0):
        space = self.system.space
        x = space.boxplus(jax.tree_util.tree_map(lambda a: a[0], self.x_ref), d0)
        return jax.scipy.linalg.solve_triangular(self.P0_chol, space.boxminus(x, self.x0), lower=True)

    def process(self, da, db, xa_ref, xb_ref, W, dt):
        space = self.system.space
        xa, xb = space.boxplus(xa_ref, da), space.boxplus(xb_ref, db)
        return W @ space.boxminus(xb, self.system.process.predict(space, xa, dt))

    def measurement(self, d, x_ref, z_imu, z_cam, kind, valid):
        space = self.system.space
        imu = self.system.measurements[0]
        x = space.boxplus(x_ref, d)
        ri = imu.residual(space, x, z_imu) / imu.sigma
        rc = robust_sqrt(
            self.camera.residual(space, x, z_cam) / self.camera.sigma_px,
            self.robust_threshold,
            self.robust_loss,
        )
        g = space.geometry
        a = x.v[0]
        rl = (jax.nn.relu(a - g.flexion_max) + jax.nn.relu(g.flexion_min - a)) / self.limit_scale
        return jnp.concatenate([ri * ((kind == 0) & valid), rc * ((kind == 1) & valid), rl[None]])

    def _pairs(self):
        take = lambda sl: jax.tree_util.tree_map(lambda a: a[sl], self.x_ref)  # noqa: E731
        t = self.events.t
        return take(slice(None, -1)), take(slice(1, None)), self.Wq, t[1:] - t[:-1]

    def _meas_args(self):
        ev = self.events
        return self.x_ref, ev.z[0], ev.z[1], ev.kind, ev.valid

    def residuals(self, delta, _=None):
        xa, xb, W, dt = self._pairs()
        r_proc = jax.vmap(self.process)(delta[:-1], delta[1:], xa, xb, W, dt)
        r_meas = jax.vmap(self.measurement)(delta, *self._meas_args())
        return self.prior(delta[0]), r_proc, r_meas

    def normal_blocks(self, delta) -> NormalBlocks:
        J0, r0 = value_and_jacfwd(self.prior)(delta[0])
        xa, xb, W, dt = self._pairs()
        jac_process = value_and_jacfwd(self.process, (0, 1))
        (Ja, Jb), rp = _map_events(jac_process, delta[:-1], delta[1:], xa, xb, W, dt)
        Jm, rm = _map_events(value_and_jacfwd(self.measurement), delta, *self._meas_args())
        tt = lambda A, B: jnp.einsum("...ri,...rj->...ij", A, B)  # noqa: E731
        tv = lambda A, r: jnp.einsum("...ri,...r->...i", A, r)  # noqa: E731
        D = tt(Jm, Jm).at[:-1].add(tt(Ja, Ja)).at[1:].add(tt(Jb, Jb)).at[0].add(tt(J0, J0))
        g = tv(Jm, rm).at[:-1].add(tv(Ja, rp)).at[1:].add(tv(Jb, rp)).at[0].add(tv(J0, r0))
        return NormalBlocks(0.5 * (D + jnp.swapaxes(D, 1, 2)), tt(Ja, Jb), g)


@eqx.filter_jit
def _solve(problem: _Problem, rtol, atol, max_steps: int):
    n_states = problem.events.t.shape[0]
    dim = problem.system.space.dim
    delta0 = jnp.zeros((n_states, dim), problem.P0_chol.dtype)
    solver = BlockTridiagonalLM(rtol, atol, descent=BlockTridiagonalDampedNewton(problem.normal_blocks))
    sol = optx.least_squares(problem.residuals, solver, delta0, max_steps=max_steps, throw=False)
    blocks = problem.normal_blocks(sol.value)
    covs = block_tridiagonal_inverse_diagonal(block_tridiagonal_factor(blocks.D, blocks.U), blocks.U)
    space = problem.system.space
    means = jax.vmap(space.constrain)(jax.vmap(space.boxplus)(problem.x_ref, sol.value))
    cost = sum(jnp.sum(r**2) for r in problem.residuals(sol.value))
    return means, covs, sol.result, sol.stats["num_steps"], cost


@jax.jit
def _process_whitening(system, dt):
    space = system.space

    def one(dt):
        Q = system.process.noise(space, dt) + 1e-12 * jnp.eye(space.dim, dtype=dt.dtype)
        L = jnp.linalg.cholesky(Q)
        return jax.scipy.linalg.solve_triangular(L, jnp.eye(space.dim, dtype=dt.dtype), lower=True)

    return jax.vmap(one)(dt)


@register_mode
@dataclass(frozen=True)
class BatchMode(RTSMode):
    """Maximum a posteriori trajectory of the whole session (offline), started from ``rts``."""

    name: ClassVar[str] = "batch"
    vectorised: ClassVar[bool] = False  # one session at a time in replay_many
    max_steps: int = 50
    rtol: float = 1e-3  # optimistix's Cauchy termination: every state moves less than
    atol: float = 1e-5  # atol + rtol |δ| (rad, m, rad/s) and every residual less than atol + rtol |r|
    robust_loss: str = "cauchy"
    robust_threshold: float = 3.0  # in standard deviations of the pixel noise

    def __post_init__(self):
        super().__post_init__()
        if self.robust_loss not in ROBUST_LOSSES:
            raise ValueError(f"robust_loss {self.robust_loss!r}: expected one of {', '.join(ROBUST_LOSSES)}")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {self.max_steps}")

    def problem(self, inputs: FusionInputs):
        """The RTS start and the least-squares problem: ``(system, filter result, camera event
        indices, problem)``."""
        system, events, res, sm, cam_index = self.smooth(inputs)
        x0, P0, _ = initial_state(inputs, system, self)
        t = events.t
        problem = _Problem(
            system,
            WristPixel(inputs.camera, self.pixel_noise_px),
            events,
            sm.smoothed_means,
            x0,
            jnp.linalg.cholesky(P0),
            _process_whitening(system, t[1:] - t[:-1]),
            self.robust_threshold,
            1e-3,
            self.robust_loss,
        )
        return system, res, cam_index, problem

    def run(self, inputs: FusionInputs) -> FusionResult:
        with jax.enable_x64(True):
            return self._run64(jax_tree_astype(inputs, jnp.float64))

    def _run64(self, inputs: FusionInputs) -> FusionResult:
        system, res, cam_index, problem = self.problem(inputs)
        dtype = problem.P0_chol.dtype
        tol = jnp.asarray(self.rtol, dtype), jnp.asarray(self.atol, dtype)  # traced: no recompiling
        means, covs, result, steps, cost = _solve(problem, *tol, self.max_steps)
        diagnostics = self._diagnostics(res, cam_index)
        diagnostics["batch_status"] = (
            "successful" if result == optx.RESULTS.successful else str(optx.RESULTS[result]).strip()
        )
        diagnostics["batch_steps"] = int(steps)
        diagnostics["batch_cost"] = float(cost)
        return camera_frame_result(system, means, covs, cam_index, np.asarray(inputs.cam_t), diagnostics)
