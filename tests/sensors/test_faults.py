"""Faults in live use (issue 17, part 5): the sensors fail the way home set-ups do and live fusion
keeps running, reports each fault once with its time, recovers, and the recording keeps every
sample that reached it."""

import io
import json
import threading
import time

import cv2
import numpy as np
import pytest

from estimator.app.live import live_fusion, run_live
from estimator.modes import get_mode
from sensors.emulators import Corruption, FaultyCamera, LoopedVideo, Playback, XbusEmulator
from sensors.faults import StreamMonitor
from sensors.record import ClockMapper, open_imu
from sensors.serial_imu import ImuReading
from sensors.session import read_session
from sensors.simulate import write_simulation
from sensors.video import VideoSource
from tests.ideal import simulate

# the filters' maths on the simulator's ideal arm: modes by name start from IDEAL_ARM (tests/conftest.py)
IDEAL_ARM_SIMULATOR = True

# the faults, in the video's and the IMU stream's own seconds (the live clock adds its start)
DISCONNECT_AT, AWAY_S = 2.0, 1.0
STALL = (3.5, 4.5)
CORRUPT_STEPS = (500, 540)  # IMU samples 5.0-5.4 s
SLOW = (6.0, 7.5, 5.0)
FREEZE = (8.5, 9.2)
SECONDS = 11.0


@pytest.fixture(scope="module")
def faulty_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("faults")
    sim = simulate(seconds=SECONDS, seed=3, exercise="elbow_flexion")
    folder = write_simulation(sim, tmp / "src")
    setup = json.loads((folder / "session.json").read_text())
    out = io.StringIO()
    fusion = live_fusion(setup, get_mode("ekf"), out)
    clock = fusion.clock
    said: list[str] = []
    monitor = StreamMonitor(say=said.append, camera_fps=30.0)
    corruption = Corruption(bit_flip=0.5, drop_byte=0.3, garbage=0.3, steps=CORRUPT_STEPS, seed=1)
    with XbusEmulator(sim.session.imu, stable_path=True, keep_sent=True, corruption=corruption) as emu:
        capture = FaultyCamera(
            cv2.VideoCapture(str(folder / "video.avi")), stalls=[STALL], slow=[SLOW], freezes=[FREEZE]
        )
        source = VideoSource(capture, "faulty camera", fps=30.0, clock=clock, realtime=True)
        imu = open_imu(emu.path)  # the device streams from here
        imu_start = clock()
        to_session = clock() - time.monotonic()  # the emulator's times on the session clock
        threading.Timer(DISCONNECT_AT, emu.disconnect, args=(AWAY_S,)).start()
        roi = tuple(setup["simulation"]["band_roi"])
        _, stats = run_live(fusion, setup, imu, iter(source), roi, tmp / "rec", monitor=monitor)
        source.close()
    rows = np.array([[float(x) for x in line.split(",")] for line in out.getvalue().splitlines()[1:]])
    emu.to_session = to_session
    return sim, fusion, stats, rows, said, monitor, emu, corruption, imu_start, read_session(tmp / "rec")


@pytest.mark.slow
def test_live_runs_through_the_faults_and_reports_each_once(faulty_run):
    _, fusion, stats, rows, said, monitor, *_ = faulty_run
    assert not stats.errors and fusion.rows == stats.frames == len(rows)
    assert np.isfinite(rows[:, 1:13]).all()
    kinds = [f.kind for f in monitor.faults]
    assert sorted(kinds) == sorted(
        ["imu_disconnected", "camera_stalled", "imu_corrupted", "camera_slow", "camera_frozen"]
    )
    assert all(f.until is not None and f.until > f.t for f in monitor.faults)  # each one ended
    assert len(said) == 2 * len(kinds)  # one line when it began, one when it was over
    assert said[0].startswith("t=") and "IMU disconnected" in said[0]


