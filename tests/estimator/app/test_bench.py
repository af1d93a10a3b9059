"""The benchmarks' own arithmetic and figure (estimator.app.bench), without running a benchmark:
the runs themselves are the slow tests (test_live's soak) and `armtrack bench`."""

import numpy as np

from estimator.app import bench
from tests.figures import assert_figure


def test_a_latency_window_gives_its_count_median_mean_p95_and_max():
    lat = np.array([1.0, 2.0, 3.0, 4.0, 100.0])
    w = bench._window(lat)
    assert w == {
        "events": 5,
        "median_ms": 3.0,
        "mean_ms": 22.0,
        "p95_ms": np.percentile(lat, 95),
        "max_ms": 100.0,
    }
    assert bench._window(np.array([])) == {
        "events": 0,
        "median_ms": None,
        "mean_ms": None,
        "p95_ms": None,
        "max_ms": None,
    }


def test_the_soak_figure_draws_latency_and_memory(tmp_path):
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(0.0, 600.0, 4000))
    lat = 5.0 + rng.exponential(2.0, t.size)
    mem_t = np.linspace(0.0, 600.0, 20)
    bench._soak_figure(lat, t, mem_t, 300.0 + np.linspace(0.0, 5.0, 20), 60.0, tmp_path / "soak.png")
    assert_figure(tmp_path / "soak.png", min_size=(800, 600), colours=2)


def test_the_machine_line_names_the_cores_and_the_backend():
    line = bench.machine()
    assert "cores" in line and "jax " in line and " on " in line
