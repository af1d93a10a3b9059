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
    "off, band 2 cm from the wrist joint, a carrying angle, shoulder motion"
)


def _sim_overrides(args) -> dict:
    from sensors.simulate import LIVING_ROOM, REALISTIC_SETUP, UNMODELLED_ERRORS

    out = dict(UNMODELLED_ERRORS) if args.unmodelled_errors else {}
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


def _sensor_arguments(p) -> None:
    p.add_argument("--imu", required=True, help="serial port or pyserial URL of the IMU (/dev/ttyUSB0, COM3)")
    p.add_argument(
        "--imu-kind",
        choices=("xbus", "xbus-legacy", "text"),
        default="xbus",
        help="Xsens MTi (MTData2), an MT9-class device (legacy MTData), or a text IMU",
    )
    p.add_argument(
        "--text-format", default="euler", help="text IMU line format, e.g. euler:t=0,cols=1,2,3,deg,zyx"
    )
    p.add_argument("--imu-rate", type=int, default=100, help="Xsens output rate (Hz)")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--camera", help="camera index (0, 1, ...) or a video file played in real time")
    p.add_argument("--camera-json", type=Path, help="intrinsics from `armtrack calibrate`")
    p.add_argument("--upper-arm", type=float, help="upper-arm length (m; default 0.30, with a warning)")
    p.add_argument("--forearm", type=float, help="forearm length (m; default 0.27, with a warning)")


def _camera_source(args, clock):
    from sensors.video import VideoSource

    if args.camera is None:
        return None
    src = int(args.camera) if args.camera.isdigit() else args.camera
    return VideoSource.open(src, clock=clock, realtime=not isinstance(src, int))


def _fault_monitor(source):
    """Faults of the sensors, each said on stderr when it begins and when it is over."""
    from sensors.faults import StreamMonitor

    say = lambda line: print(f"armtrack: {line}", file=sys.stderr, flush=True)  # noqa: E731
    return StreamMonitor(say=say, camera_fps=getattr(source, "fps", None))


def _say_faults(monitor) -> None:
    if monitor.faults:
        kinds = sorted({f.kind for f in monitor.faults})
        print(
            f"armtrack: {len(monitor.faults)} sensor fault(s) during the run ({', '.join(kinds)}); "
            "each is listed above with its times",
            file=sys.stderr,
        )


def _camera_meta(args, source) -> dict:
    from sensors.calibration import default_camera_json, read_camera_json

    if args.camera_json is not None:
        cam = read_camera_json(args.camera_json)
    else:
        cam = default_camera_json()
        print("armtrack: warning: no --camera-json; using a generic 640x480 lens", file=sys.stderr)
    # The pose is not known yet: `armtrack calibrate-pose` writes it.
    return {**cam, "R": np.eye(3).tolist(), "t": [0.0, 0.0, 2.0], "pose": "uncalibrated"}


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


