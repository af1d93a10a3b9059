"""Camera pose self-calibration from a calibration motion (optimistix Levenberg-Marquardt)."""

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimator.app.cli import main
from estimator.calibrate.problem import (
    PixelFit,
    covariance,
    fit,
    knot_basis,
    knot_logits,
    pixel_errors,
    result_text,
)
from estimator.calibrate.selfcal import self_calibrate
from estimator.fusion.inputs import prepare
from models import so3
from models.arm import ArmGeometry
from models.camera import PinholeCamera, look_at
from models.measurements import WristPixel
from models.noise import Cauchy, Isotropic, Robust
from models.robust import robust_sqrt
from sensors.simulate import write_simulation
from tests.ideal import simulate  # the camera's pose alone, on the model's arm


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
    # 20 s of the user guide's calibration motion at the simulator's default noise (1 deg IMU noise,
    # heading drift and random walk, soft tissue, 1.5 px), 3 % outlier pixels of 20-60 px.
    return simulate(seconds=20.0, seed=0, exercise="calibration", video=False, outlier_fraction=0.03)


def test_elementwise_robust_residual_is_the_cauchy_cost():
    r = jnp.linspace(-20.0, 20.0, 81)
    c = 2.0
    cost = c**2 * jnp.log1p((r / c) ** 2)
    np.testing.assert_allclose(robust_sqrt(r[:, None], c)[:, 0] ** 2, cost, rtol=1e-12)
    np.testing.assert_allclose(robust_sqrt(jnp.array([[1e-6]]), c)[:, 0], [1e-6], rtol=1e-9)


@pytest.mark.slow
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


@pytest.mark.slow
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


class _TranslationFit(PixelFit):
    """A toy calibration on the shared problem: the camera's translation unknown, the arm's
    orientation known at every frame."""

    R_arm: jax.Array
    R_cam: jax.Array

    def states(self, y, flexion=None):
        return {"orientation": self.R_arm, "flexion": self.frame_flexion(y) if flexion is None else flexion}

    def model(self, y):
        K = jnp.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
        return WristPixel(
            camera=PinholeCamera(K, jnp.zeros(5), self.R_cam, y["t"]),
            geometry=self.geometry,
            noise=self.noise,
        )


@pytest.mark.slow
def test_the_shared_problem_recovers_its_unknowns_and_scales_the_spread_by_the_data():
    rng = np.random.default_rng(3)
    m = 60
    ft = np.linspace(0.0, 3.0, m)
    W = knot_basis(ft, 0.25)
    R_arm = so3.exp(jnp.asarray(np.stack([0.6 * np.sin(ft), 0.4 * np.cos(2 * ft), 0.3 * ft], -1)))
    R_cam, t_cam = look_at([0.3, -2.0, 0.0], [0.0, 0.0, -0.3])
    geometry = ArmGeometry(0.3, 0.25, 0.0, np.radians(150.0))
    noise = Robust(Cauchy(jnp.asarray(1e6)), Isotropic(jnp.asarray(1.0)))
    problem = _TranslationFit(
        jnp.zeros((m, 2)), jnp.asarray(W), jnp.asarray(0.25), geometry, noise, jnp.asarray(10.0), R_arm, R_cam
    )
    s_true = jnp.asarray(knot_logits(W, 1.0 + 0.5 * np.sin(2 * ft), 0.0, np.radians(150.0)))
    y_true = {"t": t_cam, "s": s_true}
    clean = eqx.tree_at(lambda p: p.uv, problem, problem.pixels(y_true))
    start = {"t": t_cam + jnp.array([0.05, -0.03, 0.1]), "s": jnp.zeros_like(s_true)}
    solved, y, steps, result = fit(clean, start, (1e3, 5.0), 1e-9, 200)
    assert result_text(result) == "successful" and steps > 0
    np.testing.assert_allclose(np.asarray(y["t"]), np.asarray(t_cam), atol=1e-4)  # 0.1 mm
    _, _, rms = pixel_errors(solved, y, 3.0)
    assert rms < 0.05  # px; the flexion smoothness prior pulls a little
    # the spread: the assumed noise's where the data fits better than it (the floor), scaled by
    # the pixels' mean square per degree of freedom where they are worse (the smoothness prior,
    # not data, is not scaled: hence 1 %, not exact)
    quantities = lambda v: v["t"]  # noqa: E731
    nominal = np.asarray(covariance(clean, y_true, quantities))
    noisy_uv = clean.uv + 10.0 * rng.normal(size=(m, 2))
    noisy = eqx.tree_at(lambda p: p.uv, clean, noisy_uv)
    flat_size = 3 + s_true.size
    s2 = float(np.sum((noisy_uv - clean.uv) ** 2) / (2 * m - flat_size))
    assert s2 > 50.0
    np.testing.assert_allclose(np.asarray(covariance(noisy, y_true, quantities)), s2 * nominal, rtol=1e-2)
    assert np.all(np.sqrt(np.diag(nominal)) > 1e-4)
