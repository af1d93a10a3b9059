"""The Xsens Xbus protocol (MTi / MT9-class devices): frames, data messages, configuration.

Frame: ``0xFA`` preamble, bus id (``0xFF`` for the master device), message id, length (one byte;
``0xFF`` followed by two big-endian bytes for 255 bytes or more), data, checksum. The checksum makes
every byte after the preamble sum to 0 mod 256. All multi-byte values are big-endian.

Data messages decoded here:

- ``MTData2`` (0x36): a sequence of packets ``data id (2 bytes), size (1 byte), payload``. The low
  bits of the data id give the precision (``0x0003``: 0 float32, 3 float64; the fixed-point forms
  1 and 2 are decoded too) and, for orientation, the frame (``0x000C``: ENU 0, NED 4, NWU 8).
  Supported: packet counter 0x1020, sample time fine 0x1060 (10 kHz ticks), quaternion 0x2010
  (w, x, y, z), rotation matrix 0x2020 (column-major: a b c d e f g h i is [[a d g] [b e h] [c f i]]),
  Euler angles 0x2030 (roll, pitch, yaw in degrees, ZYX), acceleration 0x4020 (m/s²), rate of turn
  0x8020 (rad/s), magnetic field 0xC020 (arbitrary units), status word 0xE020. Unknown packets are
  skipped by their size.
- legacy ``MTData`` (0x32), whose layout follows the configured output mode and settings
  (:class:`LegacyLayout`): [temperature] [calibrated acc, gyr, mag] [orientation] [status]
  [sample counter], float32 values.

Orientation ``R`` maps sensor coordinates to the device's reference frame (ENU unless the frame
bits say otherwise); :func:`to_enu` brings NED and NWU outputs to ENU, the frame armtrack's
``imu.csv`` angles are in (then ``imu.reference_to_shoulder`` in ``session.json`` maps it to S).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from .rotations import euler_to_matrix, matrix_to_euler_deg, quat_to_matrix

__all__ = [
    "MID",
    "XDI",
    "Frame",
    "XbusError",
    "StreamDecoder",
    "Sample",
    "LegacyLayout",
    "encode_frame",
    "decode_data",
    "decode_mtdata2",
    "encode_mtdata2",
    "decode_mtdata",
    "encode_mtdata",
    "output_configuration",
    "to_enu",
    "samples_to_imu_table",
    "read_xbus_file",
]

PREAMBLE = 0xFA
MASTER = 0xFF
MAX_DATA = 2048  # longer announced lengths are garbage: resynchronise


class MID:
    """Message ids (acknowledgements are the request id + 1)."""

    ReqDID = 0x00
    DeviceID = 0x01
    GoToMeasurement = 0x10
    GoToMeasurementAck = 0x11
    GoToConfig = 0x30
    GoToConfigAck = 0x31
    MTData = 0x32
    WakeUp = 0x3E
    WakeUpAck = 0x3F
    Error = 0x42
    SetOutputConfiguration = 0xC0
    SetOutputConfigurationAck = 0xC1
    SetOutputMode = 0xD0
    SetOutputModeAck = 0xD1
    SetOutputSettings = 0xD2
    SetOutputSettingsAck = 0xD3
    MTData2 = 0x36


KNOWN_MIDS = frozenset(
    v for k, v in vars(MID).items() if not k.startswith("_") and isinstance(v, int)
) | frozenset(v + 1 for k, v in vars(MID).items() if not k.startswith("_") and isinstance(v, int))


class XDI:
    """MTData2 data identifiers (type part; the low 4 bits carry precision and frame)."""

    PacketCounter = 0x1020
    SampleTimeFine = 0x1060
    Quaternion = 0x2010
    RotationMatrix = 0x2020
    EulerAngles = 0x2030
    Acceleration = 0x4020
    RateOfTurn = 0x8020
    MagneticField = 0xC020
    StatusWord = 0xE020
    FLOAT32, FP1220, FP1632, FLOAT64 = 0, 1, 2, 3
    ENU, NED, NWU = 0x0, 0x4, 0x8


ERROR_CODES = {
    0x03: "invalid period",
    0x04: "invalid message",
    0x1E: "timer overflow",
    0x20: "invalid baud rate",
    0x21: "invalid parameter",
    0x28: "device error",
}


class XbusError(ValueError):
    """A malformed Xbus message or an error reported by the device."""


@dataclass(frozen=True)
class Frame:
    bid: int
    mid: int
    data: bytes


def encode_frame(mid: int, data: bytes = b"", bid: int = MASTER) -> bytes:
    n = len(data)
    header = bytes([bid, mid, n]) if n < 0xFF else bytes([bid, mid, 0xFF, n >> 8, n & 0xFF])
    body = header + bytes(data)
    return bytes([PREAMBLE]) + body + bytes([(-sum(body)) & 0xFF])


@dataclass
class StreamDecoder:
    """Incremental Xbus frame decoder. ``feed(bytes)`` returns the complete frames found so far.

    It resynchronises after garbage or a bad checksum by dropping one byte and searching for the
    next preamble, so no valid frame that follows is lost. A checksum that happens to match on
    garbage (1 in 256) is caught by also requiring a known message id (``known_mids``; None accepts
    any). Counts: ``bad_checksums``, ``skipped_bytes`` (bytes discarded while searching), ``frames``.
    """

    known_mids: frozenset | None = KNOWN_MIDS
    buffer: bytearray = field(default_factory=bytearray)
    frames: int = 0
    bad_checksums: int = 0
    skipped_bytes: int = 0

    def feed(self, chunk: bytes) -> list[Frame]:
        self.buffer += chunk
        out = []
        buf = self.buffer
        while True:
            start = buf.find(PREAMBLE)
            if start < 0:
                self.skipped_bytes += len(buf)
                buf.clear()
                break
            if start:
                self.skipped_bytes += start
                del buf[:start]
            if len(buf) < 4:
                break
            n, head = buf[3], 4
            if n == 0xFF:
                if len(buf) < 6:
                    break
                n, head = (buf[4] << 8) | buf[5], 6
            if n > MAX_DATA:
                self.skipped_bytes += 1
                del buf[:1]
                continue
            total = head + n + 1
            if len(buf) < total:
                break
            if sum(buf[1:total]) & 0xFF or (self.known_mids is not None and buf[2] not in self.known_mids):
                self.bad_checksums += 1
                self.skipped_bytes += 1
                del buf[:1]
                continue
            out.append(Frame(buf[1], buf[2], bytes(buf[head : head + n])))
            self.frames += 1
            del buf[:total]
        return out

    def flush(self) -> list[Frame]:
        """At the end of the stream: the frames still held behind an incomplete header (a last
        frame cut short, or a garbage preamble whose announced length runs past the end), found
        by dropping that header byte by byte. The buffer is empty afterwards."""
        out = self.feed(b"")
        while self.buffer:
            self.skipped_bytes += 1
            del self.buffer[:1]
            out += self.feed(b"")
        return out


# --- MTData2 ----------------------------------------------------------------------------------------


@dataclass
class Sample:
    """One decoded data message. Missing fields are None. ``R``: sensor to reference (ENU after
    :func:`to_enu`); ``euler_deg``: roll, pitch, yaw (ZYX)."""

    counter: int | None = None
    sample_time_fine: int | None = None
    R: np.ndarray | None = None
    quaternion: np.ndarray | None = None
    euler_deg: np.ndarray | None = None
    acc: np.ndarray | None = None
    gyr: np.ndarray | None = None
    mag: np.ndarray | None = None
    status: int | None = None
    frame: str = "ENU"
    temperature: float | None = None


_VECTOR_SIZES = {XDI.Quaternion: 4, XDI.RotationMatrix: 9, XDI.EulerAngles: 3}
_VECTOR_SIZES.update({XDI.Acceleration: 3, XDI.RateOfTurn: 3, XDI.MagneticField: 3})
_FRAMES = {XDI.ENU: "ENU", XDI.NED: "NED", XDI.NWU: "NWU"}
_PRECISION_BYTES = {XDI.FLOAT32: 4, XDI.FP1220: 4, XDI.FP1632: 6, XDI.FLOAT64: 8}


def _decode_reals(payload: bytes, precision: int, count: int) -> np.ndarray:
    if precision == XDI.FLOAT32:
        return np.frombuffer(payload, ">f4", count).astype(float)
    if precision == XDI.FLOAT64:
        return np.frombuffer(payload, ">f8", count).astype(float)
    if precision == XDI.FP1220:
        return np.frombuffer(payload, ">i4", count).astype(float) / 2.0**20
    # FP16.32: a 32-bit fraction then a 16-bit signed integer part, per value.
    out = np.empty(count)
    for k in range(count):
        frac, whole = struct.unpack_from(">Ih", payload, 6 * k)
        out[k] = whole + frac / 2.0**32
    return out


def _encode_reals(values, precision: int) -> bytes:
    values = np.asarray(values, float).ravel()
    if precision == XDI.FLOAT32:
        return values.astype(">f4").tobytes()
    if precision == XDI.FLOAT64:
        return values.astype(">f8").tobytes()
    if precision == XDI.FP1220:
        return np.round(values * 2.0**20).astype(">i4").tobytes()
    out = b""
    for v in values:
        whole = int(np.floor(v))
        out += struct.pack(">Ih", int(round((v - whole) * 2.0**32)) & 0xFFFFFFFF, whole)
    return out


def decode_mtdata2(data: bytes) -> Sample:
    """Decode an MTData2 payload; raises :class:`XbusError` on a packet running past the end."""
    s = Sample()
    k = 0
    while k < len(data):
        if k + 3 > len(data):
            raise XbusError(f"MTData2: truncated packet header at byte {k}")
        did = (data[k] << 8) | data[k + 1]
        size = data[k + 2]
        payload = data[k + 3 : k + 3 + size]
        if len(payload) < size:
            raise XbusError(f"MTData2: packet 0x{did:04X} announces {size} bytes, {len(payload)} left")
        k += 3 + size
        kind, precision, frame = did & 0xFFF0, did & 0x0003, did & 0x000C
        if kind == XDI.PacketCounter and size == 2:
            s.counter = struct.unpack(">H", payload)[0]
        elif kind == XDI.SampleTimeFine and size == 4:
            s.sample_time_fine = struct.unpack(">I", payload)[0]
        elif kind == XDI.StatusWord and size == 4:
            s.status = struct.unpack(">I", payload)[0]
        elif kind in _VECTOR_SIZES:
            count = _VECTOR_SIZES[kind]
            if size != count * _PRECISION_BYTES[precision]:
                raise XbusError(f"MTData2: packet 0x{did:04X} has {size} bytes, expected {count} values")
            v = _decode_reals(payload, precision, count)
            if kind & 0xF000 == 0x2000:
                s.frame = _FRAMES.get(frame, "ENU")
            if kind == XDI.Quaternion:
                s.quaternion = v
                s.R = quat_to_matrix(v)
            elif kind == XDI.RotationMatrix:
                s.R = v.reshape(3, 3).T  # column-major on the wire
            elif kind == XDI.EulerAngles:
                s.euler_deg = v
                if s.R is None:
                    s.R = euler_to_matrix(np.radians(v))
            elif kind == XDI.Acceleration:
                s.acc = v
            elif kind == XDI.RateOfTurn:
                s.gyr = v
            else:
                s.mag = v
    return s


def encode_mtdata2(
    packets: Iterable[tuple[int, object]], precision: int = XDI.FLOAT32, frame: int = XDI.ENU
) -> bytes:
    """MTData2 payload from ``(data id type, value)`` pairs (for emulators and tests)."""
    out = b""
    for kind, value in packets:
        if kind == XDI.PacketCounter:
            out += struct.pack(">HBH", kind, 2, int(value) & 0xFFFF)
        elif kind in (XDI.SampleTimeFine, XDI.StatusWord):
            out += struct.pack(">HBI", kind, 4, int(value) & 0xFFFFFFFF)
        else:
            if kind == XDI.RotationMatrix:
                value = np.asarray(value, float).T  # column-major on the wire
            did = kind | precision | (frame if kind & 0xF000 == 0x2000 else 0)
            payload = _encode_reals(value, precision)
            out += struct.pack(">HB", did, len(payload)) + payload
    return out


def output_configuration(items: Iterable[tuple[int, int]]) -> bytes:
    """SetOutputConfiguration payload: ``(data id, rate Hz)`` pairs (rate 0xFFFF: every sample)."""
    return b"".join(struct.pack(">HH", did, rate) for did, rate in items)


# NED -> ENU and NWU -> ENU reference-frame changes: R_ENU = C @ R_frame.
_TO_ENU = {
    "ENU": np.eye(3),
    "NED": np.array([[0.0, 1, 0], [1, 0, 0], [0, 0, -1]]),
    "NWU": np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]),
}


def to_enu(sample: Sample) -> Sample:
    """The orientation with the reference frame changed to ENU (sensor axes unchanged)."""
    if sample.R is None or sample.frame == "ENU":
        return sample
    C = _TO_ENU[sample.frame]
    R = C @ sample.R
    return Sample(**{**sample.__dict__, "R": R, "frame": "ENU", "euler_deg": matrix_to_euler_deg(R)})


# --- legacy MTData ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class LegacyLayout:
    """The MTData layout set by SetOutputMode / SetOutputSettings (MT9 / MTi legacy mode).

    ``mode`` bits: 0x0001 temperature, 0x0002 calibrated data, 0x0004 orientation, 0x0800 status.
    ``settings`` bits: 0x00000001 sample counter; orientation 0x00 quaternion, 0x04 Euler, 0x08
    matrix (bits 2-3); calibrated data 0x10 no acceleration, 0x20 no rate of turn, 0x40 no
    magnetometer; output format float32 only (bits 8-9 = 0).
    """

    mode: int = 0x0006
    settings: int = 0x00000005

    @classmethod
    def from_messages(cls, mode_payload: bytes, settings_payload: bytes) -> LegacyLayout:
        return cls(struct.unpack(">H", mode_payload)[0], struct.unpack(">I", settings_payload)[0])

    def fields(self) -> list[tuple[str, int]]:
        f = []
        if self.mode & 0x0001:
            f.append(("temperature", 1))
        if self.mode & 0x0002:
            for name, bit in (("acc", 0x10), ("gyr", 0x20), ("mag", 0x40)):
                if not self.settings & bit:
                    f.append((name, 3))
        if self.mode & 0x0004:
            f.append({0x0: ("quaternion", 4), 0x4: ("euler_deg", 3), 0x8: ("matrix", 9)}[self.settings & 0xC])
        return f

    def size(self) -> int:
        n = 4 * sum(c for _, c in self.fields())
        return n + (1 if self.mode & 0x0800 else 0) + (2 if self.settings & 0x1 else 0)


def decode_mtdata(data: bytes, layout: LegacyLayout) -> Sample:
    if layout.settings & 0x300:
        raise XbusError("MTData: only the float32 output format is supported (settings bits 8-9 = 0)")
    if len(data) != layout.size():
        raise XbusError(f"MTData: {len(data)} bytes, the configured layout needs {layout.size()}")
    s = Sample()
    k = 0
    for name, count in layout.fields():
        v = np.frombuffer(data, ">f4", count, k).astype(float)
        k += 4 * count
        if name == "temperature":
            s.temperature = float(v[0])
        elif name == "quaternion":
            s.quaternion, s.R = v, quat_to_matrix(v)
        elif name == "euler_deg":
            s.euler_deg, s.R = v, euler_to_matrix(np.radians(v))
        elif name == "matrix":
            s.R = v.reshape(3, 3).T
        else:
            setattr(s, name, v)
    if layout.mode & 0x0800:
        s.status = data[k]
        k += 1
    if layout.settings & 0x1:
        s.counter = struct.unpack_from(">H", data, k)[0]
    return s


def encode_mtdata(sample: Sample, layout: LegacyLayout) -> bytes:
    out = b""
    for name, _count in layout.fields():
        if name == "temperature":
            v = [sample.temperature or 0.0]
        elif name == "matrix":
            v = np.asarray(sample.R).T
        else:
            v = getattr(sample, name)
        out += np.asarray(v, float).astype(">f4").tobytes()
    if layout.mode & 0x0800:
        out += bytes([int(sample.status or 0) & 0xFF])
    if layout.settings & 0x1:
        out += struct.pack(">H", int(sample.counter or 0) & 0xFFFF)
    return out


# --- files ------------------------------------------------------------------------------------------


@dataclass
class DecodeReport:
    samples: list[Sample]
    frames: int
    bad_checksums: int
    skipped_bytes: int
    bad_messages: int
    dropped_samples: int  # from gaps in the sample counter
    errors: list[str]


def decode_data(frame: Frame, layout: LegacyLayout | None) -> Sample | None:
    """The sample of a data message (MTData2, or legacy MTData with its ``layout``); None for any
    other message. Raises :class:`XbusError` for a data message that does not decode."""
    if frame.mid == MID.MTData2:
        return decode_mtdata2(frame.data)
    if frame.mid == MID.MTData:
        if layout is None:
            raise XbusError("MTData (legacy) before any SetOutputMode/Settings: layout unknown")
        return decode_mtdata(frame.data, layout)
    return None


def decode_stream(
    chunks: Iterable[bytes], layout: LegacyLayout | None = None, decoder: StreamDecoder | None = None
) -> Iterator[tuple[Sample | None, Frame, str | None]]:
    """Frames of a byte stream with their decoded data sample (None for other messages) and an
    error text for a data message that could not be decoded. A legacy stream's layout is taken from
    ``layout`` or from SetOutputMode/Settings messages in the stream."""
    dec = decoder if decoder is not None else StreamDecoder()
    mode = settings = None

    def frames():
        for chunk in chunks:
            yield from dec.feed(chunk)
        yield from dec.flush()  # the end of the stream: nothing held back is lost

    for fr in frames():
        sample, error = None, None
        try:
            sample = decode_data(fr, layout)
        except XbusError as exc:
            error = str(exc)
        if fr.mid == MID.SetOutputMode and len(fr.data) == 2:
            mode = fr.data
        elif fr.mid == MID.SetOutputSettings and len(fr.data) == 4:
            settings = fr.data
        if mode is not None and settings is not None:
            layout = LegacyLayout.from_messages(mode, settings)
            mode = settings = None
        yield sample, fr, error


def counter_gap(previous: int | None, current: int | None, modulo: int = 1 << 16) -> int:
    """Samples missing between two packet counters (wrapping at 2^16)."""
    if previous is None or current is None:
        return 0
    return (current - previous - 1) % modulo


def read_xbus_file(path, layout: LegacyLayout | None = None) -> DecodeReport:
    """Decode a raw Xbus byte log (as captured from the serial port)."""
    from pathlib import Path

    data = Path(path).read_bytes()
    samples, errors = [], []
    dropped = 0
    prev = None
    dec = StreamDecoder()
    chunks = (data[k : k + 4096] for k in range(0, len(data), 4096))
    for sample, fr, error in decode_stream(chunks, layout, dec):
        if error is not None:
            errors.append(f"frame {dec.frames} (message 0x{fr.mid:02X}): {error}")
        if sample is None:
            continue
        samples.append(sample)
        dropped += counter_gap(prev, sample.counter)
        prev = sample.counter if sample.counter is not None else prev
    return DecodeReport(
        samples, dec.frames, dec.bad_checksums, dec.skipped_bytes, len(errors), dropped, errors
    )


def samples_to_imu_table(samples: list[Sample], rate_hz: float | None = None):
    """``imu.csv`` table (t, roll, pitch, yaw in ENU, plus gyr/acc/mag when present). Time from the
    sample time fine (10 kHz ticks) when present, else the packet counter over ``rate_hz``."""
    from .session import Table

    rows = [to_enu(s) for s in samples if s.R is not None]
    if not rows:
        raise XbusError("no orientation samples in the stream (configure quaternion, matrix or Euler output)")
    if all(s.sample_time_fine is not None for s in rows):
        ticks = np.array([s.sample_time_fine for s in rows], float)
        ticks = np.concatenate([[0.0], np.cumsum(np.diff(ticks) % 2.0**32)])
        t = ticks / 10000.0
    elif all(s.counter is not None for s in rows) and rate_hz:
        c = np.array([s.counter for s in rows], float)
        t = np.concatenate([[0.0], np.cumsum(np.diff(c) % 2.0**16)]) / rate_hz
    else:
        raise XbusError("samples carry neither sample time fine nor a packet counter with a known rate")
    euler = matrix_to_euler_deg(np.stack([s.R for s in rows]))
    cols = {"t": t, "roll": euler[:, 0], "pitch": euler[:, 1], "yaw": euler[:, 2]}
    for name in ("gyr", "acc", "mag"):
        if all(getattr(s, name) is not None for s in rows):
            v = np.array([getattr(s, name) for s in rows])
            cols.update({f"{name}_{a}": v[:, i] for i, a in enumerate("xyz")})
    return Table(cols)
