"""The command line's sessions: simulate, track, check, new-session, import-xbus, import-mocap, export."""

from __future__ import annotations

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
    _add_reach,
    _add_sensor_option,
    _camera_meta,
    _known_mode,
    _load_params,
    _load_sensors,
    _mode,
    _output,
    _reach_margin_m,
    _read_session,
    _roi,
    _sim_overrides,
    _vector,
    _warn,
)


def add_parsers(sub) -> None:
    """The simulate, track, check, new-session, import-xbus, import-mocap, export commands."""
    _add_simulate(sub)
    _add_track(sub)
    _add_check(sub)
    _add_new_session(sub)
    _add_import_xbus(sub)
    _add_import_mocap(sub)
    _add_export(sub)


def _add_simulate(sub) -> None:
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
        "--no-video",
        action="store_true",
        help="write camera.csv from the projected truth instead (with the tracker's error on a real arm: a"
        " steady offset and a slow drift; with --ideal-arm 1.5 px of white noise)",
    )
    s.add_argument("--unmodelled-errors", action="store_true", help=_UNMODELLED_HELP)
    s.add_argument("--realistic-setup", action="store_true", help=_REALISTIC_HELP)
    s.add_argument("--ideal-arm", action="store_true", help=_IDEAL_ARM_HELP)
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
    _add_sensor_option(s, "its columns synthesised from the truth as well (with --no-video)")


def _add_track(sub) -> None:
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
    _add_reach(t)
    _add_bad_rows(t)


def _add_check(sub) -> None:
    k = sub.add_parser(
        "check",
        help="plausibility warnings of a session: units, camera pose, time overlap, rates",
        epilog="example: armtrack check examples/sessions/minimal --strict",
    )
    k.add_argument("session", type=Path)
    k.add_argument("--strict", action="store_true", help="exit with status 2 when there is a warning")
    _add_bad_rows(k)


def _add_new_session(sub) -> None:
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


def _add_import_xbus(sub) -> None:
    x = sub.add_parser("import-xbus", help="convert a raw Xsens Xbus byte log to a session's imu.csv")
    x.add_argument("file", type=Path)
    x.add_argument("--out", type=Path, required=True, help="imu.csv to write")
    x.add_argument("--rate", type=float, help="sample rate (Hz) when the log has no sample time")
    x.add_argument(
        "--legacy-layout",
        help="legacy MTData layout as MODE,SETTINGS in hex (e.g. 0x6,0x5) when the log lacks the config",
    )


def _add_import_mocap(sub) -> None:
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
        "--functional",
        type=Path,
        nargs="+",
        metavar="TRIAL",
        default=(),
        help="the subject's other trials of the same arm, pooled with this one to locate the shoulder's "
        "centre and the elbow's axis (one short task may move the joints too little); the single trial's "
        "fit is reported beside the pooled one",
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
    im.add_argument(
        "--video",
        action="store_true",
        help="render the trial through the virtual camera as video.avi (the simulator's room, the torso, "
        "arm, hand and band; implies --virtual-sensors): camera.csv then comes from `armtrack track OUT`, "
        "truth_camera.csv holds the band's true pixel",
    )
    im.add_argument(
        "--occlusion",
        action="append",
        default=[],
        metavar="START,SECONDS",
        help="with --video: another hand slides over the band at START s for SECONDS (repeatable)",
    )
    im.add_argument(
        "--distractor", action="store_true", help="with --video: a ball of nearby hue circling the band"
    )
    im.add_argument("--overwrite", action="store_true", help="replace existing files in --out")
    _add_sensor_option(im, "its columns synthesised from the markers as well (with --virtual-sensors)")


def _add_export(sub) -> None:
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
    _add_bad_rows(ex)


def _iso_date(text: str, option: str):
    import datetime as dt

    try:
        return dt.datetime.fromisoformat(text)
    except ValueError:
        raise UsageError(f"{option}: expected an ISO 8601 date such as 2026-03-02, got {text!r}") from None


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


