"""Measurement models: the unwhitened residual ``z ⊟ h(x)``, and a noise object that weighs it.

Contract (:class:`AbstractMeasurement`): ``dim`` (residual size); ``predict(space, x)`` is ``h(x)``;
``difference(z, z_hat)`` is ``⊟`` on the measurement's own manifold; ``residual(space, x, z) =
difference(z, predict(space, x))``; ``noise`` is the model's noise object (``models.noise``), and
``prepare(space, x, P, z) -> Prepared(z, noise, ok)`` gives what the residual compares against and
the noise of that, at a linearisation point ``(x, P)`` (the model's own noise and ``z`` itself for
most models; the ray-sphere model builds its 3-D wrist pseudo-measurement and propagated covariance
there). ``gate`` is the chi-square threshold on the innovation above which a filter rejects an
update (``inf``: never). A model may carry an ``adaptation`` (:class:`models.noise.NoiseAdaptation`;
the camera models do): the filters then learn a scale of its noise from the innovations. Consumers
(filters, smoothers, the batch solver, the filterpy bridge, tune) weigh residuals only through the
prepared noise object.

Models that can re-seed a filter from one measurement after a run of rejections (the camera models)
derive from :class:`AbstractReacquiring` (``reset_after``, ``reinitialize``; see
``estimator.kalman.step``). The same models serve the EKF, the UKF, the smoothers and the batch solver.

A model may move some state blocks by only a fraction of its gain (``gain_fractions``, ``(block,
fraction)`` pairs; the camera models carry them): fraction 0 leaves the block to the other
measurements, the update using its uncertainty but never moving it (a partial-update Schmidt-Kalman
update, ``estimator.core.kalman.held_gain``).
"""

import abc
import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool

from . import so3
from .arm import (
    ArmGeometry,
    arc_distance,
    band_of,
    elbow_of,
    flexion_from_wrist,
    heading_of,
    shoulder_displacement,
    shoulder_of,
    wrist_of,
)
from .camera import PinholeCamera, back_project, camera_center, project
from .geometry import TWO_POINTS, choose_candidate, ray_sphere
from .noise import AbstractNoise, Diagonal, Isotropic, NoiseAdaptation
from .state import DEVIATION_LIMIT, FLEXION, FLEXION_RATE, FOREARM_DEVIATION, ORIENTATION, StateSpace

__all__ = [
    "Prepared",
    "AbstractMeasurement",
    "AbstractReacquiring",
    "AbstractCameraMeasurement",
    "reacquire_flexion",
    "ImuOrientation",
    "WristPixel",
    "RaySphereWrist",
    "ShoulderPixel",
    "LinearGaussian",
    "RangeBearing",
]


class Prepared(eqx.Module):
    """A measurement ready for an update: what the residual compares against, its noise, and
    whether the model could use it at all (e.g. a ray far off the forearm's sphere)."""

    z: Array
    noise: AbstractNoise
    ok: Bool[Array, ""]


class AbstractMeasurement(eqx.Module):
    """A measurement model (see the module docstring)."""

    noise: eqx.AbstractVar[AbstractNoise]
    gate: eqx.AbstractVar[float]
    dim: eqx.AbstractVar[int]
    rotation_valued: eqx.AbstractClassVar[bool]  # measurements are rotation matrices (filterpy bridge)

    @abc.abstractmethod
    def predict(self, space, x) -> Array:
        """``h(x)``."""

    @abc.abstractmethod
    def difference(self, z, z_hat) -> Array:
        """``z ⊟ z_hat`` on the measurement's manifold (``dim`` entries)."""

    @abc.abstractmethod
    def prepare(self, space, x, P, z) -> Prepared:
        """The measurement and its noise at the linearisation point ``(x, P)``."""

    def residual(self, space, x, z) -> Array:
        """The unwhitened residual ``z ⊟ h(x)``."""
        return self.difference(z, self.predict(space, x))


