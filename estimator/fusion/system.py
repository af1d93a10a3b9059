"""A ``System`` and its events from the arm and a tuple of sensors.

The arm's own blocks (``models.state.arm_space``: orientation, flexion and their rates, the heading
bias where a sensor needs it, since the arm's process moves it, and optionally the forearm's
deviation) come first, then each sensor's other state parts in the sensors' order, each part once
(by name). The
process is the arm's followed by the parts' own; the measurement models and the event kinds follow
the sensors' order, named by the sensors' names (``System.kind(name)``).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import numpy as np

from estimator.core.kalman import Events, System, merge_streams
from estimator.fusion.base import AbstractSensor, AbstractStatePart
from models.dynamics import AbstractProcess, JointProcess
from models.state import HEADING_BIAS, arm_space

__all__ = ["state_parts", "assemble", "sensor_events", "check_sensors"]


def check_sensors(sensors: Sequence[AbstractSensor]) -> None:
    """Sensors must be sensor objects with distinct names."""
    names = []
    for s in sensors:
        if not isinstance(s, AbstractSensor):
            raise TypeError(f"a sensor must be an estimator.fusion.AbstractSensor, got {type(s).__name__}")
        if not isinstance(getattr(s, "name", None), str) or not s.name:
            raise ValueError(
                f"sensor class {type(s).__name__} sets no name (a class attribute: name = '...')"
            )
        if s.name in names:
            raise ValueError(f"two sensors are named {s.name!r}: a sensor's name keys its stream")
        names.append(s.name)


def state_parts(sensors: Sequence[AbstractSensor]) -> tuple[AbstractStatePart, ...]:
    """The sensors' state parts in order, each once; two different parts of one name are refused."""
    out: dict[str, AbstractStatePart] = {}
    for sensor in sensors:
        for part in sensor.state_parts():
            held = out.setdefault(part.name, part)
            if held is not part and not eqx.tree_equal(held, part):
                raise ValueError(
                    f"sensor {sensor.name!r} needs the state part {part.name!r} with other settings"
                    " than an earlier sensor: give both the same part"
                )
    return tuple(out.values())


def assemble(
    inputs,
    sensors: Sequence[AbstractSensor],
    arm_process: AbstractProcess,
    forearm_deviation: bool = False,
    gate_probability: float = 0.999,
) -> System:
    """The system of the arm (flexion limits from ``inputs.geometry``, ``arm_process``, the
    forearm's deviation as a fifth degree of freedom) and ``sensors``, bound to the session."""
    check_sensors(sensors)
    for s in sensors:
        s.check(inputs)
    geom = inputs.geometry
    parts = state_parts(sensors)
    blocks = [b for p in parts for b in p.blocks()]
    # a part's block that the arm's process moves (the heading bias) keeps the arm's layout
    heading_bias = any(b.name == HEADING_BIAS for b in blocks)
    space = arm_space(
        (geom.flexion_min, geom.flexion_max),
        heading_bias=heading_bias,
        forearm_deviation=forearm_deviation,
        extra_blocks=tuple(b for b in blocks if b.name != HEADING_BIAS),
    )
    processes = [q for q in (p.process(inputs) for p in parts) if q is not None]
    process = JointProcess((arm_process, *processes)) if processes else arm_process
    models = tuple(s.measurement(inputs, gate_probability) for s in sensors)
    return System(space, process, models, tuple(s.name for s in sensors))


def sensor_events(inputs, sensors: Sequence[AbstractSensor]) -> tuple[Events, dict[str, np.ndarray]]:
    """The sensors' streams merged into one time-ordered event sequence (at equal times, in the
    sensors' order), and each sensor's event indices by name."""
    events, indices = merge_streams([s.stream(inputs) for s in sensors], inputs.imu_R.dtype)
    return events, {s.name: idx for s, idx in zip(sensors, indices, strict=True)}
