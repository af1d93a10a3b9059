"""Learning a filter's noise parameters by maximum likelihood.

The objective is the filter's log-likelihood of the measurements (summed over one or many sessions,
per event), a differentiable function of the noise parameters through the ``lax.scan`` filter;
parameters are optimised as logarithms (so they stay positive) with optimistix's BFGS, gradients by
``jax.grad``. Gating is switched off while tuning (its accept/reject decisions would make the
objective jump); the tuned parameters are then used with the mode's usual gate.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import equinox as eqx
import jax.numpy as jnp
import optimistix as optx

from sensors.session import Session

from .filters import ArmFilterMode
from .inputs import prepare
from .many import shared_schedule, stack_jobs, vmapped_filter
from .modes import FusionMode, ModeParameterError, get_mode

__all__ = ["TUNABLE", "TuneResult", "tune"]

# parameter name -> where it lives in the System, and the conversion from the parameter's unit
TUNABLE = {
    "imu_noise_deg": (lambda s: s.measurements[0].sigma, lambda v: v * (math.pi / 180.0)),
    "pixel_noise_px": (lambda s: s.measurements[1].sigma_px, lambda v: v),
    "q_rotation": (lambda s: s.process.q_rotation, lambda v: v),
    "q_flexion": (lambda s: s.process.q_flexion, lambda v: v),
}


@dataclass
class TuneResult:
    params: dict  # learned values, in the mode's units
    initial: dict
    log_likelihood_per_event: float
    initial_log_likelihood_per_event: float
    steps: int
    converged: bool
    message: str


def tune(
    sessions: Sequence[Session],
    mode: FusionMode | str = "ekf",
    names: Sequence[str] = ("imu_noise_deg", "pixel_noise_px", "q_rotation", "q_flexion"),
    max_steps: int = 60,
    dtype=None,
) -> TuneResult:
    """Maximise the log-likelihood of ``sessions`` over the parameters ``names`` of a filter mode."""
    mode = get_mode(mode) if isinstance(mode, str) else mode
    if not isinstance(mode, ArmFilterMode):
        raise ModeParameterError(f"mode {mode.name!r} has no likelihood to tune; use ekf, ukf or rts")
    unknown = [n for n in names if n not in TUNABLE]
    if unknown:
        raise ModeParameterError(f"cannot tune {', '.join(unknown)}; tunable: {', '.join(TUNABLE)}")
    mode = dataclasses.replace(mode, gate_probability=1.0)
    filt = mode.filter_algorithm()
    inputs = [prepare(s, dtype) for s in sessions]
    _, _, sys0, ev, x0, P0, t0 = stack_jobs([(inp, mode) for inp in inputs])
    n_events = sum(int(inp.imu_t.shape[0] + inp.cam_t.shape[0]) for inp in inputs)

    def with_params(log_values):
        sys = sys0
        for k, name in enumerate(names):
            where, convert = TUNABLE[name]
            value = convert(jnp.exp(log_values[k]))
            sys = eqx.tree_at(where, sys, jnp.broadcast_to(value, (len(inputs),)))
        return sys

    shared = shared_schedule(ev)

    def loss(log_values, _):
        sys = with_params(log_values)
        res = vmapped_filter(filt, sys, ev, x0, P0, t0, shared, keep_predicted=False)
        return -jnp.sum(res.log_likelihood) / n_events

    initial = {name: float(getattr(mode, name)) for name in names}
    y0 = jnp.log(jnp.asarray([initial[n] for n in names], ev.t.dtype))
    solver = optx.BFGS(rtol=1e-5, atol=1e-5)
    sol = optx.minimise(loss, solver, y0, max_steps=max_steps, throw=False)
    learned = {name: float(jnp.exp(sol.value[k])) for k, name in enumerate(names)}
    final = float(loss(sol.value, None))
    converged = bool(sol.result == optx.RESULTS.successful)
    message = "converged" if converged else str(optx.RESULTS[sol.result]).strip() or "not converged"
    steps = int(sol.stats["num_steps"])
    start = float(loss(y0, None))
    return TuneResult(learned, initial, -final, -start, steps, converged, message)
