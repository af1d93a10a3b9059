"""Benchmarks (``armtrack bench``): timings belong here, never in the tests.

- ``batch``: the batch MAP mode on a 60 s and a 600 s session (compilation timed separately), and
  the ratio time(600 s) / time(60 s) that shows the linear cost;
- ``many``: ``ekf`` over many 20 s sessions at once with ``replay_many``'s vectorised filter (one
  slice of the sessions per CPU core, in threads), in filter steps (events) per second, against
  filterpy's ExtendedKalmanFilter on the same models run one session after another;
- ``features``: what each block of the default ``ekf`` (the forearm's deviation, the heading bias,
  the noise adaptation) costs that vectorised filter, each turned off in turn, side by side.

- ``live``: live ``ekf`` against the emulators in real time (20 s), latency per event;
- ``soak``: the same for an hour (``seconds``): a 30 s simulated clip and its IMU log played
  forwards and backwards without a break, with the process's memory sampled every 10 s; the
  latency of the last 5 minutes against the first 5 and the memory's growth tell whether a long
  session degrades.

- ``startup``: what a user waits for, in fresh processes as a user runs them: ``armtrack --help``,
  and ``armtrack replay`` of a 30 s session per mode with an empty compilation cache (cold) and
  again with the cache it left (warm).

- ``demo``: ``armtrack demo`` (a short session, every mode) in a fresh process, cold and with the
  cache the cold run left;
- ``archive``: ``armtrack replay-all``'s engine (:func:`estimator.app.archive.replay_archive`, ``ekf``)
  over simulated sessions of 30 s, in sessions per minute: in this process, and on local Dask
  clusters of 1 and 2 worker processes.

:func:`bench_targets` sets the figures a run measured against the start-up targets
(:data:`TARGETS`), with what stands in the way of a missed one; ``armtrack bench --quick`` measures
them all in one run.

Numbers depend on the machine: quote them with its description (``platform.processor()``, cores).
"""

from __future__ import annotations

import os
import platform
import time

import jax
import numpy as np

from estimator.analysis.filterpy_bridge import filterpy_arm_ekf
from estimator.fusion.inputs import prepare
from estimator.many import _filter_many, cpu_workers, shared_schedule, split_run, stack_jobs
from estimator.modes import get_mode
from sensors.simulate import simulate

__all__ = [
    "bench_batch",
    "bench_many",
    "bench_features",
    "bench_targets",
    "bench_tracker",
    "bench_live",
    "bench_soak",
    "bench_startup",
    "bench_demo",
    "bench_archive",
    "machine",
]


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, jax {jax.__version__} on {jax.default_backend()}"


def _timed(fn, repeats=1):
    times = []
    out = None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return out, float(np.median(times))


def bench_batch(lengths=(60.0, 600.0), repeats: int = 3, log=print) -> dict:
    """Batch MAP time per session length (``mixed`` exercise, default noise), the first call (with
    compilation) apart from the median of ``repeats`` warm calls."""
    from estimator.replay import replay

    mode = get_mode("batch")
    out: dict = {}
    for seconds in lengths:
        sim = simulate(seconds=seconds, seed=0, exercise="mixed", video=False)
        _, first = _timed(lambda s=sim: replay(s.session, mode))
        rep, warm = _timed(lambda s=sim: replay(s.session, mode), repeats)
        events = len(sim.session.imu) + len(sim.session.camera)
        m = rep.metrics
        out[f"{seconds:g}"] = {
            "events": events,
            "first_call_s": first,
            "warm_s": warm,
            "status": m["batch_status"],
            "steps": m["batch_steps"],
            "wrist_mean_cm": m["wrist"]["mean_cm"],
            "wrist_p95_cm": m["wrist"]["p95_cm"],
        }
        log(
            f"batch {seconds:>5.0f} s session ({events} events): {warm:.2f} s after compilation "
            f"(median of {repeats}; first call {first:.1f} s), {m['batch_steps']} LM steps, "
            f"{m['batch_status']}, wrist mean {m['wrist']['mean_cm']:.2f} cm, "
            f"p95 {m['wrist']['p95_cm']:.2f} cm"
        )
    if len(lengths) == 2:
        a, b = (f"{x:g}" for x in lengths)
        ratio = out[b]["warm_s"] / out[a]["warm_s"]
        out["ratio"] = ratio
        log(f"time({b} s) / time({a} s) = {ratio:.1f} (length ratio {lengths[1] / lengths[0]:g})")
    return out


