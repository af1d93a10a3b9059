"""The batch MAP mode: the block-tridiagonal solver against dense algebra, and the session targets."""

import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import pytest

from estimator import get_mode, replay
from estimator.batch import (
    BlockTridiagonalSolver,
    _blocks,
    _factor,
    block_tridiagonal_inverse_diagonal,
    block_tridiagonal_solve,
)
from sensors.simulate import simulate


def _random_chain(n_states=7, dim=3, seed=0):
    """A linear least-squares problem whose residuals couple consecutive states only."""
    rng = np.random.default_rng(seed)
    A = [rng.normal(size=(4, dim)) for _ in range(n_states)]
    B = [(rng.normal(size=(dim, dim)), rng.normal(size=(dim, dim))) for _ in range(n_states - 1)]
    b = rng.normal(size=n_states * 4 + (n_states - 1) * dim)

    def residual(x):
        unary = jnp.concatenate([jnp.asarray(A[k]) @ x[k] for k in range(n_states)])
        pair = jnp.concatenate(
            [jnp.asarray(B[k][0]) @ x[k] + jnp.asarray(B[k][1]) @ x[k + 1] for k in range(n_states - 1)]
        )
        return jnp.concatenate([unary, pair])

    return residual, b, n_states, dim


def test_block_tridiagonal_solver_matches_dense_least_squares():
    residual, b, n, d = _random_chain()
    x0 = jnp.zeros((n, d))
    op = lx.JacobianLinearOperator(lambda x, _: residual(x), x0, None)
    sol = lx.linear_solve(op, jnp.asarray(b), BlockTridiagonalSolver(n, d))
    J = jax.jacfwd(residual)(x0).reshape(len(b), n * d)
    dense = np.linalg.lstsq(np.asarray(J), b, rcond=None)[0]
    np.testing.assert_allclose(np.asarray(sol.value).ravel(), dense, atol=1e-10)
    D, U = _blocks(op, n, d, jnp.float64)
    A = np.asarray(J.T @ J)
    for m in range(n):
        np.testing.assert_allclose(D[m], A[m * d : (m + 1) * d, m * d : (m + 1) * d], atol=1e-12)
    for m in range(n - 1):
        np.testing.assert_allclose(U[m], A[m * d : (m + 1) * d, (m + 1) * d : (m + 2) * d], atol=1e-12)
    # The same factorisation gives the diagonal blocks of the inverse (posterior covariance).
    inv = np.linalg.inv(A)
    S = block_tridiagonal_inverse_diagonal(_factor(D, U), U)
    for m in range(n):
        np.testing.assert_allclose(S[m], inv[m * d : (m + 1) * d, m * d : (m + 1) * d], atol=1e-10)
    rhs = np.random.default_rng(1).normal(size=(n, d))
    x = block_tridiagonal_solve(_factor(D, U), U, jnp.asarray(rhs))
    np.testing.assert_allclose(np.asarray(x).ravel(), np.linalg.solve(A, rhs.ravel()), atol=1e-10)


@pytest.fixture(scope="module")
def batch_runs():
    out = {}
    for ex in ("reach", "elbow_flexion"):
        sim = simulate(seconds=5.0, seed=21, exercise=ex, video=False, outlier_fraction=0.02)
        out[ex] = (sim, replay(sim.session, "rts"), replay(sim.session, "batch"))
    return out


def test_batch_converges_and_is_no_worse_than_rts(batch_runs):
    for ex, (_, rts, batch) in batch_runs.items():
        mb, mr = batch.metrics, rts.metrics
        assert mb["batch_status"] == "successful", ex
        assert mb["wrist"]["mean_cm"] <= 1.8 and mb["wrist"]["p95_cm"] <= 4.0, ex
        assert mb["wrist"]["mean_cm"] <= mr["wrist"]["mean_cm"] * 1.02, ex
        assert mb["elbow"]["mean_cm"] <= mr["elbow"]["mean_cm"] * 1.02, ex
        assert mb["flexion_limit_violations"] == 0
        std = np.asarray(batch.result.wrist_std)
        assert np.all(std > 0) and np.median(std) < 0.02


def test_batch_reports_a_non_converged_solve(batch_runs):
    sim, _, _ = batch_runs["reach"]
    m = replay(sim.session, get_mode("batch", max_steps=1, rtol=1e-14, atol=1e-14)).metrics
    assert m["batch_status"] != "successful" and m["batch_steps"] == 1
