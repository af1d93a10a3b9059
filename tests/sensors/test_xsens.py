"""Xbus codec, stream decoder under corruption, legacy MTData, and the drivers against emulators."""

import struct
import time

import numpy as np
import pytest

from sensors import xsens
from sensors.emulators import Corruption, TextImuEmulator, XbusEmulator
from sensors.rotations import euler_to_matrix, quat_to_matrix, rotvec_to_matrix
from sensors.rotations import matrix_to_quat as _matrix_to_quat
from sensors.serial_imu import TextFormat, TextImu, XsensImu, open_port
from sensors.session import Table
from sensors.xsens import MID, XDI


def _imu_table(n=200, rate=100.0, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    roll = 20 * np.sin(t) + rng.normal(0, 1, n)
    pitch = -70 + 15 * np.cos(0.7 * t)
    yaw = 170 * np.sin(0.3 * t)
    return Table({"t": t, "roll": roll, "pitch": pitch, "yaw": yaw})


def test_frame_checksum_and_extended_length():
    f = xsens.encode_frame(MID.GoToConfig)
    assert f == bytes([0xFA, 0xFF, 0x30, 0x00, 0xD1])  # the manual's GoToConfig frame
    assert sum(f[1:]) % 256 == 0
    long = xsens.encode_frame(MID.MTData2, bytes(range(256)) * 2)
    assert long[3] == 0xFF and (long[4] << 8 | long[5]) == 512 and sum(long[1:]) % 256 == 0
    dec = xsens.StreamDecoder()
    frames = dec.feed(long + f)
    assert [fr.mid for fr in frames] == [MID.MTData2, MID.GoToConfig] and frames[0].data == bytes(
        range(256)
    ) * 2


@pytest.mark.parametrize("precision", [XDI.FLOAT32, XDI.FLOAT64, XDI.FP1220, XDI.FP1632])
def test_mtdata2_round_trip(precision):
    R = euler_to_matrix(np.radians([30.0, -80.0, 120.0]))
    q = _matrix_to_quat(R)
    payload = xsens.encode_mtdata2(
        [
            (XDI.PacketCounter, 65535),
            (XDI.SampleTimeFine, 123456),
            (XDI.Quaternion, q),
            (XDI.RotationMatrix, R),
            (XDI.EulerAngles, [30.0, -80.0, 120.0]),
            (XDI.Acceleration, [0.1, -9.8, 0.3]),
            (XDI.RateOfTurn, [0.5, 0.0, -0.25]),
            (XDI.MagneticField, [0.3, 0.1, -0.4]),
            (XDI.StatusWord, 0x00000003),
        ],
        precision,
    )
    s = xsens.decode_mtdata2(payload)
    tol = {XDI.FLOAT32: 1e-6, XDI.FLOAT64: 1e-12, XDI.FP1220: 2e-6, XDI.FP1632: 1e-8}[precision]
    assert s.counter == 65535 and s.sample_time_fine == 123456 and s.status == 3
    np.testing.assert_allclose(s.R, R, atol=tol * 10)  # the matrix packet, column-major on the wire
    np.testing.assert_allclose(quat_to_matrix(s.quaternion), R, atol=tol * 10)
    np.testing.assert_allclose(s.euler_deg, [30.0, -80.0, 120.0], atol=tol * 1e3)
    np.testing.assert_allclose(s.acc, [0.1, -9.8, 0.3], atol=tol * 10)
    np.testing.assert_allclose(s.gyr, [0.5, 0.0, -0.25], atol=tol)


def test_matrix_packet_layout_is_column_major():
    # a b c d e f g h i on the wire = [[a d g], [b e h], [c f i]]
    wire = np.arange(1.0, 10.0)
    payload = struct.pack(">HB", XDI.RotationMatrix, 36) + wire.astype(">f4").tobytes()
    np.testing.assert_array_equal(xsens.decode_mtdata2(payload).R, [[1, 4, 7], [2, 5, 8], [3, 6, 9]])


@pytest.mark.parametrize("frame", ["NED", "NWU"])
def test_orientation_frames_convert_to_enu(frame):
    R_enu = euler_to_matrix(np.radians([10.0, 20.0, 30.0]))
    C = xsens._TO_ENU[frame]
    bits = {"NED": XDI.NED, "NWU": XDI.NWU}[frame]
    payload = xsens.encode_mtdata2([(XDI.RotationMatrix, C.T @ R_enu)], XDI.FLOAT64, bits)
    s = xsens.decode_mtdata2(payload)
    assert s.frame == frame
    np.testing.assert_allclose(xsens.to_enu(s).R, R_enu, atol=1e-12)
    np.testing.assert_allclose(xsens.to_enu(s).euler_deg, [10.0, 20.0, 30.0], atol=1e-9)


def test_truncated_packet_is_an_error():
    payload = xsens.encode_mtdata2([(XDI.Quaternion, [1, 0, 0, 0])])
    with pytest.raises(xsens.XbusError, match="announces 16 bytes"):
        xsens.decode_mtdata2(payload[:-3])


@pytest.mark.parametrize("orientation", [0x0, 0x4, 0x8])
def test_legacy_mtdata_layouts(orientation):
    layout = xsens.LegacyLayout(mode=0x0002 | 0x0004 | 0x0001, settings=0x1 | orientation | 0x40)
    R = euler_to_matrix(np.radians([5.0, -60.0, 45.0]))
    s = xsens.Sample(counter=7, R=R, quaternion=_matrix_to_quat(R), euler_deg=np.array([5.0, -60.0, 45.0]))
    s.acc, s.gyr, s.temperature = np.array([0.0, 0.0, 9.81]), np.array([0.1, 0.2, 0.3]), 25.5
    data = xsens.encode_mtdata(s, layout)
    assert len(data) == layout.size() == 4 * (1 + 6 + {0: 4, 4: 3, 8: 9}[orientation]) + 2
    out = xsens.decode_mtdata(data, layout)
    assert out.counter == 7 and out.mag is None and out.temperature == pytest.approx(25.5)
    np.testing.assert_allclose(out.R, R, atol=1e-5)
    np.testing.assert_allclose(out.gyr, [0.1, 0.2, 0.3], atol=1e-6)
    with pytest.raises(xsens.XbusError, match="layout needs"):
        xsens.decode_mtdata(data[:-1], layout)


def _stream(n=300, seed=0):
    frames = []
    for k in range(n):
        q = _matrix_to_quat(euler_to_matrix(np.radians([k * 0.5, -45.0, k * 1.0])))
        frames.append(
            xsens.encode_frame(
                MID.MTData2, xsens.encode_mtdata2([(XDI.PacketCounter, k), (XDI.Quaternion, q)])
            )
        )
    return frames


def test_decoder_resynchronises_and_loses_no_intact_frame():
    frames = _stream()
    corr = Corruption(bit_flip=0.05, drop_byte=0.05, truncate=0.05, garbage=0.1, seed=4)
    stream = b"".join(corr.apply(k, f) for k, f in enumerate(frames))
    rng = np.random.default_rng(1)
    cuts = np.sort(rng.integers(0, len(stream), 60))  # arbitrary chunk boundaries
    dec = xsens.StreamDecoder()
    got = []
    for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(stream)], strict=True):
        got += [xsens.decode_mtdata2(f.data).counter for f in dec.feed(stream[a:b])]
    intact = set(range(len(frames))) - set(corr.touched)
    assert len(corr.touched) > 30
    assert intact <= set(got)  # every intact frame decoded
    assert set(got) <= set(range(len(frames)))  # and nothing invented
    assert dec.bad_checksums > 0 and dec.skipped_bytes > 0


