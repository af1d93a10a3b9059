"""The paper's geometric fusion (section 4.4), frame by frame.

For each camera frame:

1. Elbow from the IMU: ``X_E = R_SM [UL, 0, 0]`` with ``R_SM`` interpolated (slerp) to the frame time.
2. The tracked pixel back-projects to a ray in S; the wrist lies on the sphere ``|X - X_E| = FL``
   (with a calibrated band offset b the band's centre lies on radius FL - b, and the wrist joint
   FL / (FL - b) as far out from the elbow).
3. The ray-sphere intersection decides (``models.geometry.ray_sphere``):
   - **miss** (distance L from the elbow to the ray > FL): if ``L <= FL + ε`` (eq. 7) take the ray
     point closest to the elbow ("near miss"), otherwise keep the previous frame's wrist ("hold");
   - **tangent** (one intersection): take it;
   - **two intersections**: keep the candidates on the elbow-flexion arc (within
     ``arc_tolerance`` of the circle of radius FL in the x-z plane of M, flexion within the limits,
     in front of the camera); if both qualify take the one nearer the previous wrist (motion
     smoothness), without a previous wrist the one nearer the arc; if neither qualifies, the one
     nearer the arc.
   Frames where the band is lost have no wrist estimate (the elbow is still estimated).

The per-frame geometry is vectorised; only the choice that depends on the previous frame runs in
``lax.scan``.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from estimator.core.kalman import bucket_length, is_traced
from estimator.core.stored import stored_jit
from models import so3
from models.arm import arc_distance, elbow_position, flexion_from_wrist
from models.camera import back_project
from models.geometry import TANGENT, TWO_POINTS, choose_candidate, ray_sphere

if TYPE_CHECKING:
    from estimator.fusion.inputs import FusionInputs

__all__ = [
    "GeometricFrames",
    "geometric_fusion",
    "pad_inputs",
    "cut_rows",
    "CASES",
    "EPSILON",
    "ARC_TOLERANCE",
]

# the paper's tolerances (m): eq. 7's for rays that miss the sphere, and how far a candidate may
# lie from the flexion arc (the geometric mode's defaults; the filters' start uses them too)
EPSILON = 0.03
ARC_TOLERANCE = 0.05

# Per-frame decision codes, reported in the diagnostics.
LOST, HOLD, NEAR_MISS, ONE_POINT, TWO_CHOSEN = 0, 1, 2, 3, 4
CASES = ("lost", "hold", "near_miss", "tangent", "two_points")


class GeometricFrames(eqx.Module):
    """The paper's method per camera frame: elbow and wrist (m, S; the wrist NaN where no estimate
    exists), the interpolated IMU orientation ``R`` and the decision code (:data:`CASES`)."""

    elbow: Float[Array, "m 3"]
    wrist: Float[Array, "m 3"]
    R: Float[Array, "m 3 3"]
    case: Int[Array, " m"]
    flexion: Float[Array, " m"] | None = None  # rad, of the wrist estimate (NaN without one)


def geometric_fusion(inputs: FusionInputs, epsilon, arc_tolerance) -> GeometricFrames:
    """Run the paper's method over a session. ``epsilon`` and ``arc_tolerance`` in metres.

    Returns :class:`GeometricFrames` at the camera frame times. The IMU samples and camera frames
    are padded to :func:`estimator.core.kalman.bucket_length` (the last orientation held at later
    times, where the interpolation holds it anyway; lost frames after the last, which the causal
    frame-by-frame choice never looks back on), so that one compiled program serves sessions of
    different lengths; the padding is cut off again."""
    n, m = int(inputs.imu_t.shape[0]), int(inputs.cam_t.shape[0])
    if n == 0 or m == 0 or is_traced(inputs):  # under jit: traced as it is
        return _geometric_fusion(inputs, epsilon, arc_tolerance)
    padded = pad_inputs(inputs, bucket_length(n), bucket_length(m))
    return cut_rows(_geometric_fusion(padded, epsilon, arc_tolerance), m)


def pad_inputs(inputs: FusionInputs, n_imu: int, n_frames: int) -> FusionInputs:
    """``inputs`` with ``n_imu`` IMU samples and ``n_frames`` camera frames: added samples repeat
    the last orientation one median period apart after the last, added frames are lost and repeat
    the last frame's time. (Padded on the host: nothing here compiles per length.)"""
    t, R = np.asarray(inputs.imu_t), np.asarray(inputs.imu_R)
    ct, uv, ok = np.asarray(inputs.cam_t), np.asarray(inputs.cam_uv), np.asarray(inputs.cam_valid)
    n, m = len(t), len(ct)
    if n_imu < n or n_frames < m or n == 0 or m == 0:
        raise ValueError(f"cannot pad {n} IMU samples and {m} frames to {n_imu} and {n_frames}")
    step = float(np.median(np.diff(t))) if n > 1 else 1.0
    t = np.concatenate([t, t[-1] + step * np.arange(1, n_imu - n + 1, dtype=t.dtype)])
    R = np.concatenate([R, np.repeat(R[-1:], n_imu - n, axis=0)])
    extra = n_frames - m
    put = jax.device_put
    return dataclasses.replace(
        inputs,
        imu_t=put(t),
        imu_R=put(R),
        cam_t=put(np.concatenate([ct, np.repeat(ct[-1:], extra)])),
        cam_uv=put(np.concatenate([uv, np.repeat(uv[-1:], extra, axis=0)])),
        cam_valid=put(np.concatenate([ok, np.zeros(extra, bool)])),
    )


