"""Faults of live sensors, noticed as they happen and reported once each.

A home set-up has flaky USB cables, webcams that freeze or slow down in dim light and serial lines
that pick up noise. :class:`StreamMonitor` watches the two streams of a recording or a live run
(:func:`sensors.record.record` feeds it) and keeps a :class:`Fault` per episode, reported through
``say`` once when it begins and once when it is over. Kinds (thresholds in :class:`FaultLimits`):

- ``imu_disconnected``: the serial port went away (a cable pulled, a device reset); the reader
  reopens it (:class:`sensors.record.ReconnectingImu`) and the episode ends when samples flow again;
- ``imu_silent``: no IMU sample for ``imu_silent_s`` while the port is open;
- ``imu_corrupted``: the stream decoder skipped bytes or dropped frames with a bad checksum, a text
  IMU sent lines that do not parse, or samples are missing from the device's packet counter; the
  episode ends after ``quiet_s`` without new damage;
- ``camera_stalled``: no frame for ``camera_stall_s`` (or 5 frame periods, if longer);
- ``camera_slow``: the median of the last 5 frame intervals over ``slow_factor`` nominal periods
  (a webcam dropping to 5 fps in dim light), over when it is back under 1.3 periods;
- ``camera_frozen``: ``frozen_frames`` frames in a row with the same picture (a camera that keeps
  delivering its last image); such frames are not tracked (:attr:`sensors.video.Frame.repeated`).

Times are on the session clock (s). The monitor never raises; it only observes.
"""

from __future__ import annotations

import math
import sys
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

__all__ = ["Fault", "FaultLimits", "StreamMonitor", "FAULT_KINDS"]

FAULT_KINDS = (
    "imu_disconnected",
    "imu_silent",
    "imu_corrupted",
    "camera_stalled",
    "camera_slow",
    "camera_frozen",
)

_WHAT = {
    "imu_disconnected": "IMU disconnected",
    "imu_silent": "IMU silent",
    "imu_corrupted": "IMU data corrupted",
    "camera_stalled": "camera stalled",
    "camera_slow": "camera slow",
    "camera_frozen": "camera picture frozen",
}


@dataclass
class Fault:
    """One episode: its ``kind``, when it began (``t``) and ended (``until``, None while it lasts),
    and what was seen."""

    kind: str
    t: float
    until: float | None = None
    detail: str = ""
    end_detail: str = ""

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class FaultLimits:
    imu_silent_s: float = 0.3
    quiet_s: float = 1.0
    camera_stall_s: float = 0.5
    slow_factor: float = 2.0
    frozen_frames: int = 3


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


