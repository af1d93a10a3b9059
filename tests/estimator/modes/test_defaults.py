"""The real-arm defaults: where they come from, what they do to an update, and how they hold on a
real trial (a UE_ADL excerpt with virtual sensors) and on a long simulated drift."""

from __future__ import annotations

import json

import jax.numpy as jnp
import numpy as np
import pytest

import estimator
from estimator.core.kalman import EKF, UKF
from estimator.fusion.inputs import prepare
from estimator.modes import RECOMMENDED_MODE, ModeParameterError, mode_from_params
from estimator.modes.filters import IDEAL_ARM, REAL_ARM, arm_system, initial_state, session_events
from estimator.replay import replay
from sensors.mocap import VirtualSensors, import_to_session
from sensors.session import read_session
from sensors.simulate import IDEAL_ARM as IDEAL_ARM_TRAITS
from sensors.simulate import simulate
from tests.paths import DATA, ROOT

EXCERPTS = DATA / "ue-adl"


def test_the_defaults_are_the_real_arm_file_that_the_tuning_script_writes():
    """examples/params/real_arms.json is what examples/tune_real_arms.py chose; the library's
    defaults are its values, in every filter mode; IDEAL_ARM gives the 4-DOF model back."""
    chosen = json.loads((ROOT / "examples" / "params" / "real_arms.json").read_text())
    assert chosen == REAL_ARM
    for name in ("ekf", "ukf", "rts", "batch"):
        values = estimator.get_mode(name).parameter_values()
        assert {k: values[k] for k in REAL_ARM} == pytest.approx(REAL_ARM)
        ideal = estimator.get_mode(name, **IDEAL_ARM)
        assert ideal.camera.gain_fractions == () and not ideal.camera.adaptation.enabled
        assert not ideal.forearm_deviation and ideal.model_error_cm == 0.0
    assert RECOMMENDED_MODE == "rts"


def test_one_parameter_file_drives_every_mode():
    """geometric takes none of the filters' settings but the shoulder's rhythm (which moves its
    elbow too): they are listed, not refused; a name that no mode has is still an error."""
    mode, skipped = mode_from_params("geometric", REAL_ARM)
    assert mode.name == "geometric" and skipped == sorted(set(REAL_ARM) - {"shoulder_rhythm"})
    assert mode.shoulder_rhythm is True
    mode, skipped = mode_from_params("ekf", {**REAL_ARM, "q_flexion": 1.0})
    assert skipped == [] and mode.process.q_flexion == 1.0
    with pytest.raises(ModeParameterError, match="no mode has a parameter 'q_flexon'"):
        mode_from_params("rts", {"q_flexon": 1.0})


@pytest.fixture(scope="module")
def short_sim():
    return simulate(seconds=3.0, seed=2, exercise="mixed", video=False).session


@pytest.mark.parametrize("filt", [EKF(), UKF()], ids=["ekf", "ukf"])
def test_a_camera_update_moves_the_upper_arm_by_its_gain_fractions(short_sim, filt):
    """With upper_arm_from_imu the camera's gain on the orientation and its rate is zero (a
    Schmidt update: the covariance still takes their uncertainty, by the Joseph form); the heading
    bias moves by camera_heading_gain of its full gain, and the flexion by all of it."""
    inputs = prepare(short_sim)
    events, cam = session_events(inputs)
    k = int(cam[5])
    moves = {}
    held_params = {"upper_arm_from_imu": True, "camera_heading_gain": 0.25}
    for label, params in (("full", {}), ("held", held_params)):
        mode = estimator.get_mode("ekf", **{**IDEAL_ARM, **params})
        system = arm_system(inputs, mode)
        start = initial_state(inputs, system, mode)
        x, P = start.mean, start.covariance
        model = system.measurements[system.kind("wrist")]
        z = events[k].z[system.kind("wrist")]
        # put the state off, so that the update has something to correct
        x = system.space.boxplus(x, jnp.zeros(system.space.dim).at[system.space.index("flexion")].set(0.1))
        up = filt.update(system, model, x, P, z)
        d = np.asarray(system.space.boxminus(up.mean, x))
        names = ("orientation", "angular_velocity", "heading_bias", "flexion")
        moves[label] = {n: d[system.space.index(n)] for n in names}
        Pn = np.asarray(up.covariance)
        assert np.allclose(Pn, Pn.T) and np.linalg.eigvalsh(Pn).min() > 0
        if label == "held":
            i = system.space.index("orientation")
            # the held blocks' own covariance is unchanged by the update
            np.testing.assert_allclose(Pn[i, i], np.asarray(P)[i, i], rtol=1e-9, atol=1e-15)
    full, held = moves["full"], moves["held"]
    assert np.abs(full["orientation"]).max() > 1e-4 and np.abs(full["flexion"]).max() > 1e-3
    np.testing.assert_allclose(held["orientation"], 0.0, atol=1e-12)
    np.testing.assert_allclose(held["angular_velocity"], 0.0, atol=1e-12)
    np.testing.assert_allclose(held["heading_bias"], 0.25 * full["heading_bias"], rtol=1e-6)
    np.testing.assert_allclose(held["flexion"], full["flexion"], rtol=1e-6)


