"""Test configuration: float64 by default (precision checks); float32 tests cast explicitly."""

import os

# The suite is compile-bound: XLA's optimisation passes cost more than they save on these small
# sessions, so tests (and the command-line subprocesses they start, through the environment)
# compile with them off. `JAX_DISABLE_MOST_OPTIMIZATIONS=0 pytest` runs the production compilation;
# tests/estimator/app/test_runtime.py checks that both give the same estimates.
os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax  # noqa: E402
import pytest

from estimator.app.runtime import configure_xla, fast_compile_flags, memory_maps, relieve_memory_maps

# For the same reason the suite compiles with XLA:CPU's elemental emitters (fast_compile_flags:
# 35 % less time for tests/estimator/modes/test_noise_adaptation.py); ARMTRACK_SUITE_FAST_COMPILE=0
# compiles as users do. test_runtime.py holds both to the same estimates.
_FAST = os.environ.get("ARMTRACK_SUITE_FAST_COMPILE", "1") != "0"
# before the first computation (see estimator.app.runtime)
configure_xla(extra_flags=fast_compile_flags() if _FAST else ())
# The command line's persistent compilation cache stays off in the suite (the CLI tests run main()
# in this process); tests of the cache give their subprocesses a folder of their own.
os.environ.setdefault("ARMTRACK_CACHE_DIR", "off")
jax.config.update("jax_enable_x64", True)
jax.config.update("jax_disable_most_optimizations", os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] != "0")


@pytest.fixture(scope="session")
def short_video_sim():
    """A 4 s simulated session with rendered video (shared: rendering is the slow part)."""
    from sensors.simulate import simulate

    return simulate(seconds=4.0, seed=3, exercise="elbow_flexion")


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Between test modules, drop JAX's compiled programs once the process holds more than 40 % of
    its memory-map allowance (each compiled XLA:CPU program keeps ~18 maps; past
    vm.max_map_count a late compilation crashes with SIGSEGV or SIGABRT, see estimator.app.runtime).
    Where /proc cannot tell, after every module."""
    yield
    if memory_maps() is None:
        jax.clear_caches()
    else:
        relieve_memory_maps(0.4)


@pytest.fixture(autouse=True, scope="module")
def _ideal_arm(request):
    """A test module that sets ``IDEAL_ARM_SIMULATOR = True`` tests the filters' maths on the simulator's
    ideal arm (exactly the 4-DOF model; it simulates with ``tests.ideal.simulate``): every mode it
    gets by name starts from ``estimator.modes.filters.IDEAL_ARM`` (the settings before the real-arm
    defaults) instead of the real-arm defaults. Active before the module's own fixtures (autouse,
    module scope)."""
    ideal = getattr(request.module, "IDEAL_ARM_SIMULATOR", False)
    still = getattr(request.module, "STILL_JOINT_SIMULATOR", False)
    if not (ideal or still):
        yield
        return
    from estimator.modes import set_default_settings
    from estimator.modes.filters import IDEAL_ARM

    old = set_default_settings(IDEAL_ARM if ideal else {"shoulder_rhythm": False})
    yield
    set_default_settings(old)
