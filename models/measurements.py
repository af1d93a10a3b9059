"""Measurement models. Each returns the unwhitened residual ``z ⊟ h(x)`` and its noise covariance.

Interface: ``dim`` (residual size); ``predict(space, x)`` is ``h(x)``; ``difference(z, z_hat)`` is
``⊟`` on the measurement's own manifold; ``residual(space, x, z) = difference(z, predict(space, x))``;
``prepare(space, x, P, z) -> (z_eff, R, ok)`` turns the raw measurement into what the residual
compares against, at the predicted state (identity for most models; the ray-sphere model builds its
3-D wrist pseudo-measurement here); ``gate`` is the chi-square threshold on the innovation above
which an update is rejected (``inf``: never). Camera models also give ``reset_after`` and
``reinitialize`` for re-acquisition (see ``estimator.kalman.step``). The same models serve the EKF,
the UKF, the smoothers and the batch solver.
"""

from __future__ import annotations

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from . import so3
from .arm import arc_distance, flexion_from_wrist
from .camera import PinholeCamera, back_project, project
from .geometry import TWO_POINTS, choose_candidate, ray_sphere
from .state import FLEXION, FLEXION_RATE, ArmState, ArmStateSpace

__all__ = [
    "MeasurementModel",
    "reacquire_flexion",
    "ImuOrientation",
    "WristPixel",
    "RaySphereWrist",
    "LinearGaussian",
    "RangeBearing",
]


def _rz(angle):
    return so3.exp(jnp.stack([jnp.zeros_like(angle), jnp.zeros_like(angle), angle]))


class MeasurementModel(eqx.Module):
    """Base of the measurement models: the residual from ``predict`` and ``difference``."""

    rotation_valued: ClassVar[bool] = False  # measurements are rotation matrices

    def residual(self, space, x, z):
        return self.difference(z, self.predict(space, x))

    def difference(self, z, z_hat):
        return z - z_hat


class ImuOrientation(MeasurementModel):
    """The IMU's orientation (3x3, already mapped to S): ``h(x) = Rz(b) R``, residual
    ``Log(h(x)ᵀ z)`` (rad, 3-D), isotropic noise ``sigma`` (rad)."""

    rotation_valued: ClassVar[bool] = True
    sigma: float = math.radians(1.0)
    gate: float = math.inf
    dim: int = eqx.field(static=True, default=3)

    def prepare(self, space, x, P, z):
        return z, jnp.eye(3, dtype=P.dtype) * self.sigma**2, jnp.asarray(True)

    def predict(self, space: ArmStateSpace, x: ArmState):
        return _rz(space.heading(x)) @ x.R

    def difference(self, z, z_hat):
        return so3.boxminus(z, z_hat)


def reacquire_flexion(
    space: ArmStateSpace,
    camera: PinholeCamera,
    x: ArmState,
    P,
    uv,
    arc_tolerance: float = 0.05,
    flexion_sigma: float = math.radians(10.0),
    rate_sigma: float = 1.0,
):
    """Re-seed the flexion from one pixel by the paper's geometry: the ray-sphere candidate on the
    flexion arc nearest the predicted wrist (the closest ray point if the ray misses). The flexion
    rate is set to zero; both get fresh, uncorrelated variances (rad², (rad/s)²)."""
    geom = space.geometry
    origin, d = back_project(camera, uv)
    rs = ray_sphere(origin, d, space.elbow(x), jnp.asarray(geom.forearm_length, P.dtype))
    arc_n, arc_f = arc_distance(x.R, rs.near, geom), arc_distance(x.R, rs.far, geom)
    ok_n = (arc_n <= arc_tolerance) & (rs.lam_near > 0)
    ok_f = (arc_f <= arc_tolerance) & (rs.lam_far > 0)
    w = choose_candidate(space.wrist(x), True, rs.near, rs.far, ok_n, ok_f, arc_n, arc_f)
    w = jnp.where(rs.count == TWO_POINTS, w, rs.closest)
    a, _ = flexion_from_wrist(x.R, w, geom)
    a = jnp.clip(a, geom.flexion_min, geom.flexion_max)
    v = x.v.at[FLEXION].set(a).at[FLEXION_RATE].set(0.0)
    i, j = 3 + FLEXION, 3 + FLEXION_RATE  # tangent indices
    keep = jnp.ones(P.shape[0], bool).at[i].set(False).at[j].set(False)
    P = P * (keep[:, None] & keep[None, :])
    P = P.at[i, i].set(flexion_sigma**2).at[j, j].set(rate_sigma**2)
    return ArmState(x.R, v), P


