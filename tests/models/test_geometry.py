import numpy as np
import pytest

from models.geometry import MISS, TANGENT, TWO_POINTS, ray_sphere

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