def _filterpy_steps_per_second(session, n_sessions=2) -> float:
    run = filterpy_arm_ekf(prepare(session), get_mode("ekf", heading_bias=False, gate_probability=1.0))
    run()  # compile the callables
    _, t = _timed(lambda: [run() for _ in range(n_sessions)])
    return n_sessions * run.n_events / t


def _many_inputs(n_sessions: int) -> tuple[list, list]:
    """``n_sessions`` prepared 20 s sessions (copies of 8 simulations of the four exercises)."""
    base = [
        simulate(seed=k, exercise=("reach", "mixed", "abduction", "elbow_flexion")[k % 4], video=False)
        for k in range(8)
    ]
    return base, [prepare(base[k % len(base)].session) for k in range(n_sessions)]


def _vectorised(mode, inputs, lanes: bool = False):
    """``(run, steps)``: one call of ``replay_many``'s vectorised filter over ``inputs`` (one slice
    per CPU core, in threads) and the sessions' real events. The stacked events are padded to a
    bucket length, which is computed but not counted."""
    st = stack_jobs([(inp, mode) for inp in inputs])
    args = (st.system, st.events, st.x0, st.P0, st.t0)
    filt = mode.filter_algorithm()
    shared = shared_schedule(st.events)
    workers = cpu_workers()
    fn = lambda *a: _filter_many(filt, *a, shared, False, lanes)  # noqa: E731
    steps = sum(int(i.imu_t.shape[0]) + int(i.cam_t.shape[0]) for i in inputs)
    return (lambda: jax.block_until_ready(split_run(fn, args, workers).parts)), steps


def bench_many(n_sessions=256, repeats: int = 7, log=print) -> dict:
    """Vectorised ekf throughput over ``n_sessions`` 20 s sessions (median of ``repeats`` warm runs,
    and their range), the same filter batched by ``jax.vmap`` (job axis first) side by side, and
    filterpy's for reference. The filter keeps what ``replay_many`` keeps for ``ekf``: filtered
    means and covariances, NIS and gate decisions at every event (no predicted moments: only the
    smoothers need those)."""
    base, inputs = _many_inputs(n_sessions)
    mode = get_mode("ekf")
    workers = cpu_workers()
    out: dict = {"sessions": n_sessions, "threads": workers}
    for name in ("vmap", "lanes"):  # vmap: the default batching
        run, steps = _vectorised(mode, inputs, lanes=name == "lanes")
        out["steps"] = steps
        _, compile_s = _timed(run)
        times = [_timed(run)[1] for _ in range(repeats)]
        warm = float(np.median(times))
        out[name] = {
            "warm_s": warm,
            "compile_s": compile_s,
            "steps_per_s": steps / warm,
            "steps_per_s_range": [steps / max(times), steps / min(times)],
        }
        label = "job axis minor (estimator.core.lanes)" if name == "lanes" else "jax.vmap (job axis first)"
        log(
            f"ekf x {n_sessions} sessions of 20 s ({steps} filter steps, {workers} thread(s)), {label}: "
            f"{warm:.2f} s after compilation (median of {repeats}; first call {compile_s:.1f} s) = "
            f"{steps / warm:,.0f} steps/s (range {steps / max(times):,.0f}-{steps / min(times):,.0f})"
        )
    ours = out["vmap"]["steps_per_s"]
    theirs = _filterpy_steps_per_second(base[0].session)
    log(
        f"filterpy ExtendedKalmanFilter, same models, one session after another: {theirs:,.0f} steps/s "
        f"-> vectorised JAX (jax.vmap, the default) is {ours / theirs:.0f}x "
        f"(lanes, opt-in, / vmap: {out['lanes']['steps_per_s'] / ours:.2f}x)"
    )
    out.update(
        warm_s=out["vmap"]["warm_s"],
        compile_s=out["vmap"]["compile_s"],
        steps_per_s=ours,
        filterpy_steps_per_s=theirs,
        speedup=ours / theirs,
    )
    return out


# the default ekf's blocks that cost filter steps, each turned off in turn (bench_features)
FEATURES = {
    "forearm deviation": {"forearm_deviation": False},
    "heading bias": {"heading_bias": False},
    "noise adaptation": {"noise_adaptation": False},
}


