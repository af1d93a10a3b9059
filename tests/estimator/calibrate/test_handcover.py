"""The hand's cover of the band (issue 35): the tracker's pixel is the centroid of what it sees of
the band, towards the elbow where the hand covers the band's distal side; the pixel model, the
pixels' source, the fit and the library's values."""

from __future__ import annotations

import json

import numpy as np
import pytest

from estimator.calibrate.handcover import fit_hand_cover, hand_cover_samples
from estimator.fusion.inputs import hand_cover_of, prepare, tracked_pixels
from estimator.fusion.reach import ArmReach
from estimator.replay import replay
from models.arm import HAND_COVER_SHAPE, TRACKED_HAND_COVER_M, hand_cover_shift
from sensors.camshift import track_session
from sensors.session import CAMERA_SCHEMA, SessionError, read_session, read_table, write_table
from sensors.simulate import simulate, write_simulation
from tests.paths import ROOT


def _interior_shift(samples, cover, shape=HAND_COVER_SHAPE):
    """The model's pixel shift per frame (px) from the samples' per-node basis."""
    values = cover * np.asarray(shape[1][1:-1])
    return samples.basis @ values


def _copy(folder, to):
    """The session's files but its video (the modes read none of it)."""
    to.mkdir()
    for name in ("session.json", "imu.csv", "camera.csv", "truth.csv"):
        (to / name).write_bytes((folder / name).read_bytes())
    return to


@pytest.fixture(scope="module")
def tracked_reach(tmp_path_factory):
    """4 s of the simulator's reaching rendered and tracked within the arm's reach (its forearm
    points at the camera, 0.4-0.8 of the way from end-on to side-on)."""
    folder = write_simulation(
        simulate(seconds=4.0, seed=3, exercise="reach"), tmp_path_factory.mktemp("r") / "s"
    )
    session = read_session(folder)
    write_table(folder / "camera.csv", track_session(session, reach=ArmReach(session)))
    return folder


def test_the_library_holds_the_fitted_cover_and_shape():
    chosen = json.loads((ROOT / "examples" / "params" / "hand_cover.json").read_text())
    assert TRACKED_HAND_COVER_M == pytest.approx(chosen["hand_cover_m"], abs=1e-6)
    np.testing.assert_allclose(HAND_COVER_SHAPE, chosen["shape"], atol=1e-6)
    assert max(HAND_COVER_SHAPE[1]) == 1.0 and HAND_COVER_SHAPE[1][0] == HAND_COVER_SHAPE[1][-1] == 0.0


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_the_shift_is_towards_the_elbow_across_the_line_of_sight_and_gone_side_on_or_facing_away(dtype):
    elbow, camera = np.zeros(3, dtype), np.array([2.0, 0.0, 0.0], dtype)
    cover = 0.012
    for deg in (2.0, 6.0, 10.0, 20.0, 35.0, 50.0):
        a = np.radians(deg)
        wrist = (0.25 * np.array([np.cos(a), 0.0, np.sin(a)])).astype(dtype)
        shift = np.asarray(hand_cover_shift(elbow, wrist, camera, cover))
        assert shift.dtype == dtype
        sight = (camera - wrist) / np.linalg.norm(camera - wrist)
        assert abs(shift @ sight) < 1e-6  # in the image plane at the band
        assert shift @ (wrist - elbow) < 0  # towards the elbow
        # its size is the shape's share at sin a: the angle from the line to the camera
        sin_a = np.linalg.norm(np.cross((wrist - elbow) / np.linalg.norm(wrist - elbow), sight))
        expected = cover * np.interp(sin_a, *HAND_COVER_SHAPE)
        assert np.linalg.norm(shift) == pytest.approx(expected, rel=1e-3, abs=1e-7)
    side_on = np.array([0.0, 0.0, 0.25], dtype)  # the forearm across the line of sight
    away = np.array([-0.2, 0.0, 0.15], dtype)  # the hand behind the band
    end_on = np.array([0.25, 0.0, 0.0], dtype)
    for wrist in (side_on, away, end_on):
        np.testing.assert_allclose(hand_cover_shift(elbow, wrist, camera, cover), 0.0, atol=1e-7)
    # continuous from end-on: 0.6 deg from the line of sight, 3 % of the largest shift
    a = np.radians(0.5)
    near = (0.25 * np.array([np.cos(a), 0.0, np.sin(a)])).astype(dtype)
    assert np.linalg.norm(hand_cover_shift(elbow, near, camera, cover)) < 0.04 * cover


