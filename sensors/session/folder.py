"""A session folder as a whole: reading, writing, updating session.json; the session clock."""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the models (JAX) load when a session's geometry or camera model is asked for
    from models.arm import ArmGeometry
    from models.camera import PinholeCamera
from sensors.session.errors import SessionError
from sensors.session.meta import SETUP_FIELDS, read_json, validate_meta
from sensors.session.tables import (
    CAMERA_SCHEMA,
    IMU_SCHEMA,
    TRUTH_SCHEMA,
    Table,
    atomic_write_text,
    read_table,
    write_table,
)


class SessionClock:
    """The session clock: seconds since it was started, on ``time.monotonic()`` (which a change of
    the wall clock does not move). One clock serves every stream of a recording; ``restart()`` sets
    its zero again, as ``armtrack live`` does once its filter is compiled, so that live output counts
    from the moment the sensors start, as ``armtrack record``'s files do."""

    def __init__(self) -> None:
        self.restart()

    def restart(self) -> None:
        self._start = time.monotonic()

    def __call__(self) -> float:
        return time.monotonic() - self._start


@dataclass
class Session:
    """A session in memory. ``meta`` is ``session.json``; tables follow the contract's columns."""

    meta: dict
    imu: Table
    camera: Table | None = None
    truth: Table | None = None
    path: Path | None = None

    @property
    def geometry(self) -> ArmGeometry:
        s = self.meta["subject"]
        from models.arm import DEFAULT_FLEXION_LIMITS_DEG, ArmGeometry

        limits = s.get("elbow_flexion_limits_deg", DEFAULT_FLEXION_LIMITS_DEG)
        return ArmGeometry.from_degrees(s["upper_arm_length"], s["forearm_length"], tuple(limits))

    @property
    def setup(self) -> dict:
        """The calibrated set-up (``SETUP_FIELDS``; defaults where the block or a field is absent)."""
        block = self.meta.get("setup") or {}
        return {name: block.get(name, default) for name, (_, _, default) in SETUP_FIELDS.items()}

    @property
    def camera_model(self) -> PinholeCamera:
        from models.camera import PinholeCamera

        c = self.meta["camera"]
        return PinholeCamera(
            np.asarray(c["K"], float),
            np.asarray(c.get("dist", [0.0] * 5), float),
            np.asarray(c["R"], float),
            np.asarray(c["t"], float),
            c["width"],
            c["height"],
        )

    @property
    def reference_to_shoulder(self) -> np.ndarray:
        return np.asarray(self.meta["imu"].get("reference_to_shoulder", np.eye(3)), float)

    @property
    def video_path(self) -> Path | None:
        name = self.meta.get("video")
        if name is None or self.path is None:
            return None
        return self.path / name

    def dropped_rows(self) -> dict[str, dict]:
        """Per file (``imu.csv``, ``camera.csv``, ``truth.csv``), what reading with
        ``on_bad_rows="drop"`` skipped (:meth:`Table.dropped_summary`); empty when nothing was."""
        tables = (("imu.csv", self.imu), ("camera.csv", self.camera), ("truth.csv", self.truth))
        return {name: t.dropped_summary() for name, t in tables if t is not None and t.dropped}

    def require_camera(self) -> Table:
        """The camera track, or a SessionError that says how to make one."""
        if self.camera is not None:
            return self.camera
        where = self.path / "camera.csv" if self.path else "camera.csv"
        hint = (
            f"; run `armtrack track {self.path}` to make it from {self.meta['video']}"
            if self.meta.get("video")
            else ""
        )
        raise SessionError(f"{where}: file not found{hint}")


def read_session(folder: str | os.PathLike, on_bad_rows: str = "error") -> Session:
    """Read and validate a session folder. ``on_bad_rows`` applies to each CSV (see
    :func:`read_table`); :meth:`Session.dropped_rows` says what was skipped."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SessionError(f"{folder}: not a session folder (no such directory)")
    meta_path = folder / "session.json"
    meta = read_json(meta_path)
    validate_meta(meta, str(meta_path))
    imu = read_table(folder / "imu.csv", IMU_SCHEMA, on_bad_rows=on_bad_rows)
    camera = (
        read_table(folder / "camera.csv", CAMERA_SCHEMA, on_bad_rows=on_bad_rows)
        if (folder / "camera.csv").exists()
        else None
    )
    if camera is None:
        video = meta.get("video")
        if not video:
            raise SessionError(f"{folder / 'camera.csv'}: file not found, and session.json names no 'video'")
        if not (folder / video).exists():
            raise SessionError(f"{folder / video}: video named in session.json not found, and no camera.csv")
    truth = (
        read_table(folder / "truth.csv", TRUTH_SCHEMA, on_bad_rows=on_bad_rows)
        if (folder / "truth.csv").exists()
        else None
    )
    return Session(meta, imu, camera, truth, folder)


def write_session(session: Session, folder: str | os.PathLike) -> Path:
    """Write a session folder (creating it); each file is replaced atomically after validation."""
    folder = Path(folder)
    validate_meta(session.meta, str(folder / "session.json"))
    folder.mkdir(parents=True, exist_ok=True)
    for name, table in (
        ("imu.csv", session.imu),
        ("camera.csv", session.camera),
        ("truth.csv", session.truth),
    ):
        if table is not None:
            write_table(folder / name, table)
    atomic_write_text(folder / "session.json", json.dumps(session.meta, indent=2) + "\n")
    session.path = folder
    return folder


def update_session_json(folder: str | Path, change) -> Path:
    """Rewrite a session's ``session.json`` as ``change(meta)`` (a new dict), keeping the previous
    file as ``session.json.bak`` (or ``.bak.1``, ``.bak.2`` ... if backups exist). The new content is
    validated before it replaces the old one, and written atomically, once. Returns the backup."""
    import shutil

    path = Path(folder) / "session.json"
    meta = read_json(path)
    if not isinstance(meta, dict):
        raise SessionError(f"{path}: expected a JSON object at the top level")
    new = change(meta)
    validate_meta(new, str(path))
    backup = path.with_name("session.json.bak")
    n = 0
    while backup.exists():
        n += 1
        backup = path.with_name(f"session.json.bak.{n}")
    shutil.copy2(path, backup)
    atomic_write_text(path, json.dumps(new, indent=2) + "\n")
    return backup
