"""Hostile sessions through the filters (issue 17, part 4): the numerical invariants hold.

1,000 short hostile sessions (``sensors.simulate.hostile_session``) through the vectorised EKF;
every replay keeps finite estimates, the flexion limits and symmetric positive semi-definite
position covariances (``estimator.analysis.robustness.problems``). One session of each hostile kind is
checked at every event (the full state covariance positive definite, filtered and smoothed), and
a sample runs in float32 against float64. ``examples/robustness.py`` runs 10,000, longer.
"""

import collections

import jax.numpy as jnp
import numpy as np
import pytest

from estimator.analysis.robustness import problems, replay_hostile, state_covariance_problems
from sensors.simulate import HOSTILE_KINDS, hostile_session

N = 1000
SECONDS, STILL_SECONDS = 0.4, 3.0  # short ones in CI; the script runs minutes


@pytest.fixture(scope="module")
def ekf_runs():
    return replay_hostile(range(N), "ekf", SECONDS, STILL_SECONDS, chunk_size=128)


def _final_quarter_wrist_cm(session, rep):
    r, truth = rep.result, session.truth
    t = np.asarray(r.t, float)
    tail = t >= t[0] + 0.75 * (t[-1] - t[0])
    true = np.stack([np.interp(t, truth["t"], truth[f"wrist_{a}"]) for a in "xyz"], -1)
    err = np.linalg.norm(np.asarray(r.wrist, float) - true, axis=1)[tail]
    return 100 * np.nanmedian(err) if np.isfinite(err).any() else np.nan


@pytest.mark.slow
def test_a_thousand_hostile_sessions_keep_the_invariants_through_the_ekf(ekf_runs):
    sessions, reps = ekf_runs
    kinds = collections.Counter(k for s in sessions for k in s.meta["hostile"])
    assert set(kinds) == set(HOSTILE_KINDS) and min(kinds.values()) >= 100  # every kind, often
    broken = [(s.meta["hostile"], p) for s, r in zip(sessions, reps, strict=True) if (p := problems(s, r))]
    assert broken == []
    # The re-initialisations (where the innovations said the state had diverged and the filter
    # re-seeded from the camera's geometric solution) are reported with their times.
    reinit = np.array([r.metrics["camera_reinitialized"] for r in reps])
    listed = [len(r.metrics["camera_reinitialized_t"]) for r in reps]
    np.testing.assert_array_equal(listed, np.minimum(reinit, 20))  # their times, the first 20
    assert reinit.sum() > 0
    # Dependable, not only finite: where the camera sees the band at all, the wrist stays close.
    seen = [
        r.metrics["wrist"]["mean_cm"]
        for s, r in zip(sessions, reps, strict=True)
        if "camera_lost" not in s.meta["hostile"]
    ]
    assert np.median(seen) < 1.5 and np.percentile(seen, 75) < 3.0


@pytest.mark.slow
def test_the_invariants_are_checks_that_can_fail(ekf_runs):
    """``problems`` reports a non-finite estimate, a flexion past a limit and a covariance that is
    not positive semi-definite (else the test above proves nothing)."""
    import dataclasses

    sessions, reps = ekf_runs
    s, rep = sessions[0], reps[0]
    r = rep.result
    k = np.flatnonzero(np.isfinite(np.asarray(r.wrist, float)).all(axis=1))[:3]  # estimated rows
    wrist = np.array(r.wrist, float)
    wrist[k[0]] = np.nan
    flexion = np.array(r.flexion, float)
    flexion[k[1]] = float(s.geometry.flexion_max) + 0.01
    cov = np.array(r.wrist_cov, float)
    cov[k[2]] = -np.eye(3) * 1e-4
    bad = dataclasses.replace(rep, result=dataclasses.replace(r, wrist=wrist, flexion=flexion, wrist_cov=cov))
    found = " | ".join(problems(s, bad))
    assert "wrist: not finite at 1" in found and "flexion: 1 frames outside" in found
    assert "wrist_cov: not positive semi-definite" in found
    assert state_covariance_problems(np.stack([np.eye(2), np.diag([1.0, 0.0])])) == [
        "state covariance: not positive definite (row 1: 0.0e+00)"
    ]


