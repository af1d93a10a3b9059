"""The filter core on Euclidean models: reduction to the Kalman filter, agreement with filterpy."""

import jax.numpy as jnp
import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter, MerweScaledSigmaPoints, UnscentedKalmanFilter
from scipy.stats import multivariate_normal

from estimator.analysis.filterpy_bridge import filterpy_callables
from estimator.core.kalman import EKF, UKF, Events, System, init, run_filter, step
from estimator.core.kalman import MerweScaledSigmaPoints as JaxMerwe
from models.dynamics import ConstantVelocity
from models.measurements import LinearGaussian, RangeBearing
from models.noise import Full, Isotropic
from models.state import EuclideanSpace

SPACE = EuclideanSpace(4)
PROCESS = ConstantVelocity(q=0.5)
X0 = np.array([1.0, 2.0, 0.5, -0.3])
P0 = np.diag([0.5, 0.5, 0.2, 0.2])


@pytest.fixture(scope="module")
def data():
    """Irregular times (asynchronous), a moving target, noisy 2-D position measurements."""
    rng = np.random.default_rng(0)
    t = np.cumsum(rng.uniform(0.02, 0.12, size=60))
    truth = X0 + np.outer(t, [0.5, -0.3, 0, 0])
    pos = truth[:, :2] + rng.normal(scale=0.1, size=(60, 2))
    d = truth[:, :2] - np.array([-3.0, -1.0])
    rb = np.stack([np.hypot(d[:, 0], d[:, 1]), np.arctan2(d[:, 1], d[:, 0])], 1)
    rb += rng.normal(size=rb.shape) * [0.1, 0.02]
    return t, pos, rb


def _events(t, z):
    n = len(t)
    return Events(jnp.asarray(t), jnp.zeros(n, int), (jnp.asarray(z),), jnp.ones(n, bool))


def _kalman_reference(t, z, H, R):
    x, P, t_prev, ll, means, covs = X0.copy(), P0.copy(), 0.0, 0.0, [], []
    for tk, zk in zip(t, z, strict=True):
        dt = tk - t_prev
        F = np.kron(np.array([[1, dt], [0, 1]]), np.eye(2))
        Q = np.asarray(PROCESS.noise(SPACE, dt))
        x, P = F @ x, F @ P @ F.T + Q
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        y = zk - H @ x
        ll += multivariate_normal(np.zeros(len(y)), S).logpdf(y)
        x, P = x + K @ y, (np.eye(4) - K @ H) @ P
        means.append(x)
        covs.append(P)
        t_prev = tk
    return np.array(means), np.array(covs), ll


@pytest.mark.slow
@pytest.mark.parametrize(
    "filt", [EKF(), UKF(), UKF(covariance_update="standard"), UKF(JaxMerwe(1e-1, 2.0, 1.0))]
)
def test_linear_gaussian_reduces_to_the_kalman_filter(data, filt):
    t, pos, _ = data
    H = np.eye(2, 4)
    R = np.eye(2) * 0.01
    system = System(SPACE, PROCESS, (LinearGaussian(jnp.asarray(H), Full.from_covariance(R)),))
    res = run_filter(filt, system, _events(t, pos), jnp.asarray(X0), jnp.asarray(P0), 0.0)
    means, covs, ll = _kalman_reference(t, pos, H, R)
    np.testing.assert_allclose(res.filtered_means, means, atol=1e-9)
    np.testing.assert_allclose(res.filtered_covariances, covs, atol=1e-9)
    assert float(res.log_likelihood) == pytest.approx(ll, abs=1e-8)
    assert np.all(np.linalg.eigvalsh(np.asarray(res.filtered_covariances)) > 0)


def _range_bearing_system():
    return System(SPACE, PROCESS, (RangeBearing(origin=jnp.array([-3.0, -1.0])),))