def _build_parser() -> argparse.ArgumentParser:
    from estimator.modes import available_modes

    p = _Parser(prog="armtrack", description="3D arm tracking from one upper-arm IMU and one camera.")
    p.add_argument(
        "--no-cache",
        action="store_true",
        help="compile afresh instead of loading compiled programs from the cache "
        "(`armtrack cache` shows where it is)",
    )
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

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
    d.add_argument("--params", type=Path, help="parameters for the filter modes from a JSON file")

    s = sub.add_parser("simulate", help="write a synthetic session folder")
    s.add_argument("out_dir", type=Path)
    s.add_argument("--seconds", type=float, default=20.0, help="session length (s)")
    s.add_argument("--seed", type=int, default=0, help="random seed (same seed, same session)")
    s.add_argument(
        "--exercise",
        default="reach",
        help="reach, elbow_flexion, abduction, mixed, calibration or extremes (robustness tests)",
    )
    s.add_argument(
        "--no-video", action="store_true", help="write camera.csv from the projected truth instead"
    )
    s.add_argument("--unmodelled-errors", action="store_true", help=_UNMODELLED_HELP)
    s.add_argument("--realistic-setup", action="store_true", help=_REALISTIC_HELP)
    s.add_argument(
        "--living-room",
        action="store_true",
        help="tracker challenges in the video: a ball of nearby hue, occlusions, lamp changes, someone "
        "walking past, an object of the band's colour carried across it",
    )
    s.add_argument(
        "--raw-imu",
        action="store_true",
        help="imu.csv gains the raw signals: gyr_* (rad/s, with a bias), acc_* (m/s², gravity and the "
        "arm's motion at the sensor) and mag_* (with --magnetometer)",
    )
    s.add_argument("--magnetometer", action="store_true", help="with --raw-imu: mag_* columns too")
    s.add_argument(
        "--shoulder-sway",
        type=float,
        default=0.0,
        metavar="M",
        help="the shoulder sways with the trunk, up to M m",
    )
    s.add_argument(
        "--shoulder-target",
        action="store_true",
        help="a second target on the shoulder: a magenta disc in the video (track follows it), or "
        "camera.csv's shoulder_u,shoulder_v with --no-video",
    )
    s.add_argument("--date", help="the session's date in session.json (ISO 8601, e.g. 2026-03-02)")
    s.add_argument(
        "--sensor",
        action="append",
        default=[],
        metavar="PATH.py:CLASS",
        help="a sensor of your own (estimator.fusion.AbstractSensor in a Python file) whose columns "
        "are synthesised from the truth as well; with --no-video",
    )

    t = sub.add_parser("track", help="CAMSHIFT over the session's video, writes SESSION/camera.csv")
    t.add_argument("session", type=Path)
    roi = t.add_mutually_exclusive_group()
    roi.add_argument("--roi", type=_roi, help="X,Y,W,H of the band in the first frame (px)")
    roi.add_argument(
        "--auto-roi",
        metavar="COLOUR",
        help="find the band in the first frame: the largest saturated blob of this colour "
        "(red, orange, yellow, green, cyan, blue, magenta, pink, or an OpenCV hue 0-179)",
    )
    t.add_argument(
        "--shoulder-roi",
        type=_roi,
        help="X,Y,W,H of a second target, on the shoulder, in the first frame (px): camera.csv gains "
        "shoulder_u,shoulder_v (for --shoulder free)",
    )

    k = sub.add_parser(
        "check",
        help="plausibility warnings of a session: units, camera pose, time overlap, rates",
        epilog="example: armtrack check examples/sessions/minimal --strict",
    )
    k.add_argument("session", type=Path)
    k.add_argument("--strict", action="store_true", help="exit with status 2 when there is a warning")

    r = sub.add_parser("replay", help="fuse a session")
    r.add_argument("session", type=Path)
    r.add_argument("--mode", required=True, help=f"one of: {', '.join(available_modes())}")
    r.add_argument("--out", type=Path, help="EST.csv path (default: SESSION/est_MODE.csv)")
    r.add_argument("--metrics", type=Path, help="metrics JSON path (default: SESSION/metrics_MODE.json)")
    r.add_argument(
        "--plot",
        type=Path,
        help="write a plot here: positions against the truth with ±2σ bands, errors, flexion, lost frames",
    )
    r.add_argument(
        "--camera-model", choices=("pixel", "ray_sphere"), help="camera measurement model of a filter mode"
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
    r.add_argument(
        "--sensor",
        action="append",
        default=[],
        metavar="PATH.py:CLASS",
        help="fuse another sensor as well: a class of estimator.fusion.AbstractSensor in a Python file "
        "(e.g. examples/elbow_marker.py:ElbowMarker); filter modes only; repeat for several",
    )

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
        "--names",
        default="imu_noise_deg,pixel_noise_px,q_rotation,q_flexion",
        help="parameters to learn, comma-separated (no spaces)",
    )
    u.add_argument("--params", type=Path, help="starting parameters from a JSON file")
    u.add_argument("--max-steps", type=int, default=60, help="optimiser steps at most")

    c = sub.add_parser("calibrate", help="camera intrinsics from chessboard images, a video or a camera")
    c.add_argument("images", nargs="+", help="image files; or one video file; or one camera index (e.g. 0)")
    c.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    c.add_argument("--square", type=float, default=0.025, help="square size in m (default 0.025)")
    c.add_argument("--out", type=Path, required=True, help="CAMERA.json to write")
    c.add_argument("--fix-aspect-ratio", action="store_true", help="fx = fy (OpenCV CALIB_FIX_ASPECT_RATIO)")
    c.add_argument("--drop-outliers", action="store_true", help="recalibrate without the outlier views")
    c.add_argument("--views", type=int, default=20, help="views to pick from a video or camera (default 20)")
    c.add_argument("--seconds", type=float, default=30.0, help="how long to read a live camera (s)")

    q = sub.add_parser("calibrate-pose", help="the camera-to-shoulder pose into SESSION/session.json")
    q.add_argument("session", type=Path)
    q.add_argument(
        "--camera", type=Path, help="intrinsics from `armtrack calibrate` (default: the session's)"
    )
    q.add_argument("--board-image", type=Path, help="use a chessboard held at a known pose (solvePnP)")
    q.add_argument("--board", default="9x6", help="inner corners COLSxROWS (with --board-image)")
    q.add_argument("--square", type=float, default=0.025, help="square size in m (with --board-image)")
    q.add_argument(
        "--board-origin", type=_vector, default=(0.0, 0.0, 0.0), help="board origin in S: X,Y,Z (m)"
    )
    q.add_argument(
        "--board-rpy",
        type=_vector,
        default=(0.0, 0.0, 0.0),
        help="board axes in S as roll,pitch,yaw (deg, ZYX like the IMU)",
    )
    q.add_argument("--window", type=_vector, help="self-calibration: T0,T1 (s) of the calibration motion")
    q.add_argument(
        "--initial-position",
        type=_vector,
        help="self-calibration initial guess: camera centre X,Y,Z in S (m)",
    )
    q.add_argument(
        "--look-at", type=_vector, default=(0.2, -0.15, -0.2), help="with --initial-position: X,Y,Z in S (m)"
    )
    q.add_argument("--estimate-forearm", action="store_true", help="also estimate the forearm length")
    q.add_argument("--dry-run", action="store_true", help="print the result, do not write session.json")

    cs = sub.add_parser(
        "calibrate-setup",
        help="the set-up (camera clock offset, sensor mounting, band offset) into SESSION/session.json",
    )
    cs.add_argument("session", type=Path)
    cs.add_argument("--window", type=_vector, help="T0,T1 (s, the session's clock) of free exercise to use")
    cs.add_argument(
        "--params",
        default="time_offset",
        help="comma-separated, of time_offset, mounting, band_offset (the last two are biased by a "
        "moving shoulder and tape-measure lengths: see the README)",
    )
    cs.add_argument("--dry-run", action="store_true", help="print the result, do not write session.json")

    x = sub.add_parser("import-xbus", help="convert a raw Xsens Xbus byte log to a session's imu.csv")
    x.add_argument("file", type=Path)
    x.add_argument("--out", type=Path, required=True, help="imu.csv to write")
    x.add_argument("--rate", type=float, help="sample rate (Hz) when the log has no sample time")
    x.add_argument(
        "--legacy-layout",
        help="legacy MTData layout as MODE,SETTINGS in hex (e.g. 0x6,0x5) when the log lacks the config",
    )

    ns = sub.add_parser(
        "new-session",
        help="write a session skeleton to fill in: session.json, imu.csv and camera.csv headers",
        epilog="example: armtrack new-session my-session --upper-arm 0.30 --forearm 0.26 "
        "--camera-json camera.json",
    )
    ns.add_argument("out_dir", type=Path)
    ns.add_argument("--upper-arm", type=float, required=True, help="upper-arm length (m)")
    ns.add_argument("--forearm", type=float, required=True, help="forearm length (m)")
    ns.add_argument(
        "--camera-json", type=Path, help="CAMERA.json from `armtrack calibrate` (else a generic lens)"
    )
    ns.add_argument("--imu-rate", type=float, help="the IMU's rate (Hz), if known")
    ns.add_argument("--camera-rate", type=float, help="the camera's frame rate (Hz), if known")

    rec = sub.add_parser("record", help="record a session from an IMU on a serial port and a camera")
    _sensor_arguments(rec)
    rec.add_argument("out_dir", type=Path)
    rec.add_argument("--seconds", type=float, help="stop after S seconds (default: until Ctrl-C)")

    lv = sub.add_parser("live", help="fuse live: IMU on a serial port + camera, estimates as CSV")
    _sensor_arguments(lv)
    lv.add_argument(
        "--setup", type=Path, required=True, help="a session.json (or its folder): subject, camera pose"
    )
    lv.add_argument("--mode", default="ekf", help="an online filter mode: ekf or ukf")
    lv.add_argument("--params", type=Path, help="mode parameters from a JSON file")
    lv.add_argument("--roi", type=_roi, help="X,Y,W,H of the band in the first frame (px)")
    lv.add_argument("--out", default="-", help="estimates CSV (default: stdout)")
    lv.add_argument("--record", type=Path, help="also record the session (with the live camera.csv) here")
    lv.add_argument("--preview", type=Path, help="write the video with the estimated arm drawn on it")
    lv.add_argument("--seconds", type=float, help="stop after S seconds (default: until Ctrl-C)")

    em = sub.add_parser("emulate-imu", help="serve a session's IMU as a device on a pseudo-terminal")
    em.add_argument("session", type=Path)
    em.add_argument("--kind", choices=("xbus", "text"), default="xbus")
    em.add_argument("--speed", type=float, default=1.0, help="playback speed (1: real time)")

    im = sub.add_parser(
        "import-mocap",
        help="a lab's marker trial (Vicon CSV, TRC, C3D) as truth, optionally with virtual sensors",
    )
    im.add_argument("trial", type=Path, help="task trial: .csv (Vicon Nexus), .trc or .c3d")
    im.add_argument("--static", type=Path, required=True, help="the subject's static calibration trial")
    im.add_argument("--side", required=True, type=str.upper, choices=("R", "L"), help="arm (L is mirrored)")
    im.add_argument("--out", type=Path, required=True, help="session folder to write (or to add truth to)")
    im.add_argument("--markers", type=Path, help="marker map JSON (default: the UE_ADL marker set)")
    im.add_argument("--up", default="z", choices=("x", "y", "z"), help="the lab's vertical axis (default z)")
    im.add_argument(
        "--elbow-centre",
        default="epicondyles",
        choices=("epicondyles", "functional"),
        help="the truth's elbow: the epicondyles' midpoint (default), or that point moved onto the "
        "functional flexion axis (held by both segments; the forearm's length then holds to ~1 mm)",
    )
    im.add_argument(
        "--virtual-sensors", action="store_true", help="also synthesise imu.csv, camera.csv, session.json"
    )
    im.add_argument(
        "--flexion-axis",
        default="epicondyles",
        choices=("epicondyles", "functional", "fitted"),
        help="the virtual IMU's flexion plane: from the epicondyles (default), the SARA axis, or fitted",
    )
    im.add_argument("--seed", type=int, default=0, help="seed of the virtual sensors' noise")
    im.add_argument("--imu-noise", type=float, default=1.0, help="orientation noise (deg)")
    im.add_argument("--pixel-noise", type=float, default=1.5, help="pixel noise (px)")
    im.add_argument("--outliers", type=float, default=0.0, help="fraction of camera frames that are outliers")
    im.add_argument("--gaps", type=float, default=0.0, help="fraction of camera frames lost in 0.2-1 s gaps")
    im.add_argument(
        "--shoulder-target",
        action="store_true",
        help="a second target on the shoulder (camera.csv gains shoulder_u,shoulder_v: the joint, projected)",
    )
    im.add_argument(
        "--magnetometer",
        action="store_true",
        help="a virtual magnetometer (imu.csv gains mag_x,mag_y,mag_z: a unit field, north along S's +y)",
    )
    im.add_argument(
        "--imu-rate", type=float, help="resample the IMU to this rate (Hz; default: the mocap rate)"
    )
    im.add_argument("--camera-distance", type=float, default=2.0, help="camera to arm workspace (m)")
    im.add_argument(
        "--camera-azimuth", type=float, default=0.0, help="deg from straight ahead towards the other shoulder"
    )
    im.add_argument("--taped-lengths", type=float, help="segment lengths as taped: uniform error within +-CM")
    im.add_argument("--overwrite", action="store_true", help="replace existing files in --out")
    im.add_argument(
        "--sensor",
        action="append",
        default=[],
        metavar="PATH.py:CLASS",
        help="with --virtual-sensors: a sensor of your own (estimator.fusion.AbstractSensor in a "
        "Python file) whose columns are synthesised from the markers as well",
    )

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
    o.add_argument("--params", type=Path, help="JSON object of orientation parameters (README: orientation)")
    o.add_argument("--gyro-delay", type=float, help="s the gyroscope is stamped late (overrides --params)")

    ev = sub.add_parser("evaluate", help="errors of an estimate against truth (cm, flexion in deg)")
    ev.add_argument("estimate", type=Path, help="EST.csv from replay")
    ev.add_argument("truth", type=Path, help="truth.csv (e.g. from import-mocap)")
    ev.add_argument("--align", default="none", choices=("none", "rigid", "rigid+lag"))
    ev.add_argument("--max-lag", type=float, default=2.0, help="largest clock offset searched (s)")
    ev.add_argument("--out", type=Path, help="write the errors as JSON")

    b = sub.add_parser(
        "bench", help="benchmarks: batched filters against filterpy, batch MAP scale, CAMSHIFT, live latency"
    )
    b.add_argument(
        "--what",
        default="many,batch,tracker,live",
        help="comma-separated: many (batched filters), batch (MAP mode at 60 s and 600 s), "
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
        help="every figure users wait for, small: startup for geometric, ekf, rts and batch, the "
        "batched filters over 32 sessions, demo, and an archive of 16 sessions (overrides --what and "
        "--sessions)",
    )
    b.add_argument("--sessions", type=int, default=256, help="sessions for the batched filter benchmark")
    b.add_argument("--out", type=Path, help="write the numbers as JSON")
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

    ca = sub.add_parser(
        "cache", help="where the compiled-program cache is and what it holds; --clear empties it"
    )
    ca.add_argument("--clear", action="store_true", help="delete the cached programs")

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
        "--samples", type=int, default=100, help="posterior draws for the 95 %% intervals (0: none)"
    )
    rp.add_argument("--static", action="store_true", help="PNG figures instead of interactive ones")
    rp.add_argument("--params", type=Path, help="mode parameters from a JSON file")

    pg = sub.add_parser("progress", help="the measures across sessions over days and weeks (HTML)")
    pg.add_argument("sessions", type=Path, nargs="+")
    pg.add_argument("--out", type=Path, required=True, help="progress page (HTML)")
    pg.add_argument("--mode", default="rts", help=f"one of: {', '.join(available_modes())}")
    pg.add_argument("--csv", type=Path, help="also write the per-session means as CSV")
    pg.add_argument("--static", action="store_true", help="a PNG figure instead of an interactive one")
    pg.add_argument("--params", type=Path, help="mode parameters from a JSON file")

    ex = sub.add_parser(
        "export", help="elbow, wrist and shoulder as virtual markers for biomechanics software"
    )
    ex.add_argument("session", type=Path)
    ex.add_argument("--format", required=True, choices=("trc", "c3d", "csv"))
    ex.add_argument("--mode", default="rts", help="the mode to fuse with (unless --estimate)")
    ex.add_argument("--estimate", type=Path, help="an EST.csv to export instead of fusing")
    ex.add_argument("--out", type=Path, help="output file (default: SESSION/markers_MODE.FORMAT)")
    ex.add_argument(
        "--origin",
        type=_vector,
        default=(0.0, 0.0, 0.0),
        help="X,Y,Z (m): where the shoulder (S's origin) lies in the exported frame; software that reads "
        "an all-zero marker as missing (Vicon's convention) needs it away from 0,0,0 "
        "(default: 0,0,0, frame S)",
    )
    ex.add_argument("--params", type=Path, help="mode parameters from a JSON file")

    # commands that read session CSVs (or an IMU log, or an estimate) take the bad-row policy
    for parser in (t, k, r, w, u, q, cs, em, o, ev, ra, rp, pg, ex):
        _add_bad_rows(parser)
    for name, parser in sub.choices.items():
        if not parser.epilog:
            parser.epilog = f"example: {EXAMPLES[name]}"
    return p


