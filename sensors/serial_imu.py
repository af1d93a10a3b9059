"""IMUs on a serial port: an Xsens device (Xbus) and line-based text IMUs, through pyserial.

Both readers take a pyserial URL: a device (``/dev/ttyUSB0``, ``COM3``), a pseudo-terminal
(``/dev/pts/5``, what :mod:`sensors.emulators` serves) or any ``serial_for_url`` form
(``socket://host:port``, ``loop://``). Both yield :class:`ImuReading` values stamped with one host
clock (``clock()``, ``time.monotonic`` by default) at reception, and keep counts of what went wrong
instead of raising on bad data.

Text IMUs (a microcontroller printing one sample per line): :class:`TextFormat` says which columns
hold what, in which units and which Euler convention; lines that do not parse (wrong column count,
not numbers, a half line after a reconnect) are counted in ``malformed`` and skipped.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from . import xsens
from .rotations import euler_to_matrix, quat_to_matrix, rotvec_to_matrix

__all__ = ["ImuReading", "RawOrientation", "TextFormat", "TextImu", "XsensImu", "open_port"]


@dataclass(frozen=True)
class ImuReading:
    """One orientation sample: host time (s), ``R`` sensor to reference, and what else came."""

    t: float
    R: np.ndarray
    device_time: float | None = None  # s, from the device when it sends one
    counter: int | None = None
    gyr: np.ndarray | None = None  # rad/s
    acc: np.ndarray | None = None  # m/s²
    mag: np.ndarray | None = None


def open_port(url: str, baudrate: int = 115200, timeout: float = 0.05):
    import serial

    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout)
    except (serial.SerialException, ValueError) as exc:
        from .session import SessionError

        raise SessionError(f"{url}: cannot open serial port ({exc})") from None


@dataclass(frozen=True)
class TextFormat:
    """Column map of a text IMU line. ``kind``: ``euler`` (columns roll, pitch, yaw),
    ``quaternion`` (w, x, y, z), ``matrix`` (r00..r22 row-major), or ``raw`` (only ``gyr`` and
    ``acc`` columns: the orientation is integrated by :class:`TextImu`); ``time`` column index or
    None (host clock only); optional gyro and accelerometer column triples."""

    kind: str = "euler"
    columns: tuple[int, ...] = (1, 2, 3)
    time: int | None = 0
    time_unit: float = 1.0  # seconds per unit of the time column (0.001 for ms)
    angle_unit: str = "deg"  # or "rad"
    convention: str = "zyx"
    gyr: tuple[int, int, int] | None = None
    gyr_unit: float = 1.0  # rad/s per unit (pi/180 for deg/s)
    acc: tuple[int, int, int] | None = None
    acc_unit: float = 1.0  # m/s² per unit (9.80665 for g)
    separator: str | None = ","  # None: whitespace

    @classmethod
    def parse(cls, spec: str) -> TextFormat:
        """``"euler:t=0,cols=1,2,3,deg,zyx"``-style spec for the command line: ``KIND[:opt,...]``
        where options are ``t=I`` (``t=none``), ``ms``, ``cols=I,J,K[,L...]``, ``deg``/``rad``,
        a convention like ``zyx`` or ``xyz``, ``gyr=I,J,K``, ``dps``, ``acc=I,J,K``, ``g``, ``ws``
        (whitespace separated)."""
        kind, _, rest = spec.partition(":")
        if kind not in ("euler", "quaternion", "matrix", "raw"):
            raise ValueError(f"text IMU format {spec!r}: kind must be euler, quaternion, matrix or raw")
        n = {"euler": 3, "quaternion": 4, "matrix": 9, "raw": 0}[kind]
        opts = dict(kind=kind, columns=tuple(range(1, 1 + n)))
        if kind == "raw":
            opts.update(gyr=(1, 2, 3), acc=(4, 5, 6))
        tokens = [t for t in rest.split(",") if t] if rest else []
        k = 0
        while k < len(tokens):
            tok = tokens[k]
            key, eq, val = tok.partition("=")
            if eq and key in ("cols", "gyr", "acc"):
                want = n if key == "cols" else 3
                vals = [val] + tokens[k + 1 : k + want]
                k += want
                try:
                    opts["columns" if key == "cols" else key] = tuple(int(v) for v in vals)
                except ValueError:
                    raise ValueError(
                        f"text IMU format {spec!r}: {key}= expects {want} column numbers"
                    ) from None
                if len(vals) != want:
                    raise ValueError(f"text IMU format {spec!r}: {key}= expects {want} column numbers")
                continue
            if eq and key == "t":
                opts["time"] = None if val == "none" else int(val)
            elif tok == "ms":
                opts["time_unit"] = 1e-3
            elif tok in ("deg", "rad"):
                opts["angle_unit"] = tok
            elif len(tok) == 3 and set(tok) == set("xyz"):
                opts["convention"] = tok
            elif tok == "dps":
                opts["gyr_unit"] = np.pi / 180
            elif tok == "g":
                opts["acc_unit"] = 9.80665
            elif tok == "ws":
                opts["separator"] = None
            else:
                raise ValueError(f"text IMU format {spec!r}: unknown option {tok!r}")
            k += 1
        return cls(**opts)

    def parse_line(self, line: str) -> tuple[float | None, np.ndarray, dict] | None:
        """``(device time s or None, R, extras)`` or None for a malformed line."""
        cells = line.strip().split(self.separator)
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            return None
        need = max([*self.columns, self.time or 0, *(self.gyr or ()), *(self.acc or ())])
        if len(vals) <= need or not all(np.isfinite(vals)):
            return None
        v = np.array([vals[i] for i in self.columns])
        if self.kind == "raw":
            R = None
        elif self.kind == "euler":
            ang = np.radians(v) if self.angle_unit == "deg" else v
            R = euler_to_matrix(ang, self.convention)
        elif self.kind == "quaternion":
            norm = np.linalg.norm(v)
            if not 0.5 < norm < 1.5:
                return None
            R = quat_to_matrix(v)
        else:
            R = v.reshape(3, 3)
            if abs(np.linalg.det(R) - 1.0) > 0.05:
                return None
        extras = {}
        if self.gyr:
            extras["gyr"] = np.array([vals[i] for i in self.gyr]) * self.gyr_unit
        if self.acc:
            extras["acc"] = np.array([vals[i] for i in self.acc]) * self.acc_unit
        t = vals[self.time] * self.time_unit if self.time is not None else None
        return t, R, extras


@dataclass
class RawOrientation:
    """Orientation from raw gyro and accelerometer lines: gyro integration with a complementary
    tilt correction towards the measured gravity (gain ``tilt_gain`` 1/s, only while the
    accelerometer reads within 20 % of g). The heading is the integrated gyro alone and drifts with
    the gyro bias: the filters' heading-bias state takes up a slow drift."""

    tilt_gain: float = 1.0
    R: np.ndarray | None = None
    t: float | None = None

    def update(self, t: float, gyr, acc) -> np.ndarray:
        acc = np.asarray(acc, float)
        up = acc / np.linalg.norm(acc) if np.linalg.norm(acc) > 0 else np.array([0.0, 0.0, 1.0])
        if self.R is None:
            # Tilt from gravity, zero heading: the rotation taking the sensor's "up" to S's z.
            z = np.array([0.0, 0.0, 1.0])
            axis = np.cross(up, z)
            angle = np.arctan2(np.linalg.norm(axis), up @ z)
            self.R = rotvec_to_matrix(axis / (np.linalg.norm(axis) or 1.0) * angle)
            self.t = t
            return self.R
        dt = max(t - self.t, 0.0)
        self.t = t
        w = np.asarray(gyr, float)
        if abs(np.linalg.norm(acc) - 9.80665) < 0.2 * 9.80665:
            predicted = self.R.T @ np.array([0.0, 0.0, 1.0])
            w = w + self.tilt_gain * np.cross(up, predicted)
        self.R = self.R @ rotvec_to_matrix(w * dt)
        return self.R


