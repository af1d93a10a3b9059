"""Learning a filter's noise parameters by maximum likelihood.

The objective is the filter's log-likelihood of the measurements (summed over one or many sessions,
per event), a differentiable function of the noise parameters through the ``lax.scan`` filter;
parameters are optimised as logarithms (so they stay positive) with optimistix's BFGS, gradients by
``jax.grad``. Gating is switched off while tuning (its accept/reject decisions would make the
objective jump); the tuned parameters are then used with the mode's usual gate.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import jax.numpy as jnp
import optimistix as optx

from estimator.fusion.inputs import prepare
from estimator.many import shared_schedule, stack_jobs, stack_systems, vmapped_filter
from estimator.modes import FusionMode, ModeParameterError, get_mode
from estimator.modes.filters import ArmFilterMode, arm_system
from sensors.session import Session

__all__ = ["TUNABLE", "TuneResult", "tune", "tune_objective"]

# the settings of ARM_PARAMETERS that are positive model values (noise levels, spectral densities)
TUNABLE = ("imu_noise_deg", "pixel_noise_px", "q_rotation", "q_flexion", "q_heading")


@dataclass
class TuneResult:
    params: dict  # learned values, in the mode's units
    initial: dict
    log_likelihood_per_event: float
    initial_log_likelihood_per_event: float
    steps: int
    converged: bool
    message: str  # "converged", or why not in plain words


def tune_objective(
    sessions: Sequence[Session], mode: ArmFilterMode, names: Sequence[str], dtype=None
) -> tuple[Callable, jnp.ndarray]:
    """The negative log-likelihood per event of ``sessions`` as a function of the logarithms of the
    settings ``names`` (``mode.PARAMETERS`` names, in their units), with the gate off, and the
    starting point (the mode's own values). Differentiable (``jax.grad``)."""
    unknown = [n for n in names if n not in TUNABLE]
    if unknown:
        raise ModeParameterError(f"cannot tune {', '.join(unknown)}; tunable: {', '.join(TUNABLE)}")
    mode = dataclasses.replace(mode, gate_probability=1.0)
    filt = mode.filter_algorithm()
    inputs = [prepare(s, dtype) for s in sessions]
    st = stack_jobs([(inp, mode) for inp in inputs])
    _, ev, x0, P0, t0 = st.system, st.events, st.x0, st.P0, st.t0
    n_events = sum(int(inp.imu_t.shape[0] + inp.cam_t.shape[0]) for inp in inputs)
    shared = shared_schedule(ev)
    table = type(mode).PARAMETERS
    dtype = ev.t.dtype

    def loss(log_values, _=None):
        m = mode
        for k, name in enumerate(names):
            m = table[name].set(m, jnp.exp(log_values[k]))
        systems = stack_systems([arm_system(inp, m) for inp in inputs], dtype)
        res = vmapped_filter(filt, systems, ev, x0, P0, t0, shared, keep_predicted=False)
        return -jnp.sum(res.log_likelihood) / n_events

    start = jnp.log(jnp.asarray([float(table[n].get(mode)) for n in names], dtype))
    return loss, start


def _plain_result(result, steps: int, max_steps: int) -> str:
    """Why the optimiser stopped short, in plain words (optimistix's own message in brackets)."""
    if result == optx.RESULTS.max_steps_reached:
        return (
            f"stopped after the {max_steps} steps allowed without converging; give more (--max-steps) "
            "or learn fewer settings (--names)"
        )
    detail = str(optx.RESULTS[result]).strip().splitlines()
    detail = f" (optimiser: {detail[0]})" if detail else ""
    if result == optx.RESULTS.nonfinite:
        return (
            f"the likelihood became infinite or undefined after {steps} steps: a setting ran towards 0 or "
            f"infinity; start from other values (--params){detail}"
        )
    return f"the optimiser stopped after {steps} steps without converging{detail}"


def tune(
    sessions: Sequence[Session],
    mode: FusionMode | str = "ekf",
    names: Sequence[str] = ("imu_noise_deg", "pixel_noise_px", "q_rotation", "q_flexion"),
    max_steps: int = 60,
    dtype=None,
) -> TuneResult:
    """Maximise the log-likelihood of ``sessions`` over the settings ``names`` of a filter mode."""
    mode = get_mode(mode) if isinstance(mode, str) else mode
    if not isinstance(mode, ArmFilterMode) or not mode.vectorised:
        raise ModeParameterError(f"mode {mode.name!r} has no likelihood to tune; use ekf, ukf or rts")
    if mode.branches != 1:
        raise ModeParameterError(
            "tune learns the one-branch filter's noise (branches=1); use its values with 2"
        )
    loss, y0 = tune_objective(sessions, mode, names, dtype)
    solver = optx.BFGS(rtol=1e-5, atol=1e-5)
    sol = optx.minimise(loss, solver, y0, max_steps=max_steps, throw=False)
    learned = {name: float(jnp.exp(sol.value[k])) for k, name in enumerate(names)}
    final = float(loss(sol.value))
    converged = bool(sol.result == optx.RESULTS.successful)
    steps = int(sol.stats["num_steps"])
    message = "converged" if converged else _plain_result(sol.result, steps, max_steps)
    initial = {name: float(jnp.exp(y0[k])) for k, name in enumerate(names)}
    return TuneResult(learned, initial, -final, -float(loss(y0)), steps, converged, message)
