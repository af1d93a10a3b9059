"""A session fused, measured and given intervals; the progress rows over sessions."""

from __future__ import annotations

import datetime as dt
import importlib.util
import math
from dataclasses import dataclass, field

import numpy as np

from estimator.analysis import measures as M
from sensors.session import Session, SessionError, Table

# measures drawn by the progress page (the others are in each session's report)
PROGRESS_MEASURES = (
    "movement_time_s",
    "peak_speed_m_s",
    "sparc",
    "speed_peaks",
    "elbow_rom_deg",
    "elevation_max_deg",
    "reach_extent_m",
    "straightness",
)


def have_plotly() -> bool:
    return importlib.util.find_spec("plotly") is not None


@dataclass
class Assessment:
    """One session fused by one mode and measured."""

    name: str
    mode: str
    result: object  # FusionResult
    metrics: dict
    measures: M.Measures
    summary: dict
    intervals: list | None = None  # per repetition: {measure: (lo, hi)}, calibrated on real arms (90 %)
    quality: list = field(default_factory=list)  # (level, text) notes
    date: dt.datetime | None = None
    truth_measures: M.Measures | None = None
    # how the intervals were made: M.REAL_ARM_INTERVALS (level, margins, their coverage on real arms)
    # where they were calibrated, None for the posterior's own
    calibration: dict | None = None


def session_date(session: Session) -> dt.datetime | None:
    """When the session was recorded: ``session.json``'s ``date`` (ISO 8601, e.g. "2026-03-02" or
    "2026-03-02T10:30:00") or ``recording.started`` (written by ``armtrack record``); None if neither."""
    meta = session.meta
    text = meta.get("date") or (meta.get("recording") or {}).get("started")
    if text is None:
        return None
    try:
        return dt.datetime.fromisoformat(str(text))
    except ValueError:
        field_name = "date" if meta.get("date") else "recording.started"
        where = session.path / "session.json" if session.path else "session.json"
        raise SessionError(
            f"{where}: field '{field_name}': expected an ISO 8601 date such as 2026-03-02, got {text!r}"
        ) from None


def quality_notes(session: Session, metrics: dict, warnings=()) -> list[tuple[str, str]]:
    """Data-quality notes for a report: camera frames lost and gated, calibration status, and the
    plausibility warnings of ``armtrack check``. Each is ``(level, text)``, level "ok" or "warn"."""
    notes = []
    cam = session.camera
    if cam is not None and len(cam):
        lost = int(np.isnan(cam["u"]).sum())
        frac = lost / len(cam)
        notes.append(
            (
                "warn" if frac > 0.2 else "ok",
                f"camera: {len(cam)} frames, the band lost on {lost} ({frac:.0%})",
            )
        )
    rejected = metrics.get("camera_rejected")
    if rejected is not None and metrics.get("frames"):
        frac = rejected / metrics["frames"]
        notes.append(
            (
                "warn" if frac > 0.2 else "ok",
                f"fusion: {rejected} camera frames refused by the {metrics['mode']} gate ({frac:.0%})",
            )
        )
    cam_meta = session.meta.get("camera", {})
    if cam_meta.get("pose") == "uncalibrated":
        notes.append(("warn", "camera pose: uncalibrated (run `armtrack calibrate-pose`)"))
    elif "calibration" in cam_meta:
        cal = cam_meta["calibration"]
        how = cal.get("method", "calibrated") if isinstance(cal, dict) else "calibrated"
        rms = cal.get("rms_px") if isinstance(cal, dict) else None
        notes.append(("ok", f"camera pose: {how}" + (f", reprojection RMS {rms:.2f} px" if rms else "")))
    elif "simulation" in session.meta:
        notes.append(("ok", "camera pose: from the simulator (a simulated session)"))
    else:
        notes.append(("ok", "camera pose: as given in session.json (no calibration record)"))
    if session.meta.get("setup"):
        notes.append(("ok", "set-up block applied: " + ", ".join(sorted(session.meta["setup"]))))
    for w in warnings:
        notes.append(("warn", str(w)))
    return notes


