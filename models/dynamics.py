"""Process models: how the state moves between measurements (any time step, asynchronous).

A process model (:class:`AbstractProcess`) gives ``predict(space, x, dt)`` (the mean motion) and
``noise(space, dt)`` (the covariance Q of the tangent-space error it adds over ``dt`` seconds),
addressing the state's blocks by name; :class:`JointProcess` combines models of disjoint blocks.
"""

from __future__ import annotations

import abc

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from . import so3
from .state import (
    ANGULAR_VELOCITY,
    FLEXION,
    FLEXION_RATE,
    FOREARM_DEVIATION,
    HEADING_BIAS,
    ORIENTATION,
    EuclideanSpace,
    StateSpace,
)

__all__ = [
    "AbstractProcess",
    "ConstantRateArm",
    "RandomWalk",
    "JointProcess",
    "ConstantVelocity",
    "white_acceleration_block",
    "damped_rate_block",
    "rotation_noise_entries",
]


def white_acceleration_block(q, dt):
    """Covariance of (angle, rate) over ``dt`` for white acceleration of spectral density ``q``."""
    return q * jnp.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])


def damped_rate_block(q, tau, dt):
    """(angle, rate) transition and covariance over ``dt`` when the rate decays with time constant
    ``tau`` (s) and is driven by white acceleration of density ``q`` (an Ornstein-Uhlenbeck rate)."""
    e = jnp.exp(-dt / tau)
    F = jnp.array([[1.0, tau * (1.0 - e)], [0.0, e]])
    q11 = 0.5 * q * tau**3 * (2.0 * dt / tau - 3.0 + 4.0 * e - e * e)
    q12 = 0.5 * q * tau**2 * (1.0 - e) ** 2
    q22 = 0.5 * q * tau * (1.0 - e * e)
    return F, jnp.array([[q11, q12], [q12, q22]])


def rotation_noise_entries(q_rotation, dt, dtype) -> dict:
    """The (orientation, angular velocity) blocks of Q over ``dt`` for a constant-rate rotation
    driven by white angular acceleration of density ``q_rotation`` (rad²/s³ per body axis), as
    ``StateSpace.block_matrix`` entries."""
    rot = white_acceleration_block(jnp.asarray(q_rotation, dtype), dt)
    eye = jnp.eye(3, dtype=dtype)
    return {
        (ORIENTATION, ORIENTATION): rot[0, 0] * eye,
        (ORIENTATION, ANGULAR_VELOCITY): rot[0, 1] * eye,
        (ANGULAR_VELOCITY, ANGULAR_VELOCITY): rot[1, 1] * eye,
    }


class AbstractProcess(eqx.Module):
    """How the state moves over ``dt`` seconds: the mean motion and the tangent-space noise."""

    @abc.abstractmethod
    def predict(self, space, x, dt):
        """The predicted mean after ``dt`` (s); blocks the model does not know are left as they are."""

    @abc.abstractmethod
    def noise(self, space, dt) -> Float[Array, "n n"]:
        """The covariance Q of the error added over ``dt``, in ``space``'s tangent layout (zero for
        blocks the model does not know)."""


