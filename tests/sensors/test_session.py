import json
import os

import numpy as np
import pytest

from sensors.session import SessionError, read_session, write_session

META = {
    "format": "armtrack-session/1",
    "subject": {"upper_arm_length": 0.30, "forearm_length": 0.27, "elbow_flexion_limits_deg": [0.0, 149.75]},
    "imu": {"euler": "zyx-deg", "reference_to_shoulder": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]},
    "camera": {
        "width": 640,
        "height": 480,
        "K": [[535.9, 0, 342.3], [0, 535.9, 235.6], [0, 0, 1]],
        "dist": [-0.266, -0.039, 0.0018, -0.0003, 0.238],
        "R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
        "t": [0, 0, 2],
    },
    "lab_notes": {"operator": "kept as is"},
}
IMU = (
    "t,roll,pitch,yaw,temperature\n0.0,1.0,80.0,-3.0,21.5\n0.01,1.1,80.5,-3.1,21.5\n0.02,1.2,81.0,-3.2,21.6\n"
)
CAMERA = "t,u,v,confidence\n0.005,320.5,240.25,0.9\n0.038,,,0.0\n"
TRUTH = (
    "t,elbow_x,elbow_y,elbow_z,wrist_x,wrist_y,wrist_z\n0.0,0,0,-0.3,0.2,0,-0.3\n0.02,0,0,-0.3,0.2,0,-0.3\n"
)


def make_session(folder, meta=None, imu=IMU, camera=CAMERA, truth=TRUTH):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "session.json").write_text(json.dumps(META if meta is None else meta))
    (folder / "imu.csv").write_text(imu)
    if camera is not None:
        (folder / "camera.csv").write_text(camera)
    if truth is not None:
        (folder / "truth.csv").write_text(truth)
    return folder


def test_read_write_round_trip_keeps_unknown_columns_and_fields(tmp_path):
    s = read_session(make_session(tmp_path / "a"))
    assert s.imu.extra["temperature"] == ["21.5", "21.5", "21.6"]
    assert np.isnan(s.camera["u"][1]) and s.camera["u"][0] == 320.5
    write_session(s, tmp_path / "b")
    again = read_session(tmp_path / "b")
    assert (tmp_path / "b" / "imu.csv").read_text() == (tmp_path / "a" / "imu.csv").read_text()
    assert again.camera.columns == ["t", "u", "v", "confidence"]
    assert again.camera.extra["confidence"] == ["0.9", "0.0"]
    assert json.loads((tmp_path / "b" / "session.json").read_text())["lab_notes"] == {
        "operator": "kept as is"
    }
    np.testing.assert_array_equal(again.imu["pitch"], [80.0, 80.5, 81.0])
    assert again.geometry.forearm_length == 0.27


def _bad_meta(path, value):
    meta = json.loads(json.dumps(META))
    obj = meta
    keys = path.split(".")
    for k in keys[:-1]:
        obj = obj[k]
    obj[keys[-1]] = value
    return meta


def _with_setup(block):
    meta = json.loads(json.dumps(META))
    meta["setup"] = block
    return meta