@dataclass
class TextImu:
    """Reads a text IMU line by line; never raises on a bad line (``malformed`` counts them)."""

    port: object
    format: TextFormat = field(default_factory=TextFormat)
    clock: Callable[[], float] = time.monotonic
    malformed: int = 0
    lines: int = 0
    raw: RawOrientation = field(default_factory=RawOrientation)

    def damage_counts(self) -> dict[str, int]:
        return {"bad lines": self.malformed}

    def readings(self, stop: Callable[[], bool] = lambda: False) -> Iterator[ImuReading]:
        pending = b""
        while not stop():
            chunk = self.port.read(max(1, getattr(self.port, "in_waiting", 0) or 1))
            if not chunk:
                continue
            pending += chunk
            *lines, pending = pending.split(b"\n")
            for raw in lines:
                self.lines += 1
                try:
                    text = raw.decode("ascii").strip()
                except UnicodeDecodeError:
                    self.malformed += 1
                    continue
                if not text or text.startswith("#"):
                    continue
                parsed = self.format.parse_line(text)
                if parsed is None:
                    self.malformed += 1
                    continue
                t_dev, R, extras = parsed
                host = self.clock()
                if R is None:  # raw gyro + accelerometer: integrate
                    R = self.raw.update(t_dev if t_dev is not None else host, extras["gyr"], extras["acc"])
                yield ImuReading(host, R, t_dev, None, **extras)


