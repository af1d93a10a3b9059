"""Video input: timestamps, dropped-frame detection, bad files."""

import cv2
import numpy as np
import pytest

from sensors.video import VideoError, VideoSource


class FakeCapture:
    """A cv2.VideoCapture stand-in: frames at given container times (ms), or a live clock."""

    def __init__(self, times_ms, fps=30.0):
        self.times_ms, self.fps, self.k, self.released = list(times_ms), fps, 0, False

    def read(self):
        if self.k >= len(self.times_ms):
            return False, None
        self.k += 1
        return True, np.zeros((4, 4, 3), np.uint8)

    def get(self, prop):
        if prop == cv2.CAP_PROP_POS_MSEC:
            return self.times_ms[self.k - 1]
        if prop == cv2.CAP_PROP_FPS:
            return self.fps
        return 0.0

    def release(self):
        self.released = True


def test_dropped_frames_are_counted_and_time_is_not_shifted():
    times = [k * 1000 / 30 for k in range(40) if k not in (10, 11, 25)]
    with VideoSource(FakeCapture(times), "fake", fps=30.0) as src:
        frames = list(src)
    np.testing.assert_allclose([f.t for f in frames], np.array(times) / 1000)
    assert src.dropped == 3 and [(g.index, g.missing) for g in src.gaps] == [(10, 2), (23, 1)]
    assert frames[10].dropped_before == 2 and frames[9].dropped_before == 0
    assert src.capture.released


def test_live_clock_stamps_and_period_from_first_intervals():
    ticks = iter([100.0 + k / 25 for k in range(20) if k != 12])
    src = VideoSource(
        FakeCapture([0.0] * 19, fps=0.0), "camera 0", live=True, fps=None, clock=lambda: next(ticks) - 100.0
    )
    frames = list(src)
    assert frames[0].t == pytest.approx(0.0) and frames[-1].t == pytest.approx(19 / 25)
    assert src.dropped == 1


def test_container_without_times_falls_back_to_index_over_fps():
    frames = list(VideoSource(FakeCapture([0.0] * 5), "f", fps=20.0))
    np.testing.assert_allclose([f.t for f in frames], np.arange(5) / 20)


def test_written_video_round_trips_with_container_times(tmp_path):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (64, 48))
    for k in range(12):
        w.write(np.full((48, 64, 3), k * 10, np.uint8))
    w.release()
    with VideoSource.open(path) as src:
        t = [f.t for f in src]
    np.testing.assert_allclose(t, np.arange(12) / 30, atol=1e-6)
    assert src.dropped == 0


def test_bad_videos_are_one_line_errors(tmp_path):
    with pytest.raises(VideoError, match="not found"):
        VideoSource.open(tmp_path / "missing.avi")
    (tmp_path / "junk.avi").write_bytes(b"\x00" * 100)
    with pytest.raises(VideoError, match="cannot open video|no frames"):
        with VideoSource.open(tmp_path / "junk.avi") as src:
            list(src)
