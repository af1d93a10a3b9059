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
# The command line's own cache (stored programs and its compilation cache, ARMTRACK_CACHE_DIR) stays
# off in the suite (the CLI tests run main() in this process); tests of it give their subprocesses a
# folder of their own. The suite's shared JAX compilation cache is below.
os.environ.setdefault("ARMTRACK_CACHE_DIR", "off")


def _suite_compilation_cache() -> str | None:
    """One JAX compilation cache for this run of the suite: its two workers (pytest-xdist) and the
    subprocesses they start compile many of the same programs (the filters on sessions of the same
    padded lengths); each is compiled once and loaded by the others. The run's first process (the
    controller) makes a folder of its own; the workers and subprocesses inherit it through
    ``JAX_COMPILATION_CACHE_DIR``, which JAX reads on import, so nothing carries over between runs.
    A cache the caller names is used as it is. ``ARMTRACK_SUITE_JAX_CACHE=0`` compiles everything
    in every process."""
    if os.environ.get("ARMTRACK_SUITE_JAX_CACHE", "1") == "0" or "JAX_COMPILATION_CACHE_DIR" in os.environ:
        return None
    import tempfile

    folder = tempfile.mkdtemp(prefix="armtrack-suite-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = folder  # for the subprocesses
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0.3"
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.3)
    return folder


_SUITE_CACHE = _suite_compilation_cache()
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


def pytest_sessionfinish(session, exitstatus):
    """The run's compilation cache goes with the run (the controller removes it, after its workers)."""
    if _SUITE_CACHE is not None and not hasattr(session.config, "workerinput"):
        import shutil

        shutil.rmtree(_SUITE_CACHE, ignore_errors=True)
