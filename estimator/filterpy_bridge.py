"""The armtrack models as filterpy callables (``fx``, ``F``, ``Q``, ``hx``, ``HJacobian``, residuals).

filterpy works on plain vectors. Euclidean systems map one to one. The arm state is offered as the
vector ``[rotation vector of R (3), v]``: filterpy's additive update ``x + K y`` then acts on the
rotation vector directly (not the error-state form of ``estimator.kalman``), which agrees with it to
first order and is what a filterpy user can run. Jacobians come from ``jax.jacfwd``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from models import so3
from models.state import ArmState, EuclideanSpace

__all__ = ["FilterpyModel", "filterpy_callables", "filterpy_arm_ekf", "arm_to_vector", "arm_from_vector"]


@dataclass
class FilterpyModel:
    """Callables for ``filterpy.kalman.ExtendedKalmanFilter`` / ``UnscentedKalmanFilter``, for one
    measurement model. All take and return numpy arrays."""

    fx: Any  # fx(x, dt) -> x
    F: Any  # F(x, dt) = ∂fx/∂x
    Q: Any  # Q(dt)
    hx: Any  # hx(x) -> z (vector form)
    HJacobian: Any  # HJacobian(x) = ∂hx/∂x
    R: np.ndarray
    residual_z: Any  # residual_z(z, z_hat) on the measurement's manifold


def arm_to_vector(x: ArmState) -> jax.Array:
    return jnp.concatenate([so3.log(x.R), x.v])


def arm_from_vector(x) -> ArmState:
    return ArmState(so3.exp(x[:3]), x[3:])


def _np(f):
    f = jax.jit(f)
    return lambda *a: np.asarray(f(*(jnp.asarray(v) for v in a)), float)


def filterpy_callables(system, model, measurement_noise: np.ndarray) -> FilterpyModel:
    """Callables for ``system`` (Euclidean or arm) and one of its measurement models.

    Rotation-valued measurements (the IMU) appear to filterpy as rotation vectors; their residual is
    the rotation-vector difference on the branch nearest the prediction."""
    space, process = system.space, system.process
    arm = not isinstance(space, EuclideanSpace)
    to_state = arm_from_vector if arm else (lambda x: x)
    to_vec = arm_to_vector if arm else (lambda x: x)

    def fx(x, dt):
        return to_vec(process.predict(space, to_state(x), dt))

    rotation_valued = model.rotation_valued

    def hx(x):
        z = model.predict(space, to_state(x))
        return so3.log(z) if rotation_valued else z

    def residual_z(a, b):
        if rotation_valued:
            # Rotation vectors a and a - 2π â are the same rotation: take the one nearest b, so that
            # the residual is in the coordinates HJacobian differentiates (plain rotation vectors).
            n = jnp.linalg.norm(a)
            alt = a - 2 * jnp.pi * a / jnp.where(n > 0, n, 1.0)
            return jnp.where(jnp.linalg.norm(alt - b) < jnp.linalg.norm(a - b), alt, a) - b
        return model.difference(a, b)

    return FilterpyModel(
        _np(fx),
        _np(jax.jacfwd(fx)),
        _np(lambda dt: process.noise(space, dt)),
        _np(hx),
        _np(jax.jacfwd(hx)),
        np.asarray(measurement_noise, float),
        _np(residual_z),
    )


def filterpy_arm_ekf(inputs, mode):
    """filterpy's ExtendedKalmanFilter over one prepared session with the arm filter's models (no
    gating, no constraints: filterpy has neither). Returns a callable that runs the whole session
    and returns the wrist (m, frame S) after every camera update; ``.n_events`` is its length."""
    from filterpy.kalman import ExtendedKalmanFilter

    from .filters import CAMERA, arm_system, initial_state, session_events

    system = arm_system(inputs, mode)
    events, _ = session_events(inputs)
    imu_model, cam_model = system.measurements
    fp_imu = filterpy_callables(system, imu_model, np.eye(3) * float(imu_model.sigma) ** 2)
    fp_cam = filterpy_callables(system, cam_model, np.eye(2) * float(cam_model.sigma_px) ** 2)
    kinds, ts = np.asarray(events.kind), np.asarray(events.t)
    z_imu = np.asarray(so3.log(events.z[0]))
    z_cam = np.asarray(events.z[1])
    x0, P0, t0 = initial_state(inputs, system, mode)
    wrist = jax.jit(lambda x: system.space.wrist(arm_from_vector(x)))

    def run():
        ekf = ExtendedKalmanFilter(system.space.dim, 2)
        ekf.x, ekf.P, t_prev = np.asarray(arm_to_vector(x0)), np.asarray(P0), float(t0)
        wrists = []
        for k in range(len(ts)):
            dt = ts[k] - t_prev
            ekf.F, ekf.Q = fp_imu.F(ekf.x, dt), fp_imu.Q(dt)
            ekf.x = fp_imu.fx(ekf.x, dt)
            ekf.P = ekf.F @ ekf.P @ ekf.F.T + ekf.Q
            if kinds[k] == CAMERA:
                ekf.update(z_cam[k], fp_cam.HJacobian, fp_cam.hx, R=fp_cam.R)
                wrists.append(np.asarray(wrist(jnp.asarray(ekf.x))))
            else:
                ekf.update(z_imu[k], fp_imu.HJacobian, fp_imu.hx, R=fp_imu.R, residual=fp_imu.residual_z)
            t_prev = ts[k]
        return np.array(wrists)

    run.n_events = len(ts)
    return run
