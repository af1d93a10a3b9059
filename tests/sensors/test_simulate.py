import numpy as np
import pytest

from models import so3
from sensors.session import SessionError, read_session
from sensors.simulate import EXERCISES, simulate, write_simulation


@pytest.fixture(scope="module")
def sims():
    return {ex: simulate(seconds=6.0, seed=5, exercise=ex, video=False) for ex in EXERCISES}


@pytest.mark.slow
def test_seeded_and_reproducible():
    a, b = simulate(seconds=2.0, seed=1, video=False), simulate(seconds=2.0, seed=1, video=False)
    c = simulate(seconds=2.0, seed=2, video=False)
    np.testing.assert_array_equal(a.session.imu["yaw"], b.session.imu["yaw"])
    np.testing.assert_array_equal(a.session.camera["u"], b.session.camera["u"])
    assert not np.allclose(a.session.imu["yaw"], c.session.imu["yaw"])


def test_rendered_frames_do_not_depend_on_what_the_process_drew_before():
    """The video's sensor noise comes from OpenCV's generator, which the whole process shares: it
    is seeded from the simulation's seed, so the same seed renders the same frames after another
    clip (before, the tracker saw other noise after import-mocap had rendered a trial, and a test
    of the shoulder target failed in the suite but not alone)."""
    import cv2

    a = simulate(seconds=0.6, seed=4)
    cv2.randn(np.empty((8, 8), np.uint8), 0, 10)  # someone else's draw
    b = simulate(seconds=0.6, seed=4)
    c = simulate(seconds=0.6, seed=5)
    assert all(np.array_equal(x, y) for x, y in zip(a.frames, b.frames, strict=True))
    assert not np.array_equal(a.frames[0], c.frames[0])


@pytest.mark.slow
def test_rates_and_truth_are_consistent(sims):
    sim = sims["reach"]
    assert np.allclose(np.diff(sim.session.imu["t"]), 0.01)
    assert np.allclose(np.diff(sim.cam_t), 1 / 30)
    truth = sim.session.truth
    elbow = truth.stack("elbow_x", "elbow_y", "elbow_z")
    wrist = truth.stack("wrist_x", "wrist_y", "wrist_z")
    np.testing.assert_allclose(np.linalg.norm(wrist - elbow, axis=1), 0.27, atol=1e-9)
    # The shoulder girdle moves a little (at most shoulder_motion_m); the segment length holds.
    assert 0.28 < np.linalg.norm(elbow, axis=1).min() and np.linalg.norm(elbow, axis=1).max() < 0.33


def test_imu_error_is_mt9_like(sims):
    """Orientation error of the simulated device: about a degree of noise plus drift and wobble."""
    for name, sim in sims.items():
        rpy = np.radians(sim.session.imu.stack("roll", "pitch", "yaw"))
        err = np.degrees(
            np.asarray(so3.rotation_angle(np.swapaxes(sim.R_true, 1, 2) @ so3.euler_zyx_to_matrix(rpy)))
        )
        assert 1.0 < np.median(err) < 5.0, name
        assert err.max() < 10.0, name


def test_exercises_move_the_arm_within_the_flexion_limits(sims):
    for name, sim in sims.items():
        flex = np.degrees(sim.flexion_true)
        assert flex.min() >= 0 and flex.max() <= 149.75, name
        assert flex.max() - flex.min() > 10.0, name  # the elbow moves
        assert sim.visible.all() or name == "extremes", name  # the camera sees the band throughout
    elev = lambda s: np.degrees(np.arccos(-s.R_true[:, 2, 0]))  # noqa: E731
    assert np.ptp(elev(sims["reach"])) > 40 and np.ptp(elev(sims["abduction"])) > 40
    assert np.ptp(np.degrees(sims["elbow_flexion"].flexion_true)) > 80


def _pixel_error(sim):
    e = sim.session.camera.stack("u", "v") - sim.wrist_pixel
    return e[np.isfinite(e).all(axis=1)]


def _lag_correlation(e, frames):
    c = e - e.mean(0)
    return float(np.mean([np.corrcoef(c[:-frames, i], c[frames:, i])[0, 1] for i in range(2)]))


def test_pixels_without_video_err_as_the_tracker_does_on_a_real_arm():
    """camera.csv without video: on the ideal arm the projected band plus 1.5 px of white noise; on
    the real arm (the default) the tracker's error on rendered real motion (docs/concepts/tracker.md:
    a steady offset, 1.8 px median over the tuning trials, a slow drift of 1.0 px per axis whose
    correlation a third of a second apart is 0.56, 0.4 px white), from its own random stream."""
    from sensors.simulate import IDEAL_ARM, SimulationConfig
    from sensors.simulate.motion import tracker_error

    ideal = simulate(seconds=20.0, seed=3, exercise="reach", video=False, **IDEAL_ARM)
    e = _pixel_error(ideal)
    assert np.abs(e.mean(0)).max() < 0.2 and np.all(np.abs(e.std(0) - 1.5) < 0.15)
    assert abs(_lag_correlation(e, 10)) < 0.15  # white
    real = simulate(seconds=20.0, seed=3, exercise="reach", video=False)
    e = _pixel_error(real)
    model = tracker_error(real.config, real.cam_t)[np.isfinite(real.session.camera.stack("u", "v")).all(1)]
    np.testing.assert_allclose(e.mean(0), model.mean(0), atol=0.1)  # the session's offset
    assert np.all(np.abs((e - model).std(0) - 0.4) < 0.05)  # the white part
    assert np.all(np.abs((model - model.mean(0)).std(0) - 1.0) < 0.5)  # the drift
    assert _lag_correlation(e, 10) > 0.4
    t = np.arange(0.0, 60.0, 0.1)
    offsets = [tracker_error(SimulationConfig(seed=k), t).mean(0) for k in range(200)]
    assert 1.5 < np.median(np.linalg.norm(offsets, axis=1)) < 2.1  # 1.8 px, as measured


