"""Marker trajectories from a lab's motion capture: Vicon Nexus CSV, TRC and C3D.

Every reader returns :class:`MarkerData`: marker positions in **metres**, in the lab's frame as
recorded, ``NaN`` where a marker was not seen. Gaps are read as gaps whatever the exporter wrote: an
empty cell, a marker at exactly (0, 0, 0), or (C3D) a negative residual. Subject prefixes
(``ADL001:RSHO1``) are stripped from the names and kept in :attr:`MarkerData.subject`. A malformed
file raises :class:`MocapError` (a :class:`~sensors.session.SessionError`: the CLI exits 2) with one
line naming the file and the line or field.

C3D goes through the maintained pure-Python ``c3d`` package, an optional extra
(``pip install 'armtrack[mocap]'``).
"""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..session import SessionError
from ..session.tables import _parse_float

__all__ = [
    "MocapError",
    "MarkerData",
    "read_markers",
    "read_vicon_csv",
    "read_trc",
    "read_c3d",
    "write_trc",
    "write_c3d",
]

_UNITS = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


class MocapError(SessionError):
    """A malformed motion-capture file; the message is one line naming the file, line or field."""


@dataclass
class MarkerData:
    """Marker trajectories. ``xyz``: ``(frames, markers, 3)`` in m, NaN where a marker is missing;
    ``t``: s from the first frame; ``frame``: the file's frame numbers."""

    names: list[str]
    xyz: np.ndarray
    rate_hz: float
    frame: np.ndarray
    source: str = ""
    subject: str | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.xyz = np.asarray(self.xyz, float)
        if self.xyz.ndim != 3 or self.xyz.shape[1:] != (len(self.names), 3):
            raise ValueError(f"xyz: expected (frames, {len(self.names)}, 3), got {self.xyz.shape}")
        if len(set(self.names)) != len(self.names):
            dup = sorted({n for n in self.names if self.names.count(n) > 1})
            raise MocapError(f"{self.source}: marker names repeated: {', '.join(dup)}")

    @property
    def t(self) -> np.ndarray:
        return (np.asarray(self.frame, float) - float(self.frame[0])) / self.rate_hz

    def __len__(self) -> int:
        return self.xyz.shape[0]

    def __contains__(self, name: str) -> bool:
        return name in self.names

    def __getitem__(self, name: str) -> np.ndarray:
        """One marker's trajectory ``(frames, 3)``."""
        try:
            return self.xyz[:, self.names.index(name)]
        except ValueError:
            raise MocapError(f"{self.source}: no marker named {name!r}") from None

    def take(self, names) -> np.ndarray:
        """Several markers ``(frames, len(names), 3)``; a missing one names the file and the marker."""
        return np.stack([self[n] for n in names], axis=1)

    def transformed(self, A: np.ndarray, b=0.0) -> MarkerData:
        """The same markers in another frame: ``x' = A x + b`` (A may be a reflection)."""
        xyz = self.xyz @ np.asarray(A, float).T + np.asarray(b, float)
        return MarkerData(
            list(self.names), xyz, self.rate_hz, self.frame, self.source, self.subject, dict(self.meta)
        )

    def visible_fraction(self, name: str) -> float:
        return float(np.mean(~np.isnan(self[name]).any(axis=1)))


def _split_name(raw: str) -> tuple[str | None, str]:
    raw = raw.strip()
    if ":" in raw:
        subject, name = raw.rsplit(":", 1)
        return subject, name
    return None, raw


def _gaps_to_nan(xyz: np.ndarray) -> np.ndarray:
    zero = np.all(xyz == 0.0, axis=-1)
    xyz[zero] = np.nan
    xyz[np.isnan(xyz).any(axis=-1)] = np.nan  # a half-present marker is a missing marker
    return xyz


def _read_lines(path: Path) -> list[str]:
    try:
        return Path(path).read_text(encoding="utf-8-sig").splitlines()
    except FileNotFoundError:
        raise MocapError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MocapError(f"{path}: cannot be read ({exc})") from None


def _cell(text: str, where: str, column: str) -> float:
    """A number or NaN for an empty cell (the session files' parser), as a MocapError."""
    try:
        return _parse_float(text, where, column, nullable=True)
    except SessionError as exc:
        raise MocapError(str(exc)) from None


