"""Property tests of the readers on random and mutated input (issue 17, part 3).

Every reader of outside data either returns its result or raises its documented error
(``XbusError`` from the Xbus decoders, ``SessionError`` from the session readers, ``MocapError``
from the motion-capture readers, ``ValueError`` from a text-IMU format spec), whatever the bytes;
and valid frames or rows embedded in garbage are all recovered. The example counts are in
``EXAMPLES`` (the user guide's reliability section quotes them); ``tests/fuzz_atheris.py`` runs the
same targets under a coverage-guided fuzzer, outside CI.
"""

import math
import os
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from sensors.mocap.readers import (
    MarkerData,
    MocapError,
    read_c3d,
    read_trc,
    read_vicon_csv,
    write_c3d,
    write_trc,
)
from sensors.serial_imu import TextFormat, TextImu
from sensors.session import CAMERA_SCHEMA, IMU_SCHEMA, SessionError, read_table
from sensors.xsens import (
    KNOWN_MIDS,
    MID,
    PREAMBLE,
    Frame,
    StreamDecoder,
    XbusError,
    decode_data,
    decode_stream,
    encode_frame,
)
from tests.paths import DATA

EXAMPLES = int(os.environ.get("ARMTRACK_FUZZ_EXAMPLES", "150"))  # per property (150 in CI)
FUZZ = settings(
    max_examples=EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

# --- Xbus -------------------------------------------------------------------------------------------

frames_st = st.lists(
    st.tuples(
        st.sampled_from(sorted(KNOWN_MIDS)),
        st.one_of(st.binary(max_size=40), st.binary(min_size=255, max_size=300)),  # plain, extended length
    ),
    min_size=1,
    max_size=8,
)
garbage_st = st.binary(max_size=60).map(lambda b: b.replace(bytes([PREAMBLE]), b""))


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    edges = sorted({0, len(data), *(c % (len(data) + 1) for c in cuts)})
    return [data[a:b] for a, b in zip(edges, edges[1:], strict=False)]


@FUZZ
@given(frames_st, st.lists(garbage_st, min_size=9, max_size=9), st.lists(st.integers(0, 10_000), max_size=6))
def test_xbus_frames_between_garbage_are_all_recovered(frames, garbage, cuts):
    """Garbage (no preamble byte in it) before, between and after frames, the stream cut into
    random chunks: every frame comes out, in order, and every garbage byte is counted skipped."""
    stream = garbage[0] + b"".join(
        encode_frame(mid, data) + g for (mid, data), g in zip(frames, garbage[1:], strict=False)
    )
    dec = StreamDecoder()
    out = [f for chunk in _chunks(stream, cuts) for f in dec.feed(chunk)] + dec.flush()
    assert [(f.mid, f.data) for f in out] == frames
    assert dec.skipped_bytes == sum(map(len, garbage[: len(frames) + 1])) and dec.frames == len(frames)


mutation_st = st.lists(
    st.tuples(st.integers(0, 10_000), st.sampled_from(["flip", "insert", "delete"]), st.integers(0, 255)),
    min_size=1,
    max_size=6,
)


def _mutate(data: bytes, mutations) -> tuple[bytes, set[int]]:
    """``data`` with byte flips, insertions and deletions; the original positions touched (an
    insertion at p touches p; one at a frame's first byte lies before the frame: see below)."""
    buf, touched = bytearray(data), set()
    once = {pos % (len(data) + 1): (op, value) for pos, op, value in mutations}  # one per position
    for p, (op, value) in sorted(once.items(), reverse=True):  # from the end: positions stay valid
        if op == "insert":
            buf[p:p] = bytes([value])
            touched.add(p - 0.5)
        elif p < len(data):
            if op == "flip":
                buf[p] ^= value or 1
            else:
                del buf[p]
            touched.add(p)
    return bytes(buf), touched


@FUZZ
@given(frames_st, mutation_st, st.lists(st.integers(0, 10_000), max_size=4))
def test_xbus_mutated_streams_lose_only_the_frames_they_touch(frames, mutations, cuts):
    """Byte flips, insertions and deletions: the decoder never raises, and every frame whose bytes
    were not touched is recovered, unless the mutations forged a frame (a checksum and a message
    id that happen to match, about 1 in 2,000 per false preamble), which hypothesis skips."""
    encoded = [encode_frame(mid, data) for mid, data in frames]
    stream = b"".join(encoded)
    mutated, touched = _mutate(stream, mutations)
    dec = StreamDecoder()
    out = [(f.mid, f.data) for chunk in _chunks(mutated, cuts) for f in dec.feed(chunk)] + [
        (f.mid, f.data) for f in dec.flush()
    ]
    assume(all(f in frames for f in out))  # no forged frame
    start, intact = 0, []
    for frame, raw in zip(frames, encoded, strict=True):
        if not any(start - 0.5 < p < start + len(raw) for p in touched):
            intact.append(frame)
        start += len(raw)
    it = iter(out)
    assert all(any(f == g for g in it) for f in intact)  # the intact frames, in order


def test_a_false_header_at_the_end_of_a_file_holds_no_frame_back():
    """A garbage preamble announcing a long frame just before the last frames: the decoder waits
    for bytes that never come; at the end of the stream flush() finds the frames behind it."""
    last = encode_frame(MID.MTData2, b"\x10\x20\x02\x00\x07")
    stream = bytes([PREAMBLE, 0xFF, MID.MTData2, 200]) + last + last
    dec = StreamDecoder()
    assert dec.feed(stream) == []
    assert [f.data for f in dec.flush()] == [b"\x10\x20\x02\x00\x07"] * 2
    assert dec.buffer == bytearray() and dec.skipped_bytes == 4
    samples = [s for s, _, _ in decode_stream([stream])]
    assert [s.counter for s in samples] == [7, 7]


@FUZZ
@given(st.sampled_from([MID.MTData2, MID.MTData, MID.SetOutputMode]), st.binary(max_size=120))
def test_xbus_data_messages_of_random_bytes_decode_or_raise_xbus_error(mid, data):
    """A data message decodes to a sample whose fields have their documented shapes, or raises
    XbusError with a one-line message; a message that is not data gives None."""
    try:
        sample = decode_data(Frame(0xFF, mid, data), None)
    except XbusError as exc:
        assert mid != MID.SetOutputMode and str(exc) and "\n" not in str(exc)
        return
    if mid == MID.SetOutputMode:
        assert sample is None
        return
    _assert_sample_shapes(sample)


def _assert_sample_shapes(sample):
    shapes = {"R": (3, 3), "quaternion": (4,), "euler_deg": (3,), "acc": (3,), "gyr": (3,), "mag": (3,)}
    for name, shape in shapes.items():
        value = getattr(sample, name)
        assert value is None or np.shape(value) == shape, (name, value)
    assert sample.counter is None or 0 <= sample.counter <= 0xFFFF
    assert sample.frame in ("ENU", "NED", "NWU")


@FUZZ
@given(
    st.lists(
        st.tuples(st.integers(0, 0xFFFF), st.binary(max_size=40)),
        max_size=6,
    )
)
def test_mtdata2_packets_with_any_ids_and_sizes_decode_or_raise_xbus_error(packets):
    data = b"".join(struct.pack(">HB", did, len(p)) + p for did, p in packets)
    try:
        sample = decode_data(Frame(0xFF, MID.MTData2, data), None)
    except XbusError as exc:
        assert str(exc) and "\n" not in str(exc)
        return
    _assert_sample_shapes(sample)
    if not packets:
        assert sample.R is None and sample.counter is None  # an empty message holds nothing


# --- text IMU ---------------------------------------------------------------------------------------


class _Port:
    def __init__(self, data: bytes, cuts: list[int]):
        self.chunks = _chunks(data, cuts)

    def read(self, _n):
        return self.chunks.pop(0) if self.chunks else b""


def _valid_lines(n, rng_seed):
    rng = np.random.default_rng(rng_seed)
    ang = rng.uniform(-80, 80, (n, 3))
    return [f"{0.01 * k:.2f},{a:.4f},{b:.4f},{c:.4f}" for k, (a, b, c) in enumerate(ang)], ang


@FUZZ
@given(
    st.integers(1, 12),
    st.integers(0, 1000),
    st.lists(st.binary(max_size=30), min_size=13, max_size=13),
    st.lists(st.integers(0, 10_000), max_size=6),
)
def test_text_imu_lines_between_garbage_lines_are_all_recovered(n, seed, garbage, cuts):
    """Valid lines with garbage lines between them (any bytes, newlines included): each valid line
    gives its reading; a garbage line that happens to parse gives an extra one, nothing is lost."""
    lines, ang = _valid_lines(n, seed)
    stream = b"\n".join(g + b"\n" + line.encode() for g, line in zip(garbage, lines, strict=False)) + b"\n"
    port = _Port(stream, cuts)
    reader = TextImu(port, TextFormat.parse("euler:t=0,cols=1,2,3,deg,zyx"), clock=lambda: 0.0)
    got = list(reader.readings(stop=lambda: not port.chunks))
    want = [round(0.01 * k, 2) for k in range(n)]
    times = iter([r.device_time for r in got])
    assert all(any(t == w for t in times) for w in want)


@FUZZ
@given(st.text(max_size=60))
def test_text_imu_format_specs_parse_or_raise_value_error(spec):
    """A spec parses to a format of a known kind with as many columns as the kind needs, or raises
    ValueError naming the spec."""
    try:
        fmt = TextFormat.parse(spec)
    except ValueError as exc:
        assert repr(spec) in str(exc) or "text IMU format" in str(exc), str(exc)
        return
    assert fmt.kind in ("euler", "quaternion", "matrix", "raw") and spec.startswith(fmt.kind)
    need = {"euler": 3, "quaternion": 4, "matrix": 9, "raw": 0}[fmt.kind]
    assert len(fmt.columns) >= need and fmt.angle_unit in ("deg", "rad")
    if fmt.kind == "raw":
        assert fmt.gyr is not None and fmt.acc is not None


@FUZZ
@given(st.text(max_size=80), st.sampled_from(["euler", "quaternion", "matrix", "raw:gyr=1,2,3,acc=4,5,6"]))
def test_text_imu_lines_of_random_text_parse_or_give_none(line, kind):
    out = TextFormat.parse(kind).parse_line(line)
    assert out is None or (len(out) == 3 and (out[1] is None or np.isfinite(out[1]).all()))


# --- session CSVs -----------------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=300), st.sampled_from(["error", "drop"]))
def test_session_csvs_of_random_bytes_read_or_raise_session_error(tmp_path, data, policy):
    path = tmp_path / "imu.csv"
    path.write_bytes(data)
    try:
        table = read_table(path, IMU_SCHEMA, on_bad_rows=policy)
    except SessionError:
        return
    assert np.all(np.diff(table["t"]) > 0) and all(np.isfinite(table[c]).all() for c in IMU_SCHEMA.required)


@FUZZ
@given(st.text(alphabet='0123456789.,-e+nafiINF \t;"\n\r', max_size=200), st.sampled_from(["error", "drop"]))
def test_session_csvs_of_number_like_text_read_or_raise_session_error(tmp_path, text, policy):
    path = tmp_path / "camera.csv"
    path.write_text("t,u,v\n" + text)
    try:
        table = read_table(path, CAMERA_SCHEMA, on_bad_rows=policy)
    except SessionError:
        return
    u, v = table["u"], table["v"]
    assert np.all(np.diff(table["t"]) > 0) and np.array_equal(np.isnan(u), np.isnan(v))
    assert not np.isinf(u).any() and not np.isinf(v).any()


bad_cell_st = st.sampled_from(["", "nan", "NaN", "inf", "-inf", "x", "1.2.3", "0x10", "--1", "1e400"])


@st.composite
def garbage_row_st(draw):
    """A row that is not a valid imu.csv row: a bad cell, a wrong cell count, or random text."""
    kind = draw(st.sampled_from(["cell", "count", "text"]))
    if kind == "cell":
        cells = [str(draw(st.floats(-1e3, 1e3))) for _ in range(4)]
        cells[draw(st.integers(0, 3))] = draw(bad_cell_st)
        return ",".join(cells)
    if kind == "count":
        return ",".join(["1"] * draw(st.sampled_from([1, 2, 3, 5, 6])))
    # no quote character: in CSV a stray quote opens a field that runs over the next lines
    text = draw(st.text(alphabet=st.characters(blacklist_characters='\n\r\x00"', codec="utf-8"), max_size=30))
    assume(text.count(",") != 3 or any(not _finite(c) for c in text.split(",")))
    return text


def _finite(cell: str) -> bool:
    try:
        return math.isfinite(float(cell))
    except ValueError:
        return False


@FUZZ
@given(
    st.integers(1, 15),
    st.integers(0, 1000),
    st.lists(st.lists(garbage_row_st(), max_size=2), min_size=16, max_size=16),
    st.lists(st.integers(0, 14), max_size=3),
)
def test_drop_recovers_every_valid_row_between_garbage_rows(tmp_path, n, seed, garbage, doubled):
    """Valid rows with garbage rows between them and some rows written twice: drop keeps exactly
    the valid rows, once each, with their values; error refuses the file when there was garbage.
    (A row of empty cells is a blank line, not a row.)"""
    lines, ang = _valid_lines(n, seed)
    body = []
    for k, line in enumerate(lines):
        body += garbage[k]
        body.append(line)
        if k in doubled:
            body.append(line)
    body += garbage[n]
    path = tmp_path / "imu.csv"
    path.write_text("t,roll,pitch,yaw\n" + "\n".join(body) + "\n")
    table = read_table(path, IMU_SCHEMA, on_bad_rows="drop")
    np.testing.assert_allclose(table["t"], 0.01 * np.arange(n), atol=1e-12)
    np.testing.assert_allclose(table.stack("roll", "pitch", "yaw"), ang, atol=1e-4)
    blank = sum(1 for g in garbage[: n + 1] for row in g if not any(c.strip() for c in row.split(",")))
    assert len(table.dropped) == len(body) - n - blank
    if len(table.dropped):
        with pytest.raises(SessionError):
            read_table(path, IMU_SCHEMA)


# --- motion capture ---------------------------------------------------------------------------------


def _markers() -> MarkerData:
    rng = np.random.default_rng(5)
    xyz = rng.uniform(-0.5, 0.5, (12, 3, 3))
    xyz[4, 1] = np.nan
    return MarkerData(["RSHO", "RELB", "RWRI"], xyz, 100.0, np.arange(1.0, 13.0), "fuzz")


def _vicon_text(m: MarkerData) -> str:
    names = ",".join(f"S:{n},," for n in m.names)
    lines = [
        "Trajectories",
        "100",
        ",," + names,
        "Frame,Sub Frame," + ",".join(["X,Y,Z"] * 3),
        ",," + ",".join(["mm"] * 9),
    ]
    for k in range(len(m)):
        cells = ["" if np.isnan(v) else f"{1000 * v:.3f}" for v in m.xyz[k].ravel()]
        lines.append(f"{int(m.frame[k])},0," + ",".join(cells))
    return "\n".join(lines) + "\n"


def _mutate_text(text: str, mutations) -> str:
    chars = list(text)
    once = {pos % (len(chars) + 1): (op, value) for pos, op, value in mutations}
    for p, (op, value) in sorted(once.items(), reverse=True):
        c = chr(value % 0x7F if value % 0x7F >= 9 else 0x2C)  # printable-ish, commas and tabs likely
        if op == "insert":
            chars.insert(p, c)
        elif p < len(chars):
            if op == "flip":
                chars[p] = c
            else:
                del chars[p]
    return "".join(chars)


@FUZZ
@given(mutation_st)
def test_mutated_vicon_csv_and_trc_files_read_or_raise_mocap_error(tmp_path, mutations):
    m = _markers()
    (tmp_path / "a.csv").write_text(_mutate_text(_vicon_text(m), mutations))
    write_trc(m, tmp_path / "clean.trc")
    (tmp_path / "a.trc").write_text(_mutate_text((tmp_path / "clean.trc").read_text(), mutations))
    for reader, name in ((read_vicon_csv, "a.csv"), (read_trc, "a.trc")):
        try:
            out = reader(tmp_path / name)
        except MocapError:
            continue
        assert out.xyz.shape[1:] == (len(out.names), 3) and np.all(np.diff(out.frame) > 0)


def test_the_unmutated_fuzz_files_read_back():
    """The fuzz targets' starting points are valid files (else the mutations prove nothing)."""
    import tempfile
    from pathlib import Path

    m = _markers()
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "a.csv").write_text(_vicon_text(m))
        write_trc(m, Path(d) / "a.trc")
        write_c3d(m, Path(d) / "a.c3d")
        for out in (
            read_vicon_csv(Path(d) / "a.csv"),
            read_trc(Path(d) / "a.trc"),
            read_c3d(Path(d) / "a.c3d"),
        ):
            np.testing.assert_allclose(out.xyz, m.xyz, atol=1e-5)


