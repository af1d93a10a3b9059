"""imu.csv's raw inertial columns, read once for the sensors that use them."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from estimator.fusion.base import SensorStream

if TYPE_CHECKING:
    from sensors.session import Session

__all__ = [
    "ACC_COLUMNS",
    "GYR_COLUMNS",
    "MAG_COLUMNS",
    "RAW_COLUMNS_TEXT",
    "inertial_rows",
    "inertial_stream",
]

ACC_COLUMNS = ("acc_x", "acc_y", "acc_z")
GYR_COLUMNS = ("gyr_x", "gyr_y", "gyr_z")
MAG_COLUMNS = ("mag_x", "mag_y", "mag_z")
RAW_COLUMNS_TEXT = "imu.csv's columns gyr_x,gyr_y,gyr_z (rad/s) and acc_x,acc_y,acc_z (m/s²)"


def inertial_rows(session: Session, mounting: np.ndarray):
    """``(t, rate, specific force, magnetometer)`` of imu.csv's rows whose gyroscope (rad/s) and
    accelerometer (m/s²) cells are all filled, in the device's frame corrected by the set-up's
    ``mounting`` (``v @ mounting.T``, like the orientations); the magnetometer (any unit) None
    without its columns, NaN where its cells are empty. None without the gyroscope and
    accelerometer columns. Times on the session's clock (s)."""
    imu = session.imu
    if not all(c in imu for c in ACC_COLUMNS + GYR_COLUMNS):
        return None
    acc, gyr = imu.stack(*ACC_COLUMNS), imu.stack(*GYR_COLUMNS)
    ok = np.isfinite(acc).all(axis=1) & np.isfinite(gyr).all(axis=1)
    t = np.asarray(imu["t"], float)[ok]
    mag = imu.stack(*MAG_COLUMNS)[ok] @ mounting.T if all(c in imu for c in MAG_COLUMNS) else None
    return t, gyr[ok] @ mounting.T, acc[ok] @ mounting.T, mag


def inertial_stream(t, z, context, valid=None):
    """Samples of imu.csv's raw rows (times on the session's clock) as a sensor's stream on the
    inputs' clock; all valid unless ``valid`` says otherwise."""
    valid = np.ones(len(t), bool) if valid is None else valid
    return SensorStream.from_host(np.asarray(t) - context.origin, z, valid, context.dtype)