# one example per subcommand, shown at the end of its --help
EXAMPLES = {
    "demo": "armtrack demo --out armtrack-demo --seconds 20",
    "simulate": "armtrack simulate my-sim --exercise abduction --no-video --realistic-setup",
    "track": "armtrack track my-session --auto-roi green",
    "replay": "armtrack replay my-session --mode ekf --params examples/params/real_arms.json --plot ekf.png",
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


def _iso_date(text: str, option: str):
    import datetime as dt

    try:
        return dt.datetime.fromisoformat(text)
    except ValueError:
        raise UsageError(f"{option}: expected an ISO 8601 date such as 2026-03-02, got {text!r}") from None


def _say(text: str) -> None:
    print(text, file=sys.stderr)


def _known_mode(name: str) -> str:
    """``name`` if it is a mode; else the unknown-mode error, without importing any mode."""
    from estimator.modes import available_modes, get_mode

    if name not in available_modes():
        get_mode(name)  # raises, naming the modes there are
    return name


def _cmd_report(args) -> int:
    from estimator.modes import get_mode
    from sensors.session import atomic_write_text, write_table

    params = _load_params(args.params)
    name = _known_mode(args.mode)
    if args.samples < 0:
        raise UsageError(f"--samples: expected 0 or more, got {args.samples}")
    session = _read_session(args, args.session)  # bad input is refused before the JAX start-up
    out = _output(args.out or args.session / "report.html", "--out")
    csv = _output(args.measures or args.session / f"measures_{name}.csv", "--measures")
    mode = get_mode(name, **params)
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
    from estimator.modes import get_mode
    from sensors.session import SessionError, Table, atomic_write_text, write_table

    params = _load_params(args.params)
    _known_mode(args.mode)
    out = _output(args.out, "--out")
    csv = _output(args.csv, "--csv")
    sessions = [_read_session(args, folder) for folder in args.sessions]  # every one, before any fusion
    mode = get_mode(args.mode, **params)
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


def _cmd_export(args) -> int:
    from estimator.evaluate import EST_SCHEMA
    from estimator.measures import trajectory_from_result, trajectory_from_table
    from estimator.modes import get_mode
    from estimator.replay import replay
    from sensors.mocap.readers import MarkerData, write_c3d, write_trc
    from sensors.session import Table, read_table, write_table

    if args.estimate is not None:
        traj = trajectory_from_table(read_table(args.estimate, EST_SCHEMA, on_bad_rows=args.on_bad_rows))
        label = args.estimate.stem
    else:
        params = _load_params(args.params)
        session = _read_session(args, args.session)
        mode = get_mode(_known_mode(args.mode), **params)
        traj = trajectory_from_result(replay(session, mode).result)
        label = mode.name
    out = _output(args.out or args.session / f"markers_{label}.{args.format}", "--out")
    if len(args.origin) != 3:
        raise UsageError(f"--origin: expected X,Y,Z, got {len(args.origin)} numbers")
    shift = np.asarray(args.origin, float)
    traj = dataclasses.replace(
        traj, shoulder=traj.shoulder + shift, elbow=traj.elbow + shift, wrist=traj.wrist + shift
    )
    if args.format == "csv":
        data = {"t": traj.t}
        for joint in ("shoulder", "elbow", "wrist"):
            for i, axis in enumerate("xyz"):
                data[f"{joint}_{axis}"] = getattr(traj, joint)[:, i]
        write_table(out, Table(data))
    else:
        dt_ = np.diff(traj.t)
        rate = 1.0 / float(np.median(dt_))
        frames = np.round((traj.t - traj.t[0]) * rate).astype(int)
        misplaced = np.abs(traj.t - traj.t[0] - frames / rate).max()  # s, against a regular clock
        if args.format == "c3d" and (np.any(np.diff(frames) != 1) or misplaced > 0.25 / rate):
            raise UsageError(
                f"--format c3d: the frames of {args.estimate or args.session} are not regular at "
                f"{rate:.2f} Hz (C3D has no time column); export as trc or csv"
            )
        markers = MarkerData(
            ["shoulder", "elbow", "wrist"],
            np.stack([traj.shoulder, traj.elbow, traj.wrist], axis=1),
            rate,
            frames + 1,
            str(out),
        )
        (write_trc if args.format == "trc" else write_c3d)(markers, out)
    print(f"wrote {out}: shoulder, elbow, wrist markers, {len(traj.t)} frames (TRC and C3D in mm, CSV in m)")
    return 0


def _cmd_simulate(args) -> int:
    from sensors.simulate import simulate, write_simulation

    sensors = _load_sensors(args.sensor)
    if sensors and not args.no_video:
        raise UsageError("--sensor: a simulated sensor's columns need --no-video (track rewrites camera.csv)")
    start = time.perf_counter()
    sim = simulate(
        seconds=args.seconds,
        seed=args.seed,
        exercise=args.exercise,
        video=not args.no_video,
        **_sim_overrides(args),
    )
    if args.date:
        _iso_date(args.date, "--date")
        sim.session.meta["date"] = args.date
    folder = write_simulation(sim, args.out_dir)
    if sensors:
        from estimator.fusion.synthesis import add_sensor_columns

        add_sensor_columns(folder, sensors, args.seed, sim.camera_true)
    took = time.perf_counter() - start
    print(f"wrote {folder} ({args.exercise}, {args.seconds:g} s, seed {args.seed}) in {took:.1f} s")
    return 0


def _auto_roi(session, colour: str) -> tuple[int, int, int, int]:
    from sensors.camshift import find_band, parse_hue
    from sensors.session import SessionError
    from sensors.video import VideoSource

    hue = parse_hue(colour)
    video = session.video_path
    if video is None or not video.exists():
        raise SessionError(f"{session.path / 'session.json'}: --auto-roi needs the session's video")
    with VideoSource.open(video) as source:
        first = next(iter(source), None)
    if first is None:
        raise SessionError(f"{video}: no frame could be read")
    roi = find_band(first.image, hue)
    if roi is None:
        raise SessionError(
            f"{video}: no saturated blob of hue {hue} ({colour}) in the first frame; give --roi X,Y,W,H"
        )
    return roi


def _cmd_track(args) -> int:
    from sensors.camshift import track_session
    from sensors.session import update_session_json, write_table

    session = _read_session(args, args.session)
    roi, how = args.roi, "--roi"
    if args.auto_roi is not None:
        roi, how = _auto_roi(session, args.auto_roi), f"--auto-roi {args.auto_roi}"
        print(f"band found at {','.join(map(str, roi))} (x,y,w,h px in the first frame)")
    table = track_session(session, roi, shoulder_roi=args.shoulder_roi)
    if roi is not None or args.shoulder_roi is not None:  # stored: the next `track` starts from them
        tracking = dict(session.meta.get("tracking", {}))
        if roi is not None:
            tracking.update(band_roi=list(roi), found_by=how)
        if args.shoulder_roi is not None:
            tracking["shoulder_roi"] = list(args.shoulder_roi)
        update_session_json(args.session, lambda meta: {**meta, "tracking": tracking})
    write_table(args.session / "camera.csv", table)
    lost = int(sum(1 for u in table["u"] if u != u))
    also = ""
    if "shoulder_u" in table:
        also = f", the shoulder target lost in {int(np.isnan(table['shoulder_u']).sum())}"
    print(f"tracked {len(table)} frames ({lost} lost{also}) -> {args.session / 'camera.csv'}")
    return 0


def _warn(session, metrics=None) -> list:
    """The session's plausibility warnings (before a fusion) or the fusion's (with ``metrics``),
    printed on stderr."""
    from estimator.check import check_result, check_session

    found = check_session(session) if metrics is None else check_result(session, metrics)
    for f in found:
        print(f"warning: {f}", file=sys.stderr)
    return found


def _cmd_new_session(args) -> int:
    from estimator.check import HUMAN_LENGTHS_M
    from sensors.session import FORMAT, IMU_SCHEMA, SessionError, atomic_write_text, validate_meta

    out: Path = args.out_dir
    if (out / "session.json").exists():
        raise SessionError(f"{out}: already holds a session (session.json); choose a new folder")
    for key, value in (("upper_arm_length", args.upper_arm), ("forearm_length", args.forearm)):
        lo, hi = HUMAN_LENGTHS_M[key]
        if not lo <= value <= hi:
            flag = "--upper-arm" if key == "upper_arm_length" else "--forearm"
            raise SessionError(f"{flag}: {value:g} m is outside human ranges ({lo:g}-{hi:g} m); give metres")
    camera = _camera_meta(args, None)
    if args.camera_rate:
        camera["rate_hz"] = args.camera_rate
    imu = {"euler": "zyx-deg", "reference_to_shoulder": np.eye(3).tolist()}
    if args.imu_rate:
        imu["rate_hz"] = args.imu_rate
    meta = {
        "format": FORMAT,
        "subject": {"upper_arm_length": args.upper_arm, "forearm_length": args.forearm},
        "imu": imu,
        "camera": camera,
    }
    validate_meta(meta, str(out / "session.json"))
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "imu.csv", ",".join(IMU_SCHEMA.required) + "\n")
    atomic_write_text(out / "camera.csv", "t,u,v\n")
    atomic_write_text(out / "session.json", json.dumps(meta, indent=2) + "\n")
    print(f"wrote a session skeleton in {out}. Next:")
    print(f"  1. fill {out / 'imu.csv'}: t (s), roll, pitch, yaw (degrees, ZYX) of the upper-arm sensor")
    print(f"  2. fill {out / 'camera.csv'} (t, u, v in px), or add a video and run `armtrack track {out}`")
    print(f"  3. the camera pose is a placeholder ('pose': 'uncalibrated'): `armtrack calibrate-pose {out}`")
    print(f"  4. `armtrack check {out}`, then `armtrack replay {out} --mode ekf`")
    return 0


