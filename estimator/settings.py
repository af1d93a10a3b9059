"""A mode's user-facing settings (:class:`Parameter`: a path into the mode's objects with the unit
conversion) and :func:`choose`, shared by the modes and the sensors that bring settings of their
own (``estimator.fusion.shoulder``); no JAX."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

from estimator.errors import ModeParameterError

__all__ = ["Parameter", "choose"]


def _identity(v, mode=None):
    return v


@dataclasses.dataclass(frozen=True)
class Parameter:
    """One user-facing setting of a mode: ``field`` of the mode and, inside that object, the leaf
    ``where`` picks (``equinox.tree_at`` style; None: the field itself). ``to_model(value, mode)``
    converts the user's value (e.g. degrees to radians, a name to a model object); ``from_model``
    converts back. ``set`` raises :class:`ModeParameterError` on a value the mode refuses."""

    field: str
    where: Callable[[Any], Any] | None = None
    to_model: Callable[[Any, Any], Any] = _identity
    from_model: Callable[[Any], Any] = _identity
    doc: str = ""

    def get(self, mode):
        obj = getattr(mode, self.field)
        return self.from_model(obj if self.where is None else self.where(obj))

    def set(self, mode, value):
        value = self.to_model(value, mode)
        obj = getattr(mode, self.field)
        if self.where is not None:
            import equinox as eqx

            try:
                obj = eqx.tree_at(self.where, obj, value, is_leaf=lambda v: v is None)
            except (AttributeError, TypeError, ValueError) as exc:
                raise ModeParameterError(f"{exc}") from None
        else:
            obj = value
        return dataclasses.replace(mode, **{self.field: obj})


def choose(setting: str, name, table: Mapping):
    """``table[name]`` for a setting given by name, or a :class:`ModeParameterError` listing the
    choices."""
    try:
        return table[name]
    except (KeyError, TypeError):
        raise ModeParameterError(f"{setting} {name!r}: expected one of {', '.join(table)}") from None
