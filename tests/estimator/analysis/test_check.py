"""Plausibility warnings: each mistake the format cannot reject is named with its number."""

import json
import shutil

import numpy as np
import pytest

from estimator.analysis.check import check_result, check_session
from estimator.app.cli import main
from sensors.session import read_session
from sensors.simulate import simulate
from tests.figures import assert_figure
from tests.paths import ROOT

MINIMAL = ROOT / "examples" / "sessions" / "minimal"


@pytest.fixture()
def sim():
    return simulate(seconds=3.0, seed=1, video=False)


def _codes(session):
    return [f.code for f in check_session(session)]


def test_valid_sessions_have_no_warnings(sim):
    assert check_session(read_session(MINIMAL)) == []
    assert check_session(sim.session) == []


def test_lengths_in_centimetres_and_millimetres(sim):
    s = sim.session
    s.meta["subject"]["forearm_length"] = 27.0
    s.meta["subject"]["upper_arm_length"] = 300.0
    found = check_session(s)
    text = " | ".join(map(str, found))
    assert [f.code for f in found][:2] == ["length_units", "length_units"]  # (the rays miss too)
    assert "'subject.upper_arm_length' = 300 m" in text and "millimetres? expected metres (0.3 m)" in text
    assert "'subject.forearm_length' = 27 m" in text and "centimetres? expected metres (0.27 m)" in text


def test_imu_angles_in_radians(sim):
    s = sim.session
    for c in ("roll", "pitch", "yaw"):
        s.imu.data[c] = np.radians(s.imu.data[c])
    found = check_session(s)
    assert found[0].code == "imu_radians" and "radians? expected degrees" in found[0].message


def test_a_wrong_camera_pose_is_named(sim):
    s = sim.session
    s.meta["camera"]["t"] = [0.3, 0.2, 2.0]  # 30 cm off sideways
    found = check_session(s)
    assert [f.code for f in found] == ["camera_pose"]
    assert "100 % of the tracked rays miss" in found[0].message
    s.meta["camera"]["pose"] = "uncalibrated"
    assert "camera_uncalibrated" in _codes(s)


def test_rates_overlap_and_pixels_outside_the_image(sim):
    s = sim.session
    s.meta["imu"]["rate_hz"] = 50.0
    s.camera.data["t"] = s.camera.data["t"] + 2.0
    s.camera.data["u"][:5] = 700.0  # beyond the 640 px width
    found = {f.code: f.message for f in check_session(s)}
    assert "measured rate 100 Hz" in found["rate"] and "says 50 Hz" in found["rate"]
    assert "60 of 90 camera frames lie outside the IMU's time span" in found["streams_overlap"]
    assert "5 of 90 tracked pixels lie outside the 640x480 image" in found["pixels_outside_image"]


def test_a_high_gated_fraction_after_fusion(sim):
    assert check_result(sim.session, {"mode": "ekf", "frames": 90, "camera_rejected": 10}) == []
    found = check_result(sim.session, {"mode": "ekf", "frames": 90, "camera_rejected": 40})
    assert found[0].code == "camera_gated" and "refused 40 of 90" in found[0].message
    assert check_result(sim.session, {"mode": "geometric", "frames": 90}) == []


def test_cli_check_and_replay_report_warnings(tmp_path, capsys):
    folder = tmp_path / "s"
    shutil.copytree(MINIMAL, folder)
    assert main(["check", str(folder), "--strict"]) == 0
    assert "no warnings" in capsys.readouterr().out
    meta = json.loads((folder / "session.json").read_text())
    meta["subject"]["upper_arm_length"] = 0.55  # long for an arm, but an arm's: a warning
    (folder / "session.json").write_text(json.dumps(meta))
    assert main(["check", str(folder)]) == 0
    assert main(["check", str(folder), "--strict"]) == 2
    err = capsys.readouterr().err
    assert "warning:" in err and "'subject.upper_arm_length' = 0.55 m" in err
    assert main(["replay", str(folder), "--mode", "geometric"]) == 0
    assert "outside human ranges" in capsys.readouterr().err
    metrics = json.loads((folder / "metrics_geometric.json").read_text())
    assert any("subject.upper_arm_length" in w for w in metrics["warnings"])
    # centimetres are no arm's metres: an error, not a warning; nothing fused, nothing written
    meta["subject"].update(upper_arm_length=0.3, forearm_length=26.0)
    (folder / "session.json").write_text(json.dumps(meta))
    assert main(["check", str(folder)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "'subject.forearm_length' = 26 m" in err
    assert "centimetres? expected metres (0.26 m)" in err
    before = sorted(p.name for p in folder.iterdir())
    assert main(["replay", str(folder), "--mode", "ekf"]) == 2
    assert "centimetres?" in capsys.readouterr().err
    assert sorted(p.name for p in folder.iterdir()) == before


def test_new_user_path_from_a_skeleton_to_a_plot(tmp_path, capsys):
    """new-session -> fill the CSVs -> check (the placeholder pose is named) -> write the pose ->
    check (clean) -> replay with a plot."""
    minimal = json.loads((MINIMAL / "session.json").read_text())
    cam_json = tmp_path / "camera.json"
    cam_json.write_text(json.dumps({k: minimal["camera"][k] for k in ("width", "height", "K", "dist")}))
    folder = tmp_path / "mine"
    argv = ["new-session", str(folder), "--upper-arm", "0.30", "--forearm", "0.26"]
    argv += ["--camera-json", str(cam_json)]
    assert main(argv) == 0
    assert "calibrate-pose" in capsys.readouterr().out
    assert (folder / "imu.csv").read_text() == "t,roll,pitch,yaw\n"
    assert main(argv) == 2  # never over an existing session
    assert "already holds a session" in capsys.readouterr().err
    assert main(["new-session", str(tmp_path / "cm"), "--upper-arm", "30", "--forearm", "26"]) == 2
    assert "--upper-arm: 30 m is outside human ranges" in capsys.readouterr().err
    for name in ("imu.csv", "camera.csv"):
        shutil.copy(MINIMAL / name, folder / name)
    assert main(["check", str(folder), "--strict"]) == 2
    assert "'camera.pose' is 'uncalibrated'" in capsys.readouterr().err
    meta = json.loads((folder / "session.json").read_text())
    meta["camera"].update(R=minimal["camera"]["R"], t=minimal["camera"]["t"])
    del meta["camera"]["pose"]
    (folder / "session.json").write_text(json.dumps(meta))
    assert main(["check", str(folder), "--strict"]) == 0
    plot = tmp_path / "plot.png"
    assert main(["replay", str(folder), "--mode", "geometric", "--plot", str(plot)]) == 0
    assert_figure(plot, min_size=(1000, 700))
    assert "warning" not in capsys.readouterr().err
