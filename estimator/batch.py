"""The ``batch`` mode: the maximum a posteriori trajectory of a whole session, with optimistix.

Unknowns: the arm state at every event, as tangent offsets ``δ_k`` from a reference trajectory (the
RTS solution, which also starts the solve): ``x_k = x_ref,k ⊞ δ_k``. Residuals, all whitened:

- prior on the first state (the filter's initial mean and covariance);
- process: ``Q_k^{-1/2} (x_k+1 ⊟ f(x_k, dt_k))`` between consecutive events;
- IMU orientation residuals and camera residuals (the ``pixel`` model) at their events, the camera
  ones through a robust loss (``robust_loss``: Cauchy by default, or Huber; threshold
  ``robust_threshold`` standard deviations), as the square-root-of-cost residual
  ``r sqrt(ρ(|r|²)) / |r|`` so that Gauss-Newton steps apply;
- the flexion limits as an exterior penalty (a hinge residual ``max(0, α - max, min - α) / 1 mrad``),
  then the final estimate is projected onto the limits.

Each residual touches one state or two consecutive ones, so the Gauss-Newton matrix ``JᵀJ`` is block
tridiagonal. :class:`BlockTridiagonalSolver` is a lineax solver that extracts its blocks with
3n Jacobian-vector probes (the states coloured k mod 3 never share a block row) and solves by block
Cholesky elimination over the states, so the cost per iteration is linear in session length. The
same factorisation gives the diagonal blocks of ``(JᵀJ)⁻¹``, the posterior covariance behind the
``*_std`` columns. The solve is Levenberg-Marquardt from optimistix; its result status is reported
(``batch_status``), never hidden. The solve runs in float64 whatever the caller's precision.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .filters import RTSMode, camera_frame_result, initial_state
from .inputs import FusionInputs, jax_tree_astype
from .modes import register_mode
from .results import FusionResult

__all__ = ["BlockTridiagonalSolver", "block_tridiagonal_solve", "BatchMode"]


def _factor(D, U):
    """Block Cholesky elimination of the SPD block-tridiagonal matrix with diagonal blocks ``D``
    (N, n, n) and upper blocks ``U`` (N-1, n, n): Schur complements ``C_m`` and their factors."""

    def fwd(C_prev, x):
        D_m, U_prev = x
        L_prev = jnp.linalg.cholesky(C_prev)
        X = jax.scipy.linalg.cho_solve((L_prev, True), U_prev)  # C_prev⁻¹ U_prev
        C = D_m - U_prev.T @ X
        return C, C_prev

    C_last, C_head = jax.lax.scan(fwd, D[0], (D[1:], U))
    C = jnp.concatenate([C_head, C_last[None]])
    return jnp.linalg.cholesky(0.5 * (C + jnp.swapaxes(C, 1, 2)))


def block_tridiagonal_solve(L, U, b):
    """Solve ``A x = b`` given the factors ``L`` of :func:`_factor` and the upper blocks ``U``."""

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
    ``G_m = C_m⁻¹ U_m`` (the same backward recursion as an RTS smoother)."""
    n = L.shape[-1]
    eye = jnp.eye(n, dtype=L.dtype)
    Cinv = jax.vmap(lambda l: jax.scipy.linalg.cho_solve((l, True), eye))(L)

    def bwd(S_next, xs):
        Ci, U_m = xs
        G = Ci @ U_m
        S = Ci + G @ S_next @ G.T
        return S, S

    _, S_head = jax.lax.scan(bwd, Cinv[-1], (Cinv[:-1], U), reverse=True)
    return jnp.concatenate([S_head, Cinv[-1:]])