def _cmd_check(args) -> int:
    session = _read_session(args, args.session)
    found = _warn(session)
    if not found:
        print(f"{args.session}: no warnings")
        return 0
    print(f"{args.session}: {len(found)} warning(s)")
    return 2 if args.strict else 0


def _cmd_replay(args) -> int:
    from estimator.modes import get_mode

    params = _load_params(args.params)
    if args.camera_model:
        params["camera_model"] = args.camera_model
    if args.shoulder:
        params["shoulder"] = args.shoulder
    if args.imu_model:
        params["imu_model"] = args.imu_model
    if args.branches:
        params["branches"] = args.branches
    if args.noise_adaptation:
        params["noise_adaptation"] = True
    _known_mode(args.mode)
    session = _read_session(args, args.session)  # bad input is refused before the mode's JAX start-up
    est = _output(args.out or args.session / f"est_{args.mode}.csv", "--out")
    met = _output(args.metrics or args.session / f"metrics_{args.mode}.json", "--metrics")
    _output(args.plot, "--plot")
    mode = _with_sensors(get_mode(args.mode, **params), args.sensor)
    from estimator.metrics import write_estimates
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


def _with_sensors(mode, specs: list[str]):
    """``mode`` fusing the sensors of ``--sensor`` as well (a usage error for a mode that fuses no
    sensors of its own)."""
    if not specs:
        return mode
    import dataclasses

    from estimator.filters import ArmFilterMode

    if not isinstance(mode, ArmFilterMode):
        raise UsageError(f"--sensor: mode {mode.name!r} fuses no other sensors; use ekf, ukf, rts or batch")
    return dataclasses.replace(mode, extra_sensors=(*mode.extra_sensors, *_load_sensors(specs)))


