"""Live fusion against the emulators: the recorded-then-replayed session gives the live result."""

import dataclasses
import io
import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from estimator.app.live import EST_COLUMNS, live_fusion, run_live
from estimator.fusion.inputs import prepare, time_origin
from estimator.modes import get_mode
from estimator.replay import replay
from sensors.emulators import XbusEmulator
from sensors.record import open_imu
from sensors.session import SessionClock, read_session
from sensors.simulate import write_simulation
from sensors.video import VideoSource
from tests.figures import assert_figure
from tests.ideal import simulate
from tests.paths import ROOT

# the filters' maths on the simulator's ideal arm: modes by name start from IDEAL_ARM (tests/conftest.py)
IDEAL_ARM_SIMULATOR = True


@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live")
    sim = simulate(seconds=4.0, seed=3, exercise="elbow_flexion")
    folder = write_simulation(sim, tmp / "src")
    setup = json.loads((folder / "session.json").read_text())
    # a calibrated set-up block (small values: this simulation has none), applied live as in replay
    setup["setup"] = {
        "mounting_deg": [0.4, -0.3, 0.2],
        "band_offset_m": 0.005,
        "time_offset_s": 0.004,
        "forearm_length": 0.27,
    }
    mode = get_mode("ekf")
    out = io.StringIO()
    clock = SessionClock()
    time.sleep(4.0)  # a slow start (compilation, imports) before the sensors start
    fusion = live_fusion(setup, mode, out, clock)
    fusion.ready_t = clock()  # the session clock when the filter was ready
    preview = cv2.VideoWriter(str(tmp / "preview.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (640, 480))
    with XbusEmulator(sim.session.imu) as emu:
        source = VideoSource.open(folder / "video.avi", clock=clock, realtime=True)
        imu = open_imu(emu.path)
        roi = tuple(setup["simulation"]["band_roi"])
        _, stats = run_live(fusion, setup, imu, iter(source), roi, tmp / "rec", preview=preview)
        source.close()
    preview.release()
    return sim, fusion, stats, out.getvalue(), tmp / "rec", mode


@pytest.mark.slow
def test_live_rows_and_recording(live_run):
    sim, fusion, stats, text, rec, _ = live_run
    lines = text.splitlines()
    assert lines[0] == EST_COLUMNS
    assert stats.imu_samples == len(sim.session.imu) and stats.frames == len(sim.cam_t)
    assert fusion.rows == stats.frames == len(lines) - 1
    session = read_session(rec)
    assert len(session.camera) == stats.frames and "confidence" in session.camera.extra
    # One clock, counting from the end of the start-up as a recording counts from its start: the
    # four seconds slept and the compilation are not on it; the samples and estimates come after its
    # zero, as soon as the devices are open (2.3 s at most measured on a loaded 2-core machine, so
    # the bound is the slept time, which a clock counting it could not come under).
    first_row_t = float(lines[1].split(",")[0])
    assert 0.0 <= fusion.ready_t < 0.05
    assert fusion.ready_t < session.imu["t"][0] < 4.0 and fusion.ready_t < first_row_t < 4.0


@pytest.mark.slow
def test_replay_of_the_recording_equals_the_live_run(live_run):
    _, _, _, text, rec, mode = live_run
    rows = np.array([[float(x) for x in line.split(",")] for line in text.splitlines()[1:]])
    session = read_session(rec)
    assert session.meta["setup"]["time_offset_s"] == 0.004  # the recording keeps the set-up
    res = mode.run(prepare(session))
    # a mode counts time from the session's time origin (float32 keeps wall-clock stamps' resolution)
    np.testing.assert_allclose(np.asarray(res.t) + time_origin(session), rows[:, 0], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.asarray(replay(session, mode).result.t), rows[:, 0])
    # the rows are at the capture times: the camera's stamps less the calibrated clock offset
    np.testing.assert_allclose(rows[:, 0], session.camera["t"] - 0.004, atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.wrist), rows[:, 4:7], atol=1e-9)
    np.testing.assert_allclose(np.asarray(res.elbow), rows[:, 1:4], atol=1e-9)
    np.testing.assert_allclose(np.degrees(np.asarray(res.flexion)), rows[:, 10], atol=1e-6)
    np.testing.assert_allclose(np.asarray(res.wrist_std), rows[:, 11], rtol=1e-6)


@pytest.mark.slow
def test_live_estimates_follow_the_arm(live_run):
    # The recording's clock is not the simulator's, but the arm is: the live wrist track spans the
    # simulated one (elbow flexion about 110 degrees at 27 cm).
    sim, _, _, text, _, _ = live_run
    rows = np.array([[float(x) for x in line.split(",")] for line in text.splitlines()[1:]])
    assert np.ptp(rows[:, 10]) > 60.0
    assert np.all(np.abs(np.linalg.norm(rows[:, 4:7] - rows[:, 1:4], axis=1) - 0.27) < 1e-6)


@pytest.mark.slow
def test_preview_shows_the_estimated_arm(live_run):
    _, fusion, stats, _, rec, _ = live_run
    with VideoSource.open(rec.parent / "preview.avi") as src:
        frames = [f.image for f in src]
    assert len(frames) == fusion.rows  # one preview frame per estimate
    # The forearm is drawn in (255, 120, 0): present in the preview, absent from the raw video.
    blue = [((np.abs(f.astype(int) - [255, 120, 0]).sum(-1)) < 60).sum() for f in frames]
    assert np.median(blue) > 50


def test_cli_live_refuses_an_offline_mode(tmp_path, capsys):
    from estimator.app.cli import main

    folder = write_simulation(simulate(seconds=1.0, seed=0, video=False), tmp_path / "s")
    for mode in ("rts", "batch", "geometric"):
        argv = ["live", "--setup", str(folder), "--imu", "/dev/null", "--camera", "0", "--mode", mode]
        assert main(argv) == 2
        assert "online filter" in capsys.readouterr().err


def test_cli_live_needs_the_band_region(tmp_path, capsys):
    from estimator.app.cli import main

    folder = write_simulation(simulate(seconds=1.0, seed=0, video=False), tmp_path / "s")
    assert main(["live", "--setup", str(folder), "--imu", "/dev/null", "--camera", "0"]) == 2
    err = capsys.readouterr().err
    assert "--roi" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_latency_summary_separates_the_start_up_transient(live_run):
    from estimator.app.live import LatencyReport

    r = LatencyReport()
    r.latencies_ms = [700.0, 400.0, 90.0] + [5.0] * 20 + [9.0]
    r.latency_t = [0.0, 0.1, 0.5] + [1.0 + 0.01 * k for k in range(21)]
    s = r.summary()
    assert s["events"] == 24 and s["steady_events"] == 21  # the first second left out
    assert s["steady_median_latency_ms"] == 5.0 and s["steady_max_latency_ms"] == 9.0
    assert s["mean_latency_ms"] > 50.0  # the whole run carries the transient
    live = live_run[1].report.summary()  # the emulated live run: both parts are there
    assert 0 < live["steady_events"] < live["events"]
    assert live["steady_median_latency_ms"] <= live["p95_latency_ms"]


@pytest.mark.slow
def test_soak_benchmark_reports_both_windows_and_memory(tmp_path):
    # A few seconds of the hour-long benchmark: the clip plays forwards and backwards past its end,
    # the two windows and the memory samples are where they should be, the figure is written.
    from estimator.app.bench import bench_soak

    plot = tmp_path / "soak.png"
    out = bench_soak(7.0, clip_seconds=3.0, window_s=2.0, plot=plot, log=lambda m: None, memory_every_s=0.5)
    # The 3 s clip played past its end (more than one pass of its frames and samples), and no more
    # than the devices' rates (30 + 100 events a second) allow in the 7 s and half a second of
    # start and end: bounds a busy machine cannot break (it fuses late, not less; a count against
    # the wall clock would depend on the load). Measured idle: 210 rows, 909-913 events.
    assert 3.0 * 30 < out["rows"] <= 7.5 * 30
    assert 3.0 * 130 < out["events"] <= 7.5 * 130
    for w in ("first_window", "last_window"):
        assert 0 < out[w]["events"] <= 2.1 * 130
        assert 0 < out[w]["median_ms"] <= out[w]["p95_ms"] <= out[w]["max_ms"]
    first, last = out["first_window"], out["last_window"]
    assert out["median_ratio_last_first"] == last["median_ms"] / first["median_ms"]
    assert len(out["memory"]) >= 10 and out["peak_rss_mb"] >= max(m for _, m in out["memory"])
    assert_figure(plot, min_size=(700, 500), colours=2, min_pixels=30)  # median and 95th percentile


def _fed(fusion, batches):
    """Feed ``batches`` of (kind, t, z) to ``fusion``, letting the filter run everything it can
    after each batch (what a loaded machine does between the camera's stamp and its push)."""
    import threading

    from estimator.app.live import CAMERA

    drained = threading.Event()
    drained.set()
    for batch in batches:
        for kind, t, z in batch:
            fusion.push(kind, t, z, bool(np.isfinite(z).all()) if kind == CAMERA else True)
        fusion.run(drained)
    fusion.end(0)
    fusion.end(CAMERA)
    fusion.run(drained)
    return np.array([[float(x) for x in line.split(",")] for line in fusion.out.getvalue().splitlines()[1:]])


@pytest.mark.slow
def test_a_frame_announced_after_later_imu_samples_is_fused_in_its_place(tmp_path):
    # The camera thread stamps a frame, then hands it over; on a loaded machine the filter can run
    # IMU samples stamped after the frame in between. The frame is still fused in its time order
    # (the filter goes back over those samples), so the rows are the in-order ones; only a frame
    # older than the last frame fused is left out, and counted.
    from estimator.app.live import CAMERA, IMU

    sim = simulate(seconds=2.0, seed=5, exercise="elbow_flexion", video=False)
    folder = write_simulation(sim, tmp_path / "s")
    setup = json.loads((folder / "session.json").read_text())
    imu = read_session(folder).imu
    rng = np.random.default_rng(0)
    uv = np.asarray(sim.wrist_pixel, float) + rng.normal(0.0, 1.0, (len(sim.cam_t), 2))

    class Late(SessionClock):  # every event has waited long enough to be released
        def __call__(self):
            return 1e6

    def fusion():
        return live_fusion(setup, get_mode("ekf"), io.StringIO(), Late())

    f0 = fusion()
    events = [
        (IMU, t, f0.imu_matrix([r, p, y]))
        for t, r, p, y in zip(imu["t"], imu["roll"], imu["pitch"], imu["yaw"], strict=True)
    ]
    events += [(CAMERA, float(t), uv[k]) for k, t in enumerate(sim.cam_t)]
    events.sort(key=lambda e: (e[1], e[0]))
    in_order = _fed(f0, [events])
    assert len(in_order) == len(sim.cam_t) and f0.rewinds == 0

    # one event at a time, as the sensors deliver them, except that frames 20, 35 and 47 reach the
    # filter only after the next two IMU samples have run
    batches, held, frame = [], None, 0
    for e in events:
        if e[0] == CAMERA:
            if held is not None:
                batches.append([held[0]])
                held = None
            if frame in (20, 35, 47):
                held = [e, 2]
                frame += 1
                continue
            frame += 1
        batches.append([e])
        if held is not None and e[0] == IMU:
            held[1] -= 1
            if held[1] == 0:
                batches.append([held[0]])
                held = None
    f1 = fusion()
    rows = _fed(f1, batches)
    assert f1.rewinds == 3 and f1.late_events == 0
    np.testing.assert_array_equal(rows[:, :-1], in_order[:, :-1])  # all but the latency column

    # a frame that reaches the filter after the next frame: left out, counted, the rest unchanged
    cams = [k for k, e in enumerate(events) if e[0] == CAMERA]
    swapped = (
        events[: cams[30]] + events[cams[30] + 1 : cams[31] + 1] + [events[cams[30]]] + events[cams[31] + 1 :]
    )
    f2 = fusion()
    rows = _fed(f2, [[e] for e in swapped])
    assert f2.late_events == 1 and len(rows) == len(in_order) - 1
    np.testing.assert_array_equal(rows[:30, :-1], in_order[:30, :-1])
    assert not np.isin(in_order[30, 0], rows[:, 0])


@pytest.mark.slow
def test_cli_live_fuses_a_users_sensor_from_an_emulated_stream(live_run, tmp_path, capsys):
    """`armtrack live --sensor examples/elbow_marker.py:ElbowMarker --emulate-sensors S`: the
    marker's recorded pixel k is fused with live frame k, exactly as a replay of the recording
    (with the marker's column added) fuses it, and it pulls the elbow toward the truth."""
    import csv
    import shutil

    from estimator.app.cli import main
    from estimator.fusion import load_sensor
    from estimator.fusion.synthesis import add_sensor_columns

    sim, *_ = live_run
    marker = f"{ROOT / 'examples' / 'elbow_marker.py'}:ElbowMarker"
    folder = shutil.copytree(Path(live_run[4]).parent / "src", tmp_path / "marked")
    assert main(["track", str(folder)]) == 0  # camera.csv, to which the marker's column is added
    add_sensor_columns(folder, [load_sensor(marker)], seed=3, camera=sim.camera_true)
    roi = ",".join(
        str(int(v)) for v in json.loads((folder / "session.json").read_text())["simulation"]["band_roi"]
    )
    out, rec = tmp_path / "live.csv", tmp_path / "rec"
    with XbusEmulator(sim.session.imu) as emu:
        argv = ["live", "--setup", str(folder), "--imu", emu.path, "--camera", str(folder / "video.avi")]
        argv += ["--roi", roi, "--out", str(out), "--record", str(rec), "--sensor", marker]
        assert main(argv + ["--emulate-sensors", str(folder)]) == 0, capsys.readouterr().err
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    marked = read_session(folder)
    assert len(rows) == len(marked.camera) == len(sim.cam_t)
    # the recording with the marker's column (row k: the marker's sample k) replays to the live rows
    with open(rec / "camera.csv", newline="") as f:
        table = list(csv.reader(f))
    cells = list(zip(marked.camera.extra["elbow_u"], marked.camera.extra["elbow_v"], strict=True))
    with open(rec / "camera.csv", "w", newline="") as f:
        csv.writer(f).writerows(
            [table[0] + ["elbow_u", "elbow_v"]] + [r + list(c) for r, c in zip(table[1:], cells, strict=True)]
        )
    recorded = read_session(rec)
    with_marker = dataclasses.replace(get_mode("ekf"), extra_sensors=(load_sensor(marker),))
    res = replay(recorded, with_marker).result
    # (a replay leaves frames after the IMU's last sample unestimated; the live run, whose IMU
    # may end before its last frame, predicts them. How many there are depends on the machine's
    # load: the recorder stamps each IMU sample with the smallest host-minus-device offset seen so
    # far, so samples read late at the start are stamped late and the IMU's stamps end early;
    # measured 0-9 frames of 120 on this project's 2-core machine, up to 18 with other work on it)
    within = np.asarray(res.t) <= recorded.imu["t"][-1]
    assert within.sum() >= len(rows) - 30 and not np.isnan(np.asarray(res.elbow)[within]).any()
    np.testing.assert_allclose(np.asarray(res.elbow)[within], rows[within, 1:4], atol=1e-9)
    np.testing.assert_allclose(np.asarray(res.wrist)[within], rows[within, 4:7], atol=1e-9)
    # and the marker moved the elbow toward the truth (frame k of the live run is frame k simulated)
    truth = sim.session.truth
    true_elbow = np.stack([np.interp(sim.cam_t, truth["t"], truth[f"elbow_{a}"]) for a in "xyz"], -1)
    plain = np.asarray(replay(recorded, get_mode("ekf")).result.elbow)
    err_marker = np.linalg.norm(rows[within, 1:4] - true_elbow[within], axis=1).mean()
    err_plain = np.linalg.norm(plain[within] - true_elbow[within], axis=1).mean()
    # (this short simulation's elbow is within 4 mm already: the marker moves it by millimetres)
    assert np.abs(rows[within, 1:4] - plain[within]).max() > 1e-3
    assert err_marker < err_plain, (err_marker, err_plain)
    # a sensor of one's own without an emulated stream is a one-line usage error
    capsys.readouterr()
    argv = ["live", "--setup", str(folder), "--imu", "/dev/null", "--camera", "0", "--roi", roi]
    assert main(argv + ["--sensor", marker]) == 2
    err = capsys.readouterr().err
    assert "--emulate-sensors" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_live_tracking_is_held_to_the_arms_reach(tmp_path, capsys, monkeypatch):
    """`armtrack live` bounds the tracker by the IMU's elbow at each frame, as `track` does: with the
    band hidden for 0.8 s and a disc of its colour 150 px away (out of the forearm's reach), the live
    recording reports no position while the band is hidden and says why, also when the camera loop
    falls a second behind the IMU (as on a busy machine); with --no-reach the whole-frame search
    refuses the disc as a look-alike seen before."""
    from estimator.app.cli import main
    from sensors.camshift import CamShiftTracker
    from sensors.session import CAMERA_SCHEMA, read_table
    from sensors.video import write_video

    sim = simulate(seconds=4.0, seed=3, exercise="elbow_flexion", occlusions=((1.5, 0.8),))
    folder = write_simulation(sim, tmp_path / "src")
    frames = []
    for frame in sim.frames:  # a green mug on the table, 150 px to the right of the band's start
        frame = frame.copy()
        c = sim.wrist_pixel[0] + [150.0, 0.0]
        cv2.circle(frame, (int(c[0]), int(c[1])), 9, sim.config.band_bgr, -1, lineType=cv2.LINE_AA)
        frames.append(frame)
    write_video(folder / "video.avi", frames, sim.config.camera_rate_hz)
    roi = ",".join(str(int(v)) for v in sim.session.meta["simulation"]["band_roi"])
    hidden = (
        np.array(
            [float(x) for x in read_table(folder / "truth_camera.csv", CAMERA_SCHEMA).extra["band_fraction"]]
        )
        < 0.25
    )
    reported = {}
    update = CamShiftTracker.update

    def late_update(self, *args, **kwargs):  # 45 ms a frame of 33 ms: 1.4 s behind after 4 s
        time.sleep(0.045)
        return update(self, *args, **kwargs)

    for name, extra in (("reach", []), ("whole", ["--no-reach"]), ("late", [])):
        rec = tmp_path / f"rec-{name}"
        if name == "late":
            monkeypatch.setattr(CamShiftTracker, "update", late_update)
        with XbusEmulator(sim.session.imu) as emu:
            argv = ["live", "--setup", str(folder), "--imu", emu.path, "--camera", str(folder / "video.avi")]
            argv += ["--roi", roi, "--out", str(tmp_path / f"{name}.csv"), "--record", str(rec)]
            assert main(argv + extra) == 0, capsys.readouterr().err
        cam = read_table(rec / "camera.csv", CAMERA_SCHEMA)
        n = min(len(cam), len(hidden))
        found = np.isfinite(np.asarray(cam["u"][:n], float))
        reported[name] = int((found & hidden[:n]).sum()), np.array(cam.extra["lost_reason"][:n])
    assert hidden.sum() >= 20
    count, reasons = reported["reach"]
    assert count <= 2  # measured: 0
    assert set(reasons[hidden[: len(reasons)] & (reasons != "")]) <= {"hidden", "outside_reach"}
    assert (reasons == "outside_reach").sum() >= 10  # the disc was seen, and refused
    # without the bound, the disc, seen beside the band before it was hidden, is a look-alike the
    # tracker remembers (before the look-alike memory: 25 of the 26 hidden frames took it)
    count, reasons = reported["whole"]
    assert count <= 2 and (reasons == "lookalike").sum() >= 10
    # a late camera loop is bounded by the IMU sample at its frame's time (the newest sample was
    # 0.5-1 s later while the band was hidden; with it, measured: 25 hidden frames taken)
    count, reasons = reported["late"]
    assert count <= 2 and (reasons == "outside_reach").sum() >= 10


def test_a_frame_is_bounded_by_the_imu_sample_nearest_its_time():
    """The live tracker's reach comes from the IMU sample nearest the frame's time, not the newest:
    a camera loop that runs late on a busy machine still has an elbow (the failure it fixes: frames
    0.3-1.5 s behind the IMU were searched over the whole picture and took a look-alike)."""
    from estimator.app.live import STALE_ELBOW_S, ImuHistory

    h = ImuHistory(maxlen=300)
    assert h.nearest(1.0) is None
    for k in range(300):  # 3 s at 100 Hz
        h.append(k * 0.01, k)
    assert h.nearest(1.004) == 100 and h.nearest(1.006) == 101  # the nearest, on either side
    assert h.nearest(0.5) == 50  # a frame 2.5 s behind the newest sample
    assert h.nearest(2.99 + STALE_ELBOW_S - 1e-6) == 299  # ahead of the IMU, within the limit
    assert h.nearest(2.99 + STALE_ELBOW_S + 1e-3) is None  # an IMU gone quiet bounds nothing
    h.append(3.0, 300)  # the oldest sample leaves the history
    assert h.nearest(-STALE_ELBOW_S + 0.005) is None and h.nearest(0.01) == 1
