"""The ekf and ukf modes on simulated sessions: the filters issue's targets, measured."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimator import get_mode, prepare, replay
from estimator.analysis.filterpy_bridge import filterpy_arm_ekf
from estimator.core.kalman import EKF, UKF, FilterResult, init, run_filter, step
from estimator.core.smoother import rts_smoother
from estimator.modes.filters import (
    arm_system,
    filter_session,
    frame_posteriors,
    initial_state,
    session_events,
)
from models.arm import wrist_of
from tests.ideal import simulate

# the filters' maths on the simulator's ideal arm: modes by name start from IDEAL_ARM (tests/conftest.py)
IDEAL_ARM_SIMULATOR = True

EXERCISES = ("reach", "elbow_flexion", "abduction", "mixed")


@pytest.fixture(scope="module")
def sessions():
    return {ex: simulate(seed=21, exercise=ex, video=False) for ex in EXERCISES}


@pytest.fixture(scope="module")
def runs(sessions):
    out = {}
    for ex, s in sessions.items():
        modes = (("geometric", {}), ("ekf", {}), ("ukf", {}), ("ekf-rs", {"camera_model": "ray_sphere"}))
        modes += (("rts", {}), ("rts-u", {"unscented": True}))
        for name, kw in modes:
            out[ex, name] = replay(s.session, get_mode(name.split("-")[0], **kw))
    return out


def _wrist_truth(sim, t):
    tr = sim.session.truth
    return np.stack([np.interp(t, tr["t"], tr[f"wrist_{a}"]) for a in "xyz"], -1)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ekf", "ukf", "ekf-rs"])
def test_accuracy_targets_on_default_sessions(runs, name):
    """Wrist mean <= 2.5 cm, p95 <= 5 cm, elbow <= 1 cm; better than the paper's per-frame rule."""
    for ex in EXERCISES:
        m = runs[ex, name].metrics
        assert m["wrist"]["mean_cm"] <= 2.5, ex
        assert m["wrist"]["p95_cm"] <= 5.0, ex
        assert m["elbow"]["mean_cm"] <= 1.0, ex
        assert m["flexion_limit_violations"] == 0, ex
    mean = lambda n: np.mean([runs[ex, n].metrics["wrist"]["mean_cm"] for ex in EXERCISES])  # noqa: E731
    assert mean(name) < 0.85 * mean("geometric")


@pytest.mark.slow
@pytest.mark.parametrize("name", ["rts", "rts-u"])
def test_smoother_targets(runs, name):
    """rts: wrist mean <= 1.8 cm and p95 <= 4 cm, better than the filter it smooths."""
    for ex in EXERCISES:
        m, f = runs[ex, name].metrics, runs[ex, "ekf"].metrics
        assert m["wrist"]["mean_cm"] <= 1.8 and m["wrist"]["p95_cm"] <= 4.0, ex
        assert m["wrist"]["mean_cm"] < 0.9 * f["wrist"]["mean_cm"], ex
        assert m["flexion_limit_violations"] == 0, ex
        r, rf = runs[ex, name].result, runs[ex, "ekf"].result
        assert np.all(np.asarray(r.wrist_std) <= np.asarray(rf.wrist_std) + 1e-9)  # smoothing shrinks


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ekf", "ukf"])
def test_covariance_is_consistent(sessions, runs, name):
    """NEES of the wrist and NIS of the camera, per degree of freedom, within a factor of two of 1."""
    for ex in EXERCISES:
        r = runs[ex, name].result
        e = np.asarray(r.wrist) - _wrist_truth(sessions[ex], np.asarray(r.t))
        C = np.asarray(r.wrist_cov)
        nees = np.mean(np.einsum("ki,kij,kj->k", e, np.linalg.inv(C), e)) / 3
        nis = runs[ex, name].metrics["camera_mean_nis"] / 2
        assert 0.5 <= nees <= 2.0, (ex, nees)
        assert 0.5 <= nis <= 2.0, (ex, nis)
        # the EST.csv wrist_std column is on the scale of the actual error (|e|² vs wrist_std²)
        scale = np.mean(np.sum(e * e, axis=1)) / np.mean(np.asarray(r.wrist_std) ** 2)
        assert 0.5 <= scale <= 2.0, (ex, scale)


