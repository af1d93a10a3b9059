"""A sensor of your own, in one file: a second colour marker on the elbow, seen by the same camera
as the wristband, as a pixel measurement of the elbow.

The IMU gives the elbow only through the upper arm's orientation and length; a marker on the elbow
places it across the camera's ray directly. This file touches no library file: it defines the
measurement model (the elbow projected, px, with its noise object) and the sensor (which columns it
reads, how it is bound to a session, how a simulated or motion-capture session can emit its
column); every filter and smoother mode, the batch solver and ``replay_many`` then use it:

    armtrack simulate sim --no-video --sensor examples/elbow_marker.py:ElbowMarker
    armtrack replay sim --mode rts --sensor examples/elbow_marker.py:ElbowMarker
    armtrack import-mocap TRIAL.csv --static STATIC.csv --side R --out trial --virtual-sensors \\
        --sensor examples/elbow_marker.py:ElbowMarker

camera.csv gains ``elbow_u,elbow_v`` (px, empty where the marker was not seen). The model puts the
marker at the elbow joint's centre; a real marker on the lateral epicondyle sits a few centimetres
out along the flexion axis (``offset_m``, m along the sensor's y axis).

Run as a script, it fuses a simulated abduction (the simulator's ideal arm, so with the modes'
``IDEAL_ARM`` settings) with each filter mode with and without the marker
and prints the mean errors, then the same through ``replay_many`` (vectorised):

    python examples/elbow_marker.py [OUT_DIR]
"""

from __future__ import annotations

import math
import sys
from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from estimator.core.kalman import Stream
from estimator.fusion import AbstractSensor, SensorStream, with_gate
from models.arm import ArmGeometry, elbow_of
from models.camera import PinholeCamera, project
from models.measurements import AbstractMeasurement, Prepared
from models.noise import AbstractNoise, Isotropic
from models.state import ORIENTATION


class ElbowPixel(AbstractMeasurement):
    """The elbow marker's pixel: ``h(x) = project(camera, elbow(x) + R [0, offset, 0])`` (px);
    default noise 2 px on each axis."""

    rotation_valued: ClassVar[bool] = False
    camera: PinholeCamera | None = None
    geometry: ArmGeometry | None = None
    noise: AbstractNoise = Isotropic(2.0)
    gate: float = math.inf
    offset_m: float = 0.0
    dim: int = eqx.field(static=True, default=2)

    def predict(self, space, x):
        R = x[ORIENTATION]
        marker = elbow_of(x, self.geometry) + R[:, 1] * jnp.asarray(self.offset_m, R.dtype)
        return project(self.camera, marker)

    def difference(self, z, z_hat):
        return z - z_hat

    def prepare(self, space, x, P, z):
        return Prepared(z, self.noise, jnp.asarray(True))


class ElbowMarker(AbstractSensor):
    """camera.csv's ``elbow_u,elbow_v`` (px) at the camera's frame times, through ``model``."""

    name = "elbow_marker"
    model: ElbowPixel = ElbowPixel()
    synthetic_noise_px: float = 2.0  # the pixel noise of the column synthesize() emits

    def columns(self):
        return "camera.csv's columns elbow_u,elbow_v (px)"

    def read(self, session, context):
        cam = session.require_camera()
        if not cam.has("elbow_u", "elbow_v"):
            return None
        where = str(session.path / "camera.csv") if session.path else "camera.csv"
        uv = cam.numbers("elbow_u", "elbow_v", display=where)
        valid = ~np.isnan(uv).any(axis=1)
        return SensorStream.from_host(context.camera_times(session), uv, valid, context.dtype)

    def filler(self, inputs):
        return np.asarray(inputs.camera.K)[:2, 2]  # the principal point keeps masked maths finite

    def stream(self, inputs):
        s = self.recorded(inputs)
        return Stream(s.t, np.nan_to_num(np.asarray(s.z)), self.filler(inputs), s.valid)

    def measurement(self, inputs, gate_probability):
        bound = (inputs.camera, inputs.geometry)
        model = eqx.tree_at(lambda m: (m.camera, m.geometry), self.model, bound, is_leaf=lambda v: v is None)
        return with_gate(model, gate_probability)

    def synthesize(self, session, camera, rng):
        truth = session.truth
        if truth is None:
            return {}
        t = np.asarray(session.require_camera()["t"], float)
        elbow = np.stack([np.interp(t, truth["t"], truth[f"elbow_{a}"]) for a in "xyz"], -1)
        uv = np.asarray(project(camera, jnp.asarray(elbow)), float)
        uv = uv + rng.normal(scale=self.synthetic_noise_px, size=uv.shape)
        return {"camera": {"elbow_u": uv[:, 0], "elbow_v": uv[:, 1]}}


def main(out_dir: str = "elbow-marker-demo", seconds: float = 6.0, seed: int = 1) -> dict:
    """Each filter mode on a simulated abduction with and without the marker: mean elbow and wrist
    errors (cm); then ekf with the marker through ``replay_many`` beside ``replay``."""
    import dataclasses
    from pathlib import Path

    import estimator
    from estimator.fusion.synthesis import add_sensor_columns
    from estimator.many import replay_many
    from estimator.modes import get_mode
    from estimator.modes.filters import IDEAL_ARM
    from estimator.replay import replay
    from sensors.session import read_session
    from sensors.simulate import IDEAL_ARM as IDEAL_ARM_TRAITS
    from sensors.simulate import simulate, write_simulation

    estimator.configure()
    sim = simulate(seconds=seconds, seed=seed, exercise="abduction", video=False, **IDEAL_ARM_TRAITS)
    folder = write_simulation(sim, Path(out_dir))
    add_sensor_columns(folder, [ElbowMarker()], seed=seed, camera=sim.camera_true)
    session = read_session(folder)
    errors = {}
    for name in ("ekf", "ukf", "rts", "batch"):
        base = get_mode(name, **IDEAL_ARM)  # the simulator's arm is the ideal 4-DOF one
        marked = dataclasses.replace(base, extra_sensors=(ElbowMarker(),))
        (without, with_marker) = (replay(session, mode).metrics for mode in (base, marked))
        errors[name] = (without, with_marker)
        (e1, w1), (e0, w0) = ((m["elbow"]["mean_cm"], m["wrist"]["mean_cm"]) for m in (with_marker, without))
        print(
            f"{name}: elbow {e1:.3f} cm, wrist {w1:.3f} cm with the elbow marker;"
            f" without: elbow {e0:.3f} cm, wrist {w0:.3f} cm"
        )
    marked = dataclasses.replace(get_mode("ekf", **IDEAL_ARM), extra_sensors=(ElbowMarker(),))
    one = replay(session, marked).result.wrist
    many = replay_many([session, session], marked)
    gap = max(float(np.nanmax(np.abs(np.asarray(r[0].result.wrist) - np.asarray(one)))) for r in many)
    print(f"replay_many (vectorised, 2 sessions): largest wrist difference from replay {gap:.2e} m")
    return errors


if __name__ == "__main__":
    main(*sys.argv[1:2])