def _cmd_demo(args) -> int:

    from estimator.app.plot import plot_comparison
    from estimator.metrics import write_estimates
    from estimator.modes import available_modes, get_mode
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
    table = track_session(session)
    write_table(folder / "camera.csv", table)
    tracking = tracking_errors(table, read_table(folder / "truth_camera.csv", CAMERA_SCHEMA))
    print(
        f"CAMSHIFT: {tracking['frames']} frames, {tracking['lost']} lost, "
        f"median error {tracking['median_px']:.2f} px (p95 {tracking['p95_px']:.2f} px)"
    )
    session = read_session(folder)
    results, rows = {}, []
    params = _load_params(args.params)
    for name in available_modes():
        accepted = get_mode(name).PARAMETERS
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
        title=f"armtrack demo: simulated {args.exercise} (seed {args.seed}), every mode against the truth",
        camera=table,
    )
    print(
        f"\nwrote {out / 'metrics.json'} and {out / 'comparison.png'} in {time.perf_counter() - start:.1f} s"
    )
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
        results = replay_many(sessions, mode, grid, progress=lambda done, total: bar.update(done - bar.n))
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
    from estimator.modes import get_mode
    from estimator.tune import tune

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


def _calibration_frames(args):
    """Views for `calibrate`: image files, or frames of one video file or live camera."""
    from sensors import calibration as cal
    from sensors.video import VideoSource

    board = cal.Board.parse(args.board, args.square)
    one = args.images[0] if len(args.images) == 1 else None
    if one is not None and (one.isdigit() or Path(one).suffix.lower() in cal.VIDEO_SUFFIXES):
        source = VideoSource.open(int(one) if one.isdigit() else one, max_seconds=args.seconds)
        with source:
            views, scanned = cal.video_views(((f.t, f.image) for f in source), board, count=args.views)
        if not views:
            raise cal.CalibrationError(
                f"{one}: no {board.cols}x{board.rows} chessboard found in any of the {scanned} frames "
                "scanned (every 5th); check --board (inner corners), the lighting and that the whole "
                "board is in the picture"
            )
        print(f"scanned {scanned} frames of {one}: board found in {len(views)} picked views")
        return board, views
    return board, list(cal.load_images(args.images))


