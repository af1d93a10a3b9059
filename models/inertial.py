"""Raw inertial measurement models: gyroscope, accelerometer and magnetometer, on any state with an
``orientation`` block (a rotation ``R`` from the sensor frame to the reference frame, z up).

They follow the measurement contract of ``models.measurements`` (residual + noise object), so the
filters, smoothers and solvers use them like any other model. Units: rad/s, m/s², and any unit for
the magnetometer (only its direction is used, its norm for disturbance checks).

- :class:`Gyroscope`: ``z = ω + b`` in the sensor frame: the state's ``angular_velocity`` plus its
  ``gyro_bias`` (a slowly varying bias block; zero when the state has none).
- :class:`Accelerometer`: specific force ``f = Rᵀ (a - g)`` in the sensor frame, ``g = [0, 0, -9.81]``
  in the reference frame, ``a`` the sensor's acceleration from the state's ``acceleration`` block
  (:class:`MeanRevertingTranslation` moves it) or, without one, zero (the quasi-static model of
  classic orientation filters, where motion is noise that ``prepare`` can inflate).
- :class:`MagnetometerHeading`: the heading of the field's horizontal part, a 1-D residual about the
  reference's vertical axis only (the field's dip and any disturbance cannot tilt the estimate).
  ``prepare`` refuses samples whose norm or dip are off the undisturbed field's
  (``field_norm``, ``dip``) by more than the tolerances: a magnet or steel nearby.

:func:`orientation_space` is the state of an orientation filter (orientation, angular velocity,
gyroscope bias, optionally the held sensor's linear motion), :class:`ConstantRateRotation` and
:class:`MeanRevertingTranslation` its process models; ``estimator.orientation`` runs them over
recorded IMU data.
"""

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg
from jaxtyping import ArrayLike, Float

from . import so3
from .dynamics import AbstractProcess, rotation_noise_entries
from .measurements import AbstractMeasurement, AbstractReacquiring, Prepared, _euclidean
from .noise import AbstractNoise, Isotropic
from .state import ANGULAR_VELOCITY, ORIENTATION, SO3Block, StateSpace, VectorBlock

__all__ = [
    "GRAVITY",
    "GYRO_BIAS",
    "orientation_space",
    "ConstantRateRotation",
    "MeanRevertingTranslation",
    "POSITION",
    "VELOCITY",
    "ACCELERATION",
    "Gyroscope",
    "Accelerometer",
    "MagnetometerHeading",
    "heading_correction",
    "lever_arm_force",
    "field_dip",
]

GRAVITY = 9.81  # m/s², the magnitude of g
GYRO_BIAS = "gyro_bias"  # rad/s, sensor frame
POSITION = "position"  # m, reference frame: the sensor's displacement from where it is held
VELOCITY = "velocity"  # m/s, reference frame: the sensor's linear velocity
ACCELERATION = "acceleration"  # m/s², reference frame: the sensor's linear acceleration


def orientation_space(linear: bool = True) -> StateSpace:
    """Orientation ``R`` (sensor to reference, z up; tangent: body-frame rotation vector, rad),
    body angular velocity ``ω`` (rad/s), gyroscope bias ``b`` (rad/s) and, with ``linear``, the
    sensor's position (m), linear velocity (m/s) and acceleration (m/s²) in the reference frame:
    tangent dimension 18 (9 without)."""
    blocks = [SO3Block(ORIENTATION), VectorBlock(ANGULAR_VELOCITY, 3), VectorBlock(GYRO_BIAS, 3)]
    if linear:
        blocks += [VectorBlock(POSITION, 3), VectorBlock(VELOCITY, 3), VectorBlock(ACCELERATION, 3)]
    return StateSpace(tuple(blocks))


class ConstantRateRotation(AbstractProcess):
    """``R' = R Exp(ω dt)``, ``ω`` driven by white angular acceleration of density ``q_rotation``
    (rad²/s³ per body axis); the gyroscope bias (when the state has it) random-walks with density
    ``q_bias`` ((rad/s)²/s)."""

    q_rotation: Float[ArrayLike, ""] = 1.0
    q_bias: Float[ArrayLike, ""] = 1e-9

    def predict(self, space, x, dt):
        out = dict(x)
        out[ORIENTATION] = so3.boxplus(x[ORIENTATION], x[ANGULAR_VELOCITY] * dt)
        return out

    def noise(self, space, dt):
        dtype = jnp.result_type(dt, float)
        entries = rotation_noise_entries(self.q_rotation, dt, dtype)
        if GYRO_BIAS in space:
            entries[(GYRO_BIAS, GYRO_BIAS)] = jnp.asarray(self.q_bias, dtype) * dt * jnp.eye(3, dtype=dtype)
        return space.block_matrix(entries, dtype)