def test_import_xbus_file(tmp_path, capsys):
    from estimator.app.cli import main
    from sensors.session import IMU_SCHEMA, read_table

    imu = _imu_table(120)
    emu = XbusEmulator(imu)
    emu.layout = None
    frames = [xsens.encode_frame(*emu._payload(k)) for k in range(120) if k != 50]  # one dropped sample
    frames.insert(30, b"\x00garbage\xfa\x01")  # line noise between two frames
    raw = b"".join(frames)
    (tmp_path / "log.xbus").write_bytes(raw + raw[-10:])  # and a truncated last frame
    assert main(["import-xbus", str(tmp_path / "log.xbus"), "--out", str(tmp_path / "imu.csv")]) == 0
    out = capsys.readouterr().out
    assert "119 samples" in out and "1 dropped" in out
    table = read_table(tmp_path / "imu.csv", IMU_SCHEMA)
    assert len(table) == 119
    keep = np.r_[0:50, 51:120]
    np.testing.assert_allclose(table["t"], imu["t"][keep] - imu["t"][0], atol=1e-4)
    R_in = np.stack([euler_to_matrix(np.radians(r)) for r in imu.stack("roll", "pitch", "yaw")[keep]])
    R_out = np.stack([euler_to_matrix(np.radians(r)) for r in table.stack("roll", "pitch", "yaw")])
    assert np.abs(R_in - R_out).max() < 1e-5
    (tmp_path / "empty.xbus").write_bytes(b"\x00" * 50)
    assert main(["import-xbus", str(tmp_path / "empty.xbus"), "--out", str(tmp_path / "x.csv")]) == 2
    assert "no orientation samples" in capsys.readouterr().err and not (tmp_path / "x.csv").exists()


def _drained(emu, port, quiet_s=0.5):
    """A ``stop`` for ``readings``: the emulator has sent everything and the port stayed empty for
    ``quiet_s`` (bytes written to a pseudo-terminal reach the reader asynchronously, so one empty
    look right after the last write can come before the last frames)."""
    last = [time.monotonic()]

    def stop():
        if port.in_waiting or not emu.done.is_set():
            last[0] = time.monotonic()
            return False
        return time.monotonic() - last[0] > quiet_s

    return stop