def test_ekf_agrees_with_filterpy_on_a_nonlinear_model(data):
    t, _, rb = data
    system = _range_bearing_system()
    model = system.measurements[0]
    res = run_filter(EKF(), system, _events(t, rb), jnp.asarray(X0), jnp.asarray(P0), 0.0)
    fp = filterpy_callables(system, model)
    ekf = ExtendedKalmanFilter(4, 2)
    ekf.x, ekf.P, t_prev, ll = X0.copy(), P0.copy(), 0.0, 0.0
    for k, (tk, zk) in enumerate(zip(t, rb, strict=True)):
        dt = tk - t_prev
        ekf.F, ekf.Q = fp.F(ekf.x, dt), fp.Q(dt)
        ekf.predict_x = lambda u=0, dt=dt: setattr(ekf, "x", fp.fx(ekf.x, dt))  # noqa: B023
        ekf.predict()
        ekf.update(zk, fp.HJacobian, fp.hx, R=fp.R, residual=fp.residual_z)
        ll += ekf.log_likelihood
        np.testing.assert_allclose(res.filtered_means[k], ekf.x, atol=1e-6)
        np.testing.assert_allclose(res.filtered_covariances[k], ekf.P, atol=1e-6)
        t_prev = tk
    assert float(res.log_likelihood) == pytest.approx(ll, abs=1e-6)


def test_ukf_agrees_with_filterpy_on_a_nonlinear_model(data):
    t, _, rb = data
    system = _range_bearing_system()
    model = system.measurements[0]
    res = run_filter(
        UKF(covariance_update="standard"), system, _events(t, rb), jnp.asarray(X0), jnp.asarray(P0), 0.0
    )
    fp = filterpy_callables(system, model)
    points = MerweScaledSigmaPoints(4, alpha=0.5, beta=2.0, kappa=0.0)
    ukf = UnscentedKalmanFilter(4, 2, 0.1, fp.hx, fp.fx, points, residual_z=fp.residual_z)
    ukf.x, ukf.P, ukf.R, t_prev = X0.copy(), P0.copy(), fp.R, 0.0
    for k, (tk, zk) in enumerate(zip(t, rb, strict=True)):
        dt = tk - t_prev
        ukf.Q = fp.Q(dt)
        ukf.predict(dt=dt)
        ukf.sigmas_f = points.sigma_points(ukf.x, ukf.P)  # redraw around the prior, as ours does
        ukf.update(zk)
        np.testing.assert_allclose(res.filtered_means[k], ukf.x, atol=1e-6)
        np.testing.assert_allclose(res.filtered_covariances[k], ukf.P, atol=1e-6)
        t_prev = tk


@pytest.mark.slow
def test_online_step_equals_the_scan_and_masks_invalid_updates(data):
    t, pos, _ = data
    system = System(SPACE, PROCESS, (LinearGaussian(jnp.eye(2, 4), Isotropic(0.1)),))
    events = _events(t, pos)
    events = Events(events.t, events.kind, events.z, events.valid.at[10:20].set(False))
    res = run_filter(EKF(), system, events, jnp.asarray(X0), jnp.asarray(P0), 0.0)
    carry = init(jnp.asarray(X0), jnp.asarray(P0), 0.0, 1)
    for k in range(len(t)):
        carry, out = step(EKF(), system, carry, events[k])
        np.testing.assert_allclose(carry.mean, res.filtered_means[k], atol=1e-12)
        np.testing.assert_allclose(out.filtered_mean, res.filtered_means[k], atol=1e-12)
    # Masked updates are pure predictions: the covariance grows through them.
    tr = np.trace(np.asarray(res.filtered_covariances), axis1=1, axis2=2)
    assert np.all(np.diff(tr[10:20]) > 0)
    assert not np.asarray(res.accepted)[10:20].any() and np.asarray(res.accepted)[20:].all()
    assert np.isnan(np.asarray(res.nis)[10:20]).all()
    # Without the predicted moments (what replay_many keeps for a filter mode) nothing else changes.
    lean = run_filter(EKF(), system, events, jnp.asarray(X0), jnp.asarray(P0), 0.0, keep_predicted=False)
    assert lean.predicted_means is None and lean.predicted_covariances is None
    np.testing.assert_array_equal(lean.filtered_covariances, res.filtered_covariances)
    np.testing.assert_array_equal(lean.log_likelihood, res.log_likelihood)


