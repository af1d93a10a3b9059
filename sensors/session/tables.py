"""The session CSV files: schemas, tables, reading with file-and-line errors, atomic writing."""

from __future__ import annotations

import csv
import io
import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the models (JAX) load when a session's geometry or camera model is asked for
    pass
from sensors.session.errors import BAD_ROW_POLICIES, BadRowError, SessionError


@dataclass(frozen=True)
class Schema:
    """Columns of one CSV file of the session folder."""

    name: str
    required: tuple[str, ...]
    optional_groups: tuple[tuple[str, ...], ...] = ()
    nullable: tuple[str, ...] = ()  # columns that may be empty
    empty_together: bool = True  # the nullable columns are empty all together or not at all
    # with empty_together: the groups of nullable columns that are empty together (default: all)
    together: tuple[tuple[str, ...], ...] = ()

    @property
    def known(self) -> tuple[str, ...]:
        return self.required + tuple(c for g in self.optional_groups for c in g)


IMU_SCHEMA = Schema(
    "imu.csv",
    ("t", "roll", "pitch", "yaw"),
    (("gyr_x", "gyr_y", "gyr_z"), ("acc_x", "acc_y", "acc_z"), ("mag_x", "mag_y", "mag_z")),
)


RAW_IMU_SCHEMA = Schema(  # `armtrack orient`: raw inertial samples (a session's imu.csv qualifies too)
    "IMU.csv",
    ("t", "gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z"),
    (("mag_x", "mag_y", "mag_z"),),
)


CAMERA_SCHEMA = Schema(  # optional: a second target, on the shoulder (px; free-shoulder modes)
    "camera.csv",
    ("t", "u", "v"),
    (("shoulder_u", "shoulder_v"),),
    nullable=("u", "v", "shoulder_u", "shoulder_v"),
    together=(("u", "v"), ("shoulder_u", "shoulder_v")),
)


TRUTH_SCHEMA = Schema(
    "truth.csv",
    ("t", "elbow_x", "elbow_y", "elbow_z", "wrist_x", "wrist_y", "wrist_z"),
    (("shoulder_x", "shoulder_y", "shoulder_z"),),  # the moving shoulder joint (m, S), optional
)


@dataclass
class Table:
    """One CSV file: known columns parsed to float arrays (NaN where a nullable cell is empty), and
    unknown columns kept as their raw strings, in the file's column order."""

    data: dict[str, np.ndarray]
    extra: dict[str, list[str]] = field(default_factory=dict)
    columns: list[str] = field(default_factory=list)
    lines: list[int] | None = None  # the file line of each row, when read from a file
    dropped: list[tuple[int, str]] = field(default_factory=list)  # (line, reason) of skipped rows

    def __post_init__(self):
        if not self.columns:
            self.columns = list(self.data) + [c for c in self.extra if c not in self.data]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def __contains__(self, name: str) -> bool:
        return name in self.data

    def __len__(self) -> int:
        cols = self.data or self.extra
        return len(cols["t"]) if "t" in cols else len(next(iter(cols.values()), []))

    def stack(self, *names: str) -> np.ndarray:
        """Columns side by side, shape ``(rows, len(names))``."""
        return np.stack([self.data[n] for n in names], axis=-1)

    def has(self, *names: str) -> bool:
        """Whether the table has all these columns (known or extra)."""
        return all(n in self.data or n in self.extra for n in names)

    def numbers(self, *names: str, display: str = "table") -> np.ndarray:
        """Columns as floats side by side, shape ``(rows, len(names))``: a known column as parsed,
        an extra one (a user's sensor's) parsed here, NaN where a cell is empty. A cell that is not
        a finite number raises a :class:`BadRowError` naming ``display``, its line and column."""
        out = []
        for n in names:
            if n in self.data:
                out.append(np.asarray(self.data[n], float))
                continue
            if n not in self.extra:
                raise SessionError(f"{display}: no column '{n}'")
            lines = self.lines or list(range(2, len(self) + 2))
            values, _ = _column(self.extra[n], lines, display, n, nullable=True, drop=False)
            out.append(values)
        return np.stack(out, axis=-1)

    def dropped_summary(self) -> dict | None:
        """What ``on_bad_rows="drop"`` skipped: ``{"dropped": n, "rows": rows read, "reasons":
        {reason: count}, "lines": [first 20 file lines]}``; None when nothing was."""
        if not self.dropped:
            return None
        reasons: dict[str, int] = {}
        for _, why in self.dropped:
            reasons[why] = reasons.get(why, 0) + 1
        return {
            "dropped": len(self.dropped),
            "rows": len(self) + len(self.dropped),
            "reasons": reasons,
            "lines": [line for line, _ in self.dropped[:20]],
        }


