import jax
import numpy as np
import pytest

from models import so3
from models.arm import ArmGeometry, arc_distance, elbow_position, flexion_from_wrist, forward_kinematics

GEOM = ArmGeometry.from_degrees(0.30, 0.27)


def test_forward_kinematics_hand_computed():
    I = np.eye(3)
    e, w = forward_kinematics(I, 0.0, GEOM)
    np.testing.assert_allclose(e, [0.30, 0, 0])
    np.testing.assert_allclose(w, [0.57, 0, 0])
    _, w = forward_kinematics(I, np.pi / 2, GEOM)
    np.testing.assert_allclose(w, [0.30, 0, 0.27], atol=1e-15)
    # Arm hanging down (pitch 90 deg), elbow flexed 90 deg: the forearm points forward (+x of S).
    down = so3.euler_zyx_to_matrix(np.array([0.0, np.pi / 2, 0.0]))
    e, w = forward_kinematics(down, np.pi / 2, GEOM)
    np.testing.assert_allclose(e, [0, 0, -0.30], atol=1e-15)
    np.testing.assert_allclose(w, [0.27, 0, -0.30], atol=1e-15)
    # Arm raised sideways (yaw -90 deg, pitch 0): elbow on the subject's right (-y).
    side = so3.euler_zyx_to_matrix(np.array([0.0, 0.0, -np.pi / 2]))
    np.testing.assert_allclose(elbow_position(side, GEOM), [0, -0.30, 0], atol=1e-15)


def test_batched_and_vmapped_over_geometry():
    rng = np.random.default_rng(0)
    R = so3.exp(rng.normal(size=(7, 3)))
    a = rng.uniform(0, 2.5, size=7)
    e, w = forward_kinematics(R, a, GEOM)
    assert e.shape == w.shape == (7, 3)
    np.testing.assert_allclose(np.linalg.norm(w - e, axis=1), 0.27, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 0.30, atol=1e-12)
    geoms = ArmGeometry(np.array([0.25, 0.35]), np.array([0.2, 0.3]), np.zeros(2), np.full(2, 2.6))
    E = jax.vmap(lambda g: elbow_position(R[0], g))(geoms)
    np.testing.assert_allclose(np.linalg.norm(E, axis=1), [0.25, 0.35], atol=1e-12)


def test_flexion_from_wrist_inverts_fk():
    R = so3.exp(np.array([0.3, 1.2, -0.4]))
    for a in (0.0, 0.5, 2.0, 2.6):
        _, w = forward_kinematics(R, a, GEOM)
        alpha, off = flexion_from_wrist(R, w, GEOM)
        assert alpha == pytest.approx(a, abs=1e-12)
        assert off == pytest.approx(0.0, abs=1e-12)


def test_arc_distance_cases():
    I = np.eye(3)
    _, on_arc = forward_kinematics(I, 1.0, GEOM)
    assert arc_distance(I, on_arc, GEOM) == pytest.approx(0.0, abs=1e-12)
    # Off the plane by 5 cm: distance 5 cm.
    assert arc_distance(I, on_arc + np.array([0, 0.05, 0]), GEOM) == pytest.approx(0.05, abs=1e-12)
    # Hyper-extended by 90 deg (alpha = -90 deg): nearest point is the straight arm, end alpha = 0.
    p = np.array([0.30, 0.0, -0.27])
    assert arc_distance(I, p, GEOM) == pytest.approx(np.hypot(0.27, 0.27), abs=1e-12)
    # Beyond the upper limit (alpha = 170 deg): nearest end is 149.75 deg.
    a = np.radians(170.0)
    p = np.array([0.30 + 0.27 * np.cos(a), 0, 0.27 * np.sin(a)])
    chord = 2 * 0.27 * np.sin(np.radians(170.0 - 149.75) / 2)
    assert arc_distance(I, p, GEOM) == pytest.approx(chord, abs=1e-12)