def test_written_session_reads_back_and_is_not_overwritten(tmp_path):
    sim = simulate(seconds=1.0, seed=0, video=False)
    write_simulation(sim, tmp_path / "s")
    s = read_session(tmp_path / "s")
    np.testing.assert_array_equal(s.imu["roll"], sim.session.imu["roll"])
    with pytest.raises(SessionError, match="already holds a session"):
        write_simulation(sim, tmp_path / "s")


def test_unknown_exercise_is_rejected():
    with pytest.raises(SessionError, match="exercise 'yoga' unknown"):
        simulate(exercise="yoga")


@pytest.mark.slow
def test_realistic_setup_has_the_systematic_errors_it_states():
    from models.arm import ArmGeometry, flexion_from_wrist
    from sensors.simulate import REALISTIC_SETUP
    from sensors.simulate.motion import carrying_angle

    sim = simulate(seconds=3.0, seed=4, exercise="elbow_flexion", video=False, **REALISTIC_SETUP)
    cfg, meta = sim.config, sim.session.meta
    # taped lengths: off, by at most 1.5 cm
    for key in ("upper_arm_length", "forearm_length"):
        off = abs(meta["subject"][key] - getattr(cfg, key))
        assert 0 < off <= 0.015, key
    # the camera's clock is 25 ms late
    np.testing.assert_allclose(sim.session.camera["t"] - sim.cam_t, 0.025, atol=1e-12)
    # the sensor sits 3 deg off the humerus
    np.testing.assert_allclose(np.degrees(float(so3.rotation_angle(sim.mounting))), 3.0, atol=1e-9)
    # the forearm leaves the flexion plane by the carrying angle (10 deg straight, 3.3 deg at 90 deg)
    truth = sim.session.truth
    geom = ArmGeometry(cfg.upper_arm_length, cfg.forearm_length)
    # the shoulder girdle moves: the kinematics are about the moving shoulder
    shoulder = truth.stack("shoulder_x", "shoulder_y", "shoulder_z")
    wrist = truth.stack("wrist_x", "wrist_y", "wrist_z") - shoulder
    alpha, off = flexion_from_wrist(sim.R_true, wrist, geom)
    np.testing.assert_allclose(alpha, sim.flexion_true, atol=1e-9)
    beta = carrying_angle(cfg, sim.flexion_true, sim.imu_t)
    np.testing.assert_allclose(off, cfg.forearm_length * np.sin(beta), atol=1e-9)
    # the real arm's (REAL_ARM): 13.5 deg whatever the flexion, wandering by 5 deg (std, slow)
    assert np.degrees(carrying_angle(cfg, np.array([0.0, np.pi / 2]))) == pytest.approx([13.5, 13.5])
    assert 5.0 < np.degrees(beta).min() and np.degrees(beta).max() < 22.0 and np.degrees(np.ptp(beta)) > 1.0


def test_the_default_arm_is_the_real_arm_and_the_ideal_arm_the_model():
    """The simulator's defaults carry REAL_ARM's traits (the forearm out of the sensor's plane, the
    strap off the humerus, the shoulder moving); IDEAL_ARM gives the 4-DOF model's arm back, the
    session the simulator made before the real arm was its default (its random streams unchanged)."""
    from models.arm import ArmGeometry, flexion_from_wrist
    from sensors.simulate import IDEAL_ARM, REAL_ARM

    real = simulate(seconds=3.0, seed=5, exercise="reach", video=False)
    ideal = simulate(seconds=3.0, seed=5, exercise="reach", video=False, **IDEAL_ARM)
    assert {k: getattr(real.config, k) for k in REAL_ARM} == REAL_ARM
    np.testing.assert_array_equal(real.R_true, ideal.R_true)  # the same motion of the humerus
    np.testing.assert_array_equal(ideal.mounting, np.eye(3))
    assert np.degrees(float(so3.rotation_angle(real.mounting))) == pytest.approx(3.0)
    geom = ArmGeometry(ideal.config.upper_arm_length, ideal.config.forearm_length)
    for sim, moved_cm, off_cm in ((ideal, (0.0, 1e-9), (0.0, 1e-9)), (real, (0.5, 4.0), (4.0, 9.0))):
        truth = sim.session.truth
        shoulder = truth.stack("shoulder_x", "shoulder_y", "shoulder_z")
        moved = 100 * np.linalg.norm(shoulder - shoulder.mean(0), axis=1).max()
        _, off = flexion_from_wrist(sim.R_true, truth.stack("wrist_x", "wrist_y", "wrist_z") - shoulder, geom)
        assert moved_cm[0] <= moved <= moved_cm[1] and off_cm[0] <= 100 * np.abs(off).max() <= off_cm[1]
    # the camera pixels of the ideal arm are the 4-DOF model's: the same as before the real arm
    np.testing.assert_allclose(ideal.wrist_pixel[:3], IDEAL_REACH_SEED5_PIXELS, atol=1e-3)


# the first three true pixels of reach, seed 5, as the simulator made them before REAL_ARM (99e455e)
IDEAL_REACH_SEED5_PIXELS = [[396.80481, 228.40018], [397.44394, 228.42140], [398.09390, 228.45602]]