@pytest.mark.slow
def test_each_fault_is_reported_at_its_time(faulty_run):
    _, _, _, _, _, monitor, emu, corruption, imu_start, session = faulty_run
    video_start = _first_frame(session)
    at = {f.kind: f for f in monitor.faults}
    # The IMU's faults are judged from when they happened: the cable pulled by a timer and the
    # damaged bytes sent by the emulator's thread, both late on a busy machine. The camera's are in
    # the video's own time (its frames carry their capture times, however late they are read).
    pulled = emu.disconnections[0][0] + emu.to_session
    assert pulled - imu_start == pytest.approx(DISCONNECT_AT, abs=1.0)  # the timer: roughly on time
    assert at["imu_disconnected"].t == pytest.approx(pulled, abs=0.25)
    assert at["imu_disconnected"].until - at["imu_disconnected"].t == pytest.approx(AWAY_S, abs=0.5)
    assert at["camera_stalled"].t - video_start == pytest.approx(STALL[0], abs=0.1)
    assert at["camera_stalled"].until - video_start == pytest.approx(STALL[1], abs=0.15)
    # the samples are damaged from IMU step 500 on (5.0 s of the stream, which plays on unplugged)
    first = emu.sent_rows.index(min(set(corruption.touched) & set(emu.sent_rows)))
    damaged = emu.sent_at[first] + emu.to_session
    assert damaged - imu_start == pytest.approx(CORRUPT_STEPS[0] / 100, abs=1.0)
    assert at["imu_corrupted"].t == pytest.approx(damaged, abs=0.35)
    assert at["camera_slow"].t - video_start == pytest.approx(SLOW[0], abs=0.4)
    assert at["camera_slow"].until - video_start == pytest.approx(SLOW[1], abs=0.4)
    assert at["camera_frozen"].t - video_start == pytest.approx(FREEZE[0] + 1 / 30, abs=0.1)
    assert at["camera_frozen"].until - video_start == pytest.approx(FREEZE[1], abs=0.1)


def _first_frame(session) -> float:
    return float(np.asarray(session.camera["t"])[0])


def _flexion_errors(sim, rows, imu_start):
    """Estimated minus true flexion (deg) per row, the live clock aligned to the simulation's by
    the lag that fits best (the device's clock starts near ``imu_start``)."""
    truth = np.degrees(sim.flexion_true)
    best = None
    for lag in np.arange(-imu_start - 0.5, -imu_start + 0.5, 0.005):
        e = rows[:, 10] - np.interp(rows[:, 0] + lag, sim.imu_t, truth)
        if best is None or np.median(np.abs(e)) < best[0]:
            best = (np.median(np.abs(e)), lag, e)
    return rows[:, 0] + best[1], best[2]


@pytest.mark.slow
def test_the_estimates_recover(faulty_run):
    # Without faults this run's flexion is within 0.7 deg (median, 1.8 p90) of the truth. The
    # faults cost: the IMU away (the orientation predicted, ~7 deg median for that second) and the
    # first frames after the camera's stall (the arm moved 90 deg meanwhile: gated, then re-started
    # from the geometric solution). After the last fault it is back.
    sim, *_, imu_start, _ = faulty_run
    rows = faulty_run[3]
    t, e = _flexion_errors(sim, rows, imu_start)
    assert np.median(np.abs(e)) < 2.0
    after = t > FREEZE[1] + 0.5
    assert after.sum() > 30 and np.median(np.abs(e[after])) < 2.0 and np.abs(e[after]).max() < 6.0
    stall_end = np.searchsorted(t, STALL[1])
    assert np.abs(e[stall_end + 8 : stall_end + 30]).max() < 8.0  # re-started within 8 frames


