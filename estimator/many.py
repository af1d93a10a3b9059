"""Batched replays: one mode over many sessions and many parameter settings with ``jax.vmap``.

Sessions of different lengths are padded to a common length with masked events (a padded event has
``dt = 0`` and no valid measurement, so it changes nothing) and the results are unpadded again. A grid
of settings is the product of sessions and settings; each job's models carry its own values, so the
whole grid runs as one vectorised computation (in chunks, for a progress bar and bounded memory).
"""

from __future__ import annotations

import dataclasses
import itertools
import os
import time
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, PyTree

from estimator.app.runtime import replay_hook
from estimator.core.kalman import (
    Events,
    FilterResult,
    System,
    bucket_length,
    init,
    pad_events,
    run_filter,
    scan_outputs,
    step,
)
from estimator.core.lanes import AbstractBatching, LanesBatching, from_last, to_last
from estimator.core.smoother import rts_smoother, window_posteriors
from estimator.core.stored import is_traced
from estimator.fusion.inputs import FusionInputs, prepare
from estimator.fusion.shoulder import hold_undetermined_shoulder
from estimator.modes import FusionMode, ModeParameterError, get_mode
from estimator.modes.filters import (
    ArmFilterMode,
    arm_system,
    camera_frame_result,
    frame_windows,
    initial_state,
    model_variance,
    session_events,
)
from estimator.replay import Replay, finish
from sensors.session import Session, Table

__all__ = [
    "replay_many",
    "parameter_grid",
    "stack_jobs",
    "StackedJobs",
    "stack_systems",
    "shared_schedule",
    "vmapped_filter",
    "split_run",
    "split_devices",
    "cpu_workers",
    "sweep_rows",
    "sweep_table",
]


def parameter_grid(ranges: Mapping[str, Sequence[float]]) -> list[dict]:
    """All combinations of the given parameter values, e.g. ``{"imu_noise_deg": [0.5, 1, 2]}``."""
    names = list(ranges)
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*(ranges[n] for n in names))]


def _stack(trees):
    try:
        return jax.tree_util.tree_map(_stack_leaves, *trees)
    except ValueError as exc:
        raise ModeParameterError(
            "these sessions or settings change the model's structure (e.g. image size, heading_bias) "
            f"and cannot be batched together: {exc}"
        ) from None


def _stack_leaves(*leaves):
    """One leaf of :func:`_stack`: arrays (not weakly typed) are stacked on the host and put on the
    device as one copy (``jnp.stack`` dispatches an operation per job: 4.8 s of a 1,000-session
    replay; ``jnp.asarray`` would compile a small program per shape), anything else (Python floats,
    weakly typed scalars, tracers) by ``jnp.stack``, which keeps their typing."""
    if not is_traced(leaves) and all(
        isinstance(a, np.ndarray | jax.Array) and not getattr(a, "weak_type", False) for a in leaves
    ):
        return jax.device_put(np.stack([np.asarray(a) for a in leaves]))
    return jnp.stack(leaves)


_JOBS = "jobs"  # the vmapped job axis (the filter's re-acquisition asks "does any job need it")


def shared_schedule(events: Events) -> bool:
    """Whether stacked jobs share one event schedule (the same measurement kind at every index), as
    a grid of settings over one session does, or sessions recorded at the same rates."""
    kind = np.asarray(events.kind)
    return bool(np.all(kind == kind[:1]))


def vmapped_filter(
    filt,
    systems,
    events,
    x0,
    P0,
    t0,
    shared_kind: bool = False,
    keep_predicted: bool = True,
    batching: AbstractBatching | None = None,
):
    """``run_filter`` over stacked jobs (leading job axis in and out).

    With ``shared_kind`` (see :func:`shared_schedule`) the kind sequence stays unbatched, so each
    step runs its own measurement update only: under vmap a ``switch`` on a batched index computes
    every branch. ``batching`` (an :class:`estimator.core.lanes.AbstractBatching`) runs the same filter
    step with the job axis as the minor axis of every array (``LanesBatching()``: the batch-last
    interpreter, the fastest on CPU, see ``armtrack bench --what many``); None: ``jax.vmap`` with the
    job axis first. All give the same results and derivatives."""
    if batching is not None:
        return _lanes_filter(
            filt, systems, events, x0, P0, t0, shared_kind, keep_predicted, batching=batching
        )
    event_axes = 0
    if shared_kind:
        events = Events(events.t, events.kind[0], events.z, events.valid)
        event_axes = Events(0, None, 0, 0)
    return eqx.filter_vmap(
        lambda s, e, x, P, t: run_filter(filt, s, e, x, P, t, keep_predicted, _JOBS),
        in_axes=(eqx.if_array(0), event_axes, 0, 0, 0),
        axis_name=_JOBS,
    )(systems, events, x0, P0, t0)


