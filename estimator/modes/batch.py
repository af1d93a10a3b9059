"""The ``batch`` mode: the maximum a posteriori trajectory of a whole session
(:mod:`estimator.core.batch`) on the arm filters' system, started from their RTS smoother."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

from estimator.core.batch import MapProblem, map_problem, solve_map
from estimator.core.kalman import EKF
from estimator.fusion.inputs import FusionInputs, jax_tree_astype
from estimator.modes import ModeParameterError, Parameter, choose, register_mode
from estimator.modes.filters import (
    ARM_PARAMETERS,
    WRIST,
    ArmFilterMode,
    SmootherRun,
    branch_diagnostics,
    camera_frame_result,
    initial_state,
    model_variance,
    real_arm_camera,
    smooth_session,
)
from estimator.modes.results import FusionResult
from models.measurements import AbstractCameraMeasurement, WristPixel
from models.noise import Cauchy, Huber, Isotropic, Robust

ROBUST_LOSSES = {"cauchy": Cauchy, "huber": Huber}


def _robust_loss(name, mode):
    cls = choose("robust_loss", name, ROBUST_LOSSES)
    old = mode.camera.noise
    if not isinstance(old, Robust):
        raise ModeParameterError("the camera noise is not robust")
    return cls(old.loss.threshold)


def _loss_name(loss):
    return next(k for k, cls in ROBUST_LOSSES.items() if isinstance(loss, cls))


@register_mode
@dataclass(frozen=True)
class BatchMode(ArmFilterMode):
    """Maximum a posteriori trajectory of the whole session (offline), started from the EKF and RTS
    smoother on the same models. The camera noise is robust by default (Cauchy at 3 standard
    deviations); ``robust_loss``/``robust_threshold`` change it."""

    name: ClassVar[str] = "batch"
    vectorised: ClassVar[bool] = False  # one session at a time in replay_many
    PARAMETERS: ClassVar = {
        **ARM_PARAMETERS,
        "max_steps": Parameter("max_steps"),
        "rtol": Parameter("rtol"),
        "atol": Parameter("atol"),
        "robust_loss": Parameter("camera", lambda c: c.noise.loss, _robust_loss, _loss_name, "cauchy, huber"),
        "robust_threshold": Parameter("camera", lambda c: c.noise.loss.threshold, doc="standard deviations"),
    }
    camera: AbstractCameraMeasurement = real_arm_camera(WristPixel(noise=Robust(Cauchy(3.0), Isotropic(1.5))))
    max_steps: int = 50
    rtol: float = 1e-3  # optimistix's Cauchy termination: every state moves less than
    atol: float = 1e-5  # atol + rtol |δ| (rad, m, rad/s) and every residual less than atol + rtol |r|

    def __post_init__(self):
        super().__post_init__()
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be at least 1, got {self.max_steps}")

    def filter_algorithm(self):
        return EKF()

    def problem(self, inputs: FusionInputs, bucket: bool = True) -> tuple[SmootherRun, MapProblem]:
        """The RTS start and the least-squares problem, on the events padded to their bucket length
        as the filters' are (``bucket``; the padded states change nothing at the real events,
        :func:`estimator.core.batch.map_problem`), so that sessions of lengths in one bucket share
        the compiled programs."""
        inputs = self.arm_inputs(inputs)
        r = smooth_session(self, inputs, bucket)
        start = initial_state(inputs, r.run.system, self)
        x0, P0, t0 = start.mean, start.covariance, start.time
        sm = r.smoothed
        system = self._learnt_noise(r.run)
        means, covs = sm.smoothed_means, sm.smoothed_covariances
        problem = map_problem(system, r.run.events, x0, P0, t0, means, covs, r.run.n_events)
        return r, problem

    def _learnt_noise(self, run):
        """The run's system, its camera noise scaled by the median of the scale the filter learnt
        over the camera frames (``noise_adaptation``; else the system as it is)."""
        if not self.camera.adaptation.enabled or len(run.camera_index) == 0:
            return run.system
        scales = np.asarray(run.filtered.noise_scale)  # on the host: no program per frame count
        scale = jax.device_put(np.asarray(np.median(scales[run.camera_index]), scales.dtype))
        wrist = run.system.kind(WRIST)
        return eqx.tree_at(
            lambda s: s.measurements[wrist].noise,
            run.system,
            run.system.measurements[wrist].noise.scaled(scale),
        )

    def estimate(self, inputs: FusionInputs) -> FusionResult:
        with jax.enable_x64(True):
            return self._run64(jax_tree_astype(self.arm_inputs(inputs), jnp.float64))

    def _run64(self, inputs: FusionInputs) -> FusionResult:
        start, problem = self.problem(inputs)
        sol = solve_map(problem, self.rtol, self.atol, self.max_steps)
        f = start.run
        diagnostics = {**self.diagnostics(f.filtered, f.camera_index), **branch_diagnostics(f)}
        diagnostics["batch_status"] = (
            "successful" if sol.result == optx.RESULTS.successful else str(optx.RESULTS[sol.result]).strip()
        )
        diagnostics["batch_steps"] = int(sol.steps)
        diagnostics["batch_cost"] = float(sol.cost)
        return camera_frame_result(
            inputs,
            f.system,
            sol.means,
            sol.covariances,
            f.camera_index,
            diagnostics,
            model_variance(self, f.system),
        )
