"""Process models: how the state moves between measurements (any time step, asynchronous).

A process model gives ``predict(space, x, dt)`` (the mean motion) and ``noise(space, dt)`` (the
covariance Q of the tangent-space error it adds over ``dt`` seconds).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from . import so3
from .state import FLEXION, FLEXION_RATE, OMEGA, ArmState, ArmStateSpace, EuclideanSpace

__all__ = ["ConstantRateArm", "ConstantVelocity", "white_acceleration_block", "damped_rate_block"]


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


class ConstantRateArm(eqx.Module):
    """Constant angular velocity and a decaying flexion rate, driven by white acceleration.

    ``R' = R Exp(ω dt)``; the flexion rate relaxes to zero with time constant
    ``flexion_rate_time_constant`` (s), so that a prediction through a long camera gap stays near the
    last seen flexion instead of running to a limit (the IMU observes ω at its own rate, so ω keeps a
    constant-rate model). ``q_rotation`` (rad²/s³ per body axis) and ``q_flexion`` (rad²/s³) are the
    acceleration spectral densities; ``q_heading`` (rad²/s) lets the heading bias random-walk.
    """

    q_rotation: float = 5.0
    q_flexion: float = 10.0
    q_heading: float = 1e-5
    flexion_rate_time_constant: float = 0.5

    def predict(self, space: ArmStateSpace, x: ArmState, dt) -> ArmState:
        omega = x.v[OMEGA]
        R = so3.boxplus(x.R, omega * dt)
        F, _ = damped_rate_block(1.0, self.flexion_rate_time_constant, dt)
        a, rate = x.v[FLEXION], x.v[FLEXION_RATE]
        v = x.v.at[FLEXION].set(a + F[0, 1] * rate).at[FLEXION_RATE].set(F[1, 1] * rate)
        return ArmState(R, v)

    def noise(self, space: ArmStateSpace, dt):
        dtype = jnp.result_type(dt, float)
        Q = jnp.zeros((space.dim, space.dim), dtype)
        pairs = [(i, 4 + i, self.q_rotation) for i in range(3)] + [(3, 7, self.q_flexion)]
        for a, b, q in pairs:
            blk = white_acceleration_block(jnp.asarray(q, dtype), dt)
            Q = (
                Q.at[a, a]
                .set(blk[0, 0])
                .at[a, b]
                .set(blk[0, 1])
                .at[b, a]
                .set(blk[1, 0])
                .at[b, b]
                .set(blk[1, 1])
            )
        if space.heading_bias:
            Q = Q.at[8, 8].set(self.q_heading * dt)
        return Q


class ConstantVelocity(eqx.Module):
    """Linear constant-velocity model on R^(2k): state ``[p (k), v (k)]``, white acceleration ``q``."""

    q: float = 1.0

    def predict(self, space: EuclideanSpace, x, dt):
        k = space.dim // 2
        return jnp.concatenate([x[:k] + dt * x[k:], x[k:]])

    def noise(self, space: EuclideanSpace, dt):
        k = space.dim // 2
        blk = white_acceleration_block(jnp.asarray(self.q, jnp.result_type(dt, float)), dt)
        return jnp.kron(blk, jnp.eye(k))
