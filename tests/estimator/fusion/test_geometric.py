import jax.numpy as jnp
import numpy as np
import pytest

from estimator import get_mode, prepare, replay
from estimator.fusion.geometric import CASES, geometric_fusion
from estimator.fusion.inputs import FusionInputs
from models import so3
from models.arm import ArmGeometry, forward_kinematics
from models.camera import PinholeCamera, look_at, project
from models.geometry import choose_candidate
from tests.ideal import simulate  # the paper's geometry on the arm it describes

GEOM = ArmGeometry.from_degrees(0.30, 0.27)
DOWN = np.asarray(so3.euler_zyx_to_matrix(np.array([0.0, np.pi / 2, 0.0])))  # arm hanging down
K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _inputs(camera_pos, target, wrists, up=(0, 0, 1), valid=None):
    R, t = look_at(camera_pos, target, up)
    cam = PinholeCamera(K, np.zeros(5), R, t)
    uv = np.array(project(cam, np.asarray(wrists, float)))
    valid = np.ones(len(uv), bool) if valid is None else np.asarray(valid)
    uv[~valid] = np.nan
    n = len(uv)
    return FusionInputs(
        jnp.array([0.0, 10.0]),
        jnp.asarray(np.stack([DOWN, DOWN])),
        jnp.arange(n) * 0.1 + 0.05,
        jnp.asarray(uv),
        jnp.asarray(valid),
        GEOM,
        cam,
    )


def _wrist(alpha_deg):
    return np.asarray(forward_kinematics(DOWN, np.radians(alpha_deg), GEOM)[1])


def _run(inputs, eps=0.03, arc=0.05):
    g = geometric_fusion(inputs, eps, arc)
    elbow, wrist, case = g.elbow, g.wrist, g.case
    return np.asarray(elbow), np.asarray(wrist), [CASES[c] for c in np.asarray(case)]


@pytest.mark.slow
def test_flexion_arc_rejects_the_hyperextended_candidate():
    # Camera in front at elbow height looking back: the ray through the wrist (alpha = 90 deg,
    # forearm forward) passes through the elbow, so the far candidate is alpha = -90 deg.
    elbow = np.array([0.0, 0.0, -0.30])
    w = _wrist(90.0)
    inputs = _inputs((2.0, 0.0, -0.30), elbow, [w])
    e, est, cases = _run(inputs)
    np.testing.assert_allclose(e[0], elbow, atol=1e-12)
    assert cases == ["two_points"]
    np.testing.assert_allclose(est[0], w, atol=1e-9)


def test_motion_smoothness_picks_the_branch_of_the_previous_frame():
    # Camera straight above the flexion plane: a vertical ray at x = 0.27 sin(47.8 deg) meets the
    # arc twice, at alpha = 47.8 deg and its mirror 132.2 deg, both within the limits.
    a = np.degrees(np.arcsin(0.2 / 0.27))
    start = _wrist(10.0)  # unambiguous: its mirror (170 deg) lies outside the flexion limits
    inputs = _inputs((0.2, 0.0, 1.5), (0.2, 0.0, -0.4), [start, _wrist(a)], up=(1, 0, 0))
    _, est, cases = _run(inputs)
    assert cases == ["two_points", "two_points"]
    np.testing.assert_allclose(est[0], start, atol=1e-9)
    np.testing.assert_allclose(est[1], _wrist(a), atol=1e-9)
    # The rule itself: with the previous wrist on the other branch, the other candidate is taken.
    near, far = _wrist(180 - a), _wrist(a)
    for prev, expected in ((_wrist(120.0), near), (_wrist(30.0), far)):
        got = choose_candidate(prev, True, near, far, True, True, 0.0, 0.0)
        np.testing.assert_allclose(got, expected)


def test_near_miss_within_epsilon_takes_the_closest_ray_point_else_holds():
    elbow = np.array([0.0, 0.0, -0.30])
    cam_pos = np.array([2.0, 0.0, -0.30])
    # Points beside the sphere, perpendicular to the viewing direction (y offset), as seen from x = 2.
    first = _wrist(90.0)
    near_miss = elbow + np.array([0.0, 0.27 + 0.02, 0.0])
    far_miss = elbow + np.array([0.0, 0.27 + 0.06, 0.0])
    inputs = _inputs(cam_pos, elbow, [first, near_miss, far_miss])
    _, est, cases = _run(inputs, eps=0.03)
    assert cases == ["two_points", "near_miss", "hold"]
    # Closest ray point to the elbow: on the ray through near_miss, at the foot of the perpendicular.
    d = (near_miss - cam_pos) / np.linalg.norm(near_miss - cam_pos)
    foot = cam_pos + np.dot(elbow - cam_pos, d) * d
    np.testing.assert_allclose(est[1], foot, atol=1e-9)
    np.testing.assert_allclose(est[2], est[1], atol=1e-12)  # held from the previous frame
    # A miss with nothing to hold gives no estimate.
    _, est, cases = _run(_inputs(cam_pos, elbow, [far_miss]))
    assert cases == ["hold"] and np.isnan(est[0]).all()


