"""The free shoulder and the raw IMU: raw inertial signals in the simulator, the accelerometer moved
to the shoulder joint, a second target on the shoulder, the filters, smoother and batch solver on
the extended state (`shoulder=free`), the gyroscope and accelerometer beside the device's
orientation (`imu_model=both`)."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from estimator import get_mode
from estimator.analysis.metrics import estimate_table
from estimator.app.cli import main
from estimator.fusion.accelerometer import shoulder_specific_force
from estimator.fusion.inputs import prepare
from estimator.modes import ModeParameterError
from estimator.replay import replay
from models import so3
from sensors.rotations import rotvec_to_matrix
from sensors.session import read_session
from sensors.simulate import inertial_signals, write_simulation
from tests.ideal import simulate  # a still shoulder unless a test moves it

# the real-arm defaults on a joint that does not follow the humerus: without the shoulder's rhythm
STILL_JOINT_SIMULATOR = True


def _rigid_body(n=1001, rate=200.0):
    """A body turning with a varying rate about a point that itself moves (m, rad, s)."""
    t = np.arange(n) / rate
    rotvec = np.stack([0.8 * np.sin(2.1 * t), 0.5 * np.sin(3.3 * t + 1.0), 1.2 * np.sin(1.7 * t)], -1)
    R = rotvec_to_matrix(rotvec)
    point = np.stack([0.03 * np.sin(1.3 * t), 0.02 * np.cos(0.9 * t), 0.01 * np.sin(2.0 * t)], -1)
    return t, R, point


@pytest.mark.slow
def test_the_lever_arm_correction_moves_the_accelerometer_to_the_joint():
    # A sensor 15 cm from the joint on a body turning at up to ~4 rad/s feels a few m/s² more
    # than the joint; less the centripetal and tangential terms (from the gyro's rate and its
    # derivative), its samples are the joint's specific force.
    t, R, joint = _rigid_body()
    r = np.array([0.15, -0.03, 0.02])
    sensor = joint + np.einsum("tij,j->ti", R, r)
    gyr, f_sensor = inertial_signals(t, R, sensor)
    _, f_joint = inertial_signals(t, R, joint)
    inner = slice(10, -10)  # the one-sided differences at the ends
    before = np.abs(f_sensor - f_joint)[inner].max()
    moved = shoulder_specific_force(t, gyr, f_sensor, r, smooth=1)
    after = np.abs(moved - f_joint)[inner].max()
    assert before > 1.0
    assert after < 0.01 * before
    # the rate is the body rate: integrated, it turns R[0] into R[-1]
    Rk = R[0]
    for k in range(len(t) - 1):
        Rk = Rk @ np.asarray(so3.exp(0.5 * (gyr[k] + gyr[k + 1]) * (t[k + 1] - t[k])))
    assert np.degrees(np.linalg.norm(np.asarray(so3.log(Rk.T @ R[-1])))) < 0.5


@pytest.mark.slow
def test_the_simulators_raw_signals_agree_with_its_orientation_and_leave_other_sessions_alone():
    plain = simulate(seconds=6.0, seed=1, exercise="reach", video=False)
    sim = simulate(seconds=6.0, seed=1, exercise="reach", video=False, raw_imu=True, magnetometer=True)
    imu = sim.session.imu
    assert imu.columns[4:] == [f"{k}_{a}" for k in ("gyr", "acc", "mag") for a in "xyz"]
    np.testing.assert_array_equal(imu["roll"], plain.session.imu["roll"])  # the same session otherwise
    np.testing.assert_array_equal(sim.session.camera["u"], plain.session.camera["u"])
    lever = np.asarray(sim.session.meta["imu"]["lever_arm_m"])
    np.testing.assert_allclose(lever, sim.mounting.T @ np.asarray(sim.config.sensor_offset_m))
    # the device's orientation turns the specific force into gravity plus the sensor's small
    # acceleration (its 1 deg noise and drift about the vertical aside): mean 9.81 up
    R_meas = prepare(sim.session).imu_R
    up = np.einsum("tij,tj->ti", np.asarray(R_meas), imu.stack("acc_x", "acc_y", "acc_z"))
    np.testing.assert_allclose(up.mean(0), [0.0, 0.0, 9.81], atol=0.08)
    # a unit field of 60 deg dip, north along S's +y
    m = np.einsum("tij,tj->ti", np.asarray(R_meas), imu.stack("mag_x", "mag_y", "mag_z")).mean(0)
    assert np.degrees(np.arctan2(-m[2], np.hypot(m[0], m[1]))) == pytest.approx(60.0, abs=1.0)
    # the shoulder's sway: within its bound, and the wrist moves with it
    swayed = simulate(seconds=6.0, seed=1, exercise="reach", video=False, shoulder_sway_m=0.04)
    sh = swayed.session.truth.stack("shoulder_x", "shoulder_y", "shoulder_z")
    assert 0.015 < np.abs(sh).max() <= 0.04 and np.abs(sh[:, 2]).max() == 0.0
    dw = swayed.session.truth.stack("wrist_x", "wrist_y", "wrist_z") - plain.session.truth.stack(
        "wrist_x", "wrist_y", "wrist_z"
    )
    np.testing.assert_allclose(dw, sh, atol=1e-12)


@pytest.fixture(scope="module")
def moving():
    """An 8 s reach with the shoulder swaying (up to 4 cm) and lifting (2 cm per 90 deg), raw IMU
    signals and a shoulder target; and the same arm with a still shoulder."""
    kw = dict(seconds=8.0, seed=2, exercise="reach", video=False, raw_imu=True, shoulder_target=True)
    return (
        simulate(shoulder_sway_m=0.04, shoulder_motion_m=0.02, **kw).session,
        simulate(**kw).session,
    )


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ekf", "rts"])
def test_a_free_shoulder_follows_a_moving_shoulder(moving, name):
    session, still = moving
    shoulder = session.truth.stack("shoulder_x", "shoulder_y", "shoulder_z")
    displacement = 100 * np.linalg.norm(shoulder, axis=1).mean()
    fixed = replay(session, get_mode(name)).metrics
    rep = replay(session, get_mode(name).with_params(shoulder="free"))
    free = rep.metrics
    assert free["shoulder"]["mean_cm"] < 0.75 * displacement
    assert free["elbow"]["mean_cm"] < 0.8 * fixed["elbow"]["mean_cm"]
    assert free["wrist"]["mean_cm"] < fixed["wrist"]["mean_cm"]
    table = estimate_table(rep.result, True)
    assert table.columns[-3:] == ["shoulder_x", "shoulder_y", "shoulder_z"]
    if name == "ekf":  # float32 follows the same track (the tests run in float64)
        single = get_mode(name).with_params(shoulder="free").run(prepare(session, jnp.float32))
        assert single.shoulder.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(single.shoulder), np.asarray(rep.result.shoulder), atol=2e-3)
    # a still shoulder: the free one stays near its rest point and costs a few millimetres
    fixed = replay(still, get_mode(name)).metrics
    free = replay(still, get_mode(name).with_params(shoulder="free")).metrics
    assert free["shoulder"]["mean_cm"] < 0.8
    assert free["elbow"]["mean_cm"] < fixed["elbow"]["mean_cm"] + 0.4
    assert free["wrist"]["mean_cm"] < fixed["wrist"]["mean_cm"] + 0.4


@pytest.mark.slow
def test_the_unscented_filter_and_the_batch_solver_run_the_free_shoulder():
    kw = dict(seconds=3.0, seed=2, exercise="reach", video=False, raw_imu=True, shoulder_target=True)
    session = simulate(shoulder_sway_m=0.04, shoulder_motion_m=0.02, **kw).session
    shoulder = session.truth.stack("shoulder_x", "shoulder_y", "shoulder_z")
    displacement = 100 * np.linalg.norm(shoulder, axis=1).mean()  # 2.5 cm
    for name in ("ukf", "batch"):  # measured: 0.70 and 0.54 of the displacement
        m = replay(session, get_mode(name).with_params(shoulder="free")).metrics
        assert m["shoulder"]["frames"] == len(session.camera)
        assert m["shoulder"]["mean_cm"] < 0.8 * displacement, name


def test_a_free_shoulder_needs_its_sensors(tmp_path, capsys):
    session = simulate(seconds=2.0, seed=0, video=False).session  # no raw signals, no target
    with pytest.raises(ModeParameterError, match="acc_x,acc_y,acc_z"):
        get_mode("ekf").with_params(shoulder="free").run(prepare(session))
    folder = write_simulation(simulate(seconds=2.0, seed=0, video=False), tmp_path / "s")
    assert main(["replay", str(folder), "--mode", "ekf", "--shoulder", "free"]) == 2
    err = capsys.readouterr().err.strip()
    assert "shoulder_u,shoulder_v" in err and len(err.splitlines()) == 1
    assert not (folder / "est_ekf.csv").exists()
    with pytest.raises(ModeParameterError, match="shoulder"):
        get_mode("ekf").with_params(shoulder="loose")
    from estimator.app.live import live_fusion  # live keeps the 4-DOF arm and the orientation

    setup = json.loads((folder / "session.json").read_text())
    for kw in ({"shoulder": "free"}, {"imu_model": "both"}):
        with pytest.raises(ModeParameterError, match="live fusion"):
            live_fusion(setup, get_mode("ekf").with_params(**kw), None)
    # the shoulder target and the accelerometer's lever arm go through session.json and camera.csv
    folder = write_simulation(
        simulate(seconds=2.0, seed=0, video=False, raw_imu=True, shoulder_target=True), tmp_path / "t"
    )
    back = read_session(folder)
    assert (
        "shoulder_u" in back.camera
        and "lever_arm_m" in json.loads((folder / "session.json").read_text())["imu"]
    )
    inputs = prepare(back)
    streams = inputs.streams
    assert streams["shoulder_target"].z.shape == (len(back.camera), 2)
    assert streams["accelerometer"].z.shape == (len(back.imu), 3)


@pytest.mark.slow
def test_the_raw_gyroscope_and_accelerometer_sharpen_the_arms_orientation(moving):
    # imu_model="both": the device's orientation (1 deg noise) and the raw rate of turn (0.01
    # rad/s, a bias the state learns) and specific force (moved to the shoulder joint: the tilt).
    from estimator.modes.filters import filter_session
    from models.inertial import GYRO_BIAS

    still = moving[1]
    euler = replay(still, get_mode("ekf")).metrics
    mode = get_mode("ekf").with_params(imu_model="both")
    both = replay(still, mode).metrics
    # measured 0.293 against 0.457 cm (0.64x; under 0.6x before each frame was given the IMU
    # sample after it, which sharpens the device's orientation alone as well)
    assert both["elbow"]["mean_cm"] < 0.7 * euler["elbow"]["mean_cm"]
    assert both["wrist"]["mean_cm"] < 0.85 * euler["wrist"]["mean_cm"]
    # the gyroscope's bias (drawn within 5 mrad/s per axis) is learnt to 1.5 mrad/s
    run = filter_session(mode, prepare(still), bucket=False)
    learnt = np.asarray(run.filtered.filtered_means[GYRO_BIAS])[-1]
    rng = np.random.default_rng([2, 17])
    true_bias = rng.uniform(-1.0, 1.0, 3) * 0.005
    np.testing.assert_allclose(learnt, true_bias, atol=1.5e-3)
    plain = simulate(seconds=2.0, seed=0, video=False).session
    with pytest.raises(ModeParameterError, match="gyr_x"):
        mode.run(prepare(plain))


@pytest.mark.slow
def test_track_follows_the_shoulder_target_in_the_video(tmp_path):
    # The simulator draws the shoulder target (a magenta disc) in the video; `track` follows it
    # beside the band from simulation.shoulder_roi, and the free shoulder runs on what it tracked.
    from models.camera import project
    from sensors.camshift import track_session

    sim = simulate(seconds=4.0, seed=3, exercise="abduction", shoulder_target=True, shoulder_sway_m=0.04)
    folder = write_simulation(sim, tmp_path / "v")
    session = read_session(folder)
    assert "shoulder_roi" in session.meta["simulation"]
    table = track_session(session)
    assert table.columns[:5] == ["t", "u", "v", "shoulder_u", "shoulder_v"]
    truth = sim.session.truth
    joint = np.stack([np.interp(sim.cam_t, truth["t"], truth[f"shoulder_{a}"]) for a in "xyz"], -1)
    true_px = np.asarray(project(sim.camera_true, jnp.asarray(joint)))
    tracked = table.stack("shoulder_u", "shoulder_v")
    seen = ~np.isnan(tracked).any(axis=1)
    assert seen.mean() > 0.95
    err = np.linalg.norm(tracked[seen] - true_px[seen], axis=1)
    assert np.median(err) < 2.0 and np.percentile(err, 95) < 4.0
    # through the command line: camera.csv gains the columns, session.json keeps the region
    assert (
        main(
            [
                "track",
                str(folder),
                "--shoulder-roi",
                ",".join(map(str, session.meta["simulation"]["shoulder_roi"])),
            ]
        )
        == 0
    )
    back = read_session(folder)
    assert "shoulder_u" in back.camera and back.meta["tracking"]["shoulder_roi"]
    m = replay(back, get_mode("ekf").with_params(shoulder="free")).metrics
    moved = 100 * np.linalg.norm(truth.stack("shoulder_x", "shoulder_y", "shoulder_z"), axis=1).mean()
    assert m["shoulder"]["mean_cm"] < moved
