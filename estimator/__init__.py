"""Inference for armtrack: fusion modes (``geometric``; filters and smoothers plug into the same
registry), replays, metrics; the applications (command line, live fusion, benchmarks, plots) are
in ``estimator.app``.

Importing it changes no process-wide state. Programs call :func:`configure` once, before their
first JAX computation, for the XLA settings the command line uses (``estimator.runtime``: on
jaxlib 0.10 they avoid a miscompiled small batched product and a slower kernel path)."""

from . import batch as batch  # registers "batch"
from . import filters as filters  # registers "ekf", "ukf", "rts"
from . import geometric as geometric  # registers the "geometric" mode
from .inputs import FusionInputs as FusionInputs
from .inputs import prepare as prepare
from .modes import FusionMode as FusionMode
from .modes import available_modes as available_modes
from .modes import get_mode as get_mode
from .modes import register_mode as register_mode
from .replay import Replay as Replay
from .replay import replay as replay
from .results import FusionResult as FusionResult
from .runtime import configure_xla

configure = configure_xla  # the application entry points' XLA settings (estimator.runtime)
