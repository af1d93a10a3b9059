import cv2
import numpy as np
import pytest

from sensors.camshift import CamShiftTracker, track_frames, track_session
from sensors.session import SessionError, read_session
from sensors.simulate import write_simulation


def test_tracks_the_rendered_band(short_video_sim):
    sim = short_video_sim
    uv, conf = track_frames(sim.frames, sim.session.meta["simulation"]["band_roi"])
    err = np.linalg.norm(uv - sim.wrist_pixel, axis=1)
    assert not np.isnan(err).any()
    assert np.median(err) < 2.0
    assert np.percentile(err, 95) < 5.0
    assert conf.min() > 0.3


def _disc_frames(n=40, hidden=range(15, 25)):
    rng = np.random.default_rng(0)
    background = rng.integers(0, 255, size=(240, 320, 3), dtype=np.uint8)
    background = cv2.cvtColor(cv2.cvtColor(background, cv2.COLOR_BGR2GRAY), cv2.COLOR_GRAY2BGR)  # no colour
    frames, centres = [], []
    for k in range(n):
        f = background.copy()
        c = (60 + 4 * k, 120 + int(20 * np.sin(k / 5)))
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