def test_gate_rejects_outliers_and_counts_them(data):
    t, pos, _ = data
    bad = pos.copy()
    bad[[5, 25, 45]] += 5.0  # 50 sigma off
    gate = 13.8  # chi-square 2 dof, 0.999
    system = System(SPACE, PROCESS, (LinearGaussian(jnp.eye(2, 4), Isotropic(0.1), gate),))
    res = run_filter(EKF(), system, _events(t, bad), jnp.asarray(X0), jnp.asarray(P0), 0.0)
    np.testing.assert_array_equal(np.flatnonzero(np.asarray(res.rejected)), [5, 25, 45])
    clean = run_filter(EKF(), system, _events(t, pos), jnp.asarray(X0), jnp.asarray(P0), 0.0)
    err = np.abs(np.asarray(res.filtered_means)[-1] - np.asarray(clean.filtered_means)[-1])
    assert err.max() < 0.1


def _smoother_reference(t, means, covs):
    """Textbook RTS on the Kalman filter's output (numpy), with filterpy's rts_smoother too."""
    from filterpy.kalman import rts_smoother as fp_rts

    dts = np.diff(t)
    Fs = [np.kron(np.array([[1, dt], [0, 1]]), np.eye(2)) for dt in dts] + [np.eye(4)]
    Qs = [np.asarray(PROCESS.noise(SPACE, dt)) for dt in dts] + [np.zeros((4, 4))]
    return fp_rts(np.asarray(means), np.asarray(covs), Fs, Qs)


@pytest.mark.parametrize("filt", [EKF(), UKF()])
def test_rts_reduces_to_the_kalman_smoother_and_agrees_with_filterpy(data, filt):
    from estimator.core.smoother import rts_smoother

    t, pos, _ = data
    H, R = np.eye(2, 4), np.eye(2) * 0.01
    system = System(SPACE, PROCESS, (LinearGaussian(jnp.asarray(H), Full.from_covariance(R)),))
    events = _events(t, pos)
    res = run_filter(filt, system, events, jnp.asarray(X0), jnp.asarray(P0), 0.0)
    sm = rts_smoother(filt, system, events, res)
    means, covs, _ = _kalman_reference(t, pos, H, R)
    xs, Ps, K, _ = _smoother_reference(t, means, covs)
    np.testing.assert_allclose(sm.smoothed_means, xs, atol=1e-9)
    np.testing.assert_allclose(sm.smoothed_covariances, Ps, atol=1e-9)
    np.testing.assert_allclose(sm.smoothed_cross_covariances, K[:-1] @ Ps[1:], atol=1e-9)
    # Smoothing never increases the uncertainty.
    assert np.all(np.trace(Ps, axis1=1, axis2=2) <= np.trace(covs, axis1=1, axis2=2) + 1e-12)


@pytest.mark.slow
def test_batch_map_equals_the_rts_smoother_on_a_linear_gaussian_chain(data):
    """On a linear-Gaussian chain the MAP trajectory is the smoother's mean, and the diagonal blocks
    of the Gauss-Newton inverse are its covariances (the batch solver is generic over systems)."""
    from estimator.core.batch import map_trajectory
    from estimator.core.smoother import rts_smoother

    t, pos, _ = data
    H, R = np.eye(2, 4), np.diag([0.01, 0.02])
    system = System(SPACE, PROCESS, (LinearGaussian(jnp.asarray(H), Full.from_covariance(R)),))
    events = _events(t, pos)
    events = Events(events.t, events.kind, events.z, events.valid.at[30:36].set(False))  # a gap
    res = run_filter(EKF(), system, events, jnp.asarray(X0), jnp.asarray(P0), 0.0)
    sm = rts_smoother(EKF(), system, events, res)
    # start the solve away from the answer: the MAP solve must find it, not just keep the start
    start = sm.smoothed_means + 0.3
    from estimator.core.batch import map_problem, solve_map

    problem = map_problem(
        system, events, jnp.asarray(X0), jnp.asarray(P0), 0.0, start, sm.smoothed_covariances
    )
    sol = solve_map(problem, rtol=1e-10, atol=1e-12)
    assert int(sol.steps) >= 1
    np.testing.assert_allclose(sol.means, sm.smoothed_means, atol=1e-8)
    np.testing.assert_allclose(sol.covariances, sm.smoothed_covariances, atol=1e-9)
    # the one-call form (filter, smoother, solve) gives the same
    again = map_trajectory(system, events, jnp.asarray(X0), jnp.asarray(P0), 0.0, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(again.means, sm.smoothed_means, atol=1e-8)
