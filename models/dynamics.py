"""Process models: how the state moves between measurements (any time step, asynchronous).

A process model gives ``predict(space, x, dt)`` (the mean motion) and ``noise(space, dt)`` (the
covariance Q of the tangent-space error it adds over ``dt`` seconds).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from . import so3
from .state import FLEXION, FLEXION_RATE, OMEGA, ArmState, ArmStateSpace, EuclideanSpace

__all__ = ["ConstantRateArm", "ConstantVelocity", "white_acceleration_block"]


def white_acceleration_block(q, dt):
    """Covariance of (angle, rate) over ``dt`` for white acceleration of spectral density ``q``."""
    return q * jnp.array([[dt**3 / 3.0, dt**2 / 2.0], [dt**2 / 2.0, dt]])


class ConstantRateArm(eqx.Module):
    """Constant angular velocity and flexion rate, driven by white angular acceleration.

    ``R' = R Exp(ω dt)``, ``α' = α + α̇ dt``; ``q_rotation`` (rad²/s³ per body axis) and
    ``q_flexion`` (rad²/s³) are the acceleration spectral densities; ``q_heading`` (rad²/s) lets the
    heading bias random-walk.
    """

    q_rotation: float = 20.0
    q_flexion: float = 40.0
    q_heading: float = 1e-5

    def predict(self, space: ArmStateSpace, x: ArmState, dt) -> ArmState:
        omega = x.v[OMEGA]
        R = so3.boxplus(x.R, omega * dt)
        v = x.v.at[FLEXION].add(x.v[FLEXION_RATE] * dt)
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
