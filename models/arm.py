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

The shoulder joint of a real arm is not fixed: the shoulder girdle lifts and comes forward as the
humerus rises or crosses the body (the scapulohumeral rhythm; on the shared motion capture the
joint moves 1.5-3 cm RMS within a 3-5 s task). An :class:`ArmGeometry` may carry that motion
(:class:`ShoulderRhythm`) as a linear function of the humerus direction ``u = R_SM [1, 0, 0]`` (S):
the joint sits at ``A (c(u) - c(u0))`` (m), ``u0`` the direction where S's origin was taken (a
session's first IMU sample) and ``c`` each component held to the range the matrix was fitted on,
so that the elbow is ``A (c(u) - c(u0)) + R_SM [UL, 0, 0]``. ``A`` is given in S's axes (x forward,
y towards the other shoulder, z up: the trunk's). Without it (``shoulder_rhythm`` None) the joint
is at S's origin, the paper's model.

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
    "shoulder_displacement",
    "ShoulderRhythm",
    "REAL_ARM_RHYTHM",
    "forward_kinematics",
    "flexion_from_wrist",
    "forearm_direction",
    "arc_distance",
    "shoulder_of",
    "elbow_of",
    "wrist_of",
    "band_of",
    "hand_cover_shift",
    "forearm_view",
    "HAND_COVER_SHAPE",
    "TRACKED_HAND_COVER_M",
    "heading_of",
]

DEFAULT_FLEXION_LIMITS_DEG = (0.0, 149.75)

# The shoulder joint's motion on real arms (:class:`ShoulderRhythm`'s matrix, m; rows S's x
# forward, y towards the other shoulder, z up; columns the humerus direction's x, y, z) and the
# range of each direction component it was fitted on: least squares over the motion capture of
# the tuning subjects ADL001-003 (28 trials, the virtual IMU's orientation), by ``python
# examples/tune_real_arms.py ../shared/data/ue-adl --write-rhythm
# examples/params/shoulder_rhythm.json`` (a test holds the two together). From hanging to pointing
# forward the joint rises 3.1 cm and comes 2.1 cm forward; lifted sideways (y -0.87, as far as the
# trials went) it rises 2.9 cm and goes back 5.5 cm, as the clavicle retracts.
REAL_ARM_RHYTHM = {
    "matrix": ((0.0361, 0.0462, -0.0145), (0.0041, 0.0025, 0.0105), (-0.0077, 0.0099, 0.0381)),
    "lower": (-0.07, -0.87, -1.0),
    "upper": (0.98, 0.46, 0.69),
}


# Where a tracker's pixel lies when the hand covers part of the band (:func:`hand_cover_shift`):
# the shape of the visible band's centroid shift with ``sin a`` (``a`` the angle between the
# forearm, elbow to wrist, and the line from the wrist to the camera), as piecewise-linear nodes
# ``(sin a, share of the largest shift)``, and the largest shift (m, in the image plane at the
# band): least squares on CAMSHIFT's pixels over the tuning subjects' trials rendered as video
# (28 trials, 4717 frames), by ``python examples/fit_hand_cover.py ../shared/data/ue-adl --write
# examples/params/hand_cover.json`` (a test holds the two together). The shift rises from 0
# end-on (the hand's image over the band's centre) to its peak at sin a 0.17, holds to 0.4 and is
# gone by 0.85 (the hand's image clear of the band's); the tracked pixels lie 2.17 px from the
# band's centre on those frames, 0.57 px from the model's point.
HAND_COVER_SHAPE = ((0.0, 0.1, 0.17, 0.4, 0.6, 0.85, 1.0), (0.0, 0.297, 1.0, 0.904, 0.536, 0.057, 0.0))
TRACKED_HAND_COVER_M = 0.01157


class ShoulderRhythm(eqx.Module):
    """The shoulder joint's motion with the humerus direction ``u`` (S): at
    ``trunk matrix (c(trunkᵀ u) - c(trunkᵀ origin))`` (m), ``c`` each component of a direction (in
    the trunk's axes: x forward, y towards the other shoulder, z up) clipped to ``[lower, upper]``,
    the directions the matrix was fitted on: it is not extrapolated beyond them. ``matrix`` 3x3 (m
    per unit of direction, in the trunk's axes), ``origin``, ``lower``, ``upper`` (3,); ``trunk``
    (3x3) the trunk's axes in S (None: S's own)."""

    matrix: Float[ArrayLike, "3 3"]
    origin: Float[ArrayLike, " 3"]
    lower: Float[ArrayLike, " 3"]
    upper: Float[ArrayLike, " 3"]
    trunk: Float[ArrayLike, "3 3"] | None = None

    def displacement(self, u: Float[ArrayLike, "... 3"], xp=jnp) -> Float[Array, "... 3"]:
        """The joint (m, S) for humerus directions ``u``; ``xp=numpy`` computes it on the host
        (no program compiled per shape: the filters' start searches many directions once)."""
        u = xp.asarray(u)
        A, u0, lo, hi = (xp.asarray(a, u.dtype) for a in (self.matrix, self.origin, self.lower, self.upper))
        if self.trunk is None:
            return (xp.clip(u, lo, hi) - xp.clip(u0, lo, hi)) @ A.T
        F = xp.asarray(self.trunk, u.dtype)
        return (xp.clip(u @ F, lo, hi) - xp.clip(u0 @ F, lo, hi)) @ A.T @ F.T


