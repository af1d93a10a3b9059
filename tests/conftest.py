"""Test configuration: float64 by default (precision checks); float32 tests cast explicitly."""

import jax
import pytest

from estimator.runtime import configure_xla

configure_xla()  # before the first computation (see estimator.runtime)
jax.config.update("jax_enable_x64", True)


@pytest.fixture(scope="session")
def short_video_sim():
    """A 4 s simulated session with rendered video (shared: rendering is the slow part)."""
    from sensors.simulate import simulate

    return simulate(seconds=4.0, seed=3, exercise="elbow_flexion")


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled executables after each test module: one process compiling the whole
    suite's programs and keeping them all crashed XLA:CPU inside a late compilation (SIGSEGV or
    SIGABRT, no message) once the suite grew; each module compiles its own shapes anyway."""
    yield
    jax.clear_caches()
