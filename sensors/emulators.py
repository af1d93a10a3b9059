"""Device emulators for tests and demos: an Xsens Xbus device and a text IMU on a pseudo-terminal.

Each emulator opens a pseudo-terminal pair (POSIX) and serves the device side on a thread; drivers
open ``emulator.path`` (e.g. ``/dev/pts/7``) like a real serial port. The IMU stream is played back
from a session's ``imu.csv`` table at real-time rate (``speed`` > 1 plays faster; ``speed=None`` as
fast as the port takes it). :class:`Corruption` injects bit flips, dropped bytes, truncated frames
and garbage, and records which samples it touched so tests can check that every intact sample
still arrives.
"""

from __future__ import annotations

import os
import select
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from . import xsens
from .rotations import euler_to_matrix, matrix_to_euler_deg, matrix_to_quat

__all__ = ["Corruption", "Playback", "XbusEmulator", "TextImuEmulator", "LoopedVideo", "FaultyCamera"]


@dataclass(frozen=True)
class Playback:
    """Which of a table's rows is played at step ``k`` and when (s after the first row).

    ``seconds=None`` plays the table once. Otherwise it is played forwards, backwards, forwards ...
    (a ping-pong: the motion stays continuous, only its direction reverses at the ends) until
    ``seconds`` of play time, so that a short recording stands in for hours of data (soak runs)."""

    t: np.ndarray
    seconds: float | None = None

    def step(self, k: int) -> tuple[int, float, bool] | None:
        """``(row, play time, backwards)`` of step ``k``, or None once the playback is over."""
        t, n = self.t, len(self.t)
        if self.seconds is None or n < 2:
            return (k, float(t[k] - t[0]), False) if k < n else None
        per, span = 2 * (n - 1), float(t[-1] - t[0])
        cycle, m = divmod(k, per)
        if m < n:
            row, offset, back = m, float(t[m] - t[0]), False
        else:
            row = per - m
            offset, back = span + float(t[-1] - t[row]), True
        at = 2 * span * cycle + offset
        return (row, at, back) if at <= self.seconds else None


@dataclass
class Corruption:
    """Per message probabilities of damage; ``touched`` lists the sample indices damaged."""

    bit_flip: float = 0.0
    drop_byte: float = 0.0
    truncate: float = 0.0
    garbage: float = 0.0  # random bytes inserted before a message (never damages the message)
    seed: int = 0
    steps: tuple[int, int] | None = None  # only messages a <= index < b (a burst); None: all
    touched: list[int] = field(default_factory=list)

    def __post_init__(self):
        self._rng = np.random.default_rng(self.seed)

    def apply(self, index: int, data: bytes) -> bytes:
        if self.steps is not None and not self.steps[0] <= index < self.steps[1]:
            return data
        rng = self._rng
        out = bytearray(data)
        damaged = False
        if rng.random() < self.bit_flip:
            k = int(rng.integers(len(out)))
            out[k] ^= 1 << int(rng.integers(8))
            damaged = True
        if rng.random() < self.drop_byte and len(out) > 1:
            del out[int(rng.integers(len(out)))]
            damaged = True
        if rng.random() < self.truncate and len(out) > 2:
            out = out[: int(rng.integers(1, len(out) - 1))]
            damaged = True
        if rng.random() < self.garbage:
            out = bytearray(rng.integers(0, 256, int(rng.integers(1, 20)), dtype=np.uint8).tobytes()) + out
        if damaged:
            self.touched.append(index)
        return bytes(out)