@pytest.fixture(scope="module")
def real_trials(tmp_path_factory):
    """Two real trials (combing, drinking: the excerpts under tests/data/ue-adl) with the virtual
    sensors of import-mocap --virtual-sensors."""
    out = {}
    for name in ("ADL001CR1", "ADL001DR1"):
        folder = tmp_path_factory.mktemp(name)
        import_to_session(
            EXCERPTS / f"{name}_excerpt.csv",
            EXCERPTS / "ADL001_static.csv",
            "R",
            folder,
            virtual=VirtualSensors(seed=0),
            overwrite=True,
        )
        out[name] = read_session(folder)
    return out


def _wrist_nees(rep, truth) -> float:
    r = rep.result
    t, w, C = np.asarray(r.t), np.asarray(r.wrist), np.asarray(r.wrist_cov)
    ok = ~np.isnan(w).any(1) & (t >= truth["t"][0]) & (t <= truth["t"][-1])
    e = w[ok] - np.stack([np.interp(t[ok], truth["t"], truth[f"wrist_{a}"]) for a in "xyz"], -1)
    return float(np.mean(np.einsum("ni,nij,nj->n", e, np.linalg.inv(C[ok]), e)) / 3.0)


@pytest.mark.slow
def test_on_a_real_arm_the_defaults_keep_the_imu_elbow_and_state_their_uncertainty(real_trials):
    """The defaults on real motion: the elbow no worse than the IMU alone gives it (geometric's,
    the joint fixed, and with the shoulder's rhythm), ekf's wrist no more than 10 % worse than the
    paper's rule, the wrist's NEES per degree of freedom near 1; the ideal arm's settings (the
    defaults before) turn the upper arm and are overconfident. Measured (float64, elbow / wrist
    cm): combing geometric 3.15 / 8.57 (with the shoulder's rhythm 1.47 / 8.46), ekf 1.37 / 3.13
    (NEES 1.79), rts 1.33 / 2.93 (1.95), ideal ekf 6.25 / 9.36 (130); drinking geometric 1.42 /
    2.01 (rhythm 1.07 / 2.11), ekf 0.98 / 2.05 (1.45), rts 0.93 / 2.35 (1.16), ideal ekf 4.45 /
    6.29 (98). On drinking the rhythm moves the joint more
    than this subject's does (the smoother's wrist 1.17x the rule's on this 3 s excerpt, 0.85x over
    the whole trial); with the joint fixed, ekf was 3.05 / 5.59 and 1.31 / 2.06."""
    for name, session in real_trials.items():
        geo = replay(session, "geometric").metrics
        imu_alone = replay(session, estimator.get_mode("geometric", shoulder_rhythm=True)).metrics
        for mode in ("ekf", "rts"):
            rep = replay(session, mode)
            m = rep.metrics
            assert m["elbow"]["mean_cm"] <= geo["elbow"]["mean_cm"], (name, mode)
            assert m["elbow"]["mean_cm"] <= imu_alone["elbow"]["mean_cm"], (name, mode)  # with the rhythm
            worse = 1.1 if mode == "ekf" or name != "ADL001DR1" else 1.2
            assert m["wrist"]["mean_cm"] <= worse * geo["wrist"]["mean_cm"], (name, mode)
            assert 0.8 <= _wrist_nees(rep, session.truth) <= 2.5, (name, mode)
        ideal = replay(session, estimator.get_mode("ekf", **IDEAL_ARM))
        assert ideal.metrics["elbow"]["mean_cm"] > geo["elbow"]["mean_cm"] + 2.0, name
        assert _wrist_nees(ideal, session.truth) > 50.0, name
    combing = replay(real_trials["ADL001CR1"], "rts").metrics["wrist"]["mean_cm"]
    assert combing < 0.4 * replay(real_trials["ADL001CR1"], "geometric").metrics["wrist"]["mean_cm"]