@dataclass
class XsensImu:
    """An Xsens device over Xbus: configuration, then MTData2 (or legacy MTData) samples.

    Counts: ``decoder.bad_checksums``, ``decoder.skipped_bytes``, ``bad_messages`` (frames with a
    good checksum whose data does not decode), ``dropped`` (gaps in the packet counter).
    """

    port: object
    clock: Callable[[], float] = time.monotonic
    decoder: xsens.StreamDecoder = field(default_factory=xsens.StreamDecoder)
    layout: xsens.LegacyLayout | None = None
    bad_messages: int = 0
    dropped: int = 0
    device_errors: list[str] = field(default_factory=list)
    _pending: list = field(default_factory=list)
    _last_counter: int | None = None

    def damage_counts(self) -> dict[str, int]:
        d = self.decoder
        return {
            "bytes skipped": d.skipped_bytes,
            "bad checksums": d.bad_checksums,
            "bad messages": self.bad_messages,
            "samples missing": self.dropped,
        }

    def send(self, mid: int, data: bytes = b"") -> None:
        self.port.write(xsens.encode_frame(mid, data))
        self.port.flush()

    def request(self, mid: int, data: bytes = b"", timeout: float = 1.0, retries: int = 3) -> bytes:
        """Send a configuration message and wait for its acknowledgement (``mid + 1``); an Error
        message (0x42) raises :class:`xsens.XbusError`. Data frames arriving meanwhile are kept."""
        for _ in range(retries):
            self.send(mid, data)
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                ack = error = None
                for fr in self.decoder.feed(self.port.read(256)):
                    if fr.mid == mid + 1 and ack is None:
                        ack = fr.data
                    elif fr.mid == xsens.MID.Error:
                        code = fr.data[0] if fr.data else -1
                        error = xsens.ERROR_CODES.get(code, f"code 0x{code:02X}")
                    elif fr.mid in (xsens.MID.MTData2, xsens.MID.MTData):
                        self._pending.append((self.clock(), fr))  # data after the ack is kept
                if error is not None:
                    raise xsens.XbusError(f"device refused message 0x{mid:02X}: {error}")
                if ack is not None:
                    return ack
        raise xsens.XbusError(f"no acknowledgement of message 0x{mid:02X} after {retries} tries")

    def configure(self, rate_hz: int = 100, legacy: xsens.LegacyLayout | None = None) -> None:
        """GoToConfig, the output configuration (MTData2: counter, sample time, quaternion, rate of
        turn, acceleration at ``rate_hz``; or the legacy mode/settings), GoToMeasurement."""
        self.request(xsens.MID.GoToConfig)
        if legacy is None:
            items = [(xsens.XDI.PacketCounter, 0xFFFF), (xsens.XDI.SampleTimeFine, 0xFFFF)]
            items += [(xsens.XDI.Quaternion, rate_hz), (xsens.XDI.RateOfTurn, rate_hz)]
            items += [(xsens.XDI.Acceleration, rate_hz)]
            self.request(xsens.MID.SetOutputConfiguration, xsens.output_configuration(items))
        else:
            import struct

            self.request(xsens.MID.SetOutputMode, struct.pack(">H", legacy.mode))
            self.request(xsens.MID.SetOutputSettings, struct.pack(">I", legacy.settings))
            self.layout = legacy
        self._pending.clear()
        self.request(xsens.MID.GoToMeasurement)

    def _reading(self, stamp: float, fr: xsens.Frame) -> ImuReading | None:
        try:
            s = xsens.decode_data(fr, self.layout)
        except xsens.XbusError:
            self.bad_messages += 1
            return None
        if s is None or s.R is None:
            return None
        s = xsens.to_enu(s)
        self.dropped += xsens.counter_gap(self._last_counter, s.counter)
        if s.counter is not None:
            self._last_counter = s.counter
        dev_t = s.sample_time_fine / 10000.0 if s.sample_time_fine is not None else None
        return ImuReading(stamp, s.R, dev_t, s.counter, s.gyr, s.acc, s.mag)

    def readings(self, stop: Callable[[], bool] = lambda: False) -> Iterator[ImuReading]:
        for stamp, fr in self._pending:
            r = self._reading(stamp, fr)
            if r is not None:
                yield r
        self._pending.clear()
        while not stop():
            chunk = self.port.read(max(1, getattr(self.port, "in_waiting", 0) or 1))
            if not chunk:
                continue
            stamp = self.clock()
            for fr in self.decoder.feed(chunk):
                if fr.mid == xsens.MID.Error:
                    self.device_errors.append(fr.data.hex())
                    continue
                r = self._reading(stamp, fr)
                if r is not None:
                    yield r