def _cmd_track(args) -> int:
    from sensors.camshift import LOST_REASONS, track_session
    from sensors.session import update_session_json, write_table

    session = _read_session(args, args.session)
    roi, how = args.roi, "--roi"
    if args.auto_roi is not None:
        roi, how = _auto_roi(session, args.auto_roi), f"--auto-roi {args.auto_roi}"
        print(f"band found at {','.join(map(str, roi))} (x,y,w,h px in the first frame)")
    reach, margin = None, _reach_margin_m(args)
    if margin is not None:
        from estimator.fusion.reach import ArmReach

        reach = ArmReach(session, margin_m=margin)
    table = track_session(session, roi, shoulder_roi=args.shoulder_roi, reach=reach)
    if roi is not None or args.shoulder_roi is not None:  # stored: the next `track` starts from them
        tracking = dict(session.meta.get("tracking", {}))
        if roi is not None:
            tracking.update(band_roi=list(roi), found_by=how)
        if args.shoulder_roi is not None:
            tracking["shoulder_roi"] = list(args.shoulder_roi)
        update_session_json(args.session, lambda meta: {**meta, "tracking": tracking})
    write_table(args.session / "camera.csv", table)
    lost = int(sum(1 for u in table["u"] if u != u))
    why = [r for r in table.extra["lost_reason"] if r]
    counts = ", ".join(f"{why.count(r)} {r.replace('_', ' ')}" for r in LOST_REASONS if r in why)
    also = f": {counts}" if counts else ""
    if "shoulder_u" in table:
        also += f"; the shoulder target lost in {int(np.isnan(table['shoulder_u']).sum())}"
    bound = "over the whole frame" if reach is None else f"within the arm's reach (+{args.reach_margin:g} cm)"
    print(f"tracked {len(table)} frames {bound} ({lost} lost{also}) -> {args.session / 'camera.csv'}")
    return 0


def _cmd_check(args) -> int:
    session = _read_session(args, args.session)
    found = _warn(session)
    if not found:
        print(f"{args.session}: no warnings")
        return 0
    print(f"{args.session}: {len(found)} warning(s)")
    return 2 if args.strict else 0


def _cmd_new_session(args) -> int:
    from estimator.analysis.check import HUMAN_LENGTHS_M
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
    print(f"  4. `armtrack check {out}`, then `armtrack replay {out}`")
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


