"""The shoulder joint moving with the humerus: the fit (estimator.calibrate.rhythm), the library's
values, the modes' setting."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

import estimator
from estimator.calibrate.rhythm import elbow_errors, fit_shoulder_rhythm
from estimator.modes import ModeParameterError, mode_from_params
from estimator.replay import replay
from models.arm import REAL_ARM_RHYTHM, ShoulderRhythm
from sensors.session import Table
from sensors.simulate import simulate
from tests.paths import ROOT


@pytest.fixture(scope="module")
def moving_shoulder():
    """The simulator's real arm without the trunk's sway: its joint moves by REAL_ARM_RHYTHM."""
    return [
        simulate(seconds=8.0, seed=seed, exercise=ex, video=False, shoulder_sway_m=0.0).session
        for seed, ex in ((0, "reach"), (1, "mixed"), (2, "elbow_flexion"))
    ]


def test_the_fit_finds_the_rhythm_the_simulated_joint_moves_by(moving_shoulder):
    """From the IMU's humerus (1 deg of noise, the strap 3 deg off) and the truth's joint, the fit
    recovers the matrix the simulator moved the joint by to 2.2 mm per unit of direction (measured),
    and the joint's RMS distance from the model falls from 1.63 cm (fixed) to 0.17 cm; the IMU-alone
    elbow gains on the reach and mixed sessions (2.66 -> 1.64, 2.24 -> 1.44 cm)."""
    fit = fit_shoulder_rhythm(moving_shoulder)
    assert fit.sessions == 3 and fit.samples == 2400
    np.testing.assert_allclose(fit.matrix, REAL_ARM_RHYTHM["matrix"], atol=0.004)
    assert fit.rms_after_cm < 0.2 * fit.rms_before_cm and fit.rms_before_cm > 1.0
    assert all(lo < hi for lo, hi in zip(fit.lower, fit.upper, strict=True))
    for session in moving_shoulder[:2]:
        assert elbow_errors(session, fit.spec()) < 0.75 * elbow_errors(session)
    fixed = simulate(seconds=2.0, seed=0, video=False).session
    no_joint = {
        k: fixed.truth[k] for k in ("t", "elbow_x", "elbow_y", "elbow_z", "wrist_x", "wrist_y", "wrist_z")
    }
    bare = dataclasses.replace(fixed, truth=Table(no_joint))
    with pytest.raises(ValueError, match="truth.csv has no shoulder_x"):
        fit_shoulder_rhythm([bare])


def test_the_librarys_rhythm_is_the_file_the_tuning_script_writes():
    chosen = json.loads((ROOT / "examples" / "params" / "shoulder_rhythm.json").read_text())
    for key in ("matrix", "lower", "upper"):
        np.testing.assert_array_equal(np.asarray(chosen[key]), np.asarray(REAL_ARM_RHYTHM[key]), err_msg=key)
    assert chosen["trials"] == 28 and chosen["rms_moving_cm"] < chosen["rms_fixed_cm"]


def test_geometric_with_the_rhythm_moves_the_imu_elbow_by_it(moving_shoulder):
    """The paper's rule keeps the fixed joint by default; with ``shoulder_rhythm`` its elbow (the
    IMU's) moves by exactly the rhythm's displacement of the IMU's humerus at each frame, and the
    filters' default has it (their setting, and a user's own matrix, read back)."""
    from estimator.fusion.inputs import prepare
    from models import so3

    session = moving_shoulder[0]
    fixed = replay(session, "geometric").result
    moved = replay(session, estimator.get_mode("geometric", shoulder_rhythm=True)).result
    inputs = prepare(session)
    R = np.asarray(so3.interpolate(inputs.cam_t, inputs.imu_t, inputs.imu_R))
    rhythm = ShoulderRhythm(
        np.asarray(REAL_ARM_RHYTHM["matrix"]),
        np.asarray(inputs.imu_R)[0, :, 0],
        np.asarray(REAL_ARM_RHYTHM["lower"]),
        np.asarray(REAL_ARM_RHYTHM["upper"]),
    )
    expected = np.asarray(rhythm.displacement(R[:, :, 0]))
    ok = ~np.isnan(np.asarray(fixed.elbow)).any(1)
    np.testing.assert_allclose(
        np.asarray(moved.elbow)[ok] - np.asarray(fixed.elbow)[ok], expected[ok], atol=1e-6
    )
    assert np.abs(expected).max() > 0.02
    # the clinical measures read the shoulder where the mode put it (elevation, reach from it)
    from estimator.analysis.measures import trajectory_from_result

    traj = trajectory_from_result(moved, 0.30)
    assert traj.moving_shoulder and not trajectory_from_result(fixed, 0.30).moving_shoulder
    np.testing.assert_allclose(traj.shoulder[ok], expected[ok], atol=1e-6)
    assert estimator.get_mode("rts").shoulder_rhythm is True
    assert estimator.get_mode("geometric").shoulder_rhythm is False
    own = {"matrix": [[0.01, 0, 0], [0, 0, 0], [0, 0, 0.02]], "lower": [-1, -0.5, -1], "upper": [1, 0.5, 0.5]}
    mode = estimator.get_mode("ekf", shoulder_rhythm=own)
    assert mode.parameter_values()["shoulder_rhythm"] == {
        "matrix": ((0.01, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.02)),
        "lower": (-1.0, -0.5, -1.0),
        "upper": (1.0, 0.5, 0.5),
    }


@pytest.mark.parametrize(
    "value, message",
    [
        ([[1, 2], [3, 4]], "expected true, false or a 3x3 matrix"),
        ([[5.0, 0, 0], [0, 0, 0], [0, 0, 0]], "at most 1"),
        ({"matrix": [[0] * 3] * 3, "lower": [0, 0, 0], "upper": [0, 0, 0]}, "lower < upper"),
        ({"matrix": [[0] * 3] * 3, "scale": 2}, "expected the keys matrix, lower, upper"),
    ],
)
def test_a_bad_rhythm_is_refused_in_one_line(value, message):
    with pytest.raises(ModeParameterError, match=message):
        mode_from_params("rts", {"shoulder_rhythm": value})


def test_the_rhythm_turns_with_the_trunk_where_s_is_not_the_trunks_frame():
    """S's x is the trunk's forward for an imported trial or the simulator (the camera within 45 deg
    of it); a session whose S is the IMU's reference (north along +y) with the camera to the north
    has the trunk facing the camera: the same arm motion turned by 90 deg about z moves the joint by
    the same displacement turned by 90 deg."""
    from estimator.fusion.inputs import trunk_axes
    from models.camera import PinholeCamera, look_at

    def camera_at(position):
        R, t = (np.asarray(a) for a in look_at(position, (0.2, 0.0, -0.2)))
        return PinholeCamera(np.eye(3), np.zeros(5), R, t, 640, 480)

    np.testing.assert_allclose(trunk_axes(camera_at((2.0, -0.6, 0.1))), np.eye(3))  # the simulator's
    F = trunk_axes(camera_at((-0.1, 2.0, 0.1)))
    np.testing.assert_allclose(F[:, 0], [-0.05, 1.0, 0.0], atol=0.01)  # forward: towards the camera
    spec = [np.asarray(REAL_ARM_RHYTHM[k]) for k in ("matrix", "lower", "upper")]
    u0 = np.array([0.0, 0.0, -1.0])
    u = np.array([[0.7, 0.3, -0.2], [0.2, -0.6, 0.4]])
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    ahead = np.asarray(ShoulderRhythm(spec[0], u0, spec[1], spec[2]).displacement(u))
    turned = np.asarray(ShoulderRhythm(spec[0], u0, spec[1], spec[2], F).displacement(u @ F.T))
    np.testing.assert_allclose(turned, ahead @ F.T, atol=1e-12)


def test_the_shoulder_target_sees_the_joint_the_rhythm_moves():
    """A free shoulder's state is the joint's motion beyond the rhythm: the shoulder target's
    model projects the state's joint plus the rhythm's displacement (without a geometry, the
    state's joint alone)."""
    from models import so3
    from models.arm import ArmGeometry
    from models.arm import shoulder_displacement as displacement
    from models.camera import PinholeCamera, look_at, project
    from models.measurements import ShoulderPixel
    from models.state import arm_space

    R, t = (np.asarray(a) for a in look_at((2.0, -0.5, 0.1), (0.2, 0.0, -0.2)))
    K = np.array([[530.0, 0.0, 320.0], [0.0, 530.0, 240.0], [0.0, 0.0, 1.0]])
    camera = PinholeCamera(K, np.zeros(5), R, t, 640, 480)
    space = arm_space(free_shoulder=True)
    up = np.asarray(so3.euler_zyx_to_matrix(np.array([0.0, 0.3, 0.2])))
    free = np.array([0.01, -0.02, 0.03])
    x = space.make(np.float64, orientation=up, flexion=1.0, shoulder_position=free)
    spec = [np.asarray(REAL_ARM_RHYTHM[k]) for k in ("matrix", "lower", "upper")]
    arm = ArmGeometry.from_degrees(0.30, 0.27).with_rhythm(
        ShoulderRhythm(spec[0], np.array([0.0, 0.0, -1.0]), spec[1], spec[2])
    )
    joint = free + np.asarray(displacement(up, arm))
    seen = ShoulderPixel(camera=camera, geometry=arm).predict(space, x)
    np.testing.assert_allclose(seen, project(camera, joint), atol=1e-9)
    alone = ShoulderPixel(camera=camera).predict(space, x)
    np.testing.assert_allclose(alone, project(camera, free), atol=1e-9)
    assert np.linalg.norm(np.asarray(seen) - np.asarray(alone)) > 3.0  # px: the rhythm's few cm
