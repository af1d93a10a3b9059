"""What the command groups share: the parser classes, usage errors, session reading, output paths,
the results table."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


class UsageError(Exception):
    """Bad input from the command line: exit status 2."""


class _Help(argparse.ArgumentDefaultsHelpFormatter):
    """Shows each option's default unless its help already says it (or it has none)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or any(action.default is v for v in (None, False, argparse.SUPPRESS)):
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _Help)
        super().__init__(*args, **kwargs)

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


_REALISTIC_HELP = (
    "a real set-up's systematic errors: taped lengths, camera pose and clock off, IMU strapped 3 deg "
    "off, band 2 cm from the wrist joint"
)


_IDEAL_ARM_HELP = (
    "the arm the 4-DOF model describes, without the real arm's traits that the simulator has by "
    "default (the forearm out of the sensor's plane, the strap 3 deg off, the shoulder moving; without "
    "video, the tracker's offset and drift: 1.5 px of white noise instead); its shoulder joint does not "
    "move with the humerus, so fuse it with shoulder_rhythm false (demo does)"
)


def _sim_overrides(args) -> dict:
    from sensors.simulate import IDEAL_ARM, LIVING_ROOM, REALISTIC_SETUP, UNMODELLED_ERRORS

    out = dict(IDEAL_ARM) if getattr(args, "ideal_arm", False) else {}
    if args.unmodelled_errors:
        out.update(UNMODELLED_ERRORS)
    if getattr(args, "realistic_setup", False):
        out.update(REALISTIC_SETUP)
    if getattr(args, "living_room", False):
        out.update(LIVING_ROOM)
    for key in ("raw_imu", "magnetometer", "shoulder_target"):
        if getattr(args, key, False):
            out[key] = True
    if getattr(args, "shoulder_sway", 0.0):
        out["shoulder_sway_m"] = args.shoulder_sway
    return out


