"""Fuse a session with a mode: the one entry point shared by the CLI, the demo and the examples."""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from estimator.app.runtime import replay_hook
from estimator.modes import FusionMode, get_mode

if TYPE_CHECKING:  # JAX is imported when a replay runs, not when the package is (fast start-up)
    from estimator.modes.results import FusionResult
    from sensors.session import Session

__all__ = ["Replay", "replay", "finish"]


@dataclass
class Replay:
    mode: FusionMode
    result: FusionResult
    metrics: dict


def replay(session: Session, mode: FusionMode | str, dtype=None) -> Replay:
    """Run ``mode`` (an instance or a registered name) over ``session``; metrics per the contract
    (error statistics when the session has ``truth.csv``). ``runtime_s`` includes compilation.

    It changes no process-wide state of its own accord: a program that called
    ``estimator.configure()`` (the command line does) has the memory maps relieved first
    (:func:`estimator.app.runtime.replay_hook`: JAX's compiled programs hold memory maps until the
    process's allowance runs out); otherwise a program that replays many sessions of different
    lengths calls :func:`estimator.app.runtime.relieve_memory_maps` between them."""
    from estimator.fusion.inputs import prepare

    mode = get_mode(mode) if isinstance(mode, str) else mode
    replay_hook()  # the application's configured policy (estimator.configure), if any
    inputs = prepare(session, dtype, sensors=mode.sensors_to_read())
    start = time.perf_counter()
    result = mode.run(inputs)
    result.wrist.block_until_ready()
    runtime = time.perf_counter() - start
    return finish(session, mode, result, inputs, runtime)


def finish(session: Session, mode: FusionMode, result: FusionResult, inputs, runtime: float) -> Replay:
    """A mode's raw result as the session's replay: reported at the session's own frame times
    (exact, whatever dtype the mode computed in; the capture times, i.e. the stamps less a
    calibrated ``setup.time_offset_s``), no estimate outside the IMU's time span, and the metrics.
    Shared by :func:`replay` and the batched replays."""
    import equinox as eqx

    from estimator.analysis.metrics import compute_metrics

    frame_t = np.asarray(session.require_camera()["t"], float) - session.setup["time_offset_s"]
    result = eqx.tree_at(lambda r: r.t, result, frame_t)
    # One IMU period of slack; beyond it, an orientation extrapolated past the last (or before the
    # first) IMU sample is a guess, not an estimate.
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
    frames = metrics.get("camera_reinitialized_frames")
    if frames is not None:  # the frames' times on the session's clock
        metrics["camera_reinitialized_t"] = [round(float(frame_t[k]), 4) for k in frames]
    camera = getattr(mode, "camera", None)  # a filter mode's camera model (geometric has none)
    if float(inputs.hand_cover) and camera is not None and camera.sees_hand_cover:
        metrics["hand_cover_m"] = round(float(inputs.hand_cover), 5)  # its point: the visible band's
    dropped = session.dropped_rows()
    if dropped:  # read with on_bad_rows="drop": what was skipped, per file
        metrics["dropped_rows"] = dropped
    return Replay(mode, result, metrics)