def _blocks(operator, n_states: int, dim: int, dtype):
    """Blocks of ``OᵀO`` for an operator on ``(n_states, dim)`` arrays whose normal matrix is block
    tridiagonal: probe with unit directions on every third state (3 colours x dim directions)."""
    colour = jnp.arange(n_states) % 3
    probes = jnp.stack(
        [(colour[:, None] == c) * (jnp.arange(dim)[None, :] == i) for c in range(3) for i in range(dim)]
    ).astype(dtype)
    OT = operator.transpose()
    W = jax.vmap(lambda v: OT.mv(operator.mv(v)))(probes).reshape(3, dim, n_states, dim)
    m = jnp.arange(n_states)
    D = jnp.swapaxes(W[m % 3, :, m, :], 1, 2)  # D[m][:, i] = W[m % 3, i, m, :]
    U = jnp.swapaxes(W[(m[:-1] + 1) % 3, :, m[:-1], :], 1, 2)  # block (m, m+1)
    return 0.5 * (D + jnp.swapaxes(D, 1, 2)), U


class BlockTridiagonalSolver(lx.AbstractLinearSolver):
    """Least-squares solves ``min |O x - b|`` for operators whose normal matrix ``OᵀO`` is block
    tridiagonal over ``n_states`` blocks of size ``dim`` (as in a Markov chain of states): linear
    cost in ``n_states``. Works for optimistix's Gauss-Newton (``O = J``) and Levenberg-Marquardt
    (``O = [J; sqrt(λ) I]``)."""

    n_states: int = eqx.field(static=True)
    dim: int = eqx.field(static=True)

    def init(self, operator, options):
        del options
        dtype = jax.tree_util.tree_leaves(operator.in_structure())[0].dtype
        D, U = _blocks(operator, self.n_states, self.dim, dtype)
        return _factor(D, U), U, operator

    def compute(self, state, vector, options):
        del options
        L, U, operator = state
        x = block_tridiagonal_solve(L, U, operator.transpose().mv(vector))
        return x, lx.RESULTS.successful, {}

    def transpose(self, state, options):
        raise NotImplementedError("BlockTridiagonalSolver does not support transposed solves")

    def conj(self, state, options):
        return state, options

    def assume_full_rank(self):
        return True


def _robust_sqrt(r, threshold, loss: str):
    """Residual whose square is the robust cost ρ(|r|²) of the whitened residual ``r``: Huber
    (quadratic inside ``threshold``, then linear) or Cauchy (``c² log(1 + |r|²/c²)``, which all but
    ignores gross outliers)."""
    s = jnp.sum(r * r)
    c2 = threshold**2
    if loss == "huber":
        safe = jnp.where(s > c2, s, 1.0)
        return r * jnp.where(s > c2, jnp.sqrt((2.0 * threshold * jnp.sqrt(safe) - c2) / safe), 1.0)
    small = s < 1e-12
    safe = jnp.where(small, 1.0, s)
    return r * jnp.where(small, 1.0, jnp.sqrt(c2 * jnp.log1p(safe / c2) / safe))


class _Problem(eqx.Module):
    """The whole-session least-squares problem (see the module docstring)."""

    system: Any
    events: Any
    x_ref: Any
    x0: Any
    P0_chol: jax.Array
    robust_threshold: float
    limit_scale: float
    robust_loss: str = eqx.field(static=True, default="cauchy")

    def state(self, delta):
        return jax.vmap(self.system.space.boxplus)(self.x_ref, delta)

    def residuals(self, delta, _):
        space, process = self.system.space, self.system.process
        imu, cam = self.system.measurements
        x = self.state(delta)
        take = lambda sl: jax.tree_util.tree_map(lambda a: a[sl], x)  # noqa: E731
        x_first = take(0)
        prior = jax.scipy.linalg.solve_triangular(self.P0_chol, space.boxminus(x_first, self.x0), lower=True)
        dt = self.events.t[1:] - self.events.t[:-1]

        def proc(xa, xb, dt):
            Q = process.noise(space, dt) + 1e-12 * jnp.eye(space.dim, dtype=dt.dtype)
            e = space.boxminus(xb, process.predict(space, xa, dt))
            return jax.scipy.linalg.solve_triangular(jnp.linalg.cholesky(Q), e, lower=True)

        r_proc = jax.vmap(proc)(take(slice(None, -1)), take(slice(1, None)), dt)
        kind, valid = self.events.kind, self.events.valid
        z_imu, z_cam = self.events.z

        def meas(xk, zi, zc, k, v):
            ri = imu.residual(space, xk, zi) / imu.sigma
            rc = _robust_sqrt(
                cam.residual(space, xk, zc) / cam.sigma_px, self.robust_threshold, self.robust_loss
            )
            return ri * ((k == 0) & v), rc * ((k == 1) & v)

        r_imu, r_cam = jax.vmap(meas)(x, z_imu, z_cam, kind, valid)
        g = space.geometry
        a = x.v[:, 0]
        r_lim = (jax.nn.relu(a - g.flexion_max) + jax.nn.relu(g.flexion_min - a)) / self.limit_scale
        return prior, r_proc, r_imu, r_cam, r_lim


