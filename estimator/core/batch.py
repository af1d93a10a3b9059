"""The maximum a posteriori trajectory of a whole session, with optimistix (the ``batch`` mode's
solver, :mod:`estimator.modes.batch`).

Generic over any :class:`~estimator.core.kalman.System` (state space, process model, measurement models):
the unknowns are the state at every event, as tangent offsets ``δ_k`` from a reference trajectory
(the RTS solution, which also starts the solve): ``x_k = x_ref,k ⊞ δ_k``. Residuals, all weighed by
noise objects (``models.noise``):

- prior on the first state (the filter's initial mean and covariance, a :class:`Full` noise);
- process: ``x_k+1 ⊟ f(x_k, dt_k)`` between consecutive events, whitened by ``Q_k`` (the same
  process model as the filters);
- every measurement at its event, prepared at the reference trajectory (``model.prepare``: the
  pixel model as it is, the ray-sphere pseudo-measurement built at the RTS estimate) and weighed by
  the prepared noise's ``sqrt_cost``: a ``Robust`` noise (the arm ``batch`` mode's camera default:
  Cauchy at 3 standard deviations; ``robust_loss``/``robust_threshold``) gives the square-root-of-
  cost residual ``r sqrt(ρ(|r|²)) / |r|``, so that Gauss-Newton steps apply;
- the state space's constraints as an exterior penalty (``space.penalty``; the flexion limits: a
  hinge residual ``max(0, α - max, min - α) / 1 mrad``, zero inside the range, so it biases nothing
  there; a violation of 1 mrad costs as much as a one-sigma measurement), after which the final
  estimate is projected onto the limits (``space.constrain``). A bounded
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
Events padded to a bucket length (:func:`map_problem`'s ``n_events``) leave the solution at the real
events as it is, so that sessions of different lengths share the compiled solver.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, Bool, Float, PyTree

from estimator.core.kalman import EKF, Events, System, run_filter, value_and_jacfwd
from estimator.core.smoother import rts_smoother
from estimator.core.stored import stored_jit
from models.measurements import Prepared
from models.noise import Full

__all__ = [
    "MapProblem",
    "MapResult",
    "map_problem",
    "solve_map",
    "map_trajectory",
    "BlockTridiagonalLM",
    "BlockTridiagonalDampedNewton",
    "NormalBlocks",
    "block_tridiagonal_factor",
    "block_tridiagonal_solve",
    "block_tridiagonal_inverse_diagonal",
]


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
    """``vmap(f)`` over the leading (event) axis, in chunks that stay in cache (see docs/guide/offline.md,
    batch-mode timings)."""
    return jax.lax.map(lambda a: f(*a), xs, batch_size=_CHUNK)


_CHUNK = 2048


class MapProblem(eqx.Module):
    """The whole-session least-squares problem of any :class:`~estimator.core.kalman.System` (see the
    module docstring); unknowns ``delta`` (N, n), tangent offsets from ``x_ref``.

    ``prepared[k]`` holds measurement kind ``k``'s :class:`models.measurements.Prepared` at every
    event (stacked), made at the reference trajectory: each residual is weighed by its prepared
    noise object's ``sqrt_cost`` (a robust noise gives a robust cost), so any measurement model
    works here as in the filters."""

    system: System
    events: Events
    x_ref: PyTree
    prepared: tuple[Prepared, ...]
    prior_mean: PyTree
    prior_noise: Full
    process_noise: Full  # stacked over the N-1 steps
    real: Bool[Array, " N"]  # False at the padding after the last real event (see map_problem)

    def prior(self, d0):
        space = self.system.space
        x = space.boxplus(jax.tree_util.tree_map(lambda a: a[0], self.x_ref), d0)
        return self.prior_noise.sqrt_cost(space.boxminus(x, self.prior_mean))

    def process(self, da, db, xa_ref, xb_ref, noise, dt, real_b):
        space = self.system.space
        xa, xb = space.boxplus(xa_ref, da), space.boxplus(xb_ref, db)
        r = noise.sqrt_cost(space.boxminus(xb, self.system.process.predict(space, xa, dt)))
        return jnp.where(real_b, r, 0.0)

    def padding(self, delta):
        """A padded state's own residual, its offset (unit weight; zero at the real states)."""
        return jnp.where(self.real[:, None], 0.0, delta)

    def measurement(self, d, x_ref, prepared, kind, valid, real):
        space = self.system.space
        x = space.boxplus(x_ref, d)
        parts = []
        for k, model in enumerate(self.system.measurements):
            prep = prepared[k]
            r = prep.noise.sqrt_cost(model.difference(prep.z, model.predict(space, x)))
            parts.append(jnp.where((kind == k) & valid & prep.ok, r, 0.0))
        parts.append(jnp.where(real, space.penalty(x), 0.0))
        return jnp.concatenate(parts)

    def _pairs(self):
        take = lambda sl: jax.tree_util.tree_map(lambda a: a[sl], self.x_ref)  # noqa: E731
        t = self.events.t
        return take(slice(None, -1)), take(slice(1, None)), self.process_noise, t[1:] - t[:-1], self.real[1:]

    def _meas_args(self):
        ev = self.events
        return self.x_ref, self.prepared, ev.kind, ev.valid, self.real

    def residuals(self, delta, _=None):
        xa, xb, W, dt, real_b = self._pairs()
        r_proc = jax.vmap(self.process)(delta[:-1], delta[1:], xa, xb, W, dt, real_b)
        r_meas = jax.vmap(self.measurement)(delta, *self._meas_args())
        return self.prior(delta[0]), r_proc, r_meas, self.padding(delta)

    def normal_blocks(self, delta) -> NormalBlocks:
        J0, r0 = value_and_jacfwd(self.prior)(delta[0])
        xa, xb, W, dt, real_b = self._pairs()
        jac_process = value_and_jacfwd(self.process, (0, 1))
        (Ja, Jb), rp = _map_events(jac_process, delta[:-1], delta[1:], xa, xb, W, dt, real_b)
        Jm, rm = _map_events(value_and_jacfwd(self.measurement), delta, *self._meas_args())
        tt = lambda A, B: jnp.einsum("...ri,...rj->...ij", A, B)  # noqa: E731
        tv = lambda A, r: jnp.einsum("...ri,...r->...i", A, r)  # noqa: E731
        D = tt(Jm, Jm).at[:-1].add(tt(Ja, Ja)).at[1:].add(tt(Jb, Jb)).at[0].add(tt(J0, J0))
        g = tv(Jm, rm).at[:-1].add(tv(Ja, rp)).at[1:].add(tv(Jb, rp)).at[0].add(tv(J0, r0))
        pad = (~self.real).astype(delta.dtype)  # the padding residual's Jacobian is the identity
        D = D + pad[:, None, None] * jnp.eye(delta.shape[1], dtype=delta.dtype)
        g = g + self.padding(delta)
        return NormalBlocks(0.5 * (D + jnp.swapaxes(D, 1, 2)), tt(Ja, Jb), g)


