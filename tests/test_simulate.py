import numpy as np
import pytest

from models import so3
from sensors.session import SessionError, read_session
from sensors.simulate import EXERCISES, simulate, write_simulation


@pytest.fixture(scope="module")
def sims():
    return {ex: simulate(seconds=6.0, seed=5, exercise=ex, video=False) for ex in EXERCISES}


def test_seeded_and_reproducible():
    a, b = simulate(seconds=2.0, seed=1, video=False), simulate(seconds=2.0, seed=1, video=False)
    c = simulate(seconds=2.0, seed=2, video=False)
    np.testing.assert_array_equal(a.session.imu["yaw"], b.session.imu["yaw"])
    np.testing.assert_array_equal(a.session.camera["u"], b.session.camera["u"])
    assert not np.allclose(a.session.imu["yaw"], c.session.imu["yaw"])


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
        assert sim.visible.all(), name  # the camera sees the band throughout
    elev = lambda s: np.degrees(np.arccos(-s.R_true[:, 2, 0]))  # noqa: E731
    assert np.ptp(elev(sims["reach"])) > 40 and np.ptp(elev(sims["abduction"])) > 40
    assert np.ptp(np.degrees(sims["elbow_flexion"].flexion_true)) > 80


def test_pixels_match_the_projected_wrist(sims):
    sim = sims["reach"]
    err = np.linalg.norm(sim.session.camera.stack("u", "v") - sim.wrist_pixel, axis=1)
    assert 1.0 < np.median(err) < 2.5  # 1.5 px per axis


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
