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

__all__ = ["quat_to_matrix", "matrix_to_quat", "euler_to_matrix", "matrix_to_euler_deg", "rotvec_to_matrix"]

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
