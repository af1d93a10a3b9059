"""Batched replays (vmap), the sweep command, and maximum-likelihood tuning."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimator import get_mode, replay
from estimator.app.cli import main
from estimator.calibrate.tune import tune
from estimator.many import parameter_grid, replay_many
from estimator.modes.filters import initial_state
from sensors.simulate import write_simulation
from tests.ideal import simulate

# the filters' maths on the simulator's ideal arm: modes by name start from IDEAL_ARM (tests/conftest.py)
IDEAL_ARM_SIMULATOR = True


@pytest.fixture(scope="module")
def mixed_lengths():
    """Three sessions of different lengths and exercises."""
    spec = [(5.0, "reach"), (7.0, "mixed"), (6.0, "abduction")]
    return [simulate(seconds=s, seed=k, exercise=e, video=False).session for k, (s, e) in enumerate(spec)]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ekf", "rts", "geometric"])
def test_replay_many_equals_one_at_a_time(mixed_lengths, name, monkeypatch):
    """Six jobs in chunks of 4: the second chunk's two filler jobs (its last job repeated) are run
    by the vectorised filter but prepared once, as the job they repeat."""
    import estimator.many as many

    grid = parameter_grid({"imu_noise_deg": [0.5, 1.0]}) if name != "geometric" else None
    started = []
    monkeypatch.setattr(many, "initial_state", lambda *a: started.append(1) or initial_state(*a))
    out = replay_many(mixed_lengths, name, grid, chunk_size=4)
    assert len(started) == (6 if grid else 0)  # 8 before: the fillers were prepared each
    assert len(out) == 3 and all(len(row) == (2 if grid else 1) for row in out)
    for session, row in zip(mixed_lengths, out, strict=True):
        single = replay(session, get_mode(name, **(grid[-1] if grid else {})))
        got = row[-1]
        assert got.result.wrist.shape == single.result.wrist.shape  # unpadded
        np.testing.assert_allclose(np.asarray(got.result.wrist), np.asarray(single.result.wrist), atol=1e-8)
        assert got.metrics["wrist"]["mean_cm"] == pytest.approx(single.metrics["wrist"]["mean_cm"], abs=1e-6)
        if grid:
            assert got.metrics["params"] == {"imu_noise_deg": 1.0}
            # the two settings really differ
            assert not np.allclose(np.asarray(row[0].result.wrist), np.asarray(got.result.wrist))


@pytest.mark.slow
def test_the_lanes_batching_is_opt_in_and_gives_the_vmap_estimates(mixed_lengths):
    """jax.vmap is replay_many's batching; the batch-last interpreter (batching="lanes") gives the
    same filtered and smoothed estimates."""
    by = {b: replay_many(mixed_lengths, "rts", chunk_size=4, batching=b) for b in ("vmap", "lanes")}
    for a, b in zip(by["vmap"], by["lanes"], strict=True):
        for field in ("wrist", "elbow", "wrist_std"):
            x, y = np.asarray(getattr(a[0].result, field)), np.asarray(getattr(b[0].result, field))
            np.testing.assert_allclose(x, y, atol=1e-5)  # float32: one rounding order against another
    with pytest.raises(ValueError, match="batching 'loops': expected one of vmap, lanes"):
        replay_many(mixed_lengths, "ekf", batching="loops")


@pytest.mark.slow
def test_a_grid_over_one_session_shares_its_schedule_and_equals_single_runs(mixed_lengths):
    """One session x a grid of settings: every job has the same event kinds, so the vectorised
    filter runs only each event's own update (unbatched switch); results equal one-at-a-time runs,
    with the shoulder moving with the humerus in some jobs and fixed in others (a zero rhythm)."""

    from estimator.fusion.inputs import prepare
    from estimator.many import shared_schedule, stack_jobs
    from estimator.modes.filters import session_events

    session = mixed_lengths[0]
    grid = parameter_grid({"q_flexion": [5.0, 20.0], "shoulder_rhythm": [True, False]})
    jobs = [(prepare(session), get_mode("ekf", **g)) for g in grid]
    assert shared_schedule(stack_jobs(jobs).events)
    mixed = [(prepare(s), get_mode("ekf")) for s in mixed_lengths]
    assert not shared_schedule(stack_jobs(mixed).events)
    assert len(set(np.asarray(session_events(jobs[0][0])[0].kind))) == 2  # both kinds in the schedule
    (row,) = replay_many([session], "ekf", grid)
    for g, got in zip(grid, row, strict=True):
        single = replay(session, get_mode("ekf", **g))
        np.testing.assert_allclose(np.asarray(got.result.wrist), np.asarray(single.result.wrist), atol=1e-8)
        assert got.metrics["log_likelihood"] == pytest.approx(single.metrics["log_likelihood"], rel=1e-9)


@pytest.mark.slow
def test_split_run_pads_slices_and_joins_them_in_order():

    from estimator.many import split_run

    x = jnp.arange(5.0)[:, None] * jnp.ones((5, 3))
    fn_one = lambda a, b: (a * 2 + b, jnp.sum(a))  # noqa: E731
    fn = jax.jit(jax.vmap(fn_one))
    b = jnp.arange(5.0)
    direct = fn(x, b)
    for workers in (1, 2, 3, 8):
        joined = split_run(fn, (x, b), workers).joined()
        for got, want in zip(joined, direct, strict=True):
            np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
        parts = split_run(fn, (x, b), workers)
        np.testing.assert_array_equal(np.asarray(parts.take(4)[0]), np.asarray(direct[0][4]))
        # outputs with the job axis last (the vectorised filter's layout)
        last = split_run(jax.jit(jax.vmap(fn_one, out_axes=-1)), (x, b), workers, out_axis=-1)
        for k in range(5):
            np.testing.assert_array_equal(np.asarray(last.take(k)[0]), np.asarray(direct[0][k]))
            assert float(last.take(k)[1]) == float(direct[1][k])
        np.testing.assert_array_equal(np.asarray(last.joined()[0]), np.asarray(direct[0]).T)


_TWO_DEVICES = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from estimator import get_mode
from estimator.many import replay_many, split_devices, split_run
from sensors.simulate import simulate
assert len(jax.local_devices()) == 2 and len(split_devices()) == 2
x = jax.numpy.arange(6.0)
parts = split_run(jax.jit(jax.vmap(lambda a: a * 2)), (x,))
placed = [sorted(d.id for d in p.devices()) for p in parts.parts]
# a second call on the same jobs gets the first's parts on their devices (the smoother's way)
then = split_run(jax.jit(jax.vmap(lambda a, b: a + b)), (x,), extra=parts)
assert [sorted(d.id for d in p.devices()) for p in then.parts] == placed
np.testing.assert_array_equal(np.asarray(then.joined()), 3 * np.asarray(x))
np.testing.assert_array_equal(np.asarray(then.take(4)), 12.0)
sessions = [simulate(seconds=s, seed=k, exercise=e, video=False).session
            for k, (s, e) in enumerate([(5.0, "reach"), (6.0, "abduction"), (4.0, "mixed")])]
out = {"placed": placed}
for name in ("ekf",):
    many = replay_many(sessions, name, chunk_size=4)
    one = [get_mode(name).run(__import__("estimator").prepare(s)) for s in sessions]
    out[name] = max(float(np.nanmax(np.abs(np.asarray(r[0].result.wrist) - np.asarray(o.wrist))))
                    for r, o in zip(many, one))
print(json.dumps(out))
"""


