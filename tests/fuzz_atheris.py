"""Coverage-guided fuzzing of the readers with atheris (outside CI; issue 17, part 3).

The same contract as ``tests/test_fuzz.py``: whatever the bytes, a reader returns its result or
raises its documented error; anything else is a crash, which atheris reports with the input that
caused it (saved as ``crash-*`` in the working folder).

    pip install atheris            # a Linux wheel; not a project dependency
    python tests/fuzz_atheris.py xbus -atheris_runs=200000
    python tests/fuzz_atheris.py session|vicon|trc|c3d|text [libFuzzer options]

The user guide's reliability section records the runs made so far (target, inputs, result).
"""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

import atheris
import cv2  # noqa: F401  (the libraries the readers' packages import load uninstrumented:
import jax  # noqa: F401   instrumenting them would take minutes and fuzz nothing of ours)
import numpy  # noqa: F401

with atheris.instrument_imports():
    from sensors.mocap.readers import MocapError, read_c3d, read_trc, read_vicon_csv
    from sensors.serial_imu import TextFormat
    from sensors.session import CAMERA_SCHEMA, IMU_SCHEMA, SessionError, read_table
    from sensors.xsens import StreamDecoder, XbusError, decode_data

SCRATCH = Path(
    tempfile.mkdtemp(prefix="armtrack-fuzz-", dir="/dev/shm" if os.path.isdir("/dev/shm") else None)
)


def _file(data: bytes, name: str) -> Path:
    path = SCRATCH / name
    path.write_bytes(data)
    return path


def xbus(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    cut = fdp.ConsumeIntInRange(0, 64)
    stream = fdp.ConsumeBytes(fdp.remaining_bytes())
    dec = StreamDecoder()
    frames = dec.feed(stream[:cut]) + dec.feed(stream[cut:]) + dec.flush()
    assert not dec.buffer
    for frame in frames:
        try:
            decode_data(frame, None)
        except XbusError:
            pass


def session(data: bytes) -> None:
    path = _file(data, "imu.csv")
    for schema in (IMU_SCHEMA, CAMERA_SCHEMA):
        for policy in ("error", "drop"):
            try:
                read_table(path, schema, on_bad_rows=policy)
            except SessionError:
                pass


def _mocap(reader, name):
    def target(data: bytes) -> None:
        try:
            reader(_file(data, name))
        except MocapError:
            pass

    return target


def text(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    spec = fdp.ConsumeUnicodeNoSurrogates(40)
    try:
        fmt = TextFormat.parse(spec)
    except ValueError:
        fmt = TextFormat()
    fmt.parse_line(fdp.ConsumeUnicodeNoSurrogates(200))


def _seeds(name: str) -> Path:
    """A corpus folder with valid inputs of the target's format, for the fuzzer to mutate (from
    nothing, it rarely gets past a header)."""
    import numpy as np

    from sensors.mocap.readers import MarkerData, write_c3d, write_trc
    from sensors.xsens import MID, XDI, encode_frame, encode_mtdata2

    folder = SCRATCH / f"corpus-{name}"
    folder.mkdir()
    root = Path(__file__).resolve().parents[1]
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-0.5, 0.5, (6, 2, 3))
    markers = MarkerData(["S:RSHO", "S:RWRI"], xyz, 100.0, np.arange(1.0, 7.0), "seed")
    if name == "xbus":
        frames = b"".join(
            encode_frame(
                MID.MTData2,
                encode_mtdata2(
                    [(XDI.PacketCounter, k), (XDI.SampleTimeFine, 100 * k), (XDI.Quaternion, [1, 0, 0, 0])]
                ),
            )
            for k in range(3)
        )
        (folder / "a").write_bytes(bytes([5]) + frames)
    elif name == "session":
        for f in ("imu.csv", "camera.csv"):
            (folder / f).write_bytes((root / "examples/sessions/minimal" / f).read_bytes()[:3000])
    elif name == "vicon":
        (folder / "a").write_bytes((root / "tests/data/ue-adl/ADL001_static.csv").read_bytes()[:3000])
    elif name == "trc":
        write_trc(markers, folder / "a")
    elif name == "c3d":
        write_c3d(markers, folder / "a")
    else:
        (folder / "a").write_bytes(b"euler:t=0,cols=1,2,3,deg,zyx" + b" " * 12 + b"0.01,10.5,-3,170")
    return folder


TARGETS = {
    "xbus": xbus,
    "session": session,
    "vicon": _mocap(read_vicon_csv, "a.csv"),
    "trc": _mocap(read_trc, "a.trc"),
    "c3d": _mocap(read_c3d, "a.c3d"),
    "text": text,
}

if __name__ == "__main__":
    if len(sys.argv) < 2 or sys.argv[1] not in TARGETS:
        sys.exit(f"usage: {sys.argv[0]} {'|'.join(TARGETS)} [libFuzzer options]")
    name = sys.argv.pop(1)
    if not any(not a.startswith("-") for a in sys.argv[1:]):  # no corpus folder given: seed one
        sys.argv.append(str(_seeds(name)))
    atheris.Setup(sys.argv, TARGETS[name])
    atheris.Fuzz()
