"""Clinical measures (estimator.analysis.measures) against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from estimator.analysis import measures as M
from estimator.core.smoother import SmootherResult, sample_smoothed


def min_jerk(tau):
    """Minimum-jerk position profile 0 -> 1 over tau in [0, 1] and its speed (per unit duration)."""
    tau = np.clip(tau, 0.0, 1.0)
    return 10 * tau**3 - 15 * tau**4 + 6 * tau**5, 30 * tau**2 * (1 - tau) ** 2


def test_ldlj_of_a_minimum_jerk_reach_is_minus_ln_204_8_whatever_its_size():
    # integral of jerk^2 = 720 D^2 / T^5 and v_peak = 1.875 D / T give T^3 / v_peak^2 * 720 D^2 / T^5 = 204.8
    for D, T, fs in ((0.3, 1.0, 200.0), (0.05, 2.5, 100.0)):
        t = np.arange(0, T + 1e-9, 1 / fs)
        _, v = min_jerk(t / T)
        vel = np.stack([v * D / T, 0 * v, 0 * v], -1)
        assert M.log_dimensionless_jerk(vel, fs) == pytest.approx(-math.log(204.8), rel=0.01)
    # a jerkier movement (a tremor on top) scores lower
    t = np.arange(0, 1.0, 1 / 200)
    _, v = min_jerk(t)
    shaky = v + 0.1 * np.sin(2 * np.pi * 8 * t)
    assert M.log_dimensionless_jerk(shaky, 200) < M.log_dimensionless_jerk(v, 200) - 1.0


def _sparc_continuous(T=1.0, cutoff=10.0, threshold=0.05):
    """SPARC of the minimum-jerk speed from its continuous Fourier transform (quadrature), an
    independent check of the FFT version."""

    def mag(f):
        re = quad(lambda t: min_jerk(t / T)[1] * math.cos(2 * math.pi * f * t), 0, T)[0]
        im = quad(lambda t: min_jerk(t / T)[1] * math.sin(2 * math.pi * f * t), 0, T)[0]
        return math.hypot(re, im)

    f = np.linspace(0, cutoff, 2001)
    m = np.array([mag(x) for x in f])
    m /= m[0]
    last = np.flatnonzero(m >= threshold)[-1]
    f, m = f[: last + 1], m[: last + 1]
    return -np.sum(np.sqrt((np.diff(f) / (f[-1] - f[0])) ** 2 + np.diff(m) ** 2))


@pytest.mark.slow
def test_sparc_of_a_minimum_jerk_speed_matches_the_continuous_spectrum_and_is_dimensionless():
    reference = _sparc_continuous()
    t = np.arange(0, 1.0 + 1e-9, 1 / 100)
    v = min_jerk(t)[1]
    value = M.sparc(v, 100)
    assert value == pytest.approx(reference, rel=0.02)
    assert -2.0 < value < -1.3
    # amplitude and duration do not change it
    t2 = np.arange(0, 2.0 + 1e-9, 1 / 100)
    assert M.sparc(3.0 * min_jerk(t2 / 2.0)[1], 100) == pytest.approx(value, rel=0.02)
    # two sub-movements are less smooth than one
    two = np.concatenate([v, v[1:]])
    assert M.sparc(two, 100) < value - 0.3


def test_speed_peaks_counts_sub_movements_once_each():
    t = np.arange(0, 1.0 + 1e-9, 1 / 100)
    v = min_jerk(t)[1]
    assert M.speed_peaks(v, 0.1, 0.1) == 1
    assert M.speed_peaks(np.concatenate([v, v[1:]]), 0.1, 0.1) == 2
    assert M.speed_peaks(np.concatenate([v, 0.95 * v[1:]]), 2.0, 0.1) == 0  # none above the height
    plateau = np.concatenate([[0, 0.5], np.ones(5), [0.5, 0]])
    assert M.speed_peaks(plateau, 0.1, 0.1) == 1


def test_elevation_and_plane_of_the_upper_arm():
    s = np.zeros(3)
    cases = {
        (0.0, 0.0, -0.3): (0.0, None),  # hanging down
        (0.3, 0.0, 0.0): (90.0, 0.0),  # forward flexion
        (0.0, -0.3, 0.0): (90.0, -90.0),  # abduction of a right arm
        (0.0, 0.0, 0.3): (180.0, None),
        (0.15, 0.15, -0.15 * math.sqrt(2)): (45.0, 45.0),
    }
    for elbow, (elev, plane) in cases.items():
        assert M.elevation_deg(s, np.array(elbow)) == pytest.approx(elev, abs=1e-9)
        if plane is not None:
            assert M.plane_of_elevation_deg(s, np.array(elbow)) == pytest.approx(plane, abs=1e-9)


UL, FL = 0.30, 0.27
A0, A1 = math.radians(20), math.radians(110)  # flexion at rest and at the target


def _elbow_exercise(
    reps=3, move=1.5, hold=0.8, rest=1.0, fs=30.0, jitter=None, elevation=0.0, plane=0.0, back=1.0
):
    """A still upper arm (hanging down, or at ``elevation`` deg in ``plane`` deg) and a flexion sweep
    A0 -> A1 -> A0 per repetition (minimum-jerk out in ``move`` s, a hold at the target, back in
    ``back`` x ``move`` s, a rest): every measure known by hand."""
    period = (1 + back) * move + hold + rest
    t = np.arange(0, rest + reps * period + 1e-9, 1 / fs)
    phase = np.zeros_like(t)
    for k in range(reps):
        t0 = rest + k * period
        up = min_jerk((t - t0) / move)[0]
        down = min_jerk((t - t0 - move - hold) / (back * move))[0]
        inside = (t >= t0) & (t < t0 + period)
        phase = np.where(inside, up - down, phase)
    alpha = A0 + (A1 - A0) * phase
    e, p = math.radians(elevation), math.radians(plane)
    u = np.array([math.sin(e) * math.cos(p), math.sin(e) * math.sin(p), -math.cos(e)])  # upper arm
    v = np.array([1.0, 0.0, 0.0]) - u[0] * u  # the forearm flexes forward, in the plane of u and x
    v /= np.linalg.norm(v)
    elbow = np.tile(UL * u, (len(t), 1))
    wrist = elbow + FL * (np.cos(alpha)[:, None] * u + np.sin(alpha)[:, None] * v)
    if jitter is not None:
        wrist = wrist + jitter(t)
    return M.Trajectory(t, np.zeros_like(elbow), elbow, wrist), dict(
        period=period, move=move, hold=hold, rest=rest
    )


def _onset_fraction(fraction):
    """tau where the minimum-jerk speed reaches ``fraction`` of its peak (1.875)."""
    from scipy.optimize import brentq

    return brentq(lambda x: 30 * x**2 * (1 - x) ** 2 - fraction * 1.875, 1e-9, 0.5)


def test_repetitions_and_their_measures_on_a_hand_built_exercise():
    traj, p = _elbow_exercise()
    m = M.measure_session(traj)
    assert m.count == 3 and m.skipped == 0
    tau = _onset_fraction(M.DEFAULTS["fraction"])  # the session's peak is each movement's peak
    expected_mt = 2 * p["move"] + p["hold"] - 2 * tau * p["move"]
    # the span runs from onset to offset: the slow first and last min_jerk(tau) of the sweep lie outside
    sweep = (A1 - A0) * (1 - min_jerk(tau)[0])
    for k, row in enumerate(m.rows):
        assert row["repetition"] == k + 1
        assert row["onset_s"] == pytest.approx(p["rest"] + k * p["period"] + tau * p["move"], abs=0.06)
        assert row["movement_time_s"] == pytest.approx(expected_mt, abs=0.08)
        assert row["elbow_rom_deg"] == pytest.approx(math.degrees(sweep), abs=0.5)
        assert row["elbow_max_deg"] == pytest.approx(math.degrees(A1), abs=0.5)
        assert row["elevation_range_deg"] == pytest.approx(0.0, abs=1e-6)
        assert row["elevation_max_deg"] == pytest.approx(0.0, abs=1e-6)
        # out and back along the arc; the part before onset / after offset is slow and short
        assert row["path_length_m"] == pytest.approx(2 * FL * sweep, rel=0.03)
        assert row["straightness"] == pytest.approx(2 * math.sin(sweep / 2) / sweep, rel=0.02)
        peak_v = FL * (A1 - A0) * 1.875 / p["move"]
        assert row["peak_speed_m_s"] == pytest.approx(peak_v, rel=0.05)
        assert row["speed_peaks"] == 2
        # the wrist is farthest from the shoulder with the elbow most extended: at onset
        a_on = A1 - sweep
        wrist_far = np.array([0, 0, -UL]) + FL * np.array([math.sin(a_on), 0, -math.cos(a_on)])
        assert row["reach_extent_m"] == pytest.approx(np.linalg.norm(wrist_far), abs=5e-4)
        assert math.isnan(row["shoulder_displacement_m"])  # a fixed shoulder
    s = M.summarise(m)
    mt = m.column("movement_time_s")
    assert s["movement_time_s"]["mean"] == pytest.approx(mt.mean())
    assert s["movement_time_s"]["sd"] == pytest.approx(mt.std(ddof=1))
    assert abs(s["elbow_rom_deg"]["trend"]) < 0.1  # the same sweep every time


def test_elevation_plane_and_time_to_peak_with_a_raised_arm_and_a_slower_return():
    traj, p = _elbow_exercise(elevation=30.0, plane=-45.0, back=1.25)
    m = M.measure_session(traj)
    assert m.completed == 3
    tau = _onset_fraction(M.DEFAULTS["fraction"])
    for row in m.rows:
        assert row["elevation_max_deg"] == pytest.approx(30.0, abs=1e-6)
        assert row["elevation_range_deg"] == pytest.approx(0.0, abs=1e-6)
        assert row["elevation_plane_deg"] == pytest.approx(-45.0, abs=1e-6)
        assert row["elbow_max_deg"] == pytest.approx(math.degrees(A1), abs=0.5)
        # the faster outward movement holds the peak, at the middle of its own duration
        assert row["peak_speed_time_s"] == pytest.approx((0.5 - tau) * p["move"], abs=0.05)
        assert row["peak_speed_m_s"] == pytest.approx(FL * (A1 - A0) * 1.875 / p["move"], rel=0.05)


def test_a_long_gap_leaves_its_repetition_out_a_short_one_is_bridged():
    traj, p = _elbow_exercise()
    t = traj.t
    for start, length, skipped in ((p["rest"] + p["period"] + 0.5, 1.0, 1), (p["rest"] + 0.6, 0.2, 0)):
        w = traj.wrist.copy()
        w[(t >= start) & (t < start + length)] = np.nan
        m = M.measure_session(M.Trajectory(t, traj.shoulder, traj.elbow, w))
        assert (m.count, m.skipped) == (3 - skipped, skipped)


def test_a_session_that_ends_at_the_target_ends_with_a_reach():
    traj, p = _elbow_exercise(reps=2)
    t = traj.t
    # a third movement out, and the recording stops 1 s after it, the hand still at the target
    t0 = p["rest"] + 2 * p["period"]
    t_end = np.arange(t[-1] + 1 / 30, t0 + p["move"] + 1.0, 1 / 30)
    alpha = A0 + (A1 - A0) * min_jerk((t_end - t0) / p["move"])[0]
    elbow = np.tile([0.0, 0.0, -UL], (len(t_end), 1))
    wrist = elbow + FL * np.stack([np.sin(alpha), 0 * alpha, -np.cos(alpha)], -1)
    joined = M.Trajectory(
        np.concatenate([t, t_end]),
        np.zeros((len(t) + len(t_end), 3)),
        np.concatenate([traj.elbow, elbow]),
        np.concatenate([traj.wrist, wrist]),
    )
    m = M.measure_session(joined)
    assert m.count == 3 and [r["returned"] for r in m.rows] == [True, True, False]
    tau = _onset_fraction(M.DEFAULTS["fraction"])
    assert m.rows[2]["movement_time_s"] == pytest.approx((1 - 2 * tau) * p["move"], abs=0.08)
    assert m.rows[2]["speed_peaks"] == 1
    # cut in the middle of the movement instead: an unfinished movement is not measured
    cut = joined.t < t0 + 0.5 * p["move"]
    part = M.Trajectory(joined.t[cut], joined.shoulder[cut], joined.elbow[cut], joined.wrist[cut])
    assert M.measure_session(part).count == 2


def test_noise_at_rest_is_not_a_movement():
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.004, (2000, 3))
    traj, _ = _elbow_exercise(jitter=lambda t: noise[: len(t)])
    assert M.measure_session(traj).count == 3


def test_trends_and_the_shoulder_displacement():
    traj, p = _elbow_exercise(reps=4)
    # the shoulder rises by 2 cm and comes back during the second repetition only
    t0 = p["rest"] + p["period"]
    inside = (traj.t > t0) & (traj.t < t0 + 2 * p["move"] + p["hold"])
    lift = np.where(inside, 0.02 * np.sin(np.pi * (traj.t - t0) / (2 * p["move"] + p["hold"])), 0.0)
    sh = np.stack([0 * lift, 0 * lift, lift], -1)
    moved = M.Trajectory(traj.t, sh, traj.elbow + sh, traj.wrist + sh, moving_shoulder=True)
    m = M.measure_session(moved)
    d = m.column("shoulder_displacement_m")
    at_onset = np.interp(m.rows[1]["onset_s"], traj.t, lift)
    assert d[1] == pytest.approx(0.02 - at_onset, abs=0.001) and np.all(d[[0, 2, 3]] < 0.002)
    # a movement that slows by 10 % each repetition has a positive movement-time trend
    rows = [dict(r, movement_time_s=3.0 * 1.1**k) for k, r in enumerate(m.rows)]
    m.rows = rows
    s = M.summarise(m)
    assert s["movement_time_s"]["trend"] == pytest.approx(
        np.polyfit(np.arange(4), 3.0 * 1.1 ** np.arange(4), 1)[0]
    )
    assert s["movement_time_s"]["trend"] > 0.3


def test_intervals_are_centred_on_the_estimate_and_widen_with_the_spread():
    traj, _ = _elbow_exercise()
    base = M.measure_session(traj)
    same = M.measure_intervals(base, [traj] * 5)
    for k, row in enumerate(base.rows):
        lo, hi = same[k]["elbow_rom_deg"]
        assert lo == pytest.approx(row["elbow_rom_deg"]) and hi == pytest.approx(row["elbow_rom_deg"])
    rng = np.random.default_rng(1)
    draws = []
    for scale in rng.normal(1.0, 0.05, 40):  # forearm-length uncertainty of 5 %
        draws.append(
            M.Trajectory(traj.t, traj.shoulder, traj.elbow, traj.elbow + scale * (traj.wrist - traj.elbow))
        )
    iv = M.measure_intervals(base, draws)
    for k, row in enumerate(base.rows):
        lo, hi = iv[k]["reach_extent_m"]
        assert lo < row["reach_extent_m"] < hi
        assert 0.02 < (hi - lo) / row["reach_extent_m"] < 0.4
        lo, hi = iv[k]["elbow_rom_deg"]  # the angle depends on the length only through the onset
        assert hi - lo < 2.0


def test_margins_widen_each_interval_and_a_measure_without_one_has_none():
    """With margins (the real-arm calibration's), each interval grows by its measure's margin on
    either side and a measure without a margin gets NaN: no interval to trust."""
    traj, _ = _elbow_exercise()
    base = M.measure_session(traj)
    rng = np.random.default_rng(2)
    draws = [
        M.Trajectory(traj.t, traj.shoulder, traj.elbow, traj.elbow + s * (traj.wrist - traj.elbow))
        for s in rng.normal(1.0, 0.05, 40)
    ]
    plain = M.measure_intervals(base, draws, 0.9)
    wide = M.measure_intervals(base, draws, 0.9, {"reach_extent_m": 0.01, "elbow_rom_deg": 2.0})
    for p, w in zip(plain, wide, strict=True):
        assert w["reach_extent_m"] == pytest.approx(
            (p["reach_extent_m"][0] - 0.01, p["reach_extent_m"][1] + 0.01)
        )
        assert w["elbow_rom_deg"] == pytest.approx((p["elbow_rom_deg"][0] - 2.0, p["elbow_rom_deg"][1] + 2.0))
        assert np.isnan(w["speed_peaks"]).all() and np.isfinite(p["speed_peaks"]).all()
    cal = M.REAL_ARM_INTERVALS
    assert set(cal["margins"]) == set(cal["coverage"]) and "speed_peaks" not in cal["margins"]
    assert cal["level"] == 0.9 and all(m > 0 for m in cal["margins"].values())


class _Euclidean:
    def boxplus(self, x, d):
        return x + d

    def constrain(self, x):
        return x


@pytest.mark.slow
def test_backward_sampling_reproduces_the_smoothed_joint_covariance():
    """On a Gauss-Markov chain x_k+1 = a x_k + w (2 states), the draws' covariances equal P_k|N,
    the cross-covariances C_k, and the lag-2 covariance C_0 P_1⁻¹ C_1 (Markov)."""
    import jax  # float64 (tests/conftest.py)

    A = np.array([[0.9, 0.2], [-0.1, 0.8]])
    Q = np.array([[0.05, 0.01], [0.01, 0.03]])
    n = 6
    # the joint prior covariance of the chain, conditioned on a noisy observation of x_3
    P0 = np.eye(2)
    blocks = [[None] * n for _ in range(n)]
    cov = [P0]
    for _ in range(n - 1):
        cov.append(A @ cov[-1] @ A.T + Q)
    for i in range(n):
        for j in range(n):
            lo, hi = min(i, j), max(i, j)
            B = np.linalg.matrix_power(A, hi - lo) @ cov[lo]
            blocks[i][j] = B if i >= j else B.T
    S = np.block(blocks)
    H = np.zeros((2, 2 * n))
    H[:, 6:8] = np.eye(2)
    R = 0.01 * np.eye(2)
    K = S @ H.T @ np.linalg.inv(H @ S @ H.T + R)
    post = S - K @ H @ S
    Pk = np.stack([post[2 * i : 2 * i + 2, 2 * i : 2 * i + 2] for i in range(n)])
    Ck = np.stack([post[2 * i : 2 * i + 2, 2 * i + 2 : 2 * i + 4] for i in range(n - 1)])
    sm = SmootherResult(np.zeros((n, 2)), Pk, Ck)
    draws = np.asarray(sample_smoothed(_Euclidean(), sm, jax.random.PRNGKey(0), 20000))
    emp = np.cov(draws.reshape(len(draws), -1).T)
    np.testing.assert_allclose(emp, post, atol=0.03 * np.abs(post).max())
    assert np.abs(draws.mean(0)).max() < 0.03
    # float32, as the command line computes
    sm32 = SmootherResult(np.zeros((n, 2), np.float32), Pk.astype(np.float32), Ck.astype(np.float32))
    d32 = np.asarray(sample_smoothed(_Euclidean(), sm32, jax.random.PRNGKey(1), 20000))
    assert d32.dtype == np.float32 and np.isfinite(d32).all()
    np.testing.assert_allclose(np.cov(d32.reshape(len(d32), -1).T), post, atol=0.04 * np.abs(post).max())


def test_bad_input_is_a_clear_error():
    t = np.arange(10) / 30
    with pytest.raises(ValueError, match="shape"):
        M.Trajectory(t, np.zeros((10, 3)), np.zeros((9, 3)), np.zeros((10, 3)))
    with pytest.raises(ValueError, match="increase"):
        M.Trajectory(t[::-1], np.zeros((10, 3)), np.zeros((10, 3)), np.zeros((10, 3)))
    traj, _ = _elbow_exercise()
    with pytest.raises(TypeError, match="unknown measure setting"):
        M.measure_session(traj, cutoff=3)
    nan = np.full((10, 3), np.nan)
    with pytest.raises(ValueError, match="fewer than 2 rows"):
        M.measure_session(M.Trajectory(t, np.zeros((10, 3)), nan, nan))
