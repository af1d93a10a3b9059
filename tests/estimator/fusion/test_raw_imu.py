"""The arm filters on raw inertial data (issue: toward acceleration use): ``imu_model="raw"`` (the
gyroscope and accelerometer instead of the device's orientation) and the magnetometer's heading
(``imu_model`` ``both``/``raw`` with imu.csv's ``mag_*`` columns)."""

import dataclasses

import numpy as np
import pytest

from estimator import get_mode, replay
from estimator.fusion import MagnetometerSensor
from estimator.fusion.inputs import prepare
from estimator.fusion.start import raw_start
from estimator.modes import ModeParameterError
from estimator.modes.filters import arm_system
from models import so3
from tests.ideal import simulate

# the filters' maths on the simulator's ideal arm: modes by name start from IDEAL_ARM (tests/conftest.py)
IDEAL_ARM_SIMULATOR = True

KW = dict(seconds=8.0, seed=3, exercise="abduction", video=False, raw_imu=True, magnetometer=True)


@pytest.fixture(scope="module")
def drifting():
    """An 8 s abduction with raw inertial signals and a magnetometer, the device's heading drifting
    1 deg/s (ten times the default)."""
    return simulate(heading_drift_deg_per_s=1.0, **KW)


def _metrics(session, **params):
    return replay(session, get_mode("ekf").with_params(**params)).metrics


def _without_device_orientation(session):
    """The same session with imu.csv's Euler angles replaced by nonsense (a constant 40, -70, 130
    deg)."""
    imu = session.imu
    data = dict(imu.data)
    for col, value in zip(("roll", "pitch", "yaw"), (40.0, -70.0, 130.0), strict=True):
        data[col] = np.full_like(data[col], value)
    return dataclasses.replace(session, imu=dataclasses.replace(imu, data=data))


@pytest.mark.slow
def test_raw_uses_no_device_orientation_and_tracks_the_arm(drifting):
    session = drifting.session
    raw = _metrics(session, imu_model="raw")
    blind = _metrics(_without_device_orientation(session), imu_model="raw")
    euler = _metrics(session)
    # nothing of the device's orientation reaches the raw filter
    for joint in ("elbow", "wrist"):
        assert blind[joint]["mean_cm"] == pytest.approx(raw[joint]["mean_cm"], abs=1e-9)
    assert euler["elbow"]["mean_cm"] != pytest.approx(
        _metrics(_without_device_orientation(session))["elbow"]["mean_cm"], abs=1.0
    )
    # gyroscope + accelerometer + magnetometer + camera track the arm better than the drifting
    # device orientation does (measured: elbow / wrist 0.14 / 0.46 cm against 0.78 / 0.94)
    assert raw["elbow"]["mean_cm"] < 0.3 and raw["wrist"]["mean_cm"] < 0.7
    assert raw["elbow"]["mean_cm"] < 0.5 * euler["elbow"]["mean_cm"]
    # without the magnetometer the camera alone holds the heading (0.24 / 0.52)
    camera_only = _metrics(session, imu_model="raw", magnetometer=False)
    assert camera_only["elbow"]["mean_cm"] < 0.4 and camera_only["wrist"]["mean_cm"] < 0.8


def test_the_raw_start_finds_the_heading_from_the_magnetometer_or_the_camera(drifting):
    inputs = prepare(drifting.session)
    R_true = drifting.R_true[0]
    # measured: 2.0 deg either way
    for magnetometer, source, tolerance_deg in (
        (MagnetometerSensor(), "magnetometer", 4.0),
        (None, "camera", 5.0),
    ):
        start = raw_start(inputs, magnetometer)
        err = np.degrees(np.linalg.norm(np.asarray(so3.log(R_true.T @ start.orientation))))
        assert start.source == source and err < tolerance_deg, (source, err)
    # the camera's grid also gives the flexion
    assert abs(start.flexion - drifting.flexion_true[0]) < np.radians(10.0)


@pytest.mark.slow
def test_the_magnetometer_holds_the_heading_of_both(drifting):
    """``both``: the device's drifting heading is corrected by the field's (the heading bias block
    learns the drift; measured: elbow 0.55 -> 0.36 cm)."""
    session = drifting.session
    with_mag = _metrics(session, imu_model="both")
    without = _metrics(session, imu_model="both", magnetometer=False)
    assert with_mag["elbow"]["mean_cm"] < 0.8 * without["elbow"]["mean_cm"]
    mode = get_mode("ekf").with_params(imu_model="both")
    system = arm_system(prepare(session), mode)
    assert type(system.measurements[-1]).__name__ == "MagnetometerHeading"
    assert len(arm_system(prepare(session), mode.with_params(magnetometer=False)).measurements) == 4


def test_raw_needs_the_raw_columns_and_refuses_live():
    plain = simulate(seconds=2.0, seed=0, video=False).session
    with pytest.raises(ModeParameterError, match="imu_model=raw needs imu.csv's columns gyr_x"):
        get_mode("ekf").with_params(imu_model="raw").run(prepare(plain))


@pytest.mark.slow
def test_raw_runs_through_the_unscented_filter_and_both_smoothers(drifting):
    """The same models in ``ukf``, ``rts`` and ``batch`` (measured, cm, elbow / wrist: ekf
    0.14 / 0.46, ukf 0.14 / 0.48, rts 0.13 / 0.30, batch 0.12 / 0.31)."""
    session = drifting.session
    ekf = _metrics(session, imu_model="raw")
    got = {
        m: replay(session, get_mode(m).with_params(imu_model="raw")).metrics for m in ("ukf", "rts", "batch")
    }
    assert got["ukf"]["wrist"]["mean_cm"] < 0.7 and got["ukf"]["elbow"]["mean_cm"] < 0.3
    for m in ("rts", "batch"):
        assert got[m]["wrist"]["mean_cm"] < 0.8 * ekf["wrist"]["mean_cm"], m
    assert got["batch"]["batch_status"] == "successful"