@pytest.mark.slow
def test_branch_ambiguity_resolved_when_the_camera_looks_along_the_forearm_plane():
    """Abduction towards a camera at the subject's side: the per-frame rule flips branch; the
    filters do not (p95 bounded)."""
    p95 = {"geometric": [], "ekf": [], "ukf": []}
    for seed in range(2):
        sim = simulate(
            seed=seed,
            exercise="abduction",
            video=False,
            camera_position=(0.3, -2.0, 0.0),
            camera_target=(0.1, -0.3, -0.2),
        )
        for name in p95:
            m = replay(sim.session, name).metrics
            p95[name].append(m["wrist"]["p95_cm"])
            if name != "geometric":
                assert m["wrist"]["max_cm"] < 8.0
    assert min(p95["geometric"]) > 5.0  # the paper's rule locks onto the wrong branch at times
    assert max(p95["ekf"]) < 2.5 and max(p95["ukf"]) < 2.5


def _occlude(sim, start, seconds=1.0):
    cam = sim.session.camera
    t = cam["t"]
    lost = (t >= start) & (t < start + seconds)
    cam.data["u"] = np.where(lost, np.nan, cam["u"])
    cam.data["v"] = np.where(lost, np.nan, cam["v"])
    return lost


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ekf", "ukf"])
def test_one_second_occlusion(name):
    """During a 1 s camera loss the wrist error is bounded by how far the unseen forearm moved
    (FL |Δα|, the IMU on the upper arm cannot see the elbow) and stays under 8 cm when the elbow
    moved less than 15 deg; from 0.5 s after the band's return the error is back to normal: p95
    under 2.5 cm over the next 1.5 s (measured, ekf: 1.65, 0.91, 1.92, 1.08 cm; each frame's
    estimate given the IMU sample after it: 2.02, 0.97, 2.00, 1.10 before), and no frame over 4 cm
    (elbow_flexion's worst, one frame near the straight arm where the camera hardly tells the
    flexion: 3.31 cm, 2.64 before, while its mean went 0.92 -> 0.88 cm)."""
    checked_small = 0
    for ex, start in (("abduction", 8.0), ("reach", 8.0), ("elbow_flexion", 11.0), ("mixed", 14.5)):
        sim = simulate(seed=2, exercise=ex, video=False)
        lost = _occlude(sim, start)
        r = replay(sim.session, name)
        t = np.asarray(r.result.t)
        err = np.linalg.norm(np.asarray(r.result.wrist) - _wrist_truth(sim, t), axis=1) * 100
        flex = np.interp(t, sim.imu_t, sim.flexion_true)
        k0 = np.flatnonzero(lost)[0] - 1  # last frame seen
        moved = np.abs(flex[lost] - flex[k0])
        assert err[lost].max() <= 100 * 0.27 * moved.max() + 5.0, ex
        if moved.max() < np.radians(15):
            assert err[lost].max() < 8.0, ex
            checked_small += 1
        back = (t >= start + 1.5) & (t < start + 3.0)
        assert np.percentile(err[back], 95) < 2.5 and err[back].max() < 4.0, ex
    assert checked_small >= 1


@pytest.mark.slow
def test_outliers_are_gated():
    """2 % of frames tens of pixels off: the gate keeps the mean error within 20 % of the clean run."""
    for ex in ("reach", "elbow_flexion"):
        clean = replay(simulate(seed=3, exercise=ex, video=False).session, "ekf").metrics
        sim = simulate(seed=3, exercise=ex, video=False, outlier_fraction=0.02)
        noisy = replay(sim.session, "ekf").metrics
        ungated = replay(sim.session, get_mode("ekf", gate_probability=1.0)).metrics
        n_out = len(sim.session.meta["simulation"]["outlier_frames"])
        assert n_out >= 6
        assert noisy["wrist"]["mean_cm"] <= 1.2 * clean["wrist"]["mean_cm"]
        assert noisy["camera_rejected"] >= 0.8 * n_out
        assert ungated["wrist"]["mean_cm"] > noisy["wrist"]["mean_cm"]


