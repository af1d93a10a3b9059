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
Prints, per mode, the mean elbow and wrist errors with the shoulder target and with the plain
4-DOF model on the same session.

python examples/custom_measurement.py [OUT_DIR]
"""

import math
import sys
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from estimator import configure, get_mode, prepare, replay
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


def shoulder_system(inputs, mode) -> System:
    """The mode's arm system with the shoulder block, its random walk and the shoulder target."""
    arm = arm_system(inputs, mode)
    space = StateSpace((*arm.space.blocks, VectorBlock(SHOULDER_POSITION, 3)), arm.space.constraints)
    # the shoulder girdle mostly lifts: a faster random walk along S's vertical (m²/s per axis); the
    # camera sees the target's depth poorly, so a loose walk along the other axes would wander
    process = JointProcess((arm.process, RandomWalk(SHOULDER_POSITION, q=(1e-5, 1e-5, 2e-3))))
    return System(space, process, (*arm.measurements, ShoulderPixel(camera=inputs.camera)))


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

    errors = {}
    with jax.enable_x64(True):  # the batch solve wants float64; the filters are fine in either
        inputs = prepare(session, jnp.float64)
        mode = get_mode("rts")
        system = shoulder_system(inputs, mode)
        K = np.asarray(inputs.camera.K)
        streams = [
            Stream(inputs.imu_t, inputs.imu_R, np.eye(3)),
            Stream(inputs.cam_t, np.nan_to_num(np.asarray(inputs.cam_uv)), K[:2, 2], inputs.cam_valid),
            Stream(cam_t, shoulder_uv, K[:2, 2]),
        ]
        events, (_, cam_index, _) = merge_streams(streams, jnp.float64)
        x0, P0, t0 = initial_state(inputs, system, mode)
        block = system.space.index(SHOULDER_POSITION)
        P0 = P0.at[block, block].set(jnp.eye(3) * 0.03**2)  # the shoulder starts within ~3 cm

        res = run_filter(EKF(), system, events, x0, P0, t0)
        sm = rts_smoother(EKF(), system, events, res)
        sol = map_trajectory(system, events, x0, P0, t0)
        estimates = {"ekf": res.filtered_means, "rts": sm.smoothed_means, "batch": sol.means}

        t_el = np.asarray(inputs.cam_t)
        true_elbow = np.stack([np.interp(t_el, truth["t"], truth[f"elbow_{a}"]) for a in "xyz"], -1)
        true_wrist = np.stack([np.interp(t_el, truth["t"], truth[f"wrist_{a}"]) for a in "xyz"], -1)
        geom = inputs.geometry
        for name, means in estimates.items():
            at_frames = jax.tree_util.tree_map(lambda a: a[cam_index], means)
            elbow = np.asarray(jax.vmap(lambda x: elbow_of(x, geom))(at_frames))
            wrist = np.asarray(jax.vmap(lambda x: wrist_of(x, geom))(at_frames))
            e_el = 100 * np.linalg.norm(elbow - true_elbow, axis=1).mean()
            e_wr = 100 * np.linalg.norm(wrist - true_wrist, axis=1).mean()
            errors[name] = (e_el, e_wr)
    print(f"shoulder moves by up to {100 * np.linalg.norm(shoulder_true, axis=1).max():.1f} cm")
    for name, (e_el, e_wr) in errors.items():
        base = replay(session, name).metrics
        print(
            f"{name:>5}: elbow {e_el:.2f} cm, wrist {e_wr:.2f} cm with the shoulder target; "
            f"4-DOF: elbow {base['elbow']['mean_cm']:.2f} cm, wrist {base['wrist']['mean_cm']:.2f} cm"
        )
    return errors


if __name__ == "__main__":
    main()
    if len(sys.argv) > 1:
        print(f"(no files written; {sys.argv[1]} unused)")
