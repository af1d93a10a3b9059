"""An emulated device for a sensor that has none live (``armtrack live --emulate-sensors``): its
samples as a session recorded them, pushed frame by frame with the live camera."""

from __future__ import annotations

import numpy as np

__all__ = ["emulated_samples"]


def emulated_samples(sensors, session) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """An emulated device for each of ``sensors`` (a user's sensor that has none live): its stream
    as recorded in ``session`` (the sensor's own :meth:`~estimator.fusion.AbstractSensor.read`),
    one sample per camera frame, for :func:`run_live`'s ``emulated``: the ``k``-th sample goes with
    the ``k``-th live camera frame (a video file played with its session). A session without the
    sensor's columns, or a stream that is not one sample per camera frame, is a
    :class:`~sensors.session.SessionError` naming the session."""
    from estimator.fusion.base import ReadContext
    from sensors.session import SessionError

    frames = len(session.require_camera())
    context = ReadContext(0.0, 0.0, np.eye(3), np.float64)
    out = {}
    for sensor in sensors:
        stream = sensor.read(session, context)
        if stream is None:
            raise SessionError(f"{session.path}: sensor {sensor.name!r} needs {sensor.columns()}")
        z, valid = np.asarray(stream.z, float), np.asarray(stream.valid, bool)
        if len(z) != frames:
            raise SessionError(
                f"{session.path}: sensor {sensor.name!r} has {len(z)} samples, camera.csv {frames} frames;"
                " live fusion replays an emulated sensor frame by frame"
            )
        out[sensor.name] = (z, valid)
    return out