class ArmGeometry(eqx.Module):
    """Segment lengths (m) and elbow flexion limits (rad) of one subject's arm; optionally the
    shoulder joint's motion with the humerus (:class:`ShoulderRhythm`; see the module's text)."""

    upper_arm_length: Float[ArrayLike, ""] = 0.30
    forearm_length: Float[ArrayLike, ""] = 0.27
    flexion_min: Float[ArrayLike, ""] = math.radians(DEFAULT_FLEXION_LIMITS_DEG[0])
    flexion_max: Float[ArrayLike, ""] = math.radians(DEFAULT_FLEXION_LIMITS_DEG[1])
    shoulder_rhythm: ShoulderRhythm | None = None

    def with_rhythm(self, rhythm: ShoulderRhythm | None) -> ArmGeometry:
        """This arm with the shoulder moving by ``rhythm`` (None: the fixed joint)."""
        return ArmGeometry(
            self.upper_arm_length, self.forearm_length, self.flexion_min, self.flexion_max, rhythm
        )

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


def shoulder_displacement(R_SM: Float[ArrayLike, "... 3 3"], geom: ArmGeometry) -> Float[Array, "... 3"]:
    """Where the shoulder joint is (m, S) for upper-arm orientation ``R_SM``: the geometry's
    :class:`ShoulderRhythm` of the humerus direction, the origin without one."""
    R_SM = jnp.asarray(R_SM)
    if geom.shoulder_rhythm is None:
        return jnp.zeros(R_SM.shape[:-1], R_SM.dtype)
    return geom.shoulder_rhythm.displacement(R_SM[..., :, 0])


def elbow_position(R_SM: Float[ArrayLike, "... 3 3"], geom: ArmGeometry) -> Float[Array, "... 3"]:
    """Elbow in S (m): ``R_SM [UL, 0, 0]``, plus the shoulder's displacement where the geometry
    has a ``shoulder_rhythm``."""
    R_SM = jnp.asarray(R_SM)
    elbow = R_SM @ _upper_arm_vector(geom, R_SM)
    if geom.shoulder_rhythm is None:
        return elbow
    return elbow + shoulder_displacement(R_SM, geom)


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
    wrist = (R_SM @ (_upper_arm_vector(geom, R_SM) + forearm_M)[..., None])[..., 0]
    if geom.shoulder_rhythm is None:
        return wrist
    return wrist + shoulder_displacement(R_SM, geom)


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


def band_of(x: dict, geom: ArmGeometry, band_offset=0.0, viewpoint=None, hand_cover=0.0) -> Float[Array, 3]:
    """What the camera follows (m, S): the band's centre, ``band_offset`` (m) up the forearm from
    the wrist joint (a set-up parameter; 0: the band sits on the joint); seen from ``viewpoint``
    (the camera's centre, S, m) with ``hand_cover`` (m, :func:`hand_cover_shift`), the centre of
    the part of it the hand leaves visible."""
    elbow, wrist = elbow_of(x, geom), wrist_of(x, geom)
    fl = jnp.asarray(geom.forearm_length, wrist.dtype)
    band = wrist - (jnp.asarray(band_offset, wrist.dtype) / fl) * (wrist - elbow)
    if viewpoint is None:
        return band
    return band + hand_cover_shift(elbow, wrist, viewpoint, hand_cover)


def forearm_view(elbow, wrist, viewpoint, xp=jnp):
    """How the forearm (elbow to wrist, m, S) is seen from ``viewpoint`` (m, S): ``cos a`` and
    ``sin a`` (``(..., 1)``; ``a`` the angle between the forearm and the line from the wrist to the
    viewpoint) and the forearm's unit direction's part across that line (``(..., 3)``, length
    ``sin a``). ``xp=numpy`` on the host."""
    elbow, wrist = xp.asarray(elbow), xp.asarray(wrist)
    f = wrist - elbow
    f = f / xp.linalg.norm(f, axis=-1, keepdims=True)
    r = xp.asarray(viewpoint, wrist.dtype) - wrist
    r = r / xp.linalg.norm(r, axis=-1, keepdims=True)
    c = xp.sum(f * r, axis=-1, keepdims=True)
    return c, xp.sqrt(xp.maximum(1.0 - c * c, 1e-12)), f - c * r


def hand_cover_shift(elbow, wrist, viewpoint, cover, shape=HAND_COVER_SHAPE) -> Float[Array, "... 3"]:
    """How far (m, S) the centre of the band's visible part lies from its centre, seen from
    ``viewpoint`` (m, S), where the hand, nearer the camera than the band, covers part of it.

    A forearm pointing towards the camera puts the hand's image over the band's distal side: the
    centroid a tracker reports moves towards the elbow's image. The shift lies in the image plane at
    the band (perpendicular to the line of sight), along the forearm's component there, towards the
    elbow; its size is ``cover`` (m) times ``shape`` (nodes ``(sin a, share)``, piecewise linear;
    :data:`HAND_COVER_SHAPE`) at ``sin a`` (``a`` the angle
    between the forearm and the line from the wrist to the camera), and 0 where the forearm points
    away from the camera (the hand behind the band). Continuous in the arm, 0 end-on and side-on.
    Leading batch axes allowed."""
    dtype = jnp.asarray(wrist).dtype
    c, s, across = forearm_view(elbow, wrist, viewpoint)
    # piecewise linear in sin a, as a sum of clipped ramps (elementwise: batches without gathers)
    xs, ys = (tuple(float(v) for v in a) for a in shape)
    share = ys[0] + sum(
        (ys[k + 1] - ys[k]) / (xs[k + 1] - xs[k]) * (jnp.clip(s, xs[k], xs[k + 1]) - xs[k])
        for k in range(len(xs) - 1)
    )
    per_sin = share / jnp.maximum(s, 1e-3)  # share / sin a: finite end-on
    return -jnp.where(c > 0, jnp.asarray(cover, dtype) * per_sin, 0.0) * across
