"""`armtrack record` against the emulators: a SIGKILLed recording is still a readable session;
Ctrl-C ends it cleanly; the recorded session tracks and replays."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from sensors.emulators import XbusEmulator
from sensors.session import read_session
from sensors.simulate import simulate, write_simulation


@pytest.fixture(scope="module")
def source_session(tmp_path_factory):
    sim = simulate(seconds=6.0, seed=3, exercise="elbow_flexion")
    return sim, write_simulation(sim, tmp_path_factory.mktemp("src") / "s")


def _start(emu_path, video, out, seconds=30):
    cmd = [sys.executable, "-m", "estimator", "record", str(out), "--imu", emu_path, "--camera", str(video)]
    cmd += ["--seconds", str(seconds)]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_rows(path, rows, timeout=60.0):
    """Wait until ``path`` holds at least ``rows`` data rows (after the header)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.read_text().count("\n") - 1 >= rows:
            return
        time.sleep(0.05)
    raise AssertionError(f"{path}: fewer than {rows} rows after {timeout} s")


@pytest.mark.slow
def test_sigkill_leaves_a_readable_session(tmp_path, source_session):
    sim, folder = source_session
    with XbusEmulator(sim.session.imu) as emu:
        proc = _start(emu.path, folder / "video.avi", tmp_path / "rec")
        try:
            _wait_rows(tmp_path / "rec" / "imu.csv", 150)
            _wait_rows(tmp_path / "rec" / "video_frames.csv", 30)
            # The IMU goes quiet and the recorder catches up (the camera keeps streaming), so that
            # every sample the device sent has reached the recorder when it is killed.
            emu.paused.set()
            time.sleep(0.2)
            sent = emu.sent
            _wait_rows(tmp_path / "rec" / "imu.csv", sent)
        finally:
            os.kill(proc.pid, signal.SIGKILL)
            _, err = proc.communicate()
    session = read_session(tmp_path / "rec")
    assert len(session.imu) == sent >= 150  # no received sample lost
    assert np.all(np.diff(session.imu["t"]) > 0)
    # The recorded orientations are the emulator's (the device's ENU quaternion -> ZYX degrees).
    np.testing.assert_allclose(
        session.imu.stack("roll", "pitch", "yaw")[:100],
        sim.session.imu.stack("roll", "pitch", "yaw")[:100],
        atol=1e-3,
    )
    # The video up to the kill tracks: frames and times agree up to the frame being written.
    from sensors.camshift import track_session

    session.meta.setdefault("simulation", {})["band_roi"] = sim.session.meta["simulation"]["band_roi"]
    table = track_session(session)
    assert len(table) >= 30 and np.isfinite(table["u"]).mean() > 0.9
    assert json.loads((tmp_path / "rec" / "session.json").read_text())["recording"].get("complete") is None


def test_ctrl_c_finishes_cleanly(tmp_path, source_session):
    sim, folder = source_session
    with XbusEmulator(sim.session.imu) as emu:
        proc = _start(emu.path, folder / "video.avi", tmp_path / "rec")
        _wait_rows(tmp_path / "rec" / "imu.csv", 100)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    meta = json.loads((tmp_path / "rec" / "session.json").read_text())
    assert meta["recording"]["complete"] and meta["recording"]["imu_samples"] == len(
        read_session(tmp_path / "rec").imu
    )
    assert "recorded" in out
    # No lengths given: the defaults are written, marked as not measured, and the user is told.
    assert meta["subject"]["lengths_measured"] is False and meta["subject"]["forearm_length"] == 0.27
    assert "warning: arm lengths not given" in err


def test_record_refuses_an_existing_session(tmp_path, source_session, capsys):
    from estimator.app.cli import main

    _, folder = source_session
    before = (folder / "session.json").read_text()
    assert main(["record", str(folder), "--imu", "/dev/does-not-exist"]) == 2
    assert (folder / "session.json").read_text() == before
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


@pytest.mark.slow
def test_record_survives_a_pulled_cable_and_says_so(tmp_path, source_session):
    # The adapter is unplugged for 0.8 s and comes back under the same name (a /dev/serial/by-id
    # link): the recording goes on, stderr has the fault once with its time, session.json keeps it.
    sim, folder = source_session
    with XbusEmulator(sim.session.imu, stable_path=True) as emu:
        proc = _start(emu.path, folder / "video.avi", tmp_path / "rec", seconds=4)
        _wait_rows(tmp_path / "rec" / "imu.csv", 100)
        emu.disconnect(0.8)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    lines = [line for line in err.splitlines() if "IMU disconnected" in line]
    assert len(lines) == 2 and "over after" in lines[1], err  # when it began, when it was over
    meta = json.loads((tmp_path / "rec" / "session.json").read_text())
    (fault,) = meta["recording"]["faults"]
    assert fault["kind"] == "imu_disconnected" and 0.8 <= fault["until"] - fault["t"] < 1.6
    t = np.asarray(read_session(tmp_path / "rec").imu["t"])
    assert t[-1] > fault["until"] + 0.5 and np.diff(t).max() == pytest.approx(
        fault["until"] - fault["t"], abs=0.1
    )
    assert "1 sensor fault(s) during the run (imu_disconnected)" in err


@pytest.mark.slow
def test_the_counts_are_what_the_files_hold_when_a_thread_outlives_ctrl_c(tmp_path):
    # A reader that ignores the stop request (a driver stuck in a read) outlives Ctrl-C's wait for
    # it (on Python 3.11 an interrupted join can return at once): session.json's count is taken
    # then, and the thread writes no more rows. Before the fix: 31 counted, 59 in the file.
    import _thread
    import threading

    from sensors.record import record
    from sensors.serial_imu import ImuReading

    class Stubborn:
        def readings(self, stop):
            k = 0
            while k < 2000:  # 20 s at most
                time.sleep(0.01)
                yield ImuReading(t=k * 0.01, R=np.eye(3))
                k += 1

    threading.Timer(0.5, _thread.interrupt_main).start()
    t0 = time.monotonic()
    stats = record(tmp_path / "rec", Stubborn(), None, {}, {"upper_arm_length": 0.3, "forearm_length": 0.25})
    assert time.monotonic() - t0 > 5.0  # it waited its 5 s for the thread (not at once: Python 3.11)
    time.sleep(0.3)  # the thread is still reading
    meta = json.loads((tmp_path / "rec" / "session.json").read_text())
    rows = len((tmp_path / "rec" / "imu.csv").read_text().splitlines()) - 1  # less the header
    assert meta["recording"]["complete"] and stats.imu_samples > 10
    assert meta["recording"]["imu_samples"] == stats.imu_samples == rows