def _without(path):
    meta = json.loads(json.dumps(META))
    section, key = path.split(".")
    del meta[section][key]
    return meta


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"imu": "t,roll,pitch\n0,1,2\n"}, "imu.csv:1: missing column(s) yaw"),
        (
            {"imu": "t,roll,pitch,yaw\n0,1,2,3\n0.1,1,x,3\n"},
            "imu.csv:3: column 'pitch': expected a number, got 'x'",
        ),
        ({"imu": "t,roll,pitch,yaw\n0,1,2,nan\n"}, "imu.csv:2: column 'yaw': expected a finite number"),
        (
            {"imu": "t,roll,pitch,yaw\n0,1,2,3\n0.1,1,2,\n"},
            "imu.csv:3: column 'yaw' is empty; expected a number",
        ),
        (
            {"imu": "t,roll,pitch,yaw\n0,1,2,3\n0,1,2,3\n"},
            "imu.csv:3: column 't': time must increase, got 0.0 after 0.0",
        ),
        ({"imu": "t,roll,pitch,yaw\n0,1,2,3\n0.1,1,2\n"}, "imu.csv:3: 3 cells; expected 4"),
        (
            {"imu": "t,roll,pitch,yaw,gyr_x\n0,1,2,3,4\n"},
            "imu.csv:1: column(s) gyr_x given without gyr_y, gyr_z",
        ),
        ({"imu": "t,roll,pitch,yaw\n"}, "imu.csv: no data rows"),
        ({"camera": "t,u,v\n0,1,\n"}, "camera.csv:2: columns u, v must be empty together"),
        ({"camera": "t,u,v\n0,nan,nan\n"}, "camera.csv:2: column 'u': expected a finite number"),
        ({"truth": "t,elbow_x\n0,1\n"}, "truth.csv:1: missing column(s) elbow_y"),
        (
            {"meta": _bad_meta("format", "armtrack-session/9")},
            "field 'format': expected 'armtrack-session/1'",
        ),
        ({"meta": _bad_meta("camera.K", [[1, 0, 0], [0, 1, 0]])}, "field 'camera.K': expected 3x3, got 2x3"),
        ({"meta": _bad_meta("camera.t", [0, 0])}, "field 'camera.t': expected 3 numbers, got 2"),
        (
            {"meta": _bad_meta("camera.R", [[1, 0, 0], [0, 1, 0], [0, 0, 2]])},
            "field 'camera.R': expected a rotation",
        ),
        ({"meta": _bad_meta("camera.dist", [0.1, 0.2])}, "field 'camera.dist': expected 4 or 5 numbers"),
        (
            {"meta": _bad_meta("subject.forearm_length", -1)},
            "field 'subject.forearm_length': expected a positive",
        ),
        ({"meta": _bad_meta("camera.width", "640")}, "field 'camera.width': expected a positive integer"),
        ({"meta": _bad_meta("imu.euler", "xyz-rad")}, "field 'imu.euler': expected 'zyx-deg'"),
        (
            {"meta": _bad_meta("subject.elbow_flexion_limits_deg", [150, 0])},
            "expected [min, max] with min < max",
        ),
        ({"camera": None}, "camera.csv: file not found, and session.json names no 'video'"),
        ({"meta": _without("camera.R")}, "field 'camera.R' is missing; expected 3x3 numbers"),
        ({"meta": _without("camera.K")}, "field 'camera.K' is missing; expected 3x3 numbers"),
        ({"meta": _without("camera.t")}, "field 'camera.t' is missing; expected 3 numbers"),
        ({"imu": "time,roll,pitch,yaw\n0,1,2,3\n"}, "read header 'time,roll,pitch,yaw'"),
        ({"meta": _with_setup([1, 2])}, "field 'setup': expected an object"),
        ({"meta": _with_setup({"mounting_deg": [1, 2]})}, "field 'setup.mounting_deg': expected 3 numbers"),
        ({"meta": _with_setup({"time_offset_s": "25ms"})}, "field 'setup.time_offset_s': expected a number"),
        ({"meta": _with_setup({"forearm_length": 0})}, "field 'setup.forearm_length': expected a positive"),
        ({"meta": _with_setup({"band_offset_m": 0.2})}, "'setup.band_offset_m': expected less than half"),
    ],
)
def test_each_bad_input_gets_its_message(tmp_path, kwargs, message):
    folder = make_session(tmp_path / "s", **kwargs)
    with pytest.raises(SessionError) as exc:
        read_session(folder)
    text = str(exc.value)
    assert message in text
    assert "\n" not in text
    assert str(folder) in text  # names the file


def test_invalid_json_names_the_line(tmp_path):
    folder = make_session(tmp_path / "s")
    (folder / "session.json").write_text('{\n  "format": "armtrack-session/1",\n  oops\n}')
    with pytest.raises(SessionError, match=r"session.json:3: invalid JSON"):
        read_session(folder)


def test_failed_write_leaves_previous_files_intact(tmp_path):
    folder = make_session(tmp_path / "s")
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    s = read_session(folder)
    s.meta = _bad_meta("camera.K", [[1, 2]])
    with pytest.raises(SessionError):
        write_session(s, folder)
    # A table whose columns disagree in length fails before anything is replaced.
    s = read_session(folder)
    s.imu.data["roll"] = s.imu.data["roll"][:1]
    with pytest.raises(ValueError):
        write_session(s, folder)
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    assert not [n for n in os.listdir(folder) if n.endswith(".tmp")]


