"""What a sensor is to the arm filters: the unit a researcher adds.

An :class:`AbstractSensor` has a ``name`` (its stream's key in ``FusionInputs.streams`` and its
event kind's name in the assembled ``System``) and says, in one object:

- how it reads its stream from a session folder (:meth:`AbstractSensor.read`: which file and
  columns, in which units, which rows are valid); a sensor that uses the IMU orientation or the
  wristband pixel, which every session has, reads nothing and takes them from the inputs;
- its events (:meth:`AbstractSensor.stream`) and its measurement model bound to the session
  (:meth:`AbstractSensor.measurement`: a ``models.measurements.AbstractMeasurement`` with its noise
  object and chi-square gate);
- the state parts it needs (:meth:`AbstractSensor.state_parts`): named groups of state blocks with
  their process model and prior (a sensor bias, the shoulder's motion). Two sensors that need the
  same part (the accelerometer and the shoulder target both move the shoulder) name it alike and
  the system holds it once.

``estimator.fusion.system`` assembles a ``System`` and the events from the arm and a tuple of
sensors; no filter, smoother or solver knows which sensors there are.
"""

from __future__ import annotations

import abc
import dataclasses
import math
from typing import TYPE_CHECKING, Any, ClassVar

import equinox as eqx
import jax
import numpy as np
from jaxtyping import Array, Bool, Float

from estimator.core.kalman import Stream
from estimator.errors import ModeParameterError
from models.dynamics import AbstractProcess
from models.measurements import AbstractMeasurement
from models.state import AbstractBlock

if TYPE_CHECKING:
    from sensors.session import Session

__all__ = [
    "AbstractSensor",
    "AbstractStatePart",
    "SensorStream",
    "ReadContext",
    "MissingStreamError",
    "chi2_quantile",
    "with_gate",
]


class MissingStreamError(ModeParameterError):
    """A sensor's stream is not in the session (its columns are missing)."""


class SensorStream(eqx.Module):
    """One sensor's samples as read from a session: times (s, counted from the inputs' time
    origin), values (leading axis per sample, in the sensor's own units) and which samples are
    valid (a lost marker, an empty cell)."""

    t: Float[Array, " n"]
    z: Array
    valid: Bool[Array, " n"]

    @classmethod
    def from_host(cls, t, z, valid, dtype) -> SensorStream:
        """Host arrays as a stream of ``dtype``, converted on the host (``jnp.asarray`` would
        compile a small program per length and dtype)."""
        put = jax.device_put
        return cls(put(np.asarray(t, dtype)), put(np.asarray(z, dtype)), put(np.asarray(valid, bool)))


@dataclasses.dataclass(frozen=True)
class ReadContext:
    """What a sensor needs to read its columns as the core streams are read: the session's time
    origin (s, subtracted from every stamp), the camera's calibrated clock offset (s, subtracted
    from the camera's stamps as well), the sensor's mounting correction (3x3, applied to vectors in
    the device's frame as ``v @ mounting.T``) and the dtype of the inputs."""

    origin: float
    camera_time_offset: float
    mounting: np.ndarray
    dtype: Any

    def camera_times(self, session: Session) -> np.ndarray:
        """camera.csv's stamps on the inputs' clock (float64, host), exactly as the wrist's."""
        return np.asarray(session.require_camera()["t"], float) - self.origin - self.camera_time_offset


class AbstractStatePart(eqx.Module):
    """Named state blocks a sensor needs, with their process model and prior. Parts are held once
    per system by ``name``: two sensors that need one part give equal parts."""

    name: ClassVar[str]  # set by each part (a class attribute)

    @abc.abstractmethod
    def blocks(self) -> tuple[AbstractBlock, ...]:
        """The blocks, in their order in the state."""

    def process(self, inputs) -> AbstractProcess | None:
        """The blocks' process model (None: another model covers them, e.g. the arm's)."""
        return None

    def prior_sigma(self, inputs) -> dict[str, float]:
        """Prior standard deviations (block name -> the blocks' unit) for the diagonal prior."""
        return {}

    def prior_covariance(self, inputs, space, P0):
        """The prior covariance after the diagonal one (a part with a correlated prior sets it)."""
        return P0


class AbstractSensor(eqx.Module):
    """A sensor of the arm filters (see the module docstring)."""

    name: ClassVar[str]  # set by each sensor (a class attribute): its stream's and event kind's key

    def read(self, session: Session, context: ReadContext) -> SensorStream | None:
        """The sensor's stream from a session folder, or None where the session does not have it
        (the default: a sensor that uses the inputs' IMU orientation or wrist pixel)."""
        return None

    def recorded(self, inputs) -> SensorStream:
        """The stream :meth:`read` stored in ``inputs.streams``, or a :class:`MissingStreamError`
        naming what the session lacks."""
        stream = inputs.streams.get(self.name)
        if stream is None:
            raise MissingStreamError(f"sensor {self.name!r} needs {self.columns()}")
        return stream

    def columns(self) -> str:
        """What the sensor reads, for messages (files, columns, units)."""
        return "no columns"

    @abc.abstractmethod
    def stream(self, inputs) -> Stream:
        """Its events for ``estimator.core.kalman.merge_streams``: times, values, a filler that keeps
        the model's maths finite at other sensors' events, and which are valid."""

    def filler(self, inputs) -> np.ndarray:
        """The value that stands in for its measurement at other sensors' events (the stream's
        filler). Live fusion asks for it before any sample arrives: a sensor used live gives it
        without reading its stream."""
        return np.asarray(self.stream(inputs).filler)

    @abc.abstractmethod
    def measurement(self, inputs, gate_probability: float) -> AbstractMeasurement:
        """Its measurement model bound to the session (camera, subject, reference frames), gated
        at the ``gate_probability`` quantile of the chi-square distribution of its dimension."""

    def state_parts(self) -> tuple[AbstractStatePart, ...]:
        """The state parts it needs beyond the arm's."""
        return ()

    def synthesize(
        self, session: Session, camera, rng: np.random.Generator
    ) -> dict[str, dict[str, np.ndarray]]:
        """Columns a device would have recorded on a session with a known truth (the simulator,
        motion capture's virtual sensors): ``{"camera" or "imu": {column: values per row}}``, from
        ``session.truth`` through the true ``camera`` (``models.camera.PinholeCamera``) with noise
        drawn from ``rng``. By default nothing (a sensor that cannot be synthesised)."""
        return {}

    def check(self, inputs) -> None:
        """Raise :class:`MissingStreamError` when the session lacks what the sensor reads (by
        default: a sensor that reads a stream needs it)."""
        if type(self).read is not AbstractSensor.read:
            self.recorded(inputs)


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of the chi-square distribution with ``dof`` degrees of freedom. Two, the
    pixel camera's, in closed form (``-2 ln(1 - p)``); others through scipy (imported only then:
    it adds to every start-up). ``p = 1`` gives infinity: no gate."""
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"gate probability must lie in [0, 1], got {p}")
    if p == 1.0:
        return math.inf
    if dof == 2:
        return float(-2.0 * math.log1p(-p))
    from scipy.special import chdtri

    return float(chdtri(dof, 1.0 - p))


def with_gate(model: AbstractMeasurement, gate_probability: float) -> AbstractMeasurement:
    """``model`` gated at the ``gate_probability`` quantile of its dimension's chi-square."""
    return eqx.tree_at(lambda m: m.gate, model, chi2_quantile(gate_probability, model.dim))
