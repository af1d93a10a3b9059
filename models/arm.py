"""The paper's 4-DOF arm: a 3-DOF shoulder (upper-arm orientation) and a 1-DOF elbow (flexion).

Frames (see the architecture's contract): S is the shoulder frame (origin at the shoulder joint),
M is the upper-arm sensor frame whose x axis lies along the upper arm. ``R_SM`` maps M coordinates to
S. The forearm moves in the x-z plane of M at flexion angle α (α = 0: straight arm):

    elbow  X_E = R_SM [UL, 0, 0]                                   (paper eq. 3)
    wrist  X_W = R_SM ([UL, 0, 0] + FL [cos α, 0, sin α])

Real forearms leave that plane (carrying angle, skin motion under the sensor, a sensor strapped
with a roll): a state may carry the forearm's deviation β (rad) out of it, the forearm direction
then being ``[cos β cos α, sin β, cos β sin α]`` (spherical angles about M's y axis, the flexion
axis; β = 0 is the paper's model).

Lengths in metres, angles in radians. All functions take leading batch axes.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

__all__ = [
    "ArmGeometry",
    "DEFAULT_FLEXION_LIMITS_DEG",
    "elbow_position",
    "wrist_position",
    "forward_kinematics",
    "flexion_from_wrist",
    "forearm_direction",
    "arc_distance",
    "shoulder_of",
    "elbow_of",
    "wrist_of",
    "band_of",
    "heading_of",
]

DEFAULT_FLEXION_LIMITS_DEG = (0.0, 149.75)


class ArmGeometry(eqx.Module):
    """Segment lengths (m) and elbow flexion limits (rad) of one subject's arm."""

    upper_arm_length: Float[ArrayLike, ""] = 0.30
    forearm_length: Float[ArrayLike, ""] = 0.27
    flexion_min: Float[ArrayLike, ""] = math.radians(DEFAULT_FLEXION_LIMITS_DEG[0])
    flexion_max: Float[ArrayLike, ""] = math.radians(DEFAULT_FLEXION_LIMITS_DEG[1])

    @classmethod
    def from_degrees(
        cls,
        upper_arm_length: float,
        forearm_length: float,
        flexion_limits_deg: tuple[float, float] = DEFAULT_FLEXION_LIMITS_DEG,
    ) -> ArmGeometry:
        lo, hi = flexion_limits_deg
        return cls(upper_arm_length, forearm_length, math.radians(lo), math.radians(hi))


def _upper_arm_vector(geom: ArmGeometry, like: Array) -> Array:
    ul = jnp.asarray(geom.upper_arm_length, dtype=like.dtype)
    z = jnp.zeros_like(ul)
    return jnp.stack([ul, z, z])


def elbow_position(R_SM: Float[ArrayLike, "... 3 3"], geom: ArmGeometry) -> Float[Array, "... 3"]:
    """Elbow in S (m): ``R_SM [UL, 0, 0]``."""
    R_SM = jnp.asarray(R_SM)
    return R_SM @ _upper_arm_vector(geom, R_SM)


def forearm_direction(flexion, deviation=None):
    """Unit forearm direction in M for flexion α and out-of-plane deviation β (rad; None: 0)."""
    flexion = jnp.asarray(flexion)
    if deviation is None:
        return jnp.stack([jnp.cos(flexion), jnp.zeros_like(flexion), jnp.sin(flexion)], -1)
    deviation = jnp.asarray(deviation, flexion.dtype)
    c = jnp.cos(deviation)
    return jnp.stack(
        [c * jnp.cos(flexion), jnp.sin(deviation) * jnp.ones_like(flexion), c * jnp.sin(flexion)], -1
    )


def wrist_position(
    R_SM: Float[ArrayLike, "... 3 3"],
    flexion: Float[ArrayLike, ...],
    geom: ArmGeometry,
    deviation: Float[ArrayLike, ...] | None = None,
) -> Float[Array, "... 3"]:
    """Wrist in S (m) for upper-arm orientation ``R_SM``, elbow flexion (rad) and, optionally, the
    forearm's deviation out of the flexion plane (rad)."""
    R_SM = jnp.asarray(R_SM)
    flexion = jnp.asarray(flexion, dtype=R_SM.dtype)
    fl = jnp.asarray(geom.forearm_length, dtype=R_SM.dtype)
    forearm_M = fl * forearm_direction(flexion, deviation)
    return (R_SM @ (_upper_arm_vector(geom, R_SM) + forearm_M)[..., None])[..., 0]