class MeanRevertingTranslation(AbstractProcess):
    """The sensor's linear motion when it is held near one place (a limb, a hand-held sensor), per
    axis of the reference frame: position ``p``, velocity ``v`` and acceleration ``a`` with
    ``p' = v``, ``v' = a`` and ``a' = -(a + ω0² p + 2 ω0 v) / τa + w``: the acceleration follows,
    with lag ``τa = acceleration_time_constant`` (s), a critically damped spring of time constant
    ``hold_time_constant = 1 / ω0`` (s) that pulls the sensor back, driven by white noise scaled so
    that the position's stationary standard deviation is ``position_std`` (m).

    The spring is what lets an accelerometer tell tilt from acceleration: a tilt error read as an
    acceleration that lasts would carry the sensor away. Exact discretisation: ``F = exp(A dt)``
    and ``Q = P∞ - F P∞ Fᵀ``, ``P∞`` the stationary covariance (a Lyapunov equation). Blocks:
    position, velocity, acceleration (``blocks``: their names in the state; the arm's free shoulder
    uses ``shoulder_position``, ``shoulder_velocity``, ``shoulder_acceleration``)."""

    position_std: Float[ArrayLike, ""] = 0.15
    hold_time_constant: Float[ArrayLike, ""] = 0.4
    acceleration_time_constant: Float[ArrayLike, ""] = 0.05
    blocks: tuple[str, str, str] = eqx.field(static=True, default=(POSITION, VELOCITY, ACCELERATION))
    # the spread's shape across the reference frame's axes: the stationary covariance of the
    # position is position_std² shape (None: the identity, the same on every axis); e.g.
    # I - (1 - k²) n nᵀ holds the motion along n to k times position_std
    shape: Float[ArrayLike, "3 3"] | None = None

    def _blocks(self, dt):
        dtype = jnp.result_type(dt, float)
        w0 = 1.0 / jnp.asarray(self.hold_time_constant, dtype)
        la = 1.0 / jnp.asarray(self.acceleration_time_constant, dtype)
        zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
        A = jnp.stack(
            [
                jnp.stack([zero, one, zero]),
                jnp.stack([zero, zero, one]),
                jnp.stack([-w0 * w0 * la, -2 * w0 * la, -la]),
            ]
        )
        F = jax.scipy.linalg.expm(A * dt)
        q = jnp.zeros((3, 3), dtype).at[2, 2].set(1.0)
        eye = jnp.eye(3, dtype=dtype)
        lyap = jnp.kron(A, eye) + jnp.kron(eye, A)  # A P + P Aᵀ = -q (row-major vec)
        P_unit = jnp.linalg.solve(lyap, -q.reshape(-1)).reshape(3, 3)
        P_inf = P_unit * (jnp.asarray(self.position_std, dtype) ** 2 / P_unit[0, 0])
        P_inf = 0.5 * (P_inf + P_inf.T)
        Q = P_inf - F @ P_inf @ F.T
        return F, 0.5 * (Q + Q.T)

    def stationary_std(self, dtype=float):
        """Stationary standard deviations of position (m), velocity (m/s), acceleration (m/s²)."""
        dt = jnp.asarray(1e3, dtype) * jnp.asarray(self.hold_time_constant, dtype)  # Q -> P∞ as F -> 0
        _, Q = self._blocks(dt)
        return jnp.sqrt(jnp.diag(Q))

    def predict(self, space, x, dt):
        F, _ = self._blocks(dt)
        P_, V_, A_ = self.blocks
        p, v, a = x[P_], x[V_], x[A_]
        out = dict(x)
        out[P_] = F[0, 0] * p + F[0, 1] * v + F[0, 2] * a
        out[V_] = F[1, 0] * p + F[1, 1] * v + F[1, 2] * a
        out[A_] = F[2, 0] * p + F[2, 1] * v + F[2, 2] * a
        return out

    def noise(self, space, dt):
        dtype = jnp.result_type(dt, float)
        _, Q = self._blocks(dt)
        eye = jnp.eye(3, dtype=dtype) if self.shape is None else jnp.asarray(self.shape, dtype)
        names = list(self.blocks)
        entries = {}
        for i, a in enumerate(names):
            for j, b in enumerate(names[i:], start=i):
                entries[(a, b)] = Q[i, j] * eye
        return space.block_matrix(entries, dtype)