def _cmd_calibrate(args) -> int:
    from sensors import calibration as cal

    board, views = _calibration_frames(args)
    res = cal.calibrate(
        views, board, fix_aspect_ratio=args.fix_aspect_ratio, drop_outliers=args.drop_outliers
    )
    for v in res.views:
        state = "no board" if v.corners is None else f"{v.rms:6.3f} px" if v.rms == v.rms else "dropped"
        flag = "  OUTLIER" if v.outlier else ""
        print(f"  {v.name:<40} {state}{flag}")
    K = res.K
    print(
        f"RMS reprojection error {res.rms:.4f} px over {len(res.used)} views "
        f"({len(res.failed)} without a board, {len(res.outliers)} outliers)"
    )
    print(
        f"fx {K[0, 0]:.2f}  fy {K[1, 1]:.2f}  cx {K[0, 2]:.2f}  cy {K[1, 2]:.2f}  "
        f"dist {np.round(res.dist, 5).tolist()}"
    )
    _write_json(args.out, res.to_json())
    print(f"wrote {args.out}")
    return 0


def _cmd_calibrate_pose(args) -> int:
    from sensors import calibration as cal
    from sensors.session import SessionError, read_json, validate_meta

    path = args.session / "session.json"
    meta = read_json(path)
    updates = cal.read_camera_json(args.camera) if args.camera else {}
    subject = None  # subject fields the pose solve also estimated
    if args.board_image is not None:
        board = cal.Board.parse(args.board, args.square)
        cam_meta = {**meta.get("camera", {}), **updates} if isinstance(meta, dict) else updates
        if "K" not in cam_meta or "dist" not in cam_meta:
            raise SessionError(f"{path}: field 'camera.K': missing; give --camera CAMERA.json")
        if len(args.board_origin) != 3 or len(args.board_rpy) != 3:
            raise UsageError("--board-origin and --board-rpy take three numbers each")
        R, t, provenance = cal.pose_from_board_image(
            args.board_image, board, cam_meta["K"], cam_meta["dist"], args.board_origin, args.board_rpy
        )
        print(f"board pose from {args.board_image}: reprojection RMS {provenance['rms_px']:.2f} px")
        centre_std, rotation_std = provenance["centre_std_m"], provenance["rotation_std_deg"]
    else:
        if isinstance(meta, dict) and isinstance(meta.get("camera"), dict):
            meta = {**meta, "camera": {**meta["camera"], **updates}}
            if args.initial_position is not None:
                from models.camera import look_at

                if len(args.initial_position) != 3 or len(args.look_at) != 3:
                    raise UsageError("--initial-position and --look-at take three numbers each")
                R0, t0 = (np.asarray(a) for a in look_at(args.initial_position, args.look_at))
                meta["camera"].update(R=R0.tolist(), t=t0.tolist())
        validate_meta(meta, str(path))
        session = _read_session(args, args.session)
        session.meta = meta
        window = _window(args.window)
        from estimator.selfcal import calibrate_session_pose

        start = time.perf_counter()
        res, provenance = calibrate_session_pose(session, window, args.estimate_forearm)
        R, t = res.R, res.t
        print(
            f"self-calibration over {len(res.frame_t)} frames: RMS {res.rms_px:.2f} px, "
            f"{res.inliers} inliers, {res.steps} steps, {time.perf_counter() - start:.1f} s, {res.result}"
        )
        centre_std, rotation_std = res.centre_std_m, res.rotation_std_deg
        if args.estimate_forearm:
            print(
                f"forearm length {res.forearm_length:.3f} ± {res.forearm_length_std_m:.3f} m (1σ; weakly "
                "determined: prefer a tape measure)"
            )
            subject = {"forearm_length": res.forearm_length}
        if not res.converged:
            print(
                "armtrack: warning: the solve did not converge; check the result before use", file=sys.stderr
            )
    vec = lambda v, digits: "[" + ", ".join(f"{x:.{digits}f}" for x in v) + "]"  # noqa: E731
    print(
        f"camera centre in S: {vec(-R.T @ t, 3)} m ± {vec(1e3 * np.asarray(centre_std), 1)} mm; rotation "
        f"± {vec(rotation_std, 2)} deg about S's x, y, z (1σ, from the fit's residuals); t = {vec(t, 3)} m"
    )
    if args.dry_run:
        return 0
    backup = cal.update_session_camera(
        args.session, {**updates, "R": R.tolist(), "t": t.tolist()}, provenance, subject
    )
    print(f"wrote {path} (previous kept as {backup.name})")
    return 0


def _window(value) -> tuple[float, float] | None:
    """``--window T0,T1`` checked (T1 > T0), or None where not given."""
    if value is None:
        return None
    if len(value) != 2 or not value[1] > value[0]:
        raise UsageError(f"--window: expected T0,T1 with T1 > T0, got {value}")
    return tuple(value)


def _cmd_calibrate_setup(args) -> int:
    from estimator.setup import PARAMETERS, calibrate_session_setup
    from sensors.session import update_session_json

    params = tuple(p.strip() for p in args.params.split(",") if p.strip())

    unknown = [p for p in params if p not in PARAMETERS]
    if unknown or not params:
        raise UsageError(f"--params: expected names from {', '.join(PARAMETERS)}, got {args.params!r}")
    window = _window(args.window)
    session = _read_session(args, args.session)
    start = time.perf_counter()
    res, block = calibrate_session_setup(session, params, window)
    print(
        f"set-up calibration over {res.frames} frames ({res.window[0]:.1f}-{res.window[1]:.1f} s): RMS "
        f"{res.rms_px:.2f} px, {res.inliers} inliers, {res.steps} steps, "
        f"{time.perf_counter() - start:.1f} s, {res.result}; upper arm {res.arm_speed_deg_s:.0f} deg/s rms"
    )
    lines = {
        "time_offset": lambda: (
            f"camera clock offset {1e3 * res.time_offset_s:.1f} ms "
            f"± {1e3 * res.std['time_offset_s']:.1f} (halves: "
            + ", ".join(f"{1e3 * h['time_offset_s']:.1f}" for h in res.halves)
            + ")"
        ),
        "mounting": lambda: (
            "sensor mounting ["
            + ", ".join(f"{v:.2f}" for v in res.mounting_deg)
            + "] deg ± ["
            + ", ".join(f"{v:.2f}" for v in res.std["mounting_deg"])
            + "] (rotation vector)"
        ),
        "band_offset": lambda: (
            f"band offset {100 * res.band_offset_m:.2f} cm ± {100 * res.std['band_offset_m']:.2f} "
            f"(with the forearm length {session.geometry.forearm_length:.3f} m as stated)"
        ),
    }
    for name in params:
        state = "determined" if res.determined[name] else "NOT determined by this data: keeps its prior"
        print(f"  {lines[name]()}: {state}")
    if not res.converged:
        print("armtrack: warning: the solve did not converge; check the result before use", file=sys.stderr)
    if args.dry_run:
        return 0
    backup = update_session_json(args.session, lambda meta: {**meta, "setup": block})
    print(f"wrote {args.session / 'session.json'} (previous kept as {backup.name})")
    return 0


