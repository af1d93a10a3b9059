"""Recording a session from live sensors, safely.

The session folder is written as it goes: ``session.json`` first (atomically), then one line per
IMU sample appended to ``imu.csv`` and flushed, and every camera frame appended as a JPEG to
``video.mjpeg`` (a raw MJPEG stream, which OpenCV reads back even when cut short) with its time in
``video_frames.csv``, both flushed per frame. A recording killed at any point (even SIGKILL) is a
readable session up to the last flushed sample: at most the sample being written is lost. Ctrl-C
(or ``stop``) ends it cleanly.

One clock for both streams: the session clock is ``time.monotonic()`` minus its value when the
recording starts. IMU samples that carry a device time (Xsens sample time, a text IMU's time column)
are placed on it by ``device time + offset``, the offset being the smallest ``host - device`` seen
so far (the least delayed sample), which removes the serial-port jitter without drifting.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .rotations import matrix_to_euler_deg
from .serial_imu import ImuReading
from .session import FORMAT, SessionClock, SessionError, atomic_write_text
from .session.tables import _format_cell

__all__ = [
    "ClockMapper",
    "AppendCsv",
    "RecordStats",
    "ReconnectingImu",
    "record",
    "imu_row",
    "open_imu",
]


@dataclass
class ClockMapper:
    """Device time to session time: ``device + min(host - device)``; host times only when the
    device sends none. The result is made strictly increasing (ties by 1 µs). A device clock that
    goes backwards (the device was reset or power-cycled) and :meth:`reanchor` (the port was
    reopened) start the offset afresh."""

    offset: float | None = None
    last: float = -math.inf
    last_device: float | None = None

    def reanchor(self) -> None:
        self.offset = None

    def __call__(self, reading: ImuReading, host_t: float) -> float:
        if reading.device_time is None:
            t = host_t
        else:
            if self.last_device is not None and reading.device_time < self.last_device:
                self.offset = None  # the device's clock restarted
            self.last_device = reading.device_time
            gap = host_t - reading.device_time
            self.offset = gap if self.offset is None else min(self.offset, gap)
            t = reading.device_time + self.offset
        t = max(t, self.last + 1e-6)
        self.last = t
        return t


def imu_row(t: float, reading: ImuReading) -> list[float]:
    """``imu.csv`` values: t, roll, pitch, yaw (deg, ZYX), then gyr and acc when present."""
    row = [t, *matrix_to_euler_deg(reading.R)]
    if reading.gyr is not None:
        row += list(reading.gyr)
    if reading.acc is not None:
        row += list(reading.acc)
    return row


class AppendCsv:
    """A CSV file written one flushed line at a time (survives the process being killed)."""

    def __init__(self, path: Path, header: list[str]):
        self.path = Path(path)
        self.header = header
        self.f = open(self.path, "x", encoding="utf-8", newline="")  # never overwrite a recording
        self.f.write(",".join(header) + "\n")
        self.f.flush()
        self.rows = 0

    def write(self, values) -> None:
        cells = (v if isinstance(v, str) else _format_cell(v) for v in values)
        self.f.write(",".join(cells) + "\n")  # one write: whole lines
        self.f.flush()
        self.rows += 1

    def close(self) -> None:
        self.f.close()


@dataclass
class RecordStats:
    imu_samples: int = 0
    frames: int = 0
    dropped_frames: int = 0
    imu_dropped: int = 0
    malformed: int = 0
    seconds: float = 0.0
    errors: list[str] = field(default_factory=list)


def open_imu(
    url: str,
    kind: str = "xbus",
    text_format: str | None = None,
    rate_hz: int = 100,
    baudrate=115200,
    reconnect: bool = True,
):
    """A reader for ``url``: ``kind`` ``xbus`` (configured for MTData2 at ``rate_hz``) or ``text``
    (``text_format`` as :meth:`sensors.serial_imu.TextFormat.parse`). With ``reconnect`` (the
    default) a :class:`ReconnectingImu`: the port is reopened (and the device configured again)
    when it goes away. Use a stable device name for that (``/dev/serial/by-id/...`` on Linux):
    a replugged adapter may come back as another ``/dev/ttyUSB*``."""
    from .rotations import warm_up
    from .serial_imu import TextFormat, TextImu, XsensImu, open_port
    from .xsens import LegacyLayout, XbusError

    if kind not in ("xbus", "xbus-legacy", "text"):
        raise SessionError(f"imu kind {kind!r}: expected xbus, xbus-legacy or text")
    if kind == "text":
        try:
            fmt = TextFormat.parse(text_format or "euler")
        except ValueError as exc:
            raise SessionError(str(exc)) from None

    def opener():
        port = open_port(url, baudrate)
        if kind == "text":
            return TextImu(port, fmt)
        dev = XsensImu(port)
        # Legacy (MT9 / early MTi): calibrated data and orientation quaternion, with sample counter.
        legacy = LegacyLayout(mode=0x0006, settings=0x0001) if kind == "xbus-legacy" else None
        try:
            dev.configure(rate_hz=rate_hz, legacy=legacy)
        except (XbusError, OSError) as exc:
            port.close()
            raise SessionError(f"{url}: {exc}") from None
        return dev

    warm_up()  # the per-sample conversions compiled here, not in the reader thread on its first sample
    return ReconnectingImu(opener, url) if reconnect else opener()


class ReconnectingImu:
    """A serial IMU that survives its port going away (a USB cable pulled, a device reset): on a
    read error it reports ``imu_disconnected`` (to ``monitor``, a
    :class:`sensors.faults.StreamMonitor`), reopens the port every ``retry_s`` with ``opener``
    (for an Xsens device: configured again) and goes on; the episode ends with the first sample
    after it. Samples sent while the port was away are lost; the damage counts add up over all
    connections. ``connection`` counts the openings (record re-anchors its clock on a new one)."""

    def __init__(self, opener: Callable[[], object], name: str, retry_s: float = 0.25, clock=time.monotonic):
        self.opener, self.name, self.retry_s = opener, name, retry_s
        self.clock = clock
        self.monitor = None
        self.reader = opener()  # errors opening the port the first time are the caller's
        self.connection = 1
        self.disconnections = 0
        self._retired: dict[str, int] = {}

    def damage_counts(self) -> dict[str, int]:
        from .faults import imu_damage

        now = imu_damage(self.reader) if self.reader is not None else {}
        return {k: now.get(k, 0) + self._retired.get(k, 0) for k in {**self._retired, **now}}

    @property
    def dropped(self) -> int:
        return self.damage_counts().get("samples missing", 0)

    @property
    def malformed(self) -> int:
        c = self.damage_counts()
        return c.get("bad lines", 0) + c.get("bad messages", 0)

    def _close(self) -> None:
        self._retired = self.damage_counts()
        port = getattr(self.reader, "port", None)
        self.reader = None
        try:
            port.close()
        except Exception:  # noqa: BLE001 - a port that is gone may fail to close; it is dropped
            pass

    def readings(self, stop: Callable[[], bool] = lambda: False):
        import serial

        while not stop():
            try:
                yield from self.reader.readings(stop)
                return
            except (serial.SerialException, OSError) as exc:
                self.disconnections += 1
                self._close()
                if self.monitor is not None:
                    self.monitor.begin("imu_disconnected", self.clock(), f"{self.name}: {exc}")
            while self.reader is None and not stop():
                time.sleep(self.retry_s)
                try:
                    self.reader = self.opener()
                except (SessionError, OSError):
                    continue
                self.connection += 1


def _session_meta(camera_meta: dict, subject: dict, imu_meta: dict, video: bool) -> dict:
    meta = {
        "format": FORMAT,
        "subject": subject,
        "imu": {"euler": "zyx-deg", "reference_to_shoulder": np.eye(3).tolist(), **imu_meta},
        "camera": camera_meta,
        "recording": {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "clock": "monotonic, s from start"},
    }
    if video:
        meta.update(video="video.mjpeg", video_timestamps="video_frames.csv")
    return meta


class _Acquisition:
    """The two acquisition threads of :func:`record`: each reads its device until the recording is
    done, writes what it read (``out_dir`` None: nothing) and counts it in ``stats``. A device error
    ends the recording; what was recorded stays."""

    def __init__(self, out_dir, stats, stop, done, clock, monitor, on_sample, on_read):
        self.out_dir, self.stats, self.stop, self.done, self.clock = out_dir, stats, stop, done, clock
        self.monitor, self.on_sample, self.on_read = monitor, on_sample, on_read
        self.lock = threading.Lock()  # a row is written and counted under it, or not at all
        self.closed = False  # set under the lock when the recording's counts are taken
        # one per loop, set when it has ended (after Ctrl-C, Python 3.11's Thread.join and is_alive
        # can say a thread has ended when it has not: an interrupted join marks it stopped)
        self.ended: list[threading.Event] = []

    def _ended(self) -> threading.Event:
        event = threading.Event()
        self.ended.append(event)
        return event

    def imu_loop(self, imu_reader, ended: threading.Event):
        mapper = ClockMapper()
        table = None
        last = None
        connection = getattr(imu_reader, "connection", 1)
        try:
            for reading in imu_reader.readings(stop=self.done):
                if getattr(imu_reader, "connection", 1) != connection:  # the port was reopened
                    connection = imu_reader.connection
                    mapper.reanchor()
                t = mapper(reading, self.clock())
                if self.monitor is not None:
                    self.monitor.imu(t)
                row = imu_row(t, reading)
                if table is None and self.out_dir is not None:
                    header = ["t", "roll", "pitch", "yaw"]
                    header += ["gyr_x", "gyr_y", "gyr_z"] if reading.gyr is not None else []
                    header += ["acc_x", "acc_y", "acc_z"] if reading.acc is not None else []
                    table = AppendCsv(self.out_dir / "imu.csv", header)
                with self.lock:
                    if self.closed:  # the counts were taken (a join given up on): nothing more
                        break
                    if table is not None:
                        if len(row) != len(table.header):  # a sample without the gyro/acc of the first
                            row = (row[:4] + last[4:])[: len(table.header)] if last else None
                        if row is not None:
                            table.write(row)
                            last = row
                    self.stats.imu_samples += 1
                if self.on_sample is not None:
                    self.on_sample("imu", t, reading)
        except Exception as exc:  # a device error ends the recording, recorded data stays
            self.stats.errors.append(f"imu: {type(exc).__name__}: {exc}")
        finally:
            self.stop.set()
            if table is not None:
                table.close()
            ended.set()

    def camera_loop(self, frames, ended: threading.Event):
        write = self.out_dir is not None
        stamps = AppendCsv(self.out_dir / "video_frames.csv", ["t", "dropped_before"]) if write else None
        video = open(self.out_dir / "video.mjpeg", "xb") if write else None
        try:
            for frame in frames:
                if self.on_read is not None:
                    self.on_read("camera", frame.t)
                if self.done():
                    break
                if self.monitor is not None:
                    self.monitor.frame(frame.t, frame.repeated)
                if write:
                    ok, jpg = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, 90])
                    if not ok:
                        continue
                with self.lock:
                    if self.closed:
                        break
                    if write:
                        video.write(jpg.tobytes())
                        video.flush()
                        stamps.write([frame.t, frame.dropped_before])
                    self.stats.frames += 1
                    self.stats.dropped_frames += frame.dropped_before
                if self.on_sample is not None:
                    self.on_sample("camera", frame.t, frame)
        except Exception as exc:
            self.stats.errors.append(f"camera: {type(exc).__name__}: {exc}")
        finally:
            self.stop.set()
            if write:
                video.close()
                stamps.close()
            ended.set()


def record(
    out_dir: Path,
    imu_reader,
    frames: Iterator | None,
    camera_meta: dict,
    subject: dict,
    seconds: float | None = None,
    stop: threading.Event | None = None,
    clock: Callable[[], float] | None = None,
    imu_meta: dict | None = None,
    on_sample: Callable[[str, float, object], None] | None = None,
    on_read: Callable[[str, float], None] | None = None,
    write: bool = True,
    extra_meta: dict | None = None,
    monitor=None,
) -> RecordStats:
    """Record until ``seconds`` have passed, ``stop`` is set, or a stream ends.

    ``imu_reader`` has ``readings(stop)`` (see :mod:`sensors.serial_imu`); ``frames`` yields
    :class:`sensors.video.Frame` stamped on ``clock`` (the same session clock). ``on_sample(kind,
    t, value)`` is called for each sample as it is written (live fusion taps the stream there),
    ``on_read(kind, t)`` as soon as a camera frame is read (before it is encoded). ``write=False``
    runs the same acquisition without writing anything (``out_dir`` may be None). ``extra_meta``:
    further ``session.json`` blocks to write (live fusion's calibrated ``setup``). ``monitor``
    (a :class:`sensors.faults.StreamMonitor`) is told of every sample and polled every 0.1 s; its
    faults go into ``session.json``'s ``recording.faults`` at the end.
    """
    if write:
        out_dir = Path(out_dir)
        if (out_dir / "session.json").exists():
            raise SessionError(f"{out_dir}: already holds a session; choose another folder")
        out_dir.mkdir(parents=True, exist_ok=True)
    stop = stop or threading.Event()
    clock = clock or SessionClock()
    meta = _session_meta(camera_meta, subject, imu_meta or {}, frames is not None)
    meta.update(extra_meta or {})
    if write:
        atomic_write_text(out_dir / "session.json", json.dumps(meta, indent=2) + "\n")
    stats = RecordStats()
    if isinstance(imu_reader, ReconnectingImu):
        imu_reader.monitor, imu_reader.clock = monitor, clock
    deadline = None if seconds is None else clock() + seconds

    def done() -> bool:
        return stop.is_set() or (deadline is not None and clock() >= deadline)

    run = _Acquisition(out_dir if write else None, stats, stop, done, clock, monitor, on_sample, on_read)
    loops = [("imu", run.imu_loop, imu_reader)]
    if frames is not None:
        loops.append(("camera", run.camera_loop, frames))
    threads = [
        threading.Thread(target=loop, args=(arg, run._ended()), name=name, daemon=True)
        for name, loop, arg in loops
    ]
    t_start = clock()
    for th in threads:
        th.start()
    try:
        while any(th.is_alive() for th in threads):
            for th in threads:
                th.join(timeout=0.1 / len(threads))
            if monitor is not None and not done():
                camera = len(threads) > 1 and threads[1].is_alive()
                monitor.poll(clock(), imu_reader, camera=camera)
    except KeyboardInterrupt:
        stop.set()
        deadline = time.monotonic() + 5.0
        for ended in run.ended:
            ended.wait(timeout=max(deadline - time.monotonic(), 0.0))
    with run.lock:  # what is counted is what is in the files: a thread still running writes no more
        run.closed = True
    stats.seconds = clock() - t_start
    if monitor is not None:
        monitor.close(clock())
        meta["recording"]["faults"] = monitor.summary()
    stats.imu_dropped = getattr(imu_reader, "dropped", 0)
    stats.malformed = getattr(imu_reader, "malformed", 0) + getattr(imu_reader, "bad_messages", 0)
    meta["recording"].update(
        {
            "seconds": stats.seconds,
            "imu_samples": stats.imu_samples,
            "frames": stats.frames,
            "dropped_frames": stats.dropped_frames,
            "imu_dropped_samples": stats.imu_dropped,
            "imu_malformed": stats.malformed,
            "complete": True,
        }
    )
    if write:
        atomic_write_text(out_dir / "session.json", json.dumps(meta, indent=2) + "\n")
    return stats