@pytest.mark.slow
def test_replay_many_splits_the_jobs_over_several_devices(tmp_path):
    """Where there are several local devices (here two CPU devices, as XLA's host platform gives
    on request) each slice of the jobs runs on its own device, with the estimates of one session at
    a time."""
    import os
    import subprocess
    import sys

    script = tmp_path / "two.py"
    script.write_text(_TWO_DEVICES)
    # the suite's XLA flags (tests/conftest.py: its fast compilation) kept, the two devices added
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip()
    env = {**os.environ, "XLA_FLAGS": flags}
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["placed"] == [[0], [1]]
    assert out["ekf"] < 1e-9, out


def test_parameter_grid_is_the_product():
    g = parameter_grid({"a": [1, 2], "b": [3, 4, 5]})
    assert len(g) == 6 and {"a": 2, "b": 5} in g


@pytest.mark.slow
def test_sweep_writes_csv_and_json(tmp_path, capsys):
    folders = []
    for k in range(2):
        sim = simulate(seconds=3.0, seed=30 + k, video=False)
        folders.append(str(write_simulation(sim, tmp_path / f"s{k}")))
    out = tmp_path / "sw"
    argv = ["sweep", *folders, "--mode", "ekf", "--param", "pixel_noise_px=1,3", "--out", str(out)]
    assert main(argv) == 0
    rows = json.loads((tmp_path / "sw.json").read_text())["rows"]
    assert len(rows) == 4 and {r["pixel_noise_px"] for r in rows} == {1.0, 3.0}
    assert all(0 < r["wrist_mean_cm"] < 5 for r in rows)
    lines = (tmp_path / "sw.csv").read_text().splitlines()
    assert lines[0].startswith("session,pixel_noise_px,elbow_mean_cm") and len(lines) == 5
    assert "wrist mean" in capsys.readouterr().out
    assert main(["sweep", folders[0], "--mode", "ekf", "--param", "nope=1"]) == 2