def _cmd_import_xbus(args) -> int:
    from sensors import xsens
    from sensors.session import SessionError, write_table

    if not args.file.exists():
        raise SessionError(f"{args.file}: file not found")
    layout = None
    if args.legacy_layout:
        try:
            mode, settings = (int(v, 16) for v in args.legacy_layout.split(","))
        except ValueError:
            raise UsageError(
                f"--legacy-layout: expected MODE,SETTINGS in hex, got {args.legacy_layout!r}"
            ) from None
        layout = xsens.LegacyLayout(mode, settings)
    report = xsens.read_xbus_file(args.file, layout)
    try:
        table = xsens.samples_to_imu_table(report.samples, args.rate)
    except xsens.XbusError as exc:
        raise SessionError(f"{args.file}: {exc}") from None
    write_table(args.out, table)
    print(
        f"{args.file}: {len(table)} samples, {report.frames} frames, {report.bad_checksums} bad checksums, "
        f"{report.skipped_bytes} bytes skipped, {report.bad_messages} undecodable, "
        f"{report.dropped_samples} dropped (counter gaps) -> {args.out}"
    )
    for e in report.errors[:5]:
        print(f"  {e}")
    return 0


def _cmd_record(args) -> int:
    from sensors.record import open_imu, record
    from sensors.session import SessionClock

    clock = SessionClock()  # one clock for both streams
    source = _camera_source(args, clock)
    imu = open_imu(args.imu, args.imu_kind, args.text_format, args.imu_rate, args.baud)
    subject = {"upper_arm_length": args.upper_arm or 0.30, "forearm_length": args.forearm or 0.27}
    if args.upper_arm is None or args.forearm is None:
        subject["lengths_measured"] = False  # said again after the recording (below)
    frames = iter(source) if source is not None else None
    print(f"recording to {args.out_dir} (Ctrl-C to stop)", file=sys.stderr)
    imu_meta = {"kind": args.imu_kind, "port": args.imu}
    monitor = _fault_monitor(source)
    stats = record(
        args.out_dir,
        imu,
        frames,
        _camera_meta(args, source),
        subject,
        args.seconds,
        clock=clock,
        imu_meta=imu_meta,
        monitor=monitor,
    )
    if source is not None:
        source.close()
    _say_faults(monitor)
    print(
        f"recorded {stats.seconds:.1f} s: {stats.imu_samples} IMU samples "
        f"({stats.imu_dropped} dropped by the "
        f"device, {stats.malformed} malformed), {stats.frames} frames ({stats.dropped_frames} dropped) "
        f"-> {args.out_dir}"
    )
    for e in stats.errors:
        print(f"armtrack: error: {e}", file=sys.stderr)
    if subject.get("lengths_measured") is False:
        print(
            "armtrack: warning: arm lengths not given; session.json says "
            f"{subject['upper_arm_length']:.2f} m upper arm and {subject['forearm_length']:.2f} m forearm "
            "(typical adult values). Measure them and edit session.json (or pass --upper-arm/--forearm "
            "next time): every position depends on them",
            file=sys.stderr,
        )
    return 1 if stats.errors and not stats.imu_samples else 0


def _cmd_live(args) -> int:
    import cv2

    from estimator.app.live import live_fusion, run_live
    from estimator.filters import ArmFilterMode
    from estimator.modes import get_mode
    from sensors.record import open_imu
    from sensors.session import SessionError, read_json

    setup_path = args.setup / "session.json" if args.setup.is_dir() else args.setup
    setup = read_json(setup_path)
    mode = get_mode(args.mode, **_load_params(args.params))
    if not isinstance(mode, ArmFilterMode) or not mode.online:  # rts, batch: offline
        raise UsageError(f"--mode {args.mode}: live fusion needs an online filter (ekf or ukf)")
    if args.camera is None:
        raise UsageError("--camera: live fusion needs a camera (an index or a video file)")
    roi = args.roi or (setup.get("simulation", {}) if isinstance(setup, dict) else {}).get("band_roi")
    if roi is None:
        raise UsageError("--roi: live tracking needs the band's box in the first frame (X,Y,W,H in px)")
    if args.out != "-" and Path(args.out).exists():
        raise SessionError(f"{args.out}: already exists; live output never overwrites a file")
    out = sys.stdout if args.out == "-" else open(args.out, "x", encoding="utf-8")
    fusion = live_fusion(setup, mode, out)  # compile before the sensors start streaming
    source = _camera_source(args, fusion.clock)  # one clock, counting from here, as record's
    imu = open_imu(args.imu, args.imu_kind, args.text_format, args.imu_rate, args.baud)
    preview = None
    if args.preview:
        cam = setup["camera"]
        preview = cv2.VideoWriter(
            str(args.preview), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (cam["width"], cam["height"])
        )
    monitor = _fault_monitor(source)
    try:
        run_live(
            fusion,
            setup,
            imu,
            iter(source),
            tuple(roi) if roi else None,
            args.record,
            args.seconds,
            preview=preview,
            monitor=monitor,
        )
    except ValueError as exc:
        raise SessionError(str(exc)) from None
    finally:
        source.close()
        if out is not sys.stdout:
            out.close()
        if preview is not None:
            preview.release()
    s = fusion.report.summary()
    fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
    print(
        f"live {args.mode}: {fusion.rows} estimates, {s['events']} events; steady-state latency "
        f"(after the first {fusion.report.settle_s:g} s, {s['steady_events']} events) median "
        f"{fmt(s['steady_median_latency_ms'])} ms, mean {fmt(s['steady_mean_latency_ms'])} ms, p95 "
        f"{fmt(s['steady_p95_latency_ms'])} ms; whole run with the start-up "
        f"({fmt(s['startup_s'])} s to compile, {s['buffered_events']} events buffered) mean "
        f"{fmt(s['mean_latency_ms'])} ms, p95 {fmt(s['p95_latency_ms'])} ms; backlog "
        f"{s['backlog_first_half_mean']:.2f} -> {s['backlog_second_half_mean']:.2f} events"
        + (f"; {fusion.late_events} late events left out" if fusion.late_events else ""),
        file=sys.stderr,
    )
    _say_faults(monitor)
    return 0


def _cmd_emulate_imu(args) -> int:
    from sensors.emulators import TextImuEmulator, XbusEmulator

    imu = _read_session(args, args.session).imu
    emu = (XbusEmulator if args.kind == "xbus" else TextImuEmulator)(imu, speed=args.speed)
    with emu:
        print(f"{args.kind} IMU on {emu.path} ({len(imu)} samples); Ctrl-C to stop", flush=True)
        if args.kind == "text":
            emu.play()
        try:
            while not emu.done.wait(0.2):
                pass
            print("stream finished; Ctrl-C to stop", flush=True)
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    return 0


