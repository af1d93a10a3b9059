"""Noise that matches the data: the filters learn the camera noise's scale from the innovations
(``noise_adaptation``, :class:`models.noise.NoiseAdaptation`), measured on simulated sessions whose
tracked pixels are noisier than the stated 1.5 px."""

import jax.numpy as jnp
import numpy as np
import pytest

from estimator import get_mode, prepare, replay
from estimator.many import replay_many
from estimator.modes.filters import filter_session
from models.noise import NoiseAdaptation
from tests.ideal import simulate
from tests.paths import ROOT

# the filters' maths on the simulator's ideal arm: modes by name start from IDEAL_ARM (tests/conftest.py)
IDEAL_ARM_SIMULATOR = True

ADAPT = {"noise_adaptation": True}


@pytest.fixture(scope="module")
def noisy():
    """10 s of reaching, the band tracked with 5 px noise (the modes state 1.5 px)."""
    return simulate(seed=21, exercise="reach", seconds=10.0, video=False, pixel_noise_px=5.0).session


@pytest.fixture(scope="module")
def runs(noisy):
    out = {"geometric": replay(noisy, get_mode("geometric"))}
    for name in ("ekf", "ukf", "rts"):
        out[name] = replay(noisy, get_mode(name))
        out[name, "adapt"] = replay(noisy, get_mode(name, **ADAPT))
    return out


def _gated(m):
    return m["camera_rejected"] / (m["camera_rejected"] + m["camera_updates"])


def test_the_scale_rule():
    a = NoiseAdaptation(enabled=True, window=20.0, prior_count=2.0, cap=4.0, scale_min=1.0, scale_max=50.0)
    step = lambda s, q, t, n=100.0: float(a.next_scale(jnp.asarray(s), n, q, t, 2))  # noqa: E731
    # innovations as large as predicted leave the scale alone
    assert step(2.0, 5.0, 5.0) == pytest.approx(2.0)
    # each measurement's estimate is lambda + (q - t) / d, followed over `window` measurements
    assert step(2.0, 7.0, 5.0) == pytest.approx(2.0 + (3.0 - 2.0) / 20.0)
    # ... and as a running mean over the first ones, after prior_count measurements of lambda = 1
    assert step(1.0, 7.0, 5.0, n=0.0) == pytest.approx(1.0 + (2.0 - 1.0) / 3.0)
    assert step(1.0, 7.0, 5.0, n=5.0) == pytest.approx(1.0 + (2.0 - 1.0) / 8.0)
    # an outlier's estimate is capped at cap * lambda: it moves lambda by (cap - 1) / window at most
    assert step(2.0, 1e6, 5.0) == pytest.approx(2.0 + (8.0 - 2.0) / 20.0)
    # never below scale_min (the stated noise), never above scale_max
    assert step(1.0, 0.0, 5.0) == pytest.approx(1.0)
    assert step(49.9, 1e6, 5.0) == pytest.approx(50.0)
    assert step(3.0, 0.0, 100.0) == pytest.approx(3.0 - 3.0 / 20.0)


def test_every_noise_scales():
    """``scaled(f)``: the covariance times f, the whitened residual over sqrt(f); a robust noise keeps
    its loss."""
    from models.noise import Cauchy, Diagonal, Full, Isotropic, Robust

    r = jnp.asarray([3.0, -1.0])
    for noise in (
        Isotropic(1.5),
        Diagonal(jnp.asarray([1.0, 2.0])),
        Full.from_covariance(jnp.asarray([[2.0, 0.5], [0.5, 1.0]])),
        Robust(Cauchy(3.0), Isotropic(1.5)),
    ):
        big = noise.scaled(4.0)
        np.testing.assert_allclose(big.covariance(2, r.dtype), 4.0 * noise.covariance(2, r.dtype), rtol=1e-12)
        base = lambda n: n.base if isinstance(n, Robust) else n  # noqa: E731
        np.testing.assert_allclose(base(big).whiten(r), base(noise).whiten(r) / 2.0, rtol=1e-12)
        assert type(big) is type(noise)
    assert Robust(Cauchy(3.0), Isotropic(1.5)).scaled(4.0).loss == Cauchy(3.0)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ekf", "ukf"])
