"""Live fusion's latency record: sensor stamp to estimate, per event, and its summary."""

from __future__ import annotations

from array import array
from dataclasses import dataclass, field

import numpy as np

__all__ = ["LatencyReport"]


def _floats() -> array:
    return array("d")


@dataclass
class LatencyReport:
    """Latency (sensor stamp to estimate, ms) per event once the filter runs. ``summary()`` gives
    the whole run and, separately, the steady state: events stamped ``settle_s`` (1 s) or more
    after the first filtered one, once the start-up backlog (events buffered while the filter
    compiled) has drained. Stored as packed float64 arrays (8 bytes per value: an hour at 130
    events/s is 11 MB), so that a long run does not grow by Python objects."""

    latencies_ms: array = field(default_factory=_floats)  # per event, once the filter runs
    latency_t: array = field(default_factory=_floats)  # the events' stamps (s)
    settle_s: float = 1.0
    camera_latencies_ms: array = field(default_factory=_floats)
    startup_s: float | None = None  # first event to the filter's start (buffered meanwhile)
    buffered: int = 0
    backlog: array = field(default_factory=_floats)  # queued events at each release

    def summary(self) -> dict:
        lat = np.asarray(self.latencies_ms, float)
        cam = np.asarray(self.camera_latencies_ms, float)
        b = np.asarray(self.backlog, float) if len(self.backlog) else np.zeros(1)
        half = len(b) // 2
        t = np.asarray(self.latency_t, float)
        steady = lat[t >= t[0] + self.settle_s] if t.size == lat.size and t.size else lat[:0]
        stat = lambda f: float(f(steady)) if steady.size else None  # noqa: E731
        return {
            "startup_s": self.startup_s,
            "buffered_events": self.buffered,
            "events": int(lat.size),
            "mean_latency_ms": float(lat.mean()) if lat.size else None,
            "p95_latency_ms": float(np.percentile(lat, 95)) if lat.size else None,
            "max_latency_ms": float(lat.max()) if lat.size else None,
            "steady_events": int(steady.size),
            "steady_mean_latency_ms": stat(np.mean),
            "steady_median_latency_ms": stat(np.median),
            "steady_p95_latency_ms": stat(lambda a: np.percentile(a, 95)),
            "steady_max_latency_ms": stat(np.max),
            "camera_mean_latency_ms": float(cam.mean()) if cam.size else None,
            "backlog_first_half_mean": float(b[:half].mean()) if half else 0.0,
            "backlog_second_half_mean": float(b[half:].mean()) if half else 0.0,
            "backlog_max": int(b.max()),
        }