class MapResult(eqx.Module):
    """The MAP trajectory (one state per event, constraints projected), the diagonal blocks of the
    Gauss-Newton posterior covariance, optimistix's result, its step count and the final cost."""

    means: PyTree
    covariances: Float[Array, "N n n"]
    result: optx.RESULTS
    steps: Array
    cost: Array


@stored_jit
def _solve(problem: MapProblem, rtol, atol, max_steps: int) -> MapResult:
    n_states = problem.events.t.shape[0]
    dim = problem.system.space.dim
    delta0 = jnp.zeros((n_states, dim), problem.events.t.dtype)
    solver = BlockTridiagonalLM(rtol, atol, descent=BlockTridiagonalDampedNewton(problem.normal_blocks))
    sol = optx.least_squares(problem.residuals, solver, delta0, max_steps=max_steps, throw=False)
    blocks, residuals = _at_solution(sol)
    covs = block_tridiagonal_inverse_diagonal(block_tridiagonal_factor(blocks.D, blocks.U), blocks.U)
    space = problem.system.space
    means = jax.vmap(space.constrain)(jax.vmap(space.boxplus)(problem.x_ref, sol.value))
    cost = sum(jnp.sum(r**2) for r in residuals)
    return MapResult(means, covs, sol.result, sol.stats["num_steps"], cost)


