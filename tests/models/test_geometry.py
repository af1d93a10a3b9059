import numpy as np
import pytest

from models.geometry import MISS, TANGENT, TWO_POINTS, ray_point_covariance, ray_sphere

O = np.zeros(3)
D = np.array([1.0, 0.0, 0.0])


def test_two_intersections_hand_computed():
    r = ray_sphere(O, D, np.array([2.0, 0.3, 0.0]), 0.5)
    assert int(r.count) == TWO_POINTS
    assert float(r.distance) == pytest.approx(0.3)
    h = np.sqrt(0.5**2 - 0.3**2)  # 0.4
    np.testing.assert_allclose(r.near, [2.0 - h, 0, 0], atol=1e-15)
    np.testing.assert_allclose(r.far, [2.0 + h, 0, 0], atol=1e-15)
    np.testing.assert_allclose(r.closest, [2.0, 0, 0])
    assert float(r.lam_near) == pytest.approx(1.6)


def test_tangent_and_miss():
    r = ray_sphere(O, D, np.array([2.0, 0.5, 0.0]), 0.5)
    assert int(r.count) == TANGENT
    np.testing.assert_allclose(r.near, [2.0, 0, 0])
    np.testing.assert_allclose(r.far, r.near)
    r = ray_sphere(O, D, np.array([2.0, 0.0, 0.6]), 0.5)
    assert int(r.count) == MISS
    assert float(r.distance) == pytest.approx(0.6)
    np.testing.assert_allclose(r.closest, [2.0, 0, 0])


def test_origin_inside_sphere_and_batch():
    centers = np.array([[0.1, 0.0, 0.0], [2.0, 0.3, 0.0], [2.0, 0.9, 0.0]])
    r = ray_sphere(O, np.tile(D, (3, 1)), centers, np.array([0.5, 0.5, 0.5]))
    np.testing.assert_array_equal(r.count, [TWO_POINTS, TWO_POINTS, MISS])
    assert float(r.lam_near[0]) < 0 < float(r.lam_far[0])  # one intersection behind the camera


def test_ray_point_covariance_is_the_intersections_first_order_motion_with_the_centre():
    """A shift δ of the sphere's centre moves the ray's intersection by J δ, J = d nᵀ / (n·d)
    (finite differences of ray_sphere): the covariance is σ² J Jᵀ along the ray, nothing across it;
    near tangency |n·d| is floored; the point's own variance is added on every axis."""
    origin, d = np.array([2.0, 0.1, 0.05]), np.array([-1.0, 0.02, -0.3])
    d /= np.linalg.norm(d)
    centre, radius, var = np.array([0.1, 0.0, -0.3]), 0.27, 0.015**2
    near = lambda c: np.asarray(ray_sphere(origin, d, c, radius).near)  # noqa: E731
    point = near(centre)
    J = np.stack([(near(centre + h) - near(centre - h)) / 2e-6 for h in 1e-6 * np.eye(3)], axis=1)
    C = np.asarray(ray_point_covariance(point, centre, origin, var))
    np.testing.assert_allclose(C, var * J @ J.T, atol=1e-10)
    across = np.cross(d, [0.0, 0.0, 1.0])
    assert abs(across @ C @ across) < 1e-14 and d @ C @ d > var  # along the ray, amplified
    # grazing: the ray passes the centre at 0.999 r; |n·d| = 0.045 is floored at 0.2
    c_graze = np.asarray(ray_sphere(origin, d, centre, radius).closest) + 0.999 * radius * (
        across / np.linalg.norm(across)
    )
    p = near(c_graze)
    G = np.asarray(ray_point_covariance(p, c_graze, origin, var, own_variance=1e-6))
    np.testing.assert_allclose(G, var / 0.2**2 * np.outer(d, d) + 1e-6 * np.eye(3), atol=1e-12)