def test_forearm_deviation_leaves_the_flexion_plane_on_the_sphere():
    from models.arm import band_of, wrist_of, wrist_position
    from models.state import arm_space

    rng = np.random.default_rng(1)
    R = np.asarray(so3.exp(rng.normal(size=(5, 3))))
    a = rng.uniform(0.1, 2.4, size=5)
    b = rng.uniform(-0.4, 0.4, size=5)
    w = np.asarray(wrist_position(R, a, GEOM, b))
    e = np.asarray(elbow_position(R, GEOM))
    np.testing.assert_allclose(np.linalg.norm(w - e, axis=1), 0.27, atol=1e-12)  # still on the sphere
    alpha, off = flexion_from_wrist(R, w, GEOM)
    np.testing.assert_allclose(alpha, a, atol=1e-12)  # the flexion is the spherical angle
    np.testing.assert_allclose(off, 0.27 * np.sin(b), atol=1e-12)  # FL sin β out of the plane
    np.testing.assert_allclose(wrist_position(R, a, GEOM, 0.0 * b), wrist_position(R, a, GEOM), atol=1e-15)
    # a state with the block: wrist_of uses it; the band's centre lies 2 cm up the forearm
    space = arm_space(forearm_deviation=True)
    x = space.make(np.float64, orientation=R[0], flexion=a[0], forearm_deviation=b[0])
    np.testing.assert_allclose(wrist_of(x, GEOM), w[0], atol=1e-12)
    band = np.asarray(band_of(x, GEOM, 0.02))
    np.testing.assert_allclose(np.linalg.norm(w[0] - band), 0.02, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(band - e[0]), 0.25, atol=1e-12)


def test_the_shoulder_rhythm_moves_the_joint_with_the_humerus_within_its_range():
    """The joint at A (c(u) - c(u0)): zero where the humerus is along u0, linear inside the range
    it was fitted on and held at its edge beyond it; the elbow and the wrist move with it (the
    forearm's length and the flexion read back unchanged); float32 agrees with float64."""
    from models.arm import REAL_ARM_RHYTHM, ShoulderRhythm, shoulder_displacement, wrist_position

    rng = np.random.default_rng(1)
    R = np.asarray(so3.exp(rng.normal(size=(9, 3))))
    R0 = np.asarray(so3.euler_zyx_to_matrix(np.array([0.0, np.pi / 2, 0.0])))  # hanging: u0 = -z
    A = np.asarray(REAL_ARM_RHYTHM["matrix"])
    lo, hi = np.asarray(REAL_ARM_RHYTHM["lower"]), np.asarray(REAL_ARM_RHYTHM["upper"])
    geom = GEOM.with_rhythm(ShoulderRhythm(A, R0[:, 0], lo, hi))
    np.testing.assert_allclose(shoulder_displacement(R0, geom), 0.0, atol=1e-15)
    expected = (np.clip(R[:, :, 0], lo, hi) - np.clip(R0[:, 0], lo, hi)) @ A.T
    np.testing.assert_allclose(shoulder_displacement(R, geom), expected, atol=1e-15)
    assert np.abs(expected).max() > 0.02  # a few cm: the real arms' size
    e, e_fixed = elbow_position(R, geom), elbow_position(R, GEOM)
    np.testing.assert_allclose(np.asarray(e) - np.asarray(e_fixed), expected, atol=1e-15)
    flexion = rng.uniform(0.1, 2.5, 9)
    w = wrist_position(R, flexion, geom)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(w) - np.asarray(e), axis=1), 0.27, atol=1e-12)
    back, off = flexion_from_wrist(R, w, geom)
    np.testing.assert_allclose(back, flexion, atol=1e-9)
    np.testing.assert_allclose(off, 0.0, atol=1e-12)
    # pointed straight up (u_z 1, beyond the fitted 0.69): held where the range ends
    up = np.asarray(so3.euler_zyx_to_matrix(np.array([0.0, -np.pi / 2, 0.0])))
    edge = np.clip([0.0, 0.0, 1.0], lo, hi)
    np.testing.assert_allclose(
        shoulder_displacement(up, geom), A @ (edge - np.clip(R0[:, 0], lo, hi)), atol=1e-15
    )
    r32 = shoulder_displacement(R.astype(np.float32), jax.tree_util.tree_map(lambda a: np.float32(a), geom))
    assert np.asarray(r32).dtype == np.float32
    np.testing.assert_allclose(r32, expected, atol=1e-6)
