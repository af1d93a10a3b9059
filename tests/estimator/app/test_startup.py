"""Time to first result: the command line answers without JAX, compiled programs persist between
processes, and sessions of different lengths share them (event and frame buckets)."""

import json
import logging
import os
import re
import subprocess
import sys

import jax
import numpy as np
import pytest

from estimator import get_mode, prepare, replay
from estimator.app import runtime
from estimator.core import stored
from estimator.core.kalman import bucket_length
from estimator.fusion.geometric import _geometric_fusion, geometric_fusion
from estimator.modes.filters import smooth_session
from sensors.simulate import IDEAL_ARM, simulate, write_simulation


def _python(code: str, cwd, **env) -> subprocess.CompletedProcess:
    full = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION")}
    full.update(env)
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=cwd, env=full, timeout=300
    )


def test_help_and_bad_input_need_no_jax(tmp_path):
    """`--help`, an argument error, a missing session and an unknown mode: answered (exit 0 or 2,
    one line) before JAX is imported."""
    code = (
        "import sys, io, contextlib\n"
        "from estimator.app.cli import main\n"
        "out = []\n"
        "for argv in (['--help'], ['replay'], ['replay', 'nowhere', '--mode', 'ekf'],\n"
        "             ['replay', '.', '--mode', 'ekff'], ['report', 'nowhere']):\n"
        "    err = io.StringIO()\n"
        "    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):\n"
        "        try:\n"
        "            rc = main(argv)\n"
        "        except SystemExit as e:\n"
        "            rc = e.code\n"
        "    out.append((rc, err.getvalue().strip().splitlines()[-1:] or ['']))\n"
        "print(repr(out)); print('jax' in sys.modules, 'cv2' in sys.modules, 'matplotlib' in sys.modules)\n"
    )
    proc = _python(code, tmp_path)
    assert proc.returncode == 0, proc.stderr
    results, loaded = proc.stdout.strip().splitlines()
    results = eval(results)  # noqa: S307 (our own repr)
    assert [rc for rc, _ in results] == [0, 2, 2, 2, 2]
    assert "the following arguments are required" in results[1][1][0]
    assert "nowhere: not a session folder" in results[2][1][0]
    assert "unknown mode 'ekff'; available: geometric, ekf, ukf, rts, batch" in results[3][1][0]
    assert loaded == "False False False"


