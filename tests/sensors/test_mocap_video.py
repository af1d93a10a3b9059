"""Video from motion capture (issue 35, part 1): a real trial's kinematics rendered through the
virtual camera, tracked by CAMSHIFT with the arm's reach. The clip is rendered here from the UE_ADL
excerpt under tests/data/ue-adl (see its SOURCES.md): 3 s of drinking, 90 frames."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from estimator.app.cli import main
from estimator.fusion.reach import ArmReach
from sensors.camshift import track_session
from sensors.mocap import (
    MocapError,
    VirtualSensors,
    import_to_session,
    import_trial,
    virtual_session,
    virtual_video,
)
from sensors.session import CAMERA_SCHEMA, read_session, read_table, write_table
from tests.paths import DATA

STATIC = DATA / "ue-adl" / "ADL001_static.csv"
DRINK = DATA / "ue-adl" / "ADL001DR1_excerpt.csv"
OCCLUSION = (1.0, 0.5)  # s: another hand over the band


@pytest.fixture(scope="module")
def drink():
    return import_trial(DRINK, STATIC, "R")


@pytest.fixture(scope="module")
def rendered(drink, tmp_path_factory):
    """The drinking excerpt rendered with an occlusion and a circling look-alike, then tracked."""
    out = tmp_path_factory.mktemp("video") / "drink"
    virtual = VirtualSensors(video=True, occlusions=(OCCLUSION,), distractor=True)
    import_to_session(DRINK, STATIC, "R", out, virtual=virtual)
    session = read_session(out)
    table = track_session(session, reach=ArmReach(session))
    truth = read_table(out / "truth_camera.csv", CAMERA_SCHEMA)
    return session, table, truth


def test_the_video_is_the_virtual_cameras_view_of_the_trial(drink):
    exact = VirtualSensors(pixel_noise_px=0.0)
    pixels, _ = virtual_session(drink, exact)
    view = virtual_video(drink, exact)
    # the band's true pixel is the virtual camera's wrist, frame for frame (the same pose and lens)
    assert len(view.frames) == len(pixels.camera) == len(view.t) == 90
    np.testing.assert_allclose(view.t, pixels.camera["t"], atol=1e-9)
    np.testing.assert_allclose(view.band_px, pixels.camera.stack("u", "v"), atol=1e-3)
    assert view.visible.all() and view.frames[0].shape == (480, 640, 3)
    # the box to start from is all band: its colour, in the first frame
    x, y, w, h = view.band_roi
    patch = view.frames[0][y : y + h, x : x + w].reshape(-1, 3).astype(float)
    assert w >= 3 and np.abs(patch.mean(0) - (40, 200, 60)).max() < 25
    # the video has its own random stream: the IMU is the same with it or without
    with_video, _ = virtual_session(drink, VirtualSensors(pixel_noise_px=0.0, video=True), view)
    np.testing.assert_array_equal(with_video.imu["roll"], pixels.imu["roll"])
    assert with_video.camera is None and with_video.meta["video"] == "video.avi"
    assert with_video.meta["virtual_sensors"]["band_roi"] == view.band_roi
    # a view already rendered is used, not rendered again
    given = dataclasses.replace(view, band_roi=[1, 2, 3, 3])
    again, _ = virtual_session(drink, VirtualSensors(pixel_noise_px=0.0, video=True), given)
    assert again.meta["virtual_sensors"]["band_roi"] == [1, 2, 3, 3]


@pytest.mark.slow
def test_the_tracker_follows_the_band_on_real_motion_and_says_when_it_is_hidden(rendered):
    # Measured: every visible frame within 5 px (median 1.9 px), no position while hidden, the band
    # found again on the first frame it is back; the look-alike circles it at 1.5-3 band sizes.
    session, table, truth = rendered
    fraction = np.array([float(x) for x in truth.extra["band_fraction"]])
    err = np.linalg.norm(table.stack("u", "v") - truth.stack("u", "v"), axis=1)
    visible, hidden = fraction > 0.5, fraction < 0.25
    assert hidden.sum() >= 15 and visible.sum() >= 70
    assert np.mean(err[visible] < 5.0) >= 0.95 and np.nanmedian(err[visible]) < 3.0
    assert (hidden & ~np.isnan(err)).sum() <= 2
    back = np.flatnonzero(hidden)[-1] + 1
    assert err[back] < 5.0
    reasons = np.array(table.extra["lost_reason"])
    assert set(reasons[hidden & np.isnan(err)]) == {"hidden"}
    t_hidden = np.asarray(truth["t"])[hidden]
    assert t_hidden.min() == pytest.approx(OCCLUSION[0], abs=0.1)


@pytest.mark.slow
def test_on_real_motion_a_lookalike_appearing_while_the_band_is_hidden_is_held_back(tmp_path):
    """The excerpt rendered with a hand over the band for 0.5 s (17 frames), and a disc of the
    band's colour that appears 0.1 s into it, 45 px from where the band went towards the elbow,
    inside the arm's reach. Measured: without the look-alike memory and the hold (both off) the disc
    was reported on 14 of the hidden frames and kept after the band came back (40 % of the visible
    frames within 5 px); with them, on none, the band back on its first frame, 100 %."""
    import cv2

    from sensors.camshift import TrackerConfig, track_targets
    from sensors.video import VideoSource

    import_to_session(
        DRINK, STATIC, "R", tmp_path / "s", virtual=VirtualSensors(video=True, occlusions=(OCCLUSION,))
    )
    session = read_session(tmp_path / "s")
    truth = read_table(tmp_path / "s" / "truth_camera.csv", CAMERA_SCHEMA)
    fraction = np.array([float(x) for x in truth.extra["band_fraction"]])
    band, t = truth.stack("u", "v"), np.asarray(truth["t"])
    reach = ArmReach(session)
    polygons = [reach(x) for x in t]
    hidden, visible = fraction < 0.05, fraction >= 0.5
    a, b = np.flatnonzero(hidden)[0], np.flatnonzero(hidden)[-1] + 1
    toward = polygons[a].reshape(-1, 2).mean(0) - band[a]
    c = band[a] + 45.0 * toward / np.linalg.norm(toward)
    with VideoSource.open(tmp_path / "s" / "video.avi") as source:
        frames = [f.image for f in source]
    for k in range(a + 3, len(frames)):
        cv2.circle(frames[k], (int(c[0]), int(c[1])), 7, (40, 200, 60), -1, lineType=cv2.LINE_AA)
    back = b + np.flatnonzero(visible[b:])[0]
    runs = {}
    for name, config in [
        ("off", TrackerConfig(lookalike_frames=0, confirm_frames=0, switch_frames=0)),
        ("on", None),
    ]:
        roi = session.meta["virtual_sensors"]["band_roi"]
        ((uv, _),) = track_targets(frames, [roi], config, lambda k: polygons[k], times=lambda k: t[k])
        err = np.linalg.norm(uv - band, axis=1)
        tracked = ~np.isnan(err)
        runs[name] = (
            int(tracked[a:b].sum()),
            bool(tracked[back] and err[back] < 5.0),
            (tracked & (err < 5.0))[visible].mean(),
        )
    assert runs["off"][0] > 10 and not runs["off"][1] and runs["off"][2] < 0.6, runs
    assert runs["on"][0] <= 2 and runs["on"][1] and runs["on"][2] >= 0.95, runs


@pytest.mark.slow
def test_the_modes_fuse_the_tracked_pixels_as_well_as_the_virtual_cameras(tmp_path):
    """Issue 35's end-to-end target on the excerpt, rendered without occluders: each filter's wrist
    from the tracked pixels within 1.25x of its wrist from the virtual camera's (1.5 px). Measured:
    ekf 1.86 against 2.05 cm, rts 2.23 against 2.35 (the tracker's pixel fused as the centroid of
    the band's visible part, the hand's cover; geometric, which takes it for the band's centre,
    2.17 against 2.01)."""
    from estimator.replay import replay

    video, virtual = tmp_path / "video", tmp_path / "virtual"
    import_to_session(DRINK, STATIC, "R", video, virtual=VirtualSensors(video=True))
    session = read_session(video)
    write_table(video / "camera.csv", track_session(session, reach=ArmReach(session)))
    import_to_session(DRINK, STATIC, "R", virtual, virtual=VirtualSensors())
    tracked, projected = read_session(video), read_session(virtual)
    for mode in ("ekf", "rts"):
        from_video = replay(tracked, mode)
        assert from_video.metrics["hand_cover_m"] > 0
        ratio = from_video.metrics["wrist"]["mean_cm"] / replay(projected, mode).metrics["wrist"]["mean_cm"]
        assert ratio < 1.1, (mode, ratio)


def test_import_mocap_video_writes_the_video_and_leaves_camera_csv_to_track(tmp_path, capsys):
    out = tmp_path / "s"
    args = ["import-mocap", str(DRINK), "--static", str(STATIC), "--side", "R", "--out", str(out)]
    assert main(args + ["--virtual-sensors"]) == 0
    assert (out / "camera.csv").exists()
    capsys.readouterr()
    assert main(args + ["--video", "--overwrite"]) == 0
    said = capsys.readouterr().out
    assert "video.avi: 90 frames (640x480, 30 fps), the band in view on 90" in said
    assert f"armtrack track {out}" in said
    # the earlier import's camera.csv is not of this video: it is gone
    assert not (out / "camera.csv").exists() and (out / "video.avi").stat().st_size > 100_000
    meta = json.loads((out / "session.json").read_text())
    assert meta["video"] == "video.avi" and meta["virtual_sensors"]["video"] is True
    assert main(["track", str(out)]) == 0
    assert np.isfinite(read_table(out / "camera.csv", CAMERA_SCHEMA)["u"]).mean() > 0.95
    for bad, said in (
        (["--occlusion", "1.0,0.5"], "--occlusion and --distractor are drawn in the video: they need"),
        (["--video", "--occlusion", "1.0"], "--occlusion '1.0': expected START,SECONDS"),
        (["--video", "--occlusion=-1,0.5"], "expected START >= 0 and SECONDS > 0"),
    ):
        capsys.readouterr()
        assert main(args + bad + ["--overwrite"]) == 2
        err = capsys.readouterr().err.strip()
        assert said in err and len(err.splitlines()) == 1


def test_virtual_sensor_options_for_the_video_are_checked():
    with pytest.raises(MocapError, match="need video=True"):
        VirtualSensors(distractor=True).validate()
    with pytest.raises(MocapError, match="occlusion 1"):
        VirtualSensors(video=True, occlusions=((1.0, 0.0),)).validate()
