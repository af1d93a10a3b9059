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

from dataclasses import dataclass
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from models import so3
from models.arm import arc_distance, elbow_position, flexion_from_wrist
from models.camera import back_project
from models.geometry import TANGENT, TWO_POINTS, choose_candidate, ray_sphere

from .inputs import FusionInputs
from .modes import FusionMode, field_parameters, register_mode
from .results import FusionResult

__all__ = ["GeometricMode", "GeometricFrames", "geometric_fusion", "CASES"]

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


@jax.jit
def geometric_fusion(inputs: FusionInputs, epsilon, arc_tolerance):
    """Run the paper's method over a session. ``epsilon`` and ``arc_tolerance`` in metres.

    Returns :class:`GeometricFrames` at the camera frame times.
    """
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
    return GeometricFrames(elbow, wrist, R, case)


@register_mode
@dataclass(frozen=True)
class GeometricMode(FusionMode):
    """The paper's per-frame ray-sphere fusion. ``epsilon`` (m): eq. 7's tolerance for rays that miss
    the sphere; ``arc_tolerance`` (m): how far a candidate may lie from the flexion arc."""

    name: ClassVar[str] = "geometric"
    probabilistic: ClassVar[bool] = False
    epsilon: float = 0.03
    arc_tolerance: float = 0.05

    def run(self, inputs: FusionInputs) -> FusionResult:
        g = geometric_fusion(inputs, self.epsilon, self.arc_tolerance)
        elbow, wrist, R = g.elbow, g.wrist, g.R
        flexion, _ = flexion_from_wrist(R, wrist, inputs.geometry)
        codes = np.asarray(g.case)
        diagnostics = {f"frames_{name}": int((codes == k).sum()) for k, name in enumerate(CASES)}
        return FusionResult(inputs.cam_t, elbow, wrist, R, flexion, diagnostics=diagnostics)


GeometricMode.PARAMETERS = field_parameters(GeometricMode)