@pytest.mark.slow
def test_state_covariances_stay_positive_definite_at_every_event():
    """One session of each hostile kind, at every event: the filtered, predicted and smoothed
    state covariances are finite, symmetric and positive definite."""
    from estimator.core.kalman import EKF, bucket_length, pad_events, run_filter
    from estimator.core.smoother import rts_smoother
    from estimator.fusion.inputs import prepare
    from estimator.modes import get_mode
    from estimator.modes.filters import arm_system, initial_state, session_events

    mode = get_mode("ekf")
    jobs = []
    for k, kind in enumerate(HOSTILE_KINDS):
        inputs = prepare(hostile_session(k, (kind,), seconds=SECONDS, still_seconds=STILL_SECONDS))
        jobs.append((kind, inputs, session_events(inputs)[0]))
    n = bucket_length(max(ev.t.shape[0] for _, _, ev in jobs))  # one compiled program for all
    for kind, inputs, events in jobs:
        system = arm_system(inputs, mode)
        start = initial_state(inputs, system, mode)
        events = pad_events(events, n)
        f = run_filter(EKF(), system, events, start.mean, start.covariance, start.time)
        sm = rts_smoother(EKF(), system, events, f)
        for name, C in (
            ("filtered", f.filtered_covariances),
            ("predicted", f.predicted_covariances),
            ("smoothed", sm.smoothed_covariances),
        ):
            assert state_covariance_problems(C) == [], (kind, name)


@pytest.mark.slow
def test_float32_agrees_with_float64_on_hostile_sessions(ekf_runs):
    """48 of the sessions (of one padded length: one compiled program) in float32: no invariant
    broken, and the wrist within the documented tolerance of float64 (docs/results/reliability.md; per
    session the largest difference: float32 rounding can flip a gate decision, which moves a
    frame's estimate by centimetres, so the tolerance is on the median and the 90th percentile)."""
    from estimator.core.kalman import bucket_length

    sessions, reps = ekf_runs
    size = [bucket_length(len(s.imu) + len(s.camera) + 1) for s in sessions]
    seeds = [k for k in range(N) if size[k] == 64][:48]
    s32, r32 = replay_hostile(seeds, "ekf", SECONDS, STILL_SECONDS, chunk_size=48, dtype=jnp.float32)
    assert [p for s, r in zip(s32, r32, strict=True) if (p := problems(s, r))] == []
    worst = []
    for k, b in zip(seeds, r32, strict=True):
        d = np.linalg.norm(
            np.asarray(reps[k].result.wrist, float) - np.asarray(b.result.wrist, float), axis=1
        )
        worst.append(100 * np.nanmax(d) if np.isfinite(d).any() else 0.0)
    assert np.median(worst) < 0.01 and np.percentile(worst, 90) < 0.5  # cm


@pytest.mark.slow
def test_unix_time_stamps_fuse_in_float32_as_relative_ones_in_float64():
    """Found by the hostile sessions: float32 rounds 1.7e9 s to 128 s, and a session stamped with
    Unix times lost its clock (ekf 14 cm off, geometric no estimate). Inputs count from the first
    IMU sample (estimator.fusion.inputs.time_origin); results come back at the session's own times."""
    import copy

    from estimator.fusion.inputs import prepare, time_origin
    from estimator.replay import replay
    from tests.ideal import simulate

    plain = simulate(seconds=2.0, seed=3, video=False).session
    stamped = copy.deepcopy(plain)
    for table in (stamped.imu, stamped.camera, stamped.truth):
        table.data["t"] = table.data["t"] + 1.7e9
    assert time_origin(stamped) == 1.7e9 and float(prepare(stamped, jnp.float32).imu_t[1]) == pytest.approx(
        0.01
    )
    for mode in ("geometric", "ekf"):
        ref = replay(plain, mode, dtype=jnp.float64)
        got = replay(stamped, mode, dtype=jnp.float32)
        np.testing.assert_array_equal(np.asarray(got.result.t), stamped.camera["t"])
        np.testing.assert_allclose(np.asarray(got.result.wrist), np.asarray(ref.result.wrist), atol=2e-3)
        assert got.metrics["wrist"]["mean_cm"] < 1.0, mode


def test_a_pause_of_both_streams_is_predicted_as_max_prediction_s():
    """The arm's motion blocks are predicted over at most max_prediction_s (1 s); the heading bias
    random-walks over the whole pause."""
    from models.dynamics import ConstantRateArm
    from models.state import HEADING_BIAS, arm_space

    space = arm_space(heading_bias=True)
    proc = ConstantRateArm()
    Q1, Q1000 = np.asarray(proc.noise(space, 1.0)), np.asarray(proc.noise(space, 1000.0))
    h = space.index(HEADING_BIAS)
    motion = np.ones(space.dim, bool)
    motion[h] = False
    np.testing.assert_array_equal(Q1000[np.ix_(motion, motion)], Q1[np.ix_(motion, motion)])
    np.testing.assert_allclose(Q1000[h, h], 1000 * Q1[h, h])
    x = space.make(jnp.float64, orientation=np.eye(3), flexion=1.0)
    x["angular_velocity"] = jnp.array([0.3, 0.0, 0.0])
    a, b = proc.predict(space, x, 1.0), proc.predict(space, x, 1000.0)
    np.testing.assert_array_equal(np.asarray(a["orientation"]), np.asarray(b["orientation"]))
