"""A user's sensor from a file: ``PATH.py:ClassName`` (``armtrack replay --sensor``)."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

from estimator.fusion.base import AbstractSensor

__all__ = ["load_sensor", "SensorLoadError"]


class SensorLoadError(ValueError):
    """A ``--sensor`` spec that does not name a sensor class in a Python file."""


def load_sensor(spec: str, **settings) -> AbstractSensor:
    """The sensor ``ClassName`` of the Python file ``PATH.py``, built with ``settings`` (its
    defaults without). The file is imported as a module of its own name (once per process)."""
    path_text, sep, class_name = spec.rpartition(":")
    if not sep or not path_text or not class_name:
        raise SensorLoadError(f"--sensor {spec!r}: expected PATH.py:ClassName")
    path = Path(path_text)
    if not path.is_file():
        raise SensorLoadError(f"{path}: no such file (--sensor {spec!r})")
    name = f"armtrack_sensor_{path.stem}_{abs(hash(str(path.resolve())))}"
    module = sys.modules.get(name)
    if module is None:
        loader_spec = importlib.util.spec_from_file_location(name, path)
        if loader_spec is None or loader_spec.loader is None:
            raise SensorLoadError(f"{path}: not a Python file (--sensor {spec!r})")
        module = importlib.util.module_from_spec(loader_spec)
        sys.modules[name] = module
        try:
            loader_spec.loader.exec_module(module)
        except Exception as exc:
            del sys.modules[name]
            raise SensorLoadError(f"{path}: could not import it: {type(exc).__name__}: {exc}") from None
    cls = getattr(module, class_name, None)
    if not (isinstance(cls, type) and issubclass(cls, AbstractSensor)):
        raise SensorLoadError(f"{path}: no sensor class {class_name!r} (an estimator.fusion.AbstractSensor)")
    try:
        return cls(**settings)
    except TypeError as exc:
        raise SensorLoadError(f"{path}: {class_name}: {exc}") from None
