"""Fusion modes behind one interface, looked up by name (the CLI's ``--mode``).

A mode is a frozen dataclass with a ``name``, whether it is ``probabilistic`` (it then fills the
``*_std`` columns), and ``run(inputs) -> FusionResult``. Registering a new mode makes it available
to ``armtrack replay --mode`` and to ``armtrack demo`` without touching the CLI.

A mode holds model objects (a process model, measurement models with their noise objects, a
sigma-point scheme). Its user-facing settings, in the units people type (``imu_noise_deg``,
``pixel_noise_px``, ...), are one table, ``PARAMETERS``: name -> :class:`Parameter`, a path into
the mode's objects with the unit conversion. That one table serves ``get_mode(name, **params)``,
``--param``/``--params``, ``armtrack sweep`` and ``armtrack tune``.
"""

from __future__ import annotations

import abc
import dataclasses
import importlib
from collections.abc import Mapping
from typing import TYPE_CHECKING, ClassVar

from estimator.errors import ModeParameterError, UnknownModeError
from estimator.settings import Parameter, choose

if TYPE_CHECKING:  # this module stays free of JAX: the command line lists modes before importing it
    from estimator.fusion.inputs import FusionInputs
    from estimator.modes.results import FusionResult

__all__ = [
    "FusionMode",
    "Parameter",
    "field_parameters",
    "choose",
    "register_mode",
    "get_mode",
    "set_default_settings",
    "mode_from_params",
    "available_modes",
    "mode_class",
    "BUILTIN_MODES",
    "RECOMMENDED_MODE",
    "RECOMMENDED_LIVE_MODE",
    "UnknownModeError",
    "ModeParameterError",
]

_REGISTRY: dict[str, type[FusionMode]] = {}

# The built-in modes and the modules that register them, imported on first use (listing the names,
# e.g. for ``armtrack --help``, imports no JAX).
BUILTIN_MODES: dict[str, str] = {
    "geometric": "estimator.modes.geometric",
    "ekf": "estimator.modes.filters",
    "ukf": "estimator.modes.filters",
    "rts": "estimator.modes.filters",
    "batch": "estimator.modes.batch",
}

# What a user gets without choosing (docs/concepts/modes.md, "Which mode"): a recorded session is
# smoothed (rts: each estimate uses the whole recording), a live one filtered (ekf: causal).
RECOMMENDED_MODE = "rts"
RECOMMENDED_LIVE_MODE = "ekf"


def field_parameters(cls) -> dict[str, Parameter]:
    """One :class:`Parameter` per dataclass field of ``cls`` (for modes whose fields are plain
    settings)."""
    return {f.name: Parameter(f.name) for f in dataclasses.fields(cls)}


class FusionMode(abc.ABC):
    """Abstract fusion mode; concrete modes are frozen dataclasses with a ``PARAMETERS`` table."""

    name: ClassVar[str]
    probabilistic: ClassVar[bool] = False
    PARAMETERS: ClassVar[Mapping[str, Parameter]]

    @abc.abstractmethod
    def run(self, inputs: FusionInputs) -> FusionResult:
        """Fuse a prepared session; estimates at the camera frame times."""

    def sensors_to_read(self) -> tuple:
        """Sensors whose streams ``estimator.fusion.inputs.prepare`` reads for this mode beyond the
        standard ones (a mode with a user's sensor: that sensor)."""
        return ()

    def with_params(self, **params) -> FusionMode:
        """A copy with the given user-facing settings (names of ``PARAMETERS``), applied in the
        table's order (so that e.g. ``camera_model`` is set before ``epsilon``)."""
        table = type(self).PARAMETERS
        unknown = sorted(set(params) - set(table))
        if unknown:
            raise ModeParameterError(
                f"mode {self.name!r} has no parameter {', '.join(map(repr, unknown))}; "
                f"it takes: {', '.join(sorted(table)) or 'none'}"
            )
        mode = self
        for key, param in table.items():
            if key in params:
                try:
                    mode = param.set(mode, params[key])
                except ModeParameterError as exc:
                    raise ModeParameterError(f"mode {self.name!r}, {key}: {exc}") from None
                except (TypeError, ValueError) as exc:
                    raise ModeParameterError(f"mode {self.name!r}: {exc}") from None
        return mode

    def parameter_values(self) -> dict:
        """The user-facing settings and their values (``PARAMETERS`` order); a setting that does
        not apply to this configuration (``epsilon`` of a pixel camera model) is left out."""
        values = {}
        for key, p in type(self).PARAMETERS.items():
            try:
                values[key] = p.get(self)
            except ModeParameterError:
                continue
        return values


def register_mode(cls: type[FusionMode]) -> type[FusionMode]:
    """Class decorator: make ``cls`` available under ``cls.name``."""
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"a fusion mode named {cls.name!r} is already registered")
    _REGISTRY[cls.name] = cls
    return cls


def available_modes() -> list[str]:
    """Names of the built-in modes, then the other registered ones in registration order (without
    importing the built-in modes' modules)."""
    return list(dict.fromkeys([*BUILTIN_MODES, *_REGISTRY]))


def mode_class(name: str) -> type[FusionMode]:
    """The class registered as ``name`` (a built-in mode's module is imported on first use)."""
    if name not in _REGISTRY and name in BUILTIN_MODES:
        importlib.import_module(BUILTIN_MODES[name])
    return _REGISTRY[name]


def mode_from_params(name: str, params: Mapping) -> tuple[FusionMode, list[str]]:
    """The mode ``name`` with the settings of ``params`` that it takes, and the names of those it
    does not take but another built-in mode does (one parameters file drives every mode side by
    side: ``geometric`` ignores the filters' settings). A name that no mode takes is an error."""
    table = type(get_mode(name)).PARAMETERS  # an unknown mode: UnknownModeError
    skipped = sorted(k for k in params if k not in table)
    known = set()
    for other in BUILTIN_MODES if skipped else ():  # the other modes are imported only to judge these
        known |= set(mode_class(other).PARAMETERS)
    unknown = [k for k in skipped if k not in known]
    if unknown:
        raise ModeParameterError(
            f"no mode has a parameter {', '.join(map(repr, unknown))}; mode {name!r} takes: "
            f"{', '.join(sorted(table)) or 'none'}"
        )
    return get_mode(name, **{k: v for k, v in params.items() if k in table}), skipped


_DEFAULT_SETTINGS: dict = {}


def set_default_settings(settings: Mapping | None) -> dict:
    """Settings that :func:`get_mode` applies before its own parameters, each to the modes that
    take it (e.g. ``estimator.modes.filters.IDEAL_ARM`` for work on the simulator's ideal arm,
    exactly the 4-DOF model); ``None`` or ``{}``: the built-in defaults (the real-arm ones).
    Process-wide; returns the settings it replaces, so that a caller can put them back."""
    global _DEFAULT_SETTINGS
    old, _DEFAULT_SETTINGS = _DEFAULT_SETTINGS, dict(settings or {})
    return old


def get_mode(name: str, **params) -> FusionMode:
    """An instance of the mode registered as ``name`` with the given parameters (after the
    settings of :func:`set_default_settings`, where any)."""
    try:
        cls = mode_class(name)
    except KeyError:
        raise UnknownModeError(f"unknown mode {name!r}; available: {', '.join(available_modes())}") from None
    try:
        mode = cls()
    except (TypeError, ValueError) as exc:
        raise ModeParameterError(f"mode {name!r}: {exc}") from None
    table = cls.PARAMETERS
    return mode.with_params(**{**{k: v for k, v in _DEFAULT_SETTINGS.items() if k in table}, **params})