class _PtyDevice:
    """The device side of a pseudo-terminal. ``stable_path``: ``path`` is a symlink (in a
    temporary folder) to the current terminal, which :meth:`disconnect` takes away and brings back
    as a new terminal behind the same name, like a replugged adapter under ``/dev/serial/by-id``."""

    def __init__(self, speed: float | None = 1.0, stable_path: bool = False):
        import tempfile

        self._lock = threading.RLock()
        self._link = None
        if stable_path:
            self._link_dir = tempfile.mkdtemp(prefix="armtrack-emu-")
            self._link = os.path.join(self._link_dir, "ttyEMU0")
        self.master = self._slave = None
        self._open_pty()
        self.speed = speed
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0  # samples sent
        self.done = threading.Event()  # the whole stream has been sent
        self.paused = threading.Event()  # set: the device goes quiet (tests: "everything sent arrived")
        # (monotonic time, seconds away, samples sent until then)
        self.disconnections: list[tuple[float, float, int]] = []

    def _open_pty(self) -> None:
        import tty

        master, slave = os.openpty()
        tty.setraw(slave)
        tty.setraw(master)
        real = os.ttyname(slave)
        if self._link is not None:
            tmp = self._link + ".new"
            os.symlink(real, tmp)
            os.replace(tmp, self._link)
        with self._lock:
            self.master, self._slave = master, slave
        self.path = self._link or real

    def _close_pty(self) -> None:
        if self._link is not None:
            # The name goes first, as a pulled adapter's does: once the terminal is closed the kernel
            # may give its number to another process's terminal, which a reader reopening the name
            # would otherwise reach (two runs side by side read each other's streams).
            try:
                os.unlink(self._link)
            except FileNotFoundError:
                pass
        with self._lock:
            fds, self.master, self._slave = (self.master, self._slave), None, None
        for fd in fds:
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass

    @property
    def connected(self) -> bool:
        return self.master is not None

    def disconnect(self, seconds: float) -> None:
        """Pull the cable for ``seconds``: the terminal goes away (the driver's read fails, what
        was in flight is lost), then a new one appears behind ``path`` (``stable_path=True``) and
        the device powers up again (:meth:`_power_on`)."""
        if self._link is None:
            raise ValueError("disconnect needs stable_path=True (the device comes back under its name)")
        self._close_pty()
        self.disconnections.append((time.monotonic(), seconds, self.sent))

        def back():
            if not self._stop.is_set():
                self._open_pty()
                self._power_on()

        timer = threading.Timer(seconds, back)
        timer.daemon = True
        timer.start()

    def _power_on(self) -> None:
        """What the device does when it comes back after :meth:`disconnect`."""

    def start(self):
        self._thread = threading.Thread(target=self._serve, daemon=True, name=type(self).__name__)
        self._thread.start()
        return self

    def stop(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._close_pty()
        if self._link is not None:
            import shutil

            shutil.rmtree(self._link_dir, ignore_errors=True)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def _write(self, data: bytes) -> bool:
        """Write all of ``data``; False when the terminal is away (the data is lost)."""
        view = memoryview(data)
        while view and not self._stop.is_set():
            fd = self.master
            if fd is None:
                return False
            try:
                _, w, _ = select.select([], [fd], [], 0.05)
                if w:
                    n = os.write(fd, view)
                    view = view[n:]
            except (OSError, ValueError):  # closed under us by disconnect()
                return False
        return True

    def _read(self, timeout: float) -> bytes:
        fd = self.master
        if fd is None:
            time.sleep(max(min(timeout, 0.05), 0.0))
            return b""
        try:
            r, _, _ = select.select([fd], [], [], max(timeout, 0.0))
            if not r:
                return b""
            return os.read(fd, 4096)
        except (OSError, ValueError):
            return b""

    def _serve(self):
        raise NotImplementedError


def _imu_arrays(imu) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    t = np.asarray(imu["t"], float)
    rpy = np.radians(imu.stack("roll", "pitch", "yaw"))
    R = euler_to_matrix(rpy)
    gyr = imu.stack("gyr_x", "gyr_y", "gyr_z") if "gyr_x" in imu else None
    acc = imu.stack("acc_x", "acc_y", "acc_z") if "acc_x" in imu else None
    return t, R, gyr, acc


class XbusEmulator(_PtyDevice):
    """An MTi-like device: starts in configuration state; answers ReqDID, GoToConfig,
    SetOutputConfiguration, SetOutputMode/Settings, GoToMeasurement (with acknowledgements) and
    anything else with an Error message (0x04 invalid message). In measurement it streams the
    table's samples as MTData2 (quaternion, rate of turn, acceleration, packet counter and sample
    time fine), or as legacy MTData when SetOutputMode/Settings were the last configuration.
    ``precision``/``frame`` choose the MTData2 float format and orientation frame bits."""

    DEVICE_ID = 0x03880001

    def __init__(
        self,
        imu,
        speed: float | None = 1.0,
        corruption: Corruption | None = None,
        precision: int = xsens.XDI.FLOAT32,
        frame: int = xsens.XDI.ENU,
        skip_counter: tuple[int, ...] = (),
        seconds: float | None = None,
        stable_path: bool = False,
        keep_sent: bool = False,
    ):
        super().__init__(speed, stable_path)
        self.t, self.R, self.gyr, self.acc = _imu_arrays(imu)
        self._frames: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # per output frame
        self.playback = Playback(self.t, seconds)  # seconds: ping-pong for that long (soak runs)
        self.corruption = corruption
        self.precision, self.frame = precision, frame
        self.skip_counter = set(skip_counter)  # samples the "device" drops (counter still advances)
        self.measuring = False
        self.layout: xsens.LegacyLayout | None = None
        self._mode = self._settings = None
        self.configured: list[int] = []  # message ids received, in order
        self.config_at: list[int] = []  # ``sent`` when each GoToConfig came (a reader (re)configuring)
        # keep_sent: the stream's steps written to the terminal (tests: what reached the driver)
        self.sent_rows: list[int] | None = [] if keep_sent else None
        self.sent_at: list[float] | None = [] if keep_sent else None  # time.monotonic() of each
        self._k = 0  # the stream's step now
        self._k_on, self._at_on = 0, 0.0  # step and play time when the device last powered up
        self._in_frame()

    def _payload(self, k: int, row: int | None = None, at: float = 0.0, back: bool = False):
        """``(mid, data)`` of step ``k`` of the stream: table row ``row`` at play time ``at`` (s,
        by default those of :attr:`playback`); played backwards, the rate of turn changes sign."""
        if row is None:
            row, at, back = self.playback.step(k)
        R, q, euler = (a[row] for a in self._in_frame())
        k, at = k - self._k_on, at - self._at_on  # the device counts from its power-up
        ticks = int(round(at * 10000)) & 0xFFFFFFFF
        gyr = None if self.gyr is None else (-self.gyr[row] if back else self.gyr[row])
        if self.layout is not None:
            s = xsens.Sample(counter=k & 0xFFFF, R=R, quaternion=q, euler_deg=euler)
            s.acc = self.acc[row] if self.acc is not None else np.zeros(3)
            s.gyr = gyr if gyr is not None else np.zeros(3)
            s.mag = np.array([0.3, 0.0, -0.4])
            return xsens.MID.MTData, xsens.encode_mtdata(s, self.layout)
        packets = [(xsens.XDI.PacketCounter, k), (xsens.XDI.SampleTimeFine, ticks), (xsens.XDI.Quaternion, q)]
        if gyr is not None:
            packets.append((xsens.XDI.RateOfTurn, gyr))
        if self.acc is not None:
            packets.append((xsens.XDI.Acceleration, self.acc[row]))
        packets.append((xsens.XDI.StatusWord, 0))
        return xsens.MID.MTData2, xsens.encode_mtdata2(packets, self.precision, self.frame)

    def _in_frame(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The table's orientations in the output frame: matrices, quaternions and Euler angles
        (deg), converted once for the whole table (not per sample in the streaming thread)."""
        if self.frame not in self._frames:
            R = self.R
            if self.frame != xsens.XDI.ENU:
                R = np.linalg.inv(xsens._TO_ENU[{4: "NED", 8: "NWU"}[self.frame]]) @ R
            self._frames[self.frame] = (R, matrix_to_quat(R), matrix_to_euler_deg(R))
        return self._frames[self.frame]

    def _handle(self, fr: xsens.Frame):
        M = xsens.MID
        self.configured.append(fr.mid)
        reply = None
        if fr.mid == M.GoToConfig:
            self.config_at.append(self.sent)
            self.measuring = False
            reply = (M.GoToConfigAck, b"")
        elif fr.mid == M.ReqDID:
            reply = (M.DeviceID, struct.pack(">I", self.DEVICE_ID))
        elif fr.mid == M.SetOutputConfiguration and not self.measuring:
            self.layout = None
            reply = (M.SetOutputConfigurationAck, fr.data)
        elif fr.mid == M.SetOutputMode and not self.measuring and len(fr.data) == 2:
            self._mode = fr.data
            reply = (M.SetOutputModeAck, b"")
        elif fr.mid == M.SetOutputSettings and not self.measuring and len(fr.data) == 4:
            self._settings = fr.data
            reply = (M.SetOutputSettingsAck, b"")
        elif fr.mid == M.GoToMeasurement:
            if self._mode is not None and self._settings is not None:
                self.layout = xsens.LegacyLayout.from_messages(self._mode, self._settings)
                self._mode = self._settings = None
            self.measuring = True
            reply = (M.GoToMeasurementAck, b"")
        else:
            reply = (M.Error, bytes([0x04]))
        self._write(xsens.encode_frame(*reply))

    def _power_on(self) -> None:
        """Back from a disconnection: it measures with its stored configuration (as an MTi does at
        power-up), its packet counter and sample time starting from zero."""
        now = self.playback.step(self._k)
        self._k_on, self._at_on = self._k, (now[1] if now else 0.0)
        self.measuring = True

    def _serve(self):
        dec = xsens.StreamDecoder(known_mids=None)  # a device answers unknown messages with an error
        start = None
        now = self.playback.step(0)
        while not self._stop.is_set():
            streaming = (self.measuring or not self.connected) and now is not None
            if streaming and not self.paused.is_set():
                if start is None:
                    start = time.monotonic() - now[1] / (self.speed or 1.0)
                due = start + now[1] / self.speed if self.speed else time.monotonic()
                wait = due - time.monotonic()
                incoming = self._read(wait) if wait > 0 else self._read(0.0)
            else:
                if now is None:
                    self.done.set()
                incoming = self._read(0.05)
                wait = 1.0
            for fr in dec.feed(incoming):
                self._handle(fr)
            if streaming and wait <= 0 and not self.paused.is_set():
                k = self._k
                if k not in self.skip_counter and self.connected:  # unplugged: the motion goes on
                    msg = xsens.encode_frame(*self._payload(k, *now))
                    if self.corruption is not None:
                        msg = self.corruption.apply(k, msg)
                    if self._write(msg):
                        self.sent += 1
                        if self.sent_rows is not None:
                            self.sent_rows.append(k)
                            self.sent_at.append(time.monotonic())
                self._k = k + 1
                now = self.playback.step(self._k)


class TextImuEmulator(_PtyDevice):
    """A microcontroller printing ``t,roll,pitch,yaw`` (s, deg, ZYX) per line from the table;
    ``bad_lines`` is the fraction of lines replaced by junk (their steps in ``touched``);
    ``seconds`` plays the table forwards and backwards that long (:class:`Playback`).
    It starts printing on :meth:`play` (opening a serial port flushes what was sent before)."""

    def __init__(
        self,
        imu,
        speed: float | None = 1.0,
        bad_lines: float = 0.0,
        seed: int = 0,
        stable_path: bool = False,
        seconds: float | None = None,
    ):
        super().__init__(speed, stable_path)
        self.imu = imu
        self.playback = Playback(np.asarray(imu["t"], float), seconds)  # seconds: ping-pong
        self.bad_lines = bad_lines
        self.rng = np.random.default_rng(seed)
        self.touched: list[int] = []
        self._play = threading.Event()

    def play(self):
        self._play.set()

    def _serve(self):
        while not self._play.wait(0.05):
            if self._stop.is_set():
                return
        t0 = float(self.playback.t[0])
        rpy = self.imu.stack("roll", "pitch", "yaw")
        start = time.monotonic()
        junk = [b"ERR sensor timeout", b"1.0,2.0", b"nan,nan,nan,nan", b"\xff\xfe\x00garbage", b"12,ab,3,4"]
        k = 0
        while (now := self.playback.step(k)) is not None:
            row, at, _ = now
            if self._stop.is_set():
                return
            if self.speed:
                wait = start + at / self.speed - time.monotonic()
                if wait > 0:
                    self._stop.wait(wait)
            if self.rng.random() < self.bad_lines:
                line = junk[int(self.rng.integers(len(junk)))]
                self.touched.append(k)
            else:
                r = rpy[row]
                line = f"{t0 + at:.4f},{r[0]:.4f},{r[1]:.4f},{r[2]:.4f}".encode()
            if self._write(line + b"\n"):
                self.sent += 1
            k += 1
        self.done.set()


class LoopedVideo:
    """A ``cv2.VideoCapture``-like clip played forwards, backwards, forwards ... for ``seconds``
    (:class:`Playback`), e.g. a 30 s rendered clip standing in for an hour of camera (soak runs).
    The clip's frames are kept JPEG-encoded (as an MJPG webcam delivers them) and decoded on
    each ``read()``; ``CAP_PROP_POS_MSEC`` is the play time."""

    def __init__(self, path, seconds: float, fps: float | None = None):
        import cv2

        cap = cv2.VideoCapture(str(path))
        self.fps = float(fps or cap.get(cv2.CAP_PROP_FPS) or 30.0)
        self._jpeg = []
        while True:
            ok, image = cap.read()
            if not ok:
                break
            self._jpeg.append(cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes())
        cap.release()
        if not self._jpeg:
            raise OSError(f"{path}: no frames")
        self.playback = Playback(np.arange(len(self._jpeg)) / self.fps, seconds)
        self._k, self._at = 0, 0.0

    def isOpened(self) -> bool:  # noqa: N802 (cv2's name)
        return True

    def read(self):
        import cv2

        now = self.playback.step(self._k)
        if now is None:
            return False, None
        self._k += 1
        row, self._at, _ = now
        return True, cv2.imdecode(np.frombuffer(self._jpeg[row], np.uint8), cv2.IMREAD_COLOR)

    def get(self, prop: int) -> float:
        import cv2

        if prop == cv2.CAP_PROP_POS_MSEC:
            return 1000.0 * self._at
        if prop == cv2.CAP_PROP_FPS:
            return self.fps
        return 0.0

    def release(self) -> None:
        self._jpeg = []


class FaultyCamera:
    """A ``cv2.VideoCapture``-like wrapper that fails the way webcams do, at given times of the
    video (s): ``stalls`` ``[(a, b)]``: no frame from a to b (a camera that stops delivering);
    ``slow`` ``[(a, b, fps)]``: only ``fps`` frames per second (dim light); ``freezes``
    ``[(a, b)]``: the picture at a delivered again until b (a camera stuck on its last image)."""

    def __init__(self, capture, stalls=(), slow=(), freezes=()):
        self.capture = capture
        self.stalls, self.slow, self.freezes = list(stalls), list(slow), list(freezes)
        self._kept: float | None = None
        self._frozen = None

    def isOpened(self) -> bool:  # noqa: N802 (cv2's name)
        return self.capture.isOpened()

    def read(self):
        import cv2

        while True:
            ok, image = self.capture.read()
            if not ok:
                return ok, image
            at = self.capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            if any(a <= at < b for a, b in self.stalls):
                continue
            rate = next((f for a, b, f in self.slow if a <= at < b), None)
            if rate is not None and self._kept is not None and at - self._kept < 1.0 / rate - 1e-6:
                continue
            if any(a <= at < b for a, b in self.freezes):
                if self._frozen is None:
                    self._frozen = image.copy()
                image = self._frozen.copy()
            else:
                self._frozen = None
            self._kept = at
            return ok, image

    def get(self, prop: int) -> float:
        return self.capture.get(prop)

    def release(self) -> None:
        self.capture.release()
