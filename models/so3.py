"""Rotations in 3D (SO(3)) as plain arrays, with leading batch axes everywhere.

Conventions
-----------
- A rotation is a ``(..., 3, 3)`` matrix ``R`` acting on column vectors: ``x_S = R @ x_M``.
- Quaternions are ``(..., 4)`` arrays ``[w, x, y, z]`` (scalar first), unit norm.
- Euler angles are ``(..., 3)`` arrays ``[roll, pitch, yaw]`` in radians for the ZYX convention of the
  paper (eq. 2): ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``.
- The tangent space is the body (right) tangent space: ``boxplus(R, d) = R @ exp(d)`` and
  ``boxminus(R1, R0) = log(R0.T @ R1)``, so that ``boxplus(R0, boxminus(R1, R0)) == R1``.

Every function is differentiable with finite gradients at the singular points (angle 0 and angle π)
thanks to "safe" inputs inside ``jnp.where`` branches.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "hat",
    "vee",
    "exp",
    "log",
    "boxplus",
    "boxminus",
    "euler_to_matrix",
    "euler_zyx_to_matrix",
    "matrix_to_euler_zyx",
    "quat_to_matrix",
    "matrix_to_quat",
    "rotation_angle",
    "right_jacobian",
    "right_jacobian_inverse",
    "interpolate",
]

# Below this squared angle (rad^2) the Taylor expansions are used: their truncation error is
# ~theta^4/120 ~ 1e-20 there, far below float64 resolution.
_SMALL_ANGLE_SQ = 1e-8
# Below this squared angle the right Jacobians' coefficients, which cancel in floating point, are
# taken from their series (truncation ~theta^4/5040 ~ 2e-12 there).
_TAYLOR_SQ = 1e-4


def hat(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """Skew-symmetric matrix ``[w]x`` with ``hat(w) @ v == cross(w, v)``."""
    w = jnp.asarray(w)
    x, y, z = w[..., 0], w[..., 1], w[..., 2]
    o = jnp.zeros_like(x)
    return jnp.stack([jnp.stack([o, -z, y], -1), jnp.stack([z, o, -x], -1), jnp.stack([-y, x, o], -1)], -2)


def vee(W: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 3"]:
    """Inverse of :func:`hat` (takes the skew part of ``W``)."""
    W = jnp.asarray(W)
    return 0.5 * jnp.stack(
        [W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]], -1
    )


@jax.custom_jvp
def exp(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """Rotation vector (axis * angle, rad) to rotation matrix (Rodrigues' formula).

    Derivative (a custom JVP): ``d Exp(w) = Exp(w) [J_r(w) dw]×`` with the right Jacobian of SO(3)."""
    return _exp(w)


def _exp_coefficients(theta_sq):
    """``sin θ / θ``, ``(1 - cos θ) / θ²`` and ``(θ - sin θ) / θ³``, by Taylor series near 0."""
    small = theta_sq < _SMALL_ANGLE_SQ
    safe_sq = jnp.where(small, 1.0, theta_sq)
    theta = jnp.sqrt(safe_sq)
    a = jnp.where(small, 1.0 - theta_sq / 6.0, jnp.sin(theta) / theta)
    b = jnp.where(small, 0.5 - theta_sq / 24.0, (1.0 - jnp.cos(theta)) / safe_sq)
    taylor = theta_sq < _TAYLOR_SQ  # (1 - a) / θ² cancels: series well above the angle-0 threshold
    c = jnp.where(taylor, 1.0 / 6.0 - theta_sq / 120.0, (1.0 - a) / jnp.where(taylor, 1.0, theta_sq))
    return a, b, c


def _exp(w):
    w = jnp.asarray(w)
    a, b, _ = _exp_coefficients(jnp.sum(w * w, axis=-1))
    K = hat(w)
    eye = jnp.eye(3, dtype=w.dtype)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def right_jacobian(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """``J_r(w) = I - (1 - cos θ)/θ² [w]× + (θ - sin θ)/θ³ [w]×²``: ``Exp(w + δ) ≈ Exp(w) Exp(J_r(w) δ)``."""
    w = jnp.asarray(w)
    _, b, c = _exp_coefficients(jnp.sum(w * w, axis=-1))
    K = hat(w)
    eye = jnp.eye(3, dtype=w.dtype)
    return eye - b[..., None, None] * K + c[..., None, None] * (K @ K)


@exp.defjvp
def _exp_jvp(primals, tangents):
    (w,), (dw,) = primals, tangents
    w = jnp.asarray(w)
    R = _exp(w)
    return R, R @ hat(jnp.einsum("...ij,...j->...i", right_jacobian(w), dw))


def matrix_to_quat(R: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 4"]:
    """Rotation matrix to unit quaternion ``[w, x, y, z]`` with ``w >= 0`` (Shepperd's method)."""
    R = jnp.asarray(R)
    r00, r01, r02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    r10, r11, r12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    r20, r21, r22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    trace = r00 + r11 + r22
    # Four candidate formulas; each is well conditioned where its pivot is the largest.
    # Pivots are clamped so that the branches not taken have finite gradients.
    tiny = jnp.finfo(R.dtype).tiny ** 0.5

    s_w = 2.0 * jnp.sqrt(jnp.maximum(1.0 + trace, tiny))
    q_w = jnp.stack([0.25 * s_w, (r21 - r12) / s_w, (r02 - r20) / s_w, (r10 - r01) / s_w], -1)
    s_x = 2.0 * jnp.sqrt(jnp.maximum(1.0 + r00 - r11 - r22, tiny))
    q_x = jnp.stack([(r21 - r12) / s_x, 0.25 * s_x, (r01 + r10) / s_x, (r02 + r20) / s_x], -1)
    s_y = 2.0 * jnp.sqrt(jnp.maximum(1.0 - r00 + r11 - r22, tiny))
    q_y = jnp.stack([(r02 - r20) / s_y, (r01 + r10) / s_y, 0.25 * s_y, (r12 + r21) / s_y], -1)
    s_z = 2.0 * jnp.sqrt(jnp.maximum(1.0 - r00 - r11 + r22, tiny))
    q_z = jnp.stack([(r10 - r01) / s_z, (r02 + r20) / s_z, (r12 + r21) / s_z, 0.25 * s_z], -1)
    pivots = jnp.stack([trace, r00, r11, r22], -1)
    which = jnp.argmax(pivots, axis=-1)[..., None]
    q = jnp.where(which == 0, q_w, jnp.where(which == 1, q_x, jnp.where(which == 2, q_y, q_z)))
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def quat_to_matrix(q: Float[ArrayLike, "... 4"]) -> Float[Array, "... 3 3"]:
    """Quaternion ``[w, x, y, z]`` (normalised here) to rotation matrix."""
    q = jnp.asarray(q)
    q = q / jnp.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return jnp.stack(
        [
            jnp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            jnp.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            jnp.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


@jax.custom_jvp
def log(R: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 3"]:
    """Rotation matrix to rotation vector (rad), angle in [0, π].

    Computed through the quaternion, ``w = 2 atan2(|v|, q_w) v / |v|``, which stays accurate and has
    finite gradients both at angle 0 and at angle π (where the matrix formula divides by sin θ).

    Derivative (a custom JVP, so that Jacobians by ``jax.jacfwd`` do not differentiate the
    quaternion's four candidate branches): a tangent ``dR`` moves ``R`` by the body rotation
    ``δ = vee(Rᵀ dR)`` (the skew part: tangents of rotations are ``R [δ]×``), and
    ``d log = J_r⁻¹(w) δ`` with the inverse right Jacobian of SO(3), finite on ``[0, π]``.
    """
    return _log(R)


def _log(R):
    q = matrix_to_quat(R)
    qw, v = q[..., 0], q[..., 1:]
    n_sq = jnp.sum(v * v, axis=-1)
    small = n_sq < _SMALL_ANGLE_SQ
    n = jnp.sqrt(jnp.where(small, 1.0, n_sq))
    safe_w = jnp.where(small, qw, 1.0)  # qw ~ 1 when the angle is small
    factor = jnp.where(
        small,
        2.0 / safe_w * (1.0 - n_sq / (3.0 * safe_w * safe_w)),
        2.0 * jnp.arctan2(n, qw) / n,
    )
    return factor[..., None] * v


def right_jacobian_inverse(w: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """``J_r⁻¹(w) = I + ½ [w]× + (1/θ² - cot(θ/2) / (2θ)) [w]×²``: ``log(Exp(w) Exp(δ)) ≈ w + J_r⁻¹(w) δ``.
    Finite for angles in ``[0, π]`` (series coefficient 1/12 + θ²/720 near 0)."""
    w = jnp.asarray(w)
    theta_sq = jnp.sum(w * w, axis=-1)
    small = theta_sq < _TAYLOR_SQ
    theta = jnp.sqrt(jnp.where(small, 1.0, theta_sq))
    half = 0.5 * theta
    c = jnp.where(
        small,
        1.0 / 12.0 + theta_sq / 720.0,
        1.0 / (theta * theta) - jnp.cos(half) / (2.0 * theta * jnp.sin(half)),
    )
    W = hat(w)
    eye = jnp.eye(3, dtype=w.dtype)
    return eye + 0.5 * W + c[..., None, None] * (W @ W)


@log.defjvp
def _log_jvp(primals, tangents):
    (R,), (dR,) = primals, tangents
    R = jnp.asarray(R)
    w = _log(R)
    delta = vee(jnp.swapaxes(R, -1, -2) @ dR)
    return w, jnp.einsum("...ij,...j->...i", right_jacobian_inverse(w), delta)


def rotation_angle(R: Float[ArrayLike, "... 3 3"]) -> Float[Array, ...]:
    """Angle (rad, in [0, π]) of a rotation matrix."""
    w = log(R)
    return jnp.sqrt(jnp.sum(w * w, axis=-1))


def boxplus(R: Float[ArrayLike, "... 3 3"], delta: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """``R ⊞ δ = R Exp(δ)``: perturb ``R`` by a body-frame rotation vector ``δ`` (rad)."""
    return jnp.asarray(R) @ exp(delta)


def boxminus(R1: Float[ArrayLike, "... 3 3"], R0: Float[ArrayLike, "... 3 3"]) -> Float[Array, "... 3"]:
    """``R1 ⊟ R0 = Log(R0ᵀ R1)``: the body-frame rotation vector (rad) taking ``R0`` to ``R1``."""
    R0 = jnp.asarray(R0)
    return log(jnp.swapaxes(R0, -1, -2) @ jnp.asarray(R1))


def _rx(a):
    c, s, o, i = jnp.cos(a), jnp.sin(a), jnp.zeros_like(a), jnp.ones_like(a)
    return jnp.stack([jnp.stack([i, o, o], -1), jnp.stack([o, c, -s], -1), jnp.stack([o, s, c], -1)], -2)


def _ry(a):
    c, s, o, i = jnp.cos(a), jnp.sin(a), jnp.zeros_like(a), jnp.ones_like(a)
    return jnp.stack([jnp.stack([c, o, s], -1), jnp.stack([o, i, o], -1), jnp.stack([-s, o, c], -1)], -2)


def _rz(a):
    c, s, o, i = jnp.cos(a), jnp.sin(a), jnp.zeros_like(a), jnp.ones_like(a)
    return jnp.stack([jnp.stack([c, -s, o], -1), jnp.stack([s, c, o], -1), jnp.stack([o, o, i], -1)], -2)


def euler_to_matrix(rpy: Float[ArrayLike, "... 3"], order: str = "zyx") -> Float[Array, "... 3 3"]:
    """``[roll, pitch, yaw]`` (rad, rotations about x, y, z) to the product of the axis rotations in
    ``order``, left to right: ``"zyx"`` is ``Rz(yaw) Ry(pitch) Rx(roll)``, ``"xyz"`` is
    ``Rx(roll) Ry(pitch) Rz(yaw)``."""
    rpy = jnp.asarray(rpy)
    if sorted(order) != ["x", "y", "z"]:
        raise ValueError(f"Euler order {order!r}: expected a permutation of 'xyz'")
    axis = {"x": _rx(rpy[..., 0]), "y": _ry(rpy[..., 1]), "z": _rz(rpy[..., 2])}
    return axis[order[0]] @ axis[order[1]] @ axis[order[2]]


def euler_zyx_to_matrix(rpy: Float[ArrayLike, "... 3"]) -> Float[Array, "... 3 3"]:
    """``[roll, pitch, yaw]`` (rad) to ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (paper eq. 2)."""
    return euler_to_matrix(rpy, "zyx")


def matrix_to_euler_zyx(R: Float[ArrayLike, "... 3 3"], gimbal_tol: float = 1e-7) -> Float[Array, "... 3"]:
    """Rotation matrix to ``[roll, pitch, yaw]`` (rad): roll, yaw in (-π, π], pitch in [-π/2, π/2].

    At gimbal lock (|pitch| = 90°, where only roll ∓ yaw is defined) roll is set to 0 and the whole
    rotation about the vertical goes into yaw. ``gimbal_tol`` is the threshold on cos(pitch).
    """
    R = jnp.asarray(R)
    r00, r10, r20 = R[..., 0, 0], R[..., 1, 0], R[..., 2, 0]
    c_sq = r00 * r00 + r10 * r10
    locked = c_sq < gimbal_tol * gimbal_tol
    c = jnp.sqrt(jnp.where(locked, 1.0, c_sq))
    pitch = jnp.arctan2(-r20, jnp.where(locked, 0.0, c))
    # Safe arguments keep atan2(0, 0) out of the gradient in the branch not taken.
    roll = jnp.where(
        locked,
        0.0,
        jnp.arctan2(jnp.where(locked, 0.0, R[..., 2, 1]), jnp.where(locked, 1.0, R[..., 2, 2])),
    )
    yaw = jnp.where(
        locked,
        jnp.arctan2(-R[..., 0, 1], R[..., 1, 1]),
        jnp.arctan2(jnp.where(locked, 0.0, r10), jnp.where(locked, 1.0, r00)),
    )
    return jnp.stack([roll, pitch, yaw], -1)


def interpolate(
    t_query: Float[ArrayLike, " m"], t: Float[ArrayLike, " n"], R: Float[ArrayLike, "n 3 3"]
) -> Float[Array, "m 3 3"]:
    """Geodesic (slerp) interpolation of a rotation time series at ``t_query`` (s).

    ``t`` must be increasing. Queries outside ``[t[0], t[-1]]`` take the end value.
    """
    t = jnp.asarray(t)
    R = jnp.asarray(R)
    t_query = jnp.asarray(t_query, dtype=t.dtype)
    i = jnp.clip(jnp.searchsorted(t, t_query, side="right") - 1, 0, t.shape[0] - 2)
    t0, t1 = t[i], t[i + 1]
    s = jnp.clip((t_query - t0) / (t1 - t0), 0.0, 1.0)
    R0, R1 = R[i], R[i + 1]
    return boxplus(R0, s[:, None] * boxminus(R1, R0))
