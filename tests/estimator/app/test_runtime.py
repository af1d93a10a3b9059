"""The process-wide XLA settings (estimator.app.runtime) and the miscompilation they avoid."""

import os

import jax
import jax.numpy as jnp
import pytest

from estimator.app import runtime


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


@pytest.mark.parametrize(
    "text, parsed, ynn",
    [
        ("0.10.2", (0, 10, 2), True),
        ("0.10.2.dev20260101", (0, 10, 2), True),
        ("0.10rc1", (0, 10), True),  # a pre-release of 0.10 knows the flag
        ("0.9.0+cuda12", (0, 9, 0), False),
        ("0.9.12", (0, 9, 12), False),  # by number, not by text ("0.9.12" > "0.10" as strings)
        ("1.2", (1, 2), True),
        ("unknown", (), False),
    ],
)
def test_version_strings_compare_as_releases(monkeypatch, text, parsed, ynn):
    assert runtime.parse_version(text) == parsed
    # what the version decides: whether XLA is given the YNN flag
    monkeypatch.setattr(runtime.metadata, "version", lambda package: text)
    assert (runtime.YNN_FLAG in runtime.wanted_flags()) is ynn


def test_a_missing_package_has_no_version():
    assert runtime._version("no-such-package-armtrack") == ()


def test_importing_the_library_changes_no_process_state(tmp_path):
    """A fresh interpreter: importing estimator (and its plotting) leaves XLA_FLAGS and the
    matplotlib backend as they were; configure() is what sets the flags."""
    import subprocess
    import sys

    code = (
        "import os, sys; os.environ.pop('XLA_FLAGS', None); os.environ['MPLBACKEND'] = 'svg';"
        "import estimator, estimator.app.plot, matplotlib;"
        "assert 'XLA_FLAGS' not in os.environ, os.environ.get('XLA_FLAGS');"
        "assert matplotlib.get_backend() == 'svg', matplotlib.get_backend();"
        "assert estimator.configure() and 'xla_cpu_multi_thread_eigen' in os.environ['XLA_FLAGS'];"
        "print('ok')"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "ARMTRACK_KEEP_XLA_FLAGS")}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr


@pytest.mark.slow
def test_compiled_programs_are_dropped_before_the_memory_maps_run_out():
    """XLA:CPU keeps ~18 memory maps per compiled program; past vm.max_map_count it crashes inside
    a compilation. relieve_memory_maps drops the compiled programs before that."""
    import jax
    import jax.numpy as jnp

    from estimator.app.runtime import memory_maps, relieve_memory_maps

    counts = memory_maps()
    if counts is None:
        pytest.skip("no /proc on this system")
    f = jax.jit(lambda x: jnp.sin(x) * 2.0 + jnp.cumsum(x))
    before = memory_maps()[0]
    for n in range(1, 41):
        f(jnp.ones(n)).block_until_ready()  # 40 shapes: 40 programs
    grown = memory_maps()[0] - before
    assert grown > 40 * 5  # each compiled program holds several maps
    assert relieve_memory_maps(fraction=1.0) is False  # far from the limit: nothing dropped
    assert relieve_memory_maps(fraction=0.0) is True  # over any share: dropped
    assert memory_maps()[0] < before + grown / 2


_ESTIMATES = """
import sys
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from estimator import get_mode, replay
from sensors.simulate import simulate

sim = simulate(seconds=3.0, seed=5, exercise="reach", video=False)
wrists = [np.asarray(replay(sim.session, get_mode(m)).result.wrist) for m in ("ekf", "rts")]
np.save(sys.argv[1], np.stack(wrists))
"""


@pytest.mark.slow
def test_the_suites_unoptimised_compilation_gives_the_production_estimates(tmp_path):
    """The suite compiles with XLA's optimisations off and its elemental emitters
    (tests/conftest.py); the command line and library users compile with the optimisations and
    the fusion emitters. The same ekf and rts replays, compiled both ways in fresh processes,
    agree to 1e-9 m in float64."""
    import subprocess
    import sys

    import numpy as np

    from estimator.app.runtime import fast_compile_flags

    (tmp_path / "run.py").write_text(_ESTIMATES)
    suite = os.environ.get("XLA_FLAGS", "").split()
    assert os.environ.get("ARMTRACK_SUITE_FAST_COMPILE") == "0" or set(fast_compile_flags()) <= set(suite)
    production = " ".join(f for f in suite if f not in fast_compile_flags())
    got = {}
    for flag in ("0", "1"):
        env = {**os.environ, "JAX_DISABLE_MOST_OPTIMIZATIONS": flag}
        if flag == "0":
            env["XLA_FLAGS"] = production
        out = tmp_path / f"wrist{flag}.npy"
        proc = subprocess.run(
            [sys.executable, str(tmp_path / "run.py"), str(out)],
            capture_output=True,
            text=True,
            env=env,
            cwd=tmp_path,
            timeout=300,
        )
        assert proc.returncode == 0, proc.stderr
        got[flag] = np.load(out)
    assert got["0"].shape[0] == 2 and np.isfinite(got["0"]).mean() > 0.9
    np.testing.assert_allclose(got["1"], got["0"], atol=1e-9, rtol=0)


def test_replays_relieve_the_memory_maps_only_where_the_application_said_so(monkeypatch):
    """No library call touches JAX's caches of its own accord: the policy is configure_xla's."""
    calls = []
    monkeypatch.setattr(runtime, "relieve_memory_maps", lambda *a: calls.append(a) or False)
    monkeypatch.setattr(runtime, "_POLICY", {"relieve_maps": False})
    runtime.replay_hook()
    assert calls == []
    monkeypatch.setenv("ARMTRACK_KEEP_XLA_FLAGS", "1")  # the flags themselves left alone here
    runtime.configure_xla(relieve_maps=True)
    runtime.replay_hook()
    assert len(calls) == 1
    runtime.configure_xla(relieve_maps=False)
    runtime.replay_hook()
    assert len(calls) == 1