class AbstractReacquiring(AbstractMeasurement):
    """A measurement model that can re-seed the state from one measurement: after ``reset_after``
    consecutive valid measurements were all refused by the gate (0: never)."""

    reset_after: eqx.AbstractVar[int]

    @abc.abstractmethod
    def reinitialize(self, space, x, P, z):
        """``(x, P)`` re-seeded from the measurement ``z``."""


class AbstractCameraMeasurement(AbstractReacquiring):
    """A model of the tracked band's pixel, built before a session's camera and arm are known: the
    fusion modes hold one and :meth:`bind` it to the session.

    ``band_offset`` (m, a set-up parameter bound from the session): how far up the forearm from
    the wrist joint the band's centre lies (:func:`models.arm.band_of`). ``hand_cover`` (m, bound
    from the session: a tracker's pixels have one, projected points none): how far the centroid of
    the band's visible part moves towards the elbow where the hand covers it
    (:func:`models.arm.hand_cover_shift`); the camera sees that point. The set-up's other
    parameters (sensor mounting, camera clock offset, lengths) are applied to the inputs by
    ``estimator.inputs.prepare``.
    """

    camera: eqx.AbstractVar[PinholeCamera | None]
    geometry: eqx.AbstractVar[ArmGeometry | None]
    band_offset: eqx.AbstractVar[float]
    hand_cover: eqx.AbstractVar[float]
    # whether the model's point is where the hand's cover puts the tracked centroid (a model that
    # meets the pixel's ray with the band's sphere takes the pixel for the band's centre)
    sees_hand_cover: ClassVar[bool] = True

    def bind(
        self, camera: PinholeCamera, geometry: ArmGeometry, gate: float, band_offset=0.0, hand_cover=0.0
    ):
        """This model for a session's camera, subject, band offset and hand cover (m), with the
        given chi-square gate."""
        return eqx.tree_at(
            lambda m: (m.camera, m.geometry, m.gate, m.band_offset, m.hand_cover),
            self,
            (camera, geometry, gate, band_offset, hand_cover),
            is_leaf=lambda v: v is None,
        )

    def seen_point(self, space, x):
        """What the camera sees (m, S): the band's centre, or the centre of its part the hand leaves
        visible where ``hand_cover`` is not 0."""
        unbound = isinstance(self.hand_cover, (int, float)) and self.hand_cover == 0.0
        if unbound or not self.sees_hand_cover:
            return band_of(x, self.geometry, self.band_offset)
        viewpoint = camera_center(self.camera)
        return band_of(x, self.geometry, self.band_offset, viewpoint, self.hand_cover)

    def other_branch(
        self,
        space,
        x,
        z,
        min_separation: float,
        arc_tolerance: float = 0.05,
        deviation_limit: float = DEVIATION_LIMIT,
    ):
        """The state on the other ray-sphere branch of the pixel ``z``, and whether there is one.

        The pixel's ray meets the sphere of the band's radius about the state's elbow twice, or not
        at all; the point nearer the state's own band is the state's branch, the other is returned as
        a state: the same but for the flexion (rad) and, when the state has one, the forearm's
        deviation, which put the band there, and a flexion rate of 0. There is one (``ok``) when the
        ray meets the sphere twice in front of the camera, the other point's flexion lies within the
        limits and at least ``min_separation`` (rad) from the state's, and the point is a forearm the
        model allows: within ``arc_tolerance`` (m) of the flexion plane, or with a deviation of at
        most ``deviation_limit`` (rad) where the state has the deviation block."""
        geom = self.geometry
        dtype = x[ORIENTATION].dtype
        fl = jnp.asarray(geom.forearm_length, dtype)
        radius = fl - jnp.asarray(self.band_offset, dtype)
        shoulder = shoulder_of(x)  # the arm's maths below is about the shoulder joint
        origin, d = back_project(self.camera, z)
        elbow = elbow_of(x, geom) - shoulder
        rs = ray_sphere(origin - shoulder, d, elbow, radius)
        own = self.seen_point(space, x) - shoulder
        near_is_own = jnp.linalg.norm(rs.near - own) <= jnp.linalg.norm(rs.far - own)
        point = jnp.where(near_is_own, rs.far, rs.near)
        depth = jnp.where(near_is_own, rs.lam_far, rs.lam_near)
        wrist = elbow + (fl / radius) * (point - elbow)
        a, off = flexion_from_wrist(x[ORIENTATION], wrist, geom)
        ok = (rs.count == TWO_POINTS) & (depth > 0)
        ok &= (a >= geom.flexion_min) & (a <= geom.flexion_max)
        ok &= jnp.abs(a - x[FLEXION]) >= min_separation
        out = dict(x)
        out[FLEXION] = a.astype(x[FLEXION].dtype)
        out[FLEXION_RATE] = jnp.zeros_like(x[FLEXION_RATE])
        if FOREARM_DEVIATION in x:
            beta = jnp.arcsin(jnp.clip(off / fl, -1.0, 1.0))
            ok &= jnp.abs(beta) <= deviation_limit
            out[FOREARM_DEVIATION] = beta.astype(x[FOREARM_DEVIATION].dtype)
        else:
            ok &= jnp.abs(off) <= arc_tolerance
        return out, ok


