"""Replaying an archive (estimator.app.archive, `armtrack replay-all`): every session found, one bad
session reported without stopping the rest, and a local Dask cluster of 2 worker processes giving
the same files as a single-process run."""

import csv
import json
import os
import subprocess
import sys

import pytest

from estimator.app.archive import find_sessions
from estimator.app.cli import main
from sensors.session import SessionError
from sensors.simulate import simulate, write_simulation


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    """Three short sessions of three lengths in two patients' folders, and one broken session."""
    root = tmp_path_factory.mktemp("archive")
    for name, seconds, seed in (("p1/day1", 2.0, 1), ("p1/day2", 2.6, 2), ("p2/day1", 3.0, 3)):
        write_simulation(simulate(seconds=seconds, seed=seed, exercise="mixed", video=False), root / name)
    (root / "p2" / "day2").mkdir(parents=True)
    (root / "p2" / "day2" / "session.json").write_text('{"format": 1}')
    (root / "notes").mkdir()  # no session.json: not a session
    return root


@pytest.mark.slow
def test_sessions_are_found_and_sorted(archive, tmp_path):
    names = [str(p.relative_to(archive)) for p in find_sessions(archive)]
    assert names == ["p1/day1", "p1/day2", "p2/day1", "p2/day2"]
    with pytest.raises(SessionError, match="no session folder"):
        find_sessions(tmp_path)
    with pytest.raises(SessionError, match="not a folder"):
        find_sessions(tmp_path / "absent")


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--mode", "ekf", "--chunk", "0"], "--chunk: expected 1 or more, got 0"),
        (["--mode", "ekf", "--workers", "0"], "--workers: expected 1 or more, got 0"),
        (["--mode", "ekf", "--workers", "2", "--scheduler", "tcp://x:1"], "--workers and --scheduler"),
        (["--mode", "nope"], "unknown mode 'nope'"),
    ],
)
def test_bad_arguments_exit_2_before_any_work(archive, capsys, argv, message):
    assert main(["replay-all", str(archive), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (archive / "replay-all_ekf.csv").exists()


def _cli(*argv, cache):
    env = {**os.environ, "ARMTRACK_CACHE_DIR": str(cache)}
    proc = subprocess.run(
        [sys.executable, "-m", "estimator", *argv], capture_output=True, text=True, env=env, timeout=600
    )
    assert proc.returncode == 0, proc.stderr
    return proc


def _rows(path):
    with open(path, newline="") as handle:
        return list(csv.DictReader(handle))


@pytest.mark.slow
def test_single_process_and_a_local_dask_cluster_write_the_same_results(archive, tmp_path):
    pytest.importorskip("distributed")
    cache = tmp_path / "cache"
    here, there = tmp_path / "here", tmp_path / "dask"
    one = _cli("replay-all", str(archive), "--mode", "ekf", "--chunk", "2", "--out", str(here), cache=cache)
    assert "3 of 4 sessions fused with ekf" in one.stdout
    assert "warning: p2/day2: SessionError:" in one.stderr and "field 'format'" in one.stderr
    rows = _rows(archive / "replay-all_ekf.csv")
    assert [(r["session"], r["status"]) for r in rows] == [
        ("p1/day1", "ok"),
        ("p1/day2", "ok"),
        ("p2/day1", "ok"),
        ("p2/day2", "error"),
    ]
    assert all(float(r["wrist_mean_cm"]) < 6.0 for r in rows[:3])  # simulated sessions: cm-level
    assert rows[3]["frames"] == "" and "armtrack-session/1" in rows[3]["error"]
    for r in rows[:3]:
        metrics = json.loads((here / r["session"] / "metrics_ekf.json").read_text())
        assert metrics["frames"] == int(float(r["frames"])) and metrics["mode"] == "ekf"
    summary = tmp_path / "dask.csv"
    two = _cli(
        "replay-all", str(archive), "--mode", "ekf", "--chunk", "2", "--out", str(there),
        "--workers", "2", "--summary", str(summary), cache=cache,
    )  # fmt: skip
    assert "3 of 4 sessions fused with ekf" in two.stdout
    for r in rows[:3]:
        a = (here / r["session"] / "est_ekf.csv").read_bytes()
        b = (there / r["session"] / "est_ekf.csv").read_bytes()
        assert a == b, r["session"]
    drop = lambda rs: [{k: v for k, v in r.items() if k != "runtime_s"} for r in rs]  # noqa: E731
    assert drop(_rows(summary)) == drop(rows)
