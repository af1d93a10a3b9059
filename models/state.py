"""State spaces for the filters: the 4-DOF arm on SO(3) x R^k, and a plain Euclidean space.

A state space gives ``boxplus(x, δ)``, ``boxminus(x1, x0)`` and ``constrain(x)``; the filters,
smoothers and solvers only ever move states through these, so they work on any manifold state.

Arm state (tangent dimension 8, or 9 with the heading bias)::

    R          upper-arm orientation R_SM (3x3)              tangent δ[0:3], body frame (rad)
    v[0]       elbow flexion α (rad)                         δ[3]
    v[1:4]     body angular velocity ω (rad/s)               δ[4:7]
    v[4]       flexion rate α̇ (rad/s)                        δ[7]
    v[5]       IMU heading bias b (rad), optional            δ[8]

No Euler angles anywhere in the state: the arm hanging down (pitch 90°) is an ordinary point.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import so3
from .arm import ArmGeometry, elbow_position, wrist_position

__all__ = ["ArmState", "ArmStateSpace", "EuclideanSpace", "FLEXION", "OMEGA", "FLEXION_RATE", "HEADING"]

# Indices into ArmState.v
FLEXION, OMEGA, FLEXION_RATE, HEADING = 0, slice(1, 4), 4, 5


class ArmState(eqx.Module):
    """Upper-arm orientation ``R`` and the Euclidean part ``v`` (see the module docstring)."""

    R: Float[Array, "3 3"]
    v: Float[Array, " k"]


class ArmStateSpace(eqx.Module):
    """The arm's state manifold SO(3) x R^k. ``heading_bias`` adds the IMU heading bias state.

    Constraint (flexion limits): after every prediction and update the mean's flexion is projected onto
    ``[flexion_min, flexion_max]`` (estimate projection); when the projection is active, a flexion
    rate pointing further out of the range is zeroed as well. The covariance is left as it is.
    """

    geometry: ArmGeometry
    heading_bias: bool = eqx.field(static=True, default=False)

    @property
    def dim(self) -> int:
        return 9 if self.heading_bias else 8

    @property
    def euclidean_dim(self) -> int:
        return self.dim - 3

    def boxplus(self, x: ArmState, delta: Float[Array, " n"]) -> ArmState:
        return ArmState(so3.boxplus(x.R, delta[:3]), x.v + delta[3:])

    def boxminus(self, x1: ArmState, x0: ArmState) -> Float[Array, " n"]:
        return jnp.concatenate([so3.boxminus(x1.R, x0.R), x1.v - x0.v])

    def constrain(self, x: ArmState) -> ArmState:
        lo = jnp.asarray(self.geometry.flexion_min, x.v.dtype)
        hi = jnp.asarray(self.geometry.flexion_max, x.v.dtype)
        a = x.v[FLEXION]
        rate = x.v[FLEXION_RATE]
        rate = jnp.where(((a <= lo) & (rate < 0)) | ((a >= hi) & (rate > 0)), 0.0, rate)
        v = x.v.at[FLEXION].set(jnp.clip(a, lo, hi)).at[FLEXION_RATE].set(rate)
        return ArmState(x.R, v)

    def make(self, R, flexion, omega=None, flexion_rate=0.0, heading=0.0) -> ArmState:
        """A state from its parts (rates default to zero)."""
        R = jnp.asarray(R)
        omega = jnp.zeros(3, R.dtype) if omega is None else jnp.asarray(omega, R.dtype)
        parts = [
            jnp.reshape(jnp.asarray(flexion, R.dtype), (1,)),
            omega,
            jnp.reshape(jnp.asarray(flexion_rate, R.dtype), (1,)),
        ]
        if self.heading_bias:
            parts.append(jnp.reshape(jnp.asarray(heading, R.dtype), (1,)))
        return ArmState(R, jnp.concatenate(parts))

    def elbow(self, x: ArmState) -> Float[Array, 3]:
        return elbow_position(x.R, self.geometry)

    def wrist(self, x: ArmState) -> Float[Array, 3]:
        return wrist_position(x.R, x.v[FLEXION], self.geometry)

    def heading(self, x: ArmState) -> Float[Array, ""]:
        return x.v[HEADING] if self.heading_bias else jnp.zeros((), x.v.dtype)


class EuclideanSpace(eqx.Module):
    """R^n with ordinary addition: for linear-Gaussian reductions and filterpy cross-checks."""

    n: int = eqx.field(static=True)

    @property
    def dim(self) -> int:
        return self.n

    def boxplus(self, x, delta):
        return x + delta

    def boxminus(self, x1, x0):
        return x1 - x0

    def constrain(self, x):
        return x
