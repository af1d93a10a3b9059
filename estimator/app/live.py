"""Live fusion: the online filter at sensor rate.

The IMU and the camera are read on their own threads (:func:`sensors.record.record` runs them, and
writes the session folder as it goes when a folder is given). Camera frames are tracked with
CAMSHIFT on the camera thread. Both streams feed one time-ordered queue: an event is released to
the filter once no earlier event can still arrive from the other stream (the camera's watermark is
the time of the frame being tracked, or the clock when it is idle; the IMU's is its last sample),
so the filter sees exactly the order a replay of the recorded session sees.

The filter starts like a replay does: at the first IMU sample, with the elbow flexion of the first
camera frame that the paper's geometric method resolves (the events until then are buffered and
then run through). Each event is one call of the compiled online ``step``; each camera frame gives
one output row in the ``EST.csv`` layout plus ``latency_ms`` (sensor timestamp to estimate),
written once the first event after the frame's time (the IMU sample after it, which the queue
holds already when it releases the frame) has run: the row is the frame's posterior given it, as a
replay's (``estimator.modes.filters.frame_posteriors``; with two branches the leader's, its own
posterior at the frame where the lead changes hypotheses before that event). A frame's samples
(the wristband's and the mode's extra sensors') are queued together (:meth:`LiveFusion.push_frame`)
and run together.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import heapq
import io
import math
import sys
import threading
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from estimator.app.emulated import emulated_samples as emulated_samples  # (live.emulated_samples)
from estimator.app.latency import LatencyReport
from estimator.core.branches import BranchSettings, branch_step, init_pair
from estimator.core.kalman import Events, init, step
from estimator.core.smoother import lagged_posteriors, window_width
from estimator.fusion.base import SensorStream
from estimator.fusion.geometric import ARC_TOLERANCE, EPSILON, geometric_fusion
from estimator.fusion.inputs import FusionInputs, _euler_to_matrix, hand_cover_for  # replay's conversion
from estimator.fusion.reach import DEFAULT_MARGIN_M, ReachRegion
from estimator.fusion.start import initial_flexion
from estimator.modes.filters import (
    ArmFilterMode,
    ModelError,
    _positions_and_covariances,
    arm_system,
    initial_state,
    model_variance,
)
from models import so3
from models.arm import ArmGeometry
from models.camera import PinholeCamera, camera_center
from models.state import FLEXION, ORIENTATION
from sensors.session import SessionClock

__all__ = ["LiveFusion", "LatencyReport"]

# the live filter's event kinds: the device's orientation and the wristband (the mode's extra
# sensors follow: LiveFusion.kinds)
IMU, CAMERA = 0, 1
EST_COLUMNS = ",".join(
    ["t", "elbow_x", "elbow_y", "elbow_z", "wrist_x", "wrist_y", "wrist_z", "roll", "pitch", "yaw"]
    + ["elbow_flexion", "wrist_std", "elbow_std", "latency_ms"]
)


def _row(system, geometry, x, P, model_var, centre):
    """An output row of the posterior ``(x, P)``: elbow, wrist, R, flexion, wrist and elbow std
    (with the mode's model error, ``estimator.modes.filters.ModelError``, carried along the ray from
    the camera's centre ``centre`` as a replay reports them)."""
    one = jax.tree_util.tree_map(lambda a: a[None], x)
    (elbow, wrist, _, _, elbow_std, wrist_std), _ = _positions_and_covariances(
        system.space, geometry, one, P[None], jnp.zeros(1, jnp.int32), model_var, centre
    )
    rpy = jnp.degrees(so3.matrix_to_euler_zyx(x[ORIENTATION]))
    flexion = jnp.degrees(x[FLEXION])[None]
    return jnp.concatenate([elbow[0], wrist[0], rpy, flexion, wrist_std[:1], elbow_std[:1]])


@eqx.filter_jit
def _lagged_row(filt, system, geometry, means, covs, t, steps, model_var, centre):
    """The row of a frame's posterior given the window's events up to the ``steps``-th (the
    frame's first; :func:`estimator.core.smoother.lagged_posteriors`, as a replay makes it)."""
    width = covs.shape[0]
    windows = jnp.minimum(jnp.arange(width), steps)[None]
    x, P = lagged_posteriors(filt, system, means, covs, t, windows, steps[None])
    return _row(system, geometry, jax.tree_util.tree_map(lambda a: a[0], x), P[0], model_var, centre)


@eqx.filter_jit
def _live_step(filt, system, carry, event, branches: BranchSettings | None):
    """One online step: the new carry, the posterior ``(x, P)`` that a frame's row is made from
    (:func:`_lagged_row`; with ``branches`` the carry is the two-hypothesis filter's and the
    posterior the leader's) and whether the leader changed hypotheses at the event."""
    if branches is None:
        new, _ = step(filt, system, carry, event)
        lead, swapped = new, jnp.asarray(False)
    else:
        new, lead, swapped = branch_step(filt, system, carry, event, CAMERA, branches)
    return new, (lead.mean, lead.covariance), swapped


class LiveFusion:
    """Consumes ``(kind, t, value)`` samples from the sensor threads, writes estimate rows."""

    def __init__(
        self,
        mode: ArmFilterMode,
        geometry: ArmGeometry,
        camera: PinholeCamera,
        reference_to_shoulder: np.ndarray,
        out: io.TextIOBase,
        clock: Callable[[], float],
        dtype=None,
        mounting: np.ndarray | None = None,
        time_offset: float = 0.0,
        band_offset: float = 0.0,
        hand_cover: float | None = None,
    ):
        self.mode, self.geometry, self.camera = mode, geometry, camera
        self.ref = np.asarray(reference_to_shoulder, float)
        # a calibrated set-up (session.json's setup block, as prepare applies it): the sensor's
        # mounting out of the orientations, the camera's clock offset out of its stamps
        self.unmount = np.eye(3) if mounting is None else np.asarray(mounting, float).T
        self.time_offset, self.band_offset = float(time_offset), float(band_offset)
        # m, the set-up's hand cover; None: by the pixels' source, TRACKED_HAND_COVER_M once
        # run_live says they are a tracker's (the centroid of the band's visible part), else 0
        self.hand_cover = None if hand_cover is None else float(hand_cover)
        self.tracked_pixels = False
        self.out = out
        self.clock = clock
        self.dtype = dtype or jnp.zeros(()).dtype  # float64 with jax_enable_x64, else float32
        self.filt = mode.filter_algorithm()
        self._model_var = ModelError()  # the mode's model error, once the system is built
        self._centre = camera_center(camera)  # the camera's centre (m, S): the wrist's ray starts there
        # event kinds: the device's orientation, the wristband, then the mode's extra sensors, whose
        # samples are pushed by name with the camera's stamps (push("elbow_marker", t, (u, v)))
        self.extra = tuple(mode.extra_sensors)
        self.kinds = {
            "orientation": IMU,
            "wrist": CAMERA,
            **{s.name: 2 + i for i, s in enumerate(self.extra)},
        }
        self._fillers: list | None = None  # each kind's stand-in value at the other kinds' events
        self._heap: list = []
        self._seq = 0
        self._cond = threading.Condition()
        self._imu_mark = -math.inf
        self._cam_busy: float | None = None
        self._cam_ended = False
        self._imu_ended = False
        self._has_camera = True
        # a camera frame waits for the IMU sample after it (the replay's order), but not for an
        # IMU that has gone quiet (a pulled cable): after imu_wait_s it is fused without it, and
        # IMU samples that then arrive older than what the filter has run are left out (counted)
        self.imu_wait_s = 0.25
        self._released = -math.inf
        self.late_events = 0
        # a frame stamped just before IMU samples the filter has already run (the camera thread
        # stamps a frame, then announces it: a loaded machine can release IMU samples in between)
        # is fused in its place: the filter rewinds to its state before those samples and runs
        # them again after the frame, so the rows equal a replay's. _since_camera holds the IMU
        # events run since the last frame with the state before each; _floor is the time before
        # which no rewind is possible (the last frame's)
        self._since_camera: list = []
        self._floor = -math.inf
        self._last_t = -math.inf
        self.rewinds = 0
        # a frame waiting for the event after its time: [t, record_latency, [(x, P, t) per event]]
        self._pending: list | None = None
        self.report = LatencyReport()
        self._buffer: list = []  # released events before the filter starts
        self._tried = 0
        # the filter counts time from the first event: host clocks (seconds since boot, Unix
        # time) would lose their resolution in float32 (a week of uptime: 0.06 s)
        self._origin: float | None = None
        self.carry = None
        self.system = None
        self.rows = 0
        self.on_estimate: Callable | None = None
        out.write(EST_COLUMNS + "\n")
        out.flush()

    # --- producers (sensor threads) ---------------------------------------------------------------

    def camera_started(self, t: float) -> None:
        with self._cond:
            self._cam_busy = t - self.time_offset

    def push(self, kind: int | str, t: float, z, valid: bool = True) -> None:
        """A sample of the sensor ``kind`` (an event kind, or the sensor's name) stamped ``t`` (s).

        A camera frame's samples (the wristband's and the extra sensors') go in together with
        :meth:`push_frame`: pushed one by one, the IMU sample after the frame can run between them,
        and the frame's row is then written without the samples that came after it."""
        with self._cond:
            self._enqueue(kind, t, z, valid)
            self._cond.notify()

    def push_frame(self, t: float, wrist, tracked: bool = True, extras: dict | None = None) -> None:
        """One camera frame stamped ``t`` (s): the wristband's pixel ``wrist`` (u, v) and the extra
        sensors' samples at it, ``{name: (z, valid)}``, queued at once (so that the frame is
        released to the filter with all of them, as a replay fuses it)."""
        extras = extras or {}
        for name in extras:  # checked before anything is queued: a frame goes in whole or not at all
            self._kind(name)
        with self._cond:
            self._enqueue(CAMERA, t, wrist, tracked)
            for name, (z, valid) in extras.items():
                self._enqueue(name, t, z, valid)
            self._cond.notify()

    def _kind(self, kind: int | str) -> int:
        if isinstance(kind, str):
            if kind not in self.kinds:
                raise KeyError(f"live fusion has no sensor {kind!r}; it runs {', '.join(self.kinds)}")
            return self.kinds[kind]
        return kind

    def _enqueue(self, kind: int | str, t: float, z, valid: bool) -> None:
        kind = self._kind(kind)
        if kind != IMU:
            t = t - self.time_offset  # the capture time
        if kind == IMU and t < self._released:  # older than a frame already fused without it
            self.late_events += 1
            return
        heapq.heappush(self._heap, (t, kind, self._seq, z, valid))
        self._seq += 1
        if kind == IMU:
            self._imu_mark = max(self._imu_mark, t)
        else:
            self._cam_busy = None

    def end(self, kind: int) -> None:
        with self._cond:
            if kind == IMU:
                self._imu_ended = True
            else:
                self._cam_ended = True
            self._cond.notify()

    def no_camera(self) -> None:
        self._has_camera = False
        self.end(CAMERA)

    # --- consumer ---------------------------------------------------------------------------------

    def _releasable(self):
        if not self._heap:
            return None
        t, kind = self._heap[0][:2]
        if kind == IMU:
            if self._cam_ended:
                return heapq.heappop(self._heap)
            # a late camera (time_offset > 0) delivers frames captured that long ago: hold the IMU
            hold = 0.002 + max(self.time_offset, 0.0)
            mark = self._cam_busy if self._cam_busy is not None else self.clock() - hold
            return heapq.heappop(self._heap) if t <= mark else None
        waited = self.clock() - t - max(self.time_offset, 0.0)  # since the frame reached us
        if self._imu_ended or t <= self._imu_mark or waited > self.imu_wait_s:
            return heapq.heappop(self._heap)
        return None

    def run(self, stop: threading.Event) -> None:
        """Process events until both streams have ended (or ``stop`` is set and the queue is empty)."""
        while True:
            with self._cond:
                ev = self._releasable()
                while ev is None:
                    if self._imu_ended and self._cam_ended and not self._heap:
                        self._write_pending()  # the last frame: no event after it
                        return
                    if stop.is_set() and not self._heap:
                        return
                    self._cond.wait(timeout=0.002)
                    ev = self._releasable()
                group = [ev]
                # a frame's samples (the wristband's, the extra sensors') go through together: the
                # events after the frame that a rewind runs again come after all of them
                while ev[1] != IMU and self._heap and self._heap[0][0] == ev[0] and self._heap[0][1] != IMU:
                    group.append(heapq.heappop(self._heap))
                queued = len(self._heap)
                self._released = max(self._released, ev[0])
            self.report.backlog.append(queued)
            self._process(group)

    def _process(self, group: list) -> None:
        if self._origin is None:
            self._origin = float(group[0][0])
        if self.carry is None:
            self._buffer.extend(group)
            self._try_start()
            return
        self._run_events(group)

    def _frame_inputs(self, k: int) -> FusionInputs | None:
        """The camera frame ``self._buffer[k]`` alone with the IMU samples around it: enough for the
        geometric method's answer at the first frame it resolves (no earlier estimate to follow)."""
        t_c = self._buffer[k][0]
        imu = [e for e in self._buffer if e[1] == IMU]
        after = [e for e in imu if e[0] >= t_c]
        before = [e for e in imu if e[0] < t_c]
        if not after:
            return None
        pair = ([before[-1]] if before else []) + [after[0]]
        n = 16
        imu_t = np.array([e[0] for e in pair] + [pair[-1][0] + 1.0 + j for j in range(n - len(pair))])
        imu_R = np.stack([e[3] for e in pair] + [pair[-1][3]] * (n - len(pair)))
        cx, cy = np.asarray(self.camera.K)[:2, 2]
        cam_t = np.array([t_c] + [imu_t[-1] + 1.0 + j for j in range(n - 1)])
        uv = np.array([self._buffer[k][3]] + [[cx, cy]] * (n - 1), float)
        valid = np.array([True] + [False] * (n - 1))
        d = self.dtype
        first = imu[0]
        origin = self._origin or 0.0
        inputs = FusionInputs(
            jnp.asarray(imu_t - origin, d),
            jnp.asarray(imu_R, d),
            jnp.asarray(cam_t - origin, d),
            jnp.asarray(uv, d),
            jnp.asarray(valid),
            self.geometry,
            self.camera,
            jnp.asarray(self.band_offset, d),
            hand_cover=jnp.asarray(self.pixel_hand_cover(), d),
        )
        # the extra sensors' streams: masked stand-ins (the start takes nothing from them)
        streams = {}
        for s in self.extra:
            filler = np.asarray(s.filler(inputs), d)
            z = np.broadcast_to(filler, (n, *filler.shape))
            streams[s.name] = SensorStream.from_host(cam_t - origin, z, np.zeros(n, bool), d)
        return dataclasses.replace(inputs, streams=streams), (first[0], first[3])

    def _try_start(self) -> None:
        while self._tried < len(self._buffer):
            ev = self._buffer[self._tried]
            if ev[1] != CAMERA or not ev[4]:
                self._tried += 1
                continue
            got = self._frame_inputs(self._tried)
            if got is None:
                return  # wait for the IMU sample after this frame
            self._tried += 1
            inputs, (t_first, R_first) = got
            # the frame seen with the mode's shoulder, moving from the first IMU sample's humerus
            inputs = self.mode.arm_inputs(inputs, np.asarray(R_first, float)[:, 0])
            wrist = geometric_fusion(inputs, EPSILON, ARC_TOLERANCE).wrist
            if bool(jnp.isnan(wrist[0]).any()):
                continue
            self._start(inputs, t_first, R_first)
            return

    def _start(self, inputs: FusionInputs, t_first: float, R_first) -> None:
        """The same start as a replay: this frame's flexion, the state at the first IMU sample."""
        d = self.dtype
        flexion = initial_flexion(inputs)  # this frame's, with the mode's shoulder (_try_start)
        imu_t, imu_R = np.array(inputs.imu_t), np.array(inputs.imu_R)  # numpy: nothing to compile
        imu_t[0], imu_R[0] = t_first - (self._origin or 0.0), R_first
        inputs = eqx.tree_at(
            lambda i: (i.imu_t, i.imu_R), inputs, (jnp.asarray(imu_t, d), jnp.asarray(imu_R, d))
        )
        # the mode's shoulder (moving with the humerus from the first IMU sample), as a replay's
        inputs = self.mode.arm_inputs(inputs)
        self.geometry = inputs.geometry
        system = self._system(inputs)
        start = initial_state(inputs, system, self.mode, flexion)
        x0, P0, t0 = start.mean, start.covariance, start.time
        self.system = system
        self._model_var = model_variance(self.mode, system)
        self.carry = self._init(x0, P0, t0, len(system.measurements))
        # in a replay's order (a frame announced after IMU samples stamped later comes before them)
        buffered, self._buffer = sorted(self._buffer, key=lambda e: e[:3]), []
        self.report.startup_s = self.clock() - buffered[0][0]
        self.report.buffered = len(buffered)
        for ev in buffered:
            self._run_events([ev], record_latency=False)

    def _system(self, inputs: FusionInputs):
        """The mode's system on the start's inputs, its event kinds checked against this
        fusion's, and each kind's filler."""
        system = arm_system(inputs, self.mode)
        if system.names != tuple(self.kinds):  # the event kinds pushed are these
            raise ValueError(f"live fusion runs {', '.join(self.kinds)}, not {', '.join(system.names)}")
        K = np.asarray(self.camera.K)
        self._fillers = [np.eye(3), K[:2, 2], *(np.asarray(s.filler(inputs)) for s in self.extra)]
        return system

    @property
    def _branches(self) -> BranchSettings | None:
        return self.mode.branch_settings if self.mode.branches == 2 else None

    def _init(self, x0, P0, t0, n_kinds: int):
        return init(x0, P0, t0, n_kinds) if self._branches is None else init_pair(x0, P0, t0, n_kinds)

    def warm_up(self) -> None:
        """Compile the start and the step before the sensors run (a few seconds, once)."""
        d = self.dtype
        R = np.eye(3)
        K = np.asarray(self.camera.K)
        self._buffer = [
            (0.0, IMU, -1, R, True),
            (0.01, CAMERA, -1, K[:2, 2] + 1.0, True),
            (0.02, IMU, -1, R, True),
        ]
        inputs, first = self._frame_inputs(1)
        inputs = self.mode.arm_inputs(inputs)  # the geometry's arrays as the run's (one program)
        system = self._system(inputs)
        start = initial_state(inputs, system, self.mode, initial_flexion(inputs))
        x0, P0, t0 = start.mean, start.covariance, start.time
        self._model_var = model_variance(self.mode, system)
        carry = self._init(x0, P0, t0, len(system.measurements))
        for kind in range(len(system.measurements)):
            ev = Events(
                np.asarray(0.01, d),
                np.asarray(kind, np.int32),
                tuple(np.asarray(f, d) for f in self._fillers),
                np.asarray(True),
            )
            jax.block_until_ready(_live_step(self.filt, system, carry, ev, self._branches))
        # a frame's row, given the IMU sample after it (and the extras)
        steps = 1 + len(self.extra)
        width = window_width(steps)
        x = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[x0] * (width + 1))
        jax.block_until_ready(
            _lagged_row(
                self.filt,
                system,
                inputs.geometry,
                x,
                jnp.stack([P0] * (width + 1)),
                jnp.asarray(0.01 * np.arange(width + 1), d),
                np.asarray(steps, np.int32),
                self._model_var,
                self._centre,
            )
        )
        self.imu_matrix([0.0, 0.0, 0.0])
        self._buffer = []

    def _rewind(self, t: float) -> list | None:
        """Put the filter back to its state before the IMU events after ``t``; those events, to
        run again, or None when the filter cannot go back that far (a frame older than the last)."""
        if t < self._floor:
            return None
        k = next(i for i, (e, _) in enumerate(self._since_camera) if e[0] > t)
        self.carry = self._since_camera[k][1]
        redo = [e for e, _ in self._since_camera[k:]]
        del self._since_camera[k:]
        self._last_t = self._since_camera[-1][0][0] if self._since_camera else self._floor
        self.rewinds += 1
        return redo

    def _run_events(self, group: list, record_latency: bool = True) -> None:
        """Run ``group`` (one IMU sample, or one frame's samples at one time); a frame stamped before
        events already run goes in its place (the filter rewinds, and runs them again after it)."""
        t, kind = group[0][:2]
        redo = []
        if t < self._last_t:
            if kind == IMU:  # cannot happen: IMU samples come in order, older ones are refused
                self.late_events += 1
                return
            redo = self._rewind(t)
            if redo is None:
                self.late_events += len(group)
                return
        for ev in group:
            self._run_event(ev, record_latency)
        for e in redo:
            self._run_events([e], record_latency=False)

    def _run_event(self, ev, record_latency: bool) -> None:
        t, kind, _, z, valid = ev
        before = self.carry
        d = self.dtype
        # this kind's value (the orientation's always), every other kind's filler; numpy leaves:
        # equinox passes them as traced arrays (no per-call device conversion)
        zs = tuple(
            np.asarray(z if k == kind and (valid or k == IMU) else f, d) for k, f in enumerate(self._fillers)
        )
        event = Events(
            np.asarray(t - (self._origin or 0.0), d), np.asarray(kind, np.int32), zs, np.asarray(valid)
        )
        self.carry, (x, P), swapped = _live_step(self.filt, self.system, self.carry, event, self._branches)
        if self._pending is not None:
            if bool(swapped):  # the lead changed hypotheses: the frame keeps its own posterior
                self._pending[2] = self._pending[2][:1]
                self._write_pending()
            else:
                self._pending[2].append((x, P, event.t))
                if t > self._pending[0]:
                    self._write_pending()
        if kind == CAMERA:
            self._pending = [t, record_latency, [(x, P, event.t)]]
        elif record_latency:
            jax.block_until_ready(self.carry)
            self.report.latencies_ms.append(1000.0 * (self.clock() - t))
            self.report.latency_t.append(float(t))
        if kind == CAMERA:
            self._since_camera.clear()
            self._floor = t
        else:
            self._since_camera.append((ev, before))
            if len(self._since_camera) > 512:  # no camera for seconds: keep the last few seconds
                self._floor = self._since_camera.pop(0)[0][0]
        self._last_t = t

    def _write_pending(self) -> None:
        """The waiting frame's row, given the events run since it (none: its filtered posterior)."""
        if self._pending is None:
            return
        t, record_latency, window = self._pending
        self._pending = None
        steps = len(window) - 1
        width = window_width(steps)  # as lag_windows pads a replay's windows
        window = window + window[-1:] * (width + 1 - len(window))
        means = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[w[0] for w in window])
        covs, times = jnp.stack([w[1] for w in window]), jnp.stack([jnp.asarray(w[2]) for w in window])
        row = _lagged_row(
            self.filt,
            self.system,
            self.geometry,
            means,
            covs,
            times,
            np.asarray(steps, np.int32),
            self._model_var,
            self._centre,
        )
        self._write_row(t, np.asarray(row), record_latency)

    def _write_row(self, t: float, row: np.ndarray, record_latency: bool) -> None:
        latency = 1000.0 * (self.clock() - t)
        self.out.write(",".join(repr(float(v)) for v in (t, *row, latency)) + "\n")
        self.out.flush()
        if self.on_estimate is not None:
            self.on_estimate(t, row[0:3], row[3:6])
        self.rows += 1
        if record_latency:
            self.report.camera_latencies_ms.append(latency)
            self.report.latencies_ms.append(latency)
            self.report.latency_t.append(float(t))

    def pixel_hand_cover(self) -> float:
        """The hand's cover (m) the camera model takes: the set-up's, else the tracker's default
        where the pixels are a tracker's (``tracked_pixels``, which :func:`run_live` sets), else 0;
        as ``estimator.fusion.inputs.hand_cover_of`` gives for the recording."""
        return hand_cover_for(self.hand_cover, self.tracked_pixels)

    def imu_matrix(self, rpy_deg) -> np.ndarray:
        """The IMU orientation exactly as a replay builds it from ``imu.csv``'s degrees."""
        R = np.asarray(_euler_to_matrix(np.radians(np.asarray(rpy_deg, self.dtype))))
        return self.ref @ R @ self.unmount


