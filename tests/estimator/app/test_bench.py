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


def test_the_targets_table_sets_each_measured_figure_against_its_target():
    results = {
        "startup": {
            "import_s": 0.7,
            "replay": {"ekf": {"cold_s": 4.0, "warm_s": 1.1}, "batch": {"cold_s": 16.5, "warm_s": 2.1}},
        },
        "many": {
            "steps_per_s": 9.5e5,
            "speedup": 259.0,
            "filterpy_steps_per_s": 3700.0,
            "lanes": {"steps_per_s": 1.8e6},
        },
        "features": {"without heading bias": {"cost": 0.25}, "without forearm deviation": {"cost": 0.2}},
        "batch": {
            "600": {
                "warm_s": 30.0,
                "steps": 50,
                "events": 78000,
                "status": "The maximum number of steps was reached. More.",
            }
        },
    }
    lines = []
    rows = {r["figure"]: r for r in bench.bench_targets(results, log=lines.append)}
    # only what the run measured: no rts, no demo
    assert set(rows) == {
        "batch on a 600 s session, after compilation",
        "replay --mode ekf (30 s), warm",
        "replay --mode ekf (30 s), cold",
        "replay --mode batch (30 s), warm",
        "replay --mode batch (30 s), cold",
        "batched ekf, default settings",
        "batched ekf / filterpy, same run",
    }
    met = {name: r["met"] for name, r in rows.items()}
    assert met == {
        "replay --mode ekf (30 s), warm": False,  # 1.1 > 1.0 s
        "replay --mode ekf (30 s), cold": True,
        "replay --mode batch (30 s), warm": True,
        "replay --mode batch (30 s), cold": False,  # 16.5 > 15 s
        "batch on a 600 s session, after compilation": False,
        "batched ekf, default settings": False,  # a floor: 950,000 < 1.2M
        "batched ekf / filterpy, same run": False,
    }
    assert rows["replay --mode ekf (30 s), warm"]["hindrance"].endswith("takes 0.70 s")
    assert "takes 14.4 s" in rows["replay --mode batch (30 s), cold"]["hindrance"]
    assert "1000x needs 3,700,000" in rows["batched ekf / filterpy, same run"]["hindrance"]
    assert "heading bias 25 %" in rows["batched ekf, default settings"]["hindrance"]
    assert rows["batch on a 600 s session, after compilation"]["hindrance"] == (
        "50 Levenberg-Marquardt steps of 0.60 s each on 78000 events "
        "(the maximum number of steps was reached; docs/guide/startup.md: the forearm's deviation "
        "against the heading bias)"
    )
    assert rows["replay --mode ekf (30 s), cold"]["hindrance"] == ""
    assert lines[0] == "targets:" and len(lines) == 8
    assert "1.10 s  target <= 1.00 s: NOT MET" in lines[1]
    assert "259x  target >= 1000x: NOT MET" in lines[7]