def test_a_larger_pixel_noise_is_learnt(runs, name):
    """With 5 px of real noise against 1.5 stated: without adaptation the camera NIS per degree of
    freedom is far above 2 and the gate refuses a fifth of the frames; with it the NIS is within
    [0.5, 2], under 2 % are gated, the learnt noise is near 5 px and the wrist is better."""
    plain, adapted = runs[name].metrics, runs[name, "adapt"].metrics
    assert plain["camera_mean_nis"] / 2 > 3.0 and _gated(plain) > 0.1
    assert 0.5 <= adapted["camera_mean_nis"] / 2 <= 2.0
    assert _gated(adapted) < 0.02
    assert 4.0 <= adapted["camera_noise_px"]["median"] <= 6.5
    assert adapted["camera_noise_scale"]["median"] == pytest.approx(
        (adapted["camera_noise_px"]["median"] / 1.5) ** 2
    )
    assert adapted["wrist"]["mean_cm"] < 0.8 * plain["wrist"]["mean_cm"]
    assert adapted["wrist"]["mean_cm"] < 0.7 * runs["geometric"].metrics["wrist"]["mean_cm"]
    assert adapted["elbow"]["mean_cm"] <= plain["elbow"]["mean_cm"]
    assert "camera_noise_px" not in plain


@pytest.mark.slow
def test_the_smoother_and_the_map_solver_use_what_the_filter_learnt(noisy, runs):
    """rts smooths the adapted filter; batch weighs the pixels with the camera noise scaled by the
    median of the filter's learnt scale."""
    rts, ekf = runs["rts", "adapt"].metrics, runs["ekf", "adapt"].metrics
    assert rts["wrist"]["mean_cm"] < 0.8 * ekf["wrist"]["mean_cm"]
    assert rts["wrist"]["mean_cm"] < 0.8 * runs["rts"].metrics["wrist"]["mean_cm"]
    plain, adapted = (
        replay(noisy, get_mode("batch")).metrics,
        replay(noisy, get_mode("batch", **ADAPT)).metrics,
    )
    assert adapted["batch_status"] == "successful"
    assert adapted["wrist"]["mean_cm"] < 0.9 * plain["wrist"]["mean_cm"]
    assert adapted["camera_noise_px"] == pytest.approx(ekf["camera_noise_px"])


@pytest.mark.slow
def test_stated_noise_is_kept_where_it_is_right():
    """Pixels with the stated 1.5 px noise: the scale stays near 1 (it never goes below) and the
    estimates are within a millimetre of the plain filter's."""
    s = simulate(seed=22, exercise="mixed", seconds=8.0, video=False).session
    plain, adapted = replay(s, get_mode("ekf")), replay(s, get_mode("ekf", **ADAPT))
    scale = adapted.metrics["camera_noise_scale"]
    assert 1.0 <= scale["median"] <= 1.3
    diff = np.linalg.norm(np.asarray(plain.result.wrist) - np.asarray(adapted.result.wrist), axis=1)
    assert np.nanmean(diff) < 1e-3


@pytest.mark.slow
def test_outliers_are_still_gated():
    """5 px noise and 4 % of frames 20-60 px off: the learnt scale follows the noise, not the
    outliers, and the gate still refuses them."""
    sim = simulate(
        seed=23, exercise="reach", seconds=10.0, video=False, pixel_noise_px=5.0, outlier_fraction=0.04
    )
    mode = get_mode("ekf", **ADAPT)
    run = filter_session(mode, prepare(sim.session))
    outliers = np.asarray(sim.session.meta["simulation"]["outlier_frames"])
    rejected = np.asarray(run.filtered.rejected)[run.camera_index]
    learnt = 1.5 * np.sqrt(np.asarray(run.filtered.noise_scale)[run.camera_index])
    assert outliers.size >= 8
    assert rejected[outliers].mean() >= 0.6  # most far outliers refused
    inliers = np.setdiff1d(np.arange(rejected.size), outliers)
    assert rejected[inliers].mean() < 0.03
    assert 4.0 <= np.median(learnt) <= 7.0


