"""The free shoulder: the joint's position, velocity and acceleration in the state (m, m/s, m/s²,
frame S), a state part shared by the sensors that move it (the accelerometer at the joint, the
shoulder target)."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp

from estimator.fusion.base import AbstractStatePart
from models.inertial import MeanRevertingTranslation
from models.state import SHOULDER_ACCELERATION, SHOULDER_POSITION, SHOULDER_VELOCITY, VectorBlock

__all__ = ["ShoulderMotion"]

SHOULDER_BLOCKS = (SHOULDER_POSITION, SHOULDER_VELOCITY, SHOULDER_ACCELERATION)


class ShoulderMotion(AbstractStatePart):
    """The shoulder joint held near its rest point by ``process`` (a mean-reverting translation),
    its spread along the camera's optical axis held to ``depth_std_m``: one camera sees the
    shoulder's depth only through the arm's apparent size, which a heading error changes as well.
    The prior is the process's stationary spread."""

    name = "shoulder_motion"
    process_model: MeanRevertingTranslation = MeanRevertingTranslation(
        position_std=0.03, hold_time_constant=1.5, acceleration_time_constant=0.1, blocks=SHOULDER_BLOCKS
    )
    depth_std_m: float = 0.01

    def blocks(self):
        return tuple(VectorBlock(b, 3) for b in SHOULDER_BLOCKS)

    def process(self, inputs) -> MeanRevertingTranslation:
        p = self.process_model
        n = jnp.asarray(inputs.camera.R)[2]  # the optical axis in S
        k2 = (jnp.asarray(self.depth_std_m) / jnp.asarray(p.position_std)) ** 2
        shape = jnp.eye(3, dtype=n.dtype) - (1.0 - k2) * jnp.outer(n, n)
        return eqx.tree_at(lambda q: q.shape, p, shape.astype(n.dtype), is_leaf=lambda v: v is None)

    def prior_covariance(self, inputs, space, P0):
        shape = self.process(inputs).shape
        stds = self.process_model.stationary_std(P0.dtype)
        for block, std in zip(SHOULDER_BLOCKS, stds, strict=True):
            i = space.index(block)
            P0 = P0.at[i, i].set(std**2 * shape)
        return P0
