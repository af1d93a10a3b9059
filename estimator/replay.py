"""Fuse a session with a mode: the one entry point shared by the CLI, the demo and the examples."""

from __future__ import annotations

import time
from dataclasses import dataclass

import equinox as eqx
import numpy as np

from sensors.session import Session

from .inputs import prepare
from .metrics import compute_metrics
from .modes import FusionMode, get_mode
from .results import FusionResult

__all__ = ["Replay", "replay"]


@dataclass
class Replay:
    mode: FusionMode
    result: FusionResult
    metrics: dict


def replay(session: Session, mode: FusionMode | str, dtype=None) -> Replay:
    """Run ``mode`` (an instance or a registered name) over ``session``; metrics per the contract
    (error statistics when the session has ``truth.csv``). ``runtime_s`` includes compilation."""
    mode = get_mode(mode) if isinstance(mode, str) else mode
    inputs = prepare(session, dtype)
    start = time.perf_counter()
    result = mode.run(inputs)
    result.wrist.block_until_ready()
    runtime = time.perf_counter() - start
    # Report at the session's own frame times (exact, whatever dtype the mode computed in).
    result = eqx.tree_at(lambda r: r.t, result, np.asarray(session.require_camera()["t"]))
    # No estimate outside the IMU's time span (one IMU period of slack): extrapolating the
    # orientation there is a guess, not a measurement.
    imu_t = np.asarray(session.imu["t"], float)
    slack = float(np.median(np.diff(imu_t))) if len(imu_t) > 1 else 0.0
    t = np.asarray(result.t, float)
    outside = (t < imu_t[0] - slack) | (t > imu_t[-1] + slack)
    if outside.any():
        result = result.without_rows(outside, frames_outside_imu_span=int(outside.sum()))
    g = inputs.geometry
    metrics = compute_metrics(
        mode.name, result, session.truth, (float(g.flexion_min), float(g.flexion_max)), runtime
    )
    return Replay(mode, result, metrics)