@pytest.mark.slow
def test_vectorised_and_float32_runs_agree(noisy):
    """replay_many's vectorised filter carries the scale as the one-at-a-time filter does; float32
    lands within a millimetre of float64."""
    short = simulate(seed=24, exercise="reach", seconds=4.0, video=False, pixel_noise_px=5.0).session
    sessions = [noisy, short]
    out = replay_many(sessions, get_mode("ekf", **ADAPT), chunk_size=2)
    for s, (got,) in zip(sessions, out, strict=True):
        single = replay(s, get_mode("ekf", **ADAPT))
        np.testing.assert_allclose(np.asarray(got.result.wrist), np.asarray(single.result.wrist), atol=1e-8)
        assert got.metrics["camera_noise_scale"] == pytest.approx(single.metrics["camera_noise_scale"])
    mode = get_mode("ekf", **ADAPT)
    r64, r32 = mode.run(prepare(short, jnp.float64)), mode.run(prepare(short, jnp.float32))
    diff = np.linalg.norm(np.asarray(r32.wrist, float) - np.asarray(r64.wrist), axis=1)
    assert np.nanmedian(diff) < 1e-3


def test_the_command_line_switch(noisy, tmp_path, capsys):
    """`replay --noise-adaptation` (float32, the command line's precision) learns the noise as the
    library does in float64; a mode without a filter refuses the switch with one line and exit 2."""
    import json

    from estimator.app.cli import main
    from sensors.session import write_session

    folder = write_session(noisy, tmp_path / "noisy")
    argv = ["replay", str(folder), "--mode", "ekf", "--noise-adaptation"]
    assert main(argv + ["--out", str(tmp_path / "e.csv"), "--metrics", str(tmp_path / "m.json")]) == 0
    got = json.loads((tmp_path / "m.json").read_text())["camera_noise_px"]["median"]
    assert got == pytest.approx(
        replay(noisy, get_mode("ekf", **ADAPT)).metrics["camera_noise_px"]["median"], abs=0.05
    )
    capsys.readouterr()
    assert main(["replay", str(folder), "--mode", "geometric", "--noise-adaptation"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "noise_adaptation" in err[0]


@pytest.mark.slow
def test_real_arm_settings_learn_the_noise_on_a_real_excerpt():
    """3 s of real drinking (Vicon, tests/data/ue-adl) with virtual sensors whose camera tracks at
    5 px, fused with examples/params/real_arms.json with and without the adaptation. Measured: wrist
    4.07 -> 3.32 cm (geometric 3.48; with the shoulder fixed instead of moving with the humerus,
    3.10: on drinking the rhythm costs), NIS per dof 8.0 -> 1.3, learnt 5.5 px."""
    import json

    from sensors.mocap import VirtualSensors, import_trial, virtual_session

    root = ROOT
    params = json.loads((root / "examples" / "params" / "real_arms.json").read_text())
    assert params["noise_adaptation"] and params["forearm_deviation"]
    data = root / "tests" / "data" / "ue-adl"
    trial = import_trial(data / "ADL001DR1_excerpt.csv", data / "ADL001_static.csv", "R")
    session = virtual_session(trial, VirtualSensors(seed=0, pixel_noise_px=5.0))[0]
    plain = replay(session, get_mode("ekf", **{**params, "noise_adaptation": False})).metrics
    adapted = replay(session, get_mode("ekf", **params)).metrics
    assert plain["camera_mean_nis"] / 2 > 3.0 and _gated(plain) > 0.2
    assert 0.5 <= adapted["camera_mean_nis"] / 2 <= 2.0 and _gated(adapted) <= 0.05
    assert 3.5 <= adapted["camera_noise_px"]["median"] <= 6.5
    assert adapted["wrist"]["mean_cm"] < 0.95 * plain["wrist"]["mean_cm"]
    assert adapted["wrist"]["mean_cm"] < replay(session, "geometric").metrics["wrist"]["mean_cm"]
