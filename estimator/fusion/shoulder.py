"""The free shoulder: the joint's position, velocity and acceleration in the state (m, m/s, m/s²,
frame S), a state part shared by the sensors that move it (the accelerometer at the joint,
:mod:`estimator.fusion.accelerometer`, and the shoulder target here: a second colour target on the
shoulder, camera.csv's ``shoulder_u,shoulder_v``, seen by the same camera, which places the moving
joint across the camera's ray). With its registration in :mod:`estimator.fusion.presets` this file
is the whole of the free shoulder above the models."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from estimator.core.kalman import Stream
from estimator.errors import ModeParameterError
from estimator.fusion.base import AbstractSensor, AbstractStatePart, SensorStream, with_gate
from estimator.settings import Parameter, choose
from models.dynamics import RandomWalk
from models.inertial import MeanRevertingTranslation
from models.measurements import ShoulderPixel
from models.state import (
    SHOULDER_ACCELERATION,
    SHOULDER_ACCELERATION_BIAS,
    SHOULDER_POSITION,
    SHOULDER_VELOCITY,
    VectorBlock,
)

__all__ = [
    "ShoulderMotion",
    "AccelerationBias",
    "ShoulderTargetSensor",
    "FreeShoulderSettings",
    "SHOULDERS",
    "free_shoulder_sensors",
    "wrist_camera",
    "accelerometer_at_joint",
    "shoulder_determination",
    "hold_undetermined_shoulder",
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


class AccelerationBias(AbstractStatePart):
    """What the accelerometer at the shoulder joint reads beyond the joint's acceleration, in S
    (m/s²): a tilt error of the arm's orientation times g (0.05° is 0.009 m/s²), the sensor's own
    bias, the lever arm's error. A random walk of ``q`` ((m/s²)²/s) from a prior of ``prior_std``
    (m/s²) on each axis. Without it the shoulder's spring reads a lasting 0.01 m/s² as the joint
    held 2 cm from its rest point (``p = -a τ²`` at ``τ`` 1.5 s); with it, a slow error is the bias's
    and the accelerometer moves the shoulder only as fast as the bias cannot."""

    name = "shoulder_acceleration_bias"
    q: float = 1e-4
    prior_std: float = 0.05

    def blocks(self):
        return (VectorBlock(SHOULDER_ACCELERATION_BIAS, 3),)

    def process(self, inputs):
        return RandomWalk(SHOULDER_ACCELERATION_BIAS, q=self.q)

    def prior_sigma(self, inputs):
        return {SHOULDER_ACCELERATION_BIAS: self.prior_std}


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
        model = eqx.tree_at(
            lambda m: (m.camera, m.geometry),
            self.model,
            (inputs.camera, inputs.geometry),
            is_leaf=lambda v: v is None,
        )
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
        "shoulder_acc_bias_std": Parameter(
            "shoulder_acc_bias",
            lambda b: b.prior_std,
            doc="m/s² (the accelerometer's slow error at the joint, in S; 0: none)",
        ),
        "shoulder_acc_bias_q": Parameter("shoulder_acc_bias", lambda b: b.q, doc="(m/s²)²/s"),
        "shoulder_determined": Parameter(
            "shoulder_determined",
            doc="the free shoulder's least determination (1 - its posterior's variance over its prior's)"
            " for a frame to keep it; below, the fixed shoulder's estimate (0: always the free one)",
        ),
        "shoulder_from_wrist": Parameter(
            "shoulder_from_wrist",
            to_model=lambda v, _: bool(v),
            doc="the wristband's pixel moves the free shoulder too (off: only the accelerometer and the"
            " shoulder target do)",
        ),
    }

    # "free": the shoulder joint moves (position, velocity, acceleration in the state), held near
    # its rest point by shoulder_process and driven by the accelerometer moved to the joint and the
    # shoulder target, where the session has them
    shoulder: str = "fixed"
    shoulder_process: MeanRevertingTranslation = SHOULDER_PROCESS
    shoulder_target: ShoulderPixel = ShoulderPixel()
    shoulder_depth_std_m: float = 0.01  # the shoulder's spread along the camera's optical axis
    # the wristband's pixel cannot tell the shoulder's shift from the forearm's model error and the
    # heading: off, its updates hold the shoulder's blocks (a Schmidt "consider" part: their
    # uncertainty counts, their estimate is not moved), which only its own sensors move
    shoulder_from_wrist: bool = False
    shoulder_acc_bias: AccelerationBias = AccelerationBias()
    # do no harm: a frame whose shoulder the data determined less than this (1 - posterior variance
    # over prior variance of its position) takes the fixed shoulder's estimate
    shoulder_determined: float = 0.5

    def check_settings(self) -> None:
        if self.shoulder not in SHOULDERS:
            raise ValueError(f"shoulder must be one of {', '.join(SHOULDERS)}, got {self.shoulder!r}")
        if not 0.0 <= float(self.shoulder_determined) <= 1.0:
            raise ValueError(f"shoulder_determined must be from 0 to 1, got {self.shoulder_determined!r}")


def accelerometer_at_joint(mode, model, motion):
    """The accelerometer's model and the bias part it reads, for a mode: with a free shoulder
    (``motion``) and ``shoulder_acc_bias_std`` above 0 the model reads the bias block; else
    ``(model, None)``."""
    bias = mode.shoulder_acc_bias
    if motion is None or not bias.prior_std > 0:
        return model, None
    return dataclasses.replace(model, bias_block=SHOULDER_ACCELERATION_BIAS), bias


def wrist_camera(mode):
    """The wristband's camera model in ``mode``: with a free shoulder and ``shoulder_from_wrist``
    off, ``mode.camera`` holding the shoulder's blocks (gain fraction 0,
    ``estimator.core.kalman.held_gain``)."""
    camera = mode.camera
    if mode.shoulder != "free" or mode.shoulder_from_wrist:
        return camera
    held = {**dict(camera.gain_fractions), **dict.fromkeys(SHOULDER_BLOCKS, 0.0)}
    return dataclasses.replace(camera, gain_fractions=tuple(held.items()))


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


def shoulder_determination(mode, result) -> np.ndarray | None:
    """Per camera frame, how much the free shoulder's posterior has shrunk below its prior: ``1 -
    tr(P) / tr(P∞)`` of its position (0: the data told nothing, 1: known exactly); None where the
    shoulder is fixed."""
    if result.shoulder_cov is None:
        return None
    std, depth = float(mode.shoulder_process.position_std), float(mode.shoulder_depth_std_m)
    prior = 2.0 * std**2 + depth**2  # the stationary spread: std across the view, depth along it
    return 1.0 - np.trace(np.asarray(result.shoulder_cov, float), axis1=1, axis2=2) / prior


def hold_undetermined_shoulder(mode, inputs, result):
    """Do no harm: where a free shoulder's determination (:func:`shoulder_determination`) is below
    ``mode.shoulder_determined``, the frames take the fixed shoulder's estimate (the same mode with
    ``shoulder="fixed"``): the data could not tell the shoulder's motion there, and a shoulder that
    moves anyway takes up the other sensors' errors. ``diagnostics`` gains
    ``shoulder_determined_frames`` (of ``shoulder_frames``)."""
    d = shoulder_determination(mode, result)
    if d is None:
        return result
    determined = d >= float(mode.shoulder_determined)
    diagnostics = {
        **result.diagnostics,
        "shoulder_frames": int(d.size),
        "shoulder_determined_frames": int(determined.sum()),
        "shoulder_determination_median": round(float(np.median(d)), 3) if d.size else None,
    }
    if determined.all():
        return dataclasses.replace(result, diagnostics=diagnostics)
    fixed = dataclasses.replace(mode, shoulder="fixed").run(inputs)
    out = {}
    for name in ("elbow", "wrist", "R", "flexion", "elbow_std", "wrist_std", "elbow_cov", "wrist_cov"):
        free_rows, fixed_rows = getattr(result, name), getattr(fixed, name)
        if free_rows is None or fixed_rows is None:
            continue
        keep = determined.reshape((-1,) + (1,) * (np.ndim(free_rows) - 1))
        out[name] = jax.device_put(np.where(keep, np.asarray(free_rows), np.asarray(fixed_rows)))
    from estimator.fusion.inputs import joint_of

    # the fixed shoulder's joint: where its elbow and upper arm put it (the shoulder's rhythm)
    held = joint_of(inputs.geometry, fixed.elbow, fixed.R)
    free = np.asarray(result.shoulder)
    shoulder = jax.device_put(np.where(determined[:, None], free, held).astype(free.dtype))
    # the counts of the run whose estimates the frames hold (the fixed one's where none is the free one's)
    counts = fixed.diagnostics if not determined.any() else result.diagnostics
    counts = {**counts, **{k: v for k, v in diagnostics.items() if k.startswith("shoulder_")}}
    return dataclasses.replace(result, **out, shoulder=shoulder, diagnostics=counts)
