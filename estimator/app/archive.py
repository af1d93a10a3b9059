"""Replaying an archive: every session under a folder, in this process or on a Dask cluster.

A clinic's or a study's archive holds hundreds or thousands of recorded session folders. The
sessions are found (any folder holding a ``session.json``), sorted, and cut into chunks of
``chunk_size``; each chunk runs with :func:`estimator.many.replay_many` (the filter modes
vectorised over the chunk's sessions), in this process or, with ``workers`` or ``scheduler``, on a
``dask.distributed`` cluster (the optional extra ``armtrack[archive]``): a local cluster of
``workers`` processes, or the scheduler at an address. The chunks are the same either way, so the
results are the same as a single-process run.

Each session's estimates and metrics go where ``armtrack replay`` puts them (``est_MODE.csv``,
``metrics_MODE.json`` in the session folder), or under ``out`` at the session's path relative to
the root. A session that cannot be read or fused is reported in its summary row (status
``error`` and the one-line reason) and the others go on.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

__all__ = ["find_sessions", "replay_archive", "replay_chunk", "summary_table", "SUMMARY_COLUMNS"]

# the summary's columns: the session (relative to the root), its status and error, then numbers
SUMMARY_COLUMNS = (
    "session",
    "status",
    "error",
    "frames",
    "frames_with_wrist",
    "runtime_s",
    "elbow_mean_cm",
    "wrist_mean_cm",
    "wrist_p95_cm",
    "camera_rejected",
    "dropped_rows",  # rows skipped under on_bad_rows="drop", all files together
)


def find_sessions(root: str | os.PathLike) -> list[Path]:
    """Every folder under ``root`` (``root`` included) that holds a ``session.json``, sorted by
    path. Raises :class:`sensors.session.SessionError` when ``root`` is not a folder or holds none."""
    from sensors.session import SessionError

    root = Path(root)
    if not root.is_dir():
        raise SessionError(f"{root}: not a folder")
    found = sorted(p.parent for p in root.rglob("session.json") if p.is_file())
    if not found:
        raise SessionError(f"{root}: no session folder (with a session.json) under it")
    return found


def _outputs(folder: Path, root: Path, out: Path | None, mode: str) -> tuple[Path, Path]:
    where = folder if out is None else out / folder.relative_to(root)
    return where / f"est_{mode}.csv", where / f"metrics_{mode}.json"


def _row(name: str, metrics: Mapping | None = None, error: str | None = None) -> dict:
    row = {k: None for k in SUMMARY_COLUMNS}
    row.update(session=name, status="ok" if error is None else "error", error=error or "")
    if metrics is not None:
        e, w = metrics.get("elbow", {}), metrics.get("wrist", {})
        row.update(
            frames=metrics.get("frames"),
            frames_with_wrist=metrics.get("frames_with_wrist"),
            runtime_s=metrics.get("runtime_s"),
            elbow_mean_cm=e.get("mean_cm"),
            wrist_mean_cm=w.get("mean_cm"),
            wrist_p95_cm=w.get("p95_cm"),
            camera_rejected=metrics.get("camera_rejected"),
            dropped_rows=sum(d["dropped"] for d in metrics.get("dropped_rows", {}).values()),
        )
    return row


def _message(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def replay_chunk(
    folders: Sequence[str],
    root: str,
    mode: str,
    params: Mapping | None = None,
    out: str | None = None,
    cache: bool = True,
    chunk_size: int | None = None,
    worker: bool = False,
    on_bad_rows: str = "error",
) -> list[dict]:
    """Replay a chunk of session folders with ``mode`` and write each one's outputs; one summary
    row per folder. What a Dask worker runs: with ``worker`` it first sets up XLA and, with
    ``cache``, the compilation cache, as the command line does (in this process nothing
    process-wide is touched).
    Sessions that read are fused together (vectorised for the filter modes); if that fails, one at
    a time, so that one bad session costs only its own row. Every chunk is filled to
    ``chunk_size`` jobs (default: its length), so that all chunks share one compiled program.
    ``on_bad_rows``: how each session's CSVs are read (:func:`sensors.session.read_table`)."""
    if worker:
        from estimator.app.runtime import configure_xla, enable_compilation_cache

        configure_xla()
        if cache:
            enable_compilation_cache()
    from estimator.analysis.metrics import write_estimates
    from estimator.many import replay_many
    from estimator.modes import get_mode
    from sensors.session import atomic_write_text, read_session

    root_p, out_p = Path(root), Path(out) if out is not None else None
    rows: dict[str, dict] = {}
    sessions, names = [], []
    for folder in map(Path, folders):
        name = str(folder.relative_to(root_p))
        try:
            sessions.append(read_session(folder, on_bad_rows=on_bad_rows))
            names.append(name)
        except Exception as exc:  # noqa: BLE001 (a bad session is reported, the others go on)
            rows[name] = _row(name, error=_message(exc))
    fusion_mode = get_mode(mode, **dict(params or {}))

    def save(name, rep):
        est, met = _outputs(root_p / name, root_p, out_p, mode)
        est.parent.mkdir(parents=True, exist_ok=True)
        write_estimates(est, rep.result, fusion_mode.probabilistic)
        atomic_write_text(met, json.dumps(rep.metrics, indent=2) + "\n")
        rows[name] = _row(name, rep.metrics)

    try:
        size = max(chunk_size or len(sessions), len(sessions), 1)
        fused = replay_many(sessions, fusion_mode, chunk_size=size, fill_chunks=True) if sessions else []
        for name, reps in zip(names, fused, strict=True):
            save(name, reps[0])
    except Exception:  # noqa: BLE001 (retried one at a time below)
        for name, session in zip(names, sessions, strict=True):
            if name in rows:
                continue
            try:
                save(name, replay_many([session], fusion_mode)[0][0])
            except Exception as exc:  # noqa: BLE001
                rows[name] = _row(name, error=_message(exc))
    return [rows[str(Path(f).relative_to(root_p))] for f in folders]