def bench_features(n_sessions: int = 256, repeats: int = 5, rounds: int = 3, log=print) -> dict:
    """What each block of the default ``ekf`` costs the vectorised filter: steps per second over
    ``n_sessions`` 20 s sessions (``jax.vmap``, the default batching) for the default and with each
    of :data:`FEATURES` turned off, side by side: ``rounds`` rounds through every variant, each
    the median of ``repeats`` warm runs; a variant's figure is the median over its rounds."""
    _, inputs = _many_inputs(n_sessions)
    variants = {"default": {}, **{f"without {k}": v for k, v in FEATURES.items()}}
    runs = {}
    for name, settings in variants.items():
        run, steps = _vectorised(get_mode("ekf", **settings), inputs)
        run()  # compile
        runs[name] = run
    rates: dict = {name: [] for name in variants}
    for _ in range(rounds):
        for name, run in runs.items():
            rates[name].append(steps / _timed(run, repeats)[1])
    out: dict = {"sessions": n_sessions, "steps": steps}
    base = float(np.median(rates["default"]))
    out["default"] = {"steps_per_s": base, "rounds": rates["default"]}
    log(
        f"ekf x {n_sessions} sessions, default settings: {base:,.0f} steps/s "
        f"(jax.vmap; rounds {_rates(rates['default'])})"
    )
    for feature in FEATURES:
        name = f"without {feature}"
        rate = float(np.median(rates[name]))
        cost = 1.0 - base / rate
        out[name] = {"steps_per_s": rate, "rounds": rates[name], "cost": cost}
        log(
            f"  {name}: {rate:,.0f} steps/s (rounds {_rates(rates[name])}): "
            f"the {feature} costs {100 * cost:.0f} %"
        )
    return out


def _rates(values) -> str:
    return ", ".join(f"{v:,.0f}" for v in values)


def bench_tracker(seconds: float = 10.0, repeats: int = 3, log=print) -> dict:
    """CAMSHIFT frames per second on 640x480 living-room frames (one OpenCV thread, frames already
    decoded), and MJPG decoding separately. Medians over ``repeats``."""
    import tempfile
    from pathlib import Path

    import cv2

    from sensors.camshift import track_frames
    from sensors.simulate import LIVING_ROOM, write_simulation
    from sensors.video import VideoSource

    sim = simulate(seconds=seconds, seed=3, exercise="elbow_flexion", **LIVING_ROOM)
    roi = sim.session.meta["simulation"]["band_roi"]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        _, track = _timed(lambda: track_frames(sim.frames, roi), repeats)
        with tempfile.TemporaryDirectory() as tmp:
            folder = write_simulation(sim, Path(tmp) / "s")

            def decode():
                with VideoSource.open(folder / "video.avi") as src:
                    return sum(1 for _ in src)

            _, dec = _timed(decode, repeats)
    finally:
        cv2.setNumThreads(threads)
    n = len(sim.frames)
    out = {
        "frames": n,
        "size": [sim.config.width, sim.config.height],
        "track_fps_one_thread": n / track,
        "decode_fps_one_thread": n / dec,
    }
    log(
        f"CAMSHIFT 640x480, 1 thread: {out['track_fps_one_thread']:.0f} frames/s (decoding excluded); "
        f"MJPG decoding: {out['decode_fps_one_thread']:.0f} frames/s"
    )
    return out


