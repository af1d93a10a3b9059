"""The command line's the therapist's pages and figures: report, progress, plot."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from estimator.app.cli.common import (
    UsageError,
    _add_bad_rows,
    _known_mode,
    _load_params,
    _mode,
    _output,
    _read_session,
)


def add_parsers(sub) -> None:
    """The report, progress, plot commands."""
    _add_report(sub)
    _add_progress(sub)
    _add_plot(sub)


def _add_plot(sub) -> None:
    pl = sub.add_parser("plot", help="draw estimates (EST.csv files) against the session's truth, as a PNG")
    pl.add_argument(
        "session", type=Path, help="the session the estimates are of (its truth, if any, is drawn)"
    )
    pl.add_argument("estimates", type=Path, nargs="+", help="EST.csv files from replay, one line each")
    pl.add_argument("--label", action="append", help="a name for each EST.csv (default: its file name)")
    pl.add_argument("--out", type=Path, default=Path("comparison.png"), help="the PNG to write")
    _add_bad_rows(pl)


def _estimate_result(path: Path, on_bad_rows: str):
    """An EST.csv as the figure's FusionResult: positions (m), flexion (rad), the orientation (its
    roll, pitch, yaw, where it has them)."""
    from estimator.analysis.evaluate import EST_SCHEMA
    from estimator.modes.results import FusionResult
    from sensors.rotations import euler_to_matrix
    from sensors.session import read_table

    est = read_table(path, EST_SCHEMA, on_bad_rows=on_bad_rows)
    n = len(est)
    rpy = est.numbers("roll", "pitch", "yaw", display=str(path)) if est.has("roll", "pitch", "yaw") else None
    R = np.tile(np.eye(3), (n, 1, 1)) if rpy is None else euler_to_matrix(np.radians(np.nan_to_num(rpy)))
    flexion = np.radians(est["elbow_flexion"]) if "elbow_flexion" in est.data else np.full(n, np.nan)
    return FusionResult(
        est["t"],
        est.stack("elbow_x", "elbow_y", "elbow_z"),
        est.stack("wrist_x", "wrist_y", "wrist_z"),
        R,
        flexion,
    )


def _cmd_plot(args) -> int:
    from estimator.app.plot import plot_comparison

    labels = args.label or [p.stem.removeprefix("est_") for p in args.estimates]
    if len(labels) != len(args.estimates):
        raise UsageError(
            f"--label: {len(labels)} given for {len(args.estimates)} EST.csv files; give one each"
        )
    if len(set(labels)) != len(labels):
        raise UsageError(f"--label: the names must differ, got {', '.join(labels)}")
    _output(args.out, "--out")
    session = _read_session(args, args.session)
    results = {
        name: _estimate_result(p, args.on_bad_rows) for name, p in zip(labels, args.estimates, strict=True)
    }
    title = f"{args.session.name}: " + ", ".join(results)
    plot_comparison(results, session.truth, args.out, title=title, camera=session.camera)
    print(f"wrote {args.out}")
    return 0


def _add_report(sub) -> None:
    from estimator.modes import available_modes

    rp = sub.add_parser(
        "report", help="a session's clinical measures and report page (HTML, opens with no network)"
    )
    rp.add_argument("session", type=Path)
    rp.add_argument("--mode", default="rts", help=f"one of: {', '.join(available_modes())}")
    rp.add_argument("--out", type=Path, help="report page (default: SESSION/report.html)")
    rp.add_argument(
        "--measures", type=Path, help="measures per repetition as CSV (default: SESSION/measures_MODE.csv)"
    )
    rp.add_argument(
        "--samples",
        type=int,
        default=100,
        help="posterior draws for the measures' intervals (90 %%, held to real arms; 0: none)",
    )
    rp.add_argument("--static", action="store_true", help="PNG figures instead of interactive ones")
    rp.add_argument("--params", type=Path, help="mode parameters from a JSON file")
    _add_bad_rows(rp)


def _add_progress(sub) -> None:
    from estimator.modes import available_modes

    pg = sub.add_parser("progress", help="the measures across sessions over days and weeks (HTML)")
    pg.add_argument("sessions", type=Path, nargs="+")
    pg.add_argument("--out", type=Path, required=True, help="progress page (HTML)")
    pg.add_argument("--mode", default="rts", help=f"one of: {', '.join(available_modes())}")
    pg.add_argument("--csv", type=Path, help="also write the per-session means as CSV")
    pg.add_argument("--static", action="store_true", help="a PNG figure instead of an interactive one")
    pg.add_argument("--params", type=Path, help="mode parameters from a JSON file")
    _add_bad_rows(pg)


def _say(text: str) -> None:
    print(text, file=sys.stderr)


def _cmd_report(args) -> int:
    from sensors.session import atomic_write_text, write_table

    params = _load_params(args.params)
    name = _known_mode(args.mode)
    if args.samples < 0:
        raise UsageError(f"--samples: expected 0 or more, got {args.samples}")
    session = _read_session(args, args.session)  # bad input is refused before the JAX start-up
    out = _output(args.out or args.session / "report.html", "--out")
    csv = _output(args.measures or args.session / f"measures_{name}.csv", "--measures")
    mode = _mode(name, params)
    from estimator.app.report import assess, measures_table, report_html

    start = time.perf_counter()
    a = assess(session, mode, samples=args.samples, progress=_say)
    page = report_html(a, session, interactive=False if args.static else None)
    write_table(csv, measures_table(a))
    atomic_write_text(out, page)
    s = a.summary
    print(
        f"{a.measures.count} repetitions; movement time {s['movement_time_s']['mean']:.2f} s, "
        f"peak speed {s['peak_speed_m_s']['mean']:.2f} m/s, elbow range {s['elbow_rom_deg']['mean']:.1f} deg "
        f"(means)"
        if a.measures.count
        else "no complete repetition found"
    )
    print(f"wrote {out} and {csv} in {time.perf_counter() - start:.1f} s")
    return 0


def _cmd_progress(args) -> int:
    from sensors.session import SessionError, Table, atomic_write_text, write_table

    params = _load_params(args.params)
    _known_mode(args.mode)
    out = _output(args.out, "--out")
    csv = _output(args.csv, "--csv")
    sessions = [_read_session(args, folder) for folder in args.sessions]  # every one, before any fusion
    mode = _mode(args.mode, params)
    from estimator.app.report import PROGRESS_MEASURES, assess, progress_html, progress_rows

    assessments = []
    for folder, session in zip(args.sessions, sessions, strict=True):
        a = assess(session, mode, samples=0)
        if a.date is None:
            raise SessionError(
                f'{folder / "session.json"}: no date: add a field "date": "YYYY-MM-DD" (or record with '
                "`armtrack record`, which writes recording.started)"
            )
        _say(f"{folder}: {a.date:%Y-%m-%d}, {a.measures.count} repetitions")
        assessments.append(a)
    atomic_write_text(out, progress_html(assessments, interactive=False if args.static else None))
    if csv:
        rows = progress_rows(assessments)
        data = {"repetitions": np.array([r["repetitions"] for r in rows], float)}
        for n in PROGRESS_MEASURES:
            for k, suffix in enumerate(("", "_lo", "_hi")):
                data[n + suffix] = np.array([r[n][k] for r in rows], float)
        extra = {"date": [r["date"] for r in rows], "session": [r["session"] for r in rows]}
        write_table(csv, Table(data, extra, ["date", "session", *data]))
    print(f"wrote {out}" + (f" and {csv}" if csv else ""))
    return 0


COMMANDS = {
    "report": _cmd_report,
    "progress": _cmd_progress,
    "plot": _cmd_plot,
}