class Gyroscope(AbstractMeasurement):
    """Angular rate in the sensor frame (rad/s): ``h(x) = ω + b``; default noise 0.01 rad/s."""

    rotation_valued: ClassVar[bool] = False
    noise: AbstractNoise = Isotropic(0.01)
    gate: float = math.inf
    dim: int = eqx.field(static=True, default=3)

    def prepare(self, space, x, P, z):
        return Prepared(z, self.noise, jnp.asarray(True))

    def predict(self, space, x):
        w = x[ANGULAR_VELOCITY]
        return w + x[GYRO_BIAS] if GYRO_BIAS in space else w

    def difference(self, z, z_hat):
        return _euclidean(z, z_hat)


class AtRest(AbstractMeasurement):
    """A zero-rate pseudo-measurement where the sensor was found at rest: ``h(x) = ω`` against
    ``z = 0`` (rad/s), so that the gyroscope's reading there is its bias, on every axis (the
    heading's included, which no accelerometer sees). Default noise 0.005 rad/s (0.3°/s): what a
    resting hand or table may still turn."""

    rotation_valued: ClassVar[bool] = False
    noise: AbstractNoise = Isotropic(0.005)
    gate: float = math.inf
    dim: int = eqx.field(static=True, default=3)

    def prepare(self, space, x, P, z):
        return Prepared(z, self.noise, jnp.asarray(True))

    def predict(self, space, x):
        return x[ANGULAR_VELOCITY]

    def difference(self, z, z_hat):
        return _euclidean(z, z_hat)


class Accelerometer(AbstractReacquiring):
    """Specific force in the sensor frame (m/s²): ``h(x) = Rᵀ (a - g)`` with ``g = [0, 0, -g]``,
    ``a`` the state's ``acceleration`` block (reference frame) or zero (quasi-static) without one.
    ``acceleration_block`` names that block (the arm's free shoulder: ``shoulder_acceleration``,
    with samples moved from the sensor to the shoulder joint by :func:`lever_arm_force`); ``up`` is
    the reference frame's vertical (gravity is ``-g up``; a shoulder frame S need not have z up).
    ``bias_block`` (optional) names a block added to ``a`` where the state has it: a slow error of
    the samples in the reference frame (a tilt error times g), so that a lasting acceleration need
    not be read as a displaced spring (``h(x) = Rᵀ (a + b - g)``).

    The noise is ``noise`` (the sensor's, plus motion the state does not follow) on each axis, its
    standard deviation grown by ``acceleration_gain`` times ``| |z| - g |`` (m/s²): a sample taken
    while the sensor accelerates hard counts for less. ``gate``: the chi-square threshold on the
    3-D innovation (a tap is refused). After ``reset_after`` consecutive refused samples (0: never)
    the sensor is taken to move harder than its model: the next sample is used without the gate and
    the acceleration block's variance grows by ``reacquire_acceleration_std²`` (the filter cannot
    lock itself out of its tilt reference).
    """

    rotation_valued: ClassVar[bool] = False
    noise: Isotropic = Isotropic(0.5)
    acceleration_gain: float = 3.0
    gravity: float = GRAVITY
    gate: float = math.inf
    reset_after: int = eqx.field(static=True, default=0)
    reacquire_acceleration_std: float = 2.0
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    acceleration_block: str = eqx.field(static=True, default=ACCELERATION)
    # a block the samples read on top of the acceleration where the state has it (reference frame,
    # m/s²; the free shoulder's slow bias, what a tilt error times g looks like), else nothing
    bias_block: str | None = eqx.field(static=True, default=None)
    dim: int = eqx.field(static=True, default=3)

    def reinitialize(self, space, x, P, z):
        if self.acceleration_block not in space:
            return x, P
        i = space.index(self.acceleration_block)
        grow = (
            jnp.zeros(space.dim, P.dtype)
            .at[i]
            .set(jnp.asarray(self.reacquire_acceleration_std, P.dtype) ** 2)
        )
        return x, P + jnp.diag(grow)

    def prepare(self, space, x, P, z):
        excess = jnp.abs(jnp.linalg.norm(z) - jnp.asarray(self.gravity, z.dtype))
        sigma = jnp.sqrt(jnp.asarray(self.noise.sigma, z.dtype) ** 2 + (self.acceleration_gain * excess) ** 2)
        return Prepared(z, Isotropic(sigma), jnp.asarray(True))

    def predict(self, space, x):
        R = x[ORIENTATION]
        g = jnp.asarray(self.gravity, R.dtype) * jnp.asarray(self.up, R.dtype)  # f = Rᵀ (a - g_vec)
        if self.acceleration_block in space:
            a = x[self.acceleration_block]
            if self.bias_block is not None and self.bias_block in space:
                a = a + x[self.bias_block]
            return R.T @ (a + g)
        return R.T @ g

    def difference(self, z, z_hat):
        return _euclidean(z, z_hat)


