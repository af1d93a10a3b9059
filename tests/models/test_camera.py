import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from models import so3
from models.camera import (
    PinholeCamera,
    back_project,
    camera_center,
    distort,
    pixel_to_normalized,
    project,
    undistort,
)

K = np.array([[535.9157, 0.0, 342.2832], [0.0, 535.9157, 235.5708], [0.0, 0.0, 1.0]])
DIST = np.array([-0.26637, -0.03859, 0.00178, -0.00028, 0.23839])


@pytest.fixture(scope="module")
def cam():
    R = np.asarray(so3.exp(np.array([0.1, -0.3, 0.05])))
    return PinholeCamera(K, DIST, R, np.array([0.05, -0.1, 1.8]))


@pytest.fixture(scope="module")
def points(cam):
    rng = np.random.default_rng(0)
    X = rng.uniform(-0.4, 0.4, size=(200, 3))
    uv = np.asarray(project(cam, X))
    inside = (uv[:, 0] > 0) & (uv[:, 0] < 640) & (uv[:, 1] > 0) & (uv[:, 1] < 480)
    return X[inside]


def test_project_matches_opencv(cam, points):
    rvec = cv2.Rodrigues(np.asarray(cam.R))[0]
    ref = cv2.projectPoints(points, rvec, np.asarray(cam.t), K, DIST)[0][:, 0]
    np.testing.assert_allclose(project(cam, points), ref, atol=1e-9)
    cam32 = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float32), cam)
    uv32 = project(cam32, points.astype(np.float32))
    assert uv32.dtype == jnp.float32
    np.testing.assert_allclose(uv32, ref, atol=2e-3)


def test_undistort_matches_opencv_converged(cam, points):
    uv = np.asarray(project(cam, points))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    ref = cv2.undistortPoints(uv[:, None, :], K, DIST, criteria=crit)[:, 0]
    ours = np.asarray(pixel_to_normalized(cam, uv))
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    # And the exact inverse of distort (what OpenCV's 5-iteration default only approximates).
    X_C = points @ np.asarray(cam.R).T + np.asarray(cam.t)
    np.testing.assert_allclose(ours, X_C[:, :2] / X_C[:, 2:], atol=1e-11)


@pytest.mark.slow
def test_undistort_is_differentiable():
    xd = np.array([0.3, -0.2])
    J = jax.jacfwd(undistort)(xd, DIST)
    Jd = jax.jacfwd(distort)(undistort(xd, DIST), DIST)
    np.testing.assert_allclose(J @ Jd, np.eye(2), atol=1e-9)


def test_back_project_ray_passes_through_point(cam, points):
    origin, d = back_project(cam, project(cam, points))
    np.testing.assert_allclose(origin, camera_center(cam))
    v = points - np.asarray(origin)
    lam = np.sum(v * np.asarray(d), axis=1)
    assert np.all(lam > 0)
    np.testing.assert_allclose(np.linalg.norm(v - lam[:, None] * np.asarray(d), axis=1), 0, atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