def forward_kinematics(
    R_SM: Float[ArrayLike, "... 3 3"], flexion: Float[ArrayLike, ...], geom: ArmGeometry
) -> tuple[Float[Array, "... 3"], Float[Array, "... 3"]]:
    """``(elbow, wrist)`` in S (m)."""
    return elbow_position(R_SM, geom), wrist_position(R_SM, flexion, geom)


def flexion_from_wrist(
    R_SM: Float[ArrayLike, "... 3 3"], wrist: Float[ArrayLike, "... 3"], geom: ArmGeometry
) -> tuple[Float[Array, ...], Float[Array, ...]]:
    """Flexion (rad, in (-π, π]) of a wrist point, and its signed distance (m) off the flexion plane.

    The forearm vector is taken to M, ``v = R_SMᵀ (X_W - X_E)``; α = atan2(v_z, v_x), and v_y is how
    far the point lies outside the x-z plane of M.
    """
    R_SM = jnp.asarray(R_SM)
    v = (jnp.swapaxes(R_SM, -1, -2) @ (jnp.asarray(wrist) - elbow_position(R_SM, geom))[..., None])[..., 0]
    return jnp.arctan2(v[..., 2], v[..., 0]), v[..., 1]


def arc_distance(
    R_SM: Float[ArrayLike, "... 3 3"], wrist: Float[ArrayLike, "... 3"], geom: ArmGeometry
) -> Float[Array, ...]:
    """Distance (m) from a point to the wrist's reachable arc: the circle of radius FL about the
    elbow in the x-z plane of M, restricted to the flexion limits (the paper's section 4.4, 3b)."""
    R_SM = jnp.asarray(R_SM)
    wrist = jnp.asarray(wrist)
    v = (jnp.swapaxes(R_SM, -1, -2) @ (wrist - elbow_position(R_SM, geom))[..., None])[..., 0]
    alpha = jnp.arctan2(v[..., 2], v[..., 0])
    lo = jnp.asarray(geom.flexion_min, dtype=v.dtype)
    hi = jnp.asarray(geom.flexion_max, dtype=v.dtype)

    def _wrapped_gap(a, b):  # |a - b| on the circle, in [0, π]
        d = a - b
        return jnp.abs(jnp.arctan2(jnp.sin(d), jnp.cos(d)))

    inside = (alpha >= lo) & (alpha <= hi)
    nearest_end = jnp.where(_wrapped_gap(alpha, lo) <= _wrapped_gap(alpha, hi), lo, hi)
    a = jnp.where(inside, alpha, nearest_end)
    fl = jnp.asarray(geom.forearm_length, dtype=v.dtype)
    on_arc = fl * jnp.stack([jnp.cos(a), jnp.zeros_like(a), jnp.sin(a)], -1)
    return jnp.linalg.norm(v - on_arc, axis=-1)


# --- Kinematics of a named-block state (models.state) -------------------------------------------


def shoulder_of(x: dict) -> Float[Array, 3]:
    """The shoulder joint in S (m): the ``shoulder_position`` block if the state has one, else the
    origin (the paper's fixed shoulder)."""
    if "shoulder_position" in x:
        return x["shoulder_position"]
    return jnp.zeros(3, x["orientation"].dtype)


def elbow_of(x: dict, geom: ArmGeometry) -> Float[Array, 3]:
    """Elbow in S (m) of a state: shoulder + ``R_SM [UL, 0, 0]``."""
    return shoulder_of(x) + elbow_position(x["orientation"], geom)


def wrist_of(x: dict, geom: ArmGeometry) -> Float[Array, 3]:
    """Wrist in S (m) of a state."""
    return shoulder_of(x) + wrist_position(x["orientation"], x["flexion"], geom, x.get("forearm_deviation"))


def heading_of(x: dict) -> Float[Array, ""]:
    """The IMU heading bias (rad) if the state has that block, else 0."""
    if "heading_bias" in x:
        return x["heading_bias"]
    return jnp.zeros((), x["orientation"].dtype)


def band_of(x: dict, geom: ArmGeometry, band_offset=0.0) -> Float[Array, 3]:
    """What the camera follows (m, S): the band's centre, ``band_offset`` (m) up the forearm from
    the wrist joint (a set-up parameter; 0: the band sits on the joint)."""
    elbow, wrist = elbow_of(x, geom), wrist_of(x, geom)
    fl = jnp.asarray(geom.forearm_length, wrist.dtype)
    return wrist - (jnp.asarray(band_offset, wrist.dtype) / fl) * (wrist - elbow)
