"""The armtrack models as filterpy callables (``fx``, ``F``, ``Q``, ``hx``, ``HJacobian``, residuals).

filterpy works on plain vectors: a state is offered in its space's vector coordinates
(``space.to_vector``: the blocks in order, a rotation block as its rotation vector). filterpy's
additive update ``x + K y`` then acts on the rotation vector directly (not the error-state form of
``estimator.core.kalman``), which agrees with it to first order and is what a filterpy user can run.
Jacobians come from ``jax.jacfwd``; the measurement noise ``R`` is the model's noise object's
covariance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from models import so3

__all__ = ["FilterpyModel", "filterpy_callables", "filterpy_arm_ekf"]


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


def _np(f):
    f = jax.jit(f)
    return lambda *a: np.asarray(f(*(jnp.asarray(v) for v in a)), float)


def filterpy_callables(system, model) -> FilterpyModel:
    """Callables for ``system`` and one of its measurement models (with a state-independent noise:
    ``R`` is ``model.noise.covariance``).

    Rotation-valued measurements (the IMU) appear to filterpy as rotation vectors; their residual is
    the rotation-vector difference on the branch nearest the prediction."""
    space, process = system.space, system.process
    to_state, to_vec = space.from_vector, space.to_vector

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
        np.asarray(model.noise.covariance(model.dim, jnp.zeros(()).dtype), float),
        _np(residual_z),
    )


def filterpy_arm_ekf(inputs, mode):
    """filterpy's ExtendedKalmanFilter over one prepared session with the arm filter's models (no
    gating, no constraints: filterpy has neither). Returns a callable that runs the whole session
    and returns the wrist (m, frame S) after every camera update; ``.n_events`` is its length."""
    from filterpy.kalman import ExtendedKalmanFilter

    from estimator.modes.filters import arm_system, initial_state, session_events
    from models.arm import wrist_of

    system = arm_system(inputs, mode)
    events, _ = session_events(inputs, mode)
    if system.names != ("orientation", "wrist"):
        raise ValueError(
            f"the filterpy EKF runs the orientation and the wrist only, not {', '.join(system.names)}"
        )
    imu_kind, camera_kind = system.kind("orientation"), system.kind("wrist")
    imu_model, cam_model = system.measurements[imu_kind], system.measurements[camera_kind]
    fp_imu = filterpy_callables(system, imu_model)
    fp_cam = filterpy_callables(system, cam_model)
    kinds, ts = np.asarray(events.kind), np.asarray(events.t)
    z_imu = np.asarray(so3.log(events.z[imu_kind]))
    z_cam = np.asarray(events.z[camera_kind])
    start = initial_state(inputs, system, mode)
    x0, P0, t0 = start.mean, start.covariance, start.time
    wrist = jax.jit(lambda x: wrist_of(system.space.from_vector(x), inputs.geometry))

    def run():
        ekf = ExtendedKalmanFilter(system.space.dim, 2)
        ekf.x, ekf.P, t_prev = np.asarray(system.space.to_vector(x0)), np.asarray(P0), float(t0)
        wrists = []
        for k in range(len(ts)):
            dt = ts[k] - t_prev
            ekf.F, ekf.Q = fp_imu.F(ekf.x, dt), fp_imu.Q(dt)
            ekf.x = fp_imu.fx(ekf.x, dt)
            ekf.P = ekf.F @ ekf.P @ ekf.F.T + ekf.Q
            if kinds[k] == camera_kind:
                ekf.update(z_cam[k], fp_cam.HJacobian, fp_cam.hx, R=fp_cam.R)
                wrists.append(np.asarray(wrist(jnp.asarray(ekf.x))))
            else:
                ekf.update(z_imu[k], fp_imu.HJacobian, fp_imu.hx, R=fp_imu.R, residual=fp_imu.residual_z)
            t_prev = ts[k]
        return np.array(wrists)

    run.n_events = len(ts)
    return run
