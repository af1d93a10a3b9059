"""Inference for armtrack: fusion modes (``geometric``; filters and smoothers plug into the same
registry), replays, metrics, plots and the ``armtrack`` command line."""

from .runtime import configure_xla as _configure_xla

_configure_xla()  # before any JAX computation: see estimator.runtime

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