def _units(text: str, where: str) -> float:
    key = text.strip().lower()
    if key not in _UNITS:
        raise MocapError(f"{where}: unknown length unit {text.strip()!r}; expected mm, cm or m")
    return _UNITS[key]


def _marker_rows(path, lines, start, sep, names, frame_column, blank_ends):
    """Frame numbers ``(T,)`` and positions ``(T, markers, 3)`` (file units, NaN for empty cells)
    from the data lines of a Vicon CSV or TRC file: frame, time or sub-frame, then X, Y, Z per
    marker; short rows (trailing empty cells trimmed by the exporter) are padded."""
    columns = [f"{n} {a}" for n in names for a in "XYZ"]
    width = 2 + len(columns)
    frames, rows, line_of = [], [], []
    for k in range(start, len(lines)):
        line = lines[k]
        if not line.strip().strip(sep):
            if rows and blank_ends:
                break  # a blank line ends the section
            continue
        cells = line.split(sep)
        where = f"{path}:{k + 1}"
        if len(cells) > width and any(c.strip() for c in cells[width:]):
            raise MocapError(f"{where}: {len(cells)} cells, expected at most {width}")
        frame = _cell(cells[0], where, frame_column)
        if math.isnan(frame):
            raise MocapError(f"{where}: column '{frame_column}' is empty; expected the frame number")
        cells = (cells + [""] * width)[2:width]  # short rows padded (a frame number alone included)
        rows.append([_cell(c, where, columns[j]) for j, c in enumerate(cells)])
        frames.append(frame)
        line_of.append(k + 1)
    if not rows:
        raise MocapError(f"{path}:{start + 1}: no frames after the header")
    frame = np.asarray(frames)
    bad = np.flatnonzero(np.diff(frame) <= 0)
    if bad.size:
        raise MocapError(f"{path}:{line_of[bad[0] + 1]}: frame numbers must increase")
    return frame, np.asarray(rows, float).reshape(len(rows), len(names), 3)


def read_vicon_csv(path: str | os.PathLike) -> MarkerData:
    """A Vicon Nexus trajectory export (``Trajectories`` section: rate, names, components, units,
    then ``Frame, Sub Frame, X, Y, Z, ...`` rows). A ``Devices`` section before or after is skipped."""
    path = Path(path)
    lines = _read_lines(path)
    starts = [i for i, line in enumerate(lines) if line.split(",")[0].strip() == "Trajectories"]
    if not starts:
        raise MocapError(f"{path}:1: expected a 'Trajectories' section (a Vicon Nexus CSV export)")
    i0 = starts[0]
    if len(lines) < i0 + 5:
        raise MocapError(
            f"{path}:{len(lines)}: the Trajectories header ends early (rate, names, X/Y/Z, units)"
        )
    rate_cell = lines[i0 + 1].split(",")[0]
    rate = _cell(rate_cell, f"{path}:{i0 + 2}", "rate")
    if not rate > 0:
        raise MocapError(f"{path}:{i0 + 2}: expected the sample rate (Hz), got {rate_cell!r}")
    name_cells = lines[i0 + 2].split(",")
    comp_cells = [c.strip() for c in lines[i0 + 3].split(",")]
    unit_cells = lines[i0 + 4].split(",")
    if comp_cells[:2] != ["Frame", "Sub Frame"]:
        raise MocapError(f"{path}:{i0 + 4}: expected 'Frame,Sub Frame,X,Y,Z,...', got {lines[i0 + 3][:40]!r}")
    names, subjects, scale = [], set(), None
    for col in range(2, len(comp_cells), 3):
        where = f"{path}:{i0 + 3}"
        raw = name_cells[col] if col < len(name_cells) else ""
        if not raw.strip():
            raise MocapError(f"{where}: column {col + 1}: expected a marker name above X,Y,Z")
        if comp_cells[col : col + 3] != ["X", "Y", "Z"]:
            raise MocapError(f"{path}:{i0 + 4}: column {col + 1}: expected X,Y,Z for marker {raw.strip()!r}")
        subject, name = _split_name(raw)
        subjects.add(subject)
        names.append(name)
        unit = unit_cells[col] if col < len(unit_cells) else "mm"
        s = _units(unit or "mm", f"{path}:{i0 + 5}: column {col + 1}")
        if scale is not None and s != scale:
            raise MocapError(f"{path}:{i0 + 5}: column {col + 1}: mixed length units in one file")
        scale = s
    if not names:
        raise MocapError(f"{path}:{i0 + 3}: no markers in the Trajectories section")
    frame, raw = _marker_rows(path, lines, i0 + 5, ",", names, "Frame", blank_ends=True)
    xyz = _gaps_to_nan(raw * scale)
    subject = next(iter(subjects)) if len(subjects) == 1 else None
    return MarkerData(names, xyz, rate, frame, str(path), subject, {"format": "vicon-csv"})