def test_tangent_ray_gives_the_single_intersection():
    elbow = np.array([0.0, 0.0, -0.30])
    tangent_point = elbow + np.array([0.0, 0.27, 0.0])
    # The ray runs along x at y = 0.27 exactly: distance to the centre equals the radius.
    _, est, cases = _run(_inputs((2.0, 0.27, -0.30), tangent_point, [tangent_point]))
    assert cases == ["tangent"]
    np.testing.assert_allclose(est[0], tangent_point, atol=1e-9)


def test_lost_frames_have_no_wrist_but_an_elbow():
    inputs = _inputs((2.0, 0.0, -0.30), (0, 0, -0.3), [_wrist(90.0), _wrist(80.0)], valid=[False, True])
    e, est, cases = _run(inputs)
    assert cases[0] == "lost" and np.isnan(est[0]).all()
    assert np.isfinite(e).all() and np.isfinite(est[1]).all()


@pytest.fixture(scope="module")
def sessions():
    return {
        ex: simulate(seed=11, exercise=ex, video=False).session
        for ex in ("reach", "elbow_flexion", "abduction", "mixed")
    }


@pytest.mark.slow
def test_accuracy_on_simulated_sessions_meets_the_paper(sessions):
    """Paper: elbow ~2 cm, wrist 4-6 cm. Projected-truth pixels with 1.5 px noise."""
    for name, s in sessions.items():
        m = replay(s, "geometric").metrics
        assert m["elbow"]["mean_cm"] <= 2.0, name
        assert m["wrist"]["mean_cm"] <= 6.0, name
        assert m["frames_with_wrist"] == m["frames"], name
        assert m["elbow"]["mean_cm"] > 0.1, name  # the noise model is not a no-op


def test_float32_agrees_with_float64(sessions):
    s = sessions["reach"]
    mode = get_mode("geometric")
    r64 = mode.run(prepare(s, jnp.float64))
    r32 = mode.run(prepare(s, jnp.float32))
    assert r32.wrist.dtype == jnp.float32
    diff = np.linalg.norm(np.asarray(r32.wrist, float) - np.asarray(r64.wrist), axis=1)
    assert np.median(diff) < 1e-4  # 0.1 mm
    np.testing.assert_allclose(np.asarray(r32.elbow), np.asarray(r64.elbow), atol=1e-5)


def test_no_estimate_outside_the_imu_time_span(sessions):
    """Camera frames after the IMU stream ends (or before it starts) get empty rows, not an
    orientation extrapolated from the last sample."""
    import copy

    from sensors.session import Table

    s = copy.copy(sessions["reach"])
    imu = s.imu
    keep = imu["t"] <= imu["t"][-1] - 1.0  # the IMU stops one second early
    s.imu = Table({k: v[keep] for k, v in imu.data.items()})
    full = replay(sessions["reach"], "geometric")
    cut = replay(s, "geometric")
    t = np.asarray(cut.result.t)
    late = t > s.imu["t"][-1] + 0.011
    assert late.sum() >= 25 and cut.metrics["frames_outside_imu_span"] == late.sum()
    assert (
        np.isnan(np.asarray(cut.result.wrist)[late]).all() and np.isnan(np.asarray(cut.result.R)[late]).all()
    )
    inside = ~late & (t < s.imu["t"][-1] - 0.5)
    np.testing.assert_allclose(np.asarray(cut.result.wrist)[inside], np.asarray(full.result.wrist)[inside])
    assert "frames_outside_imu_span" not in full.metrics


def test_a_calibrated_setup_block_is_applied_by_prepare():
    """Noise-free sensors on a set-up with a 3 deg mounting, a band 2 cm up the forearm, a camera
    25 ms late and taped lengths: with the true set-up in session.json the paper's geometry is
    exact again; without it the wrist is centimetres off."""
    clean = dict(
        imu_noise_deg=0.0, heading_drift_deg_per_s=0.0, heading_random_walk_deg=0.0, soft_tissue_deg=0.0
    )
    sim = simulate(
        seconds=4.0, seed=6, exercise="reach", video=False, pixel_noise_px=0.0, mounting_error_deg=3.0,
        band_offset_m=0.02, camera_delay_s=0.025, length_error_m=0.015, **clean,
    )  # fmt: skip
    session = sim.session
    before = replay(session, "geometric").metrics["wrist"]["mean_cm"]
    session.meta["setup"] = {
        "mounting_deg": np.degrees(np.asarray(so3.log(jnp.asarray(sim.mounting)))).tolist(),
        "band_offset_m": 0.02,
        "time_offset_s": 0.025,
        "upper_arm_length": sim.config.upper_arm_length,
        "forearm_length": sim.config.forearm_length,
    }
    inputs = prepare(session)
    np.testing.assert_allclose(np.asarray(inputs.cam_t), sim.cam_t, atol=1e-9)  # the clock corrected
    np.testing.assert_allclose(np.asarray(inputs.imu_R), sim.R_true, atol=1e-6)  # the mounting taken out
    assert float(inputs.geometry.forearm_length) == sim.config.forearm_length
    after = replay(session, "geometric").metrics["wrist"]["mean_cm"]
    assert before > 0.8 and after < 0.05, (before, after)
    raw = prepare(session, setup=False)  # as recorded
    np.testing.assert_allclose(np.asarray(raw.cam_t), np.asarray(session.camera["t"]))