@pytest.mark.slow
def test_tune_recovers_the_simulated_noise_levels():
    """From a start 3x off, the learned IMU and pixel noise land within 30 % of the simulator's."""
    sessions = [
        simulate(seconds=6.0, seed=40 + k, exercise=e, video=False).session
        for k, e in enumerate(("reach", "mixed"))
    ]
    start = get_mode("ekf", imu_noise_deg=3.0, pixel_noise_px=4.5)
    res = tune(sessions, start, names=("imu_noise_deg", "pixel_noise_px"), dtype=jnp.float64)
    assert res.converged, res.message
    assert res.params["imu_noise_deg"] == pytest.approx(1.0, rel=0.3)  # simulator: 1 deg white noise
    assert res.params["pixel_noise_px"] == pytest.approx(1.5, rel=0.3)  # simulator: 1.5 px
    assert res.log_likelihood_per_event > res.initial_log_likelihood_per_event + 0.1


@pytest.mark.slow
def test_a_tune_that_does_not_converge_exits_2_in_plain_words(tmp_path, capsys, monkeypatch):
    import optimistix as optx

    import estimator.calibrate.tune as tune_module
    from estimator.calibrate.tune import TuneResult, _plain_result

    # what optimistix reports, said in plain words with what to try next
    said = _plain_result(optx.RESULTS.max_steps_reached, 1, 1)
    assert said.startswith("stopped after the 1 steps allowed") and "--max-steps" in said
    said = _plain_result(optx.RESULTS.nonfinite, 7, 60)
    assert "after 7 steps" in said and "--params" in said and "\n" not in said
    # the command: the values reached are written (marked), one line on stderr, exit 2; a later
    # --params of that file says it did not converge
    folder = tmp_path / "s"
    assert main(["simulate", str(folder), "--seconds", "1", "--no-video"]) == 0
    capsys.readouterr()
    stopped = TuneResult({"pixel_noise_px": 2.0}, {"pixel_noise_px": 1.5}, -1.0, -2.0, 1, False, said)
    monkeypatch.setattr(tune_module, "tune", lambda *a, **k: stopped)
    out = tmp_path / "p.json"
    assert main(["tune", str(folder), "--names", "pixel_noise_px", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("armtrack: error: tune did not converge: the likelihood became infinite")
    assert len(err.splitlines()) == 1 and str(out) in err
    written = json.loads(out.read_text())
    assert written["converged"] is False and written["params"] == {"pixel_noise_px": 2.0}
    assert (
        main(["replay", str(folder), "--mode", "ekf", "--params", str(out), "--out", str(tmp_path / "e.csv")])
        == 0
    )
    assert f"{out}: tune did not converge on these values" in capsys.readouterr().err


_GRADIENT_CHECK = """
import json, sys
import jax, jax.numpy as jnp, numpy as np
from jax.test_util import check_grads
from estimator import configure, get_mode
configure()
jax.config.update("jax_enable_x64", True)
from estimator.calibrate.tune import tune_objective
from sensors.simulate import simulate

sessions = [simulate(seconds=1.2, seed=50 + k, exercise="mixed", video=False).session for k in range(2)]
names = ("imu_noise_deg", "pixel_noise_px", "q_rotation", "q_flexion")
loss, y0 = tune_objective(sessions, get_mode("ekf"), names, dtype=jnp.float64)
loss = jax.jit(loss)
grad = np.asarray(jax.grad(loss)(y0))
check_grads(loss, (y0,), order=1, modes=("rev",), eps=1e-4, atol=1e-7, rtol=1e-5)
eps = 1e-4
central = [float((loss(y0.at[k].add(eps)) - loss(y0.at[k].add(-eps))) / (2 * eps)) for k in range(4)]
print(json.dumps({"grad": grad.tolist(), "central": central}))
"""


@pytest.mark.slow
def test_tune_gradient_equals_finite_differences(tmp_path):
    """The objective tune minimises is differentiated through the scan filter (reverse mode, as
    tune's BFGS does): its gradient in all four tunable settings must match central differences
    (jax.test_util.check_grads, and per setting). In a fresh process: compiling this gradient late
    in the suite's process has aborted XLA (not reproduced alone)."""
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-c", _GRADIENT_CHECK], capture_output=True, text=True, timeout=600, cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    grad, central = np.asarray(out["grad"]), np.asarray(out["central"])
    assert np.all(np.abs(grad) > 1e-3)  # every setting moves the likelihood
    np.testing.assert_allclose(grad, central, rtol=1e-5, atol=1e-8)


def test_tune_refuses_modes_without_a_likelihood(mixed_lengths):
    from estimator.modes import ModeParameterError

    with pytest.raises(ModeParameterError, match="no likelihood"):
        tune(mixed_lengths[:1], "geometric")
    with pytest.raises(ModeParameterError, match="cannot tune"):
        tune(mixed_lengths[:1], "ekf", names=("epsilon",))


@pytest.mark.slow
def test_reacquisition_in_one_job_of_a_batch_matches_its_single_run():
    """A burst of far-off pixels makes one session's filter re-seed from the camera (after
    ``reset_after`` refused frames); under vmap the re-seed runs only when some job needs it (a
    cond on "any job"), which must not change that job's result nor the others'."""
    from scipy.stats import chi2

    from estimator.fusion.inputs import prepare
    from estimator.modes.filters import filter_session

    clean = simulate(seconds=4.0, seed=5, exercise="reach", video=False).session
    burst = simulate(seconds=4.0, seed=5, exercise="reach", video=False).session
    cam = burst.camera
    hit = (cam["t"] >= 2.0) & (cam["t"] < 2.3)
    cam.data["u"] = np.where(hit, cam["u"] + 120.0, cam["u"])
    mode = get_mode("ekf")
    run = filter_session(mode, prepare(burst))
    res, cam_index = run.filtered, run.camera_index
    nis, accepted = np.asarray(res.nis)[cam_index], np.asarray(res.accepted)[cam_index]
    gate = float(chi2.ppf(mode.gate_probability, 2))
    assert (accepted & (nis > gate)).any()  # a re-seed happened (accepted past the gate)
    clean_run = filter_session(mode, prepare(clean))
    res_clean, ci = clean_run.filtered, clean_run.camera_index
    assert not (np.asarray(res_clean.accepted)[ci] & (np.asarray(res_clean.nis)[ci] > gate)).any()
    out = replay_many([clean, burst, clean], "ekf")
    for session, (got,) in zip([clean, burst, clean], out, strict=True):
        single = replay(session, "ekf")
        np.testing.assert_allclose(np.asarray(got.result.wrist), np.asarray(single.result.wrist), atol=1e-8)
        assert got.metrics["camera_reinitialized"] == single.metrics["camera_reinitialized"]
    # the re-seeds are reported: where, and only there (a frame accepted past the gate is one)
    reported = out[1][0].metrics
    past_gate = np.flatnonzero(accepted & (nis > gate))
    assert reported["camera_reinitialized"] >= len(past_gate) >= 1
    times = np.asarray(reported["camera_reinitialized_t"])
    assert set(np.round(cam["t"][past_gate], 4)) <= set(times)
    # during the burst (onto the far-off pixels) and after it (back onto the band), nowhere else
    assert np.all((times >= 2.0) & (times < 3.0)) and (times > 2.3).any()
    assert (
        out[0][0].metrics["camera_reinitialized"] == 0 and out[0][0].metrics["camera_reinitialized_t"] == []
    )


@pytest.mark.slow
def test_reinitializations_follow_the_filters_rule():
    """A re-seed at a valid frame after reset_after valid frames in a row that the gate refused;
    invalid (lost) frames neither count nor break the streak."""
    from estimator.modes.filters import _reinitializations

    acc = np.array([1, 0, 0, 0, 1, 0, 0, 1, 0, 0, 0, 0, 1], bool)
    valid = np.array([1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 1, 1, 1], bool)
    np.testing.assert_array_equal(_reinitializations(acc, valid, 3), [4, 12])
    np.testing.assert_array_equal(_reinitializations(acc, valid, 0), [])