def read_trc(path: str | os.PathLike) -> MarkerData:
    """An OpenSim / biomechanics TRC file (tab-separated; ``DataRate ... Units`` header, then
    ``Frame#  Time  M1 . . M2 ...`` and the ``X1 Y1 Z1 ...`` line)."""
    path = Path(path)
    lines = _read_lines(path)
    if not lines or not lines[0].startswith("PathFileType"):
        raise MocapError(f"{path}:1: expected 'PathFileType' (a TRC file)")
    if len(lines) < 5:
        raise MocapError(f"{path}:{len(lines)}: the TRC header ends early (5 header lines expected)")
    keys = [c.strip() for c in lines[1].split("\t")]
    values = [c.strip() for c in lines[2].split("\t")]
    header = dict(zip(keys, values, strict=False))
    for key in ("DataRate", "NumMarkers", "Units"):
        if key not in header:
            raise MocapError(f"{path}:2: header field '{key}' missing")
    rate = _cell(header["DataRate"], f"{path}:3", "DataRate")
    if not rate > 0:
        raise MocapError(
            f"{path}:3: field 'DataRate': expected a positive rate (Hz), got {header['DataRate']!r}"
        )
    scale = _units(header["Units"], f"{path}:3: field 'Units'")
    name_cells = lines[3].split("\t")
    if len(name_cells) < 2 or name_cells[0].strip() != "Frame#":
        raise MocapError(f"{path}:4: expected 'Frame#<TAB>Time<TAB>marker names'")
    raw_names = [c for c in name_cells[2:] if c.strip()]
    try:
        n_markers = int(float(header["NumMarkers"]))
    except ValueError:
        raise MocapError(
            f"{path}:3: field 'NumMarkers': expected an integer, got {header['NumMarkers']!r}"
        ) from None
    if len(raw_names) != n_markers:
        raise MocapError(f"{path}:4: {len(raw_names)} marker names, but NumMarkers says {n_markers}")
    parsed = [_split_name(n) for n in raw_names]
    names = [n for _, n in parsed]
    frame, raw = _marker_rows(path, lines, 5, "\t", names, "Frame#", blank_ends=False)
    xyz = _gaps_to_nan(raw * scale)
    subjects = {s for s, _ in parsed}
    subject = next(iter(subjects)) if len(subjects) == 1 else None
    return MarkerData(names, xyz, rate, frame, str(path), subject, {"format": "trc"})


def write_trc(markers: MarkerData, path: str | os.PathLike, units: str = "mm") -> Path:
    """Write markers as a TRC file (gaps as empty cells), atomically."""
    from ..session import atomic_write_text

    path = Path(path)
    scale = 1.0 / _units(units, "units")
    n, m = len(markers), len(markers.names)
    lines = [
        f"PathFileType\t4\t(X/Y/Z)\t{path.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{markers.rate_hz:g}\t{markers.rate_hz:g}\t{n}\t{m}\t{units}\t{markers.rate_hz:g}\t{int(markers.frame[0])}\t{n}",
        "Frame#\tTime\t" + "\t\t\t".join(markers.names) + "\t\t",
        "\t\t" + "\t".join(f"{a}{j + 1}" for j in range(m) for a in "XYZ"),
        "",
    ]
    t = markers.t
    for k in range(n):
        cells = ["" if np.isnan(v) else f"{v * scale:.5f}" for v in markers.xyz[k].ravel()]
        lines.append(f"{int(markers.frame[k])}\t{t[k]:.5f}\t" + "\t".join(cells))
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path