@pytest.mark.slow
def test_flexion_never_leaves_the_limits(sessions):
    """With limits narrower than the motion, every estimate stays on the arc."""
    sim = sessions["elbow_flexion"]
    sim.session.meta["subject"]["elbow_flexion_limits_deg"] = [40.0, 100.0]
    try:
        for name in ("ekf", "ukf"):
            r = replay(sim.session, name)
            flex = np.degrees(np.asarray(r.result.flexion))
            assert flex.min() >= 40.0 - 1e-6 and flex.max() <= 100.0 + 1e-6
            assert r.metrics["flexion_limit_violations"] == 0
        assert replay(sim.session, "geometric").metrics["flexion_limit_violations"] > 50
    finally:
        sim.session.meta["subject"]["elbow_flexion_limits_deg"] = [0.0, 149.75]


@pytest.mark.slow
def test_heading_bias_state_lets_vision_correct_inertial_drift():
    sim = simulate(seed=0, exercise="reach", video=False, heading_drift_deg_per_s=1.0)
    with_bias = replay(sim.session, "ekf").metrics
    without = replay(sim.session, get_mode("ekf", heading_bias=False)).metrics
    geometric = replay(sim.session, "geometric").metrics
    assert with_bias["elbow"]["mean_cm"] < 1.0 < 2.0 < without["elbow"]["mean_cm"]
    assert geometric["elbow"]["mean_cm"] > 2.0  # the drift itself: ~20 deg over the session


@pytest.fixture(scope="module")
def short_session():
    return simulate(seconds=4.0, seed=6, exercise="mixed", video=False).session


@pytest.mark.slow
def test_online_step_reproduces_the_batch_filter(short_session):
    inputs = prepare(short_session)
    mode = get_mode("ekf")
    system = arm_system(inputs, mode)
    events, _ = session_events(inputs)
    start = initial_state(inputs, system, mode)
    x0, P0, t0 = start.mean, start.covariance, start.time
    res = run_filter(EKF(), system, events, x0, P0, t0)
    traces = []

    def one(c, e):
        traces.append(None)  # runs once per compilation, not per call
        return step(EKF(), system, c, e)

    online = eqx.filter_jit(one)
    carry = init(x0, P0, t0)
    for k in range(0, events.t.shape[0]):
        carry, _ = online(carry, events[k])
        if k % 50 == 0:
            np.testing.assert_allclose(
                carry.mean["orientation"], res.filtered_means["orientation"][k], atol=1e-10
            )
            np.testing.assert_allclose(carry.covariance, res.filtered_covariances[k], atol=1e-12)
    assert len(traces) == 1  # compiled once, not per call