@dataclass
class StreamMonitor:
    """Watches an IMU and a camera stream. Feed it :meth:`imu` per sample, :meth:`frame` per
    frame and :meth:`poll` a few times a second (the clock's time: stalls show only there);
    :meth:`begin`/:meth:`end` take faults the readers see themselves (a disconnection)."""

    say: Callable[[str], None] = _stderr
    limits: FaultLimits = field(default_factory=FaultLimits)
    camera_fps: float | None = None  # nominal; None: from the first intervals
    faults: list[Fault] = field(default_factory=list)
    _active: dict = field(default_factory=dict)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _last_imu: float | None = None
    _last_frame: float | None = None
    _intervals: deque = field(default_factory=lambda: deque(maxlen=5))
    _first_intervals: list = field(default_factory=list)
    _repeats: int = 0
    _repeat_t: float = 0.0
    _damage: int = 0
    _damage_t: float = -math.inf
    _counts: dict = field(default_factory=dict)
    _before: dict = field(default_factory=dict)

    # --- episodes ---------------------------------------------------------------------------------

    def begin(self, kind: str, t: float, detail: str = "") -> bool:
        """Start a ``kind`` episode at ``t`` (reported now); False if one is already on."""
        with self._lock:
            if kind in self._active:
                return False
            fault = Fault(kind, float(t), detail=detail)
            self._active[kind] = fault
            self.faults.append(fault)
        self.say(f"t={t:.2f} s: {_WHAT[kind]}" + (f" ({detail})" if detail else ""))
        return True

    def end(self, kind: str, t: float, detail: str = "") -> bool:
        with self._lock:
            fault = self._active.pop(kind, None)
            if fault is None:
                return False
            fault.until, fault.end_detail = float(t), detail
        tail = f"; {detail}" if detail else ""
        self.say(f"t={t:.2f} s: {_WHAT[kind]}: over after {t - fault.t:.2f} s{tail}")
        return True

    def active(self, kind: str) -> bool:
        return kind in self._active

    def close(self, t: float) -> None:
        """The run is over: episodes still on end here."""
        for kind in list(self._active):
            self.end(kind, t, "still on when the run ended")

    def summary(self) -> list[dict]:
        return [f.as_dict() for f in self.faults]

    # --- the streams ------------------------------------------------------------------------------

    def imu(self, t: float) -> None:
        self._last_imu = t
        if self.active("imu_silent"):
            self.end("imu_silent", t)
        if self.active("imu_disconnected"):
            self.end("imu_disconnected", t, "port reopened, samples flow again")

    @property
    def period(self) -> float | None:
        if self.camera_fps:
            return 1.0 / self.camera_fps
        if len(self._first_intervals) >= 10:
            return float(np.median(self._first_intervals))
        return None

    def frame(self, t: float, repeated: bool = False) -> None:
        """A frame at ``t``; ``repeated``: its picture is the previous frame's."""
        last, self._last_frame = self._last_frame, t
        if self.active("camera_stalled"):
            self.end("camera_stalled", t, f"next frame {t - (last or t):.2f} s after the last")
        if repeated and not self._repeats:
            self._repeat_t = t  # the first frame with the last one's picture
        self._repeats = self._repeats + 1 if repeated else 0
        if self._repeats >= self.limits.frozen_frames:
            self.begin("camera_frozen", self._repeat_t, f"{self._repeats} frames with the same picture")
        elif not repeated and self.active("camera_frozen"):
            self.end("camera_frozen", t)
        if last is None:
            return
        dt = t - last
        if self.camera_fps is None and len(self._first_intervals) < 10:
            self._first_intervals.append(dt)
        self._intervals.append((last, dt))
        period = self.period
        if period is None or len(self._intervals) < self._intervals.maxlen:
            return
        typical = float(np.median([d for _, d in self._intervals]))
        if typical > self.limits.slow_factor * period:
            # it began with the first long interval of the window
            start = next(a for a, d in self._intervals if d > self.limits.slow_factor * period)
            self.begin("camera_slow", start, f"{1.0 / typical:.1f} frames/s, nominal {1.0 / period:.0f}")
        elif typical < 1.3 * period and self.active("camera_slow"):
            self.end("camera_slow", t, f"{1.0 / typical:.0f} frames/s")

    def poll(self, now: float, imu_reader=None, camera: bool = True) -> None:
        """Checks that need the clock: silence, stalls, and the IMU reader's damage counters."""
        lim = self.limits
        if (
            self._last_imu is not None
            and now - self._last_imu > lim.imu_silent_s
            and not self.active("imu_disconnected")
        ):
            self.begin("imu_silent", self._last_imu, f"no sample for {now - self._last_imu:.2f} s")
        period = self.period or 0.0
        stall = max(lim.camera_stall_s, 5 * period)
        if camera and self._last_frame is not None and now - self._last_frame > stall:
            self.begin("camera_stalled", self._last_frame, f"no frame for {now - self._last_frame:.2f} s")
        counts = imu_damage(imu_reader)
        damage = sum(counts.values())
        if damage > self._damage:
            if not self.active("imu_corrupted"):
                self._before = self._counts
                self.begin("imu_corrupted", now, _damage_text(_minus(counts, self._before)))
            self._damage, self._damage_t = damage, now
        elif self.active("imu_corrupted") and now - self._damage_t > lim.quiet_s:
            self.end("imu_corrupted", self._damage_t, _damage_text(_minus(counts, self._before)))
        self._counts = counts


def imu_damage(reader) -> dict[str, int]:
    """What an IMU reader has counted as damaged so far (its ``damage_counts()``: bytes skipped,
    bad checksums, undecodable messages, lines that did not parse, samples missing from the packet
    counter); empty for a reader that counts nothing."""
    counts = getattr(reader, "damage_counts", None)
    return dict(counts()) if counts is not None else {}


def _minus(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    return {k: v - b.get(k, 0) for k, v in a.items()}


def _damage_text(counts: dict[str, int]) -> str:
    return ", ".join(f"{v} {k}" for k, v in counts.items() if v) or "none counted"