def describe_dropped(display: str, summary: dict | None) -> str | None:
    """One line for stderr from a :meth:`Table.dropped_summary`: ``imu.csv: dropped 3 of 1203 rows
    (2 non-finite number, 1 repeated time; line(s) 17, 230, 231)``; None when nothing was dropped."""
    if summary is None:
        return None
    why = ", ".join(f"{n} {reason}" for reason, n in summary["reasons"].items())
    lines = ", ".join(map(str, summary["lines"][:8])) + (", ..." if summary["dropped"] > 8 else "")
    return f"{display}: dropped {summary['dropped']} of {summary['rows']} rows ({why}; line(s) {lines})"


_EMPTY, _NOT_A_NUMBER, _NOT_FINITE = "empty cell", "not a number", "non-finite number"


def _cell(cell: str, nullable: bool) -> tuple[float, str | None]:
    """A cell's value, and what is wrong with it (one of the reasons above) or None."""
    text = cell.strip()
    if text == "":
        return math.nan, (None if nullable else _EMPTY)
    try:
        value = float(text)
    except ValueError:
        return math.nan, _NOT_A_NUMBER
    return (value, None) if math.isfinite(value) else (math.nan, _NOT_FINITE)


def _cell_message(where: str, column: str, text: str, reason: str, nullable: bool) -> str:
    text = text.strip()
    if reason == _EMPTY:
        return f"{where}: column '{column}' is empty; expected a number"
    if reason == _NOT_A_NUMBER:
        return f"{where}: column '{column}': expected a number, got {text!r}"
    return f"{where}: column '{column}': expected a finite number, got {text!r}" + (
        " (leave the cell empty where there is no value)" if nullable else ""
    )


def _parse_float(cell: str, where: str, column: str, nullable: bool) -> float:
    """One cell's number (NaN for an empty nullable cell), or a BadRowError naming ``where``."""
    value, why = _cell(cell, nullable)
    if why is not None:
        raise BadRowError(_cell_message(where, column, cell, why, nullable))
    return value


def _column(
    cells: list[str], lines: list[int], display: str, column: str, nullable: bool, drop: bool
) -> tuple[np.ndarray, list[str | None] | None]:
    """One column's cells as floats, and per row what is wrong with its cell (None: nothing is
    wrong anywhere). All at once by NumPy when every cell is a finite number (the common case, 10x
    faster), else cell by cell: NaN for an empty nullable cell; unless ``drop``, a BadRowError
    naming the first bad cell's line."""
    try:
        values = np.array(cells, dtype=float)
        if np.isfinite(values).all():
            return values, None
    except ValueError:
        pass
    parsed = [_cell(c, nullable) for c in cells]
    reasons = [why for _, why in parsed]
    if not drop:
        for c, line, why in zip(cells, lines, reasons, strict=True):
            if why is not None:
                raise BadRowError(_cell_message(f"{display}:{line}", column, c, why, nullable))
    return np.array([v for v, _ in parsed], dtype=float), reasons


def _increasing(t: np.ndarray) -> np.ndarray:
    """Indices of a longest strictly increasing subsequence of ``t`` (ties keep the earlier row):
    the fewest rows to drop so that time increases. One stray time (a clock glitch forward or
    backward) costs one row, not the rest of the file."""
    import bisect

    tails: list[float] = []  # tails[k]: the smallest last time of an increasing run of length k+1
    tail_index: list[int] = []
    previous = np.full(len(t), -1)
    for i, v in enumerate(t.tolist()):
        k = bisect.bisect_left(tails, v)
        if k < len(tails) and tails[k] == v:
            continue  # a repeated time: the earlier row stays
        if k == len(tails):
            tails.append(v)
            tail_index.append(i)
        else:
            tails[k], tail_index[k] = v, i
        previous[i] = tail_index[k - 1] if k > 0 else -1
    keep, i = [], tail_index[-1] if tail_index else -1
    while i >= 0:
        keep.append(i)
        i = previous[i]
    return np.array(keep[::-1], dtype=int)