def live_fusion(
    setup: dict, mode: ArmFilterMode, out: io.TextIOBase, clock: SessionClock | None = None
) -> LiveFusion:
    """A :class:`LiveFusion` for a ``session.json`` set-up, compiled and ready. Create it before
    starting the sensors: a device streaming while the filter compiles fills the port's buffer.

    ``clock`` (a new one by default; ``fusion.clock``) is restarted once the filter is compiled, so
    the sensors' stamps and the output's times count from about when the sensors start, as a
    recording's do, not from before the seconds of compilation. Give the same clock to the camera
    source and the recording."""
    from estimator.fusion.inputs import setup_parts
    from sensors.session import Session, validate_meta

    if mode.shoulder != "fixed" or mode.imu_model != "euler":
        from estimator.modes import ModeParameterError

        raise ModeParameterError(
            "live fusion uses the device's orientation and the wristband (and a mode's extra sensors) with"
            " a fixed shoulder (shoulder=fixed, imu_model=euler); replay a recorded session for the others"
        )
    validate_meta(setup, "setup")
    session = Session(setup, None, None, None, None)
    geometry, mounting, time_offset, band_offset = setup_parts(session)
    fusion = LiveFusion(
        mode,
        geometry,
        session.camera_model,
        session.reference_to_shoulder,
        out,
        clock or SessionClock(),
        mounting=mounting,
        time_offset=time_offset,
        band_offset=band_offset,
        hand_cover=session.setup["hand_cover_m"],
    )
    fusion.warm_up()
    fusion.clock.restart()
    return fusion


