"""The command line's devices: record, live, emulate-imu."""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from estimator.app.cli.common import (
    UsageError,
    _add_bad_rows,
    _add_reach,
    _add_sensor_option,
    _camera_meta,
    _load_params,
    _load_sensors,
    _reach_margin_m,
    _read_session,
    _roi,
)


def add_parsers(sub) -> None:
    """The record, live, emulate-imu commands."""
    _add_record(sub)
    _add_live(sub)
    _add_emulate_imu(sub)


def _add_record(sub) -> None:
    rec = sub.add_parser("record", help="record a session from an IMU on a serial port and a camera")
    _sensor_arguments(rec)
    rec.add_argument("out_dir", type=Path)
    rec.add_argument("--seconds", type=float, help="stop after S seconds (default: until Ctrl-C)")


def _add_live(sub) -> None:
    lv = sub.add_parser("live", help="fuse live: IMU on a serial port + camera, estimates as CSV")
    _sensor_arguments(lv)
    lv.add_argument(
        "--setup", type=Path, required=True, help="a session.json (or its folder): subject, camera pose"
    )
    lv.add_argument("--mode", default="ekf", help="an online filter mode: ekf (default) or ukf")
    _add_reach(lv)
    lv.add_argument("--params", type=Path, help="mode parameters from a JSON file")
    lv.add_argument("--roi", type=_roi, help="X,Y,W,H of the band in the first frame (px)")
    lv.add_argument("--out", default="-", help="estimates CSV (default: stdout)")
    lv.add_argument("--record", type=Path, help="also record the session (with the live camera.csv) here")
    lv.add_argument("--preview", type=Path, help="write the video with the estimated arm drawn on it")
    lv.add_argument("--seconds", type=float, help="stop after S seconds (default: until Ctrl-C)")
    _add_sensor_option(lv, "fused as well, its samples from --emulate-sensors")
    lv.add_argument(
        "--emulate-sensors",
        type=Path,
        metavar="SESSION",
        help="a session folder whose camera.csv holds the --sensor columns: each sensor's recorded"
        " sample k is fused with live camera frame k (play that session's video with --camera)",
    )


def _emulated_sensors(args):
    """``--sensor`` with ``--emulate-sensors``: the sensors and their samples, frame by frame, from
    that session (None without them; a usage error for one without the other)."""
    if not args.sensor and args.emulate_sensors is None:
        return None
    if not args.sensor:
        raise UsageError("--emulate-sensors: name the sensors to emulate with --sensor PATH.py:CLASS")
    if args.emulate_sensors is None:
        raise UsageError(
            "--sensor: live fusion reads no device for a sensor of your own; give --emulate-sensors"
            " SESSION to fuse its recorded samples frame by frame (or push them from Python:"
            " LiveFusion.push_frame(t, wrist, extras={name: (z, valid)}))"
        )
    from estimator.app.emulated import emulated_samples

    sensors = _load_sensors(args.sensor)
    return sensors, emulated_samples(sensors, _read_session(args, args.emulate_sensors))


def _add_emulate_imu(sub) -> None:
    em = sub.add_parser("emulate-imu", help="serve a session's IMU as a device on a pseudo-terminal")
    em.add_argument("session", type=Path)
    em.add_argument("--kind", choices=("xbus", "text"), default="xbus")
    em.add_argument("--speed", type=float, default=1.0, help="playback speed (1: real time)")
    _add_bad_rows(em)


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
    from estimator.modes import get_mode
    from estimator.modes.filters import ArmFilterMode
    from sensors.record import open_imu
    from sensors.session import SessionError, read_json

    setup_path = args.setup / "session.json" if args.setup.is_dir() else args.setup
    setup = read_json(setup_path)
    mode = get_mode(args.mode, **_load_params(args.params))
    if not isinstance(mode, ArmFilterMode) or not mode.online:  # rts, batch: offline
        raise UsageError(f"--mode {args.mode}: live fusion needs an online filter (ekf or ukf)")
    if args.camera is None:
        raise UsageError("--camera: live fusion needs a camera (an index or a video file)")
    emulated = _emulated_sensors(args)
    if emulated:
        mode = dataclasses.replace(mode, extra_sensors=(*mode.extra_sensors, *emulated[0]))
    roi = args.roi or (setup.get("simulation", {}) if isinstance(setup, dict) else {}).get("band_roi")
    if roi is None:
        raise UsageError("--roi: live tracking needs the band's box in the first frame (X,Y,W,H in px)")
    reach_margin = _reach_margin_m(args)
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
            emulated=emulated[1] if emulated else None,
            reach_margin_m=reach_margin,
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


COMMANDS = {
    "record": _cmd_record,
    "live": _cmd_live,
    "emulate-imu": _cmd_emulate_imu,
}