def _cmd_import_mocap(args) -> int:
    from sensors.mocap import UE_ADL_MAP, MarkerMap, VirtualSensors, import_to_session
    from sensors.mocap.segments import POORLY_DETERMINED_CONDITION

    marker_map = MarkerMap.from_json(args.markers) if args.markers else UE_ADL_MAP
    virtual = None
    if (args.occlusion or args.distractor) and not args.video:
        raise UsageError("--occlusion and --distractor are drawn in the video: they need --video")
    occlusions = tuple(_occlusion(text) for text in args.occlusion)
    if args.video or args.virtual_sensors:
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
            video=args.video,
            occlusions=occlusions,
            distractor=args.distractor,
        )
    sensors = _load_sensors(args.sensor)
    if sensors and virtual is None:
        raise UsageError(
            "--sensor needs --virtual-sensors: its columns are synthesised with the virtual camera"
        )
    if sensors and args.video:
        raise UsageError("--sensor adds columns to camera.csv, which --video leaves to `armtrack track`")
    started = time.perf_counter()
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
        functional=args.functional,
    )
    print(
        f"{args.trial.name}: {report['frames_with_truth']}/{report['frames']} frames with truth, "
        f"{'left arm mirrored, ' if report['mirrored'] else ''}"
        f"upper arm {100 * report['upper_arm_length_m']:.1f} cm, "
        f"forearm {100 * report['forearm_length_m']:.1f} cm (std {report['forearm_length_std_mm']:.1f} mm, "
        f"elbow at the {report['elbow_centre']}), "
        f"glenohumeral residual {report['glenohumeral_residual_mm']:.1f} mm "
        f"(condition {report['glenohumeral_condition']:.0f}"
        f"{f', {len(args.functional) + 1} trials pooled' if args.functional else ''}), "
        f"shoulder moves {report['shoulder_displacement_mean_cm']:.1f} cm on average"
    )
    single = report.get("single_trial", {})
    if "upper_arm_length_m" in single:
        print(
            f"this trial alone: upper arm {100 * single['upper_arm_length_m']:.1f} cm, condition "
            f"{single['glenohumeral_condition']:.0f}, its shoulder centre "
            f"{single['shoulder_centre_shift_mm']:.0f} mm from the pooled one"
        )
    elif not args.functional and report["glenohumeral_condition"] > POORLY_DETERMINED_CONDITION:
        print(
            f"armtrack: warning: {args.trial.name}: the shoulder's centre is poorly determined by this trial "
            f"alone (condition {report['glenohumeral_condition']:.0f} > {POORLY_DETERMINED_CONDITION:g}); "
            "--functional with the subject's other trials pools them",
            file=sys.stderr,
        )
    if "floors" in report:
        f = report["floors"]
        print(
            f"model floor: true wrist {f['arc_distance_' + args.flexion_axis + '_mean_cm']:.1f} cm (mean) "
            f"from the 4-DOF flexion arc ({args.flexion_axis} axis)"
        )
    if args.video:
        from sensors.session import CAMERA_SCHEMA, read_table

        truth_px = read_table(args.out / "truth_camera.csv", CAMERA_SCHEMA)
        seen = sum(v == "1" for v in truth_px.extra["visible"])
        print(
            f"{args.out / 'video.avi'}: {len(truth_px)} frames ({virtual.width}x{virtual.height}, "
            f"{virtual.camera_rate_hz:g} fps), the band in view on {seen}, imported and rendered in "
            f"{time.perf_counter() - started:.1f} s; camera.csv: armtrack track {args.out}"
        )
    if sensors:
        from estimator.fusion.synthesis import add_sensor_columns

        added = add_sensor_columns(args.out, sensors, args.seed)
        print(f"{args.out / 'camera.csv'}: added {', '.join(added) or 'no columns'}")
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _occlusion(text: str) -> tuple[float, float]:
    """``--occlusion START,SECONDS``."""
    parts = text.split(",")
    try:
        start, seconds = (float(p) for p in parts)
    except ValueError:
        raise UsageError(f"--occlusion {text!r}: expected START,SECONDS (s), e.g. 1.5,0.8") from None
    if not (start >= 0 and seconds > 0):
        raise UsageError(f"--occlusion {text!r}: expected START >= 0 and SECONDS > 0")
    return start, seconds


def _cmd_export(args) -> int:
    from estimator.analysis.evaluate import EST_SCHEMA
    from estimator.analysis.measures import trajectory_from_result, trajectory_from_table
    from estimator.fusion.inputs import setup_parts
    from estimator.replay import replay
    from sensors.mocap.readers import MarkerData, write_c3d, write_trc
    from sensors.session import Table, read_table, write_table

    if args.estimate is not None:
        traj = trajectory_from_table(read_table(args.estimate, EST_SCHEMA, on_bad_rows=args.on_bad_rows))
        label = args.estimate.stem
    else:
        params = _load_params(args.params)
        session = _read_session(args, args.session)
        mode = _mode(_known_mode(args.mode), params)
        traj = trajectory_from_result(replay(session, mode).result, setup_parts(session)[0].upper_arm_length)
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


COMMANDS = {
    "simulate": _cmd_simulate,
    "track": _cmd_track,
    "check": _cmd_check,
    "new-session": _cmd_new_session,
    "import-xbus": _cmd_import_xbus,
    "import-mocap": _cmd_import_mocap,
    "export": _cmd_export,
}
