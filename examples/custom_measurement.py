"""A new measurement model and a new state block, run through ekf, rts and batch without touching
the library: a second colour target on the shoulder, seen by the same camera, lets the filters
follow a shoulder that moves (the 4-DOF model assumes it fixed).

What it adds, all in this file:
- a state block ``shoulder_position`` (m, frame S) that random-walks (``models.dynamics.RandomWalk``);
  the arm's kinematics (``models.arm.elbow_of``/``wrist_of``) put the arm on it, so the IMU and
  wrist models need no change;
- ``ShoulderPixel``, the measurement model of the shoulder target's pixel (2-D, px): the residual
  ``z - project(shoulder)`` and its noise object; nothing else.

The session is simulated with a shoulder girdle that lifts by 6 cm per 90 degrees of elevation (an
abduction exercise); the shoulder target's pixels are the projected true shoulder plus 2 px noise.
Prints, per mode, the mean elbow and wrist errors with the shoulder target and without it (the
4-DOF model: the same system with the shoulder held at the origin) on the same session.

The library itself now has the free shoulder built the same way (``shoulder=free``:
``models.measurements.ShoulderPixel``, a held shoulder motion and the accelerometer; the README's
"A moving shoulder"); this file stays what it was written for: a model added from outside.

python examples/custom_measurement.py [OUT_DIR]
"""

import math
import sys
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from estimator import configure, get_mode, prepare
from estimator.batch import map_trajectory
from estimator.filters import arm_system, initial_state
from estimator.kalman import EKF, Stream, System, merge_streams, run_filter
from estimator.smoother import rts_smoother
from models.arm import elbow_of, shoulder_of, wrist_of
from models.camera import PinholeCamera, project
from models.dynamics import JointProcess, RandomWalk
from models.measurements import AbstractMeasurement, Prepared
from models.noise import AbstractNoise, Isotropic
from models.state import SHOULDER_POSITION, StateSpace, VectorBlock
from sensors.simulate import simulate


class ShoulderPixel(AbstractMeasurement):
    """The shoulder target's pixel: ``h(x) = project(camera, shoulder(x))`` (px)."""

    rotation_valued: ClassVar[bool] = False
    camera: PinholeCamera
    noise: AbstractNoise = Isotropic(2.0)
    gate: float = math.inf
    dim: int = eqx.field(static=True, default=2)

    def predict(self, space, x):
        return project(self.camera, shoulder_of(x))

    def difference(self, z, z_hat):
        return z - z_hat

    def prepare(self, space, x, P, z):
        return Prepared(z, self.noise, jnp.asarray(True))


def shoulder_system(inputs, mode, q) -> System:
    """The mode's arm system with the shoulder block, its random walk (``q``: m²/s per axis) and
    the shoulder target."""
    arm = arm_system(inputs, mode)
    space = StateSpace((*arm.space.blocks, VectorBlock(SHOULDER_POSITION, 3)), arm.space.constraints)
    process = JointProcess((arm.process, RandomWalk(SHOULDER_POSITION, q=q)))
    return System(space, process, (*arm.measurements, ShoulderPixel(camera=inputs.camera)))


def fuse(system, events, x0, P0, t0):
    """The same system through the filter, the RTS smoother and the batch MAP solver."""
    res = run_filter(EKF(), system, events, x0, P0, t0)
    sm = rts_smoother(EKF(), system, events, res)
    sol = map_trajectory(system, events, x0, P0, t0)
    return {"ekf": res.filtered_means, "rts": sm.smoothed_means, "batch": sol.means}


def mean_errors_cm(means, index, geom, t, truth):
    at_frames = jax.tree_util.tree_map(lambda a: a[index], means)
    out = []
    for joint, position in (("elbow", elbow_of), ("wrist", wrist_of)):
        est = np.asarray(jax.vmap(lambda x, p=position: p(x, geom))(at_frames))
        true = np.stack([np.interp(t, truth["t"], truth[f"{joint}_{a}"]) for a in "xyz"], -1)
        out.append(100 * np.linalg.norm(est - true, axis=1).mean())
    return tuple(out)


def main(seconds=6.0, seed=3):
    configure()
    sim = simulate(seconds=seconds, seed=seed, exercise="abduction", video=False, shoulder_motion_m=0.06)
    session = sim.session
    truth = session.truth
    rng = np.random.default_rng(seed)
    cam_t = np.asarray(session.camera["t"])
    shoulder_true = np.stack([np.interp(cam_t, truth["t"], truth[f"shoulder_{a}"]) for a in "xyz"], -1)
    shoulder_uv = np.asarray(project(sim.camera_true, jnp.asarray(shoulder_true)))
    shoulder_uv = shoulder_uv + rng.normal(scale=2.0, size=shoulder_uv.shape)

    with jax.enable_x64(True):  # the batch solve wants float64; the filters are fine in either
        inputs = prepare(session, jnp.float64)
        mode = get_mode("rts")
        K = np.asarray(inputs.camera.K)
        imu = Stream(inputs.imu_t, inputs.imu_R, np.eye(3))
        wrist = Stream(inputs.cam_t, np.nan_to_num(np.asarray(inputs.cam_uv)), K[:2, 2], inputs.cam_valid)
        errors = {}
        # with the target: the shoulder girdle mostly lifts, so its random walk is fast along S's
        # vertical; the camera sees the target's depth poorly, so a loose walk there would wander.
        # without it (the 4-DOF reference): the same programs with the shoulder held at the origin
        # (its target masked, no walk, a 0.1 mm prior), so nothing is compiled twice.
        for label, seen, q, prior_m in (
            ("target", True, (1e-5, 1e-5, 2e-3), 0.03),
            ("4-DOF", False, (1e-12, 1e-12, 1e-12), 1e-4),
        ):
            system = shoulder_system(inputs, mode, jnp.asarray(q))
            target = Stream(cam_t, shoulder_uv, K[:2, 2], np.full(len(cam_t), seen))
            events, (_, cam_index, _) = merge_streams([imu, wrist, target], jnp.float64)
            start = initial_state(inputs, system, mode)
            x0, P0, t0 = start.mean, start.covariance, start.time
            block = system.space.index(SHOULDER_POSITION)
            P0 = P0.at[block, block].set(jnp.eye(3) * prior_m**2)
            for name, means in fuse(system, events, x0, P0, t0).items():
                errors[name, label] = mean_errors_cm(
                    means, cam_index, inputs.geometry, np.asarray(inputs.cam_t), truth
                )
    print(f"shoulder moves by up to {100 * np.linalg.norm(shoulder_true, axis=1).max():.1f} cm")
    for name in ("ekf", "rts", "batch"):
        (e_el, e_wr), (b_el, b_wr) = errors[name, "target"], errors[name, "4-DOF"]
        print(
            f"{name:>5}: elbow {e_el:.2f} cm, wrist {e_wr:.2f} cm with the shoulder target; "
            f"4-DOF: elbow {b_el:.2f} cm, wrist {b_wr:.2f} cm"
        )
    return errors


if __name__ == "__main__":
    main()
    if len(sys.argv) > 1:
        print(f"(no files written; {sys.argv[1]} unused)")