def test_modes_are_listed_without_importing_them_and_loaded_on_first_use(tmp_path):
    code = (
        "import sys, estimator\n"
        "names = estimator.available_modes()\n"
        "before = 'jax' in sys.modules\n"
        "mode = estimator.get_mode('ekf', pixel_noise_px=2.0)\n"
        "print(names, before, type(mode).__name__, 'estimator.modes.filters' in sys.modules,\n"
        "      'estimator.modes.batch' in sys.modules)\n"
    )
    proc = _python(code, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "['geometric', 'ekf', 'ukf', 'rts', 'batch'] False EKFMode True False"


def test_bucket_lengths():
    sizes = [bucket_length(n) for n in range(0, 5000)]
    assert sizes[0] == sizes[64] == 64 and sizes[65] == 96 and sizes[97] == 128 and sizes[3900] == 4096
    assert all(s >= max(n, 64) for n, s in enumerate(sizes))
    assert all(s <= 1.5 * n for n, s in enumerate(sizes) if n > 64)  # at most 50 % padding
    assert len(set(sizes)) == 14  # a few programs for every session up to 5,000 events
    assert bucket_length(5, smallest=4) == 6 and bucket_length(4, smallest=4) == 4


@pytest.fixture(scope="module")
def two_lengths():
    """Two sessions whose IMU samples, frames and events fall in the same buckets (about 260/290
    samples -> 384, 78/87 frames -> 96, 340/380 events -> 384), on the ideal arm (the machinery, not
    the accuracy, is under test here)."""
    return [simulate(seconds=s, seed=8, exercise="mixed", video=False, **IDEAL_ARM) for s in (2.6, 2.9)]


@pytest.mark.slow
def test_padding_leaves_the_filter_and_smoother_unchanged(two_lengths):
    """The masked events after the last real one change nothing: filtered and smoothed states at
    the real events equal the unpadded run's (float64)."""
    mode = get_mode("rts")
    inputs = prepare(two_lengths[1].session)
    padded, plain = smooth_session(mode, inputs), smooth_session(mode, inputs, bucket=False)
    n = plain.run.events.t.shape[0]
    assert padded.run.events.t.shape[0] == bucket_length(n) > n
    for a, b in (
        (padded.run.filtered.filtered_covariances, plain.run.filtered.filtered_covariances),
        (padded.smoothed.smoothed_covariances, plain.smoothed.smoothed_covariances),
    ):
        np.testing.assert_allclose(np.asarray(a)[:n], np.asarray(b), rtol=0, atol=1e-12)
    for key in ("orientation", "flexion"):
        np.testing.assert_allclose(
            np.asarray(padded.smoothed.smoothed_means[key])[:n],
            np.asarray(plain.smoothed.smoothed_means[key]),
            rtol=0,
            atol=1e-12,
        )
    loglik = float(plain.run.filtered.log_likelihood)
    assert float(padded.run.filtered.log_likelihood) == pytest.approx(loglik)
    # the mode's result at the camera frames, padded to a frame bucket and cut back
    result = mode.run(inputs)
    assert result.wrist.shape == (len(inputs.cam_t), 3) and np.isfinite(np.asarray(result.wrist)).all()


class _Compiles(logging.Handler):
    """Names of the programs JAX compiles while installed (``jax_log_compiles`` messages)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.names = []

    def emit(self, record):
        m = re.match(r"Compiling (\S+)", record.getMessage())
        if m:
            self.names.append(m.group(1))


@pytest.fixture
def compiles():
    log, handler = logging.getLogger("jax"), _Compiles()
    old = log.level
    log.addHandler(handler)
    log.setLevel(logging.DEBUG)
    with jax.log_compiles(True):
        yield handler.names
    log.removeHandler(handler)
    log.setLevel(old)


@pytest.mark.slow
def test_geometric_padding_is_exact_and_shared_by_lengths(two_lengths, compiles):
    """The geometric pass pads IMU samples and frames: the same answer as unpadded, and a session
    of 2.9 s after one of 2.6 s compiles nothing (one bucket for both)."""
    for k, sim in enumerate(two_lengths):
        inputs = prepare(sim.session)
        compiles.clear()
        padded = geometric_fusion(inputs, 0.03, 0.05)
        if k == 1:
            assert compiles == []  # not the fusion, nor a small program for the new length
        plain = _geometric_fusion(inputs, 0.03, 0.05)
        np.testing.assert_array_equal(np.asarray(padded.case), np.asarray(plain.case))
        np.testing.assert_allclose(np.asarray(padded.wrist), np.asarray(plain.wrist), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(padded.R), np.asarray(plain.R), rtol=0, atol=1e-12)
        np.testing.assert_allclose(np.asarray(padded.flexion), np.asarray(plain.flexion), rtol=0, atol=1e-12)


def test_a_filter_replay_of_a_new_length_compiles_nothing(two_lengths, compiles):
    """After one session, `replay` with ekf of another length in the same buckets, and its checks,
    compile no program at all: the filter, the geometric start, the joint positions and the
    conversions on the way all run on bucket-padded shapes or on the host."""
    from estimator.analysis.check import check_session

    mode = get_mode("ekf")
    first, second = (sim.session for sim in two_lengths)
    check_session(first)
    replay(first, mode)
    compiles.clear()
    check_session(second)
    rep = replay(second, mode)
    assert compiles == []
    assert rep.metrics["wrist"]["mean_cm"] < 3.0


def test_the_camera_check_runs_the_program_a_filters_start_runs(two_lengths):
    """The plausibility check's geometric pass (before every replay) and a filter's start (its
    first flexion, the same pass) take inputs of one structure, shapes and dtypes, so one compiled
    program serves both: the check's fixed joint is the filters' zero rhythm, whose cases and
    wrists are those of no rhythm at all. (Before: the check's inputs had no rhythm, the filters'
    had one, and a cold ekf replay compiled the pass twice, 1.0 and 1.1 s.)"""
    from estimator.analysis.check import MISS_MARGIN_M, _geometric_inputs

    session = two_lengths[0].session
    ours = _geometric_inputs(session)
    for name in ("ekf", "rts", "ukf"):
        theirs = get_mode(name).arm_inputs(prepare(session))
        assert jax.tree_util.tree_structure(ours) == jax.tree_util.tree_structure(theirs), name
        avals = [(np.shape(a), np.asarray(a).dtype) for a in jax.tree_util.tree_leaves(ours)]
        assert avals == [(np.shape(a), np.asarray(a).dtype) for a in jax.tree_util.tree_leaves(theirs)]
    fixed = geometric_fusion(ours, MISS_MARGIN_M, 0.05)
    plain = geometric_fusion(prepare(session), MISS_MARGIN_M, 0.05)
    np.testing.assert_array_equal(np.asarray(fixed.case), np.asarray(plain.case))
    np.testing.assert_array_equal(np.asarray(fixed.wrist), np.asarray(plain.wrist))


@pytest.mark.slow
def test_batch_padding_is_exact_and_shared_by_lengths(two_lengths, compiles):
    """`batch` solves on the bucket-padded events (each padded state held at its reference by a
    residual of its own, coupled to no other): the same means, covariances, step count and cost at
    the real events as the solve on the exact events, and a session of another length in the same
    buckets compiles nothing (before: a new solver per session length)."""
    import jax.numpy as jnp

    from estimator.core.batch import solve_map
    from estimator.fusion.inputs import jax_tree_astype

    mode = get_mode("batch")
    first, second = (prepare(sim.session) for sim in two_lengths)
    mode.run(first)
    compiles.clear()
    result = mode.run(second)
    assert compiles == [] and result.diagnostics["batch_status"] == "successful"
    with jax.enable_x64(True):
        inputs = jax_tree_astype(mode.arm_inputs(second), jnp.float64)
        _, problem = mode.problem(inputs)
        padded = solve_map(problem, mode.rtol, mode.atol, mode.max_steps)
        _, exact = mode.problem(inputs, bucket=False)
        plain = solve_map(exact, mode.rtol, mode.atol, mode.max_steps)
    n = plain.covariances.shape[0]
    assert problem.events.t.shape[0] == bucket_length(n) > n
    assert int(padded.steps) == int(plain.steps) and float(padded.cost) == pytest.approx(float(plain.cost))
    np.testing.assert_allclose(np.asarray(padded.covariances)[:n], np.asarray(plain.covariances), atol=1e-12)
    for key in ("orientation", "flexion"):
        a, b = np.asarray(padded.means[key])[:n], np.asarray(plain.means[key])
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-10)
    # each padded state stays at its reference
    np.testing.assert_allclose(
        np.asarray(padded.means["flexion"])[n:], np.asarray(problem.x_ref["flexion"])[n:], atol=1e-12
    )


def test_cache_folder_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("ARMTRACK_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert runtime.cache_dir() == tmp_path / "xdg" / "armtrack" / "jax"
    monkeypatch.setenv("ARMTRACK_CACHE_DIR", str(tmp_path / "mine"))
    assert runtime.cache_dir() == tmp_path / "mine"
    for off in ("off", "0", "", "None"):
        monkeypatch.setenv("ARMTRACK_CACHE_DIR", off)
        assert runtime.cache_dir() is None and runtime.enable_compilation_cache() is None
    monkeypatch.setenv("ARMTRACK_CACHE_MAX_MB", "lots")
    with pytest.raises(ValueError, match="ARMTRACK_CACHE_MAX_MB: expected a number of megabytes, got 'lots'"):
        runtime.enable_compilation_cache(tmp_path / "c")


def test_clearing_the_cache_deletes_only_its_entries(tmp_path):
    (tmp_path / "jit_f-abc-cache").write_bytes(b"x" * 100)
    (tmp_path / "jit_f-abc-atime").write_bytes(b"y" * 8)
    (tmp_path / "notes.txt").write_text("a user's file in a folder given by mistake")
    assert runtime.cache_usage(tmp_path) == (1, 108)
    assert runtime.clear_cache(tmp_path) == 108
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    absent = tmp_path / "absent"
    assert runtime.cache_usage(absent) == (0, 0) and runtime.clear_cache(absent) == 0


_CACHED_RUN = """
import json, logging, re, sys
from estimator.app.cli import main
from estimator.core import stored
found = {"hits": [], "misses": []}
class Listen(logging.Handler):
    def emit(self, record):
        m = re.match(r"(Persistent compilation cache hit|PERSISTENT COMPILATION CACHE MISS) for '(.*?)'",
                     record.getMessage())
        if m:
            found["hits" if m.group(1).startswith("Persistent") else "misses"].append(m.group(2))
log = logging.getLogger("jax")
log.addHandler(Listen()); log.setLevel(logging.DEBUG)
rc = main(sys.argv[1:])
print(json.dumps({"rc": rc, **found, "stored": stored.STATS}))
"""


def _cached_run(tmp_path, cache, *argv, **env) -> dict:
    """``_CACHED_RUN`` in a fresh process with the compilation cache in ``cache``: the command's
    exit status, JAX's cache hits and misses by program, and the stored programs' counts."""
    script = tmp_path / "run.py"
    script.write_text(_CACHED_RUN)
    proc = subprocess.run(
        [sys.executable, str(script), *argv],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        timeout=300,
        env={**os.environ, "ARMTRACK_CACHE_DIR": str(cache), **env},
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_the_command_line_reuses_compiled_programs_across_processes_and_lengths(tmp_path, two_lengths):
    """`armtrack replay` keeps its programs in ARMTRACK_CACHE_DIR (the fusion's as stored programs,
    the small ones in JAX's cache); the next process, on a session of another length in the same
    buckets, loads the fusion's without tracing them, compiles almost nothing and gives the
    estimates of a process without the cache; `--no-cache` and `armtrack cache --clear` do what
    they say."""
    folders = [tmp_path / "s0", tmp_path / "s1"]
    for sim, folder in zip(two_lengths, folders, strict=True):
        write_simulation(sim, folder)
    cache = tmp_path / "cache"

    def run(*argv, **env):
        return _cached_run(tmp_path, cache, *argv, **env)

    # the UKF: its sigma points take a Cholesky factor, a LAPACK kernel a loading process must register
    replay = ("replay", "--mode", "ukf", "--out")
    first = run(replay[0], str(folders[0]), *replay[1:], str(tmp_path / "e0.csv"))
    assert first["rc"] == 0 and len(first["misses"]) >= 5 and not first["hits"], first
    assert first["stored"]["compiled"] >= 5 and first["stored"]["loaded"] == 0, first
    assert stored.usage(cache / runtime.PROGRAMS)[0] == first["stored"]["compiled"]
    programs, size = runtime.cache_usage(cache)
    assert programs >= len(set(first["misses"])) - 5 and size > 0
    second = run(replay[0], str(folders[1]), *replay[1:], str(tmp_path / "e1.csv"))
    assert second["rc"] == 0 and second["stored"]["loaded"] == first["stored"]["compiled"], second
    assert second["stored"]["compiled"] == 0 and len(second["misses"]) <= 2, second
    held = runtime.cache_usage(cache), stored.usage(cache / runtime.PROGRAMS)
    # --no-cache compiles afresh even where JAX's own variable names a cache (the suite's does)
    off = run(
        "--no-cache",
        replay[0],
        str(folders[1]),
        *replay[1:],
        str(tmp_path / "off.csv"),
        JAX_COMPILATION_CACHE_DIR=str(cache),
    )
    assert off["rc"] == 0 and not off["hits"] and off["stored"]["loaded"] == 0, off
    assert (runtime.cache_usage(cache), stored.usage(cache / runtime.PROGRAMS)) == held
    loaded, fresh = (np.genfromtxt(tmp_path / f, delimiter=",", names=True) for f in ("e1.csv", "off.csv"))
    for name in ("wrist_x", "wrist_y", "wrist_z", "elbow_x"):
        np.testing.assert_allclose(loaded[name], fresh[name], rtol=0, atol=1e-9)

    def cache_command(*argv):
        return subprocess.run(
            [sys.executable, "-m", "estimator", "cache", *argv],
            capture_output=True,
            text=True,
            env={**os.environ, "ARMTRACK_CACHE_DIR": str(cache)},
            timeout=60,
        )

    proc = cache_command()
    mb = (held[0][1] + held[1][1]) / 2**20
    shown = f"{cache}: {held[0][0]} compiled programs, {held[1][0]} stored programs, {mb:.1f} MB"
    assert proc.returncode == 0 and proc.stdout.strip() == shown, proc.stdout
    proc = cache_command("--clear")
    deleted = re.search(r": deleted (\d+) compiled programs and (\d+) stored programs", proc.stdout)
    assert proc.returncode == 0 and deleted, proc.stdout
    assert (int(deleted.group(1)), int(deleted.group(2))) == (held[0][0], held[1][0]), proc.stdout
    assert runtime.cache_usage(cache) == (0, 0) and stored.usage(cache / runtime.PROGRAMS) == (0, 0)


@pytest.mark.slow
def test_programs_are_stored_from_a_fresh_compilation_even_where_jax_s_cache_holds_them(
    tmp_path, two_lengths
):
    """An executable XLA:CPU loaded from JAX's cache serializes without part of its code (the next
    process failed with "Function ... not found"), so a process whose JAX cache already holds the
    fusion's programs (written with stored programs off) compiles them afresh to store them; a
    third process loads them and gives the same estimates."""
    folder = write_simulation(two_lengths[0], tmp_path / "s")
    cache = tmp_path / "cache"

    def run(out, **env):
        return _cached_run(tmp_path, cache, "replay", str(folder), "--mode", "ekf", "--out", str(out), **env)

    jax_only = run(tmp_path / "a.csv", ARMTRACK_STORED_PROGRAMS="0")
    assert jax_only["stored"]["compiled"] == 0 and "jit_run_filter" in jax_only["misses"], jax_only
    storing = run(tmp_path / "b.csv")
    assert storing["stored"]["compiled"] >= 5 and "jit_run_filter" not in storing["hits"], storing
    loading = run(tmp_path / "c.csv")
    assert loading["stored"]["loaded"] == storing["stored"]["compiled"] and loading["stored"]["compiled"] == 0
    texts = [(tmp_path / f).read_text() for f in ("a.csv", "b.csv", "c.csv")]
    assert texts[0] == texts[1] == texts[2]


def test_the_gate_quantile_needs_no_scipy_stats():
    """The chi-square gate without scipy.stats (a second of start-up): exact for the pixel camera's
    two degrees of freedom, scipy.special otherwise, infinity (no gate) at probability 1."""
    from scipy.stats import chi2

    from estimator.fusion import chi2_quantile

    for p in (0.0, 0.5, 0.9, 0.999, 0.999999):
        for dof in (1, 2, 3):
            assert chi2_quantile(p, dof) == pytest.approx(chi2.ppf(p, dof), rel=1e-9, abs=1e-12)
    assert chi2_quantile(1.0, 2) == chi2_quantile(1.0, 3) == float("inf")
    with pytest.raises(ValueError, match=r"gate probability must lie in \[0, 1\], got 1.5"):
        chi2_quantile(1.5, 2)
