import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from models import so3

angles = st.floats(-3.1, 3.1)
pitches = st.floats(-1.5, 1.5)


@settings(max_examples=40, deadline=None)
@given(angles, pitches, angles)
def test_euler_round_trip(roll, pitch, yaw):
    rpy = np.array([roll, pitch, yaw])
    back = np.asarray(so3.matrix_to_euler_zyx(so3.euler_zyx_to_matrix(rpy)))
    np.testing.assert_allclose(back, rpy, atol=1e-9)


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3))
def test_exp_log_and_quaternion_round_trips(w):
    w = np.array(w)
    if np.linalg.norm(w) > 3.1:  # log returns angles in [0, pi]
        w = w / np.linalg.norm(w) * 3.1
    R = so3.exp(w)
    np.testing.assert_allclose(so3.log(R), w, atol=1e-9)
    np.testing.assert_allclose(so3.quat_to_matrix(so3.matrix_to_quat(R)), R, atol=1e-12)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_known_angles():
    Rz = so3.euler_zyx_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(Rz @ np.array([1.0, 0, 0]), [0, 1, 0], atol=1e-15)
    # Pitch +90 deg takes the sensor's x axis (the upper arm) straight down: the rest pose.
    Ry = so3.euler_zyx_to_matrix(np.array([0.0, np.pi / 2, 0.0]))
    np.testing.assert_allclose(Ry @ np.array([1.0, 0, 0]), [0, 0, -1], atol=1e-15)
    Rx = so3.euler_zyx_to_matrix(np.array([np.pi / 2, 0.0, 0.0]))
    np.testing.assert_allclose(Rx @ np.array([0.0, 1, 0]), [0, 0, 1], atol=1e-15)
    # Composition order of eq. 2: R = Rz(yaw) Ry(pitch) Rx(roll).
    rpy = np.array([0.3, -0.2, 0.7])
    expected = (
        so3.exp(np.array([0, 0, 0.7])) @ so3.exp(np.array([0, -0.2, 0])) @ so3.exp(np.array([0.3, 0, 0]))
    )
    np.testing.assert_allclose(so3.euler_zyx_to_matrix(rpy), expected, atol=1e-14)
    q = so3.matrix_to_quat(Rz)
    np.testing.assert_allclose(q, [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)], atol=1e-15)
    np.testing.assert_allclose(so3.rotation_angle(so3.exp(np.array([0.0, 2.5, 0.0]))), 2.5, atol=1e-12)


@pytest.mark.parametrize("offset", [0.0, 1e-10, 1e-6, 1e-3, -1e-6])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_gimbal_lock_neighbourhood(offset, sign):
    """Near pitch = ±90 deg the angles are ill-defined but the rotation must survive a round trip."""
    rpy = np.array([0.4, sign * (np.pi / 2 - abs(offset)), -1.1])
    R = so3.euler_zyx_to_matrix(rpy)
    back = so3.matrix_to_euler_zyx(R)
    assert np.all(np.isfinite(back))
    np.testing.assert_allclose(so3.euler_zyx_to_matrix(back), R, atol=1e-6)
    assert abs(back[1]) <= np.pi / 2 + 1e-12


@pytest.mark.slow
def test_finite_gradients_at_singular_points():
    for w in (np.zeros(3), np.array([np.pi, 0.0, 0.0]), np.array([0.0, 0.0, np.pi - 1e-9])):
        J = jax.jacfwd(lambda v: so3.log(so3.exp(v)))(w)
        assert np.all(np.isfinite(J))
        if np.linalg.norm(w) < 1:
            np.testing.assert_allclose(J, np.eye(3), atol=1e-12)
    g = jax.grad(lambda v: jnp.sum(so3.matrix_to_euler_zyx(so3.exp(v))))(np.array([0.0, np.pi / 2, 0.0]))
    assert np.all(np.isfinite(g))
    # d exp(w)/dw at 0 is the hat operator's basis.
    J = jax.jacfwd(so3.exp)(np.zeros(3))
    for i in range(3):
        np.testing.assert_allclose(J[..., i], so3.hat(np.eye(3)[i]), atol=1e-15)


def test_log_gradient_matches_finite_differences():
    R0 = so3.exp(np.array([0.2, -1.0, 0.5]))
    f = lambda d: so3.log(so3.boxplus(R0, d))  # noqa: E731
    d0 = np.array([0.01, 0.02, -0.03])
    J = np.asarray(jax.jacfwd(f)(d0))
    h = 1e-6
    num = np.stack([(np.asarray(f(d0 + h * e)) - np.asarray(f(d0 - h * e))) / (2 * h) for e in np.eye(3)], -1)
    np.testing.assert_allclose(J, num, atol=1e-7)


