"""Fusion modes behind one interface, looked up by name (the CLI's ``--mode``).

A mode is a frozen dataclass with a ``name``, whether it is ``probabilistic`` (it then fills the
``*_std`` columns), and ``run(inputs) -> FusionResult``. Registering a new mode makes it available
to ``armtrack replay --mode`` and to ``armtrack demo`` without touching the CLI.
"""

from __future__ import annotations

import abc
import dataclasses
from typing import ClassVar

from .inputs import FusionInputs
from .results import FusionResult

__all__ = [
    "FusionMode",
    "register_mode",
    "get_mode",
    "available_modes",
    "UnknownModeError",
    "ModeParameterError",
]

_REGISTRY: dict[str, type[FusionMode]] = {}


class UnknownModeError(KeyError):
    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


class ModeParameterError(ValueError):
    """A parameter the mode does not have, or a value it refuses."""


class FusionMode(abc.ABC):
    """Abstract fusion mode."""

    name: ClassVar[str]
    probabilistic: ClassVar[bool] = False

    @abc.abstractmethod
    def run(self, inputs: FusionInputs) -> FusionResult:
        """Fuse a prepared session; estimates at the camera frame times."""


def register_mode(cls: type[FusionMode]) -> type[FusionMode]:
    """Class decorator: make ``cls`` available under ``cls.name``."""
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"a fusion mode named {cls.name!r} is already registered")
    _REGISTRY[cls.name] = cls
    return cls


def available_modes() -> list[str]:
    """Names of the registered modes, in registration order."""
    return list(_REGISTRY)


def get_mode(name: str, **params) -> FusionMode:
    """An instance of the mode registered as ``name`` with the given parameters."""
    try:
        cls = _REGISTRY[name]
    except KeyError:
        raise UnknownModeError(f"unknown mode {name!r}; available: {', '.join(available_modes())}") from None
    known = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    unknown = sorted(set(params) - known)
    if unknown:
        raise ModeParameterError(
            f"mode {name!r} has no parameter {', '.join(map(repr, unknown))}; "
            f"it takes: {', '.join(sorted(known)) or 'none'}"
        )
    try:
        return cls(**params)
    except (TypeError, ValueError) as exc:
        raise ModeParameterError(f"mode {name!r}: {exc}") from None
