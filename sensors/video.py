"""Video input: files and live cameras through ``cv2.VideoCapture``, with per-frame timestamps and
detection of frames the device dropped.

Timestamps (s):

- files: the container's presentation time (``CAP_PROP_POS_MSEC``), or ``index / fps`` when the
  container has none;
- live cameras: the capture clock (``clock()``: the session clock of a recording, by default a
  monotonic clock zeroed when the source opens) read when each frame is returned, so that a dropped
  frame shows as a longer interval instead of shifting every later frame by one period;
- files played as a camera (``realtime=True``, for demos and emulated set-ups): each frame is held
  back until its container time has passed on ``clock()`` and stamped with that due time, the
  moment the emulated camera took it (as a driver's capture stamp is), however late the reader
  came for it: a busy machine delays the frames, it does not move them in time.

A frame whose picture is exactly the previous one (every 4th pixel of every 4th row compared: a
camera's sensor noise makes two real frames differ there) is marked ``repeated``: a frozen camera
delivering its last image again; it holds no new position.

A frame interval longer than 1.5 nominal periods (``CAP_PROP_FPS``, or the median interval of the
first frames) is counted as ``round(dt / period) - 1`` dropped frames; each gap is kept in ``gaps``
and the frames keep their true times.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .session import SessionClock, SessionError

__all__ = ["Frame", "VideoSource", "VideoError", "Gap", "write_video"]


class VideoError(SessionError):
    """A video that cannot be opened or read."""


@dataclass(frozen=True)
class Frame:
    index: int  # frames delivered so far (0-based), not counting dropped ones
    t: float  # s
    image: np.ndarray
    dropped_before: int = 0  # frames missing between the previous frame and this one
    repeated: bool = False  # the same picture as the previous frame (a frozen camera)


@dataclass(frozen=True)
class Gap:
    index: int  # the frame after the gap
    t: float
    missing: int


@dataclass
class VideoSource:
    """Frames of a ``cv2.VideoCapture``-like object (``read()``, ``get(prop)``, ``release()``)."""

    capture: object
    name: str
    live: bool = False
    fps: float | None = None  # nominal; None: from the first intervals
    max_seconds: float | None = None
    clock: Callable[[], float] | None = None
    realtime: bool = False
    gaps: list[Gap] = field(default_factory=list)
    frames_read: int = 0

    def __post_init__(self):
        if self.clock is None:
            self.clock = SessionClock()

    @classmethod
    def open(cls, source: str | int | Path, max_seconds: float | None = None, **kwargs) -> VideoSource:
        """A video file (path) or a live camera (integer index)."""
        live = isinstance(source, int)
        if not live and not Path(source).exists():
            raise VideoError(f"{source}: video file not found")
        cap = cv2.VideoCapture(source if live else str(source))
        if not cap.isOpened():
            what = f"camera {source}" if live else str(source)
            raise VideoError(f"{what}: cannot open video (not a video file, or no such camera)")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        return cls(
            cap,
            f"camera {source}" if live else str(source),
            live,
            fps if fps > 0 else None,
            max_seconds,
            **kwargs,
        )

    @property
    def dropped(self) -> int:
        return sum(g.missing for g in self.gaps)

    def __enter__(self) -> VideoSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self.capture.release()

    def _stamp(self, k: int, t0_clock: float, container: bool) -> float:
        if self.live:
            return self.clock()
        if container:
            return float(self.capture.get(cv2.CAP_PROP_POS_MSEC)) / 1000.0
        return k / self.fps if self.fps else float(k)

    def __iter__(self) -> Iterator[Frame]:
        t0_clock = self.clock() if self.realtime and not self.live else 0.0
        prev_t, intervals, period = None, [], self.fps and 1.0 / self.fps
        prev_image = None
        container = True  # a file whose container gives no times (all 0) falls back to index / fps
        file_t0 = 0.0
        k = 0
        while True:
            ok, image = self.capture.read()
            if not ok or image is None:
                break
            t = self._stamp(k, t0_clock, container)
            if k == 1 and not self.live and t == 0.0 and file_t0 == 0.0:
                container = False
                t = self._stamp(k, t0_clock, container)
            t_source = t  # gaps are judged on the source's own times (a file played late drops nothing)
            if self.realtime and not self.live:
                if k == 0:
                    file_t0 = t
                due = t0_clock + (t - file_t0)
                wait = due - self.clock()
                if wait > 0:
                    time.sleep(wait)
                t = due
            elif k == 0:
                file_t0 = t
            missing = 0
            if prev_t is not None:
                dt = t_source - prev_t
                if period is None:
                    intervals.append(dt)
                    if len(intervals) >= 5:
                        period = float(np.median(intervals))
                elif period > 0 and dt > 1.5 * period:
                    missing = int(round(dt / period)) - 1
                    if missing > 0:
                        self.gaps.append(Gap(k, t, missing))
            self.frames_read = k + 1
            repeated = prev_image is not None and _same_picture(image, prev_image)
            yield Frame(k, t, image, missing, repeated)
            prev_t, prev_image = t_source, image
            k += 1
            if self.max_seconds is not None and t >= self.max_seconds:
                break
        if k == 0:
            raise VideoError(f"{self.name}: no frames could be read (empty or corrupt video)")


def _same_picture(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and bool(np.array_equal(a[::4, ::4], b[::4, ::4]))


def write_video(path: str | Path, frames, fps: float) -> Path:
    """Write BGR frames as an MJPG ``.avi`` at ``fps``, atomically: a hidden file in the same
    folder, renamed over ``path`` when complete (an error leaves what was there)."""
    path = Path(path)
    frames = list(frames)
    if not frames:
        raise VideoError(f"{path}: no frames to write")
    h, w = frames[0].shape[:2]
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"MJPG"), float(fps), (w, h))
    if not writer.isOpened():
        raise OSError(f"{tmp}: OpenCV cannot write MJPG video here")
    try:
        for frame in frames:
            writer.write(frame)
    finally:
        writer.release()
    tmp.replace(path)
    return path
