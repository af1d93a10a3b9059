"""Benchmarks (``armtrack bench``): timings belong here, never in the tests.

- ``many``: ``ekf`` over many 20 s sessions at once with ``replay_many``'s vectorised filter, in
  filter steps (events) per second, against filterpy's ExtendedKalmanFilter on the same models run
  one session after another.

Numbers depend on the machine: quote them with its description (``platform.processor()``, cores).
"""

from __future__ import annotations

import os
import platform
import time

import jax
import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from models import so3
from sensors.simulate import simulate

from .filterpy_bridge import arm_to_vector, filterpy_callables
from .filters import CAMERA, arm_system, initial_state, session_events
from .inputs import prepare
from .many import _filter_many, _pad_events, _stack
from .modes import get_mode

__all__ = ["bench_many", "machine"]


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, jax {jax.__version__} on {jax.default_backend()}"


def _timed(fn, repeats=1):
    times = []
    out = None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return out, float(np.median(times))


def _filterpy_steps_per_second(session, n_sessions=2) -> float:
    inputs = prepare(session)
    mode = get_mode("ekf", heading_bias=False, gate_probability=1.0)
    system = arm_system(inputs, mode)
    events, _ = session_events(inputs)
    imu_model, cam_model = system.measurements
    fp_imu = filterpy_callables(system, imu_model, np.eye(3) * imu_model.sigma**2)
    fp_cam = filterpy_callables(system, cam_model, np.eye(2) * cam_model.sigma_px**2)
    kinds, ts = np.asarray(events.kind), np.asarray(events.t)
    z_imu = np.asarray(so3.log(events.z[0]))
    z_cam = np.asarray(events.z[1])
    x0, P0, t0 = initial_state(inputs, system, mode)

    def one():
        ekf = ExtendedKalmanFilter(8, 2)
        ekf.x, ekf.P, t_prev = np.asarray(arm_to_vector(x0)), np.asarray(P0), float(t0)
        for k in range(len(ts)):
            dt = ts[k] - t_prev
            ekf.F, ekf.Q = fp_imu.F(ekf.x, dt), fp_imu.Q(dt)
            ekf.x = fp_imu.fx(ekf.x, dt)
            ekf.P = ekf.F @ ekf.P @ ekf.F.T + ekf.Q
            if kinds[k] == CAMERA:
                ekf.update(z_cam[k], fp_cam.HJacobian, fp_cam.hx, R=fp_cam.R)
            else:
                ekf.update(z_imu[k], fp_imu.HJacobian, fp_imu.hx, R=fp_imu.R, residual=fp_imu.residual_z)
            t_prev = ts[k]

    one()  # compile the callables
    _, t = _timed(lambda: [one() for _ in range(n_sessions)])
    return n_sessions * len(ts) / t


def bench_many(n_sessions=256, log=print) -> dict:
    """Vectorised ekf throughput over ``n_sessions`` 20 s sessions, and filterpy's for reference."""
    base = [
        simulate(seed=k, exercise=("reach", "mixed", "abduction", "elbow_flexion")[k % 4], video=False)
        for k in range(8)
    ]
    mode = get_mode("ekf")
    inputs = [prepare(base[k % len(base)].session) for k in range(n_sessions)]
    systems, events, starts = [], [], []
    for inp in inputs:
        s = arm_system(inp, mode)
        systems.append(s)
        events.append(session_events(inp)[0])
        starts.append(initial_state(inp, s, mode))
    n = max(e.t.shape[0] for e in events)
    ev = _stack([_pad_events(e, n) for e in events])
    sy = _stack(systems)
    x0, P0, t0 = (_stack([st[k] for st in starts]) for k in range(3))
    filt = mode.filter_algorithm()
    run = lambda: jax.block_until_ready(_filter_many(filt, sy, ev, x0, P0, t0))  # noqa: E731
    _, compile_s = _timed(run)
    _, warm = _timed(run, repeats=3)
    steps = n_sessions * n
    ours = steps / warm
    log(
        f"ekf x {n_sessions} sessions of 20 s ({steps} filter steps): {warm:.2f} s after compilation "
        f"(first call {compile_s:.1f} s) = {ours:,.0f} steps/s"
    )
    theirs = _filterpy_steps_per_second(base[0].session)
    log(
        f"filterpy ExtendedKalmanFilter, same models, one session after another: {theirs:,.0f} steps/s "
        f"-> vectorised JAX is {ours / theirs:.0f}x"
    )
    return {
        "sessions": n_sessions,
        "steps": steps,
        "warm_s": warm,
        "compile_s": compile_s,
        "steps_per_s": ours,
        "filterpy_steps_per_s": theirs,
        "speedup": ours / theirs,
    }