def _cmd_import_mocap(args) -> int:
    from sensors.mocap import UE_ADL_MAP, MarkerMap, VirtualSensors, import_to_session

    marker_map = MarkerMap.from_json(args.markers) if args.markers else UE_ADL_MAP
    virtual = None
    if args.virtual_sensors:
        virtual = VirtualSensors(
            seed=args.seed,
            flexion_axis=args.flexion_axis,
            imu_noise_deg=args.imu_noise,
            pixel_noise_px=args.pixel_noise,
            outlier_fraction=args.outliers,
            gap_fraction=args.gaps,
            shoulder_target=args.shoulder_target,
            magnetometer=args.magnetometer,
            imu_rate_hz=args.imu_rate,
            camera_distance_m=args.camera_distance,
            camera_azimuth_deg=args.camera_azimuth,
            taped_lengths_cm=args.taped_lengths,
        )
    sensors = _load_sensors(args.sensor)
    if sensors and not args.virtual_sensors:
        raise UsageError(
            "--sensor needs --virtual-sensors: its columns are synthesised with the virtual camera"
        )
    _, report, written = import_to_session(
        args.trial,
        args.static,
        args.side,
        args.out,
        marker_map,
        virtual,
        args.overwrite,
        args.up,
        elbow_centre=args.elbow_centre,
    )
    print(
        f"{args.trial.name}: {report['frames_with_truth']}/{report['frames']} frames with truth, "
        f"{'left arm mirrored, ' if report['mirrored'] else ''}"
        f"upper arm {100 * report['upper_arm_length_m']:.1f} cm, "
        f"forearm {100 * report['forearm_length_m']:.1f} cm (std {report['forearm_length_std_mm']:.1f} mm, "
        f"elbow at the {report['elbow_centre']}), "
        f"glenohumeral residual {report['glenohumeral_residual_mm']:.1f} mm, "
        f"shoulder moves {report['shoulder_displacement_mean_cm']:.1f} cm on average"
    )
    if "floors" in report:
        f = report["floors"]
        print(
            f"model floor: true wrist {f['arc_distance_' + args.flexion_axis + '_mean_cm']:.1f} cm (mean) "
            f"from the 4-DOF flexion arc ({args.flexion_axis} axis)"
        )
    if sensors:
        from estimator.fusion.synthesis import add_sensor_columns

        added = add_sensor_columns(args.out, sensors, args.seed)
        print(f"{args.out / 'camera.csv'}: added {', '.join(added) or 'no columns'}")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _cmd_evaluate(args) -> int:
    from estimator.evaluate import evaluate_files

    _output(args.out, "--out")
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


def _cmd_bench(args) -> int:
    from estimator.app import bench

    print(f"machine: {bench.machine()}")
    results = {"machine": bench.machine()}
    what = {w.strip() for w in args.what.split(",") if w.strip()}
    known = ("many", "batch", "tracker", "live", "soak", "startup", "demo", "archive")
    unknown = what - set(known)
    if unknown:
        names = ", ".join(sorted(unknown))
        raise UsageError(f"--what: unknown benchmark(s) {names}; expected {', '.join(known)}")
    sessions, modes = args.sessions, ("geometric", "ekf", "ukf", "rts", "batch")
    if args.quick:
        what, sessions = {"startup", "many", "demo", "archive"}, 32
        modes = ("geometric", "ekf", "rts", "batch")
    if "startup" in what:
        results["startup"] = bench.bench_startup(modes=modes)
    if "batch" in what:
        results["batch"] = bench.bench_batch()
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
    if "demo" in what:
        results["demo"] = bench.bench_demo()
    if "archive" in what:
        results["archive"] = bench.bench_archive(16 if args.quick else 64)
    if args.out:
        _write_json(args.out, results)
    return 0


def _cmd_replay_all(args) -> int:
    from tqdm import tqdm

    from estimator.archive import find_sessions, replay_archive, summary_table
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
    if args.gyro_delay is not None:
        changes["gyro_delay"] = args.gyro_delay

    import jax

    jax.config.update("jax_enable_x64", True)  # long recordings integrate many small rotations
    from estimator.orientation import OrientationParams, estimate_orientation

    try:
        params = OrientationParams().replace(**changes)
    except ValueError as exc:
        raise SessionError(f"{args.params or '--gyro-delay'}: {exc}") from None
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
    refused = f"{res.acc_refused} accelerometer"
    if args.mag:
        refused += f", {res.mag_refused} magnetometer (disturbed field)"
    print(
        f"{args.imu}: {len(res.t)} samples, {res.t[-1] - res.t[0]:.1f} s ({kind}); "
        f"refused {refused} samples; {elapsed:.1f} s -> {args.out}"
    )
    return 0


def _cmd_cache(args) -> int:
    from estimator.runtime import cache_dir, cache_usage, clear_cache

    folder = cache_dir()
    if folder is None:
        print("the compilation cache is off (ARMTRACK_CACHE_DIR is set to turn it off)")
        return 0
    programs, size = cache_usage(folder)
    if args.clear:
        freed = clear_cache(folder)
        print(f"{folder}: deleted {programs} compiled programs ({freed / 2**20:.1f} MB)")
    else:
        print(f"{folder}: {programs} compiled programs, {size / 2**20:.1f} MB")
    return 0


_COMMANDS = {
    "demo": _cmd_demo,
    "simulate": _cmd_simulate,
    "track": _cmd_track,
    "replay": _cmd_replay,
    "check": _cmd_check,
    "new-session": _cmd_new_session,
    "sweep": _cmd_sweep,
    "tune": _cmd_tune,
    "bench": _cmd_bench,
    "calibrate": _cmd_calibrate,
    "calibrate-pose": _cmd_calibrate_pose,
    "calibrate-setup": _cmd_calibrate_setup,
    "import-xbus": _cmd_import_xbus,
    "record": _cmd_record,
    "live": _cmd_live,
    "emulate-imu": _cmd_emulate_imu,
    "import-mocap": _cmd_import_mocap,
    "orient": _cmd_orient,
    "evaluate": _cmd_evaluate,
    "report": _cmd_report,
    "progress": _cmd_progress,
    "export": _cmd_export,
    "cache": _cmd_cache,
    "replay-all": _cmd_replay_all,
}


def main(argv: list[str] | None = None) -> int:
    """The command line. Arguments are parsed, and bad ones refused, before JAX is imported."""
    from estimator.modes import ModeParameterError, UnknownModeError
    from estimator.runtime import configure_xla, enable_compilation_cache
    from sensors.session import BadRowError, SessionError

    args = None
    try:
        args = _build_parser().parse_args(argv)
        configure_xla()  # the application's process-wide XLA settings, before any JAX computation
        if not args.no_cache:
            try:
                enable_compilation_cache()
            except ValueError as exc:  # a bad ARMTRACK_CACHE_MAX_MB
                raise UsageError(str(exc)) from None
        return _COMMANDS[args.command](args)
    except (UsageError, SessionError, UnknownModeError, ModeParameterError) as exc:
        hint = ""
        if isinstance(exc, BadRowError) and getattr(args, "on_bad_rows", None) == "error":
            hint = " (--on-bad-rows drop skips such rows and reports them)"
        print(f"armtrack: error: {exc}{hint}", file=sys.stderr)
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
