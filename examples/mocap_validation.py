"""Validate armtrack against a lab's motion capture: every trial of a UE_ADL-style folder imported
with virtual sensors, fused by each mode, scored against the markers, summarised per task.

    python examples/mocap_validation.py ../shared/data/ue-adl --out mocap-validation

The folder holds one sub-folder per subject with ``<SUBJECT>_static.csv`` and task trials named
``<SUBJECT><TASK><SIDE><k>.csv`` (TASK: A reach across, C comb hair, D drink, F forward reach;
SIDE: R or L). Writes each session under ``--out``, ``results.json`` (every trial, every mode) and
prints the per-task table of the user guide (docs/tutorials/motion-capture.md: mean over trials of
the per-trial mean and p95 errors, cm), beside the model's floors: how far the shoulder moves, and
how far the true wrist lies from the 4-DOF model's flexion arc. A mode named ``NAME+free`` runs
with a free shoulder (``shoulder=free``), ``NAME+both`` with the raw gyroscope and accelerometer as well
(``imu_model=both``; ``NAME+free+both`` both), ``NAME+raw`` with them instead of the device's
orientation (``imu_model=raw``), ``+nomag`` without the magnetometer that ``--magnetometer`` gives the
virtual IMU, ``+sensor`` with the sensor of ``--sensor PATH.py:CLASS`` as well (its columns emitted by
the virtual sensors); with ``--shoulder-target`` the virtual camera also
sees a target on the shoulder. ``--pixel-noise`` and ``--outliers`` make the virtual camera's tracking
noisier than the modes' stated 1.5 px (what a webcam's band tracking gives); after the table, each
filter mode's camera NIS per degree of freedom, gated frames and the pixel noise it learnt
(``noise_adaptation``), and its wrist against ``geometric``'s trial by trial.

With ``--video`` each trial is also rendered through the same virtual camera
(``import-mocap --video``: the simulator's room, the torso, arm, hand and band), tracked by
CAMSHIFT within the arm's reach (``armtrack track``), and fused by each mode from the tracked
pixels; a second table gives, per task, the tracker's error against the band's true pixel and each
mode's wrist from the tracked pixels beside its wrist from the virtual ones. ``--subjects`` keeps
some subjects (e.g. ``ADL004,ADL005``, the validation subjects).
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

import estimator
from estimator.fusion import load_sensor
from estimator.fusion.reach import ArmReach
from estimator.fusion.synthesis import add_sensor_columns
from estimator.replay import replay
from sensors.camshift import track_session
from sensors.datasets import mocap_trials
from sensors.mocap import VirtualSensors, import_to_session
from sensors.session import CAMERA_SCHEMA, read_session, read_table, write_table

TASKS = {"A": "reach across", "C": "comb hair", "D": "drink", "F": "forward reach"}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("root", type=Path)
    p.add_argument("--out", type=Path, default=Path("mocap-validation"))
    p.add_argument("--modes", default="geometric,ekf,rts,batch")
    p.add_argument("--flexion-axis", default="epicondyles")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--params", type=Path, help="parameters (JSON) for the filter modes, e.g. params/real_arms.json"
    )
    p.add_argument(
        "--shoulder-target",
        action="store_true",
        help="the virtual camera also sees a target on the shoulder (camera.csv's shoulder_u, shoulder_v)",
    )
    p.add_argument(
        "--magnetometer", action="store_true", help="the virtual IMU also has a magnetometer (mag_*)"
    )
    p.add_argument("--pixel-noise", type=float, default=1.5, help="the virtual camera's pixel noise (px)")
    p.add_argument("--outliers", type=float, default=0.0, help="fraction of camera frames 20-60 px off (0-1)")
    p.add_argument(
        "--elbow-centre",
        default="epicondyles",
        choices=("epicondyles", "functional"),
        help="the truth's elbow (import-mocap --elbow-centre)",
    )
    p.add_argument(
        "--sensor",
        help="a sensor of your own (PATH.py:CLASS, e.g. examples/elbow_marker.py:ElbowMarker): the virtual "
        "sensors emit its columns, and a mode named NAME+sensor fuses it",
    )
    p.add_argument(
        "--video",
        action="store_true",
        help="also render each trial as video, track it and fuse the tracked pixels (a second table)",
    )
    p.add_argument("--subjects", help="only these subjects, comma-separated (e.g. ADL004,ADL005)")
    p.add_argument(
        "--page",
        type=Path,
        help="with --video: write the video table as a results page (e.g. docs/results/real-video.md)",
    )
    args = p.parse_args(argv)
    estimator.configure()
    sensor = load_sensor(args.sensor) if args.sensor else None
    modes = args.modes.split(",")
    params = json.loads(args.params.read_text()) if args.params else {}
    rows = []
    keep = set(args.subjects.split(",")) if args.subjects else None
    trials = [t for t in mocap_trials(args.root) if not keep or t.subject in keep]
    todo = [(t.path, t.static, t.task, t.side) for t in trials]
    if not todo:
        raise SystemExit(f"{args.root}: no <SUBJECT>_static.csv with task trials found")
    for path, static, task, side in tqdm(todo, desc="trials", unit="trial"):
        folder = args.out / path.stem
        virtual = VirtualSensors(
            seed=args.seed,
            flexion_axis=args.flexion_axis,
            shoulder_target=args.shoulder_target,
            magnetometer=args.magnetometer,
            pixel_noise_px=args.pixel_noise,
            outlier_fraction=args.outliers,
        )
        _, report, _ = import_to_session(
            path, static, side, folder, virtual=virtual, overwrite=True, elbow_centre=args.elbow_centre
        )
        if sensor is not None:
            add_sensor_columns(folder, [sensor], args.seed)
        session = read_session(folder)
        row = {
            "trial": path.stem,
            "task": task,
            "side": side,
            "floors": report["floors"],
            "forearm_length_std_mm": report["forearm_length_std_mm"],
            "upper_arm_length_std_mm": report["upper_arm_length_std_mm"],
        }
        row["modes"] = _run_modes(session, modes, params, sensor)
        if args.video:
            row.update(_video(path, static, side, args, virtual, modes, params, sensor))
        rows.append(row)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    print_table(rows, modes, args.flexion_axis)
    if args.video:
        print()
        print_video_table(rows, modes)
        if args.page:
            command = "python examples/mocap_validation.py " + " ".join(
                argv if argv is not None else sys.argv[1:]
            )
            args.page.write_text(video_page(rows, modes, command))
            print(f"wrote {args.page}")
    return 0


def _video(path, static, side, args, virtual, modes, params, sensor) -> dict:
    """The trial rendered, tracked (with the arm's reach) and fused by each mode; the tracker's
    error against the band's true pixel (frames where at least half of the band shows)."""
    folder = args.out / f"{path.stem}-video"
    virtual = dataclasses.replace(virtual, video=True)
    start = time.perf_counter()
    import_to_session(
        path, static, side, folder, virtual=virtual, overwrite=True, elbow_centre=args.elbow_centre
    )
    rendered = time.perf_counter() - start
    session = read_session(folder)
    start = time.perf_counter()
    table = track_session(session, reach=ArmReach(session))
    tracked = time.perf_counter() - start
    write_table(folder / "camera.csv", table)
    if sensor is not None:
        add_sensor_columns(folder, [sensor], args.seed)
    truth = read_table(folder / "truth_camera.csv", CAMERA_SCHEMA)
    fraction = np.array([float(x) for x in truth.extra["band_fraction"]])
    err = np.linalg.norm(table.stack("u", "v") - truth.stack("u", "v"), axis=1)
    shown = fraction > 0.5
    tracking = {
        "frames": len(table),
        "shown": int(shown.sum()),
        "within_5px": float(np.mean(err[shown] < 5.0)) if shown.any() else None,
        "median_px": float(np.nanmedian(err[shown])) if shown.any() else None,
        "p95_px": float(np.nanpercentile(err[shown], 95)) if np.isfinite(err[shown]).any() else None,
        "lost": int(np.isnan(err).sum()),
        "render_fps": len(table) / rendered,
        "track_fps": len(table) / tracked,
    }
    return {"tracking": tracking, "video_modes": _run_modes(read_session(folder), modes, params, sensor)}


def _run_modes(session, modes, params, sensor) -> dict:
    """Each mode's errors and camera statistics on ``session``."""
    out = {}
    for name in modes:
        start = time.perf_counter()
        base, *variants = name.split("+")  # NAME+free, NAME+both, NAME+raw, NAME+free+both
        mode = estimator.get_mode(base)
        if params and mode.probabilistic:
            mode = mode.with_params(**params)
        if "free" in variants:
            mode = mode.with_params(shoulder="free")
        if "both" in variants:
            mode = mode.with_params(imu_model="both")
        if "raw" in variants:
            mode = mode.with_params(imu_model="raw")
        if "nomag" in variants:
            mode = mode.with_params(magnetometer=False)
        if "sensor" in variants:
            if sensor is None:
                raise SystemExit(f"mode {name}: give --sensor PATH.py:CLASS")
            mode = dataclasses.replace(mode, extra_sensors=(sensor,))
        rep = replay(session, mode)
        m = rep.metrics
        out[name] = {
            "elbow_mean_cm": m["elbow"]["mean_cm"],
            "elbow_p95_cm": m["elbow"]["p95_cm"],
            "wrist_mean_cm": m["wrist"]["mean_cm"],
            "wrist_p95_cm": m["wrist"]["p95_cm"],
            "wrist_frames": m["wrist"]["frames"],
            "camera_frames": m["frames"],
            "seconds": time.perf_counter() - start,
            # the camera measurement's degrees of freedom (2: pixel, 3: ray_sphere), for NIS per dof
            **({"camera_dim": mode.camera.dim} if mode.probabilistic else {}),
            **{
                k: m[k]
                for k in (
                    "camera_updates",
                    "camera_rejected",
                    "camera_mean_nis",
                    "camera_mean_nis_accepted",
                    "camera_noise_px",
                    "shoulder_frames",
                    "shoulder_determined_frames",
                    "shoulder_determination_median",
                )
                if k in m
            },
            **({"shoulder_mean_cm": m["shoulder"]["mean_cm"]} if "shoulder" in m else {}),
        }
    return out


def video_page(rows, modes, command: str) -> str:
    """The results page of ``--video --page``: per task and over all trials, the tracker on the
    rendered videos and each mode's wrist from tracked against virtual pixels, with which subjects
    the modes' defaults were chosen on."""
    from tune_real_arms import commit  # (this folder's script: the commit line of a results page)

    from sensors.datasets import DATASETS

    ue = DATASETS["ue-adl"]
    subjects = sorted({r["trial"][:6] for r in rows})
    role = lambda s: "validation" if s in ue.validation else "tuning" if s in ue.tuning else "other"  # noqa: E731
    lines = [
        "# Real arms on video: the tracker and the modes from rendered trials",
        "",
        f"Generated {datetime.date.today().isoformat()} at commit `{commit()}` by",
        "",
        f"    {command}",
        "",
        "Each trial of real arm motion (UE_ADL motion capture) is rendered through the virtual camera",
        "(`armtrack import-mocap --video`: the simulator's room, the torso and head from the acromion",
        "clusters, the arm, hand and band from the markers' joints), tracked by CAMSHIFT within the arm's",
        "reach (`armtrack track`), and fused by each mode with its defaults; beside it the same trial with",
        "the virtual camera's pixels (the true wrist projected, 1.5 px noise; the IMU is the same).",
        "Subjects: " + ", ".join(f"{s} ({role(s)})" for s in subjects) + ". The modes' defaults were",
        f"chosen on the tuning subjects ({', '.join(ue.tuning)}), and so was the hand's cover of the band",
        "that the camera model takes for a tracker's pixels (`examples/fit_hand_cover.py`, on those",
        "subjects' rendered trials; [The tracker](../concepts/tracker.md)): "
        + (
            "it was fitted on these videos."
            if any(role(s) == "tuning" for s in subjects)
            else "no setting was chosen on these videos."
        ),
        "",
        "*<5 px*: share of the frames showing at least half of the band whose tracked pixel is within",
        "5 px of its true centre; *median*, *p95*: that error (px); *lost*: frames without a position;",
        "per mode: the wrist's mean error (cm, per trial, averaged) from the tracked pixels / from the",
        "virtual ones, and their ratio trial by trial (mean, and the worst trial).",
        "",
    ]
    lines += video_table(rows, modes)
    lines += [
        "",
        "Trial by trial (wrist mean, cm, tracked / virtual):",
        "",
        "| trial | <5 px | lost |" + "".join(f" `{m}` |" for m in modes),
        "|" + "---|" * (3 + len(modes)),
    ]
    for r in rows:
        if "tracking" not in r:
            continue
        t = r["tracking"]
        cells = [r["trial"], f"{100 * t['within_5px']:.0f} %", f"{t['lost']} of {t['frames']}"]
        cells += [
            f"{r['video_modes'][m]['wrist_mean_cm']:.2f} / {r['modes'][m]['wrist_mean_cm']:.2f}"
            for m in modes
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", video_cost(rows), ""]
    return "\n".join(lines)


def video_table(rows, modes) -> list[str]:
    """The per-task table (Markdown) of the tracker on the rendered videos (share of the frames
    showing at least half of the band within 5 px of its true pixel, median and p95 error, lost
    frames) and each mode's wrist mean from the tracked pixels against the virtual ones (cm, the
    mean over trials of their ratio and the worst trial)."""
    head = "| task | trials | <5 px | median px | p95 px | lost |" + "".join(f" `{m}` |" for m in modes)
    lines = [head, "|" + "---|" * (6 + len(modes))]
    for task, label in [*TASKS.items(), ("*", "all")]:
        sel = [r for r in rows if "tracking" in r and task in ("*", r["task"])]
        if not sel:
            continue
        tr = [r["tracking"] for r in sel]
        cells = [
            label if task != "*" else "**all**",
            str(len(sel)),
            f"{100 * np.mean([x['within_5px'] for x in tr]):.1f} %",
            f"{np.mean([x['median_px'] for x in tr]):.2f}",
            f"{np.mean([x['p95_px'] for x in tr]):.1f}",
            f"{100 * np.sum([x['lost'] for x in tr]) / np.sum([x['frames'] for x in tr]):.1f} %",
        ]
        for m in modes:
            v = np.array([r["video_modes"][m]["wrist_mean_cm"] for r in sel])
            p = np.array([r["modes"][m]["wrist_mean_cm"] for r in sel])
            cells.append(f"{v.mean():.2f} / {p.mean():.2f}; {(v / p).mean():.2f}x (max {(v / p).max():.2f})")
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def video_cost(rows) -> str:
    fps = [(r["tracking"]["render_fps"], r["tracking"]["track_fps"]) for r in rows if "tracking" in r]
    return (
        "Cost on the machine that made this page (medians over the trials): rendering "
        f"{np.median([f[0] for f in fps]):.0f} frames/s (the import included), tracking "
        f"{np.median([f[1] for f in fps]):.0f} frames/s."
    )


def print_video_table(rows, modes) -> None:
    """:func:`video_table` and :func:`video_cost` on the terminal."""
    print("\n".join(video_table(rows, modes)))
    print("wrist mean (cm) per trial from the tracked pixels / from the virtual ones (1.5 px), averaged")
    print(video_cost(rows))


def print_table(rows, modes, axis: str = "epicondyles") -> None:
    head = f"{'task':<14}{'n':>3}{'shoulder':>9}{'arc':>6}  " + "".join(f"{m:>22}" for m in modes)
    print(head)
    sub = "".join(f"{'elbow':>11}{'wrist':>11}" for _ in modes)
    print(f"{'':<14}{'':>3}{'moves':>9}{'floor':>6}  " + sub)
    for task, label in TASKS.items():
        sel = [r for r in rows if r["task"] == task]
        if not sel:
            continue
        shoulder = np.mean([r["floors"]["shoulder_displacement_mean_cm"] for r in sel])
        arc = np.mean([r["floors"][f"arc_distance_{axis}_mean_cm"] for r in sel])
        line = f"{label:<14}{len(sel):>3}{shoulder:>9.1f}{arc:>6.1f}  "
        for m in modes:
            e = np.mean([r["modes"][m]["elbow_mean_cm"] for r in sel])
            ep = np.mean([r["modes"][m]["elbow_p95_cm"] for r in sel])
            w = np.mean([r["modes"][m]["wrist_mean_cm"] for r in sel])
            wp = np.mean([r["modes"][m]["wrist_p95_cm"] for r in sel])
            line += f"{e:>5.1f}/{ep:<5.1f}{w:>5.1f}/{wp:<5.1f}"
            sh = [r["modes"][m]["shoulder_mean_cm"] for r in sel if "shoulder_mean_cm" in r["modes"][m]]
            line += f" (shoulder {np.mean(sh):.1f})" if sh else ""
        print(line)
    print("cm; mean/p95 per trial, averaged over the task's trials; floors: mean shoulder displacement,")
    print(f"mean distance of the true wrist from the model's flexion arc ({axis} axis)")
    print_consistency(rows, modes)


def print_consistency(rows, modes) -> None:
    """Per filter mode over all trials: the wrist mean and p95 averaged, their ratios to
    ``geometric``'s trial by trial (mean of the ratios), trials better / more than 10 % worse, the
    camera NIS per degree of freedom (median over the trials, of all usable frames and of the
    accepted ones), the gated share of frames and the learnt pixel noise."""
    geo = [r["modes"].get("geometric") for r in rows]
    for m in modes:
        ms = [r["modes"][m] for r in rows]
        line = f"{m:<16} wrist {np.mean([x['wrist_mean_cm'] for x in ms]):.2f}"
        line += f" / {np.mean([x['wrist_p95_cm'] for x in ms]):.2f} cm"
        if m != "geometric" and all(geo):
            w = np.array([x["wrist_mean_cm"] / g["wrist_mean_cm"] for x, g in zip(ms, geo, strict=True)])
            p = np.array([x["wrist_p95_cm"] / g["wrist_p95_cm"] for x, g in zip(ms, geo, strict=True)])
            line += f"; x geometric {w.mean():.3f} / {p.mean():.3f}, better on {(w < 1).sum()}"
            line += f", >10 % worse on {(w > 1.1).sum()}"
        if all("camera_mean_nis" in x for x in ms):
            nis = [x["camera_mean_nis"] / x.get("camera_dim", 2) for x in ms]
            acc = [(x.get("camera_mean_nis_accepted") or np.nan) / x.get("camera_dim", 2) for x in ms]
            gated = [x["camera_rejected"] / max(1, x["camera_rejected"] + x["camera_updates"]) for x in ms]
            line += f"; NIS/dof {np.median(nis):.2f} ({min(nis):.2f}-{max(nis):.2f})"
            line += f", accepted {np.nanmedian(acc):.2f}; gated {100 * np.mean(gated):.1f} %"
            line += f" (max {100 * max(gated):.1f})"
            px = [x["camera_noise_px"]["median"] for x in ms if "camera_noise_px" in x]
            line += f"; learnt {np.median(px):.2f} px" if px else ""
        print(line)


if __name__ == "__main__":
    raise SystemExit(main())
