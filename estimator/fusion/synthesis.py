"""Sensors' columns added to a session with a known truth (``armtrack simulate --sensor``,
``armtrack import-mocap --virtual-sensors --sensor``): what each sensor's
:meth:`~estimator.fusion.AbstractSensor.synthesize` emits, written into the session's CSV files."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from estimator.fusion.base import AbstractSensor
from sensors.session import SessionError, read_session, write_table

__all__ = ["add_sensor_columns"]

_FILES = {"camera": "camera.csv", "imu": "imu.csv"}


def add_sensor_columns(
    folder: str | Path, sensors: Sequence[AbstractSensor], seed: int = 0, camera=None
) -> list[str]:
    """Add the columns ``sensors`` synthesise from the session's truth (through ``camera``, by
    default session.json's) to ``folder``'s CSV files, each rewritten atomically once. Returns the
    columns added; a sensor that synthesises nothing adds none."""
    folder = Path(folder)
    session = read_session(folder)
    if session.truth is None:
        raise SessionError(f"{folder}: no truth.csv to synthesise the sensors' columns from")
    camera = session.camera_model if camera is None else camera
    rng = np.random.default_rng([seed, 4021])  # a stream of its own: the other sensors' noise is unchanged
    changed, added = set(), []
    for sensor in sensors:
        for table_name, columns in sensor.synthesize(session, camera, rng).items():
            if table_name not in _FILES:
                raise ValueError(
                    f"sensor {sensor.name!r} synthesised a table {table_name!r}; expected camera or imu"
                )
            table = session.imu if table_name == "imu" else session.require_camera()
            for name, values in columns.items():
                values = np.asarray(values, float)
                if len(values) != len(table):
                    raise ValueError(
                        f"sensor {sensor.name!r}: column {name!r} has {len(values)} rows,"
                        f" {_FILES[table_name]} {len(table)}"
                    )
                if name in table.data:
                    table.data[name] = values
                else:
                    table.extra[name] = ["" if math.isnan(v) else repr(float(v)) for v in values]
                    if name not in table.columns:
                        table.columns.append(name)
                added.append(name)
            changed.add(table_name)
    for table_name in sorted(changed):
        write_table(folder / _FILES[table_name], session.imu if table_name == "imu" else session.camera)
    return added