def test_a_trackers_pixels_have_the_cover_and_projected_points_none(tmp_path, tracked_reach):
    tracked = read_session(tracked_reach)
    assert tracked_pixels(tracked) and hand_cover_of(tracked) == TRACKED_HAND_COVER_M
    assert float(prepare(tracked).hand_cover) == pytest.approx(TRACKED_HAND_COVER_M)
    projected = simulate(seconds=2.0, seed=0, video=False).session
    assert not tracked_pixels(projected) and hand_cover_of(projected) == 0.0
    # the set-up's value wins (a hand of another size, or 0 to leave the centroid as it is)
    folder = _copy(tracked_reach, tmp_path / "s")
    meta = json.loads((folder / "session.json").read_text())
    meta["setup"] = {"hand_cover_m": 0.02}
    (folder / "session.json").write_text(json.dumps(meta))
    session = read_session(folder)
    assert hand_cover_of(session) == 0.02 and hand_cover_of(session, setup=False) == TRACKED_HAND_COVER_M
    meta["setup"] = {"hand_cover_m": -0.01}
    (folder / "session.json").write_text(json.dumps(meta))
    with pytest.raises(SessionError, match=r"session.json: field 'setup.hand_cover_m': expected 0 to 0.05 m"):
        read_session(folder)


def test_the_model_puts_the_tracked_centroid_where_camshift_reports_it(tracked_reach):
    # Measured (seed 3): the tracked pixels 2.4 px from the band's centre, 0.4 px from the model's
    # point with the library's cover; the fit on this clip alone: 0.94 cm (the library's 1.16, from
    # the tuning subjects' rendered trials)
    session = read_session(tracked_reach)
    truth = read_table(tracked_reach / "truth_camera.csv", CAMERA_SCHEMA)
    samples = hand_cover_samples(session, session.camera, truth)
    assert len(samples.residual) >= 100 and samples.toward.mean() > 0.9
    before = np.linalg.norm(samples.residual, axis=1).mean()
    after = np.linalg.norm(samples.residual - _interior_shift(samples, TRACKED_HAND_COVER_M), axis=1).mean()
    assert before > 1.8 and after < 0.6
    fit = fit_hand_cover([samples])
    assert 0.6 * TRACKED_HAND_COVER_M < fit.cover_m < 1.2 * TRACKED_HAND_COVER_M
    assert fit.bias_after_px < 0.25 * fit.bias_before_px


def test_the_fit_recovers_a_known_cover_from_pixels_it_shifted(tracked_reach):
    session = read_session(tracked_reach)
    truth = read_table(tracked_reach / "truth_camera.csv", CAMERA_SCHEMA)
    shape = ((0.0, 0.3, 0.6, 1.0), (0.0, 1.0, 0.5, 0.0))
    exact = hand_cover_samples(session, truth, truth, shape)  # the true pixels: no residual
    rng = np.random.default_rng(0)
    shifted = (
        exact.residual + _interior_shift(exact, 0.015, shape) + 0.3 * rng.normal(size=exact.residual.shape)
    )
    fit = fit_hand_cover([type(exact)(shifted, exact.basis, exact.sin_a, exact.toward)], shape)
    assert fit.cover_m == pytest.approx(0.015, rel=0.05)
    assert fit.shape[1][2] == pytest.approx(0.5, abs=0.1)
    with pytest.raises(ValueError, match="no sessions"):
        fit_hand_cover([])
    away = exact.residual - _interior_shift(exact, 0.01, shape)  # the pixels moved the other way
    with pytest.raises(ValueError, match="no shift towards the elbow"):
        fit_hand_cover([type(exact)(away, exact.basis, exact.sin_a, exact.toward)], shape)


def test_the_cover_makes_the_filters_better_on_tracked_reaching(tmp_path, tracked_reach):
    # Measured (seed 3): wrist mean ekf 1.22 against 1.31 cm with the centroid taken for the band's
    # centre, rts 1.17 against 1.23; geometric (the paper's rule) the same 1.69
    folder = _copy(tracked_reach, tmp_path / "s")
    metrics = replay(read_session(folder), "ekf").metrics
    assert metrics["hand_cover_m"] == pytest.approx(TRACKED_HAND_COVER_M)  # said in M.json
    with_cover = metrics["wrist"]["mean_cm"]
    meta = json.loads((folder / "session.json").read_text())
    meta["setup"] = {"hand_cover_m": 0.0}
    (folder / "session.json").write_text(json.dumps(meta))
    metrics = replay(read_session(folder), "ekf").metrics
    assert "hand_cover_m" not in metrics
    assert with_cover < 0.96 * metrics["wrist"]["mean_cm"]