def _lanes_filter(
    filt, systems, events, x0, P0, t0, shared_kind, keep_predicted, job_last=False, batching=None
) -> FilterResult:
    """:func:`vmapped_filter` as a scan over events of one batch-last step (job axis minor). With
    ``job_last`` the results keep that layout (``[event, ..., job]``; log-likelihood ``[job]``),
    which saves moving every array for callers that pick jobs out (``Parts(axis=-1)``)."""
    size = events.t.shape[0]
    kind = events.kind[0] if shared_kind else to_last(events.kind)
    # [job, event, ...] -> [event, ..., job]: the scan runs over events, every array has the job last
    ev = Events(to_last(events.t), kind, to_last(events.z), to_last(events.valid))
    first = init(x0, P0, t0, len(systems.measurements))  # the carry's types and first values
    per_job = lambda a: jnp.broadcast_to(a[..., None], (*a.shape, size))  # noqa: E731
    carry = dataclasses.replace(
        first,
        mean=to_last(x0),
        covariance=to_last(jnp.asarray(P0)),
        **{f: per_job(getattr(first, f)) for f in ("streak", "noise_scale", "noise_count")},
    )
    batching = LanesBatching() if batching is None else batching
    one_step = batching.map_last(
        lambda s, c, e: step(filt, s, c, e, _JOBS),
        size,
        (True, True, Events(True, not shared_kind, True, True)),
        _JOBS,
    )
    sys_last = to_last(systems)

    def body(carry, e):
        carry, out = one_step(sys_last, carry, e)
        if not keep_predicted:
            out = dataclasses.replace(out, predicted_mean=None, predicted_covariance=None)
        return carry, out

    _, outputs = jax.lax.scan(body, carry, ev)
    res = scan_outputs(outputs, keep_predicted)
    return res if job_last else from_last(res)


BATCHINGS = ("vmap", "lanes")


@eqx.filter_jit
def _filter_many(filt, systems, events, x0, P0, t0, shared_kind=False, keep_predicted=True, lanes=False):
    """The vectorised filter of :func:`replay_many` and the benchmark: ``jax.vmap`` (job axis
    first), or with ``lanes`` the batch-last interpreter (results job-last)."""
    if lanes:
        return _lanes_filter(filt, systems, events, x0, P0, t0, shared_kind, keep_predicted, job_last=True)
    return vmapped_filter(filt, systems, events, x0, P0, t0, shared_kind, keep_predicted)


@eqx.filter_jit
def _smooth_many(filt, systems, events, results, job_last=False):
    """The RTS smoother over jobs, from :func:`_filter_many`'s results (``job_last``: the lanes')."""
    results = from_last(results) if job_last else results
    return eqx.filter_vmap(lambda s, e, r: rts_smoother(filt, s, e, r))(systems, events, results)


@eqx.filter_jit
def _lag_many(filt, systems, t, windows, steps, results, job_last=False):
    """Each job's frames given the IMU sample after each (:func:`estimator.modes.filters.frame_posteriors`),
    from :func:`_filter_many`'s results (``job_last``: the lanes')."""
    results = from_last(results) if job_last else results

    def one(system, t, windows, steps, r):
        return window_posteriors(filt, system, r.filtered_means, r.filtered_covariances, t, windows, steps)

    return eqx.filter_vmap(one)(systems, t, windows, steps, results)


def cpu_workers() -> int:
    """Threads for :func:`split_run`: the CPU cores this process may use (1 on other backends)."""
    if jax.default_backend() != "cpu":
        return 1
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def split_devices() -> list:
    """The local devices :func:`split_run` spreads its slices over: all of them where there are
    several (accelerators, or the CPU under XLA's ``--xla_force_host_platform_device_count``),
    else none (one device: the slices share it, in threads)."""
    devices = jax.local_devices()
    return devices if len(devices) > 1 else []


