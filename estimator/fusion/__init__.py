"""Fusion: sensors as parts, and the system the arm filters run on.

A sensor (:class:`AbstractSensor`) reads its stream from a session folder, owns its measurement
model and noise, and declares the state parts it needs; :func:`assemble` builds the ``System`` of
the arm and a tuple of sensors, :func:`sensor_events` their merged events. The built-in sensors:
the IMU's orientation, the wristband pixel, the accelerometer (moved to the shoulder joint), the
gyroscope, the magnetometer and the shoulder target. A user's sensor class, in a file of its own,
is loaded by :func:`load_sensor` (``armtrack replay --sensor PATH.py:ClassName``).

``estimator.fusion.start`` holds the filters' prior (it builds on the geometric mode).
"""

from .accelerometer import AccelerometerSensor as AccelerometerSensor
from .base import AbstractSensor as AbstractSensor
from .base import AbstractStatePart as AbstractStatePart
from .base import MissingStreamError as MissingStreamError
from .base import ReadContext as ReadContext
from .base import SensorStream as SensorStream
from .base import chi2_quantile as chi2_quantile
from .base import with_gate as with_gate
from .gyroscope import GyroBias as GyroBias
from .gyroscope import GyroscopeSensor as GyroscopeSensor
from .loading import load_sensor as load_sensor
from .magnetometer import MagnetometerSensor as MagnetometerSensor
from .orientation import HeadingBias as HeadingBias
from .orientation import OrientationSensor as OrientationSensor
from .shoulder import ShoulderMotion as ShoulderMotion
from .shoulder_target import ShoulderTargetSensor as ShoulderTargetSensor
from .system import assemble as assemble
from .system import sensor_events as sensor_events
from .system import state_parts as state_parts
from .wrist import WristBandSensor as WristBandSensor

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
    "OrientationSensor",
    "HeadingBias",
    "WristBandSensor",
    "AccelerometerSensor",
    "ShoulderMotion",
    "ShoulderTargetSensor",
    "GyroscopeSensor",
    "GyroBias",
    "MagnetometerSensor",
]