def _euclidean(z, z_hat):
    return z - z_hat


def _rz(angle):
    return so3.exp(jnp.stack([jnp.zeros_like(angle), jnp.zeros_like(angle), angle]))


class ImuOrientation(AbstractMeasurement):
    """The IMU's orientation (3x3, already mapped to S): ``h(x) = Rz(b) R``, residual
    ``Log(h(x)ᵀ z)`` (rad, 3-D); default noise 1° on each axis."""

    rotation_valued: ClassVar[bool] = True
    noise: AbstractNoise = Isotropic(math.radians(1.0))
    gate: float = math.inf
    dim: int = eqx.field(static=True, default=3)

    def prepare(self, space, x, P, z):
        return Prepared(z, self.noise, jnp.asarray(True))

    def predict(self, space, x):
        return _rz(heading_of(x)) @ x[ORIENTATION]

    def difference(self, z, z_hat):
        return so3.boxminus(z, z_hat)


def reacquire_flexion(
    space: StateSpace,
    camera: PinholeCamera,
    geom: ArmGeometry,
    x: dict,
    P,
    uv,
    arc_tolerance: float = 0.05,
    flexion_sigma: float = math.radians(10.0),
    rate_sigma: float = 1.0,
):
    """Re-seed the flexion from one pixel by the paper's geometry: the ray-sphere candidate on the
    flexion arc nearest the predicted wrist (the closest ray point if the ray misses). The flexion
    rate is set to zero; both get fresh, uncorrelated variances (rad², (rad/s)²). A state with a
    forearm deviation keeps it (its variance too): the candidate's own deviation is not trusted
    from one frame."""
    origin, d = back_project(camera, uv)
    shoulder = shoulder_of(x)
    R = x[ORIENTATION]
    rs = ray_sphere(
        origin - shoulder, d, elbow_of(x, geom) - shoulder, jnp.asarray(geom.forearm_length, P.dtype)
    )
    arc_n, arc_f = arc_distance(R, rs.near, geom), arc_distance(R, rs.far, geom)
    ok_n = (arc_n <= arc_tolerance) & (rs.lam_near > 0)
    ok_f = (arc_f <= arc_tolerance) & (rs.lam_far > 0)
    w = choose_candidate(wrist_of(x, geom) - shoulder, True, rs.near, rs.far, ok_n, ok_f, arc_n, arc_f)
    w = jnp.where(rs.count == TWO_POINTS, w, rs.closest)
    a, _ = flexion_from_wrist(R, w, geom)
    a = jnp.clip(a, geom.flexion_min, geom.flexion_max)
    out = dict(x)
    out[FLEXION] = a
    out[FLEXION_RATE] = jnp.zeros_like(x[FLEXION_RATE])
    i, j = space.index(FLEXION).start, space.index(FLEXION_RATE).start
    keep = jnp.ones(P.shape[0], bool).at[i].set(False).at[j].set(False)
    P = P * (keep[:, None] & keep[None, :])
    P = P.at[i, i].set(flexion_sigma**2).at[j, j].set(rate_sigma**2)
    return out, P