def write_c3d(markers: MarkerData, path: str | os.PathLike) -> Path:
    """Write markers as a C3D file (mm, gaps as points with a negative residual, the C3D way of
    saying "not seen") through the optional ``c3d`` package, atomically. The frames must be regular
    at ``markers.rate_hz`` (C3D has no time column)."""
    path = Path(path)
    try:
        import c3d
    except ImportError:
        raise MocapError(
            f"{path}: writing C3D needs the optional package 'c3d' (pip install 'armtrack[mocap]')"
        ) from None
    writer = c3d.Writer(point_rate=float(markers.rate_hz), point_units="mm  ")
    frames = []
    for xyz in markers.xyz:
        pts = np.zeros((len(markers.names), 5), np.float32)
        seen = ~np.isnan(xyz).any(axis=1)
        pts[:, :3] = np.where(seen[:, None], xyz * 1000.0, 0.0)
        pts[:, 3] = np.where(seen, 0.0, -1.0)
        frames.append((pts, np.zeros((0, 0), np.float32)))
    writer.add_frames(frames)
    writer.set_point_labels(list(markers.names))
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as handle, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the package warns that there is no analog data
        writer.write(handle)
    os.replace(tmp, path)
    return path


def read_c3d(path: str | os.PathLike) -> MarkerData:
    """A C3D file's 3D points (through the optional ``c3d`` package). Points with a negative
    residual (the C3D way of saying "not seen") are gaps."""
    path = Path(path)
    try:
        import c3d
    except ImportError:
        raise MocapError(
            f"{path}: reading C3D needs the optional package 'c3d' (pip install 'armtrack[mocap]')"
        ) from None
    if not path.exists():
        raise MocapError(f"{path}: file not found")
    try:
        with open(path, "rb") as handle, warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")  # the package warns of absent analog data etc.: kept in meta
            reader = c3d.Reader(handle)
            labels = [str(x).strip() for x in reader.point_labels]
            rate = float(reader.point_rate)
            first = int(reader.first_frame)
            units_param = reader.get("POINT:UNITS")
            units = units_param.string_value.strip() if units_param is not None else "mm"
            frames, points = [], []
            for number, pts, _analog in reader.read_frames(copy=True):
                frames.append(number)
                points.append(np.asarray(pts, float))
    except MocapError:
        raise
    except Exception as exc:  # the package raises plain exceptions on corrupt files
        raise MocapError(f"{path}: not a readable C3D file ({type(exc).__name__}: {exc})") from None
    if not points:
        raise MocapError(f"{path}: no frames")
    pts = np.stack(points)  # (frames, markers, 5): x, y, z, residual, cameras
    xyz = pts[..., :3] * _units(units or "mm", f"{path}: field 'POINT:UNITS'")
    xyz[pts[..., 3] < 0] = np.nan
    labels = labels[: xyz.shape[1]]
    unnamed = [k for k in range(xyz.shape[1]) if k >= len(labels) or not labels[k]]
    if unnamed:  # POINT:LABELS shorter than the points, or blank: name them by their index
        labels = [
            labels[k] if k < len(labels) and labels[k] else f"point{k + 1}" for k in range(xyz.shape[1])
        ]
        notes = [f"{len(unnamed)} point(s) without a label, named point<k>"]
    else:
        notes = []
    parsed = [_split_name(n) for n in labels]
    subjects = {s for s, _ in parsed}
    data = MarkerData(
        [n for _, n in parsed],
        _gaps_to_nan(xyz),
        rate,
        np.asarray(frames, float) if frames else np.arange(first, first + len(points), dtype=float),
        str(path),
        next(iter(subjects)) if len(subjects) == 1 else None,
        {"format": "c3d", "warnings": sorted({str(w.message) for w in caught} | set(notes))},
    )
    return data


def read_markers(path: str | os.PathLike) -> MarkerData:
    """Any supported file, by its suffix: ``.csv`` (Vicon Nexus), ``.trc``, ``.c3d``."""
    path = Path(path)
    suffix = path.suffix.lower()
    readers = {".csv": read_vicon_csv, ".trc": read_trc, ".c3d": read_c3d}
    if suffix not in readers:
        raise MocapError(
            f"{path}: unknown motion-capture format {suffix!r}; expected .csv (Vicon), .trc or .c3d"
        )
    return readers[suffix](path)