def replay_archive(
    root: str | os.PathLike,
    mode: str,
    params: Mapping | None = None,
    out: str | os.PathLike | None = None,
    chunk_size: int = 16,
    workers: int | None = None,
    scheduler: str | None = None,
    cache: bool = True,
    progress: Callable[[int, int], None] | None = None,
    on_bad_rows: str = "error",
) -> list[dict]:
    """Replay every session under ``root`` (see the module docstring); the summary rows in session
    order. ``workers``: a local Dask cluster of that many processes (one thread each);
    ``scheduler``: the address of a running Dask scheduler; neither: this process (whose XLA and
    cache settings are left as they are). ``cache``: whether the Dask workers keep compiled
    programs in their compilation cache.
    ``progress(done, total)`` is called as sessions finish. ``on_bad_rows``: as in
    :func:`replay_chunk`."""
    from estimator.modes import mode_from_params

    if chunk_size < 1:
        raise ValueError(f"chunk_size must be at least 1, got {chunk_size}")
    if workers is not None and workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    # an unknown mode or parameter fails here, not per chunk; another mode's settings are left out
    _, skipped = mode_from_params(mode, dict(params or {}))
    params = {k: v for k, v in dict(params or {}).items() if k not in skipped}
    root = Path(root)
    folders = [str(f) for f in find_sessions(root)]
    chunks = [folders[i : i + chunk_size] for i in range(0, len(folders), chunk_size)]
    out = None if out is None else str(out)
    args = dict(
        root=str(root),
        mode=mode,
        params=dict(params or {}),
        out=out,
        chunk_size=chunk_size,
        on_bad_rows=on_bad_rows,
    )
    done, total = 0, len(folders)
    results: dict[int, list[dict]] = {}
    if workers is None and scheduler is None:
        for k, chunk in enumerate(chunks):
            results[k] = replay_chunk(chunk, **args)
            done += len(chunk)
            if progress is not None:
                progress(done, total)
    else:
        with _client(workers, scheduler) as client:
            futures = {
                client.submit(replay_chunk, c, cache=cache, worker=True, pure=False, **args): k
                for k, c in enumerate(chunks)
            }
            from distributed import as_completed

            for future in as_completed(futures):
                k = futures[future]
                try:
                    results[k] = future.result()
                except Exception as exc:  # noqa: BLE001 (a worker lost with its chunk, e.g. killed)
                    names = [str(Path(f).relative_to(root)) for f in chunks[k]]
                    results[k] = [_row(n, error=f"worker failed: {_message(exc)}") for n in names]
                done += len(chunks[k])
                if progress is not None:
                    progress(done, total)
    return [row for k in range(len(chunks)) for row in results[k]]


class _client:
    """A Dask client on a local cluster of ``workers`` processes or at ``scheduler``; closed (and
    the local cluster shut down) on exit."""

    def __init__(self, workers: int | None, scheduler: str | None):
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise ImportError(
                "replaying on a Dask cluster needs dask.distributed: pip install 'armtrack[archive]'"
            ) from None
        self.cluster = None
        if scheduler is not None:
            self.client = Client(scheduler)
        else:
            self.cluster = LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
            )
            self.client = Client(self.cluster)

    def __enter__(self):
        return self.client

    def __exit__(self, *exc):
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def summary_table(rows: Sequence[Mapping]):
    """The summary rows as a :class:`sensors.session.Table` (numbers as floats, NaN where none)."""
    import numpy as np

    from sensors.session import Table

    text = ("session", "status", "error")
    data = {
        k: np.array([np.nan if r[k] is None else float(r[k]) for r in rows], float)
        for k in SUMMARY_COLUMNS
        if k not in text
    }
    extra = {k: [str(r[k]) for r in rows] for k in text}
    return Table(data, extra, list(SUMMARY_COLUMNS))