class WristPixel(AbstractCameraMeasurement):
    """Tight coupling: the wrist projected through the calibrated, distorted camera (2-D, px);
    default noise 1.5 px on each axis."""

    rotation_valued: ClassVar[bool] = False
    camera: PinholeCamera | None = None
    geometry: ArmGeometry | None = None
    noise: AbstractNoise = Isotropic(1.5)
    gate: float = math.inf
    reset_after: int = eqx.field(static=True, default=3)
    dim: int = eqx.field(static=True, default=2)
    band_offset: float = 0.0
    hand_cover: float = 0.0
    adaptation: NoiseAdaptation = NoiseAdaptation()
    gain_fractions: tuple[tuple[str, float], ...] = eqx.field(static=True, default=())

    def prepare(self, space, x, P, z):
        return Prepared(z, self.noise, jnp.asarray(True))

    def reinitialize(self, space, x, P, z):
        return reacquire_flexion(space, self.camera, self.geometry, x, P, z)

    def predict(self, space, x):
        return project(self.camera, self.seen_point(space, x))

    def difference(self, z, z_hat):
        return _euclidean(z, z_hat)


class ShoulderPixel(AbstractMeasurement):
    """A second colour target, on the shoulder, seen by the same camera (2-D, px): the shoulder
    joint (``models.arm.shoulder_of``: the state's ``shoulder_position``, plus the shoulder's
    rhythm where ``geometry`` has one: the joint the target sits on) projected; default noise 2 px.
    It places the shoulder across the camera's ray; the ray's depth stays with the shoulder's
    motion model and the accelerometer."""

    rotation_valued: ClassVar[bool] = False
    camera: PinholeCamera | None = None
    noise: AbstractNoise = Isotropic(2.0)
    gate: float = math.inf
    dim: int = eqx.field(static=True, default=2)
    geometry: ArmGeometry | None = None

    def prepare(self, space, x, P, z):
        return Prepared(z, self.noise, jnp.asarray(True))

    def predict(self, space, x):
        joint = shoulder_of(x)
        if self.geometry is not None:
            joint = joint + shoulder_displacement(x[ORIENTATION], self.geometry)
        return project(self.camera, joint)

    def difference(self, z, z_hat):
        return _euclidean(z, z_hat)


