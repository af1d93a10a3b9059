"""Camera pose self-calibration from a calibration motion (optimistix Levenberg-Marquardt)."""

import json

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from estimator.app.cli import main
from estimator.calibrate.selfcal import self_calibrate
from estimator.fusion.inputs import prepare
from models import so3
from models.robust import robust_sqrt
from sensors.simulate import simulate, write_simulation


def _angle_deg(A, B):
    return float(np.degrees(so3.rotation_angle(np.asarray(A).T @ np.asarray(B))))


def _perturbed(inputs, angle_deg, offset_m, seed=0):
    rng = np.random.default_rng(seed)
    axis, d = rng.normal(size=3), rng.normal(size=3)
    R = np.asarray(inputs.camera.R) @ np.asarray(so3.exp(np.radians(angle_deg) * axis / np.linalg.norm(axis)))
    t = np.asarray(inputs.camera.t) + offset_m * d / np.linalg.norm(d)
    return eqx.tree_at(lambda i: (i.camera.R, i.camera.t), inputs, (jnp.asarray(R), jnp.asarray(t)))


@pytest.fixture(scope="module")
def calibration_sim():
    # 20 s of the README's calibration motion at the simulator's default noise (1 deg IMU noise,
    # heading drift and random walk, soft tissue, 1.5 px), 3 % outlier pixels of 20-60 px.
    return simulate(seconds=20.0, seed=0, exercise="calibration", video=False, outlier_fraction=0.03)


def test_elementwise_robust_residual_is_the_cauchy_cost():
    r = jnp.linspace(-20.0, 20.0, 81)
    c = 2.0
    cost = c**2 * jnp.log1p((r / c) ** 2)
    np.testing.assert_allclose(robust_sqrt(r[:, None], c)[:, 0] ** 2, cost, rtol=1e-12)
    np.testing.assert_allclose(robust_sqrt(jnp.array([[1e-6]]), c)[:, 0], [1e-6], rtol=1e-9)


def test_pose_recovered_from_a_poor_initial_guess(calibration_sim):
    sim = calibration_sim
    assert len(sim.session.meta["simulation"]["outlier_frames"]) > 10
    start = _perturbed(prepare(sim.session), 8.0, 0.15)
    assert _angle_deg(start.camera.R, sim.camera_true.R) > 7.0
    res = self_calibrate(start)
    assert res.converged, res.result
    # Translation: a few mm. Rotation: compared in the IMU's reference frame, i.e. with the IMU's
    # mean heading error over the window (a constant heading offset and a camera yaw are the same).
    assert np.linalg.norm(res.t - np.asarray(sim.camera_true.t)) < 5e-3
    h = float(np.mean(sim.heading_true))
    R_imu_frame = np.asarray(sim.camera_true.R) @ np.asarray(so3.exp(np.array([0.0, 0.0, -h])))
    assert _angle_deg(res.R, R_imu_frame) < 1.0
    # The reported 1-sigma covers the errors that are left: each axis of the camera centre and of
    # the rotation within 3 sigma, and the sigma itself sizeable (the centre moves with the
    # rotation: 0.4 deg at 2 m is 1.4 cm), not a token value.
    centre_err = res.centre - (-R_imu_frame.T @ np.asarray(sim.camera_true.t))
    rotation_err = np.degrees(np.asarray(so3.log(R_imu_frame.T @ res.R)))
    assert np.all(np.abs(centre_err) < 3 * res.centre_std_m), (centre_err, res.centre_std_m)
    assert np.all(np.abs(rotation_err) < 3 * res.rotation_std_deg), (rotation_err, res.rotation_std_deg)
    assert 1e-3 < res.centre_std_m.max() < 0.03 and 0.1 < res.rotation_std_deg.max() < 1.0
    # The outliers are recognised as such; the inliers fit at the IMU + pixel noise level.
    outliers = set(sim.session.meta["simulation"]["outlier_frames"])
    frame_index = np.searchsorted(sim.cam_t, res.frame_t - 1e-9)
    big = {int(k) for k, e in zip(frame_index, res.residual_px, strict=True) if e > 12.0}
    assert len(big & outliers) >= 0.8 * len(outliers) and len(big - outliers) <= 3
    assert res.rms_px < 4.5


def test_too_few_frames_is_a_clear_error(calibration_sim):
    with pytest.raises(ValueError, match="need at least 20"):
        self_calibrate(prepare(calibration_sim.session), window=(0.0, 0.3))


def test_cli_calibrate_pose_writes_session_with_backup(tmp_path, capsys):
    sim = simulate(seconds=20.0, seed=1, exercise="calibration", video=False)
    folder = write_simulation(sim, tmp_path / "s")
    before = (folder / "session.json").read_text()
    args = ["calibrate-pose", str(folder), "--initial-position=1.7,-0.4,0.2"]
    assert main(args) == 0
    assert (folder / "session.json.bak").read_text() == before
    meta = json.loads((folder / "session.json").read_text())
    assert meta["camera"]["calibration"]["method"] == "self-calibration"
    assert np.linalg.norm(np.asarray(meta["camera"]["t"]) - np.asarray(sim.camera_true.t)) < 0.01
    assert meta["imu"] == json.loads(before)["imu"]  # the rest of the file is kept
    # A second run keeps the first backup and adds another.
    assert main(args + ["--window=0,15"]) == 0
    assert (folder / "session.json.bak.1").exists() and (folder / "session.json.bak").read_text() == before
    out = capsys.readouterr().out
    assert "self-calibration over" in out and " mm; rotation ± [" in out
    assert len(meta["camera"]["calibration"]["centre_std_m"]) == 3


def test_cli_calibrate_pose_bad_window_is_status_2(tmp_path, capsys):
    sim = simulate(seconds=2.0, seed=1, exercise="calibration", video=False)
    folder = write_simulation(sim, tmp_path / "s")
    assert main(["calibrate-pose", str(folder), "--window=5,1"]) == 2
    assert "--window" in capsys.readouterr().err