@pytest.mark.slow
def test_a_frames_estimate_is_its_posterior_given_the_imu_sample_after_it(short_session):
    """ekf's estimate at a camera frame is the RTS smoother's over the events up to the first one
    after the frame's time (the IMU sample after it; the predictions made again from the filtered
    posteriors): equal to rts_smoother run over the session cut there, and what the mode reports.
    A frame with nothing after it keeps its filtered posterior."""
    mode = get_mode("ekf")
    inputs = mode.arm_inputs(prepare(short_session))
    run = filter_session(mode, inputs, bucket=False)
    f, t, idx = run.filtered, np.asarray(run.events.t), np.asarray(run.camera_index)
    means, covs, rows = frame_posteriors(EKF(), run.system, run.events.t, f, idx)
    np.testing.assert_array_equal(rows, np.arange(len(idx)))
    cut = lambda tree, n: jax.tree_util.tree_map(lambda a: a[:n], tree)  # noqa: E731
    moved = 0.0
    for k in (3, 40, 77):
        i = idx[k]
        j = int(np.searchsorted(t, t[i], side="right"))  # the IMU sample after the frame
        assert t[j] > t[i] and run.events.kind[j] == 0
        upto = FilterResult(
            *(cut(a, j + 1) for a in (f.filtered_means, f.filtered_covariances)),
            *(cut(a, j + 1) for a in (f.predicted_means, f.predicted_covariances)),
            f.log_likelihood,
            *(cut(a, j + 1) for a in (f.nis, f.accepted, f.rejected)),
        )
        sm = rts_smoother(EKF(), run.system, run.events[: j + 1], upto)
        R, R_sm = means["orientation"][k], sm.smoothed_means["orientation"][i]
        np.testing.assert_allclose(R, R_sm, atol=1e-10)
        np.testing.assert_allclose(means["flexion"][k], sm.smoothed_means["flexion"][i], atol=1e-10)
        np.testing.assert_allclose(covs[k], sm.smoothed_covariances[i], atol=1e-12)
        moved = max(moved, float(np.abs(R - f.filtered_means["orientation"][i]).max()))
    assert moved > 1e-5  # the IMU sample after the frame moves the upper arm
    # the events cut after the last frame: nothing comes after it
    last = len(idx) - 1
    alone, _, _ = frame_posteriors(EKF(), run.system, run.events.t, f, idx, n_events=idx[last] + 1)
    np.testing.assert_array_equal(alone["orientation"][last], f.filtered_means["orientation"][idx[last]])
    np.testing.assert_array_equal(alone["orientation"][:last], means["orientation"][:last])
    reported = mode.run(prepare(short_session))
    np.testing.assert_allclose(np.asarray(reported.R), means["orientation"][: len(idx)], atol=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("filt", [EKF(), UKF()], ids=["ekf", "ukf"])
def test_the_lags_prediction_and_gain_are_the_filters_and_the_smoothers(short_session, filt):
    """The lag's one call per step (``predict_with_gain``: one transition Jacobian, or one set of
    sigma points) gives the filter's prediction, constrained, and the smoother's gain of it."""
    mode = get_mode("ekf")
    inputs = mode.arm_inputs(prepare(short_session))
    run = filter_session(mode, inputs, bucket=False)
    system, f = run.system, run.filtered

    @jax.jit
    def both(x, P, dt):
        x_ref, P_ref = filt.predict(system, x, P, dt)
        x_ref = system.space.constrain(x_ref)
        G_ref = filt.smoother_gain(system, x, P, x_ref, P_ref, dt)
        return filt.predict_with_gain(system, x, P, dt), (x_ref, P_ref, G_ref)

    for i in (5, 60):
        x = jax.tree_util.tree_map(lambda a, i=i: a[i], f.filtered_means)
        P, dt = f.filtered_covariances[i], run.events.t[i + 1] - run.events.t[i]
        (x_p, P_p, G), (x_ref, P_ref, G_ref) = both(x, P, dt)
        for key in x_ref:
            np.testing.assert_allclose(x_p[key], x_ref[key], atol=1e-12)
        np.testing.assert_allclose(P_p, P_ref, atol=1e-14)
        np.testing.assert_allclose(G, G_ref, rtol=1e-8, atol=1e-10)
        assert float(jnp.abs(G).max()) > 0.5  # a gain, not zeros


@pytest.mark.slow
def test_filterpy_ekf_on_the_arm_model_follows_the_same_trajectory(short_session):
    """filterpy's ExtendedKalmanFilter with the bridge's callables (additive rotation-vector
    update) against the error-state JAX EKF on the same models and data."""
    inputs = prepare(short_session)
    mode = get_mode("ekf", heading_bias=False, gate_probability=1.0)
    system = arm_system(inputs, mode)
    events, cam_index = session_events(inputs)
    start = initial_state(inputs, system, mode)
    x0, P0, t0 = start.mean, start.covariance, start.time
    ours = run_filter(EKF(), system, events, x0, P0, t0)
    wrists = filterpy_arm_ekf(inputs, mode)()
    means = jax.tree_util.tree_map(lambda a: a[cam_index], ours.filtered_means)
    ours_wrist = np.asarray(jax.vmap(lambda x: wrist_of(x, inputs.geometry))(means))
    diff = np.linalg.norm(wrists - ours_wrist, axis=1)
    assert np.median(diff) < 1e-3 and diff.max() < 5e-3


@pytest.mark.slow
def test_float32_agrees_with_float64(sessions):
    s = sessions["reach"].session
    mode = get_mode("ekf")
    r64 = mode.run(prepare(s, jnp.float64))
    r32 = mode.run(prepare(s, jnp.float32))
    assert r32.wrist.dtype == jnp.float32
    diff = np.linalg.norm(np.asarray(r32.wrist, float) - np.asarray(r64.wrist), axis=1)
    assert np.median(diff) < 5e-4 and diff.max() < 5e-3


def test_one_parameter_table_reaches_the_model_objects():
    """A mode's user-facing settings are paths into its model objects, in the user's units."""
    from models.noise import Cauchy, Huber, Isotropic, Robust

    mode = get_mode("ekf", imu_noise_deg=2.0, pixel_noise_px=3.0, q_rotation=7.0, camera_model="ray_sphere")
    assert mode.imu.noise == Isotropic(pytest.approx(np.radians(2.0)))
    assert mode.camera.noise.sigma == 3.0 and type(mode.camera).__name__ == "RaySphereWrist"
    assert mode.process.q_rotation == 7.0
    values = mode.parameter_values()
    assert values["imu_noise_deg"] == pytest.approx(2.0) and values["camera_model"] == "ray_sphere"
    assert get_mode("ekf", **values).parameter_values() == values  # the table round-trips
    for name in ("ekf", "ukf", "rts", "batch"):  # the defaults too: epsilon does not apply to pixels
        values = get_mode(name).parameter_values()
        assert "epsilon" not in values and values["camera_model"] == "pixel"
        assert get_mode(name, **values).parameter_values() == values
    assert get_mode("ekf", camera_model="ray_sphere", epsilon=0.05).camera.epsilon == 0.05
    with pytest.raises(ValueError, match="epsilon applies to the ray_sphere"):
        get_mode("ekf", epsilon=0.05)
    with pytest.raises(ValueError, match="camera_model 'fisheye'"):
        get_mode("ekf", camera_model="fisheye")
    with pytest.raises(ValueError, match="has no parameter 'sigma_px'"):
        get_mode("ekf", sigma_px=2.0)
    batch = get_mode("batch", robust_loss="huber", robust_threshold=2.0, pixel_noise_px=2.5)
    assert batch.camera.noise == Robust(Huber(2.0), Isotropic(2.5))
    assert get_mode("batch").camera.noise == Robust(Cauchy(3.0), Isotropic(1.5))
    assert get_mode("ukf", sigma_alpha=0.3).points.alpha == 0.3


@pytest.mark.slow
def test_realistic_setup_keeps_the_filter_within_the_paper_rule():
    """``--realistic-setup`` (taped lengths, camera pose and clock off, sensor 3 deg off the humerus,
    band 2 cm from the wrist, a carrying angle, shoulder motion), no calibration: the ekf with the
    forearm's deviation in the state gates no frame and has a lower wrist p95 than the paper's rule.
    (Measured on 12 s of abduction: p95 4.7 vs 5.8 cm, mean 2.9 vs 2.7 cm: the issue's targets need
    the set-up calibrated.)"""
    from sensors.simulate import REALISTIC_SETUP

    arm = {"carrying_angle_deg": 10.0, "shoulder_motion_m": 0.02}  # the preset's arm before REAL_ARM
    sim = simulate(seconds=12.0, seed=2, exercise="abduction", video=False, **REALISTIC_SETUP, **arm)
    geo = replay(sim.session, "geometric").metrics
    dev = replay(sim.session, get_mode("ekf", forearm_deviation=True)).metrics
    assert dev["camera_rejected"] <= 0.05 * dev["frames"]
    assert dev["wrist"]["p95_cm"] < 0.9 * geo["wrist"]["p95_cm"]
    assert dev["wrist"]["mean_cm"] < 1.15 * geo["wrist"]["mean_cm"]