def _preview_drawer(camera, frames: dict, preview):
    """``draw(t, elbow, wrist)``: the frame of time ``t`` (taken out of ``frames``) with the
    estimated arm drawn on it, written to ``preview``."""
    import cv2

    from models.camera import project

    sh = np.asarray(project(camera, jnp.zeros(3)))

    def draw(t, elbow, wrist):
        img = frames.pop(t, None)
        if img is None:
            return
        img = img.copy()
        pts = np.asarray(project(camera, jnp.stack([jnp.asarray(elbow), jnp.asarray(wrist)])))
        a, b, c = (tuple(int(round(x)) for x in p) for p in (sh, pts[0], pts[1]))
        cv2.line(img, a, b, (0, 200, 255), 3)
        cv2.line(img, b, c, (255, 120, 0), 3)
        for p in (a, b, c):
            cv2.circle(img, p, 5, (255, 255, 255), -1)
        preview.write(img)

    return draw


STALE_ELBOW_S = 0.25  # an IMU sample further than this from a frame does not bound the tracker
IMU_HISTORY = 512  # the IMU's latest samples kept for the frames' reach (5 s at 100 Hz)


class ImuHistory:
    """The IMU's latest orientations by time, for bounding each camera frame by the elbow at the
    frame's own time: a camera loop that falls behind (a busy machine) still gets the sample
    nearest its frame, not the newest one, which may be a second later. Appended by one thread,
    read by another (``collections.deque`` appends and ``list`` copies are atomic)."""

    def __init__(self, maxlen: int = IMU_HISTORY):
        self._samples: collections.deque = collections.deque(maxlen=maxlen)

    def append(self, t: float, R) -> None:
        self._samples.append((t, R))

    def nearest(self, t: float, within: float = STALE_ELBOW_S):
        """The orientation of the sample nearest ``t`` (s), or None where none is within ``within``."""
        samples = list(self._samples)
        if not samples:
            return None
        times = [s[0] for s in samples]
        k = bisect.bisect_left(times, t)
        near = min((j for j in (k - 1, k) if 0 <= j < len(samples)), key=lambda j: abs(times[j] - t))
        return samples[near][1] if abs(times[near] - t) <= within else None