@pytest.mark.parametrize(
    "imu",
    [
        "\ufefft,roll,pitch,yaw\n0.0,1.0,80.0,-3.0\n0.01,1.1,80.5,-3.1\n",  # spreadsheet "CSV UTF-8"
        "t;roll;pitch;yaw\r\n0.0;1.0;80.0;-3.0\r\n0.01;1.1;80.5;-3.1\r\n",  # semicolons, CRLF
        "t\troll\tpitch\tyaw\n0.0\t1.0\t80.0\t-3.0\n0.01\t1.1\t80.5\t-3.1\n",  # tabs
    ],
)
def test_spreadsheet_csv_variants_read_as_the_plain_file(tmp_path, imu):
    s = read_session(make_session(tmp_path / "s", imu=imu))
    np.testing.assert_allclose(s.imu["pitch"], [80.0, 80.5])
    np.testing.assert_allclose(s.imu["t"], [0.0, 0.01])


# --- the bad-row policy (issue 17, part 2) --------------------------------------------------------

HOSTILE_IMU = (
    "t,roll,pitch,yaw,note\n"
    "0.00,1,80,3,a\n"  # 2
    "0.01,1,80,3,b\n"  # 3
    "0.01,1,80,3,b\n"  # 4: the row above again (an exporter writing a row twice)
    "0.02,1,nan,3,c\n"  # 5: NaN cell
    "0.03,1,80\n"  # 6: truncated (a crash mid-write)
    "0.025,1,80,3,d\n"  # 7
    "0.04,1,80,3,e\n"  # 8
    "0.04,5,80,3,f\n"  # 9: same time, other values (rounded time stamps)
    "99,1,80,3,g\n"  # 10: a clock glitch forward
    "0.05,,80,3,h\n"  # 11: empty cell
    "0.055,1,80,inf,i\n"  # 12: inf
    "0.015,1,80,3,j\n"  # 13: backward
    "0.06,1,80,3,k\n"  # 14
)


def test_drop_skips_each_kind_of_bad_row_and_says_which_and_why(tmp_path):
    from sensors.session import IMU_SCHEMA, describe_dropped, read_table

    path = tmp_path / "imu.csv"
    path.write_text(HOSTILE_IMU)
    table = read_table(path, IMU_SCHEMA, on_bad_rows="drop")
    np.testing.assert_array_equal(table["t"], [0.0, 0.01, 0.025, 0.04, 0.06])
    assert table.lines == [2, 3, 7, 8, 14]
    assert table.extra["note"] == ["a", "b", "d", "e", "k"]  # extra columns follow their rows
    assert table.dropped == [
        (4, "duplicate row"),
        (5, "non-finite number"),
        (6, "wrong cell count"),
        (9, "repeated time"),
        (10, "time out of order"),
        (11, "empty cell"),
        (12, "non-finite number"),
        (13, "time out of order"),
    ]
    summary = table.dropped_summary()
    assert summary["dropped"] == 8 and summary["rows"] == 13
    assert summary["reasons"]["non-finite number"] == 2 and summary["reasons"]["time out of order"] == 2
    line = describe_dropped("imu.csv", table.dropped_summary())
    assert line.startswith("imu.csv: dropped 8 of 13 rows (1 duplicate row, 2 non-finite number")
    assert "\n" not in line and "np." not in line


def test_error_policy_refuses_at_the_first_bad_row_with_plain_numbers(tmp_path):
    from sensors.session import IMU_SCHEMA, BadRowError, read_table

    path = tmp_path / "imu.csv"
    path.write_text("t,roll,pitch,yaw\n0.0,1,2,3\n0.38,1,2,3\n0.38,1,2,3\n")
    with pytest.raises(BadRowError, match=r"imu.csv:4: column 't': time must increase, got 0.38 after 0.38$"):
        read_table(path, IMU_SCHEMA)
    path.write_text(HOSTILE_IMU)
    with pytest.raises(BadRowError, match=r"imu.csv:6: 3 cells; expected 5 as in the header$"):
        read_table(path, IMU_SCHEMA)
    with pytest.raises(ValueError, match="on_bad_rows: expected one of error, drop, got 'skip'"):
        read_table(path, IMU_SCHEMA, on_bad_rows="skip")