def cut_rows(tree, m: int):
    """Every array of ``tree`` cut to its first ``m`` rows (on the host: no per-length program)."""
    return jax.tree_util.tree_map(lambda a: jax.device_put(np.asarray(a)[:m]), tree)


@stored_jit(semantics="jit")
def _geometric_fusion(inputs: FusionInputs, epsilon, arc_tolerance):
    geom = inputs.geometry
    R = so3.interpolate(inputs.cam_t, inputs.imu_t, inputs.imu_R)
    elbow = elbow_position(R, geom)
    cx, cy = inputs.camera.K[0, 2], inputs.camera.K[1, 2]
    uv = jnp.where(inputs.cam_valid[:, None], inputs.cam_uv, jnp.stack([cx, cy]))
    origin, direction = back_project(inputs.camera, uv)
    fl = jnp.asarray(geom.forearm_length, elbow.dtype) - jnp.asarray(inputs.band_offset, elbow.dtype)
    rs = ray_sphere(origin, direction, elbow, fl)
    # the band's centre lies band_offset up the forearm: the wrist joint is further out on the line
    scale = jnp.asarray(geom.forearm_length, elbow.dtype) / fl
    rs = rs._replace(**{k: elbow + scale * (getattr(rs, k) - elbow) for k in ("closest", "near", "far")})
    arc_near = arc_distance(R, rs.near, geom)
    arc_far = arc_distance(R, rs.far, geom)
    ok_near = (arc_near <= arc_tolerance) & (rs.lam_near > 0)
    ok_far = (arc_far <= arc_tolerance) & (rs.lam_far > 0)

    def step(carry, x):
        prev, has_prev = carry
        valid, count, dist, closest, near, far, okn, okf, an, af = x
        chosen = choose_candidate(prev, has_prev, near, far, okn, okf, an, af)
        near_miss = dist <= fl + epsilon
        case = jnp.where(
            ~valid,
            LOST,
            jnp.where(
                count == TWO_POINTS,
                TWO_CHOSEN,
                jnp.where(count == TANGENT, ONE_POINT, jnp.where(near_miss, NEAR_MISS, HOLD)),
            ),
        )
        wrist = jnp.where(case == TWO_CHOSEN, chosen, closest)
        wrist = jnp.where(case == HOLD, prev, wrist)
        has_est = (case != LOST) & ((case != HOLD) | has_prev)
        wrist = jnp.where(has_est, wrist, jnp.nan)
        new_prev = jnp.where(has_est, wrist, prev)
        return (new_prev, has_prev | has_est), (wrist, case)

    init = (jnp.zeros(3, elbow.dtype), jnp.asarray(False))
    xs = (
        inputs.cam_valid,
        rs.count,
        rs.distance,
        rs.closest,
        rs.near,
        rs.far,
        ok_near,
        ok_far,
        arc_near,
        arc_far,
    )
    _, (wrist, case) = jax.lax.scan(step, init, xs)
    flexion, _ = flexion_from_wrist(R, wrist, geom)
    return GeometricFrames(elbow, wrist, R, case, flexion)
