"""Rotation conversions for the sensor side: :mod:`models.so3` compiled once, numpy in and out.

Device drivers, emulators and file converters work sample by sample on numpy arrays; these wrappers
give them the one implementation of the maths that the filters use (precision: float64 with
``jax_enable_x64``, float32 otherwise). Angles in rad except where a name says ``_deg``; quaternions
``[w, x, y, z]``.
"""

from __future__ import annotations

import jax
import numpy as np

from models import so3

__all__ = [
    "quat_to_matrix",
    "matrix_to_quat",
    "euler_to_matrix",
    "matrix_to_euler_deg",
    "rotvec_to_matrix",
    "kabsch",
    "warm_up",
]

_quat_to_matrix = jax.jit(so3.quat_to_matrix)
_matrix_to_quat = jax.jit(so3.matrix_to_quat)
_euler_to_matrix = jax.jit(so3.euler_to_matrix, static_argnames="order")
_matrix_to_euler = jax.jit(so3.matrix_to_euler_zyx)
_exp = jax.jit(so3.exp)


def quat_to_matrix(q) -> np.ndarray:
    return np.asarray(_quat_to_matrix(np.asarray(q, float)), float)


def matrix_to_quat(R) -> np.ndarray:
    return np.asarray(_matrix_to_quat(np.asarray(R, float)), float)


def euler_to_matrix(angles_rad, order: str = "zyx") -> np.ndarray:
    """(roll, pitch, yaw) to the product of axis rotations in ``order`` (``"zyx"``: armtrack's and
    Xsens's ``Rz(yaw) Ry(pitch) Rx(roll)``); works on ``(..., 3)`` arrays."""
    return np.asarray(_euler_to_matrix(np.asarray(angles_rad, float), order=order), float)


def matrix_to_euler_deg(R) -> np.ndarray:
    """ZYX roll, pitch, yaw in degrees (the ``imu.csv`` convention); works on ``(..., 3, 3)``."""
    return np.degrees(np.asarray(_matrix_to_euler(np.asarray(R, float)), float))


def rotvec_to_matrix(w) -> np.ndarray:
    return np.asarray(_exp(np.asarray(w, float)), float)


def warm_up() -> None:
    """Compile the one-sample conversions a device driver calls per sample (a quaternion, a
    rotation matrix, three angles), so that a reader thread does not compile them on its first
    sample: that stalls the stream for ~0.1-0.5 s, long enough for a serial buffer to overflow or
    a monitor to call the device silent. Device readers call it when they open."""
    quat_to_matrix(np.array([1.0, 0.0, 0.0, 0.0]))
    R = np.eye(3)
    matrix_to_quat(R)
    matrix_to_euler_deg(R)
    euler_to_matrix(np.zeros(3))
    rotvec_to_matrix(np.zeros(3))


def kabsch(local, world, weights=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares rigid motion ``world ≈ R local + p`` (Kabsch / SVD), batched over leading axes.

    ``local``: ``(..., k, 3)`` or ``(k, 3)`` points in their own frame; ``world``: ``(..., k, 3)``
    with NaN where a point is missing; ``weights`` ``(..., k)`` (default: 1 where present). Returns
    ``R (..., 3, 3)`` (a proper rotation), ``p (..., 3)`` and the RMS residual ``(...)``; NaN where
    fewer than 3 points are present.
    """
    world = np.asarray(world, float)
    local = np.broadcast_to(np.asarray(local, float), world.shape)
    present = ~np.isnan(world).any(-1) & ~np.isnan(local).any(-1)
    w = present.astype(float) if weights is None else np.where(present, np.asarray(weights, float), 0.0)
    x = np.where(present[..., None], world, 0.0)
    l = np.where(present[..., None], local, 0.0)
    total = w.sum(-1)
    safe = np.maximum(total, 1e-300)[..., None]
    cl = (w[..., None] * l).sum(-2) / safe
    cx = (w[..., None] * x).sum(-2) / safe
    H = np.einsum("...k,...ki,...kj->...ij", w, l - cl[..., None, :], x - cx[..., None, :])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[..., 2, 2] = np.where(d == 0, 1.0, d)
    R = np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)
    p = cx - np.einsum("...ij,...j->...i", R, cl)
    fitted = np.einsum("...ij,...kj->...ki", R, l) + p[..., None, :]
    rms = np.sqrt((w * ((fitted - x) ** 2).sum(-1)).sum(-1) / safe[..., 0])
    bad = present.sum(-1) < 3
    R[bad] = np.nan
    p[bad] = np.nan
    rms = np.where(bad, np.nan, rms)
    return R, p, rms