def assess(
    session: Session,
    mode="rts",
    samples: int = 100,
    seed: int = 0,
    progress=None,
    calibrated: bool = True,
    **settings,
) -> Assessment:
    """Fuse ``session`` with ``mode`` (a name or a mode object), measure it and, for a filter mode
    with ``samples`` > 0, put intervals on the measures from that many posterior draws: with
    ``calibrated`` (the default) at :data:`~estimator.analysis.measures.REAL_ARM_INTERVALS`'s level
    (90 %), widened by its margins (chosen on real arms; a measure without one gets none), else the
    posterior's own 95 % intervals. ``settings`` go to
    :func:`estimator.analysis.measures.measure_session`; the truth, when the session has one, is
    measured too (``truth_measures``)."""
    from estimator.analysis.check import check_result, check_session
    from estimator.fusion.inputs import prepare, setup_parts
    from estimator.modes import get_mode
    from estimator.modes.filters import ArmFilterMode, posterior_samples
    from estimator.replay import replay

    mode = get_mode(mode) if isinstance(mode, str) else mode
    say = progress or (lambda text: None)
    say(f"fusing with {mode.name}")
    rep = replay(session, mode)
    traj = M.trajectory_from_result(rep.result, setup_parts(session)[0].upper_arm_length)
    where = session.path if session.path else "session"
    try:
        measures = M.measure_session(traj, **settings)
    except ValueError as exc:  # e.g. no frame with an estimate: bad input, not an internal error
        raise SessionError(f"{where}: the {mode.name} estimate cannot be measured: {exc}") from None
    intervals = None
    if samples and isinstance(mode, ArmFilterMode) and measures.count:
        say(f"drawing {samples} trajectories from the posterior")
        E, W = posterior_samples(mode, prepare(session, setup=True), samples, seed)
        # each draw measured from the estimate's shoulder (the rhythm's: its spread is a millimetre)
        draws = [M.Trajectory(traj.t, traj.shoulder, E[k], W[k], traj.moving_shoulder) for k in range(len(E))]
        if calibrated:
            cal = M.REAL_ARM_INTERVALS
            intervals = M.measure_intervals(measures, draws, cal["level"], cal["margins"])
        else:
            intervals = M.measure_intervals(measures, draws)
    truth_measures = None
    if session.truth is not None:
        truth_measures = M.measure_session(M.trajectory_from_table(session.truth), **settings)
    warnings = check_session(session) + check_result(session, rep.metrics)
    name = session.path.name if session.path else "session"
    return Assessment(
        name,
        mode.name,
        rep.result,
        rep.metrics,
        measures,
        M.summarise(measures),
        intervals,
        quality_notes(session, rep.metrics, warnings),
        session_date(session),
        truth_measures,
        M.REAL_ARM_INTERVALS if calibrated and intervals is not None else None,
    )


def measures_table(a: Assessment) -> Table:
    """The measures as a table (one row per repetition; ``NAME_lo``/``NAME_hi`` columns hold the
    interval when there is one)."""
    rows = a.measures.rows
    data = {
        "repetition": np.array([r["repetition"] for r in rows], float),
        "onset_s": np.array([r["onset_s"] for r in rows], float),
        "offset_s": np.array([r["offset_s"] for r in rows], float),
        "returned": np.array([r["returned"] for r in rows], float),  # 1: back at rest, 0: ended away
    }
    for name in M.MEASURES:
        data[name] = np.array([r[name] for r in rows], float)
        if a.intervals is not None:
            data[f"{name}_lo"] = np.array([iv[name][0] for iv in a.intervals], float)
            data[f"{name}_hi"] = np.array([iv[name][1] for iv in a.intervals], float)
    return Table(data)


def _session_stats(a: Assessment, name: str):
    x = np.array([r[name] for r in a.measures.summary_rows], float)
    x = x[np.isfinite(x)]
    if not x.size:
        return math.nan, math.nan, math.nan
    from scipy.stats import t as student

    m = float(x.mean())
    if x.size < 2:
        return m, m, m
    half = float(student.ppf(0.975, x.size - 1) * x.std(ddof=1) / math.sqrt(x.size))
    return m, m - half, m + half


def progress_rows(assessments: list[Assessment]) -> list[dict]:
    """Per session (in date order): date, name and each measure's mean with its 95 % interval over
    the repetitions (Student's t), plus the repetition count."""
    rows = []
    for a in sorted(assessments, key=lambda a: a.date):
        row = {"date": a.date.isoformat(), "session": a.name, "repetitions": a.measures.count}
        for n in PROGRESS_MEASURES:
            row[n] = _session_stats(a, n)
        rows.append(row)
    return rows


def progress_trends(assessments: list[Assessment]) -> dict[str, float]:
    """Least-squares slope of each measure's session mean per week (NaN with fewer than 2 dates)."""
    ordered = sorted(assessments, key=lambda a: a.date)
    days = np.array([(a.date - ordered[0].date).total_seconds() / 86400 for a in ordered])
    out = {}
    for n in PROGRESS_MEASURES:
        y = np.array([_session_stats(a, n)[0] for a in ordered])
        ok = np.isfinite(y)
        out[n] = (
            float(np.polyfit(days[ok], y[ok], 1)[0] * 7)
            if ok.sum() >= 2 and np.ptp(days[ok]) > 0
            else math.nan
        )
    return out


def measures_json(a: Assessment) -> dict:
    """The measures, intervals and summary as JSON-ready data."""

    def clean(x):
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, (tuple, list)):
            return [clean(v) for v in x]
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        return x

    return clean(
        {
            "session": a.name,
            "mode": a.mode,
            "date": a.date.isoformat() if a.date else None,
            "threshold_m_s": a.measures.threshold_m_s,
            "settings": a.measures.settings,
            "repetitions": a.measures.rows,
            "intervals": a.intervals,
            "summary": a.summary,
            "quality": [list(q) for q in a.quality],
        }
    )
