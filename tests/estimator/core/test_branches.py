"""Two ray-sphere branches held at once (estimator.core.branches): the other branch's state, the filter
on a real combing excerpt where one filter takes the wrong branch, and where nothing changes."""

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from estimator import get_mode, replay
from estimator.core.branches import BranchRun, BranchSettings, lineage
from estimator.fusion.inputs import prepare
from estimator.modes import ModeParameterError
from estimator.modes.filters import IDEAL_ARM, WRIST, arm_system
from sensors.mocap import VirtualSensors, import_trial, virtual_session
from tests.ideal import simulate
from tests.paths import DATA as _DATA

# the filters' maths on the simulator's ideal arm: modes by name start from IDEAL_ARM (tests/conftest.py)
IDEAL_ARM_SIMULATOR = True

DATA = _DATA / "ue-adl"
SEPARATION = math.radians(BranchSettings().min_separation_deg)  # the filter's own setting


@eqx.filter_jit
def _other(space, camera, R, flexion, z):
    x = space.make(R.dtype, orientation=R, flexion=flexion)
    other, ok = camera.other_branch(space, x, z, SEPARATION)
    return x, other, ok, camera.predict(space, other), camera.predict(space, x)


@pytest.mark.slow
def test_the_other_branch_puts_the_band_on_the_same_pixel():
    # A camera at the subject's side during abduction: at t = 1.6 s the ray through the wrist meets
    # the forearm's sphere twice, both points on the flexion arc (measured: 46 and 113 deg).
    sim = simulate(seconds=2.0, seed=0, exercise="abduction", video=False, camera_position=(0.0, 2.0, 0.6))
    inputs = prepare(sim.session)
    pixel = jnp.asarray(sim.wrist_pixel[48])

    def at(frame, **settings):
        system = arm_system(inputs, get_mode("ekf", heading_bias=False, **settings))
        space, camera = system.space, system.measurements[system.kind(WRIST)]
        k = int(np.searchsorted(sim.imu_t, sim.cam_t[frame]))
        R, a = jnp.asarray(sim.R_true[k]), jnp.asarray(sim.flexion_true[k])
        return _other(space, camera, R, a, jnp.asarray(sim.wrist_pixel[frame]))

    # 4 DOF: the other point is within arc_tolerance (5 cm) of the flexion plane; the state puts the
    # band on the arc beside it, a few pixels from the pixel at 2 m
    x, other, ok, seen, _ = at(48)
    assert bool(ok) and math.degrees(abs(float(other["flexion"] - x["flexion"]))) > 50.0
    assert float(other["flexion_rate"]) == 0.0
    assert 0.0 < np.linalg.norm(np.asarray(seen - pixel)) < 10.0
    # with the forearm's deviation in the state the band is put on the ray exactly
    x, other, ok, seen, _ = at(48, forearm_deviation=True)
    assert bool(ok) and abs(float(other["forearm_deviation"])) > 1e-3
    np.testing.assert_allclose(np.asarray(seen), np.asarray(pixel), atol=1e-6)  # px
    # and back: the other branch of that is the state's own, up to the pixel's noise, on the ray
    system = arm_system(inputs, get_mode("ekf", heading_bias=False, forearm_deviation=True))
    camera = system.measurements[system.kind(WRIST)]
    back, ok_back = eqx.filter_jit(camera.other_branch)(system.space, other, pixel, SEPARATION)
    assert bool(ok_back) and math.degrees(abs(float(back["flexion"] - x["flexion"]))) < 2.0
    np.testing.assert_allclose(
        np.asarray(eqx.filter_jit(camera.predict)(system.space, back)), pixel, atol=1e-6
    )
    # at the start the other point is no arm the model allows (off the arc or past a limit)
    assert not bool(at(0)[2])


@pytest.fixture(scope="module")
def combing():
    """4 s of real hair combing (Vicon), virtual sensors: the hand goes up beside the head, where
    the camera's ray meets the forearm's sphere twice for about two seconds."""
    trial = import_trial(DATA / "ADL001CR1_excerpt.csv", DATA / "ADL001_static.csv", "R")
    return [virtual_session(trial, VirtualSensors(seed=seed))[0] for seed in (1, 2)]


@pytest.mark.slow
def test_two_branches_keep_the_right_one_where_one_filter_takes_the_wrong(combing):
    """Measured (seeds 1, 2; cm, wrist mean): geometric 8.2, 8.2; ekf with the forearm's deviation
    13.3, 13.8 (it follows the wrong branch from 2.4 s on); two branches 4.1, 4.2, rts 4.2, 4.1;
    batch 4.2 (seed 1)."""
    for session in combing:
        geo = replay(session, "geometric").metrics["wrist"]["mean_cm"]
        one = replay(session, get_mode("ekf", forearm_deviation=True)).metrics
        two = replay(session, get_mode("ekf", forearm_deviation=True, branches=2)).metrics
        rts = replay(session, get_mode("rts", forearm_deviation=True, branches=2)).metrics
        assert rts["branch_switches"] == two["branch_switches"]  # the smoother's filter is the same
        assert one["wrist"]["mean_cm"] > 1.3 * geo  # the single filter on the wrong branch
        assert two["wrist"]["mean_cm"] < 0.6 * geo and two["wrist"]["mean_cm"] < 0.4 * one["wrist"]["mean_cm"]
        assert rts["wrist"]["mean_cm"] < 0.6 * geo
        assert two["branch_started"] >= 1 and two["branch_switches"] >= 1 and two["branch_frames_two"] > 10
        assert two["camera_rejected"] <= 0.05 * two["frames"]
    # batch starts from that smoother (measured on seed 1: 14.4 -> 4.2 cm)
    batch = replay(combing[0], get_mode("batch", forearm_deviation=True, branches=2)).metrics
    assert batch["batch_status"] == "successful" and batch["branch_switches"] >= 1
    assert batch["wrist"]["mean_cm"] < 0.6 * replay(combing[0], "geometric").metrics["wrist"]["mean_cm"]


