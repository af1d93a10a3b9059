"""The command line's fusion: demo, replay, sweep, tune, replay-all, evaluate."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from estimator.app.cli.common import (
    _IDEAL_ARM_HELP,
    _REALISTIC_HELP,
    _UNMODELLED_HELP,
    UsageError,
    _add_bad_rows,
    _add_sensor_option,
    _known_mode,
    _load_params,
    _load_sensors,
    _mode,
    _output,
    _read_session,
    _report_dropped,
    _sim_overrides,
    _warn,
    _write_json,
)


def add_parsers(sub) -> None:
    """The demo, replay, sweep, tune, replay-all, evaluate commands."""
    _add_demo(sub)
    _add_replay(sub)
    _add_sweep(sub)
    _add_tune(sub)
    _add_replay_all(sub)
    _add_evaluate(sub)


def _add_demo(sub) -> None:
    d = sub.add_parser("demo", help="simulate the default session, track, fuse with every mode, report")
    d.add_argument(
        "--out", type=Path, default=Path("armtrack-demo"), help="output folder (default: armtrack-demo)"
    )
    d.add_argument("--seconds", type=float, default=20.0, help="session length (s)")
    d.add_argument("--seed", type=int, default=0, help="random seed")
    d.add_argument(
        "--exercise",
        default="reach",
        help="reach, elbow_flexion, abduction, mixed, calibration or extremes (robustness tests)",
    )
    d.add_argument("--unmodelled-errors", action="store_true", help=_UNMODELLED_HELP)
    d.add_argument("--realistic-setup", action="store_true", help=_REALISTIC_HELP)
    d.add_argument("--ideal-arm", action="store_true", help=_IDEAL_ARM_HELP)
    d.add_argument("--params", type=Path, help="parameters for the filter modes from a JSON file")


def _add_replay(sub) -> None:
    from estimator.modes import RECOMMENDED_MODE, available_modes

    r = sub.add_parser("replay", help="fuse a session")
    r.add_argument("session", type=Path)
    r.add_argument(
        "--mode",
        default=RECOMMENDED_MODE,
        help=f"one of: {', '.join(available_modes())} (default: {RECOMMENDED_MODE}, the recommended one)",
    )
    r.add_argument("--out", type=Path, help="EST.csv path (default: SESSION/est_MODE.csv)")
    r.add_argument("--metrics", type=Path, help="metrics JSON path (default: SESSION/metrics_MODE.json)")
    r.add_argument(
        "--plot",
        type=Path,
        help="write a plot here: positions against the truth with ±2σ bands, errors, flexion, lost frames",
    )
    r.add_argument(
        "--camera-model",
        choices=("pixel", "ray_sphere"),
        help="camera measurement model of a filter mode (default: pixel, or the --params file's)",
    )
    r.add_argument("--params", type=Path, help="mode parameters from a JSON file (e.g. from `armtrack tune`)")
    r.add_argument(
        "--shoulder",
        choices=("fixed", "free"),
        help="a filter mode's shoulder: fixed at S's origin (default) or free (needs imu.csv's acc_*/gyr_* "
        "or camera.csv's shoulder_u/v; EST.csv gains shoulder_x,y,z)",
    )
    r.add_argument(
        "--imu-model",
        choices=("euler", "both", "raw"),
        help="a filter mode's IMU: the device's orientation (euler, default), with imu.csv's raw gyr_* "
        "and acc_* as well (both), or those instead of it (raw); with both/raw, mag_* columns add the "
        "magnetometer's heading",
    )
    r.add_argument(
        "--branches",
        type=int,
        choices=(1, 2),
        help="a filter mode's ray-sphere branches: 1 (default), or 2: where the camera's ray meets the "
        "forearm's sphere twice, hold both as hypotheses (the hand near the face)",
    )
    r.add_argument(
        "--noise-adaptation",
        action="store_true",
        help="a filter mode learns the camera noise's scale from the innovations (pixels noisier than "
        "pixel_noise_px); metrics gain camera_noise_px",
    )
    _add_sensor_option(r, "fused as well (filter modes only)")
    _add_bad_rows(r)


def _add_sweep(sub) -> None:
    w = sub.add_parser("sweep", help="one mode over many sessions and parameter settings (batched)")
    w.add_argument("sessions", type=Path, nargs="+")
    w.add_argument("--mode", required=True)
    w.add_argument(
        "--param",
        action="append",
        default=[],
        type=_param_range,
        metavar="NAME=V1,V2,...",
        help="a parameter and its values; several --param give their product",
    )
    w.add_argument("--params", type=Path, help="base mode parameters from a JSON file")
    w.add_argument(
        "--batching",
        choices=("vmap", "lanes"),
        default="vmap",
        help="how the filter is vectorised over the jobs: jax.vmap, or the experimental batch-last "
        "interpreter (faster on CPU; `armtrack bench --what many` measures both)",
    )
    w.add_argument(
        "--out", type=Path, default=Path("sweep"), help="writes OUT.csv and OUT.json (default: sweep)"
    )
    _add_bad_rows(w)


def _add_tune(sub) -> None:
    u = sub.add_parser("tune", help="learn a filter's noise parameters by maximum likelihood")
    u.add_argument("sessions", type=Path, nargs="+")
    u.add_argument("--mode", default="ekf")
    u.add_argument("--out", type=Path, required=True, help="params JSON to write (for --params)")
    u.add_argument(
        "--names",
        default="imu_noise_deg,pixel_noise_px,q_rotation,q_flexion",
        help="parameters to learn, comma-separated (no spaces)",
    )
    u.add_argument("--params", type=Path, help="starting parameters from a JSON file")
    u.add_argument("--max-steps", type=int, default=60, help="optimiser steps at most")
    _add_bad_rows(u)


def _add_replay_all(sub) -> None:
    from estimator.modes import available_modes

    ra = sub.add_parser(
        "replay-all", help="fuse every session under a folder (an archive), here or on a Dask cluster"
    )
    ra.add_argument("root", type=Path, help="folder searched for session folders (with session.json)")
    ra.add_argument("--mode", required=True, help=f"one of: {', '.join(available_modes())}")
    ra.add_argument("--params", type=Path, help="mode parameters from a JSON file")
    ra.add_argument(
        "--out",
        type=Path,
        help="write each session's est_MODE.csv and metrics_MODE.json under this folder, at the "
        "session's path relative to ROOT (default: in the session folders, as replay does)",
    )
    ra.add_argument(
        "--summary", type=Path, help="summary table, one row per session (default: ROOT/replay-all_MODE.csv)"
    )
    ra.add_argument("--chunk", type=int, default=16, help="sessions per vectorised run (and per Dask task)")
    ra.add_argument(
        "--workers",
        type=int,
        help="run on a local Dask cluster of this many processes (needs armtrack[archive])",
    )
    ra.add_argument(
        "--scheduler", help="run on the Dask cluster whose scheduler is at this address (tcp://HOST:PORT)"
    )
    _add_bad_rows(ra)


def _add_evaluate(sub) -> None:
    ev = sub.add_parser("evaluate", help="errors of an estimate against truth (cm, flexion in deg)")
    ev.add_argument("estimate", type=Path, help="EST.csv from replay")
    ev.add_argument("truth", type=Path, help="truth.csv (e.g. from import-mocap)")
    ev.add_argument(
        "--align",
        default="none",
        choices=("none", "rigid", "rigid+lag"),
        help="first fit the estimate onto the truth by a rotation and shift (and a clock lag): for a truth"
        " in a frame of its own (a lab's markers); refused where the truth shares the estimate's frame"
        " (a simulated or virtual-sensor session), where it would fit real errors away",
    )
    ev.add_argument("--max-lag", type=float, default=2.0, help="largest clock offset searched (s)")
    ev.add_argument("--out", type=Path, help="write the errors as JSON")
    _add_bad_rows(ev)


def _param_range(text: str) -> tuple[str, list[float]]:
    name, sep, values = text.partition("=")
    try:
        parsed = [float(v) for v in values.split(",")] if sep else []
    except ValueError:
        parsed = []
    if not name or not parsed:
        raise argparse.ArgumentTypeError(f"expected NAME=V1,V2,... with numbers, got {text!r}")
    return name.strip(), parsed


def _print_table(rows: list[dict], file=None) -> None:
    file = file or sys.stdout
    widths = (("mode", 11), ("elbow mean", 11), ("elbow p95", 10), ("wrist mean", 11), ("wrist p95", 10))
    widths += (("wrist max", 10), ("frames", 8), ("time s", 8))
    head = "".join(f"{name:<{w}}" if i == 0 else f"{name:>{w}}" for i, (name, w) in enumerate(widths))
    print(head, file=file)
    print("-" * len(head), file=file)
    for m in rows:
        e, w = m.get("elbow", {}), m.get("wrist", {})
        cell = lambda d, k: f"{d[k]:.2f}" if k in d else "-"  # noqa: E731
        print(
            f"{m['mode']:<11}{cell(e, 'mean_cm'):>11}{cell(e, 'p95_cm'):>10}{cell(w, 'mean_cm'):>11}"
            f"{cell(w, 'p95_cm'):>10}{cell(w, 'max_cm'):>10}{m['frames_with_wrist']:>8}"
            f"{m['runtime_s']:>8.2f}",
            file=file,
        )
    print(
        "errors in cm against the truth (frame S); wrist frames = frames with an estimate",
        file=file,
    )


def _with_sensors(mode, specs: list[str]):
    """``mode`` fusing the sensors of ``--sensor`` as well (a usage error for a mode that fuses no
    sensors of its own)."""
    if not specs:
        return mode

    from estimator.modes.filters import ArmFilterMode

    if not isinstance(mode, ArmFilterMode):
        raise UsageError(f"--sensor: mode {mode.name!r} fuses no other sensors; use ekf, ukf, rts or batch")
    return dataclasses.replace(mode, extra_sensors=(*mode.extra_sensors, *_load_sensors(specs)))


def _cmd_demo(args) -> int:
    from estimator.analysis.metrics import write_estimates
    from estimator.app.plot import plot_comparison
    from estimator.fusion.reach import ArmReach
    from estimator.modes import available_modes, mode_from_params
    from estimator.replay import replay
    from sensors.camshift import track_session, tracking_errors
    from sensors.session import CAMERA_SCHEMA, read_session, read_table, write_table
    from sensors.simulate import simulate, write_simulation

    start = time.perf_counter()
    out: Path = args.out
    folder = out / "session"
    sim = simulate(seconds=args.seconds, seed=args.seed, exercise=args.exercise, **_sim_overrides(args))
    write_simulation(sim, folder, overwrite=True)
    print(f"simulated {args.seconds:g} s of '{args.exercise}' (seed {args.seed}) with video -> {folder}")
    session = read_session(folder)
    table = track_session(session, reach=ArmReach(session))  # where the IMU's arm can put the band
    write_table(folder / "camera.csv", table)
    tracking = tracking_errors(table, read_table(folder / "truth_camera.csv", CAMERA_SCHEMA))
    print(
        f"CAMSHIFT: {tracking['frames']} frames, {tracking['lost']} lost, "
        f"median error {tracking['median_px']:.2f} px (p95 {tracking['p95_px']:.2f} px)"
    )
    session = read_session(folder)
    results, rows = {}, []
    params = _load_params(args.params)
    if args.ideal_arm:  # its shoulder joint does not move with the humerus
        params = {"shoulder_rhythm": False, **params}
    for name in available_modes():
        mode, _ = mode_from_params(name, params)
        rep = replay(session, mode)
        write_estimates(out / f"est_{name}.csv", rep.result, mode.probabilistic)
        results[name] = rep.result
        rows.append(rep.metrics)
    print()
    _print_table(rows)
    _write_json(out / "metrics.json", {"session": str(folder), "tracking": tracking, "modes": rows})
    plot_comparison(
        results,
        session.truth,
        out / "comparison.png",
        title=f"armtrack demo: simulated {args.exercise} (seed {args.seed}), every mode against the truth",
        camera=table,
    )
    print(
        f"\nwrote {out / 'metrics.json'} and {out / 'comparison.png'} in {time.perf_counter() - start:.1f} s"
    )
    return 0


def _cmd_replay(args) -> int:

    params = _load_params(args.params)
    flags = {}  # a flag asks for a setting: a mode without it refuses it (the file's are listed)
    if args.camera_model:
        flags["camera_model"] = args.camera_model
    if args.shoulder:
        flags["shoulder"] = args.shoulder
    if args.imu_model:
        flags["imu_model"] = args.imu_model
    if args.branches:
        flags["branches"] = args.branches
    if args.noise_adaptation:
        flags["noise_adaptation"] = True
    _known_mode(args.mode)
    session = _read_session(args, args.session)  # bad input is refused before the mode's JAX start-up
    est = _output(args.out or args.session / f"est_{args.mode}.csv", "--out")
    met = _output(args.metrics or args.session / f"metrics_{args.mode}.json", "--metrics")
    _output(args.plot, "--plot")
    from estimator.modes import get_mode

    get_mode(args.mode, **flags)  # a flag the mode does not take: one line, exit 2
    mode = _with_sensors(_mode(args.mode, {**params, **flags}), args.sensor)
    from estimator.analysis.metrics import write_estimates
    from estimator.replay import replay

    warnings = _warn(session)
    rep = replay(session, mode)
    warnings += _warn(session, rep.metrics)
    if warnings:
        rep.metrics["warnings"] = [str(w) for w in warnings]
    write_estimates(est, rep.result, mode.probabilistic)
    _write_json(met, rep.metrics)
    if args.plot:
        from estimator.app.plot import plot_comparison

        title = f"{args.session.name}: the {mode.name} mode's elbow and wrist"
        plot_comparison({mode.name: rep.result}, session.truth, args.plot, title=title, camera=session.camera)
    if session.truth is not None:
        _print_table([rep.metrics])
    print(f"wrote {est}, {met}" + (f" and the plot {args.plot}" if args.plot else ""))
    return 0


def _cmd_sweep(args) -> int:
    from tqdm import tqdm

    from estimator.many import parameter_grid, replay_many, sweep_rows, sweep_table
    from estimator.modes import ModeParameterError, get_mode
    from sensors.session import write_table

    mode = get_mode(args.mode, **_load_params(args.params))
    names = [n for n, _ in args.param]
    if len(set(names)) != len(names):
        raise ModeParameterError("each --param name may be given once")
    grid = parameter_grid(dict(args.param)) if args.param else [{}]
    for setting in grid[:1]:
        get_mode(args.mode, **{**_load_params(args.params), **setting})  # clear error on a bad name
    sessions = [_read_session(args, p) for p in args.sessions]
    _output(args.out.with_suffix(".csv"), "--out")
    with tqdm(total=len(sessions) * len(grid), desc=f"sweep {mode.name}", unit="run", disable=None) as bar:
        progress = lambda done, total: bar.update(done - bar.n)  # noqa: E731
        results = replay_many(sessions, mode, grid, progress=progress, batching=args.batching)
    rows = sweep_rows([str(p) for p in args.sessions], results)
    table = sweep_table(rows)
    csv_path, json_path = args.out.with_suffix(".csv"), args.out.with_suffix(".json")
    write_table(csv_path, table)
    _write_json(json_path, {"mode": mode.name, "rows": rows})
    head = (
        f"{'session':<28}"
        + "".join(f"{n:>16}" for n in names)
        + f"{'elbow mean':>12}{'wrist mean':>12}{'wrist p95':>11}"
    )
    print(head)
    for r in rows:
        cells = "".join(f"{r[n]:>16g}" for n in names)
        fmt = lambda v: f"{v:.2f}" if v is not None else "-"  # noqa: E731
        print(
            f"{Path(r['session']).name[:27]:<28}{cells}{fmt(r['elbow_mean_cm']):>12}{fmt(r['wrist_mean_cm']):>12}"
            f"{fmt(r['wrist_p95_cm']):>11}"
        )
    print(f"wrote {csv_path} and {json_path}")
    return 0


def _cmd_tune(args) -> int:
    from estimator.calibrate.tune import tune
    from estimator.modes import get_mode

    mode = get_mode(args.mode, **_load_params(args.params))
    sessions = [_read_session(args, p) for p in args.sessions]
    _output(args.out, "--out")
    names = [n.strip() for n in args.names.split(",") if n.strip()]
    print(f"tuning {', '.join(names)} of {mode.name} on {len(sessions)} session(s)...")
    start = time.perf_counter()
    res = tune(sessions, mode, names, max_steps=args.max_steps)
    out = {
        "mode": mode.name,
        "params": res.params,
        "initial": res.initial,
        "log_likelihood_per_event": res.log_likelihood_per_event,
        "initial_log_likelihood_per_event": res.initial_log_likelihood_per_event,
        "converged": res.converged,
        "message": res.message,
        "steps": res.steps,
        "sessions": [str(p) for p in args.sessions],
    }
    _write_json(args.out, out)
    for name in names:
        print(f"  {name:<16} {res.initial[name]:>10.4g} -> {res.params[name]:.4g}")
    took = f"{res.steps} steps in {time.perf_counter() - start:.1f} s"
    if not res.converged:  # the values reached are kept, marked "converged": false
        raise UsageError(
            f"tune did not converge: {res.message}; {took}; the values reached are in {args.out}"
        )
    print(f"converged after {took}; wrote {args.out}")
    return 0


def _cmd_replay_all(args) -> int:
    from tqdm import tqdm

    from estimator.app.archive import find_sessions, replay_archive, summary_table
    from sensors.session import write_table

    params = _load_params(args.params)
    _known_mode(args.mode)
    if args.chunk < 1:
        raise UsageError(f"--chunk: expected 1 or more, got {args.chunk}")
    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers: expected 1 or more, got {args.workers}")
    if args.workers is not None and args.scheduler is not None:
        raise UsageError("--workers and --scheduler: give one (a local cluster, or an existing one)")
    if args.workers is not None or args.scheduler is not None:
        import importlib.util

        if importlib.util.find_spec("distributed") is None:
            raise UsageError("--workers/--scheduler need dask.distributed: pip install 'armtrack[archive]'")
    total = len(find_sessions(args.root))
    summary = _output(args.summary or args.root / f"replay-all_{args.mode}.csv", "--summary")
    bar = tqdm(total=total, unit="session", file=sys.stderr, disable=None)

    def progress(done, _total):
        bar.update(done - bar.n)

    start = time.perf_counter()
    try:
        rows = replay_archive(
            args.root,
            args.mode,
            params,
            out=args.out,
            chunk_size=args.chunk,
            workers=args.workers,
            scheduler=args.scheduler,
            cache=not args.no_cache,
            progress=progress,
            on_bad_rows=args.on_bad_rows,
        )
    finally:
        bar.close()
    wall = time.perf_counter() - start
    write_table(summary, summary_table(rows))
    failed = [r for r in rows if r["status"] != "ok"]
    for r in failed:
        print(f"warning: {r['session']}: {r['error']}", file=sys.stderr)
    skipped = [r for r in rows if r.get("dropped_rows")]
    if skipped:
        print(
            f"warning: rows dropped (--on-bad-rows drop) in {len(skipped)} session(s): "
            + ", ".join(f"{r['session']} ({r['dropped_rows']})" for r in skipped[:5])
            + (", ..." if len(skipped) > 5 else "")
            + f"; see their metrics_{args.mode}.json",
            file=sys.stderr,
        )
    print(
        f"{len(rows) - len(failed)} of {len(rows)} sessions fused with {args.mode} in {wall:.1f} s "
        f"({60 * len(rows) / wall:.1f} sessions/min); wrote {summary}"
    )
    return 0


def _cmd_evaluate(args) -> int:
    from estimator.analysis.evaluate import evaluate_files

    _output(args.out, "--out")
    if args.align != "none":
        _refuse_alignment_in_a_shared_frame(args.truth)
    out = evaluate_files(args.estimate, args.truth, args.align, args.max_lag, args.on_bad_rows)
    for path, summary in out.get("dropped_rows", {}).items():
        _report_dropped(path, summary)
    e, w, f = out["elbow"], out["wrist"], out["elbow_flexion"]
    cell = lambda d, k: f"{d[k]:.2f}" if k in d else "-"  # noqa: E731
    print(f"{'':<16}{'mean':>8}{'rmse':>8}{'p95':>8}{'max':>8}{'frames':>8}")
    for name, d, unit in (("elbow (cm)", e, "cm"), ("wrist (cm)", w, "cm"), ("flexion (deg)", f, "deg")):
        mean = "mean_abs_deg" if unit == "deg" else "mean_cm"
        print(
            f"{name:<16}{cell(d, mean):>8}{cell(d, 'rmse_' + unit):>8}{cell(d, 'p95_' + unit):>8}"
            f"{cell(d, 'max_' + unit):>8}{d.get('frames', 0):>8}"
        )
    if "alignment" in out:
        a = out["alignment"]
        print(
            f"aligned: rotation {a['rotation_deg']:.2f} deg, "
            f"translation {100 * np.linalg.norm(a['t_m']):.1f} cm, "
            f"lag {a['lag_s']:+.3f} s"
        )
    if args.out:
        _write_json(args.out, out)
        print(f"wrote {args.out}")
    return 0


def _refuse_alignment_in_a_shared_frame(truth: Path) -> None:
    """A usage error where ``truth`` is a session's own truth.csv in the estimate's frame S: a
    simulation's, or motion capture imported with virtual sensors (whose camera and IMU were
    placed in the truth's frame)."""
    meta_path = truth.parent / "session.json"
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, ValueError):
        return  # not a session's truth: its frame is its own
    kind = next((k for k in ("simulation", "virtual_sensors") if isinstance(meta, dict) and k in meta), None)
    if kind is not None:
        raise UsageError(
            f"--align: {truth} shares the estimate's frame S ({meta_path} has a '{kind}' block); an"
            " alignment would fit real errors away: use --align none"
        )


COMMANDS = {
    "demo": _cmd_demo,
    "replay": _cmd_replay,
    "sweep": _cmd_sweep,
    "tune": _cmd_tune,
    "replay-all": _cmd_replay_all,
    "evaluate": _cmd_evaluate,
}
