"""The ``armtrack`` command line (also ``python -m estimator``).

Exit status: 0 on success, 2 on bad input or usage (one line on stderr, no traceback), 1 on an
internal error. Modes are looked up in the registry, so a new mode needs no change here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
import traceback
from pathlib import Path

import numpy as np

__all__ = ["main"]


class UsageError(Exception):
    """Bad input from the command line: exit status 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, status 2 (argparse prints usage too: keep it short)
        raise UsageError(message)


def _roi(text: str) -> tuple[int, int, int, int]:
    try:
        parts = tuple(int(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,W,H in pixels, got {text!r}") from None
    if len(parts) != 4 or parts[2] <= 0 or parts[3] <= 0:
        raise argparse.ArgumentTypeError(f"expected X,Y,W,H with W, H > 0, got {text!r}")
    return parts


_UNMODELLED_HELP = (
    "add what a real set-up has beyond sensor noise: sensor mounting error, shoulder motion, "
    "camera pose calibration error"
)


def _sim_overrides(args) -> dict:
    from sensors.simulate import UNMODELLED_ERRORS

    return dict(UNMODELLED_ERRORS) if args.unmodelled_errors else {}


def _param_range(text: str) -> tuple[str, list[float]]:
    name, sep, values = text.partition("=")
    try:
        parsed = [float(v) for v in values.split(",")] if sep else []
    except ValueError:
        parsed = []
    if not name or not parsed:
        raise argparse.ArgumentTypeError(f"expected NAME=V1,V2,... with numbers, got {text!r}")
    return name.strip(), parsed


def _load_params(path: Path | None) -> dict:
    """Mode parameters from a JSON object; a file written by `armtrack tune` keeps them in 'params'."""
    from sensors.session import SessionError, read_json

    if path is None:
        return {}
    obj = read_json(path)
    obj = obj.get("params", obj) if isinstance(obj, dict) else obj
    if not isinstance(obj, dict) or not all(isinstance(v, int | float | str | bool) for v in obj.values()):
        raise SessionError(f"{path}: expected a JSON object of parameter names to values")
    return obj


def _build_parser() -> argparse.ArgumentParser:
    from estimator.modes import available_modes

    p = _Parser(prog="armtrack", description="3D arm tracking from one upper-arm IMU and one camera.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    d = sub.add_parser("demo", help="simulate the default session, track, fuse with every mode, report")
    d.add_argument(
        "--out", type=Path, default=Path("armtrack-demo"), help="output folder (default: armtrack-demo)"
    )
    d.add_argument("--seconds", type=float, default=20.0, help="session length (s)")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--exercise", default="reach")
    d.add_argument("--unmodelled-errors", action="store_true", help=_UNMODELLED_HELP)
    d.add_argument("--params", type=Path, help="parameters for the filter modes from a JSON file")

    s = sub.add_parser("simulate", help="write a synthetic session folder")
    s.add_argument("out_dir", type=Path)
    s.add_argument("--seconds", type=float, default=20.0)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--exercise", default="reach", help="reach, elbow_flexion, abduction or mixed")
    s.add_argument(
        "--no-video", action="store_true", help="write camera.csv from the projected truth instead"
    )
    s.add_argument("--unmodelled-errors", action="store_true", help=_UNMODELLED_HELP)

    t = sub.add_parser("track", help="CAMSHIFT over the session's video, writes SESSION/camera.csv")
    t.add_argument("session", type=Path)
    t.add_argument("--roi", type=_roi, help="X,Y,W,H of the band in the first frame (px)")

    r = sub.add_parser("replay", help="fuse a session")
    r.add_argument("session", type=Path)
    r.add_argument("--mode", required=True, help=f"one of: {', '.join(available_modes())}")
    r.add_argument("--out", type=Path, help="EST.csv path (default: SESSION/est_MODE.csv)")
    r.add_argument("--metrics", type=Path, help="metrics JSON path (default: SESSION/metrics_MODE.json)")
    r.add_argument("--plot", type=Path, help="write the Fig. 11 comparison plot here")
    r.add_argument(
        "--camera-model", choices=("pixel", "ray_sphere"), help="camera measurement model of a filter mode"
    )
    r.add_argument("--params", type=Path, help="mode parameters from a JSON file (e.g. from `armtrack tune`)")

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
        "--out", type=Path, default=Path("sweep"), help="writes OUT.csv and OUT.json (default: sweep)"
    )

    u = sub.add_parser("tune", help="learn a filter's noise parameters by maximum likelihood")
    u.add_argument("sessions", type=Path, nargs="+")
    u.add_argument("--mode", default="ekf")
    u.add_argument("--out", type=Path, required=True, help="params JSON to write (for --params)")
    u.add_argument(
        "--names", default="imu_noise_deg,pixel_noise_px,q_rotation,q_flexion", help="parameters to learn"
    )
    u.add_argument("--params", type=Path, help="starting parameters from a JSON file")
    u.add_argument("--max-steps", type=int, default=60)

    b = sub.add_parser("bench", help="benchmarks: batched filter throughput against filterpy")
    b.add_argument("--sessions", type=int, default=256, help="sessions for the batched filter benchmark")
    b.add_argument("--out", type=Path, help="write the numbers as JSON")
    return p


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
        "errors in cm against the simulated truth (frame S); wrist frames = frames with an estimate",
        file=file,
    )


def _write_json(path: Path, obj) -> None:
    from sensors.session import atomic_write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def _cmd_simulate(args) -> int:
    from sensors.simulate import simulate, write_simulation

    start = time.perf_counter()
    sim = simulate(
        seconds=args.seconds,
        seed=args.seed,
        exercise=args.exercise,
        video=not args.no_video,
        **_sim_overrides(args),
    )
    folder = write_simulation(sim, args.out_dir)
    took = time.perf_counter() - start
    print(f"wrote {folder} ({args.exercise}, {args.seconds:g} s, seed {args.seed}) in {took:.1f} s")
    return 0


def _cmd_track(args) -> int:
    from sensors.camshift import track_session
    from sensors.session import read_session, write_table

    session = read_session(args.session)
    table = track_session(session, args.roi)
    write_table(args.session / "camera.csv", table)
    lost = int(sum(1 for u in table["u"] if u != u))
    print(f"tracked {len(table)} frames ({lost} lost) -> {args.session / 'camera.csv'}")
    return 0


def _cmd_replay(args) -> int:
    from estimator.metrics import write_estimates
    from estimator.modes import get_mode
    from estimator.plot import plot_comparison
    from estimator.replay import replay
    from sensors.session import read_session

    params = _load_params(args.params)
    if args.camera_model:
        params["camera_model"] = args.camera_model
    mode = get_mode(args.mode, **params)
    session = read_session(args.session)
    rep = replay(session, mode)
    est = args.out or args.session / f"est_{mode.name}.csv"
    met = args.metrics or args.session / f"metrics_{mode.name}.json"
    est.parent.mkdir(parents=True, exist_ok=True)
    write_estimates(est, rep.result, mode.probabilistic)
    _write_json(met, rep.metrics)
    if args.plot:
        plot_comparison(
            {mode.name: rep.result}, session.truth, args.plot, title=f"{args.session.name}: {mode.name}"
        )
    if session.truth is not None:
        _print_table([rep.metrics])
    print(f"wrote {est} and {met}")
    return 0


def _cmd_demo(args) -> int:
    import numpy as np

    from estimator.metrics import write_estimates
    from estimator.modes import available_modes, get_mode
    from estimator.plot import plot_comparison
    from estimator.replay import replay
    from sensors.camshift import track_session
    from sensors.session import CAMERA_SCHEMA, read_session, read_table, write_table
    from sensors.simulate import simulate, write_simulation

    start = time.perf_counter()
    out: Path = args.out
    folder = out / "session"
    sim = simulate(seconds=args.seconds, seed=args.seed, exercise=args.exercise, **_sim_overrides(args))
    write_simulation(sim, folder, overwrite=True)
    print(f"simulated {args.seconds:g} s of '{args.exercise}' (seed {args.seed}) with video -> {folder}")
    session = read_session(folder)
    table = track_session(session)
    write_table(folder / "camera.csv", table)
    truth_px = read_table(folder / "truth_camera.csv", CAMERA_SCHEMA)
    err = np.linalg.norm(table.stack("u", "v") - truth_px.stack("u", "v"), axis=1)
    tracking = {
        "frames": len(table),
        "lost": int(np.isnan(err).sum()),
        "median_px": float(np.nanmedian(err)),
        "p95_px": float(np.nanpercentile(err, 95)),
    }
    print(
        f"CAMSHIFT: {tracking['frames']} frames, {tracking['lost']} lost, "
        f"median error {tracking['median_px']:.2f} px (p95 {tracking['p95_px']:.2f} px)"
    )
    session = read_session(folder)
    results, rows = {}, []
    params = _load_params(args.params)
    for name in available_modes():
        accepted = {f.name for f in dataclasses.fields(get_mode(name))}
        mode = get_mode(name, **{k: v for k, v in params.items() if k in accepted})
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
        title=f"armtrack demo: {args.exercise}, seed {args.seed}",
    )
    print(
        f"\nwrote {out / 'metrics.json'} and {out / 'comparison.png'} in {time.perf_counter() - start:.1f} s"
    )
    return 0