@pytest.mark.slow
def test_the_recording_keeps_every_sample_that_reached_it(faulty_run):
    sim, _, stats, _, _, _, emu, corruption, _, session = faulty_run
    assert len(session.imu) == stats.imu_samples  # every sample the reader gave is in imu.csv
    t = np.asarray(session.imu["t"])
    assert (np.diff(t) > 0).all()  # one clock through the device's restart (re-anchored)
    assert np.diff(t).max() == pytest.approx(AWAY_S, abs=0.4)
    # which samples of the source those are (orientations are unique in this motion)
    src, rec = (s.stack("roll", "pitch", "yaw") for s in (sim.session.imu, session.imu))
    dev = np.abs((rec[:, None, :] - src[None, :, :] + 180) % 360 - 180).max(-1)
    assert dev.min(1).max() < 1e-3
    got = set(dev.argmin(1).tolist())
    intact = set(emu.sent_rows) - set(corruption.touched)
    missing = sorted(intact - got)
    # lost: what was in flight when the cable went, and what the device sent before it was
    # configured again (the configuration drops data of the old one)
    # (the emulator's config_at: how many it had sent when the reader configured it again; how
    # long the reader takes to reopen and configure depends on the machine's load)
    _, _, sent_before = emu.disconnections[0]
    configured = next(n for n in emu.config_at if n >= sent_before)
    around = set(emu.sent_rows[max(sent_before - 3, 0) : configured + 3])
    assert set(missing) <= around and len(missing) <= configured - sent_before + 5
    assert configured - sent_before <= 150  # configured again within 1.5 s of the device's return
    assert set(got) <= set(emu.sent_rows)
    faults = session.meta["recording"]["faults"]
    assert {f["kind"] for f in faults} == {f.kind for f in faulty_run[5].faults}


@pytest.mark.slow
def test_a_frozen_picture_is_not_tracked(faulty_run):
    session = faulty_run[-1]
    u = np.asarray(session.camera["u"])
    t = np.asarray(session.camera["t"]) - _first_frame(session)
    lost = np.flatnonzero(np.isnan(u) & (t > 1.0))
    runs = np.split(lost, np.flatnonzero(np.diff(lost) > 1) + 1)
    frozen = max(runs, key=len)
    # the picture of 8.5 s delivered again by the frames until 9.2 s: 21 frames, 20 repeats
    assert len(frozen) == round((FREEZE[1] - FREEZE[0]) * 30) - 1
    assert t[frozen[0]] == pytest.approx(FREEZE[0] + 1 / 30, abs=0.1)
    assert len(lost) - len(frozen) <= 3  # besides: the tracker's own losses (after the stall)
    # the arm's reach bounds the tracker only while the IMU is fresh: not from an elbow left over
    # from before the cable was pulled
    reasons = session.camera.extra["lost_reason"]
    assert "outside_reach" not in reasons and reasons.count("repeated_frame") == len(frozen)


# --- the pieces, without a live run ---------------------------------------------------------------


def test_monitor_reports_each_episode_once_with_its_time():
    said = []
    m = StreamMonitor(say=said.append, camera_fps=30.0)
    t = 0.0
    for k in range(300):  # 10 s: no frames from 2 to 3 s, 5 fps from 5 to 7 s, frozen 8-8.5 s
        t = k / 30
        m.poll(t)
        m.imu(t)
        if not (2.0 <= t < 3.0 or (5.0 <= t < 7.0 and k % 6)):
            m.frame(t, repeated=8.0 < t < 8.5)
    kinds = [f.kind for f in m.faults]
    assert kinds == ["camera_stalled", "camera_slow", "camera_frozen"]
    stall, slow, frozen = m.faults
    assert stall.t == pytest.approx(2.0 - 1 / 30, abs=1e-9) and stall.until == pytest.approx(3.0, abs=0.04)
    assert slow.t == pytest.approx(5.0, abs=0.25) and slow.until == pytest.approx(7.1, abs=0.2)
    assert frozen.t == pytest.approx(8.0 + 1 / 30, abs=0.01) and frozen.until == pytest.approx(8.5, abs=0.04)
    assert len(said) == 6
    m.poll(t + 1.0, camera=False)  # the IMU quiet for a second
    assert m.faults[-1].kind == "imu_silent" and m.faults[-1].t == pytest.approx(t)
    m.poll(t + 2.0, camera=False)
    assert len(m.faults) == 4  # still the same episode: not reported again
    m.close(t + 3.0)
    assert m.faults[-1].until == t + 3.0 and "still on" in said[-1]