def _emulated_live(clip_seconds: float, seconds: float | None = None, record: bool = False, on_start=None):
    """Live ekf in real time against the emulators, an Xbus device at 100 Hz on a pseudo-terminal
    and a 30 Hz video as the camera, from a simulated clip of ``clip_seconds``; with ``seconds``,
    both play forwards and backwards that long (:class:`sensors.emulators.Playback`) and the
    estimates go to a file, as ``live --out`` writes them. ``on_start(clock)`` is called as the
    streams start. Returns the :class:`LiveFusion` (its latency report)."""
    import contextlib
    import io
    import json
    import tempfile
    from pathlib import Path

    from estimator.app.live import live_fusion, run_live
    from sensors.emulators import LoopedVideo, XbusEmulator
    from sensors.record import open_imu
    from sensors.simulate import write_simulation
    from sensors.video import VideoSource

    sim = simulate(seconds=clip_seconds, seed=3, exercise="elbow_flexion")
    loop = None if seconds is None else seconds + 5.0
    with tempfile.TemporaryDirectory() as tmp:
        folder = write_simulation(sim, Path(tmp) / "src")
        setup = json.loads((folder / "session.json").read_text())
        est = (
            open(Path(tmp) / "est.csv", "w", encoding="utf-8")
            if loop
            else contextlib.nullcontext(io.StringIO())
        )
        with est as out:
            fusion = live_fusion(setup, get_mode("ekf"), out)
            clock = fusion.clock
            with XbusEmulator(sim.session.imu, seconds=loop) as emu:
                if loop is None:
                    source = VideoSource.open(folder / "video.avi", clock=clock, realtime=True)
                else:
                    capture = LoopedVideo(folder / "video.avi", loop)
                    source = VideoSource(capture, "looped clip", fps=capture.fps, clock=clock, realtime=True)
                imu = open_imu(emu.path)
                if on_start is not None:
                    on_start(clock)
                roi = tuple(setup["simulation"]["band_roi"])
                try:
                    run_live(
                        fusion, setup, imu, iter(source), roi, Path(tmp) / "rec" if record else None, seconds
                    )
                finally:
                    source.close()
    return fusion


def bench_live(seconds: float = 20.0, record: bool = False, log=print) -> dict:
    """Live ekf against the emulators in real time: an Xbus device at 100 Hz on a pseudo-terminal
    and a 30 Hz video played as a camera. Latency is sensor timestamp to estimate."""
    fusion = _emulated_live(seconds, record=record)
    out = {"seconds": seconds, "record": record, **fusion.report.summary()}
    log(
        f"live ekf{' + recording' if record else ''}, 100 Hz IMU + 30 Hz camera for {seconds:g} s: "
        f"steady-state latency median {out['steady_median_latency_ms']:.2f} ms, mean "
        f"{out['steady_mean_latency_ms']:.2f} ms, p95 {out['steady_p95_latency_ms']:.2f} ms; whole run "
        f"latency mean {out['mean_latency_ms']:.2f} ms, p95 {out['p95_latency_ms']:.2f} ms, "
        f"max {out['max_latency_ms']:.1f} ms (camera frames {out['camera_mean_latency_ms']:.2f} ms); "
        f"backlog {out['backlog_first_half_mean']:.2f} -> "
        f"{out['backlog_second_half_mean']:.2f} events (first/second half), start-up {out['startup_s']:.2f} s"
    )
    return out