@pytest.fixture(scope="module")
def c3d_bytes(tmp_path_factory):
    path = tmp_path_factory.mktemp("c3d") / "a.c3d"
    write_c3d(_markers(), path)
    return path.read_bytes()


@FUZZ
@given(mutation_st)
def test_mutated_c3d_files_read_or_raise_mocap_error(tmp_path, c3d_bytes, mutations):
    mutated, _ = _mutate(c3d_bytes, mutations)
    path = tmp_path / "a.c3d"
    path.write_bytes(mutated)
    try:
        out = read_c3d(path)
    except MocapError:
        return
    assert out.xyz.ndim == 3 and out.xyz.shape[1:] == (len(out.names), 3)


def test_bytes_that_are_not_text_are_refused_with_the_file_named(tmp_path):
    path = tmp_path / "imu.csv"
    path.write_bytes(b"t,roll,pitch,yaw\n\xff\xfe0,1,2,3\n")
    with pytest.raises(SessionError, match=r"imu.csv: cannot be read"):
        read_table(path, IMU_SCHEMA, on_bad_rows="drop")
    path.write_text('t,roll,pitch,yaw\n0,"' + "x" * 200_000 + '",2,3\n')
    with pytest.raises(
        SessionError, match=r"imu.csv: not a readable CSV file \(field larger than field limit"
    ):
        read_table(path, IMU_SCHEMA, on_bad_rows="drop")


def test_a_vicon_row_of_a_frame_number_alone_is_a_frame_of_gaps(tmp_path):
    """Found by the mutation test above (it raised IndexError): a data row cut after its frame
    number is a frame with every marker gapped, as a row with trailing empty cells is."""
    m = _markers()
    lines = _vicon_text(m).splitlines()
    lines[5 + 3] = "4"
    (tmp_path / "a.csv").write_text("\n".join(lines) + "\n")
    out = read_vicon_csv(tmp_path / "a.csv")
    assert np.isnan(out.xyz[3]).all() and len(out) == len(m)
    np.testing.assert_allclose(out.xyz[4:], m.xyz[4:], atol=1e-5)


def test_c3d_points_without_labels_are_named_by_index():
    """Found by atheris (tests/fuzz_atheris.py c3d): fewer labels than points raised ValueError."""

    out = read_c3d(DATA / "fuzz" / "c3d_points_without_labels.c3d")
    assert out.names == ["point1", "point2"] and out.xyz.shape == (3, 2, 3)
    assert "2 point(s) without a label, named point<k>" in out.meta["warnings"]