@pytest.mark.slow
def test_a_long_sessions_heading_drift_is_followed_only_slowly_by_the_defaults():
    """A simulated 120 s session whose IMU heading drifts 0.1 deg/s (12 deg). The trade-off the
    real-arm defaults make: the camera's small share of the heading correction and the small
    starting heading uncertainty keep the forearm's errors out of the upper arm, and they follow
    this drift only a little (measured: on the real arm elbow 3.74 cm against geometric's 3.81; on
    the ideal arm 2.18 against 2.27); the ideal arm's settings follow it there (0.37 cm), and
    without the heading state the elbow keeps the drift."""
    drift = dict(seconds=120.0, seed=0, exercise="reach", video=False, heading_drift_deg_per_s=0.1)
    real = simulate(**drift).session
    real_geo = replay(real, "geometric").metrics["elbow"]["mean_cm"]
    assert replay(real, "ekf").metrics["elbow"]["mean_cm"] < real_geo
    ideal_arm = simulate(**drift, **IDEAL_ARM_TRAITS).session
    geo = replay(ideal_arm, "geometric").metrics["elbow"]["mean_cm"]
    ekf = replay(ideal_arm, "ekf").metrics["elbow"]["mean_cm"]
    ideal = replay(ideal_arm, estimator.get_mode("ekf", **IDEAL_ARM)).metrics["elbow"]["mean_cm"]
    assert ekf < geo and ideal < 0.3 * geo


# camera.csv without video as the ideal arm's camera makes it: 1.5 px of white noise, no tracker error
WHITE_PIXELS = {k: IDEAL_ARM_TRAITS[k] for k in ("pixel_noise_px", "tracker_offset_px", "tracker_drift_px")}

# docs/results/real-arms.md, the tuning subjects' 28 trials (exact set-up): mean elbow, wrist (cm)
REAL_ARMS_TUNING = {"geometric": (2.36, 3.25), "ekf": (1.41, 1.83), "rts": (1.36, 1.61)}


@pytest.mark.slow
def test_on_the_simulators_real_arm_the_defaults_err_as_on_real_arms():
    """The simulator's default arm (sensors.simulate.REAL_ARM, sized on the tuning subjects by
    examples/simulator_traits.py): each mode's mean elbow and wrist error within 1.5x of its error
    on the real tuning trials, the filters' elbow no worse than the IMU alone gives it (with the
    moving joint: geometric+rhythm), their wrist no worse than the paper's rule (measured, seed 0,
    20 s of each exercise, the simulated joint moving by the real arms' rhythm: geometric 2.19 /
    2.61, geometric+rhythm 1.70 / 2.23, ekf 1.66 / 2.20, rts 1.63 / 2.09 cm;
    the real tuning trials are 0.83-1.25x these); the ideal arm (its joint fixed, the filters' rhythm
    off) flatters the smoother 2.1x at the elbow and 3.3x at the wrist (0.66 / 0.48)."""
    sessions = [
        simulate(seconds=20.0, seed=0, exercise=ex, video=False).session
        for ex in ("reach", "elbow_flexion", "abduction", "mixed")
    ]
    errors = {}
    for name in REAL_ARMS_TUNING:
        metrics = [replay(s, name).metrics for s in sessions]
        errors[name] = np.array([(m["elbow"]["mean_cm"], m["wrist"]["mean_cm"]) for m in metrics])
        ratio = np.asarray(REAL_ARMS_TUNING[name]) / errors[name].mean(0)
        assert np.all((ratio > 1 / 1.5) & (ratio < 1.5)), (name, ratio)
    # the IMU alone with the moving joint (geometric+rhythm): ekf's elbow on the mixed session was
    # 1.689 against its 1.684 cm when a frame's upper arm was the last IMU sample's carried on, 1.660
    # now that it is the frame's posterior given the sample after it, as geometric interpolates
    imu_alone = [replay(s, estimator.get_mode("geometric", shoulder_rhythm=True)) for s in sessions]
    imu_elbow = np.array([r.metrics["elbow"]["mean_cm"] for r in imu_alone])
    for name in ("ekf", "rts"):
        assert np.all(errors[name][:, 0] <= imu_elbow), (name, errors[name][:, 0], imu_elbow)
    assert errors["ekf"][:, 1].mean() <= errors["geometric"][:, 1].mean()
    assert errors["rts"][:, 1].mean() <= 0.98 * errors["geometric"][:, 1].mean()
    ideal = simulate(seconds=20.0, seed=0, exercise="reach", video=False, **IDEAL_ARM_TRAITS).session
    flattered = replay(ideal, estimator.get_mode("rts", shoulder_rhythm=False)).metrics
    assert flattered["elbow"]["mean_cm"] < REAL_ARMS_TUNING["rts"][0] / 1.8
    assert flattered["wrist"]["mean_cm"] < REAL_ARMS_TUNING["rts"][1] / 2.8


