"""The command line's calibration: calibrate, calibrate-pose, calibrate-setup."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from estimator.app.cli.common import (
    UsageError,
    _add_bad_rows,
    _read_session,
    _vector,
    _write_json,
)


def add_parsers(sub) -> None:
    """The calibrate, calibrate-pose, calibrate-setup commands."""
    _add_calibrate(sub)
    _add_calibrate_pose(sub)
    _add_calibrate_setup(sub)


def _add_calibrate(sub) -> None:
    c = sub.add_parser("calibrate", help="camera intrinsics from chessboard images, a video or a camera")
    c.add_argument("images", nargs="+", help="image files; or one video file; or one camera index (e.g. 0)")
    c.add_argument("--board", default="9x6", help="inner corners COLSxROWS (default 9x6)")
    c.add_argument("--square", type=float, default=0.025, help="square size in m (default 0.025)")
    c.add_argument("--out", type=Path, required=True, help="CAMERA.json to write")
    c.add_argument("--fix-aspect-ratio", action="store_true", help="fx = fy (OpenCV CALIB_FIX_ASPECT_RATIO)")
    c.add_argument("--drop-outliers", action="store_true", help="recalibrate without the outlier views")
    c.add_argument("--views", type=int, default=20, help="views to pick from a video or camera (default 20)")
    c.add_argument("--seconds", type=float, default=30.0, help="how long to read a live camera (s)")


def _add_calibrate_pose(sub) -> None:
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
    _add_bad_rows(q)


def _add_calibrate_setup(sub) -> None:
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
        "moving shoulder and tape-measure lengths: see docs/tutorials/motion-capture.md)",
    )
    cs.add_argument("--dry-run", action="store_true", help="print the result, do not write session.json")
    _add_bad_rows(cs)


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


def _window(value) -> tuple[float, float] | None:
    """``--window T0,T1`` checked (T1 > T0), or None where not given."""
    if value is None:
        return None
    if len(value) != 2 or not value[1] > value[0]:
        raise UsageError(f"--window: expected T0,T1 with T1 > T0, got {value}")
    return tuple(value)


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
        from estimator.calibrate.selfcal import calibrate_session_pose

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


def _cmd_calibrate_setup(args) -> int:
    from estimator.calibrate.setup import PARAMETERS, calibrate_session_setup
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


COMMANDS = {
    "calibrate": _cmd_calibrate,
    "calibrate-pose": _cmd_calibrate_pose,
    "calibrate-setup": _cmd_calibrate_setup,
}
