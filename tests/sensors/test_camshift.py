import cv2
import numpy as np
import pytest

from sensors.camshift import CamShiftTracker, track_frames, track_session
from sensors.session import SessionError, read_session
from sensors.simulate import write_simulation


@pytest.mark.slow
def test_tracks_the_rendered_band(short_video_sim):
    sim = short_video_sim
    uv, conf = track_frames(sim.frames, sim.session.meta["simulation"]["band_roi"])
    err = np.linalg.norm(uv - sim.wrist_pixel, axis=1)
    assert not np.isnan(err).any()
    assert np.median(err) < 2.0
    assert np.percentile(err, 95) < 5.0
    assert conf.min() > 0.3


def _disc_frames(n=40, hidden=range(15, 25), step=4):
    rng = np.random.default_rng(0)
    background = rng.integers(0, 255, size=(240, 320, 3), dtype=np.uint8)
    background = cv2.cvtColor(cv2.cvtColor(background, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)  # no colour
    frames, centres = [], []
    for k in range(n):
        f = background.copy()
        c = (60 + step * k, 120 + int(20 * np.sin(k / 5)))
        if k not in hidden:
            cv2.circle(f, c, 12, (40, 200, 60), -1)
        frames.append(f)
        centres.append(c)
    return frames, np.array(centres, float)


def test_lost_target_is_reported_and_reacquired():
    frames, centres = _disc_frames()
    uv, conf = track_frames(frames, (50, 110, 20, 20))
    lost = np.isnan(uv[:, 0])
    assert not lost[:15].any() and lost[15:25].all()  # never "tracked" while hidden
    assert not lost[25:].any()  # re-acquired on the first frame it is back
    err = np.linalg.norm(uv[~lost] - centres[~lost], axis=1)
    assert err.max() < 1.0
    assert (conf[15:25] < 0.25).all()


def test_roi_without_colour_is_refused():
    frames, _ = _disc_frames()
    with pytest.raises(ValueError, match="no saturated colour"):
        CamShiftTracker(frames[0], (200, 10, 20, 20))


def test_track_session_writes_frame_times_and_confidence(tmp_path, short_video_sim):
    folder = write_simulation(short_video_sim, tmp_path / "s")
    session = read_session(folder)
    table = track_session(session)
    assert len(table) == len(short_video_sim.cam_t)
    np.testing.assert_allclose(table["t"], short_video_sim.cam_t, atol=1e-9)
    assert "confidence" in table.extra
    session.meta.pop("simulation")
    with pytest.raises(SessionError, match="give --roi"):
        track_session(session)


def test_track_session_gives_no_position_on_a_frozen_picture(tmp_path, short_video_sim):
    from sensors.video import write_video

    folder = write_simulation(short_video_sim, tmp_path / "s")
    frames = list(short_video_sim.frames)
    frames[41:50] = [frames[40]] * 9  # the camera delivered the picture of frame 40 nine more times
    write_video(folder / "video.avi", frames, 30.0)
    u = np.asarray(track_session(read_session(folder))["u"])
    assert np.isnan(u[41:50]).all() and np.isfinite(u[:41]).all() and np.isfinite(u[50:]).mean() > 0.95


@pytest.fixture(scope="module", params=[(3, "elbow_flexion"), (2, "abduction")], ids=lambda p: p[1])
def living_room(request):
    """8 s clips with a ball of nearby hue (15 hue units off) circling the wrist, a hand passing in
    front of the band for 0.6 s and 1.0 s, a lamp going down to 60 % and up to 125 %, someone
    walking past in front of the camera, and an object 4 hue units off the band's colour carried
    slowly across the band (it hides the band for ~8 frames and stays beside it before and after).
    On the ideal arm, whose motion these clips' occlusions and pass were laid over."""
    from sensors.simulate import LIVING_ROOM
    from tests.ideal import simulate

    seed, exercise = request.param
    sim = simulate(seconds=8.0, seed=seed, exercise=exercise, **LIVING_ROOM)
    uv, conf = track_frames(sim.frames, sim.session.meta["simulation"]["band_roi"])
    return sim, uv, conf


LIVING_ROOM_PASS = (7.0, 1.0)  # sensors.simulate.LIVING_ROOM["passes"][0]


def test_a_cameras_gap_counts_in_how_fast_the_band_came_back():
    """A camera that stalls for a second: the disc comes back 60 px on, a second's pace of it. Given
    the frames' times the tracker reports it on its next frame; frames without times count as
    1/30 s apart, and the same jump in one frame is held back (``unconfirmed``) for
    ``confirm_frames`` (30), then reported."""
    from sensors.camshift import TrackerConfig, track_targets

    frames, _ = _disc_frames(n=110, hidden=(), step=2)
    keep = [k for k in range(110) if not 20 <= k < 50]
    clip = [frames[k] for k in keep]
    timed: list[str] = []
    ((uv, _),) = track_targets(clip, [(50, 110, 20, 20)], None, None, timed, times=lambda j: keep[j] / 30.0)
    assert np.isnan(uv[:, 0]).sum() <= 1 and "unconfirmed" not in timed  # (CAMSHIFT's window lost it)
    untimed: list[str] = []
    ((uv, _),) = track_targets(clip, [(50, 110, 20, 20)], None, None, untimed)
    held = [j for j, r in enumerate(untimed) if r == "unconfirmed"]
    assert len(held) == TrackerConfig().confirm_frames and held[0] <= 21, untimed
    assert held == list(range(held[0], held[-1] + 1)) and not np.isnan(uv[held[-1] + 1 :, 0]).any()


def _runs(mask):
    runs, k = [], 0
    while k < len(mask):
        if mask[k]:
            j = k
            while j < len(mask) and mask[j]:
                j += 1
            runs.append((k, j))
            k = j
        else:
            k += 1
    return runs


@pytest.mark.slow
def test_living_room_targets(living_room):
    sim, uv, conf = living_room
    visible, hidden = sim.band_fraction >= 0.5, sim.band_fraction < 0.05
    tracked = ~np.isnan(uv[:, 0])
    err = np.linalg.norm(uv - sim.wrist_pixel, axis=1)
    assert visible.sum() > 150 and hidden.sum() > 60
    assert (tracked & (err < 5.0))[visible].mean() >= 0.95  # the target
    assert np.median(err[visible & tracked]) < 2.0
    runs = _runs(hidden)
    assert len(runs) == 4  # two hands, someone walking past, the object of the band's colour
    for a, b in runs:
        assert tracked[a:b].sum() <= 2  # at most 2 frames reported while hidden, per occlusion
        back = b + np.flatnonzero(visible[b:])[0]
        assert tracked[back : back + 5].any()  # re-acquired within 5 frames of reappearing
        # On the band, not on the ball (which circles at 1.5 band sizes or more, >= 18 px away)
        # nor on the object of its colour (still beside it when the band reappears).
        assert np.median(err[back : back + 10][tracked[back : back + 10]]) < 6.0
    assert (conf[hidden] < 0.25).all() and np.median(conf[visible]) > 0.5


def test_an_object_of_the_band_colour_over_the_band_is_not_reported(living_room):
    # The pass: without the size, motion and colour checks CAMSHIFT followed the object and
    # reported it on 7-12 frames while the band was hidden under it (measured on these clips).
    sim, uv, _ = living_room
    t0, d = LIVING_ROOM_PASS
    near = np.abs(sim.cam_t - t0) < d / 2
    hidden = near & (sim.band_fraction < 0.05)
    assert hidden.sum() >= 6 and np.isnan(uv[hidden, 0]).all()
    err = np.linalg.norm(uv - sim.wrist_pixel, axis=1)
    beside = near & (sim.band_fraction >= 0.5) & ~np.isnan(uv[:, 0])
    assert beside.sum() >= 6 and np.percentile(err[beside], 90) < 5.0  # the band, not the object


def test_a_prediction_far_from_the_window_refuses_the_frame(short_video_sim):
    from sensors.camshift import CamShiftTracker

    sim = short_video_sim
    tracker = CamShiftTracker(sim.frames[0], sim.session.meta["simulation"]["band_roi"])
    for k in range(5):
        assert tracker.update(sim.frames[k]).tracked
    u, v = sim.wrist_pixel[5]
    assert not tracker.update(sim.frames[5], predicted=(u + 60.0, v)).tracked  # the arm says: not there
    p = tracker.update(sim.frames[6], predicted=tuple(sim.wrist_pixel[6]))  # found near it again
    assert p.tracked and np.hypot(p.u - sim.wrist_pixel[6][0], p.v - sim.wrist_pixel[6][1]) < 2.0
    assert 0.5 < p.confidence <= 1.0


def test_track_without_video_is_status_2(tmp_path, capsys):
    from estimator.app.cli import main
    from sensors.simulate import simulate

    folder = write_simulation(simulate(seconds=2.0, seed=0, video=False), tmp_path / "s")
    assert main(["track", str(folder)]) == 2
    err = capsys.readouterr().err
    assert "no video to track" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
def test_auto_roi_finds_the_band_and_track_stores_the_box(tmp_path, short_video_sim, capsys):
    import json

    from estimator.app.cli import main
    from sensors.camshift import find_band, parse_hue

    first = short_video_sim.frames[0]
    x, y, w, h = find_band(first, parse_hue("green"))
    rx, ry, rw, rh = short_video_sim.session.meta["simulation"]["band_roi"]
    # the found box overlaps the simulator's own box by most of its area
    ix = max(0, min(x + w, rx + rw) - max(x, rx))
    iy = max(0, min(y + h, ry + rh) - max(y, ry))
    assert ix * iy > 0.5 * min(w * h, rw * rh)
    assert find_band(np.full_like(first, 128), parse_hue("green")) is None  # grey: no band
    with pytest.raises(SessionError, match="expected a colour"):
        parse_hue("teal-ish")
    folder = write_simulation(short_video_sim, tmp_path / "s")
    meta = json.loads((folder / "session.json").read_text())
    meta["simulation"].pop("band_roi")  # as a real video: no box known
    (folder / "session.json").write_text(json.dumps(meta))
    assert main(["track", str(folder), "--auto-roi", "green"]) == 0
    stored = json.loads((folder / "session.json").read_text())["tracking"]
    assert f"band found at {','.join(map(str, stored['band_roi']))}" in capsys.readouterr().out
    assert stored["found_by"] == "--auto-roi green"
    np.testing.assert_allclose(stored["band_roi"], [x, y, w, h], atol=2)  # the video is MJPG-compressed
    assert (folder / "session.json.bak").exists()
    table = read_session(folder).camera
    assert np.isnan(table["u"]).mean() < 0.05  # tracked
    assert main(["track", str(folder)]) == 0  # the stored box is the default now
    assert main(["track", str(folder), "--auto-roi", "teal-ish"]) == 2
    assert "--auto-roi: expected a colour" in capsys.readouterr().err


def test_a_prediction_on_the_first_frame_is_taken(short_video_sim):
    # No appearance learnt yet: a caller's prediction next to the band is used, a far one refuses.
    from sensors.camshift import CamShiftTracker

    sim = short_video_sim
    roi = sim.session.meta["simulation"]["band_roi"]
    p = CamShiftTracker(sim.frames[0], roi).update(sim.frames[0], predicted=tuple(sim.wrist_pixel[0]))
    assert p.tracked and np.hypot(*(np.array([p.u, p.v]) - sim.wrist_pixel[0])) < 2.0
    far = sim.wrist_pixel[0] + [80.0, 0.0]
    assert not CamShiftTracker(sim.frames[0], roi).update(sim.frames[0], predicted=tuple(far)).tracked


# --- the arm bounds the tracker (estimator.fusion.reach) ---


@pytest.fixture(scope="module")
def hidden_band():
    """4 s of elbow flexion, the band hidden by a hand for 0.8 s from 1.5 s; its reach from the IMU."""
    from estimator.fusion.reach import ArmReach
    from sensors.simulate import simulate

    sim = simulate(seconds=4.0, seed=3, exercise="elbow_flexion", occlusions=((1.5, 0.8),))
    reach = ArmReach(sim.session)
    return sim, [reach(t) for t in sim.cam_t]


def _forgetful():
    """The tracker without its memory of look-alikes and without holding back a band that came back
    where it could hardly have gone (both are what these tests show the need of)."""
    from sensors.camshift import TrackerConfig

    return TrackerConfig(lookalike_frames=0, confirm_frames=0, switch_frames=0)


_FORGETFUL = _forgetful()


def _with_lookalike(sim, offset_px, moving):
    """The frames with a disc of the band's own colour (a green mug) offset_px from the band's
    first position, still or circling it at that distance once every 4 s."""
    frames = []
    for k, frame in enumerate(sim.frames):
        angle = 2 * np.pi * sim.cam_t[k] / 4.0 if moving else 0.0
        c = sim.wrist_pixel[0] + offset_px * np.array([np.cos(angle), np.sin(angle)])
        frame = frame.copy()
        cv2.circle(frame, (int(c[0]), int(c[1])), 9, sim.config.band_bgr, -1, lineType=cv2.LINE_AA)
        frames.append(frame)
    return frames


def test_the_arms_reach_holds_the_band_and_excludes_what_is_far_from_it(hidden_band):
    sim, polygons = hidden_band
    inside = np.array(
        [
            cv2.pointPolygonTest(p.reshape(-1, 1, 2), tuple(map(float, w)), True)
            for p, w in zip(polygons, sim.wrist_pixel, strict=True)
        ]
    )
    assert (inside > 5.0).all()  # the true band, with room to spare (measured: 21 px at least)
    far = np.array(
        [
            cv2.pointPolygonTest(p.reshape(-1, 1, 2), tuple(map(float, w + [150.0, 0.0])), True)
            for p, w in zip(polygons, sim.wrist_pixel, strict=True)
        ]
    )
    assert (far < 0).all()  # 150 px from the band: out of the arm's reach (forearm 27 cm at ~2 m)
    from estimator.fusion.reach import ArmReach

    with pytest.raises(ValueError, match="reach margin"):
        ArmReach(sim.session, margin_m=-0.01)
    assert ArmReach(sim.session)(sim.imu_t[-1] + 1.0) is None  # no IMU there: no bound


@pytest.mark.parametrize("offset_px, moving", [(150, False), (250, False), (200, True)])
def test_a_lookalike_out_of_the_arms_reach_is_never_taken_for_the_band(hidden_band, offset_px, moving):
    """The issue's case: the band hidden, an object of its colour elsewhere in the room. Over the
    whole frame, without the look-alike memory nor a band held back, the re-acquisition takes the
    object (measured: 25 of the 26 hidden frames reported, and followed after the band is back);
    the memory of the object seen before the band was hidden refuses it even over the whole frame,
    and within the arm's reach it is never taken."""
    from sensors.camshift import track_targets

    sim, polygons = hidden_band
    frames = _with_lookalike(sim, offset_px, moving)
    roi = sim.session.meta["simulation"]["band_roi"]
    hidden, visible = sim.band_fraction < 0.05, sim.band_fraction >= 0.5
    assert hidden.sum() >= 20
    ((free, _),) = track_targets(frames, [roi], _FORGETFUL)
    assert (~np.isnan(free[hidden, 0])).sum() > 10  # the failure the arm's reach removes
    ((remembered, _),) = track_targets(frames, [roi])
    assert (~np.isnan(remembered[hidden, 0])).sum() <= 2  # the memory alone removes it as well
    reasons: list[str] = []
    ((uv, _),) = track_targets(frames, [roi], None, lambda k: polygons[k], reasons)
    tracked = ~np.isnan(uv[:, 0])
    err = np.linalg.norm(uv - sim.wrist_pixel, axis=1)
    (a, b), *_ = _runs(hidden)
    assert tracked[a:b].sum() <= 2  # at most 2 frames reported while hidden
    back = b + np.flatnonzero(visible[b:])[0]
    assert tracked[back] and err[back] < 5.0  # re-acquired on the first frame the band is back
    assert (tracked & (err < 5.0))[visible].mean() >= 0.95
    assert all(reasons[k] in ("hidden", "outside_reach") for k in range(a, b) if not tracked[k])
    assert "outside_reach" in reasons[a:b]  # the object was there, out of reach
    assert all(r == "" for r, t in zip(reasons, tracked, strict=True) if t)


def test_track_bounds_the_band_by_the_imu_and_says_why_frames_are_lost(tmp_path, hidden_band, capsys):
    import json

    from estimator.app.cli import main

    sim, _ = hidden_band
    folder = write_simulation(sim, tmp_path / "s")
    assert main(["track", str(folder)]) == 0
    out = capsys.readouterr().out
    assert "within the arm's reach (+8 cm)" in out and " hidden" in out, out
    table = read_session(folder).camera
    reasons = table.extra["lost_reason"]
    lost = np.isnan(table["u"])
    assert lost.sum() >= 20 and all(bool(r) == bool(x) for r, x in zip(reasons, lost, strict=True))
    assert set(reasons) <= {"", "hidden", "outside_reach", "refused", "repeated_frame"}
    assert main(["track", str(folder), "--reach-margin", "-1"]) == 2
    assert "--reach-margin: expected 0-100 cm" in capsys.readouterr().err
    # a camera pose that puts the arm elsewhere: the bound is not used, with a warning
    meta = json.loads((folder / "session.json").read_text())
    meta["camera"]["t"] = [meta["camera"]["t"][0] + 1.0, *meta["camera"]["t"][1:]]
    (folder / "session.json").write_text(json.dumps(meta))
    with pytest.warns(UserWarning, match="lies outside where the arm can put it"):
        assert main(["track", str(folder)]) == 0
    assert np.isnan(read_session(folder).camera["u"]).sum() == lost.sum()  # as over the whole frame


def _check_occlusion(sim, uv):
    """The issue's targets on one clip: at most 2 frames reported while the band is hidden,
    re-acquired on the first frame it is back, 95 % of the visible frames within 5 px."""
    hidden, visible = sim.band_fraction < 0.05, sim.band_fraction >= 0.5
    tracked = ~np.isnan(uv[:, 0])
    err = np.linalg.norm(uv - sim.wrist_pixel, axis=1)
    (a, b), *_ = _runs(hidden)
    back = b + np.flatnonzero(visible[b:])[0]
    return (
        int(tracked[a:b].sum()),
        bool(tracked[back] and err[back] < 5.0),
        float((tracked & (err < 5.0))[visible].mean()),
    )


@pytest.mark.parametrize("sideways", [False, True], ids=["towards the elbow", "across"])
def test_an_object_at_rest_uncovered_while_the_band_is_hidden_gives_way_to_the_band(hidden_band, sideways):
    """A still disc of the band's colour that appears a third of a second into the hiding, 30 px
    from where the band went: where a wrist at 2.5 band sizes a second could be, so it is taken and
    reported (16 of the 26 hidden frames: what neither the picture nor the arm's reach can tell).
    The band comes back 40 px from where it went, at 1.7 band sizes a second, two thirds of the
    disc's (measured), so the half-speed rule alone (``still_frames=0``) keeps the disc for the rest
    of the clip (the band not found on its first frame back, 47 % of the visible frames within
    5 px). The disc has not moved since it was taken (``still_px``, ``still_frames``), so the band,
    needing the lower speed, takes its place on its first frame back: 100 %."""
    from sensors.camshift import TrackerConfig, track_targets

    sim, polygons = hidden_band
    frames = _appearing(sim, polygons, 30, 10, sideways)
    roi = sim.session.meta["simulation"]["band_roi"]
    ((uv, _),) = track_targets(frames, [roi], TrackerConfig(still_frames=0), lambda k: polygons[k])
    reported, back, near = _check_occlusion(sim, uv)
    assert reported > 10 and not back and near < 0.6, (reported, back, near)  # the disc kept
    ((uv, _),) = track_targets(frames, [roi], None, lambda k: polygons[k])
    reported, back, near = _check_occlusion(sim, uv)
    assert back and near >= 0.95, (reported, back, near)
    assert reported > 10  # the hidden frames' disc: still reported (tracker.md says why)


@pytest.mark.parametrize("offset_px, moving", [(40, False), (60, False), (60, True)])
def test_a_lookalike_within_the_arms_reach_is_remembered_and_never_taken(hidden_band, offset_px, moving):
    """An object of the band's own colour and size inside the arm's reach (40 or 60 px from the
    band at ~2 m, 15-22 cm), still or circling it: the reach cannot exclude it, but it was seen apart
    from the band before the band was hidden, so the tracker follows it as a look-alike (over the
    whole frame: the circling one leaves the reach and comes back) and cuts it from the band's
    search. Measured without the memory (lookalike_frames=0, and no band held back: confirm_frames=0,
    switch_frames=0): 25, 25 and 14 of the 26 hidden frames
    reported, the band not re-acquired, 46-47 % of the visible frames within 5 px; with it: 0,
    re-acquired, 100 %."""
    from sensors.camshift import track_targets

    sim, polygons = hidden_band
    frames = _with_lookalike(sim, offset_px, moving)
    roi = sim.session.meta["simulation"]["band_roi"]
    ((before, _),) = track_targets(frames, [roi], _FORGETFUL, lambda k: polygons[k])
    reported, back, near = _check_occlusion(sim, before)
    assert reported > 10 and not back  # the failure the memory removes
    ((uv, _),) = track_targets(frames, [roi], None, lambda k: polygons[k])
    reported, back, near = _check_occlusion(sim, uv)
    assert reported <= 2 and back and near >= 0.95, (reported, back, near)


def _appearing(sim, polygons, offset_px, after, sideways):
    """The frames with a still disc of the band's colour that appears ``after`` frames into the
    band's hiding, ``offset_px`` from where the band went: towards the middle of the arm's reach
    (the elbow's side, along the forearm's image) or across that line."""
    hidden = sim.band_fraction < 0.05
    (a, _), *_ = _runs(hidden)
    toward = polygons[a].reshape(-1, 2).mean(0) - sim.wrist_pixel[a]
    toward /= np.linalg.norm(toward)
    direction = np.array([-toward[1], toward[0]]) if sideways else toward
    c = sim.wrist_pixel[a] + offset_px * direction
    frames = []
    for k, frame in enumerate(sim.frames):
        if k >= a + after:
            frame = frame.copy()
            cv2.circle(frame, (int(c[0]), int(c[1])), 9, sim.config.band_bgr, -1, lineType=cv2.LINE_AA)
        frames.append(frame)
    return frames


@pytest.mark.parametrize("offset_px, after, sideways", [(45, 3, False), (60, 3, True), (90, 10, False)])
def test_a_lookalike_that_appears_while_the_band_is_hidden_is_held_back_and_given_up(
    hidden_band, offset_px, after, sideways
):
    """An object of the band's colour that first appears while the band is hidden, inside the arm's
    reach: never seen beside the band, so not a known look-alike. It lies where the band would
    have had to move at 0.35-1.2 band sizes a frame to get to (0.6-2 m/s at 2 m), so it is followed
    but not reported (``unconfirmed``), and the band, coming back from where it went, takes over on
    its first frame back; the object is then a look-alike. Measured without the hold
    (``_FORGETFUL``): 23 and 16 of the 26 hidden frames reported, the object followed for the rest
    of the clip; with it: none, the band on its first frame back, 100 % of the visible frames within
    5 px."""
    from sensors.camshift import track_targets

    sim, polygons = hidden_band
    frames = _appearing(sim, polygons, offset_px, after, sideways)
    roi = sim.session.meta["simulation"]["band_roi"]
    ((before, _),) = track_targets(frames, [roi], _FORGETFUL, lambda k: polygons[k])
    reported, back, near = _check_occlusion(sim, before)
    assert reported > 10 and not back and near < 0.6  # the failure
    reasons: list[str] = []
    ((uv, _),) = track_targets(frames, [roi], None, lambda k: polygons[k], reasons)
    reported, back, near = _check_occlusion(sim, uv)
    assert reported <= 2 and back and near >= 0.95, (reported, back, near)
    assert reasons.count("unconfirmed") >= 10  # held back, and said so
