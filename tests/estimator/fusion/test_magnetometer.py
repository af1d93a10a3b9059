"""The arm filters' magnetometer refuses a disturbed field (a magnet or steel near the sensor): the
session's first samples are the undisturbed field's norm and dip, and a sample off them is not used,
as `armtrack orient` does."""

from __future__ import annotations

import math

import numpy as np
import pytest

import estimator
from estimator.fusion.magnetometer import field_reference
from estimator.replay import replay
from tests.ideal import simulate  # the refusal on the model's arm

# the real-arm defaults on a joint that does not follow the humerus: without the shoulder's rhythm
STILL_JOINT_SIMULATOR = True

KW = dict(seconds=10.0, seed=3, exercise="abduction", video=False, raw_imu=True, magnetometer=True)
# 4 s of a field 0.05 east and 0.1 up of the earth's (unit, 60 deg dip): the heading turns by 6
# deg, within the camera gate's reach, the norm falls by 8 %
DISTURBED = ((3.0, 4.0, (0.05, 0.0, 0.1)),)


def test_the_undisturbed_field_is_the_sessions_first_samples():
    imu = simulate(**{**KW, "seconds": 2.0}).session.imu
    mag, acc = imu.stack("mag_x", "mag_y", "mag_z"), imu.stack("acc_x", "acc_y", "acc_z")
    norm, dip = field_reference(mag, acc, np.isfinite(mag).all(axis=1))
    assert norm == pytest.approx(1.0, abs=0.01)  # the simulator's unit field, 60 deg dip
    assert math.degrees(dip) == pytest.approx(60.0, abs=1.0)
    # invalid samples do not count
    spoilt = mag.copy()
    spoilt[:50] = 5.0
    norm, _ = field_reference(spoilt, acc, np.arange(len(mag)) >= 50)
    assert norm == pytest.approx(1.0, abs=0.01)


@pytest.mark.slow
@pytest.mark.parametrize("imu_model", ["raw", "both"])
def test_a_disturbed_field_is_refused_by_its_norm_and_dip(imu_model):
    """Measured (ekf, elbow / wrist cm): clean 0.14 / 0.56; disturbed and refused 0.14 / 0.56 (raw),
    0.13 / 0.56 (both); disturbed and used (mag_norm_tolerance 0) 0.91 / 1.03 and 0.82 / 0.95."""
    clean = replay(simulate(**KW).session, estimator.get_mode("ekf", imu_model=imu_model)).metrics
    session = simulate(mag_disturbances=DISTURBED, **KW).session
    refused = replay(session, estimator.get_mode("ekf", imu_model=imu_model)).metrics
    used = replay(session, estimator.get_mode("ekf", imu_model=imu_model, mag_norm_tolerance=0.0)).metrics
    assert refused["elbow"]["mean_cm"] < clean["elbow"]["mean_cm"] + 0.05
    assert refused["wrist"]["mean_cm"] < clean["wrist"]["mean_cm"] + 0.05
    assert used["elbow"]["mean_cm"] > 4 * clean["elbow"]["mean_cm"]