def _rss_mb() -> float:
    """The process's resident memory now (MB), from /proc on Linux, else the peak so far."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, AttributeError):
        return _peak_rss_mb()


def _peak_rss_mb() -> float:
    import resource
    import sys

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KB on Linux, bytes on macOS
    return peak / (2**20 if sys.platform == "darwin" else 2**10)


def _window(lat: np.ndarray) -> dict:
    return {
        "events": int(lat.size),
        "median_ms": float(np.median(lat)) if lat.size else None,
        "mean_ms": float(lat.mean()) if lat.size else None,
        "p95_ms": float(np.percentile(lat, 95)) if lat.size else None,
        "max_ms": float(lat.max()) if lat.size else None,
    }


def bench_soak(
    seconds: float = 3600.0,
    clip_seconds: float = 30.0,
    window_s: float = 300.0,
    plot=None,
    log=print,
    memory_every_s: float = 10.0,
) -> dict:
    """Live ekf for ``seconds`` against the emulators (100 Hz Xbus device, 30 Hz camera), from a
    ``clip_seconds`` simulation played forwards and backwards (:class:`sensors.emulators.Playback`).
    Reports latency in the first and the last ``window_s`` (after the 1 s start-up), their ratio,
    the resident memory every ``memory_every_s`` (at the end of the first window, at the end,
    peak), and writes a figure of both over time to ``plot`` when given."""
    import threading

    memory: list[tuple[float, float]] = []
    stop = threading.Event()

    def on_start(clock):
        def sample_memory():
            while not stop.wait(memory_every_s):
                memory.append((clock(), _rss_mb()))

        memory.append((clock(), _rss_mb()))
        threading.Thread(target=sample_memory, name="memory", daemon=True).start()

    try:
        fusion = _emulated_live(clip_seconds, seconds, on_start=on_start)
    finally:
        stop.set()
    r = fusion.report
    lat, t = np.asarray(r.latencies_ms, float), np.asarray(r.latency_t, float)
    t0 = t[0] + r.settle_s
    first = _window(lat[(t >= t0) & (t < t0 + window_s)])
    last = _window(lat[t >= t[-1] - window_s])
    mem_t, mem = (np.asarray(v) for v in zip(*memory, strict=True))
    at_first = float(mem[np.searchsorted(mem_t, min(t0 + window_s, mem_t[-1]))])
    out = {
        "seconds": seconds,
        "clip_seconds": clip_seconds,
        "window_s": window_s,
        "rows": fusion.rows,
        "events": int(lat.size),
        "first_window": first,
        "last_window": last,
        "median_ratio_last_first": last["median_ms"] / first["median_ms"],
        "mean_ratio_last_first": last["mean_ms"] / first["mean_ms"],
        "p95_ratio_last_first": last["p95_ms"] / first["p95_ms"],
        "rss_start_mb": float(mem[0]),
        "rss_after_first_window_mb": at_first,
        "rss_end_mb": float(mem[-1]),
        "rss_growth_after_first_window_mb": float(mem[-1]) - at_first,
        "peak_rss_mb": max(_peak_rss_mb(), float(mem.max())),
        "backlog_max": int(max(r.backlog)) if len(r.backlog) else 0,
        "memory": [[float(a), float(b)] for a, b in memory],
    }
    log(
        f"soak: live ekf for {seconds:g} s ({out['events']} events, {out['rows']} estimates): latency "
        f"median {first['median_ms']:.2f} -> {last['median_ms']:.2f} ms, mean {first['mean_ms']:.2f} -> "
        f"{last['mean_ms']:.2f} ms, p95 {first['p95_ms']:.2f} -> {last['p95_ms']:.2f} ms (first/last "
        f"{window_s:g} s; ratio of medians {out['median_ratio_last_first']:.3f}); resident memory "
        f"{out['rss_after_first_window_mb']:.0f} MB after the first window, {out['rss_end_mb']:.0f} MB at "
        f"the end, peak {out['peak_rss_mb']:.0f} MB"
    )
    if plot is not None:
        _soak_figure(lat, t, mem_t, mem, window_s, plot)
        log(f"wrote {plot}")
    return out


def _soak_figure(lat, t, mem_t, mem, window_s, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    width = max(1.0, min(60.0, (t[-1] - t[0]) / 30))  # a minute per point on an hour's run
    slot = np.floor((t - t[0]) / width)
    bins = np.unique(slot)
    med = [np.median(lat[slot == b]) for b in bins]
    p95 = [np.percentile(lat[slot == b], 95) for b in bins]
    x = (bins + 0.5) * width / 60.0
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a.plot(x, med, ".-", label="median")
    a.plot(x, p95, ".-", label="95th percentile")
    for x in (window_s / 60, (t[-1] - t[0] - window_s) / 60):
        a.axvline(x, color="grey", lw=0.8, ls=":")
    a.set_ylabel(f"latency per {width:g} s (ms)")
    a.set_ylim(bottom=0)
    a.legend()
    b.plot((mem_t - t[0]) / 60.0, mem, ".-")
    b.set_ylabel("resident memory (MB)")
    b.set_xlabel("minutes")
    fig.suptitle("armtrack live (ekf) against the emulators: soak run")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _wall(argv: list[str], env: dict, cwd, code: str | None = None) -> float:
    """Wall time (s) of ``python -m estimator ARGV`` (or ``python -c CODE``) in a fresh process;
    raises if it fails."""
    import subprocess
    import sys

    command = [sys.executable, "-c", code] if code is not None else [sys.executable, "-m", "estimator", *argv]
    start = time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True, env=env, cwd=cwd)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or [""])[-1]
        raise RuntimeError(f"armtrack {' '.join(argv)} exited {proc.returncode}: {tail}")
    return wall


_IMPORTS = "import jax, jax.numpy, estimator.app.cli, estimator.modes.filters, estimator.replay"


def bench_startup(
    seconds: float = 30.0, modes=("geometric", "ekf", "ukf", "rts", "batch"), help_repeats: int = 3, log=print
) -> dict:
    """Fresh-process wall times: ``armtrack --help`` (median of ``help_repeats``), and per mode
    ``armtrack replay`` of a simulated ``seconds`` s session (no video) with an empty compilation
    cache (cold: everything compiles) and then with the cache that run left (warm). Each mode has a
    cache of its own, so no mode's cold run profits from another's."""
    import tempfile
    from pathlib import Path

    from sensors.simulate import write_simulation

    out: dict = {"seconds": seconds, "help_s": None, "replay": {}}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        session = write_simulation(simulate(seconds=seconds, seed=0, video=False), root / "session")
        env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION")}
        env["ARMTRACK_CACHE_DIR"] = str(root / "unused")
        helps = [_wall(["--help"], env, root) for _ in range(help_repeats)]
        out["help_s"] = float(np.median(helps))
        log(f"armtrack --help: {out['help_s']:.2f} s (median of {help_repeats})")
        # what every replay pays before it reads a file: Python, JAX and the filter modes
        imports = [_wall([], env, root, code=_IMPORTS) for _ in range(help_repeats)]
        out["import_s"] = float(np.median(imports))
        log(
            f"starting Python and importing JAX and the filters: {out['import_s']:.2f} s "
            f"(median of {help_repeats})"
        )
        for name in modes:
            env["ARMTRACK_CACHE_DIR"] = str(root / f"cache-{name}")
            argv = ["replay", str(session), "--mode", name, "--out", str(root / f"est_{name}.csv")]
            argv += ["--metrics", str(root / f"metrics_{name}.json")]
            cold = _wall(argv, env, root)
            warm = _wall(argv, env, root)
            out["replay"][name] = {"cold_s": cold, "warm_s": warm}
            log(f"armtrack replay ({seconds:g} s) --mode {name}: cold {cold:.1f} s, warm cache {warm:.1f} s")
    return out


def bench_demo(seconds: float = 20.0, log=print) -> dict:
    """Wall time (s) of ``armtrack demo --seconds SECONDS`` in a fresh process with an empty
    compilation cache (cold), then with the cache it left (warm)."""
    import tempfile
    from pathlib import Path

    out: dict = {"seconds": seconds}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COMPILATION")}
        env["ARMTRACK_CACHE_DIR"] = str(root / "cache")
        for run in ("cold", "warm"):
            argv = ["demo", "--out", str(root / f"demo-{run}"), "--seconds", f"{seconds:g}"]
            out[f"{run}_s"] = _wall(argv, env, root)
        log(f"armtrack demo ({seconds:g} s): cold {out['cold_s']:.1f} s, warm cache {out['warm_s']:.1f} s")
    return out


def bench_archive(n_sessions: int = 32, seconds: float = 30.0, workers=(None, 1, 2), log=print) -> dict:
    """``ekf`` over an archive of ``n_sessions`` simulated sessions of about ``seconds`` s (copies
    of 4 simulations, 28-32 s long), chunks of 16, in sessions per minute: this process (None) and
    local Dask clusters of 1 and 2 worker processes (each starts, compiles or loads its programs
    and then fuses; the clusters' start-up is counted). A warm-up run in this process first fills
    the compilation cache (the command line's, which the workers share), so that every setting
    starts from the same cache."""
    import shutil
    import tempfile
    from pathlib import Path

    from estimator.app.archive import replay_archive
    from sensors.simulate import write_simulation

    out: dict = {"sessions": n_sessions, "runs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "archive"
        protos = [
            write_simulation(
                simulate(seconds=seconds - 2.0 + 4.0 * k / 3, seed=k, video=False), Path(tmp) / f"p{k}"
            )
            for k in range(4)
        ]
        for i in range(n_sessions):
            shutil.copytree(protos[i % 4], root / f"s{i:04d}")
        replay_archive(root, "ekf", out=Path(tmp) / "warmup")
        for w in workers:
            start = time.perf_counter()
            rows = replay_archive(root, "ekf", out=Path(tmp) / f"out-{w}", workers=w)
            wall = time.perf_counter() - start
            ok = sum(r["status"] == "ok" for r in rows)
            name = "this process" if w is None else f"{w} Dask worker{'s' if w > 1 else ''}"
            out["runs"][name] = {"wall_s": wall, "sessions_per_minute": 60.0 * ok / wall, "ok": ok}
            log(
                f"archive of {n_sessions} sessions (ekf), {name}: {wall:.1f} s = "
                f"{60.0 * ok / wall:.0f} sessions/min"
            )
    return out


# The start-up issue's targets: (figure, where it is in the results, target, "max" or "min", unit)
TARGETS = (
    ("replay --mode ekf (30 s), warm", ("startup", "replay", "ekf", "warm_s"), 1.0, "max", "s"),
    ("replay --mode ekf (30 s), cold", ("startup", "replay", "ekf", "cold_s"), 5.0, "max", "s"),
    ("replay --mode rts (30 s), warm", ("startup", "replay", "rts", "warm_s"), 1.2, "max", "s"),
    ("replay --mode batch (30 s), warm", ("startup", "replay", "batch", "warm_s"), 3.0, "max", "s"),
    ("replay --mode batch (30 s), cold", ("startup", "replay", "batch", "cold_s"), 15.0, "max", "s"),
    ("batch on a 600 s session, after compilation", ("batch", "600", "warm_s"), 20.0, "max", "s"),
    ("armtrack demo (20 s), cold", ("demo", "cold_s"), 30.0, "max", "s"),
    ("batched ekf, default settings", ("many", "steps_per_s"), 1.2e6, "min", "steps/s"),
    ("batched ekf / filterpy, same run", ("many", "speedup"), 1000.0, "min", "x"),
)


def _find(results: dict, path):
    for key in path:
        if not isinstance(results, dict) or key not in results:
            return None
        results = results[key]
    return results


def _value(x: float, unit: str) -> str:
    if unit == "steps/s":
        return f"{x:,.0f} steps/s"
    return f"{x:.0f}x" if unit == "x" else f"{x:.2f} s"


def _hindrance(path: tuple, results: dict) -> str:
    """What stands in the way of a missed target (its figure's ``path`` in the results), from the
    run's own figures."""
    st = results.get("startup", {})
    if path[0] == "startup" and path[-1] == "warm_s" and st.get("import_s") is not None:
        return f"starting Python and importing JAX and the filters alone takes {st['import_s']:.2f} s"
    if path[0] == "startup" and path[-1] == "cold_s":
        r = st["replay"][path[2]]
        if "warm_s" in r:
            compiling = r["cold_s"] - r["warm_s"]
            return f"compiling (cold - warm) takes {compiling:.1f} s: XLA's compile of the fusion's programs"
    if path[0] == "batch":
        b = results["batch"]["600"]
        return (
            f"{b['steps']} Levenberg-Marquardt steps of {b['warm_s'] / max(b['steps'], 1):.2f} s each "
            f"on {b['events']} events ({b['status'].split('.')[0].lower()}; docs/guide/startup.md: "
            "the forearm's deviation against the heading bias)"
        )
    if path == ("many", "speedup"):
        many = results["many"]
        need = 1000.0 * many["filterpy_steps_per_s"]
        lanes = many.get("lanes", {}).get("steps_per_s")
        extra = f", the opt-in lanes batching {lanes:,.0f}" if lanes else ""
        return (
            f"filterpy runs {many['filterpy_steps_per_s']:,.0f} steps/s here: 1000x needs {need:,.0f}; "
            f"the default batching reaches {many['steps_per_s']:,.0f}{extra}"
        )
    if path == ("many", "steps_per_s"):
        feats = results.get("features", {})
        costs = [f"{k[8:]} {100 * v['cost']:.0f} %" for k, v in feats.items() if k.startswith("without ")]
        if costs:
            return "the default's blocks cost (bench features): " + ", ".join(costs)
    return ""


def bench_targets(results: dict, log=print) -> list[dict]:
    """Each of :data:`TARGETS` that the run measured, against its target, with what stands in
    the way of a missed one (measured in the same run where it can be)."""
    rows = []
    for name, path, target, kind, unit in TARGETS:
        value = _find(results, path)
        if value is None:
            continue
        met = value <= target if kind == "max" else value >= target
        rows.append(
            {
                "figure": name,
                "value": float(value),
                "target": target,
                "unit": unit,
                "kind": kind,
                "met": bool(met),
                "hindrance": "" if met else _hindrance(path, results),
            }
        )
    if rows:
        width = max(len(r["figure"]) for r in rows)
        log("targets:")
        for r in rows:
            sign = "<=" if r["kind"] == "max" else ">="
            state = "met" if r["met"] else "NOT MET"
            value, target = _value(r["value"], r["unit"]), _value(r["target"], r["unit"])
            line = f"  {r['figure']:<{width}}  {value:>16}  target {sign} {target}: {state}"
            log(line + (f" ({r['hindrance']})" if r["hindrance"] else ""))
    return rows