def _cmd_sweep(args) -> int:
    from tqdm import tqdm

    from estimator.many import parameter_grid, replay_many
    from estimator.modes import ModeParameterError, get_mode
    from sensors.session import Table, read_session, write_table

    mode = get_mode(args.mode, **_load_params(args.params))
    names = [n for n, _ in args.param]
    if len(set(names)) != len(names):
        raise ModeParameterError("each --param name may be given once")
    grid = parameter_grid(dict(args.param)) if args.param else [{}]
    for setting in grid[:1]:
        get_mode(args.mode, **{**_load_params(args.params), **setting})  # clear error on a bad name
    sessions = [read_session(p) for p in args.sessions]
    with tqdm(total=len(sessions) * len(grid), desc=f"sweep {mode.name}", unit="run", disable=None) as bar:
        results = replay_many(sessions, mode, grid, progress=lambda done, total: bar.update(done - bar.n))
    rows = []
    for path, per_setting in zip(args.sessions, results, strict=True):
        for rep in per_setting:
            m = rep.metrics
            row = {"session": str(path), **m["params"]}
            for joint in ("elbow", "wrist"):
                for key in ("mean_cm", "p95_cm", "max_cm"):
                    row[f"{joint}_{key}"] = m.get(joint, {}).get(key)
            row["frames"] = m["frames"]
            row["camera_rejected"] = m.get("camera_rejected")
            row["log_likelihood"] = m.get("log_likelihood")
            rows.append(row)
    columns = list(rows[0])
    numeric = {c: np.array([np.nan if r[c] is None else float(r[c]) for r in rows]) for c in columns[1:]}
    table = Table(numeric, {"session": [r["session"] for r in rows]}, columns)
    args.out.parent.mkdir(parents=True, exist_ok=True)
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
    from estimator.modes import get_mode
    from estimator.tune import tune
    from sensors.session import read_session

    mode = get_mode(args.mode, **_load_params(args.params))
    sessions = [read_session(p) for p in args.sessions]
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
    status = "converged" if res.converged else f"NOT converged ({res.message})"
    print(f"{status} after {res.steps} steps in {time.perf_counter() - start:.1f} s; wrote {args.out}")
    return 0 if res.converged else 1


def _cmd_bench(args) -> int:
    from estimator import bench

    print(f"machine: {bench.machine()}")
    results = {"machine": bench.machine()}
    results["many"] = bench.bench_many(args.sessions)
    if args.out:
        _write_json(args.out, results)
    return 0


_COMMANDS = {
    "demo": _cmd_demo,
    "simulate": _cmd_simulate,
    "track": _cmd_track,
    "replay": _cmd_replay,
    "sweep": _cmd_sweep,
    "tune": _cmd_tune,
    "bench": _cmd_bench,
}


def main(argv: list[str] | None = None) -> int:
    from estimator.modes import ModeParameterError, UnknownModeError
    from sensors.session import SessionError

    try:
        args = _build_parser().parse_args(argv)
        return _COMMANDS[args.command](args)
    except (UsageError, SessionError, UnknownModeError, ModeParameterError) as exc:
        print(f"armtrack: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("armtrack: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # internal error: say so in one line, details on request
        print(f"armtrack: internal error: {type(exc).__name__}: {exc}", file=sys.stderr)
        if os.environ.get("ARMTRACK_DEBUG"):
            traceback.print_exc()
        else:
            print("armtrack: set ARMTRACK_DEBUG=1 for the traceback", file=sys.stderr)
        return 1