def test_boxplus_boxminus_inverse_and_batch():
    rng = np.random.default_rng(0)
    R0 = so3.exp(rng.normal(size=(5, 3)))
    R1 = so3.exp(rng.normal(size=(5, 3)))
    np.testing.assert_allclose(so3.boxplus(R0, so3.boxminus(R1, R0)), R1, atol=1e-12)
    assert so3.boxminus(R1, R0).shape == (5, 3)
    assert so3.matrix_to_euler_zyx(R0.reshape(5, 3, 3)).shape == (5, 3)


@pytest.mark.slow
def test_interpolate_is_geodesic():
    R0, R1 = so3.exp(np.array([0.0, 0.0, 0.2])), so3.exp(np.array([0.0, 0.0, 1.0]))
    R = so3.interpolate(np.array([-1.0, 0.25, 0.5, 2.0]), np.array([0.0, 1.0]), np.stack([R0, R1]))
    np.testing.assert_allclose(so3.log(R)[:, 2], [0.2, 0.4, 0.6, 1.0], atol=1e-12)


@pytest.mark.slow
def test_float32_agrees_with_float64():
    rng = np.random.default_rng(1)
    w = rng.normal(size=(50, 3))
    R64 = so3.exp(w)
    R32 = so3.exp(w.astype(np.float32))
    assert R32.dtype == jnp.float32
    np.testing.assert_allclose(R32, R64, atol=1e-6)
    np.testing.assert_allclose(so3.log(R32), so3.log(R64), atol=1e-5)
    e32 = so3.matrix_to_euler_zyx(R32)
    assert e32.dtype == jnp.float32
    np.testing.assert_allclose(so3.euler_zyx_to_matrix(e32), R64, atol=1e-5)


def _central_jacobian(f, x, h):
    cols = [(np.asarray(f(x + h * e)) - np.asarray(f(x - h * e))) / (2 * h) for e in np.eye(x.shape[0])]
    return np.stack(cols, -1)


@pytest.mark.slow
@pytest.mark.parametrize("angle", [0.0, 1e-6, 3e-3, 0.0101, 0.5, 2.0, np.pi - 1e-3])
def test_custom_derivatives_of_exp_and_log_match_finite_differences(angle):
    """exp and log carry analytic JVPs (right Jacobians): they must agree with central differences
    on either side of the series thresholds and near π, and be differentiable once more."""
    axis = np.array([0.36, -0.48, 0.8])
    w = angle * axis
    R = so3.exp(w)
    f_exp = lambda d: so3.boxminus(so3.exp(w + d), R)  # noqa: E731  body increment of Exp(w + d)
    J = np.asarray(jax.jacfwd(f_exp)(np.zeros(3)))
    np.testing.assert_allclose(J, so3.right_jacobian(w), atol=1e-12)
    np.testing.assert_allclose(J, _central_jacobian(f_exp, np.zeros(3), 1e-6), atol=1e-8)
    f_log = lambda d: so3.log(so3.boxplus(R, d))  # noqa: E731
    J = np.asarray(jax.jacfwd(f_log)(np.zeros(3)))
    np.testing.assert_allclose(J, so3.right_jacobian_inverse(w), atol=1e-12)
    np.testing.assert_allclose(J, _central_jacobian(f_log, np.zeros(3), 1e-7), atol=1e-6)
    np.testing.assert_allclose(so3.right_jacobian(w) @ so3.right_jacobian_inverse(w), np.eye(3), atol=1e-12)
    # second order (tune differentiates through the filters' Jacobians): finite and consistent
    g = lambda d: jnp.sum(jax.jacfwd(f_log)(d) ** 2)  # noqa: E731
    d0 = np.array([1e-3, -2e-3, 1.5e-3])
    num = _central_jacobian(lambda d: g(d)[None], d0, 1e-6)[0]
    np.testing.assert_allclose(jax.grad(g)(d0), num, atol=1e-6)
    # float32 Jacobians agree with float64
    J32 = jax.jacfwd(lambda d: so3.log(so3.boxplus(R.astype(np.float32), d)))(np.zeros(3, np.float32))
    assert J32.dtype == jnp.float32
    np.testing.assert_allclose(J32, so3.right_jacobian_inverse(w), atol=2e-5 if angle < 3 else 2e-3)