@eqx.filter_jit
def _least_squares(problem, solver, delta0, max_steps):
    # One compiled call for the whole solve, with optimistix's own jit inlined in it: called
    # directly, optimistix's wrapper waited on an equinox error marker that never completed on
    # XLA's CPU runtime for some sessions (a hang with no CPU use); the status still reports failures.
    return optx.least_squares(problem.residuals, solver, delta0, max_steps=max_steps, throw=False)


@register_mode
@dataclass(frozen=True)
class BatchMode(RTSMode):
    """Maximum a posteriori trajectory of the whole session (offline), started from ``rts``."""

    name: ClassVar[str] = "batch"
    max_steps: int = 30
    rtol: float = 1e-4
    atol: float = 1e-6
    robust_loss: str = "cauchy"
    robust_threshold: float = 3.0  # in standard deviations of the pixel noise

    def solve(self, inputs: FusionInputs):
        system, events, res, sm, cam_index = self.smooth(inputs)
        space = system.space
        x_ref = sm.smoothed_means
        n_states = events.t.shape[0]
        x0, P0, _ = initial_state(inputs, system, self)
        problem = _Problem(
            system, events, x_ref, x0, jnp.linalg.cholesky(P0), self.robust_threshold, 1e-3, self.robust_loss
        )
        delta0 = jnp.zeros((n_states, space.dim), P0.dtype)
        solver = optx.LevenbergMarquardt(
            rtol=self.rtol, atol=self.atol, linear_solver=BlockTridiagonalSolver(n_states, space.dim)
        )
        sol = _least_squares(problem, solver, delta0, self.max_steps)
        delta = sol.value
        jac = lx.JacobianLinearOperator(problem.residuals, delta, None)
        D, U = _blocks(jac, n_states, space.dim, delta.dtype)
        covs = block_tridiagonal_inverse_diagonal(_factor(D, U), U)
        means = jax.vmap(space.constrain)(problem.state(delta))
        return system, res, cam_index, means, covs, sol

    def run(self, inputs: FusionInputs) -> FusionResult:
        # Process residuals between events a few ms apart are stiff (Q ~ dt³): float32 Cholesky
        # factors of the normal matrix lose all precision, so the whole solve runs in float64.
        with jax.enable_x64(True):
            return self._run64(jax_tree_astype(inputs, jnp.float64))

    def _run64(self, inputs: FusionInputs) -> FusionResult:
        system, res, cam_index, means, covs, sol = self.solve(inputs)
        diagnostics = self._diagnostics(res, cam_index)
        diagnostics["batch_status"] = (
            "successful" if sol.result == optx.RESULTS.successful else str(optx.RESULTS[sol.result]).strip()
        )
        diagnostics["batch_steps"] = int(sol.stats["num_steps"])
        return camera_frame_result(system, means, covs, cam_index, np.asarray(inputs.cam_t), diagnostics)