def run_live(
    fusion: LiveFusion,
    setup: dict,
    imu_reader,
    frames,
    roi: tuple[int, int, int, int] | None,
    record_dir=None,
    seconds: float | None = None,
    stop: threading.Event | None = None,
    preview=None,
    monitor=None,
    emulated: dict | None = None,
    reach_margin_m: float | None = DEFAULT_MARGIN_M,
) -> tuple[LiveFusion, object]:
    """Acquire (and record, when ``record_dir`` is given), track and fuse until the streams end,
    ``seconds`` pass or ``stop`` is set. ``setup`` is the ``session.json`` object the fusion was
    made from (:func:`live_fusion`); its camera, subject and imu blocks go into the recording.
    With ``record_dir`` the folder also gets the live ``camera.csv`` (the pixels the
    filter used), so that ``armtrack replay`` on it reproduces this run. ``preview`` is a
    ``cv2.VideoWriter`` that receives each frame with the estimated arm drawn on it. ``monitor``
    (a :class:`sensors.faults.StreamMonitor`) reports the sensors' faults as they happen; the run
    goes on through them: a frozen camera's repeated pictures are not tracked (the filter
    predicts), frames are fused without an IMU that has gone quiet, a disconnected IMU is
    reopened (:class:`sensors.record.ReconnectingImu`). ``emulated``
    (:func:`~estimator.app.emulated.emulated_samples`): the mode's extra sensors' samples, the
    ``k``-th pushed with the ``k``-th camera frame. ``reach_margin_m`` (m; None: the whole frame):
    the tracker searches only where the arm can put the band, the image of the sphere of forearm
    length (plus this margin) around the elbow of the IMU's sample nearest the frame's time (as
    ``armtrack track`` does with a session's ``imu.csv``; :mod:`estimator.fusion.reach`), unless
    none is within ``STALE_ELBOW_S`` of the frame (an IMU gone quiet); where the band's first
    region lies outside it, the bound is dropped with a warning. The recorded ``camera.csv`` says
    why a frame has no position (``lost_reason``)."""
    from sensors.camshift import CamShiftTracker, outside_reach_message, roi_within
    from sensors.record import AppendCsv, imu_row, record

    camera, clock = fusion.camera, fusion.clock
    fusion.tracked_pixels = True  # the camera model sees the centroid of the band's visible part
    stop = stop or threading.Event()
    tracker = None
    region = None
    if reach_margin_m is not None and frames is not None:
        region = ReachRegion(camera, float(fusion.geometry.forearm_length), reach_margin_m)
    upper_arm_length = float(fusion.geometry.upper_arm_length)
    imu_history = ImuHistory()  # the IMU's recent orientations R_SM by time
    cam_csv = None
    frame_index = 0
    frames_for_preview: dict = {}
    if record_dir is not None and frames is not None:
        from pathlib import Path

        Path(record_dir).mkdir(parents=True, exist_ok=True)

    def on_read(kind, t):
        fusion.camera_started(t - 0.002)  # margin for the read-to-callback gap

    def on_sample(kind, t, value):
        nonlocal tracker, cam_csv, frame_index, region
        if kind == "imu":
            rpy = imu_row(t, value)[1:4]
            R = fusion.imu_matrix(rpy)
            imu_history.append(t, R)
            fusion.push(IMU, t, R)
            return
        image = value.image
        reach = None
        # an IMU that has gone quiet (unplugged, stalled) bounds nothing: its elbow is old
        imu_R = imu_history.nearest(t) if region is not None else None
        if imu_R is not None:
            # the elbow R_SM [UL, 0, 0] (models.arm.elbow_position) in numpy: no JAX dispatch per frame
            reach = region.polygon(upper_arm_length * np.asarray(imu_R, float)[:, 0])
        if tracker is None:
            if roi is None:
                raise ValueError("live fusion with a camera needs the band's region (--roi X,Y,W,H)")
            tracker = CamShiftTracker(image, roi)
            if reach is not None and not roi_within(roi, reach):
                print(f"armtrack: warning: {outside_reach_message(roi)}", file=sys.stderr)
                region = reach = None
        if value.repeated:  # a frozen camera's old picture: no position at this time
            u = v = math.nan
            confidence, tracked, why = 0.0, False, "repeated_frame"
        else:
            p = tracker.update(image, reach=reach, t=t)
            u, v, confidence, tracked, why = p.u, p.v, p.confidence, p.tracked, p.reason
        if record_dir is not None:
            if cam_csv is None:
                header = ["t", "u", "v", "confidence", "lost_reason"]
                cam_csv = AppendCsv(Path(record_dir) / "camera.csv", header)
            cam_csv.write([t, u, v, confidence, why])
        if preview is not None:
            frames_for_preview[t - fusion.time_offset] = image  # keyed by the estimate's time
        # the extra sensors' samples with the wristband's, in one push (after it, as in a replay)
        extras = {
            name: (z[frame_index], bool(valid[frame_index]))
            for name, (z, valid) in (emulated or {}).items()
            if frame_index < len(z)
        }
        fusion.push_frame(t, (u, v) if tracked else (math.nan, math.nan), tracked, extras)
        frame_index += 1

    if preview is not None:
        fusion.on_estimate = _preview_drawer(camera, frames_for_preview, preview)

    result = {}

    def acquire():
        try:
            result["stats"] = record(
                record_dir,
                imu_reader,
                frames,
                setup["camera"],
                setup["subject"],
                seconds,
                stop=stop,
                clock=clock,
                imu_meta={k: v for k, v in setup["imu"].items() if k != "euler"},
                on_sample=on_sample,
                on_read=on_read,
                write=record_dir is not None,
                extra_meta={"setup": setup["setup"]} if setup.get("setup") else None,
                monitor=monitor,
            )
        except BaseException as exc:
            result["error"] = exc
        finally:
            fusion.end(IMU)
            fusion.end(CAMERA)
            if cam_csv is not None:
                cam_csv.close()

    if frames is None:
        fusion.no_camera()
    th = threading.Thread(target=acquire, name="acquire", daemon=True)
    th.start()
    try:
        fusion.run(threading.Event())
    except KeyboardInterrupt:
        stop.set()
        fusion.run(threading.Event())
    th.join()
    if "error" in result:
        raise result["error"]
    return fusion, result.get("stats")
