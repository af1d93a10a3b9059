"""Inference for armtrack: fusion modes (``geometric``; filters and smoothers plug into the same
registry), replays, metrics; the applications (command line, live fusion, benchmarks, plots) are
in ``estimator.app``.

Importing it changes no process-wide state, and imports no JAX: the modes' modules load when a
mode is first asked for (``get_mode``, ``replay``) or a name below is first used, so the command
line answers ``--help`` and bad input without the JAX start-up. Programs call :func:`configure`
once, before their first JAX computation, for the XLA settings the command line uses
(``estimator.app.runtime``: on jaxlib 0.10 they avoid a miscompiled small batched product and a slower
kernel path), and may opt in to the persistent compilation cache
(:func:`estimator.app.runtime.enable_compilation_cache`)."""

import importlib

from estimator.app.runtime import configure_xla
from estimator.app.runtime import enable_compilation_cache as enable_compilation_cache
from estimator.modes import FusionMode as FusionMode
from estimator.modes import available_modes as available_modes
from estimator.modes import get_mode as get_mode
from estimator.modes import register_mode as register_mode
from estimator.replay import Replay as Replay
from estimator.replay import replay as replay

configure = configure_xla  # the application entry points' XLA settings (estimator.app.runtime)

# name -> (module, attribute or None for the module itself), loaded on first use (PEP 562)
_LAZY = {
    "batch": ("estimator.modes.batch", None),  # registers "batch"
    "filters": ("estimator.modes.filters", None),  # registers "ekf", "ukf", "rts"
    "geometric": ("estimator.modes.geometric", None),  # registers "geometric"
    "FusionInputs": ("estimator.fusion.inputs", "FusionInputs"),
    "prepare": ("estimator.fusion.inputs", "prepare"),
    "FusionResult": ("estimator.modes.results", "FusionResult"),
}

__all__ = [
    "FusionMode",
    "available_modes",
    "get_mode",
    "register_mode",
    "Replay",
    "replay",
    "configure",
    "enable_compilation_cache",
    *_LAZY,
]


def __getattr__(name: str):
    try:
        module, attribute = _LAZY[name]
    except KeyError:
        raise AttributeError(f"module 'estimator' has no attribute {name!r}") from None
    value = importlib.import_module(module)
    return value if attribute is None else getattr(value, attribute)


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
