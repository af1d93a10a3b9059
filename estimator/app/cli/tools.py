"""The command line's developers' and signal tools: bench, cache, orient."""

from __future__ import annotations

import time
from pathlib import Path

from estimator.app.cli.common import (
    UsageError,
    _add_bad_rows,
    _output,
    _report_dropped,
    _write_json,
)


def add_parsers(sub) -> None:
    """The bench, cache, orient, datasets commands."""
    _add_bench(sub)
    _add_cache(sub)
    _add_orient(sub)
    _add_datasets(sub)


def _add_bench(sub) -> None:
    b = sub.add_parser(
        "bench", help="benchmarks: batched filters against filterpy, batch MAP scale, CAMSHIFT, live latency"
    )
    b.add_argument(
        "--what",
        default="many,batch,tracker,live",
        help="comma-separated: many (batched filters), batch (MAP mode at 60 s and 600 s), "
        "features (what each block of the default ekf costs the batched filter, side by side), "
        "tracker (CAMSHIFT), live (latency against emulators), soak (live for an hour: latency of the "
        "last 5 minutes against the first 5, memory), startup (--help and replay wall times "
        "in fresh processes, cold and with a warm compilation cache), demo (armtrack demo, cold and "
        "warm), archive (replay-all's sessions per minute: this process, 1 and 2 Dask workers)",
    )
    b.add_argument(
        "--soak-seconds", type=float, default=3600.0, help="how long the soak run lasts (s, real time)"
    )
    b.add_argument("--soak-plot", type=Path, help="write the soak run's latency and memory figure here")
    b.add_argument(
        "--quick",
        action="store_true",
        help="every figure of the start-up targets in one run, each against its target: startup for "
        "geometric, ekf, rts and batch, the batched filters over --sessions sessions and what each "
        "default block costs them, batch on a 600 s session, demo, and an archive of 16 sessions "
        "(overrides --what)",
    )
    b.add_argument("--sessions", type=int, default=256, help="sessions for the batched filter benchmark")
    b.add_argument("--out", type=Path, help="write the numbers as JSON")


def _add_cache(sub) -> None:
    ca = sub.add_parser(
        "cache", help="where the compiled-program cache is and what it holds; --clear empties it"
    )
    ca.add_argument("--clear", action="store_true", help="delete the cached programs")


def _add_datasets(sub) -> None:
    d = sub.add_parser(
        "datasets",
        help="the public data sets to validate on: where to get them, and a check of a folder of one",
    )
    d.add_argument(
        "folder",
        type=Path,
        nargs="?",
        help="a downloaded data set's folder: which of its subjects or trials are there, which are for"
        " choosing settings and which for reporting (nothing is fetched)",
    )


def _cmd_datasets(args) -> int:
    from sensors.datasets import describe, inspect_folder

    if args.folder is None:
        print("\n".join(describe()))
        return 0
    try:
        report = inspect_folder(args.folder)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    print("\n".join(report.lines()))
    return 0


def _add_orient(sub) -> None:
    o = sub.add_parser(
        "orient", help="orientation from raw gyroscope and accelerometer (and magnetometer) samples"
    )
    o.add_argument(
        "imu",
        type=Path,
        help="CSV: t,gyr_x,gyr_y,gyr_z,acc_x,acc_y,acc_z[,mag_x,mag_y,mag_z] (s, rad/s, m/s^2, any unit; "
        "sensor frame)",
    )
    o.add_argument(
        "--out", type=Path, required=True, help="ORIENT.csv: t,qw,qx,qy,qz (sensor to reference, z up)"
    )
    o.add_argument(
        "--mag",
        action="store_true",
        help="use the mag_* columns: heading in east-north-up (without: free heading, starting at 0)",
    )
    o.add_argument("--smooth", action="store_true", help="RTS-smooth over the whole recording (not causal)")
    o.add_argument(
        "--params", type=Path, help="JSON object of orientation parameters (docs/concepts/orientation.md)"
    )
    o.add_argument("--gyro-delay", type=float, help="s the gyroscope is stamped late (overrides --params)")
    o.add_argument("--mag-delay", type=float, help="s the magnetometer is stamped late (overrides --params)")
    _add_bad_rows(o)