def split_run(fn, args, workers: int | None = None, extra: Parts | None = None, out_axis: int = 0) -> Parts:
    """``fn(*args)`` for a vmapped ``fn`` whose array leaves all lead with the job axis, run as
    ``workers`` equal slices in threads; the outputs stay per slice (:class:`Parts`). XLA:CPU runs one
    small-op vmapped scan on about one core; slices in threads use them all (docs/guide/offline.md:
    batched replays). Where there are several local devices (:func:`split_devices`), there is one slice
    per device by default and slice k runs on device k (the job axis split over the devices). The last
    job is repeated to make the slices equal, so that one compilation serves them all. With ``extra``
    (the :class:`Parts` of an earlier call on the same jobs), slice k gets extra's part k as a last
    argument. ``out_axis``: where ``fn``'s outputs hold the job axis (0, or -1 for job-last outputs, as
    :func:`replay_many`'s vectorised filter gives)."""
    n = jax.tree_util.tree_leaves(args)[0].shape[0]
    devices = split_devices()
    if extra is not None:
        workers, size = len(extra.parts), extra.size
    else:
        default = len(devices) if devices else cpu_workers()
        workers = min(default if workers is None else workers, n)
        size = -(-n // workers)

    def call(k):
        sliced = args if workers == 1 else _part_args(k, size, args)
        if devices:
            dev = devices[k % len(devices)]
            sliced = jax.tree_util.tree_map(
                lambda a: jax.device_put(a, dev) if eqx.is_array(a) else a, sliced
            )
        return fn(*sliced, *([] if extra is None else [extra.parts[k]]))

    parts = [call(0)] if workers == 1 else _in_threads(call, range(workers))
    return Parts(parts, size, n, out_axis)


def _in_threads(fn, items):
    items = list(items)
    with ThreadPoolExecutor(len(items)) as pool:
        return list(pool.map(lambda item: jax.block_until_ready(fn(item)), items))


def _part_args(k: int, size: int, args):
    """Slice ``k`` (of length ``size``) of every array leaf, the last job repeated past the end."""
    n = jax.tree_util.tree_leaves(args)[0].shape[0]
    idx = np.minimum(np.arange(k * size, (k + 1) * size), n - 1)
    return jax.tree_util.tree_map(lambda a: a[idx] if eqx.is_array(a) else a, args)


def _on_default_device(tree):
    """``tree``'s arrays on the default device (a no-op for those already there): the parts of a
    run split over several devices meet the session's own arrays there."""
    if not split_devices():
        return tree
    dev = jax.devices()[0]
    return jax.tree_util.tree_map(lambda a: jax.device_put(a, dev) if eqx.is_array(a) else a, tree)


@dataclasses.dataclass
class Parts:
    """Outputs of :func:`split_run` kept per slice: ``take(b)`` is job ``b``'s pytree, ``joined()``
    the whole batch as one pytree (a copy) with the job axis where the parts have it (``axis``)."""

    parts: list
    size: int
    n: int
    axis: int = 0
    _host: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

    def take(self, b: int):
        """Job ``b``'s pytree, its arrays on the default device. A part's arrays are read to the
        host once, job axis first, and each job's rows put back on the device as one copy
        (indexing each array on the device costs an operation per job and array); weakly typed
        arrays are indexed on the device, which keeps their typing."""
        k, p = b % self.size, b // self.size
        if p not in self._host:
            leaves, treedef = jax.tree_util.tree_flatten(self.parts[p])
            self._host[p] = treedef, leaves, [self._on_host(a) for a in leaves]
        treedef, leaves, host = self._host[p]
        pick = (lambda a: a[k]) if self.axis == 0 else (lambda a: a[..., k])
        rows = [
            jax.device_put(h[k]) if h is not None else _on_default_device(pick(a))
            for a, h in zip(leaves, host, strict=True)
        ]
        return jax.tree_util.tree_unflatten(treedef, rows)

    def _on_host(self, a):
        """``a`` on the host, job axis first; None for what is indexed on the device."""
        if not eqx.is_array(a) or getattr(a, "weak_type", False) or is_traced(a):
            return None
        return np.moveaxis(np.asarray(a), self.axis, 0)

    def joined(self):
        if len(self.parts) == 1:
            return self.parts[0]
        n = self.n

        def join(*a):
            out = jnp.concatenate(_on_default_device(list(a)), axis=self.axis)
            return out[:n] if self.axis == 0 else out[..., :n]

        return jax.tree_util.tree_map(join, *self.parts)


def stack_systems(systems, dtype):
    """Per-job systems stacked along a leading job axis, floating leaves in ``dtype``: the models'
    Python-float settings would stack as float64 under jax_enable_x64 (a single run sees them as
    weakly typed scalars)."""
    return jax.tree_util.tree_map(
        lambda a: a.astype(dtype) if eqx.is_array(a) and jnp.issubdtype(a.dtype, jnp.floating) else a,
        _stack(systems),
    )


class StackedJobs(eqx.Module):
    """Jobs (a session with a mode's settings each) ready for one vectorised filter: the per-job
    inputs (as the mode's filter sees them, :meth:`ArmFilterMode.arm_inputs`), systems and
    camera-frame event indices, and the stacked system, events (padded to one length) and initial
    states, job axis first (``size`` jobs where :func:`stack_jobs` was asked to fill)."""

    inputs: list
    systems: list
    camera_indices: list
    system: System
    events: Events
    x0: PyTree
    P0: Array
    t0: Array
    lag_windows: Array  # per stacked job, frame_windows' (one width and frame count for all)
    lag_steps: Array


def stack_jobs(jobs: list[tuple[FusionInputs, ArmFilterMode]], size: int | None = None) -> StackedJobs:
    """Per-job systems, events and initial states, padded to one length and stacked for vmap.
    ``size``: stack that many jobs, the last one repeated past ``len(jobs)`` (its host work done
    once); the per-job lists hold the given jobs only."""
    arm_inputs, systems, events, cam_idx, starts = [], [], [], [], []
    for inputs, mode in jobs:
        inputs = mode.arm_inputs(inputs)
        system = arm_system(inputs, mode)
        ev, ci = session_events(inputs, mode)
        arm_inputs.append(inputs)
        systems.append(system)
        events.append(ev)
        cam_idx.append(ci)
        starts.append(initial_state(inputs, system, mode))
    fill = max(0, (size or 0) - len(jobs))
    n = bucket_length(max(e.t.shape[0] for e in events))  # a few lengths: programs are shared
    padded = [pad_events(e, n) for e in events]
    ev = _stack(padded + padded[-1:] * fill)
    starts += starts[-1:] * fill
    x0, P0, t0 = (_stack([getattr(s, k) for s in starts]) for k in ("mean", "covariance", "time"))
    system = stack_systems(systems + systems[-1:] * fill, jobs[0][0].imu_R.dtype)
    # each frame given the IMU sample after it (frame_posteriors), for the causal modes
    lags = [frame_windows(np.asarray(e.t), ci, e.t.shape[0]) for e, ci in zip(events, cam_idx, strict=True)]
    lags += lags[-1:] * fill
    frames, width = (max(w.shape[k] for w, _ in lags) for k in (0, 1))  # one shape for all: edge-padded
    windows = np.stack(
        [np.pad(w, ((0, frames - w.shape[0]), (0, width - w.shape[1])), "edge") for w, _ in lags]
    )
    steps = np.stack([np.pad(k, (0, frames - len(k)), "edge") for _, k in lags])
    windows, steps = jax.device_put(windows), jax.device_put(steps)
    return StackedJobs(arm_inputs, systems, cam_idx, system, ev, x0, P0, t0, windows, steps)


def _run_filter_jobs(
    jobs: list[tuple[FusionInputs, ArmFilterMode]], lanes: bool = False, size: int | None = None
):
    """One vectorised filter (and smoother) run over ``size`` jobs (``jobs``, the last repeated:
    see :func:`stack_jobs`); returns the given jobs' FusionResults."""
    filt = jobs[0][1].filter_algorithm()
    st = stack_jobs(jobs, size)
    systems, cam_idx, sys, ev = st.systems, st.camera_indices, st.system, st.events
    x0, P0, t0 = st.x0, st.P0, st.t0
    shared = shared_schedule(ev)
    smoothed = jobs[0][1].smoothed
    res = split_run(
        lambda *a: _filter_many(filt, *a, shared, smoothed, lanes),
        (sys, ev, x0, P0, t0),
        out_axis=-1 if lanes else 0,
    )
    if smoothed:
        sm = split_run(lambda *a: _smooth_many(filt, *a, lanes), (sys, ev), extra=res)
    else:
        # one call over every job (in split_run's threads both slices' calls hung, the CPU idle)
        n = ev.t.shape[0]
        lag = Parts([_lag_many(filt, sys, ev.t, st.lag_windows, st.lag_steps, res.joined(), lanes)], n, n)
    out = []
    for b, ((_, mode), inputs, system, ci) in enumerate(zip(jobs, st.inputs, systems, cam_idx, strict=True)):
        r = res.take(b)
        if smoothed:
            s_b = sm.take(b)
            means, covs = s_b.smoothed_means, s_b.smoothed_covariances
            index = ci
        else:  # as the causal mode's own run: each frame given the IMU sample after it
            (means, covs), index = lag.take(b), np.arange(len(ci))
        diag = mode.diagnostics(r, ci)
        result = camera_frame_result(inputs, system, means, covs, index, diag, model_variance(mode, system))
        out.append(hold_undetermined_shoulder(mode, inputs, result))  # as the mode's own run does
    return out


def replay_many(
    sessions: Sequence[Session],
    mode: FusionMode | str,
    params: Sequence[Mapping] | None = None,
    dtype=None,
    chunk_size: int = 64,
    progress=None,
    fill_chunks: bool = False,
    batching: str = "vmap",
) -> list[list[Replay]]:
    """Run ``mode`` over every session and every setting in ``params`` (a list of parameter dicts;
    default: the mode as given). Returns ``results[session][setting]`` as :class:`Replay` objects.

    Filter modes (``ekf``, ``ukf``, ``rts``) run vectorised with ``jax.vmap``, ``chunk_size`` jobs
    at a time (each chunk padded to the same shape, so one compilation serves them all); other modes
    run one session at a time. ``progress`` is an optional callable ``progress(done, total)``.
    ``fill_chunks`` pads every chunk to ``chunk_size`` jobs (repeating its last), also a single
    short one: then every call with that chunk size runs the same compiled program (what an
    archive's chunks want); by default a batch smaller than one chunk runs as it is.
    ``batching``: ``"vmap"`` (``jax.vmap``, the default) or ``"lanes"`` (the batch-last interpreter
    of :mod:`estimator.core.lanes`: experimental, faster on CPU, tested on the JAX versions it
    declares; ``armtrack bench --what many`` measures both).
    """
    if batching not in BATCHINGS:
        raise ValueError(f"batching {batching!r}: expected one of {', '.join(BATCHINGS)}")
    replay_hook()  # the application's configured policy (estimator.configure), if any
    mode = get_mode(mode) if isinstance(mode, str) else mode
    settings = [dict(p) for p in params] if params else [{}]
    modes = [mode.with_params(**p) for p in settings]
    to_read = tuple({id(x): x for m in modes for x in m.sensors_to_read()}.values())
    inputs = [prepare(s, dtype, sensors=to_read) for s in sessions]
    jobs = [(i, j) for i in range(len(sessions)) for j in range(len(modes))]
    results: dict[tuple[int, int], Replay] = {}
    # the vectorised filter holds one branch (a two-branch filter runs session by session), and
    # starts from the device's orientation (imu_model=raw picks its start per session on the host)
    batched = (
        isinstance(mode, ArmFilterMode)
        and mode.vectorised
        and all(m.branches == 1 and m.imu_model != "raw" for m in modes)
        # one program for the chunk: the noise adaptation is on in all settings or in none
        and len({m.camera.adaptation.enabled for m in modes}) == 1
    )
    step = chunk_size if batched else 1
    for start in range(0, len(jobs), step):
        chunk = jobs[start : start + step]
        t0 = time.perf_counter()
        if batched:
            fill = len(jobs) > step or fill_chunks
            fused = _run_filter_jobs(
                [(inputs[i], modes[j]) for i, j in chunk], batching == "lanes", step if fill else None
            )
        else:
            fused = [modes[j].run(inputs[i]) for i, j in chunk]
        runtime = (time.perf_counter() - t0) / len(chunk)
        for (i, j), res in zip(chunk, fused, strict=True):
            rep = finish(sessions[i], modes[j], res, inputs[i], runtime)
            rep.metrics["params"] = settings[j]
            results[i, j] = rep
        if progress is not None:
            progress(min(start + step, len(jobs)), len(jobs))
    return [[results[i, j] for j in range(len(modes))] for i in range(len(sessions))]


def sweep_rows(names: Sequence[str], results: list[list[Replay]]) -> list[dict]:
    """One row per session and setting of :func:`replay_many`'s results: the session's name, the
    setting's values, elbow/wrist mean, p95 and max errors (cm; None without truth), frames,
    camera frames rejected and the log-likelihood (filter modes)."""
    rows = []
    for name, per_setting in zip(names, results, strict=True):
        for rep in per_setting:
            m = rep.metrics
            row = {"session": name, **m["params"]}
            for joint in ("elbow", "wrist"):
                for key in ("mean_cm", "p95_cm", "max_cm"):
                    row[f"{joint}_{key}"] = m.get(joint, {}).get(key)
            row["frames"] = m["frames"]
            row["camera_rejected"] = m.get("camera_rejected")
            row["log_likelihood"] = m.get("log_likelihood")
            rows.append(row)
    return rows


def sweep_table(rows: list[dict]) -> Table:
    """:func:`sweep_rows` as a table (``session`` text, the rest numbers, NaN for None)."""
    columns = list(rows[0])
    numeric = {c: np.array([np.nan if r[c] is None else float(r[c]) for r in rows]) for c in columns[1:]}
    return Table(numeric, {"session": [r["session"] for r in rows]}, columns)