class RaySphereWrist(AbstractCameraMeasurement):
    """Loose coupling: the paper's geometry as a 3-D wrist pseudo-measurement (m).

    At the linearisation point, the pixel's ray is intersected with the sphere of radius FL about
    the elbow (FL minus the band offset: the band's centre is what the camera sees); of the two
    candidates the one nearer the predicted wrist in Mahalanobis distance is taken (a near miss
    within ``epsilon`` gives the closest ray point; a wider miss no update). Its noise is the pixel
    ``noise`` (px) pushed through the candidate's Jacobian with respect to the pixel
    (``noise.propagate``; a robust pixel noise stays robust): near-tangent rays get the large
    depth uncertainty they really have (the half-chord in that Jacobian is floored at
    ``min_half_chord`` so that it stays finite at exact tangency). The candidate's dependence on the
    elbow is not modelled (loose coupling).
    """

    rotation_valued: ClassVar[bool] = False
    camera: PinholeCamera | None = None
    geometry: ArmGeometry | None = None
    noise: AbstractNoise = Isotropic(1.5)
    epsilon: float = 0.03
    min_half_chord: float = 0.01
    covariance_floor: float = 1e-6  # m², added to the propagated covariance (rank 2 otherwise)
    gate: float = math.inf
    reset_after: int = eqx.field(static=True, default=3)
    dim: int = eqx.field(static=True, default=3)
    band_offset: float = 0.0
    hand_cover: float = 0.0
    # the pseudo-measurement is a point of the band's sphere: the pixel is taken for the band's
    # centre, as the paper's rule takes it
    sees_hand_cover: ClassVar[bool] = False
    adaptation: NoiseAdaptation = NoiseAdaptation()
    gain_fractions: tuple[tuple[str, float], ...] = eqx.field(static=True, default=())

    def reinitialize(self, space, x, P, z):
        return reacquire_flexion(space, self.camera, self.geometry, x, P, z)

    def _candidates(self, uv, elbow, fl):
        origin, d = back_project(self.camera, uv)
        rs = ray_sphere(origin, d, elbow, fl)
        h = jnp.sqrt(jnp.maximum(fl * fl - rs.distance**2, self.min_half_chord**2))
        lam_c = jnp.dot(elbow - origin, d)
        near = origin + (lam_c - h) * d
        far = origin + (lam_c + h) * d
        return jnp.stack([near, far, rs.closest]), rs

    def prepare(self, space, x, P, z):
        fl = jnp.asarray(self.geometry.forearm_length, P.dtype) - jnp.asarray(self.band_offset, P.dtype)
        elbow = elbow_of(x, self.geometry)
        (_, rs) = self._candidates(z, elbow, fl)
        J = jax.jacfwd(lambda uv: self._candidates(uv, elbow, fl)[0])(z)  # (3 candidates, 3, 2)
        noises = [self.noise.propagate(J[k], self.covariance_floor) for k in range(3)]
        covs = jnp.stack([n.covariance(3, P.dtype) for n in noises])
        points = jnp.stack([rs.near, rs.far, rs.closest])
        Hw = jax.jacfwd(lambda d: self.seen_point(space, space.boxplus(x, d)))(jnp.zeros(space.dim, P.dtype))
        pred_cov = Hw @ P @ Hw.T
        diff = points - self.seen_point(space, x)
        maha = jnp.einsum("ki,kij,kj->k", diff, jnp.linalg.inv(pred_cov + covs), diff)
        two = rs.count == TWO_POINTS
        k = jnp.where(two, jnp.where(maha[0] <= maha[1], 0, 1), 2)
        ok = two | (rs.distance <= fl + self.epsilon)
        chosen = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves)[k], *noises)
        return Prepared(points[k], chosen, ok)

    def predict(self, space, x):
        return self.seen_point(space, x)

    def difference(self, z, z_hat):
        return _euclidean(z, z_hat)


class LinearGaussian(AbstractMeasurement):
    """``z = H x + noise`` on a Euclidean state: for reduction tests against the Kalman filter."""

    rotation_valued: ClassVar[bool] = False
    H: jax.Array
    noise: AbstractNoise
    gate: float
    dim: int = eqx.field(static=True)

    def __init__(self, H, noise: AbstractNoise, gate: float = math.inf):
        self.H = jnp.asarray(H)
        self.noise = noise
        self.gate = gate
        self.dim = self.H.shape[0]

    def prepare(self, space, x, P, z):
        return Prepared(z, self.noise, jnp.asarray(True))

    def predict(self, space, x):
        return self.H @ x

    def difference(self, z, z_hat):
        return _euclidean(z, z_hat)


class RangeBearing(AbstractMeasurement):
    """Range (m) and bearing (rad) of a 2-D position ``x[:2]`` seen from ``origin``: a small nonlinear
    Euclidean model for cross-checks against filterpy. Default noise 0.1 m and 0.02 rad."""

    rotation_valued: ClassVar[bool] = False
    origin: jax.Array = (0.0, 0.0)
    noise: AbstractNoise = Diagonal((0.1, 0.02))
    gate: float = math.inf
    dim: int = eqx.field(static=True, default=2)

    def prepare(self, space, x, P, z):
        return Prepared(z, self.noise, jnp.asarray(True))

    def predict(self, space, x):
        d = x[:2] - jnp.asarray(self.origin, x.dtype)
        return jnp.stack([jnp.linalg.norm(d), jnp.arctan2(d[1], d[0])])

    def difference(self, z, z_hat):
        r = z - z_hat
        return r.at[1].set(jnp.arctan2(jnp.sin(r[1]), jnp.cos(r[1])))  # bearings wrap
