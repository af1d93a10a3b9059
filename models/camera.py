"""Pinhole camera with OpenCV's 5-coefficient lens distortion, and back-projection to rays in S.

Convention (contract): ``X_C = R X_S + t``; the image is the raw (distorted) one; distortion is
``[k1, k2, p1, p2, k3]`` exactly as in ``cv2.projectPoints``:

    x' = x (1 + k1 r² + k2 r⁴ + k3 r⁶) + 2 p1 x y + p2 (r² + 2 x²)
    y' = y (1 + k1 r² + k2 r⁴ + k3 r⁶) + p1 (r² + 2 y²) + 2 p2 x y,     r² = x² + y²

with ``(x, y)`` the normalised coordinates ``X_C[:2] / X_C[2]``. Pixels: ``u = fx x' + s y' + cx``,
``v = fy y' + cy``. Units: metres for positions, pixels for image coordinates.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "PinholeCamera",
    "distort",
    "undistort",
    "project",
    "pixel_to_normalized",
    "back_project",
    "camera_center",
    "look_at",
]


class PinholeCamera(eqx.Module):
    """Calibrated camera: intrinsics ``K`` (3x3), ``dist`` (5,), extrinsics ``R`` (3x3), ``t`` (3,) (m),
    and the image size in pixels."""

    K: Float[Array, "3 3"]
    dist: Float[Array, 5]
    R: Float[Array, "3 3"]
    t: Float[Array, 3]
    width: int = eqx.field(static=True, default=640)
    height: int = eqx.field(static=True, default=480)

    def __init__(self, K, dist, R, t, width: int = 640, height: int = 480):
        self.K = jnp.asarray(K)
        d = jnp.asarray(dist).reshape(-1)
        self.dist = jnp.concatenate([d, jnp.zeros(5 - d.shape[0], d.dtype)]) if d.shape[0] < 5 else d
        self.R = jnp.asarray(R)
        self.t = jnp.asarray(t).reshape(3)
        self.width = int(width)
        self.height = int(height)


def distort(xy: Float[ArrayLike, "... 2"], dist: Float[ArrayLike, 5]) -> Float[Array, "... 2"]:
    """Apply lens distortion to normalised image coordinates."""
    xy = jnp.asarray(xy)
    k1, k2, p1, p2, k3 = (jnp.asarray(dist, dtype=xy.dtype)[i] for i in range(5))
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return jnp.stack([xd, yd], -1)


def undistort(
    xy_distorted: Float[ArrayLike, "... 2"], dist: Float[ArrayLike, 5], iterations: int = 10
) -> Float[Array, "... 2"]:
    """Invert :func:`distort` by Newton's method (2x2 Jacobian by autodiff).

    Converges quadratically inside the image for calibrated lenses; 10 iterations reach float64
    round-off where OpenCV's default fixed-point scheme (5 iterations) still leaves an error near the
    corners. Differentiable (a fixed trip count: a scan). A loop, not unrolled: unrolled, the ten
    steps made every program that back-projects a pixel (the geometric pass, the filters'
    re-acquisition) 50 % slower to compile and no faster to run.
    """
    xy_distorted = jnp.asarray(xy_distorted)
    dist = jnp.asarray(dist, dtype=xy_distorted.dtype)

    def one(target):
        def body(_, xy):
            r = distort(xy, dist) - target
            J = jax.jacfwd(distort)(xy, dist)
            det = J[0, 0] * J[1, 1] - J[0, 1] * J[1, 0]  # 2x2 solve written out (no LAPACK call)
            step = jnp.stack([J[1, 1] * r[0] - J[0, 1] * r[1], J[0, 0] * r[1] - J[1, 0] * r[0]]) / det
            return xy - step

        return jax.lax.fori_loop(0, iterations, body, target)

    flat = xy_distorted.reshape(-1, 2)
    return jax.vmap(one)(flat).reshape(xy_distorted.shape)


def _world_to_camera(cam: PinholeCamera, X_S: Array) -> Array:
    R = jnp.asarray(cam.R, dtype=X_S.dtype)
    return X_S @ R.T + jnp.asarray(cam.t, dtype=X_S.dtype)


def project(cam: PinholeCamera, X_S: Float[ArrayLike, "... 3"]) -> Float[Array, "... 2"]:
    """Pixel ``(u, v)`` of points in S (m), as ``cv2.projectPoints`` with the same parameters."""
    X_S = jnp.asarray(X_S)
    X_C = _world_to_camera(cam, X_S)
    xy = X_C[..., :2] / X_C[..., 2:3]
    xd = distort(xy, cam.dist)
    K = jnp.asarray(cam.K, dtype=X_S.dtype)
    u = K[0, 0] * xd[..., 0] + K[0, 1] * xd[..., 1] + K[0, 2]
    v = K[1, 1] * xd[..., 1] + K[1, 2]
    return jnp.stack([u, v], -1)


def pixel_to_normalized(cam: PinholeCamera, uv: Float[ArrayLike, "... 2"]) -> Float[Array, "... 2"]:
    """Raw pixel to undistorted normalised coordinates (as ``cv2.undistortPoints`` without P)."""
    uv = jnp.asarray(uv)
    K = jnp.asarray(cam.K, dtype=uv.dtype)
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return undistort(jnp.stack([x, y], -1), cam.dist)


def camera_center(cam: PinholeCamera) -> Float[Array, 3]:
    """Optical centre in S (m): ``-Rᵀ t`` (the inverse of ``X_C = R X_S + t``)."""
    return -jnp.asarray(cam.R).T @ jnp.asarray(cam.t)


def back_project(
    cam: PinholeCamera, uv: Float[ArrayLike, "... 2"]
) -> tuple[Float[Array, 3], Float[Array, "... 3"]]:
    """Ray through raw pixel(s) in S: ``(origin, unit direction)``; points are origin + λ direction,
    λ > 0 in front of the camera (paper eq. 4-5)."""
    uv = jnp.asarray(uv)
    xy = pixel_to_normalized(cam, uv)
    d_C = jnp.concatenate([xy, jnp.ones_like(xy[..., :1])], -1)
    d_S = d_C @ jnp.asarray(cam.R, dtype=uv.dtype)  # Rᵀ d for row vectors
    d_S = d_S / jnp.linalg.norm(d_S, axis=-1, keepdims=True)
    return camera_center(cam).astype(uv.dtype), d_S


def look_at(
    position: Float[ArrayLike, 3], target: Float[ArrayLike, 3], up: Float[ArrayLike, 3] = (0.0, 0.0, 1.0)
) -> tuple[Float[Array, "3 3"], Float[Array, 3]]:
    """Extrinsics ``(R, t)`` of a camera at ``position`` (S, m) looking at ``target``: image x to the
    right, image y down, optical axis z forward; ``X_C = R X_S + t``."""
    c, target, up = (jnp.asarray(a, dtype=jnp.result_type(float)) for a in (position, target, up))
    z = target - c
    z = z / jnp.linalg.norm(z)
    x = jnp.cross(z, up)
    x = x / jnp.linalg.norm(x)
    y = jnp.cross(z, x)
    R = jnp.stack([x, y, z])
    return R, -R @ c