def _csv_rows(path: Path, display: str) -> list[list[str]]:
    """The file's rows of cells (a spreadsheet's BOM, ``;`` or tab delimiters accepted)."""
    try:
        text = Path(path).read_text(encoding="utf-8-sig")  # a spreadsheet's "CSV UTF-8" starts with a BOM
    except FileNotFoundError:
        raise SessionError(f"{display}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SessionError(f"{display}: cannot be read ({exc})") from None
    first = text.split("\n", 1)[0]
    delimiter = "," if "," in first else next((d for d in ";\t" if d in first), ",")
    try:
        return list(csv.reader(io.StringIO(text), delimiter=delimiter))
    except csv.Error as exc:  # e.g. a field over the csv module's size limit: not a session file
        raise SessionError(f"{display}: not a readable CSV file ({exc})") from None


def _header(rows: list[list[str]], schema: Schema, display: str) -> tuple[list[str], list[str]]:
    """The header's columns and those of the schema present (the required, then whole optional
    groups); a header that does not fit the schema is an error naming line 1."""
    if not rows or not any(c.strip() for c in rows[0]):
        raise SessionError(f"{display}:1: empty file; expected a header starting {','.join(schema.required)}")
    header = [c.strip() for c in rows[0]]
    dupes = sorted({c for c in header if header.count(c) > 1})
    if dupes:
        raise SessionError(f"{display}:1: duplicate column(s) {', '.join(dupes)}")
    missing = [c for c in schema.required if c not in header]
    if missing:
        raise SessionError(
            f"{display}:1: missing column(s) {', '.join(missing)}; expected at least "
            f"{','.join(schema.required)}, read header {','.join(header)[:80]!r}"
        )
    present = list(schema.required)
    for group in schema.optional_groups:
        have = [c for c in group if c in header]
        if have and len(have) != len(group):
            lacking = [c for c in group if c not in header]
            raise SessionError(
                f"{display}:1: column(s) {', '.join(have)} given without {', '.join(lacking)}; "
                f"expected all of {','.join(group)}"
            )
        present += have
    return header, present


def _drop_out_of_order(t: np.ndarray, keep: np.ndarray, body: list) -> list[tuple[int, str]]:
    """Among the rows ``keep`` marks, the fewest to leave out for time ``t`` to increase strictly
    (the earlier of two rows at the same time stays): ``keep`` is updated in place, and each left-out
    row's line and reason returned (a duplicate row, a repeated time, a time out of order)."""
    order = np.flatnonzero(keep)
    kept = order[_increasing(t[keep])]
    dropped = []
    for k in np.setdiff1d(order, kept).tolist():
        j = int(np.searchsorted(kept, k)) - 1  # the row kept before it
        twin = int(kept[j]) if j >= 0 and t[kept[j]] == t[k] else None
        if twin is None:
            why = "time out of order"
        elif [c.strip() for c in body[k][1]] == [c.strip() for c in body[twin][1]]:
            why = "duplicate row"
        else:
            why = "repeated time"
        dropped.append((body[k][0], why))
    keep[:] = False
    keep[kept] = True
    return dropped


def read_table(path: Path, schema: Schema, display: str | None = None, on_bad_rows: str = "error") -> Table:
    """Read and validate one CSV of the session folder (header row, then one row per sample).

    ``on_bad_rows``: ``"error"`` (default) refuses the file at its first bad row with a
    :class:`BadRowError` naming the line; ``"drop"`` skips rows with an empty, non-numeric or
    non-finite cell, a wrong cell count, a partly empty target, and the fewest rows that make time
    strictly increase (repeated times, duplicated rows, times out of order; the earlier of two rows
    at the same time stays). The table's ``dropped`` lists each skipped row's line and reason.
    Defects of the file itself (header, no rows) are errors under either policy."""
    if on_bad_rows not in BAD_ROW_POLICIES:
        raise ValueError(f"on_bad_rows: expected one of {', '.join(BAD_ROW_POLICIES)}, got {on_bad_rows!r}")
    drop = on_bad_rows == "drop"
    display = display or str(path)
    rows = _csv_rows(path, display)
    header, present = _header(rows, schema, display)
    index = {c: i for i, c in enumerate(header)}
    body = [(n, r) for n, r in enumerate(rows[1:], start=2) if any(c.strip() for c in r)]
    if not body:
        raise SessionError(f"{display}: no data rows after the header")
    dropped: list[tuple[int, str]] = []
    rows_read = len(body)
    for line, row in body:
        if len(row) != len(header):
            if not drop:
                raise BadRowError(
                    f"{display}:{line}: {len(row)} cells; expected {len(header)} as in the header"
                )
            dropped.append((line, "wrong cell count"))
    if dropped:
        body = [(n, r) for n, r in body if len(r) == len(header)]
        if not body:
            raise SessionError(
                f"{display}: no valid data rows ({rows_read} read, all dropped: wrong cell count)"
            )
    lines = [line for line, _ in body]
    values, reasons = {}, {}
    for c in present:
        values[c], why = _column(
            [r[index[c]] for _, r in body], lines, display, c, c in schema.nullable, drop
        )
        if why is not None:
            reasons[c] = why
    extra = {c: [r[index[c]] for _, r in body] for c in header if c not in present}
    bad: list[str | None] = [None] * len(body)
    for why in reasons.values():
        bad = [b or w for b, w in zip(bad, why, strict=True)]
    for group in (schema.together or (schema.nullable,)) if schema.empty_together else ():
        group = tuple(c for c in group if c in values)
        if not group:
            continue
        empty = np.stack([np.isnan(values[c]) for c in group], axis=1)  # bad cells too
        fine = np.array([b is None for b in bad], bool)
        mixed = np.flatnonzero(empty.any(axis=1) & ~empty.all(axis=1) & fine)
        if mixed.size and not drop:
            raise BadRowError(
                f"{display}:{lines[int(mixed[0])]}: columns {', '.join(group)} must be empty "
                "together (lost target) or all hold numbers"
            )
        for k in mixed.tolist():
            bad[k] = f"partly empty {'/'.join(group)}"
    keep = np.array([b is None for b in bad])
    if drop:
        dropped += [(line, b) for line, b in zip(lines, bad, strict=True) if b is not None]
        if np.any(np.diff(values["t"][keep]) <= 0):
            dropped += _drop_out_of_order(values["t"], keep, body)
        if not keep.any():
            why = ", ".join(sorted({w for _, w in dropped}))
            raise SessionError(f"{display}: no valid data rows ({rows_read} read, all dropped: {why})")
        if not keep.all():
            values = {c: v[keep] for c, v in values.items()}
            extra = {c: [x for x, k in zip(v, keep, strict=True) if k] for c, v in extra.items()}
            body = [b for b, k in zip(body, keep, strict=True) if k]
            lines = [line for line, _ in body]
        dropped.sort()
    t = values["t"]
    bad_t = np.flatnonzero(np.diff(t) <= 0)
    if bad_t.size:
        k = int(bad_t[0]) + 1
        now, before = float(t[k]), float(t[k - 1])  # plain numbers in the message, not NumPy reprs
        raise BadRowError(
            f"{display}:{body[k][0]}: column 't': time must increase, got {now!r} after {before!r}"
        )
    return Table(values, extra, header, lines, dropped)


def _format_cell(x: float) -> str:
    return "" if math.isnan(x) else repr(float(x))


def _format_column(col) -> list[str]:
    """Each value as the shortest text that reads back to it in the column's precision (a float32
    column's 0.3 as ``0.3``, not as the float64 nearest it); NaN as an empty cell."""
    col = np.asarray(col)
    if col.dtype == np.float32:
        return ["" if math.isnan(x) else str(x) for x in col]
    return [_format_cell(x) for x in col]


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` through a temporary file and a rename (all or nothing)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_table(path: Path, table: Table) -> None:
    """Write a table atomically; floats round-trip exactly, extra columns are written verbatim."""
    n = len(table)
    for name, col in list(table.data.items()) + list(table.extra.items()):
        if len(col) != n:
            raise ValueError(f"{path}: column '{name}' has {len(col)} rows, expected {n}")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(table.columns)
    cols = [_format_column(table.data[c]) if c in table.data else table.extra[c] for c in table.columns]
    w.writerows(zip(*cols, strict=True))
    atomic_write_text(path, buf.getvalue())


def camera_table(
    t: Sequence[float],
    uv: np.ndarray,
    extra: dict[str, list[str]] | None = None,
    shoulder_uv: np.ndarray | None = None,
) -> Table:
    """A ``camera.csv`` table from frame times (s) and pixels (NaN rows: target lost), with the
    shoulder target's pixels (``shoulder_u, shoulder_v``) when given."""
    uv = np.asarray(uv, float)
    data = {"t": np.asarray(t, float), "u": uv[:, 0], "v": uv[:, 1]}
    if shoulder_uv is not None:
        shoulder_uv = np.asarray(shoulder_uv, float)
        data.update(shoulder_u=shoulder_uv[:, 0], shoulder_v=shoulder_uv[:, 1])
    return Table(data, dict(extra or {}))