def _at_solution(sol) -> tuple[NormalBlocks, Any]:
    """The normal-equation blocks and the residuals at ``sol.value``, as the solver's last state
    holds them: the descent queries the blocks at every accepted point and the solution is the last
    accepted one, so evaluating them again would only compile a second copy of the per-event
    Jacobians (1.2 s of a cold ``batch`` replay's 6.4 s compile of this program; the same means,
    covariances and cost, tests/estimator/core/test_batch.py)."""
    return sol.state.descent_state.blocks, sol.state.f_info.residual


def map_problem(
    system: System, events: Events, x0, P0, t0, x_ref, P_ref, n_events: int | None = None
) -> MapProblem:
    """The least-squares problem of ``system`` over ``events``: prior ``N(x0, P0)`` at time ``t0``
    (predicted to the first event, as the filters do), the process model between events, every
    measurement prepared at the reference trajectory ``(x_ref, P_ref)`` (one state and covariance
    per event, e.g. the RTS smoother's).

    ``n_events``: how many of ``events`` are real, the rest being the masked padding of
    :func:`estimator.core.kalman.pad_events` (None: all). A padded state has no process residual
    to the one before (the process model's noise over its ``dt = 0`` is nothing: an infinitely
    stiff tie) and no constraint penalty; its only residual is its own
    offset (unit weight), so it stays at its reference, coupled to no other state: the solution and
    covariances at the real events are those of the unpadded problem, and sessions of lengths in
    one bucket share the compiled solver."""
    n = int(events.t.shape[0])
    n_events = n if n_events is None else int(n_events)
    if not 1 <= n_events <= n:
        raise ValueError(f"n_events {n_events}: expected 1 to {n} (the events given)")
    real = jax.device_put(np.arange(n) < n_events)  # from the host: jnp.asarray compiles per shape
    return _map_problem(system, events, x0, P0, t0, x_ref, P_ref, real)


@stored_jit
def _map_problem(system: System, events: Events, x0, P0, t0, x_ref, P_ref, real) -> MapProblem:
    space = system.space
    t = events.t
    x0, P0 = EKF().predict(system, x0, jnp.asarray(P0, t.dtype), jnp.maximum(t[0] - t0, 0.0))
    dt = t[1:] - t[:-1]
    jitter = 1e-12 * jnp.eye(space.dim, dtype=t.dtype)
    unit = jnp.eye(space.dim, dtype=t.dtype)  # the padding's steps have no process residual (below)

    def step_noise(d, is_real):
        return Full.from_covariance(jnp.where(is_real, system.process.noise(space, d) + jitter, unit))

    process_noise = jax.vmap(step_noise)(dt, real[1:])

    def prepare_all(x, P, z):
        prepared = tuple(m.prepare(space, x, P, z[k]) for k, m in enumerate(system.measurements))
        return jax.tree_util.tree_map(jnp.asarray, prepared)  # every leaf gets the event axis

    prepared = jax.vmap(prepare_all)(x_ref, P_ref, events.z)
    return MapProblem(system, events, x_ref, prepared, x0, Full.from_covariance(P0), process_noise, real)


def solve_map(problem: MapProblem, rtol=1e-3, atol=1e-5, max_steps: int = 50) -> MapResult:
    """Solve a :class:`MapProblem` (optimistix Levenberg-Marquardt with the block-tridiagonal
    descent). ``rtol``/``atol``: optimistix's Cauchy termination on the step and the residuals."""
    dtype = problem.events.t.dtype
    return _solve(problem, jnp.asarray(rtol, dtype), jnp.asarray(atol, dtype), max_steps)


def map_trajectory(system: System, events: Events, x0, P0, t0, filt=None, **solver) -> MapResult:
    """The MAP trajectory of any system: its filter (``EKF()`` by default) and RTS smoother give
    the start and the linearisation point, then :func:`solve_map`. Use float64 (the process
    residuals between events a few ms apart are stiff)."""
    filt = EKF() if filt is None else filt
    res = run_filter(filt, system, events, x0, P0, t0)
    sm = rts_smoother(filt, system, events, res)
    problem = map_problem(system, events, x0, P0, t0, sm.smoothed_means, sm.smoothed_covariances)
    return solve_map(problem, **solver)