def lever_arm_force(omega, alpha, r):
    """What a sensor at ``r`` (m, sensor frame) from a point of the same rigid body feels beyond
    that point's specific force, in the sensor frame (m/s²): ``ω × (ω × r) + α × r`` (centripetal
    and tangential), for body angular velocity ``ω`` (rad/s) and acceleration ``α`` (rad/s²).
    Subtracting it from an accelerometer's samples gives the specific force at the point (the
    shoulder joint, for a sensor on the upper arm)."""
    return jnp.cross(omega, jnp.cross(omega, r)) + jnp.cross(alpha, r)


def field_dip(R, m):
    """The dip (rad, positive downwards) of the field ``m`` (sensor frame) seen with orientation
    ``R``."""
    m_ref = R @ m
    return jnp.arctan2(-m_ref[2], jnp.linalg.norm(m_ref[:2]))


def heading_correction(R, m, declination=0.0):
    """The heading error (rad) of ``R`` by the field ``m`` (sensor frame): the rotation about the
    reference's z axis that turns the field's horizontal part to magnetic north (+y rotated by the
    ``declination``, rad east)."""
    m_ref = R @ m
    return jnp.arctan2(m_ref[0], m_ref[1]) + declination


class MagnetometerHeading(AbstractMeasurement):
    """The heading from the magnetic field (1-D residual, rad, about the reference's vertical).

    ``prepare`` turns the field sample into a heading target at the linearisation point: the
    estimate rotated about the vertical by :func:`heading_correction`; the residual is the vertical
    part of ``Log(target h(x)ᵀ)``, so the update turns the estimate about the vertical only.
    Samples are refused (``ok`` false) when the field's norm is off ``field_norm`` by more than
    ``norm_tolerance`` (a fraction) or its dip off ``dip`` by more than ``dip_tolerance`` (rad);
    ``field_norm = 0`` turns the checks off. Default noise: 3°. ``reference``: the rotation from the
    state's frame to the field's reference frame (z up, magnetic north along +y), when they differ
    (the arm's shoulder frame S: the transpose of the IMU's ``reference_to_shoulder``); None: the
    same frame.
    """

    rotation_valued: ClassVar[bool] = False
    noise: AbstractNoise = Isotropic(math.radians(3.0))
    field_norm: float = 0.0
    dip: float = 0.0
    norm_tolerance: float = 0.05
    dip_tolerance: float = math.radians(3.0)
    declination: float = 0.0
    gate: float = math.inf
    reference: Float[ArrayLike, "3 3"] | None = None
    dim: int = eqx.field(static=True, default=1)

    def _in_reference(self, R):
        return R if self.reference is None else jnp.asarray(self.reference, R.dtype) @ R

    def prepare(self, space, x, P, z):
        R = self._in_reference(x[ORIENTATION])
        psi = heading_correction(R, z, self.declination)
        target = so3.exp(jnp.stack([jnp.zeros_like(psi), jnp.zeros_like(psi), psi])) @ R
        norm = jnp.linalg.norm(z)
        ref = jnp.asarray(self.field_norm, z.dtype)
        ok = (ref <= 0) | (
            (jnp.abs(norm - ref) <= self.norm_tolerance * ref)
            & (jnp.abs(field_dip(R, z) - self.dip) <= self.dip_tolerance)
        )
        return Prepared(target, self.noise, ok & (norm > 0))

    def predict(self, space, x):
        return self._in_reference(x[ORIENTATION])

    def difference(self, z, z_hat):
        return so3.log(z @ z_hat.T)[2:3]  # the world-frame rotation's vertical part
