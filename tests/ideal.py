"""The simulator's ideal arm (``sensors.simulate.IDEAL_ARM``: exactly the 4-DOF model, none of the real
arm's traits) for the test modules that check the filters' maths (``IDEAL_ARM_SIMULATOR = True``, see
tests/conftest.py, which also gives their modes the ideal arm's settings)."""

from sensors.simulate import IDEAL_ARM
from sensors.simulate import simulate as _simulate


def simulate(config=None, **overrides):
    """``sensors.simulate.simulate`` on the ideal arm; ``overrides`` may still set any field."""
    return _simulate(config, **{**IDEAL_ARM, **overrides})