def _cmd_bench(args) -> int:
    from estimator.app import bench

    print(f"machine: {bench.machine()}")
    results = {"machine": bench.machine()}
    what = {w.strip() for w in args.what.split(",") if w.strip()}
    known = ("many", "features", "batch", "tracker", "live", "soak", "startup", "demo", "archive")
    unknown = what - set(known)
    if unknown:
        names = ", ".join(sorted(unknown))
        raise UsageError(f"--what: unknown benchmark(s) {names}; expected {', '.join(known)}")
    sessions, modes = args.sessions, ("geometric", "ekf", "ukf", "rts", "batch")
    if args.quick:
        what = {"startup", "many", "features", "batch", "demo", "archive"}
        modes = ("geometric", "ekf", "rts", "batch")
    if "startup" in what:
        results["startup"] = bench.bench_startup(modes=modes)
    if "batch" in what:
        results["batch"] = (
            bench.bench_batch(lengths=(600.0,), repeats=1) if args.quick else bench.bench_batch()
        )
    if "tracker" in what:
        results["tracker"] = bench.bench_tracker()
    if "live" in what:
        results["live"] = bench.bench_live()
        results["live_recording"] = bench.bench_live(record=True)
    if "soak" in what:
        if args.soak_seconds < 60:
            raise UsageError(f"--soak-seconds: expected 60 or more, got {args.soak_seconds:g}")
        window = min(300.0, args.soak_seconds / 4)
        results["soak"] = bench.bench_soak(args.soak_seconds, window_s=window, plot=args.soak_plot)
    if "many" in what:
        results["many"] = bench.bench_many(sessions, repeats=3 if args.quick else 7)
    if "features" in what:
        results["features"] = bench.bench_features(sessions, repeats=3 if args.quick else 5)
    if "demo" in what:
        results["demo"] = bench.bench_demo()
    if "archive" in what:
        results["archive"] = bench.bench_archive(16 if args.quick else 64)
    results["targets"] = bench.bench_targets(results)
    if args.out:
        _write_json(args.out, results)
    return 0


def _cmd_cache(args) -> int:
    from estimator.app.runtime import cache_dir, cache_usage, clear_cache

    folder = cache_dir()
    if folder is None:
        print("the compilation cache is off (ARMTRACK_CACHE_DIR is set to turn it off)")
        return 0
    from estimator.app.runtime import PROGRAMS
    from estimator.core import stored

    programs, size = cache_usage(folder)
    kept, kept_size = stored.usage(folder / PROGRAMS)
    if args.clear:
        freed = clear_cache(folder) + stored.clear(folder / PROGRAMS)
        print(
            f"{folder}: deleted {programs} compiled programs and {kept} stored programs "
            f"({freed / 2**20:.1f} MB)"
        )
    else:
        print(
            f"{folder}: {programs} compiled programs, {kept} stored programs, "
            f"{(size + kept_size) / 2**20:.1f} MB"
        )
    return 0


def _cmd_orient(args) -> int:
    from sensors.session import RAW_IMU_SCHEMA, SessionError, Table, read_json, read_table, write_table

    _output(args.out, "--out")
    table = read_table(args.imu, RAW_IMU_SCHEMA, on_bad_rows=args.on_bad_rows)
    _report_dropped(args.imu, table.dropped_summary())
    if args.mag and "mag_x" not in table:
        raise SessionError(f"{args.imu}:1: --mag needs the columns mag_x,mag_y,mag_z")
    if len(table) < 2:
        raise SessionError(f"{args.imu}: needs at least 2 samples, got {len(table)}")
    changes = {}
    if args.params is not None:
        changes = read_json(args.params)
        if not isinstance(changes, dict):
            raise SessionError(f"{args.params}: expected a JSON object of parameter names to values")
    flags = []  # the delays given as flags, named in an error
    for key in ("gyro_delay", "mag_delay"):
        if getattr(args, key) is not None:
            changes[key] = getattr(args, key)
            flags.append("--" + key.replace("_", "-"))

    import jax

    jax.config.update("jax_enable_x64", True)  # long recordings integrate many small rotations
    import numpy as np

    from estimator.core.orientation import OrientationParams, estimate_orientation

    try:
        params = OrientationParams().replace(**changes)
    except ValueError as exc:
        raise SessionError(f"{args.params or ', '.join(flags)}: {exc}") from None
    gyr, acc = table.stack("gyr_x", "gyr_y", "gyr_z"), table.stack("acc_x", "acc_y", "acc_z")
    mag = table.stack("mag_x", "mag_y", "mag_z") if args.mag else None
    start = time.perf_counter()
    try:
        res = estimate_orientation(table["t"], gyr, acc, mag, smooth=args.smooth, params=params)
    except ValueError as exc:
        raise SessionError(f"{args.imu}: {exc}") from None
    elapsed = time.perf_counter() - start
    q = res.quat
    write_table(args.out, Table({"t": res.t, "qw": q[:, 0], "qx": q[:, 1], "qy": q[:, 2], "qz": q[:, 3]}))
    kind = ("9D" if args.mag else "6D") + (", smoothed" if args.smooth else ", filtered")
    refused, magnet = f"{res.acc_refused} accelerometer", ""
    if args.mag:
        refused += f", {res.mag_refused} magnetometer (disturbed field)"
        found = np.linalg.norm(res.mag_offset[1:], axis=1) > 0
        if found.any():
            magnet = f"a magnet on the sensor taken off the field for {np.diff(res.t)[found].sum():.1f} s; "
    print(
        f"{args.imu}: {len(res.t)} samples, {res.t[-1] - res.t[0]:.1f} s ({kind}); "
        f"refused {refused} samples; {magnet}at rest {np.diff(res.t)[res.at_rest[1:]].sum():.1f} s (the "
        f"gyroscope's bias read there); {elapsed:.1f} s -> {args.out}"
    )
    return 0


COMMANDS = {
    "datasets": _cmd_datasets,
    "bench": _cmd_bench,
    "cache": _cmd_cache,
    "orient": _cmd_orient,
}