class WristPixel(MeasurementModel):
    """Tight coupling: the wrist projected through the calibrated, distorted camera (2-D, px)."""

    camera: PinholeCamera
    sigma_px: float = 1.5
    gate: float = math.inf
    reset_after: int = eqx.field(static=True, default=3)
    dim: int = eqx.field(static=True, default=2)

    def prepare(self, space, x, P, z):
        return z, jnp.eye(2, dtype=P.dtype) * self.sigma_px**2, jnp.asarray(True)

    def reinitialize(self, space, x, P, z):
        return reacquire_flexion(space, self.camera, x, P, z)

    def predict(self, space: ArmStateSpace, x: ArmState):
        return project(self.camera, space.wrist(x))


class RaySphereWrist(MeasurementModel):
    """Loose coupling: the paper's geometry as a 3-D wrist pseudo-measurement (m).

    At the predicted state, the pixel's ray is intersected with the sphere of radius FL about the
    predicted elbow; of the two candidates the one nearer the predicted wrist in Mahalanobis distance
    is taken (a near miss within ``epsilon`` gives the closest ray point; a wider miss no update).
    Its covariance is the pixel noise pushed through the candidate's Jacobian with respect to the
    pixel: near-tangent rays get the large depth uncertainty they really have (the half-chord in that
    Jacobian is floored at ``min_half_chord`` so that it stays finite at exact tangency). The
    candidate's dependence on the predicted elbow is not modelled (loose coupling).
    """

    camera: PinholeCamera
    sigma_px: float = 1.5
    epsilon: float = 0.03
    min_half_chord: float = 0.01
    gate: float = math.inf
    reset_after: int = eqx.field(static=True, default=3)
    dim: int = eqx.field(static=True, default=3)

    def reinitialize(self, space, x, P, z):
        return reacquire_flexion(space, self.camera, x, P, z)

    def _candidates(self, uv, elbow, fl):
        origin, d = back_project(self.camera, uv)
        rs = ray_sphere(origin, d, elbow, fl)
        h = jnp.sqrt(jnp.maximum(fl * fl - rs.distance**2, self.min_half_chord**2))
        lam_c = jnp.dot(elbow - origin, d)
        near = origin + (lam_c - h) * d
        far = origin + (lam_c + h) * d
        return jnp.stack([near, far, rs.closest]), rs

    def prepare(self, space: ArmStateSpace, x, P, z):
        fl = jnp.asarray(space.geometry.forearm_length, P.dtype)
        elbow = space.elbow(x)
        (_, rs) = self._candidates(z, elbow, fl)
        J = jax.jacfwd(lambda uv: self._candidates(uv, elbow, fl)[0])(z)  # (3 candidates, 3, 2)
        cov = self.sigma_px**2 * jnp.einsum("kij,klj->kil", J, J) + 1e-6 * jnp.eye(3, dtype=P.dtype)
        points = jnp.stack([rs.near, rs.far, rs.closest])
        Hw = jax.jacfwd(lambda d: space.wrist(space.boxplus(x, d)))(jnp.zeros(space.dim, P.dtype))
        pred_cov = Hw @ P @ Hw.T
        diff = points - space.wrist(x)
        maha = jnp.einsum("ki,kij,kj->k", diff, jnp.linalg.inv(pred_cov + cov), diff)
        two = rs.count == TWO_POINTS
        k = jnp.where(two, jnp.where(maha[0] <= maha[1], 0, 1), 2)
        ok = two | (rs.distance <= fl + self.epsilon)
        return points[k], cov[k], ok

    def predict(self, space: ArmStateSpace, x: ArmState):
        return space.wrist(x)


class LinearGaussian(MeasurementModel):
    """``z = H x + noise`` on a Euclidean state: for reduction tests against the Kalman filter."""

    H: jax.Array
    R: jax.Array
    gate: float = math.inf

    @property
    def dim(self) -> int:
        return self.H.shape[0]

    def prepare(self, space, x, P, z):
        return z, jnp.asarray(self.R, P.dtype), jnp.asarray(True)

    def predict(self, space, x):
        return self.H @ x


class RangeBearing(MeasurementModel):
    """Range (m) and bearing (rad) of a 2-D position ``x[:2]`` seen from ``origin``: a small nonlinear
    Euclidean model for cross-checks against filterpy."""

    origin: jax.Array
    sigma_range: float = 0.1
    sigma_bearing: float = 0.02
    gate: float = math.inf
    dim: int = eqx.field(static=True, default=2)

    def predict(self, space, x):
        d = x[:2] - self.origin
        return jnp.stack([jnp.linalg.norm(d), jnp.arctan2(d[1], d[0])])

    def prepare(self, space, x, P, z):
        return (
            z,
            jnp.diag(jnp.array([self.sigma_range**2, self.sigma_bearing**2], P.dtype)),
            jnp.asarray(True),
        )

    def difference(self, z, z_hat):
        r = z - z_hat
        return r.at[1].set(jnp.arctan2(jnp.sin(r[1]), jnp.cos(r[1])))  # bearings wrap
