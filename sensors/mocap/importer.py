"""``armtrack import-mocap``: a marker trial into a session folder (truth, report, virtual sensors).

Writes ``truth.csv`` and ``mocap.json`` (the import report); with virtual sensors also ``imu.csv``,
``camera.csv`` and ``session.json``; with a virtual video (``VirtualSensors(video=True)``)
``video.avi`` and ``truth_camera.csv`` instead of ``camera.csv`` (``armtrack track`` makes it).
Into a folder that already holds a recorded session (a lab's own IMU and camera), only the truth
and the report are added and the report is merged into its ``session.json`` as ``mocap``.
Existing files are not replaced without ``overwrite``; each file is written atomically, so an
error leaves what was there intact.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

from ..session import atomic_write_text, read_json, validate_meta, write_session, write_table
from ..simulate import truth_camera_table
from ..video import write_video
from .convert import UE_ADL_MAP, MarkerMap, MocapTrial, import_trial
from .readers import MocapError
from .virtual import VirtualSensors, virtual_session, virtual_video

__all__ = ["import_to_session"]


def import_to_session(
    trial: str | os.PathLike,
    static: str | os.PathLike,
    side: str,
    out: str | os.PathLike,
    marker_map: MarkerMap = UE_ADL_MAP,
    virtual: VirtualSensors | None = None,
    overwrite: bool = False,
    up: str = "z",
    elbow_centre: str = "epicondyles",
    functional: Sequence[str | os.PathLike] = (),
) -> tuple[MocapTrial, dict, list[Path]]:
    """Import and write; returns the trial, the report (with the model's floors when virtual
    sensors were made) and the files written. ``functional``: the subject's other trials of the
    same arm, pooled with this one for the joint centres (:func:`~sensors.mocap.convert.import_trial`)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise MocapError(f"{out}: exists and is not a folder")
    imported = import_trial(
        trial, static, side, marker_map, up, elbow_centre=elbow_centre, functional=functional
    )
    report = dict(imported.report)
    recorded = (out / "session.json").exists() and virtual is None
    video = virtual is not None and virtual.video
    targets = ["truth.csv", "mocap.json"] + (["imu.csv", "camera.csv", "session.json"] if virtual else [])
    targets += ["video.avi", "truth_camera.csv"] if video else []
    if not overwrite:
        existing = [name for name in targets if (out / name).exists()]
        if existing:
            raise MocapError(f"{out / existing[0]}: exists; pass --overwrite to replace it")
    session = view = None
    if video:
        view = virtual_video(imported, virtual)
    if virtual is not None:
        session, floors = virtual_session(imported, virtual, view)
        report["floors"] = floors
    meta = None
    if recorded:  # a lab's recorded session: say in its session.json what the truth is
        meta = read_json(out / "session.json")
        validate_meta(meta, str(out / "session.json"))
        meta["mocap"] = report
    out.mkdir(parents=True, exist_ok=True)
    written = []
    if view is not None:
        written.append(write_video(out / "video.avi", view.frames, virtual.camera_rate_hz))
        write_table(
            out / "truth_camera.csv",
            truth_camera_table(view.t, view.band_px, view.visible, view.band_fraction),
        )
        written.append(out / "truth_camera.csv")
        (out / "camera.csv").unlink(missing_ok=True)  # an earlier import's: not of this video
    if session is not None:
        write_session(session, out)
        written += [out / "imu.csv"] + ([] if video else [out / "camera.csv"])
        written += [out / "truth.csv", out / "session.json"]
    else:
        table = imported.truth_table()
        write_table(out / "truth.csv", table)
        written.append(out / "truth.csv")
        if meta is not None:
            atomic_write_text(out / "session.json", json.dumps(meta, indent=2) + "\n")
            written.append(out / "session.json")
    atomic_write_text(out / "mocap.json", json.dumps(report, indent=2) + "\n")
    written.append(out / "mocap.json")
    return imported, report, written