def test_xsens_driver_against_the_emulator_with_corruption():
    imu = _imu_table(300)
    corr = Corruption(bit_flip=0.03, drop_byte=0.03, truncate=0.03, garbage=0.05, seed=2)
    with XbusEmulator(imu, speed=None, corruption=corr, skip_counter=(100, 101)) as emu:
        port = open_port(emu.path)
        dev = XsensImu(port)
        with pytest.raises(xsens.XbusError, match="invalid message"):
            dev.request(0x7A)  # a message the device does not know
        dev.configure(rate_hz=100)
        readings = []
        for r in dev.readings(stop=_drained(emu, port)):
            readings.append(r)
        port.close()
    got = {r.counter for r in readings}
    intact = set(range(300)) - set(corr.touched) - {100, 101}
    assert intact <= got and len(corr.touched) > 10
    assert dev.dropped >= 2  # the device's own gap (counter 100, 101) at least
    assert [MID.GoToConfig, MID.SetOutputConfiguration, MID.GoToMeasurement] == [
        m for m in emu.configured if m in (MID.GoToConfig, MID.SetOutputConfiguration, MID.GoToMeasurement)
    ]
    r = next(x for x in readings if x.counter == 10)
    R_true = euler_to_matrix(np.radians(imu.stack("roll", "pitch", "yaw")[10]))
    assert np.abs(r.R - R_true).max() < 1e-5 and r.device_time == pytest.approx(0.1, abs=1e-4)
    t = np.array([x.t for x in readings])
    assert (np.diff(t) >= 0).all()


def test_xsens_driver_legacy_mode():
    imu = _imu_table(50)
    with XbusEmulator(imu, speed=None) as emu:
        port = open_port(emu.path)
        dev = XsensImu(port)
        dev.configure(legacy=xsens.LegacyLayout(mode=0x0006, settings=0x1 | 0x8))  # matrix + counter
        readings = list(dev.readings(stop=_drained(emu, port)))
        port.close()
    assert [r.counter for r in readings] == list(range(50))
    R_true = euler_to_matrix(np.radians(imu.stack("roll", "pitch", "yaw")[49]))
    assert np.abs(readings[-1].R - R_true).max() < 1e-5


def test_text_imu_against_the_emulator_with_bad_lines():
    imu = _imu_table(200)
    with TextImuEmulator(imu, speed=None, bad_lines=0.1, seed=3) as emu:
        port = open_port(emu.path)
        reader = TextImu(port, TextFormat.parse("euler:t=0,cols=1,2,3,deg,zyx"))
        emu.play()
        readings = list(reader.readings(stop=_drained(emu, port)))
        port.close()
    assert len(readings) == 200 - len(emu.touched) and reader.malformed == len(emu.touched) > 5
    good = np.setdiff1d(np.arange(200), emu.touched)
    np.testing.assert_allclose([r.device_time for r in readings], imu["t"][good], atol=1e-4)


def test_text_format_options():
    f = TextFormat.parse("quaternion:t=none,cols=3,4,5,6,gyr=0,1,2,dps,ws")
    t, R, extra = f.parse_line("10 0 -20   0.7071068 0 0.7071068 0")
    assert t is None and np.allclose(R, euler_to_matrix([0, np.pi / 2, 0]), atol=1e-6)
    np.testing.assert_allclose(extra["gyr"], np.radians([10, 0, -20]))
    assert f.parse_line("1 2 3 4 5 6") is None and f.parse_line("1 2 3 a b c d") is None
    xyz = TextFormat.parse("euler:ms,rad,xyz")
    t, R, _ = xyz.parse_line("1500,0.1,0.2,0.3")
    assert t == pytest.approx(1.5) and np.allclose(R, euler_to_matrix([0.1, 0.2, 0.3], "xyz"))
    with pytest.raises(ValueError, match="unknown option"):
        TextFormat.parse("euler:furlongs")


def test_raw_gyro_and_accelerometer_lines_are_integrated():
    from sensors.serial_imu import RawOrientation

    _rotvec = rotvec_to_matrix

    fmt = TextFormat.parse("raw:t=0,gyr=1,2,3,acc=4,5,6")
    R_true = euler_to_matrix(np.radians([20.0, -30.0, 0.0]))
    w = np.array([0.3, -0.2, 0.5])
    est = RawOrientation()
    for k in range(1001):
        if k:
            R_true = R_true @ _rotvec(w * 0.01)
        acc = R_true.T @ [0.0, 0.0, 9.81]
        t, R, extra = fmt.parse_line(f"{k * 0.01},{w[0]},{w[1]},{w[2]},{acc[0]},{acc[1]},{acc[2]}")
        assert R is None
        R = est.update(t, extra["gyr"], extra["acc"])
        if k == 1:
            est.R = est.R @ _rotvec([0.2, 0.0, 0.0])  # knock the tilt off by 11 degrees
    up_true, up_est = R_true.T @ [0, 0, 1], R.T @ [0, 0, 1]
    assert np.degrees(np.arccos(np.clip(up_true @ up_est, -1, 1))) < 0.5  # tilt recovered from gravity
