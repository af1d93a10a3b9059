"""The free shoulder does no harm: the wristband's pixel does not move it (a consider part of the
camera's update), the accelerometer's slow error is a bias of its own, and where the data did not
determine the shoulder the frames keep the fixed shoulder's estimate; on a real excerpt and on a
simulated session whose shoulder does not move."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

import estimator
from estimator.analysis.check import check_result
from estimator.core.kalman import EKF
from estimator.fusion.inputs import prepare
from estimator.fusion.shoulder import SHOULDER_BLOCKS
from estimator.modes.filters import arm_system, initial_state, session_events
from estimator.replay import replay
from sensors.mocap import VirtualSensors, import_to_session
from sensors.session import read_session
from tests.ideal import simulate  # a still shoulder: the model's arm
from tests.paths import DATA

# the real-arm defaults on a joint that does not follow the humerus: without the shoulder's rhythm
# (here on the real excerpt too: the free shoulder's parts are what is tested)
STILL_JOINT_SIMULATOR = True

# the free shoulder as it was before the do-no-harm parts: moved by the wrist's pixel, no bias
# block, its estimate on every frame
BEFORE = {"shoulder_from_wrist": True, "shoulder_acc_bias_std": 0.0, "shoulder_determined": 0.0}


@pytest.fixture(scope="module")
def drinking(tmp_path_factory):
    """3 s of a real drinking trial (tests/data/ue-adl) with import-mocap's virtual sensors: an
    accelerometer, no shoulder target."""
    folder = tmp_path_factory.mktemp("ADL001DR1")
    excerpts = DATA / "ue-adl"
    import_to_session(
        excerpts / "ADL001DR1_excerpt.csv",
        excerpts / "ADL001_static.csv",
        "R",
        folder,
        virtual=VirtualSensors(seed=0),
        overwrite=True,
    )
    return read_session(folder)


def _cm(m):
    return m["elbow"]["mean_cm"], m["wrist"]["mean_cm"]


@pytest.mark.slow
def test_on_a_real_arm_an_undetermined_free_shoulder_keeps_the_fixed_answer(drinking):
    """The accelerometer alone does not determine the shoulder on the real excerpt (its posterior
    stays within a few per cent of its prior), so every frame holds the fixed shoulder's estimate,
    and replay's check says so. Measured (ekf, elbow / wrist cm): fixed 1.31 / 2.12; the free
    shoulder on every frame 1.45 / 2.41; as it was before (moved by the wrist's pixel) 2.62 / 1.60."""
    fixed = replay(drinking, "ekf")
    free = replay(drinking, estimator.get_mode("ekf", shoulder="free"))
    m = free.metrics
    assert m["shoulder_frames"] == len(drinking.camera) and m["shoulder_determined_frames"] == 0
    np.testing.assert_array_equal(np.asarray(free.result.elbow), np.asarray(fixed.result.elbow))
    np.testing.assert_array_equal(np.asarray(free.result.wrist), np.asarray(fixed.result.wrist))
    np.testing.assert_array_equal(np.asarray(free.result.shoulder), 0.0)
    assert _cm(m) == _cm(fixed.metrics)
    found = [f for f in check_result(drinking, m) if f.code == "shoulder_undetermined"]
    assert len(found) == 1 and "on 0 of 90 frames" in found[0].message
    # what the parts guard against: the wrist's pixel dragged the shoulder and the elbow with it
    before = replay(drinking, estimator.get_mode("ekf", shoulder="free", **BEFORE)).metrics
    every = replay(drinking, estimator.get_mode("ekf", shoulder="free", shoulder_determined=0.0)).metrics
    assert before["elbow"]["mean_cm"] > 1.5 * fixed.metrics["elbow"]["mean_cm"]
    assert every["elbow"]["mean_cm"] < 0.7 * before["elbow"]["mean_cm"]
    # shoulder_determined 0: every frame keeps the free estimate; the posterior shrank by a few per cent
    assert every["shoulder_determined_frames"] == every["shoulder_frames"]
    assert 0.0 <= m["shoulder_determination_median"] < 0.2


@pytest.mark.slow
def test_a_still_shoulder_with_the_accelerometer_alone_is_the_fixed_one_and_a_target_determines_it():
    """A simulated reach whose shoulder does not move: with the accelerometer alone no frame is
    determined and the estimates are the fixed shoulder's; with a shoulder target nearly every frame
    is, and the free estimate stays near the rest point. Measured (ekf, elbow / wrist cm): fixed
    0.47 / 0.63; before the do-no-harm parts 1.60 / 1.23; with the target 0.48 / 0.57, 179 of 180
    frames determined. (With the defaults before the shoulder's rhythm: fixed 0.46 / 0.64, before
    the parts 1.87 / 1.53.)"""
    kw = dict(seconds=6.0, seed=2, exercise="reach", video=False, raw_imu=True)
    still = simulate(**kw).session
    fixed = replay(still, "ekf").metrics
    free = replay(still, estimator.get_mode("ekf", shoulder="free")).metrics
    assert free["shoulder_determined_frames"] == 0 and _cm(free) == _cm(fixed)
    before = replay(still, estimator.get_mode("ekf", shoulder="free", **BEFORE)).metrics
    assert before["elbow"]["mean_cm"] > 3 * fixed["elbow"]["mean_cm"]
    assert before["wrist"]["mean_cm"] > 1.7 * fixed["wrist"]["mean_cm"]
    target = simulate(shoulder_target=True, **kw).session
    seen = replay(target, estimator.get_mode("ekf", shoulder="free")).metrics
    assert seen["shoulder_determined_frames"] >= 0.95 * seen["shoulder_frames"]
    assert seen["shoulder"]["mean_cm"] < 0.8
    assert seen["wrist"]["mean_cm"] < fixed["wrist"]["mean_cm"] + 0.15
    assert not [f for f in check_result(target, seen) if f.code == "shoulder_undetermined"]


def test_the_wrist_pixel_holds_the_free_shoulder_and_the_accelerometer_reads_a_bias():
    """With the free shoulder, the wristband's update moves the arm but not the shoulder's blocks,
    whose covariance it leaves as it was (a Schmidt update); with shoulder_from_wrist it moves them.
    The accelerometer's model reads the bias block the state then has."""
    session = simulate(seconds=2.0, seed=2, exercise="reach", video=False, raw_imu=True).session
    inputs = prepare(session)
    events, cam = session_events(inputs, estimator.get_mode("ekf", shoulder="free"))
    k = int(cam[5])
    moved = {}
    for label, from_wrist in (("held", False), ("moved", True)):
        mode = estimator.get_mode("ekf", shoulder="free", shoulder_from_wrist=from_wrist)
        system = arm_system(inputs, mode)
        assert "shoulder_acceleration_bias" in system.space
        acc = system.measurements[system.kind("accelerometer")]
        assert acc.bias_block == "shoulder_acceleration_bias"
        start = initial_state(inputs, system, mode)
        x, P = start.mean, start.covariance
        x = system.space.boxplus(x, jnp.zeros(system.space.dim).at[system.space.index("flexion")].set(0.1))
        wrist = system.kind("wrist")
        up = EKF().update(system, system.measurements[wrist], x, P, events[k].z[wrist])
        d = np.asarray(system.space.boxminus(up.mean, x))
        moved[label] = {b: d[system.space.index(b)] for b in (*SHOULDER_BLOCKS, "flexion")}
        if label == "held":
            i = system.space.index("shoulder_position")
            np.testing.assert_allclose(np.asarray(up.covariance)[i, i], np.asarray(P)[i, i], rtol=1e-9)
    for b in SHOULDER_BLOCKS:
        np.testing.assert_allclose(moved["held"][b], 0.0, atol=1e-12)
    assert np.abs(moved["moved"]["shoulder_position"]).max() > 1e-5
    assert np.abs(moved["held"]["flexion"]).max() > 1e-3
    without = arm_system(inputs, estimator.get_mode("ekf", shoulder="free", shoulder_acc_bias_std=0.0))
    assert "shoulder_acceleration_bias" not in without.space
    with pytest.raises(estimator.modes.ModeParameterError, match="shoulder_determined"):
        estimator.get_mode("ekf", shoulder="free", shoulder_determined=1.5)