@pytest.mark.slow
def test_fast_flexion_near_extension_keeps_the_forearm_deviation_within_a_real_arms():
    """Elbow flexion at up to 150 deg/s on the simulator's real arm (seed 2): leaving full extension,
    the camera's pixel is explained by the forearm turned 57-66 deg out of the plane with the elbow
    straight (a real forearm leaves it by 33 deg at most: models.state.DEVIATION_LIMIT), and the
    re-initialised flexion kept that deviation; held within the limit, ekf's wrist 5.60 -> 3.59 cm
    and rts's 5.36 -> 3.28 against geometric's 3.26 (p95 22.9 -> 7.7 and 19.8 -> 7.6 against 7.9).
    On the shared real trials the limit changes no estimate."""
    from estimator.fusion.inputs import prepare
    from estimator.modes.filters import filter_session
    from models.state import DEVIATION_LIMIT, FOREARM_DEVIATION

    # the figures above were measured with white pixels: the real arm, the ideal arm's camera
    session = simulate(seconds=20.0, seed=2, exercise="elbow_flexion", video=False, **WHITE_PIXELS).session
    geo = replay(session, "geometric").metrics["wrist"]
    ekf = replay(session, "ekf").metrics["wrist"]
    rts = replay(session, "rts").metrics["wrist"]
    assert ekf["mean_cm"] < 1.15 * geo["mean_cm"] and rts["mean_cm"] < 1.05 * geo["mean_cm"]
    assert ekf["p95_cm"] < geo["p95_cm"] and rts["p95_cm"] < geo["p95_cm"]
    run = filter_session(estimator.get_mode("ekf"), prepare(session))
    beta = np.asarray(run.filtered.filtered_means[FOREARM_DEVIATION])
    assert np.abs(beta).max() <= DEVIATION_LIMIT + 1e-12 and np.abs(beta).max() > np.radians(20.0)


@pytest.mark.slow
def test_the_wrists_uncertainty_lies_along_the_cameras_ray_in_float64_and_float32(real_trials):
    """The reported wrist covariance on a real trial (drinking): the model error carried along the
    camera's ray makes it longest along the ray (at least the elbow's model error there,
    ``model_error_cm``, 0.75 cm: measured 0.83), ``model_error_lateral_cm`` (0.35 cm) plus the
    filter's own across it; float32 reports the same to 1e-3 relative."""
    from models.camera import camera_center

    session = real_trials["ADL001DR1"]
    r64 = replay(session, "rts", dtype=jnp.float64).result
    r32 = replay(session, "rts", dtype=jnp.float32).result
    ok = ~np.isnan(np.asarray(r64.wrist)).any(1)
    C = np.asarray(r64.wrist_cov)[ok]
    d = np.asarray(r64.wrist)[ok] - np.asarray(camera_center(session.camera_model))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    along = np.sqrt(np.einsum("ni,nij,nj->n", d, C, d))
    eig = np.linalg.eigh(C)
    largest = eig.eigenvectors[:, :, -1]
    assert np.median(np.abs(np.einsum("ni,ni->n", largest, d))) > 0.99  # the longest axis is the ray
    assert (
        along.min() >= 0.01 * REAL_ARM["model_error_cm"] and np.median(np.sqrt(eig.eigenvalues[:, 0])) < 0.012
    )
    np.testing.assert_allclose(np.asarray(r32.wrist_std)[ok], np.asarray(r64.wrist_std)[ok], rtol=1e-3)
