"""Fusion: sensors as parts, and the system the arm filters run on.

A sensor (:class:`AbstractSensor`) reads its stream from a session folder, owns its measurement
model and noise, and declares the state parts it needs; :func:`assemble` builds the ``System`` of
the arm and a tuple of sensors, :func:`sensor_events` their merged events. The built-in sensors
(registered in :mod:`estimator.fusion.presets`, exported here): the IMU's orientation, the
wristband pixel, the accelerometer (moved to the shoulder joint), the gyroscope, the magnetometer
and the shoulder target. A user's sensor class, in a file of its own,
is loaded by :func:`load_sensor` (``armtrack replay --sensor PATH.py:ClassName``).

``estimator.fusion.start`` holds the filters' prior (it builds on the geometric mode).
"""

from estimator.fusion.base import AbstractSensor as AbstractSensor
from estimator.fusion.base import AbstractStatePart as AbstractStatePart
from estimator.fusion.base import MissingStreamError as MissingStreamError
from estimator.fusion.base import ReadContext as ReadContext
from estimator.fusion.base import SensorStream as SensorStream
from estimator.fusion.base import chi2_quantile as chi2_quantile
from estimator.fusion.base import with_gate as with_gate
from estimator.fusion.loading import load_sensor as load_sensor
from estimator.fusion.presets import *  # noqa: F403  (the built-in sensors and their state parts)
from estimator.fusion.presets import BUILT_IN
from estimator.fusion.system import assemble as assemble
from estimator.fusion.system import sensor_events as sensor_events
from estimator.fusion.system import state_parts as state_parts

__all__ = [
    "AbstractSensor",
    "AbstractStatePart",
    "MissingStreamError",
    "ReadContext",
    "SensorStream",
    "chi2_quantile",
    "with_gate",
    "assemble",
    "sensor_events",
    "state_parts",
    "load_sensor",
    *BUILT_IN,
]