def _vector(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(p) for p in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def _camera_meta(args, source) -> dict:
    from sensors.calibration import default_camera_json, read_camera_json

    if args.camera_json is not None:
        cam = read_camera_json(args.camera_json)
    else:
        cam = default_camera_json()
        print("armtrack: warning: no --camera-json; using a generic 640x480 lens", file=sys.stderr)
    # The pose is not known yet: `armtrack calibrate-pose` writes it.
    return {**cam, "R": np.eye(3).tolist(), "t": [0.0, 0.0, 2.0], "pose": "uncalibrated"}


def _load_params(path: Path | None) -> dict:
    """Mode parameters from a JSON object; a file written by `armtrack tune` keeps them in 'params'."""
    from sensors.session import SessionError, read_json

    if path is None:
        return {}
    obj = read_json(path)
    if isinstance(obj, dict) and obj.get("converged") is False:
        print(f"armtrack: warning: {path}: tune did not converge on these values", file=sys.stderr)
    obj = obj.get("params", obj) if isinstance(obj, dict) else obj
    if not isinstance(obj, dict) or not all(isinstance(v, int | float | str | bool) for v in obj.values()):
        raise SessionError(f"{path}: expected a JSON object of parameter names to values")
    return obj


_BAD_ROWS_HELP = (
    "error (default): refuse a CSV at its first bad row; drop: skip rows with an empty, non-numeric "
    "or non-finite cell, a wrong cell count, a repeated or backward time or a duplicated row, and "
    "say how many of which file and why (stderr, and the metrics' dropped_rows)"
)


def _add_bad_rows(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--on-bad-rows", choices=("error", "drop"), default="error", help=_BAD_ROWS_HELP)


def _add_reach(parser: argparse.ArgumentParser) -> None:
    """``--reach-margin CM`` / ``--no-reach``: the tracker's search held to the arm's reach."""
    parser.add_argument(
        "--reach-margin",
        type=float,
        default=8.0,
        metavar="CM",
        help="the band is searched for only where the arm can put it: inside the image of the sphere "
        "of forearm length around the IMU's elbow, grown by this much (cm; default: 8)",
    )
    parser.add_argument(
        "--no-reach",
        action="store_true",
        help="search the whole frame, not only where the IMU's arm can put the band",
    )


def _reach_margin_m(args) -> float | None:
    """The reach margin (m) of ``--reach-margin`` (0-100 cm), or None with ``--no-reach``."""
    if args.no_reach:
        return None
    if not 0.0 <= args.reach_margin <= 100.0:
        raise UsageError(f"--reach-margin: expected 0-100 cm, got {args.reach_margin:g}")
    return args.reach_margin / 100.0


def _report_dropped(display, summary: dict | None) -> None:
    """One stderr line for the rows that ``--on-bad-rows drop`` skipped in a file (if any)."""
    from sensors.session import describe_dropped

    line = describe_dropped(str(display), summary)
    if line:
        print(f"armtrack: warning: {line}", file=sys.stderr)


def _read_session(args, folder: Path):
    """The session at ``folder`` read under ``--on-bad-rows``; skipped rows are reported on stderr."""
    from sensors.session import read_session

    session = read_session(folder, on_bad_rows=getattr(args, "on_bad_rows", "error"))
    for name, summary in session.dropped_rows().items():
        _report_dropped(Path(folder) / name, summary)
    return session


# one example per subcommand, shown at the end of its --help
EXAMPLES = {
    "plot": "armtrack plot SESSION SESSION/est_ekf.csv SESSION/est_rts.csv --out ekf-and-rts.png",
    "datasets": "armtrack datasets ../data/ue-adl",
    "demo": "armtrack demo --out armtrack-demo --seconds 20",
    "simulate": "armtrack simulate my-sim --exercise abduction --no-video --realistic-setup",
    "track": "armtrack track my-session --auto-roi green",
    "replay": "armtrack replay my-session --plot rts.png",
    "sweep": "armtrack sweep s1 s2 --mode ekf --param pixel_noise_px=1,2,4 --out sweep",
    "tune": "armtrack tune s1 s2 --mode ekf --out params.json --names pixel_noise_px,q_flexion",
    "calibrate": "armtrack calibrate board/*.png --board 9x6 --square 0.025 --out camera.json",
    "calibrate-pose": "armtrack calibrate-pose my-session --camera camera.json",
    "calibrate-setup": "armtrack calibrate-setup my-session --window 5,25",
    "import-xbus": "armtrack import-xbus capture.bin --out my-session/imu.csv",
    "record": "armtrack record my-session --imu /dev/ttyUSB0 --camera 0 --camera-json camera.json "
    "--upper-arm 0.30 --forearm 0.26 --seconds 60",
    "live": "armtrack live --setup my-session --imu /dev/ttyUSB0 --camera 0 --roi 300,200,40,30",
    "emulate-imu": "armtrack emulate-imu my-sim --kind xbus",
    "import-mocap": "armtrack import-mocap ADL001DR1.csv --static ADL001_static.csv --side R --out drink "
    "--virtual-sensors",
    "evaluate": "armtrack evaluate drink/est_ekf.csv drink/truth.csv --align rigid+lag",
    "orient": "armtrack orient imu.csv --mag --smooth --out orient.csv",
    "bench": "armtrack bench --what live --out bench.json",
    "report": "armtrack report armtrack-demo/session --mode rts --out report.html",
    "progress": "armtrack progress week1 week2 week3 --out progress.html",
    "export": "armtrack export my-session --format trc --mode rts --out arm.trc",
    "cache": "armtrack cache --clear",
    "replay-all": "armtrack replay-all clinic-archive --mode ekf --workers 2 --summary ekf-summary.csv",
}


def _output(path: Path | None, option: str) -> Path | None:
    """An output file's path, checked before any work: not a folder, its folder created."""
    if path is None:
        return None
    if path.is_dir():
        raise UsageError(f"{option} {path}: is a folder; expected a file name")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UsageError(f"{option} {path}: cannot create its folder ({exc.strerror})") from None
    return path


def _write_json(path: Path, obj) -> None:
    from sensors.session import atomic_write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def _mode(name: str, params: dict):
    """The mode ``name`` with the settings of ``params`` it takes; those it does not take (another
    mode's: ``geometric`` and the filters' settings) are listed once on stderr, not refused."""
    from estimator.modes import mode_from_params

    mode, skipped = mode_from_params(name, params)
    if skipped:
        print(
            f"armtrack: note: mode {name} does not use {', '.join(skipped)} (left to the modes that do)",
            file=sys.stderr,
        )
    return mode


def _known_mode(name: str) -> str:
    """``name`` if it is a mode; else the unknown-mode error, without importing any mode."""
    from estimator.modes import available_modes, get_mode

    if name not in available_modes():
        get_mode(name)  # raises, naming the modes there are
    return name


def _warn(session, metrics=None) -> list:
    """The session's plausibility warnings (before a fusion) or the fusion's (with ``metrics``),
    printed on stderr; a finding that is an error (a length that is no arm's) refuses the session
    (``SessionError``, exit 2) before anything is written."""
    from estimator.analysis.check import check_result, check_session
    from sensors.session import SessionError

    found = check_session(session) if metrics is None else check_result(session, metrics)
    errors = [f for f in found if f.error]
    if errors:
        raise SessionError(str(errors[0]))
    for f in found:
        print(f"warning: {f}", file=sys.stderr)
    return found


def _add_sensor_option(parser, what: str) -> None:
    """``--sensor PATH.py:CLASS`` (repeatable): a class of estimator.fusion.AbstractSensor in a
    Python file, e.g. examples/elbow_marker.py:ElbowMarker; ``what`` says what the command does
    with it."""
    parser.add_argument(
        "--sensor",
        action="append",
        metavar="PATH.py:CLASS",
        help=f"a sensor of your own (estimator.fusion.AbstractSensor in a Python file, e.g. "
        f"examples/elbow_marker.py:ElbowMarker): {what}; repeat for several",
    )


def _load_sensors(specs: list[str]) -> tuple:
    """The sensors of ``--sensor PATH.py:CLASS`` (a usage error for a spec that names no sensor
    class)."""
    if not specs:
        return ()
    from estimator.fusion.loading import SensorLoadError, load_sensor

    try:
        return tuple(load_sensor(spec) for spec in specs)
    except SensorLoadError as exc:
        raise UsageError(str(exc)) from None
