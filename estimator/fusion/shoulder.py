"""The free shoulder: the joint's position, velocity and acceleration in the state (m, m/s, m/s²,
frame S), a state part shared by the sensors that move it (the accelerometer at the joint,
:mod:`estimator.fusion.accelerometer`, and the shoulder target here: a second colour target on the
shoulder, camera.csv's ``shoulder_u,shoulder_v``, seen by the same camera, which places the moving
joint across the camera's ray). With its registration in :mod:`estimator.fusion.presets` this file
is the whole of the free shoulder above the models."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from estimator.core.kalman import Stream
from estimator.errors import ModeParameterError
from estimator.fusion.base import AbstractSensor, AbstractStatePart, SensorStream, with_gate
from estimator.settings import Parameter, choose
from models.inertial import MeanRevertingTranslation
from models.measurements import ShoulderPixel
from models.state import SHOULDER_ACCELERATION, SHOULDER_POSITION, SHOULDER_VELOCITY, VectorBlock

__all__ = [
    "ShoulderMotion",
    "ShoulderTargetSensor",
    "FreeShoulderSettings",
    "SHOULDERS",
    "free_shoulder_sensors",
]

SHOULDERS = ("fixed", "free")

SHOULDER_BLOCKS = (SHOULDER_POSITION, SHOULDER_VELOCITY, SHOULDER_ACCELERATION)
SHOULDER_PROCESS = MeanRevertingTranslation(
    position_std=0.03, hold_time_constant=1.5, acceleration_time_constant=0.1, blocks=SHOULDER_BLOCKS
)


class ShoulderMotion(AbstractStatePart):
    """The shoulder joint held near its rest point by ``process`` (a mean-reverting translation),
    its spread along the camera's optical axis held to ``depth_std_m``: one camera sees the
    shoulder's depth only through the arm's apparent size, which a heading error changes as well.
    The prior is the process's stationary spread."""

    name = "shoulder_motion"
    process_model: MeanRevertingTranslation = SHOULDER_PROCESS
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


class ShoulderTargetSensor(AbstractSensor):
    """The shoulder target's pixel (px) at the camera's frame times, through ``model``
    (``ShoulderPixel``: the state's shoulder joint projected); empty cells are frames where it was
    not seen. The shoulder joint moves by ``motion``."""

    name = "shoulder_target"
    model: ShoulderPixel = ShoulderPixel()
    motion: ShoulderMotion = ShoulderMotion()

    def columns(self):
        return "camera.csv's columns shoulder_u,shoulder_v (px)"

    def read(self, session, context):
        cam = session.require_camera()
        if "shoulder_u" not in cam:
            return None
        uv = np.asarray(cam.stack("shoulder_u", "shoulder_v"), context.dtype)
        return SensorStream.from_host(
            context.camera_times(session), uv, ~np.isnan(uv).any(axis=1), context.dtype
        )

    def stream(self, inputs):
        s = self.recorded(inputs)
        K = np.asarray(inputs.camera.K)
        return Stream(s.t, np.nan_to_num(np.asarray(s.z)), K[:2, 2], s.valid)

    def measurement(self, inputs, gate_probability):
        model = eqx.tree_at(lambda m: m.camera, self.model, inputs.camera, is_leaf=lambda v: v is None)
        return with_gate(model, gate_probability)

    def state_parts(self):
        return (self.motion,)


@dataclass(frozen=True)
class FreeShoulderSettings:
    """The free shoulder's settings in an arm filter mode (``ArmFilterMode`` holds them through
    ``estimator.fusion.presets.SensorSettings``); by name, :attr:`PARAMETERS`."""

    PARAMETERS: ClassVar[dict[str, Parameter]] = {
        "shoulder": Parameter(
            "shoulder", to_model=lambda v, _: choose("shoulder", v, {k: k for k in SHOULDERS})
        ),
        "shoulder_std_m": Parameter("shoulder_process", lambda p: p.position_std, doc="m"),
        "shoulder_hold_s": Parameter("shoulder_process", lambda p: p.hold_time_constant, doc="s"),
        "shoulder_depth_std_m": Parameter("shoulder_depth_std_m", doc="m"),
        "shoulder_pixel_noise_px": Parameter("shoulder_target", lambda m: m.noise.sigma, doc="px"),
    }

    # "free": the shoulder joint moves (position, velocity, acceleration in the state), held near
    # its rest point by shoulder_process and driven by the accelerometer moved to the joint and the
    # shoulder target, where the session has them
    shoulder: str = "fixed"
    shoulder_process: MeanRevertingTranslation = SHOULDER_PROCESS
    shoulder_target: ShoulderPixel = ShoulderPixel()
    shoulder_depth_std_m: float = 0.01  # the shoulder's spread along the camera's optical axis

    def check_settings(self) -> None:
        if self.shoulder not in SHOULDERS:
            raise ValueError(f"shoulder must be one of {', '.join(SHOULDERS)}, got {self.shoulder!r}")


def free_shoulder_sensors(mode, streams) -> tuple[ShoulderMotion | None, tuple[AbstractSensor, ...]]:
    """With ``shoulder="free"``: the shoulder's motion (for the accelerometer, which moves it too)
    and the shoulder target where the session has it; else ``(None, ())``. A free shoulder with
    neither the accelerometer nor the target is a :class:`ModeParameterError`."""
    if mode.shoulder != "free":
        return None, ()
    if "accelerometer" not in streams and "shoulder_target" not in streams:
        raise ModeParameterError(
            "shoulder=free needs the accelerometer (imu.csv columns acc_x,acc_y,acc_z in m/s² and"
            " gyr_x,gyr_y,gyr_z in rad/s) or a shoulder target (camera.csv columns shoulder_u,shoulder_v)"
        )
    motion = ShoulderMotion(mode.shoulder_process, mode.shoulder_depth_std_m)
    target = (ShoulderTargetSensor(mode.shoulder_target, motion),) if "shoulder_target" in streams else ()
    return motion, target