class ConstantRateArm(AbstractProcess):
    """Constant angular velocity and a decaying flexion rate, driven by white acceleration.

    ``R' = R Exp(ω dt)``; the flexion rate relaxes to zero with time constant
    ``flexion_rate_time_constant`` (s), so that a prediction through a long camera gap stays near the
    last seen flexion instead of running to a limit (the IMU observes ω at its own rate, so ω keeps a
    constant-rate model). ``q_rotation`` (rad²/s³ per body axis) and ``q_flexion`` (rad²/s³) are the
    acceleration spectral densities; ``q_heading`` (rad²/s) lets the heading bias random-walk (when
    the state has that block). The forearm's deviation out of the flexion plane (when the state has
    that block) is an Ornstein-Uhlenbeck process about 0: stationary standard deviation
    ``deviation_std`` (rad), time constant ``deviation_time_constant`` (s), so that it follows the
    carrying angle and skin motion but cannot wander to the far branch of the ray-sphere geometry.
    Blocks: orientation, angular_velocity, flexion, flexion_rate, heading_bias,
    forearm_deviation (see ``models.state``).

    The arm's motion is predicted over at most ``max_prediction_s`` (s): across a longer pause of
    both streams the motion blocks end as uncertain as one such step makes them (1 s: the
    orientation's standard deviation 1.3 rad with the default ``q_rotation``), not more. Extending
    a constant rate over minutes adds nothing but round-off: after a 240 s pause the covariance
    reached 1e6 rad² and lost positive definiteness in float32. The heading bias and the forearm's
    deviation (bounded, mean-reverting) evolve over the whole pause.
    """

    q_rotation: Float[ArrayLike, ""] = 5.0
    q_flexion: Float[ArrayLike, ""] = 10.0
    q_heading: Float[ArrayLike, ""] = 1e-5
    deviation_std: Float[ArrayLike, ""] = 0.2
    deviation_time_constant: Float[ArrayLike, ""] = 2.0
    flexion_rate_time_constant: Float[ArrayLike, ""] = 0.5
    max_prediction_s: Float[ArrayLike, ""] = 1.0

    def predict(self, space: StateSpace, x: dict, dt) -> dict:
        step = jnp.minimum(dt, self.max_prediction_s)  # the motion blocks (see the class docstring)
        F, _ = damped_rate_block(1.0, self.flexion_rate_time_constant, step)
        out = dict(x)
        out[ORIENTATION] = so3.boxplus(x[ORIENTATION], x[ANGULAR_VELOCITY] * step)
        out[FLEXION] = x[FLEXION] + F[0, 1] * x[FLEXION_RATE]
        out[FLEXION_RATE] = F[1, 1] * x[FLEXION_RATE]
        if FOREARM_DEVIATION in x:
            out[FOREARM_DEVIATION] = jnp.exp(-dt / self.deviation_time_constant) * x[FOREARM_DEVIATION]
        return out

    def noise(self, space: StateSpace, dt):
        dtype = jnp.result_type(dt, float)
        step = jnp.minimum(dt, jnp.asarray(self.max_prediction_s, dtype))  # the motion blocks
        flex = white_acceleration_block(jnp.asarray(self.q_flexion, dtype), step)
        entries = {
            **rotation_noise_entries(self.q_rotation, step, dtype),
            (FLEXION, FLEXION): flex[0, 0],
            (FLEXION, FLEXION_RATE): flex[0, 1],
            (FLEXION_RATE, FLEXION_RATE): flex[1, 1],
        }
        if HEADING_BIAS in space:
            entries[(HEADING_BIAS, HEADING_BIAS)] = jnp.asarray(self.q_heading, dtype) * dt
        if FOREARM_DEVIATION in space:
            decay = jnp.exp(-2.0 * dt / jnp.asarray(self.deviation_time_constant, dtype))
            entries[(FOREARM_DEVIATION, FOREARM_DEVIATION)] = jnp.asarray(self.deviation_std, dtype) ** 2 * (
                1 - decay
            )
        return space.block_matrix(entries, dtype)


class RandomWalk(AbstractProcess):
    """A Euclidean block that random-walks: mean unchanged, variance ``q dt`` per axis (``q`` in the
    block's unit² per second; one value for all axes or one per axis)."""

    block: str = eqx.field(static=True)
    q: Float[ArrayLike, ...] = 1e-4

    def predict(self, space, x, dt):
        return x

    def noise(self, space: StateSpace, dt):
        dtype = jnp.result_type(dt, float)
        d = space.block(self.block).dim
        q = jnp.broadcast_to(jnp.asarray(self.q, dtype), (d,))
        return space.block_matrix({(self.block, self.block): jnp.diag(q) * dt}, dtype)


class JointProcess(AbstractProcess):
    """Several process models over disjoint blocks of one state: predictions applied in turn, noises
    added (e.g. ``JointProcess((ConstantRateArm(), RandomWalk("shoulder_position", 1e-4)))``)."""

    parts: tuple[AbstractProcess, ...]

    def predict(self, space, x, dt):
        for p in self.parts:
            x = p.predict(space, x, dt)
        return x

    def noise(self, space, dt):
        return sum(p.noise(space, dt) for p in self.parts)


class ConstantVelocity(AbstractProcess):
    """Linear constant-velocity model on R^(2k): state ``[p (k), v (k)]``, white acceleration ``q``."""

    q: float = 1.0

    def predict(self, space: EuclideanSpace, x, dt):
        k = space.dim // 2
        return jnp.concatenate([x[:k] + dt * x[k:], x[k:]])

    def noise(self, space: EuclideanSpace, dt):
        k = space.dim // 2
        blk = white_acceleration_block(jnp.asarray(self.q, jnp.result_type(dt, float)), dt)
        return jnp.kron(blk, jnp.eye(k))
