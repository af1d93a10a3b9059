"""The process-wide XLA settings (estimator.runtime) and the miscompilation they avoid."""

import os

import jax
import jax.numpy as jnp
import pytest

from estimator import runtime


def test_vmapped_small_matvec_then_sum_is_right_under_jit():
    """jaxlib 0.10.2's YNNPACK fusions compute this wrongly under jit (a public report, reproduced
    here: 266342400 instead of 268435456 in float64); with YNN fusions off it is exact."""
    for dtype, n in ((jnp.float64, 16_385), (jnp.float32, 32_769)):
        i = jnp.arange(n, dtype=dtype)
        x = jnp.stack((i, jnp.zeros_like(i), jnp.zeros_like(i)), axis=1)
        matrix = jnp.eye(3, dtype=dtype)
        f = lambda x: jax.vmap(lambda row: jnp.sum((matrix @ row) ** 2))(x)  # noqa: E731, B023
        assert float(jax.jit(f)(x)[-1]) == float(n - 1) ** 2


@pytest.fixture
def fresh_backend(monkeypatch):
    from jax._src import xla_bridge

    monkeypatch.setattr(xla_bridge, "backends_are_initialized", lambda: False)
    monkeypatch.delenv("ARMTRACK_KEEP_XLA_FLAGS", raising=False)
    monkeypatch.setattr(runtime, "_version", lambda package: (0, 10, 2))
    return monkeypatch


def test_configure_xla_adds_missing_flags_and_keeps_the_users(fresh_backend):
    fresh_backend.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/x")
    assert runtime.configure_xla()
    assert os.environ["XLA_FLAGS"].split() == ["--xla_dump_to=/tmp/x", runtime.EIGEN_FLAG, runtime.YNN_FLAG]
    # a user's own value of one of them is kept (and reported as not ours)
    fresh_backend.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true")
    assert not runtime.configure_xla()
    assert os.environ["XLA_FLAGS"].split() == ["--xla_cpu_multi_thread_eigen=true", runtime.YNN_FLAG]
    # opting out leaves everything alone
    fresh_backend.setenv("XLA_FLAGS", "")
    fresh_backend.setenv("ARMTRACK_KEEP_XLA_FLAGS", "1")
    assert not runtime.configure_xla()
    assert os.environ["XLA_FLAGS"] == ""


def test_ynn_flag_only_for_a_jaxlib_that_knows_it(fresh_backend):
    """XLA aborts on flags it does not know: an older jaxlib gets the Eigen flag only."""
    fresh_backend.setattr(runtime, "_version", lambda package: (0, 9, 0))
    assert runtime.wanted_flags() == [runtime.EIGEN_FLAG]
    fresh_backend.setenv("XLA_FLAGS", "")
    assert runtime.configure_xla()
    assert os.environ["XLA_FLAGS"] == runtime.EIGEN_FLAG


def test_version_parsing():
    assert runtime._version("no-such-package-armtrack") == ()
    import jaxlib

    assert runtime._version("jaxlib") == tuple(int(p) for p in jaxlib.__version__.split(".")[:3])
