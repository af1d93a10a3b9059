"""The batch MAP mode: its block-tridiagonal algebra against dense algebra, its structured normal
equations against autodiff of the whole residual vector, and the session targets."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

from estimator import get_mode, prepare, replay
from estimator.core.batch import (
    BlockTridiagonalDampedNewton,
    BlockTridiagonalLM,
    NormalBlocks,
    block_tridiagonal_factor,
    block_tridiagonal_inverse_diagonal,
    block_tridiagonal_solve,
)
from estimator.fusion.inputs import jax_tree_astype
from models.robust import robust_sqrt
from tests.ideal import simulate

# the filters' maths on the simulator's ideal arm: modes by name start from IDEAL_ARM (tests/conftest.py)
IDEAL_ARM_SIMULATOR = True


def _dense(D, U):
    N, n, _ = D.shape
    A = np.zeros((N * n, N * n))
    for m in range(N):
        A[m * n : (m + 1) * n, m * n : (m + 1) * n] = D[m]
    for m in range(N - 1):
        A[m * n : (m + 1) * n, (m + 1) * n : (m + 2) * n] = U[m]
        A[(m + 1) * n : (m + 2) * n, m * n : (m + 1) * n] = U[m].T
    return A


def _random_chain(N=7, n=3, seed=0):
    """A linear least-squares problem whose residuals couple consecutive states only:
    unary ``A_k x_k - a_k`` and pairwise ``B_k x_k + C_k x_k+1 - c_k``."""
    rng = np.random.default_rng(seed)
    A, a = rng.normal(size=(N, 4, n)), rng.normal(size=(N, 4))
    B, C, c = rng.normal(size=(N - 1, n, n)), rng.normal(size=(N - 1, n, n)), rng.normal(size=(N - 1, n))
    A, a, B, C, c = map(jnp.asarray, (A, a, B, C, c))

    def residuals(x, _=None):
        return jnp.einsum("kri,ki->kr", A, x) - a, (
            jnp.einsum("kri,ki->kr", B, x[:-1]) + jnp.einsum("kri,ki->kr", C, x[1:]) - c
        )

    def normal_blocks(x):
        ru, rp = residuals(x)
        tt = lambda P, Q: jnp.einsum("kri,krj->kij", P, Q)  # noqa: E731
        D = tt(A, A).at[:-1].add(tt(B, B)).at[1:].add(tt(C, C))
        g = jnp.einsum("kri,kr->ki", A, ru).at[:-1].add(jnp.einsum("kri,kr->ki", B, rp))
        g = g.at[1:].add(jnp.einsum("kri,kr->ki", C, rp))
        return NormalBlocks(D, tt(B, C), g)

    return residuals, normal_blocks, N, n


@pytest.mark.slow
def test_block_tridiagonal_algebra_matches_dense():
    residuals, normal_blocks, N, n = _random_chain()
    x0 = jnp.zeros((N, n))
    blocks = normal_blocks(x0)
    J = jax.jacfwd(lambda x: jnp.concatenate([r.ravel() for r in residuals(x)]))(x0).reshape(-1, N * n)
    A = np.asarray(J.T @ J)
    np.testing.assert_allclose(_dense(np.asarray(blocks.D), np.asarray(blocks.U)), A, atol=1e-12)
    L = block_tridiagonal_factor(blocks.D, blocks.U)
    rhs = np.random.default_rng(1).normal(size=(N, n))
    x = block_tridiagonal_solve(L, blocks.U, jnp.asarray(rhs))
    np.testing.assert_allclose(np.asarray(x).ravel(), np.linalg.solve(A, rhs.ravel()), atol=1e-10)
    # The same factorisation gives the diagonal blocks of the inverse (the posterior covariance).
    inv = np.linalg.inv(A)
    S = block_tridiagonal_inverse_diagonal(L, blocks.U)
    for m in range(N):
        np.testing.assert_allclose(S[m], inv[m * n : (m + 1) * n, m * n : (m + 1) * n], atol=1e-10)


@pytest.mark.slow
def test_levenberg_marquardt_on_a_linear_chain_reaches_the_least_squares_solution():
    residuals, normal_blocks, N, n = _random_chain(N=9, n=2, seed=3)
    solver = BlockTridiagonalLM(1e-10, 1e-12, descent=BlockTridiagonalDampedNewton(normal_blocks))
    sol = optx.least_squares(residuals, solver, jnp.zeros((N, n)), max_steps=100, throw=False)
    assert sol.result == optx.RESULTS.successful
    J = jax.jacfwd(lambda x: jnp.concatenate([r.ravel() for r in residuals(x)]))(jnp.zeros((N, n)))
    b = -jnp.concatenate([r.ravel() for r in residuals(jnp.zeros((N, n)))])
    dense = np.linalg.lstsq(np.asarray(J.reshape(-1, N * n)), np.asarray(b), rcond=None)[0]
    np.testing.assert_allclose(np.asarray(sol.value).ravel(), dense, atol=1e-8)


@pytest.mark.parametrize("max_steps", [2, 3, 100])
def test_the_solvers_last_state_holds_the_blocks_and_residuals_at_its_solution(max_steps):
    """The covariances and the cost are read from the solver's last state (_at_solution), not
    evaluated again: they are those of the returned value, however the iteration ended (its step
    limit, or converged)."""
    from estimator.core.batch import _at_solution

    residuals, normal_blocks, N, n = _random_chain(N=9, n=2, seed=5)
    solver = BlockTridiagonalLM(1e-10, 1e-12, descent=BlockTridiagonalDampedNewton(normal_blocks))
    sol = optx.least_squares(residuals, solver, jnp.zeros((N, n)), max_steps=max_steps, throw=False)
    blocks, res = _at_solution(sol)
    fresh = normal_blocks(sol.value)
    assert float(jnp.max(jnp.abs(sol.value))) > 0.0  # it moved from the start
    assert (sol.result == optx.RESULTS.successful) == (max_steps == 100)  # both endings
    mine = (blocks.D, blocks.U, blocks.g, *res)
    for a, b in zip(mine, (fresh.D, fresh.U, fresh.g, *residuals(sol.value)), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-12)


def test_robust_losses_are_square_roots_of_their_costs():
    c = 3.0
    for s in (0.5, 2.9, 3.1, 10.0, 100.0):
        r = jnp.array([s, 0.0])
        huber = 2 * c * s - c * c if s > c else s * s
        np.testing.assert_allclose(jnp.sum(robust_sqrt(r, c, "huber") ** 2), huber, rtol=1e-12)
        cauchy = c * c * np.log1p(s * s / c / c)
        np.testing.assert_allclose(jnp.sum(robust_sqrt(r, c, "cauchy") ** 2), cauchy, rtol=1e-12)
    # Near zero both are the plain residual.
    r = jnp.array([1e-7, -2e-7])
    for loss in ("huber", "cauchy"):
        np.testing.assert_allclose(robust_sqrt(r, c, loss), r, rtol=1e-12)


@pytest.mark.slow
def test_structured_normal_equations_equal_autodiff_of_the_whole_residual_vector():
    """The blocks the descent builds from per-event Jacobians are exactly JᵀJ and Jᵀr of the
    residual vector optimistix sees (a 0.6 s session: 78 events, with camera frames and a flexion
    limit residual made active)."""
    sim = simulate(seconds=0.6, seed=4, exercise="elbow_flexion", video=False, outlier_fraction=0.0)
    mode = get_mode("batch")
    _, problem = mode.problem(jax_tree_astype(prepare(sim.session), jnp.float64))
    N, n = problem.events.t.shape[0], problem.system.space.dim
    rng = np.random.default_rng(0)
    delta = jnp.asarray(0.01 * rng.normal(size=(N, n)))
    delta = delta.at[3, problem.system.space.index("flexion").start].set(
        -1.0
    )  # flexion far below its minimum: the hinge residual is active
    flat = lambda d: jnp.concatenate([r.ravel() for r in problem.residuals(d)])  # noqa: E731
    J = np.asarray(jax.jit(jax.jacfwd(flat))(delta).reshape(-1, N * n))
    r = np.asarray(jax.jit(flat)(delta))
    blocks = jax.jit(lambda p, d: p.normal_blocks(d))(problem, delta)
    dense = _dense(np.asarray(blocks.D), np.asarray(blocks.U))
    np.testing.assert_allclose(dense, J.T @ J, rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(np.asarray(blocks.g).ravel(), J.T @ r, rtol=1e-9, atol=1e-6)
    assert np.abs(J.T @ J).max() > 1e5  # stiff process residuals are in there


@pytest.fixture(scope="module")
def batch_runs():
    out = {}
    for ex in ("reach", "elbow_flexion"):
        sim = simulate(seconds=5.0, seed=21, exercise=ex, video=False, outlier_fraction=0.02)
        out[ex] = (sim, replay(sim.session, "rts"), replay(sim.session, "batch"))
    return out


@pytest.mark.slow
def test_batch_meets_the_targets_and_is_no_worse_than_rts(batch_runs):
    for ex, (_, rts, batch) in batch_runs.items():
        mb, mr = batch.metrics, rts.metrics
        assert mb["batch_status"] == "successful", ex
        assert 1 < mb["batch_steps"] < 50, ex
        assert mb["wrist"]["mean_cm"] <= 1.8 and mb["wrist"]["p95_cm"] <= 4.0, ex
        assert mb["wrist"]["mean_cm"] <= mr["wrist"]["mean_cm"] * 1.02, ex
        assert mb["elbow"]["mean_cm"] <= mr["elbow"]["mean_cm"] * 1.02, ex
        assert mb["flexion_limit_violations"] == 0, ex
        std = np.asarray(batch.result.wrist_std)
        assert np.all(std > 0) and np.median(std) < 0.02, ex


@pytest.mark.slow
def test_batch_posterior_std_is_calibrated(batch_runs):
    """The MAP covariance from the factorisation: wrist NEES per degree of freedom near 1."""
    for ex, (sim, _, batch) in batch_runs.items():
        r = batch.result
        tr = sim.session.truth
        truth = np.stack([np.interp(np.asarray(r.t), tr["t"], tr[f"wrist_{a}"]) for a in "xyz"], -1)
        e = np.asarray(r.wrist) - truth
        nees = np.mean(np.einsum("ki,kij,kj->k", e, np.linalg.inv(np.asarray(r.wrist_cov)), e)) / 3
        assert 0.3 <= nees <= 3.0, (ex, nees)


@pytest.mark.slow
def test_batch_from_float32_inputs_agrees(batch_runs):
    """The solve runs in float64 whatever the inputs: float32 session arrays change the result by
    their own rounding only."""
    sim, _, batch = batch_runs["elbow_flexion"]
    r32 = get_mode("batch").run(prepare(sim.session, jnp.float32))
    assert r32.diagnostics["batch_status"] == "successful"
    np.testing.assert_allclose(np.asarray(r32.wrist), np.asarray(batch.result.wrist), atol=2e-4)


@pytest.mark.slow
def test_batch_reports_a_non_converged_solve(batch_runs):
    sim, _, _ = batch_runs["reach"]
    m = replay(sim.session, get_mode("batch", max_steps=2, rtol=1e-14, atol=1e-14)).metrics
    assert m["batch_status"] != "successful" and m["batch_steps"] == 2


@pytest.mark.slow
def test_batch_runs_the_ray_sphere_camera_model(batch_runs):
    """Any measurement model works in the batch solver: the ray-sphere pseudo-measurement, prepared
    at the RTS estimate, with the robust loss from its (propagated) noise object."""
    sim, _, _ = batch_runs["elbow_flexion"]
    mode = get_mode("batch", camera_model="ray_sphere")
    assert type(mode.camera).__name__ == "RaySphereWrist" and type(mode.camera.noise).__name__ == "Robust"
    ray = replay(sim.session, mode)
    rts = replay(sim.session, get_mode("rts", camera_model="ray_sphere"))
    m = ray.metrics
    assert m["batch_status"] == "successful" and m["batch_steps"] >= 1
    assert m["wrist"]["mean_cm"] <= 1.8 and m["flexion_limit_violations"] == 0
    assert m["wrist"]["mean_cm"] <= rts.metrics["wrist"]["mean_cm"] * 1.05
    assert not np.allclose(np.asarray(ray.result.wrist), np.asarray(rts.result.wrist), atol=1e-6)


def test_batch_rejects_bad_settings():
    with pytest.raises(ValueError, match="robust_loss"):
        get_mode("batch", robust_loss="l1")
    with pytest.raises(ValueError, match="max_steps"):
        get_mode("batch", max_steps=0)


@pytest.mark.slow
def test_replay_many_runs_the_batch_solve_not_its_rts_start(batch_runs):
    from estimator.many import replay_many

    sim, rts, batch = batch_runs["reach"]
    (row,) = replay_many([sim.session], "batch")
    got = row[0]
    assert got.metrics["batch_status"] == "successful"
    np.testing.assert_allclose(np.asarray(got.result.wrist), np.asarray(batch.result.wrist), atol=1e-9)
    assert not np.allclose(np.asarray(got.result.wrist), np.asarray(rts.result.wrist), atol=1e-6)


def _wrist_errors_cm(sim, rep):
    tr = sim.session.truth
    t = np.asarray(rep.result.t)
    truth = np.stack([np.interp(t, tr["t"], tr[f"wrist_{a}"]) for a in "xyz"], -1)
    return np.linalg.norm(np.asarray(rep.result.wrist) - truth, axis=1) * 100


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_smoothers_resolve_the_branch_the_filter_gets_wrong_at_an_ambiguous_start(seed):
    """Camera placed in the forearm's flexion plane at the start (elbow flexion exercise): both
    ray-sphere candidates lie on the arc, the causal filter commits to a branch and is off by more
    than 5 cm for a while; rts and batch use the frames after the ambiguous stretch and stay on
    the right branch over the whole session."""
    el = simulate(seconds=5.0, seed=seed, exercise="elbow_flexion", video=False).session.truth
    target = tuple(float(el[f"elbow_{a}"][0]) for a in "xyz")
    sim = simulate(
        seconds=5.0,
        seed=seed,
        exercise="elbow_flexion",
        video=False,
        camera_position=(1.2, 0.37, 1.31),
        camera_target=target,
    )
    errors = {name: _wrist_errors_cm(sim, replay(sim.session, name)) for name in ("ekf", "rts", "batch")}
    assert errors["ekf"].max() > 5.0  # the ambiguity is real for a causal estimate
    for name in ("rts", "batch"):
        assert errors[name].max() < 3.0, (name, errors[name].max())
        assert np.percentile(errors[name], 95) < 1.5, name


def test_initial_flexion_can_be_given():
    from estimator.modes.filters import arm_system, initial_state

    inputs = prepare(simulate(seconds=1.0, seed=2, video=False).session)
    mode = get_mode("batch", initial_flexion_deg=40.0)
    x0 = initial_state(inputs, arm_system(inputs, mode), mode).mean
    assert float(x0["flexion"]) == pytest.approx(np.radians(40.0))
    x0 = initial_state(inputs, arm_system(inputs, mode), mode, flexion=0.3).mean
    assert float(x0["flexion"]) == pytest.approx(0.3)  # an explicit start wins
