"""Set-up calibration (estimator.calibrate.setup, `armtrack calibrate-setup`): the camera's clock offset
recovered from free exercise, what the data cannot tell kept at its prior, the session.json
block every mode then applies."""

import json

import numpy as np
import pytest

from estimator.app.cli import main
from estimator.calibrate.setup import PRIOR_STD, calibrate_session_setup
from estimator.replay import replay
from sensors.session import read_session
from sensors.simulate import write_simulation
from tests.ideal import simulate  # the set-up's errors alone, on the model's arm

DELAY = 0.025  # the simulated camera's clock: 25 ms late


@pytest.fixture(scope="module")
def late_camera(tmp_path_factory):
    sim = simulate(seconds=12.0, seed=0, exercise="abduction", video=False, camera_delay_s=DELAY)
    return write_simulation(sim, tmp_path_factory.mktemp("setup") / "s")


@pytest.fixture(scope="module")
def calibrated(late_camera):
    session = read_session(late_camera)
    return session, *calibrate_session_setup(session, ("time_offset", "mounting"))


@pytest.mark.slow
def test_the_clock_offset_is_recovered_and_the_mounting_left_alone(calibrated):
    session, res, block = calibrated
    assert res.converged and res.frames > 300 and res.rms_px < 3.5
    assert abs(res.time_offset_s - DELAY) < 0.005  # the target: 10 ms
    assert res.determined["time_offset"] and res.std["time_offset_s"] < 0.5 * PRIOR_STD["time_offset"]
    assert all(abs(1e3 * h["time_offset_s"] - 1e3 * DELAY) < 10 for h in res.halves)
    # this abduction does not determine the mounting (no mounting error was simulated): its
    # posterior std stays over half the prior's, so the block keeps the prior's zero
    assert not res.determined["mounting"] and res.undetermined == ["mounting"]
    assert np.any(np.asarray(res.std["mounting_deg"]) > 0.5 * np.degrees(PRIOR_STD["mounting"]))
    assert block["mounting_deg"] == [0.0, 0.0, 0.0] and block["time_offset_s"] == res.time_offset_s
    assert block["std"] == {"time_offset_s": res.std["time_offset_s"]}  # a kept prior has no fitted std
    assert block["calibration"]["determined"] == {"time_offset": True, "mounting": False}
    assert res.arm_speed_deg_s > 20.0


@pytest.mark.slow
def test_the_modes_apply_the_calibrated_clock(calibrated, late_camera, tmp_path):
    import shutil

    session, res, block = calibrated
    folder = shutil.copytree(late_camera, tmp_path / "s")
    meta = json.loads((folder / "session.json").read_text())
    (folder / "session.json").write_text(json.dumps({**meta, "setup": block}))
    before, after = replay(session, "ekf"), replay(read_session(folder), "ekf")
    # the estimates are at the capture times (the stamps less the offset) and closer to the truth
    np.testing.assert_allclose(
        np.asarray(after.result.t), session.camera["t"] - res.time_offset_s, rtol=0, atol=1e-9
    )
    assert after.metrics["wrist"]["mean_cm"] < before.metrics["wrist"]["mean_cm"]


@pytest.mark.slow
def test_cli_writes_the_block_keeps_a_backup_and_refuses_bad_input(
    calibrated, late_camera, tmp_path, capsys, monkeypatch
):
    import shutil

    import estimator.calibrate.setup

    folder = shutil.copytree(late_camera, tmp_path / "s")
    original = (folder / "session.json").read_text()
    assert main(["calibrate-setup", str(folder), "--params", "elbow"]) == 2
    assert "--params: expected names from mounting, time_offset, band_offset" in capsys.readouterr().err
    assert main(["calibrate-setup", str(folder), "--window", "0,2"]) == 2
    err = capsys.readouterr().err
    assert str(folder) in err and "need at least 100" in err
    assert main(["calibrate-setup", str(folder), "--window", "0,6"]) == 2
    assert "span 5.8 s; need at least 10 s of free exercise" in capsys.readouterr().err
    # the fit itself is the fixture's (tested above); here, what the command does with it
    _, res, block = calibrated
    asked = []

    def fitted(session, params, window):
        asked.append((str(session.path), params, window))
        return res, block

    monkeypatch.setattr(estimator.calibrate.setup, "calibrate_session_setup", fitted)
    assert main(["calibrate-setup", str(folder), "--window", "0.5,11.5", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "camera clock offset" in out and ": determined" in out
    assert (folder / "session.json").read_text() == original and not (folder / "session.json.bak").exists()
    assert main(["calibrate-setup", str(folder), "--window", "0.5,11.5"]) == 0
    assert "previous kept as session.json.bak" in capsys.readouterr().out
    assert asked[-1] == (str(folder), ("time_offset",), (0.5, 11.5))
    assert (folder / "session.json.bak").read_text() == original
    setup = json.loads((folder / "session.json").read_text())["setup"]
    assert (
        abs(setup["time_offset_s"] - DELAY) < 0.005 and setup["calibration"]["method"] == "set-up calibration"
    )
    assert read_session(folder).setup["time_offset_s"] == setup["time_offset_s"]