def test_drop_keeps_camera_losses_and_refuses_a_file_with_nothing_left(tmp_path):
    from sensors.session import CAMERA_SCHEMA, read_table

    path = tmp_path / "camera.csv"
    path.write_text("t,u,v\n0,1,2\n0.1,,\n0.2,3,\n0.3,nan,2\n0.4,5,6\n")
    table = read_table(path, CAMERA_SCHEMA, on_bad_rows="drop")
    np.testing.assert_array_equal(table["t"], [0.0, 0.1, 0.4])
    assert np.isnan(table["u"][1]) and np.isnan(table["v"][1])  # an empty pair is a loss, kept
    assert table.dropped == [(4, "partly empty u/v"), (5, "non-finite number")]
    path.write_text("t,u,v\nx,1,2\n,3,4\n")
    with pytest.raises(SessionError, match=r"camera.csv: no valid data rows \(2 read, all dropped: "):
        read_table(path, CAMERA_SCHEMA, on_bad_rows="drop")
    # a header defect is never a row to skip
    path.write_text("t,u\n0,1\n")
    with pytest.raises(SessionError, match=r"camera.csv:1: missing column\(s\) v"):
        read_table(path, CAMERA_SCHEMA, on_bad_rows="drop")


def test_the_fewest_rows_are_dropped_to_make_time_increase():
    """Against brute force on small random time columns: the kept rows increase strictly, no
    larger increasing subset exists, and of two rows at one time the earlier stays."""
    import itertools

    from sensors.session.tables import _increasing

    rng = np.random.default_rng(17)
    for _ in range(300):
        t = rng.integers(0, 6, rng.integers(1, 10)).astype(float)
        keep = _increasing(t)
        assert np.all(np.diff(t[keep]) > 0)
        best = max(
            (len(c) for r in range(1, len(t) + 1) for c in itertools.combinations(range(len(t)), r)
             if np.all(np.diff(t[list(c)]) > 0)),
        )  # fmt: skip
        assert len(keep) == best
    np.testing.assert_array_equal(_increasing(np.array([0.0, 1.0, 1.0, 2.0])), [0, 1, 3])


def test_read_session_drop_reports_per_file(tmp_path):
    imu = IMU.replace("0.01,1.1,80.5,-3.1,21.5\n", "0.01,1.1,80.5,-3.1,21.5\n0.01,1.1,80.5,-3.1,21.5\n")
    folder = make_session(tmp_path / "s", imu=imu)
    with pytest.raises(SessionError, match="imu.csv:4: column 't': time must increase"):
        read_session(folder)
    s = read_session(folder, on_bad_rows="drop")
    assert len(s.imu) == 3
    assert s.dropped_rows() == {
        "imu.csv": {"dropped": 1, "rows": 4, "reasons": {"duplicate row": 1}, "lines": [4]}
    }
    assert read_session(make_session(tmp_path / "clean")).dropped_rows() == {}


def test_float32_estimates_are_written_short_and_read_back_exactly(tmp_path):
    """EST.csv of a float32 fusion: each value as float32's shortest text (0.3, not the float64
    0.30000001192092896), reading back to the same float32; float64 columns keep 17 digits."""
    from estimator.analysis.evaluate import EST_SCHEMA
    from estimator.analysis.metrics import write_estimates
    from estimator.modes.results import FusionResult
    from sensors.session import read_table

    rng = np.random.default_rng(0)
    f32 = lambda *shape: rng.normal(size=shape).astype(np.float32)  # noqa: E731
    R = np.tile(np.eye(3, dtype=np.float32), (4, 1, 1))
    wrist = f32(4, 3)
    wrist[:, 2] = -0.3
    res = FusionResult(np.arange(4, dtype=np.float32) / 30, f32(4, 3), wrist, R, np.full(4, 0.3, np.float32))
    write_estimates(tmp_path / "est.csv", res, probabilistic=False)
    text = (tmp_path / "est.csv").read_text()
    assert ",-0.3," in text and "0.30000001192092896" not in text
    back = read_table(tmp_path / "est.csv", EST_SCHEMA)
    for j, joint in enumerate(("elbow", "wrist")):
        for i, a in enumerate("xyz"):
            got = back[f"{joint}_{a}"].astype(np.float32)
            np.testing.assert_array_equal(got, np.asarray((res.elbow, res.wrist)[j])[:, i])
    np.testing.assert_array_equal(back["t"].astype(np.float32), np.asarray(res.t))
    x64 = FusionResult(
        *(np.asarray(a, np.float64) for a in (res.t, res.elbow, res.wrist, res.R, res.flexion))
    )
    write_estimates(tmp_path / "est64.csv", x64, probabilistic=False)
    assert "0.30000001192092896" in (tmp_path / "est64.csv").read_text()