@pytest.mark.slow
def test_the_command_line_holds_both_branches_in_float32(combing, tmp_path):
    """`replay --branches 2` (float32, the command line's precision) holds the same branches as
    float64 (measured: 0.002 cm apart) and reports them in the metrics."""
    import json

    from estimator.app.cli import main
    from sensors.session import write_session

    folder = write_session(combing[0], tmp_path / "comb")
    # the forearm's deviation and the noise adaptation on the ideal arm's other settings (the
    # real-arm settings before the defaults held the upper arm to the IMU): a session that switches
    params = tmp_path / "params.json"
    old = {"forearm_deviation": True, "noise_adaptation": True, "q_flexion": 0.5}
    params.write_text(json.dumps({**IDEAL_ARM, **old}))
    argv = ["replay", str(folder), "--mode", "ekf", "--params", str(params), "--branches", "2"]
    assert main(argv + ["--out", str(tmp_path / "e.csv"), "--metrics", str(tmp_path / "m.json")]) == 0
    metrics = json.loads((tmp_path / "m.json").read_text())
    settings = json.loads(params.read_text())  # the forearm's deviation, the noise adaptation
    wide = replay(combing[0], get_mode("ekf", **settings, branches=2), dtype=jnp.float64)
    assert metrics["branch_switches"] == wide.metrics["branch_switches"] >= 1
    est = np.genfromtxt(tmp_path / "e.csv", delimiter=",", names=True)
    narrow = np.stack([est[c] for c in ("wrist_x", "wrist_y", "wrist_z")], axis=1)
    gap = np.linalg.norm(np.asarray(wide.result.wrist) - narrow, axis=1)
    assert np.nanmax(gap) < 0.002  # m


@pytest.mark.slow
def test_two_branches_change_nothing_where_the_pixel_has_one():
    """On the simulator's default set-up the second hypothesis, where one starts, never leads: the
    estimates are the one-branch filter's and smoother's."""
    sim = simulate(seconds=6.0, seed=0, exercise="elbow_flexion", video=False)
    for name in ("ekf", "rts"):
        one = replay(sim.session, get_mode(name))
        two = replay(sim.session, get_mode(name, branches=2))
        assert two.metrics["branch_frames_two"] > 0 and two.metrics["branch_switches"] == 0
        np.testing.assert_allclose(np.asarray(two.result.wrist), np.asarray(one.result.wrist), atol=1e-9)


def test_the_smoothed_history_follows_the_final_hypothesis_back_to_its_start():
    # events 0..5: a hypothesis starts at 1 (slot 1), leads from 3 (swap), the old one is gone by 5
    started = np.array([False, True, False, False, False, False])
    swapped = np.array([False, False, False, True, False, False])
    run = BranchRun(None, None, None, started, swapped, None)
    assert lineage(run).tolist() == [0, 1, 1, 0, 0, 0]


@pytest.mark.slow
def test_live_fusion_holds_both_branches_as_a_replay_does(combing):
    """`armtrack live` with two branches: the samples of the combing excerpt, fed one by one as the
    sensor threads would, give the rows a replay of the session gives (1e-9 m), and those are the
    two-branch ones, not the single filter's."""
    import io
    import threading

    from estimator.app.live import CAMERA as LIVE_CAMERA
    from estimator.app.live import IMU, live_fusion
    from sensors.session import SessionClock

    class Late(SessionClock):  # every event has waited long enough to be released
        def __call__(self):
            return 1e6

    session = combing[0]
    mode = get_mode("ekf", forearm_deviation=True, branches=2)
    fusion = live_fusion(session.meta, mode, io.StringIO(), Late())
    imu, cam = session.imu, session.camera
    events = [
        (IMU, t, fusion.imu_matrix([r, p, y]))
        for t, r, p, y in zip(imu["t"], imu["roll"], imu["pitch"], imu["yaw"], strict=True)
    ]
    events += [
        (LIVE_CAMERA, t, np.array([u, v])) for t, u, v in zip(cam["t"], cam["u"], cam["v"], strict=True)
    ]
    events.sort(key=lambda e: (e[1], e[0]))
    drained = threading.Event()
    drained.set()
    for kind, t, z in events:
        fusion.push(kind, t, z, bool(np.isfinite(z).all()) if kind == LIVE_CAMERA else True)
    fusion.end(IMU)
    fusion.end(LIVE_CAMERA)
    fusion.run(drained)
    rows = np.array([[float(x) for x in line.split(",")] for line in fusion.out.getvalue().splitlines()[1:]])
    two = replay(session, mode, dtype=jnp.float64).result
    one = replay(session, get_mode("ekf", forearm_deviation=True), dtype=jnp.float64).result
    assert rows.shape[0] == len(cam["t"])
    np.testing.assert_allclose(rows[:, 4:7], np.asarray(two.wrist), atol=1e-9)
    assert np.nanmax(np.linalg.norm(rows[:, 4:7] - np.asarray(one.wrist), axis=1)) > 0.2  # m: another branch


@pytest.mark.slow
def test_two_branches_are_refused_where_they_do_not_run():
    from estimator.calibrate.tune import tune

    sim = simulate(seconds=1.0, seed=0, video=False)
    with pytest.raises(ModeParameterError, match="branches=1"):
        tune([sim.session], get_mode("ekf", branches=2))
    with pytest.raises(ModeParameterError, match="branches must be 1 or 2"):
        get_mode("ekf", branches=3)