def test_monitor_corruption_episode_from_the_reader_counts():
    class Reader:
        counts = {"bytes skipped": 0, "bad checksums": 0}

        def damage_counts(self):
            return dict(self.counts)

    r, said = Reader(), []
    m = StreamMonitor(say=said.append)
    m.poll(0.0, r)
    r.counts = {"bytes skipped": 40, "bad checksums": 2}
    m.poll(0.1, r)
    r.counts = {"bytes skipped": 90, "bad checksums": 5}
    m.poll(0.2, r)
    m.poll(1.0, r)
    assert len(m.faults) == 1 and m.faults[0].until is None  # quiet for 0.8 s: not over yet
    m.poll(1.3, r)
    f = m.faults[0]
    assert (f.kind, f.t, f.until) == ("imu_corrupted", 0.1, 0.2)
    assert f.detail == "40 bytes skipped, 2 bad checksums"
    assert f.end_detail == "90 bytes skipped, 5 bad checksums"  # over the whole episode


def test_clock_mapper_re_anchors_when_the_device_clock_restarts():
    R = np.eye(3)
    m = ClockMapper()
    ts = [m(ImuReading(100.0 + k / 100, R, k / 100), 100.0 + k / 100 + 0.003) for k in range(50)]
    assert ts[-1] == pytest.approx(100.493, abs=1e-9)
    # the device was power-cycled: its clock starts from 0 again, 2 s later on the host
    t = m(ImuReading(102.5, R, 0.0), 102.505)
    assert t == pytest.approx(102.505, abs=1e-9)
    assert m(ImuReading(102.51, R, 0.01), 102.52) == pytest.approx(102.515, abs=1e-9)
    m.reanchor()  # the port was reopened: the offset is found afresh, time still increases
    assert m(ImuReading(102.6, R, 0.02), 102.6) == pytest.approx(102.6)


def test_playback_ping_pong_and_the_looped_video(tmp_path):
    p = Playback(np.array([0.0, 0.1, 0.2, 0.3]), seconds=1.25)
    steps = [p.step(k) for k in range(14)]
    assert [s[0] for s in steps if s] == [0, 1, 2, 3, 2, 1, 0, 1, 2, 3, 2, 1, 0]
    assert [s[2] for s in steps[3:7]] == [False, True, True, False]
    np.testing.assert_allclose([s[1] for s in steps if s], np.arange(13) * 0.1, atol=1e-12)
    assert steps[13] is None and Playback(np.arange(3.0)).step(3) is None
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    for k in range(5):
        w.write(np.full((24, 32, 3), 40 * k, np.uint8))
    w.release()
    v = LoopedVideo(path, seconds=1.01)
    means, times = [], []
    while True:
        ok, img = v.read()
        if not ok:
            break
        means.append(round(float(img.mean()) / 40))
        times.append(v.get(cv2.CAP_PROP_POS_MSEC))
    assert means == [0, 1, 2, 3, 4, 3, 2, 1, 0, 1, 2]  # forwards, backwards, forwards
    np.testing.assert_allclose(times, np.arange(11) * 100.0, atol=1e-9)


def test_faulty_camera_and_repeated_frames(tmp_path):
    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (32, 24))
    rng = np.random.default_rng(0)
    for _ in range(40):
        w.write(rng.integers(0, 255, (24, 32, 3), dtype=np.uint8))  # sensor noise: no two alike
    w.release()
    cam = FaultyCamera(
        cv2.VideoCapture(str(path)), stalls=[(1.0, 1.5)], slow=[(2.0, 3.0, 2.0)], freezes=[(3.2, 3.6)]
    )
    frames = list(VideoSource(cam, "clip", fps=10.0))
    t = np.round([f.t for f in frames], 6)
    assert not ((t >= 1.0) & (t < 1.5)).any()  # the stall
    assert list(t[(t >= 2.0) & (t < 3.0)]) == [2.4, 2.9]  # 2 frames/s
    repeated = [f.t for f in frames if f.repeated]
    assert np.allclose(repeated, [3.3, 3.4, 3.5])  # the picture of 3.2 s, three more times
    assert sum(f.dropped_before for f in frames) == 5 + 8  # the stall's and the slow second's
