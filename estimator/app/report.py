"""What a therapist reads: a session's clinical measures, its report page, progress over sessions.

- :func:`assess` fuses a session with one mode, measures its repetitions
  (:mod:`estimator.analysis.measures`) and, for the filter modes (``ekf``, ``ukf``, ``rts``, and ``batch``
  through the smoother it starts from), puts a confidence interval on every measure from draws of
  the RTS smoother's posterior (:func:`estimator.modes.filters.posterior_samples`).
- :func:`report_html` writes one self-contained page (it opens with no network): the arm in 3D,
  playable over time with the wrist's 2σ sphere; the elbow and wrist traces (x, y, z against time,
  ±2σ, the truth when the session has it); the wrist speed with the repetitions shaded; the measures
  per repetition with their intervals and the session's mean, sd and trend; data-quality notes. The
  interactive figures use plotly (the optional extra ``armtrack[report]``); without it, or with
  ``interactive=False``, the same page holds static PNG figures instead.
- :func:`progress_html` draws each measure's session mean (with its 95 % interval over the
  repetitions) against the session dates, with a least-squares trend per week.

Positions in the shoulder frame S (x forward, y to the subject's left, z up).
"""

from __future__ import annotations

import base64
import datetime as dt
import html
import importlib.util
import io
import math
from dataclasses import dataclass, field

import numpy as np

from estimator.analysis import measures as M
from sensors.session import Session, SessionError, Table

__all__ = [
    "Assessment",
    "assess",
    "measures_table",
    "report_html",
    "progress_html",
    "session_date",
    "have_plotly",
    "quality_notes",
    "measures_json",
    "progress_rows",
    "progress_trends",
]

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
    intervals: list | None = None  # per repetition: {measure: (lo, hi)}, 95 %
    quality: list = field(default_factory=list)  # (level, text) notes
    date: dt.datetime | None = None
    truth_measures: M.Measures | None = None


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
    session: Session, mode="rts", samples: int = 100, seed: int = 0, progress=None, **settings
) -> Assessment:
    """Fuse ``session`` with ``mode`` (a name or a mode object), measure it and, for a filter mode
    with ``samples`` > 0, put 95 % intervals on the measures from that many posterior draws.
    ``settings`` go to :func:`estimator.analysis.measures.measure_session`; the truth, when the session has
    one, is measured too (``truth_measures``)."""
    from estimator.analysis.check import check_result, check_session
    from estimator.fusion.inputs import prepare
    from estimator.modes import get_mode
    from estimator.modes.filters import ArmFilterMode, posterior_samples
    from estimator.replay import replay

    mode = get_mode(mode) if isinstance(mode, str) else mode
    say = progress or (lambda text: None)
    say(f"fusing with {mode.name}")
    rep = replay(session, mode)
    traj = M.trajectory_from_result(rep.result)
    where = session.path if session.path else "session"
    try:
        measures = M.measure_session(traj, **settings)
    except ValueError as exc:  # e.g. no frame with an estimate: bad input, not an internal error
        raise SessionError(f"{where}: the {mode.name} estimate cannot be measured: {exc}") from None
    intervals = None
    if samples and isinstance(mode, ArmFilterMode) and measures.count:
        say(f"drawing {samples} trajectories from the posterior")
        E, W = posterior_samples(mode, prepare(session, setup=True), samples, seed)
        draws = [M.Trajectory(traj.t, np.zeros_like(E[k]), E[k], W[k]) for k in range(len(E))]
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
    )


def measures_table(a: Assessment) -> Table:
    """The measures as a table (one row per repetition; ``NAME_lo``/``NAME_hi`` columns hold the
    95 % interval when there is one)."""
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


# ---------------------------------------------------------------- formatting


def _fmt(x, unit=""):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if unit in ("deg",):
        return f"{x:.1f}"
    if unit == "m":
        return f"{x * 100:.1f}"  # shown in cm
    if unit == "":
        return f"{x:.0f}" if float(x).is_integer() or abs(x) >= 100 else f"{x:.2f}"
    return f"{x:.2f}"


def _unit_label(unit):
    return {"m": "cm", "m/s": "m/s", "s": "s", "deg": "°", "": ""}[unit]


LABELS = {
    "movement_time_s": "movement time",
    "peak_speed_m_s": "peak speed",
    "peak_speed_time_s": "time to peak",
    "path_length_m": "path length",
    "straightness": "straight&shy;ness",
    "speed_peaks": "speed peaks",
    "sparc": "SPARC",
    "ldlj": "LDLJ",
    "elbow_rom_deg": "elbow range",
    "elbow_max_deg": "elbow max",
    "elevation_range_deg": "elevation range",
    "elevation_max_deg": "elevation max",
    "elevation_plane_deg": "plane at max",
    "reach_extent_m": "reach extent",
    "shoulder_displacement_m": "shoulder moved",
}


def _measures_html(a: Assessment) -> str:
    names = [n for n in M.MEASURES if np.isfinite(a.measures.column(n)).any()] if a.measures.rows else []
    if not names:
        return "<p>No complete repetition was found (see the segmentation rule below).</p>"
    head = "".join(
        f"<th title='{html.escape(M.MEASURES[n][1])}'>{LABELS[n]}"
        f"<br><small>{_unit_label(M.MEASURES[n][0])}</small></th>"
        for n in names
    )
    body = []
    for k, row in enumerate(a.measures.rows):
        cells = []
        for n in names:
            unit = M.MEASURES[n][0]
            v = _fmt(row[n], unit)
            if a.intervals is not None:
                lo, hi = a.intervals[k][n]
                v += f"<br><small>{_fmt(lo, unit)} – {_fmt(hi, unit)}</small>"
            cells.append(f"<td>{v}</td>")
        mark = (
            "" if row["returned"] else " <small title='the session ended away from rest'>(no return)</small>"
        )
        body.append(
            f"<tr><td>{row['repetition']}{mark}</td><td>{row['onset_s']:.2f}</td>{''.join(cells)}</tr>"
        )
    summary = []
    for stat in ("mean", "sd", "trend"):
        cells = "".join(f"<td>{_fmt(a.summary[n][stat], M.MEASURES[n][0])}</td>" for n in names)
        summary.append(f"<tr class='summary'><td colspan=2>{stat}</td>{cells}</tr>")
    if a.truth_measures is not None:  # a simulated or motion-capture session: the same measures of its truth
        truth = M.summarise(a.truth_measures)
        cells = "".join(f"<td>{_fmt(truth[n]['mean'], M.MEASURES[n][0])}</td>" for n in names)
        summary.append(
            f"<tr class='summary truth'><td colspan=2>truth mean ({a.truth_measures.count} reps)</td>"
            f"{cells}</tr>"
        )
    ci = "; below each value its 95 % interval" if a.intervals is not None else ""
    return (
        "<div style='overflow-x:auto'><table class='measures'><thead><tr><th>rep.</th><th>onset s</th>"
        f"{head}</tr></thead>"
        f"<tbody>{''.join(body)}{''.join(summary)}</tbody></table></div>"
        f"<p class='note'>Lengths in cm{ci}; trend: change per repetition; mean, sd and trend over the "
        "repetitions that returned to rest (when there are any). Hover a heading for its definition.</p>"
    )


def _notes_html(notes) -> str:
    items = "".join(f"<li class='{lvl}'>{html.escape(text)}</li>" for lvl, text in notes)
    return f"<ul class='quality'>{items}</ul>"


_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:1.5em;color:#222;max-width:1300px}
h1{font-size:1.5em;margin-bottom:.2em} h2{font-size:1.15em;margin-top:1.6em;border-bottom:1px solid #ddd}
table.measures{border-collapse:collapse;font-size:.85em} .measures th,.measures td{border:1px solid #ddd;
padding:.25em .45em;text-align:right} .measures th{background:#f4f4f4} tr.summary td{background:#fafafa;
font-weight:600} small{color:#666;font-weight:normal} .note{color:#555;font-size:.85em}
ul.quality li.warn{color:#a33} ul.quality li.ok{color:#275} .figure{margin:.5em 0} img{max-width:100%}
"""

# Records script errors and the rendering state on <body> (data-errors, data-rendered), for people
# and for the browser test.
_WATCH = """
<script>
window.__errors = [];
window.addEventListener('error', function (e) {
  window.__errors.push(String(e.message));
  document.body.setAttribute('data-errors', window.__errors.join(' | '));
});
</script>
"""


def _page(title: str, sections: list[str], head_extra: str = "", rendered_js: str = "") -> str:
    done = rendered_js or "document.body.setAttribute('data-rendered', 'static');"
    return (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{html.escape(title)}</title><style>{_CSS}</style>{head_extra}</head>"
        f"<body data-errors=''>{_WATCH}{''.join(sections)}"
        f"<script>{done}</script></body></html>"
    )


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return (
        "<img class='figure' alt='figure' src='data:image/png;base64,"
        + base64.b64encode(buf.getvalue()).decode()
        + "'>"
    )


# ---------------------------------------------------------------- figures


def _frames(n: int, most: int = 240) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, most)).round().astype(int))


def _sphere(centre, radius, n=10):
    u, v = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n // 2 + 1))
    return (
        centre[0] + radius * np.cos(u) * np.sin(v),
        centre[1] + radius * np.sin(u) * np.sin(v),
        centre[2] + radius * np.cos(v),
    )


def _arm3d_plotly(a: Assessment, truth: Table | None):
    import plotly.graph_objects as go

    r = a.result
    t = np.asarray(r.t, float)
    el, wr = np.asarray(r.elbow, float), np.asarray(r.wrist, float)
    std = None if r.wrist_std is None else np.asarray(r.wrist_std, float)
    ok = ~np.isnan(wr).any(1)
    if truth is not None:
        tt = np.asarray(truth["t"], float)
        te = np.stack([np.interp(t, tt, truth[f"elbow_{c}"]) for c in "xyz"], -1)
        tw = np.stack([np.interp(t, tt, truth[f"wrist_{c}"]) for c in "xyz"], -1)
    idx = [k for k in _frames(len(t)) if ok[k]]

    def arm(k, e, w, colour, name):
        pts = np.stack([np.zeros(3), e[k], w[k]])
        return go.Scatter3d(
            x=pts[:, 0],
            y=pts[:, 1],
            z=pts[:, 2],
            mode="lines+markers",
            name=name,
            line=dict(color=colour, width=8),
            marker=dict(size=[6, 5, 5], color=colour),
        )

    def sphere(k):
        radius = 2 * float(std[k]) if std is not None and np.isfinite(std[k]) else 0.0
        x, y, z = _sphere(wr[k], max(radius, 1e-4))
        return go.Surface(
            x=x,
            y=y,
            z=z,
            opacity=0.3,
            showscale=False,
            colorscale=[[0, "#1f77b4"], [1, "#1f77b4"]],
            name="wrist 2σ",
            hoverinfo="skip",
            visible=std is not None,
        )

    def traces(k):
        out = [arm(k, el, wr, "#1f77b4", f"estimate ({a.mode})"), sphere(k)]
        if truth is not None:
            out.append(arm(k, te, tw, "#222222", "truth"))
        return out

    path = go.Scatter3d(
        x=wr[ok, 0],
        y=wr[ok, 1],
        z=wr[ok, 2],
        mode="lines",
        name="wrist path",
        line=dict(color="rgba(31,119,180,0.25)", width=2),
        hoverinfo="skip",
    )
    pts = np.concatenate([np.zeros((1, 3)), el[ok], wr[ok]] + ([te, tw] if truth is not None else []))
    centre = 0.5 * (pts.max(0) + pts.min(0))
    half = 0.5 * float(np.max(pts.max(0) - pts.min(0))) + 0.05
    ranges = {f"{c}axis": dict(range=[centre[i] - half, centre[i] + half]) for i, c in enumerate("xyz")}
    k0 = idx[0]
    fig = go.Figure(data=[*traces(k0), path])
    n_dyn = len(traces(k0))
    for i, c in enumerate(("x forward (m)", "y left (m)", "z up (m)")):
        ranges[f"{'xyz'[i]}axis"]["title"] = c
    fig.frames = [go.Frame(data=traces(k), traces=list(range(n_dyn)), name=f"{t[k]:.2f}") for k in idx]
    step = dict(mode="immediate", frame=dict(duration=0, redraw=True), transition=dict(duration=0))
    fig.update_layout(
        height=560,
        margin=dict(l=0, r=0, t=30, b=0),
        title=f"The arm over time ({a.mode}); the sphere is the wrist's 2σ",
        scene=dict(
            aspectmode="cube",
            **ranges,
            camera=dict(eye=dict(x=1.6, y=-1.4, z=0.6)),
        ),
        updatemenus=[
            dict(
                type="buttons",
                x=0.02,
                y=0.02,
                xanchor="left",
                yanchor="bottom",
                direction="left",
                buttons=[
                    dict(
                        label="▶ play",
                        method="animate",
                        args=[None, {**step, "frame": {"duration": 40, "redraw": True}, "fromcurrent": True}],
                    ),
                    dict(label="❚❚ pause", method="animate", args=[[None], step]),
                ],
            )
        ],
        sliders=[
            dict(
                currentvalue=dict(prefix="t = ", suffix=" s"),
                x=0.2,
                len=0.78,
                y=0.02,
                steps=[dict(label=f.name, method="animate", args=[[f.name], step]) for f in fig.frames],
            )
        ],
    )
    return fig


def _traces_plotly(a: Assessment, truth: Table | None):
    import plotly.graph_objects as go
    from plotly.subplots import make_subplots

    r = a.result
    t = np.asarray(r.t, float)
    fig = make_subplots(
        rows=3,
        cols=2,
        shared_xaxes=True,
        column_titles=["elbow", "wrist"],
        vertical_spacing=0.05,
        horizontal_spacing=0.07,
    )
    for col, joint in enumerate(("elbow", "wrist"), start=1):
        X = np.asarray(getattr(r, joint), float) * 100
        cov = getattr(r, f"{joint}_cov")
        sd = None if cov is None else np.sqrt(np.diagonal(np.asarray(cov, float), axis1=1, axis2=2)) * 100
        for row, axis in enumerate("xyz", start=1):
            first = row == 1 and col == 1
            if sd is not None:
                fig.add_trace(
                    go.Scatter(
                        x=np.concatenate([t, t[::-1]]),
                        y=np.concatenate(
                            [X[:, row - 1] + 2 * sd[:, row - 1], (X[:, row - 1] - 2 * sd[:, row - 1])[::-1]]
                        ),
                        fill="toself",
                        fillcolor="rgba(31,119,180,0.2)",
                        line=dict(width=0),
                        hoverinfo="skip",
                        name="±2σ",
                        legendgroup="sd",
                        showlegend=first,
                    ),
                    row=row,
                    col=col,
                )
            fig.add_trace(
                go.Scatter(
                    x=t,
                    y=X[:, row - 1],
                    line=dict(color="#1f77b4", width=1.5),
                    name=a.mode,
                    legendgroup="est",
                    showlegend=first,
                ),
                row=row,
                col=col,
            )
            if truth is not None:
                fig.add_trace(
                    go.Scatter(
                        x=np.asarray(truth["t"]),
                        y=np.asarray(truth[f"{joint}_{axis}"]) * 100,
                        line=dict(color="#222", width=1, dash="dot"),
                        name="truth",
                        legendgroup="truth",
                        showlegend=first,
                    ),
                    row=row,
                    col=col,
                )
            fig.update_yaxes(title_text=f"{axis} (cm)", row=row, col=col)
    fig.update_xaxes(title_text="t (s)", row=3)
    fig.update_layout(
        height=640,
        margin=dict(l=50, r=10, t=40, b=40),
        title="Elbow and wrist in the shoulder frame (the paper's Fig. 11 layout)",
    )
    return fig


def _speed_plotly(a: Assessment):
    import plotly.graph_objects as go

    g = a.measures.grid
    fig = go.Figure(go.Scatter(x=g["t"], y=g["speed"], line=dict(color="#1f77b4"), name="wrist speed"))
    for rep in a.measures.repetitions:
        fig.add_vrect(
            x0=rep.onset_s,
            x1=rep.offset_s,
            fillcolor="rgba(44,160,44,0.15)",
            line_width=0,
            annotation_text=str(rep.index + 1),
            annotation_position="top left",
        )
    fig.add_hline(
        y=a.measures.threshold_m_s,
        line=dict(color="#888", dash="dash"),
        annotation_text="threshold",
        annotation_position="bottom right",
    )
    fig.update_layout(
        height=260,
        margin=dict(l=50, r=10, t=40, b=40),
        title="Wrist speed; repetitions shaded",
        xaxis_title="t (s)",
        yaxis_title="m/s",
        showlegend=False,
    )
    return fig


def _static_figures(a: Assessment, truth: Table | None, camera: Table | None) -> list[str]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from estimator.app.plot import comparison_figure

    r = a.result
    wr, el = np.asarray(r.wrist, float), np.asarray(r.elbow, float)
    fig = Figure(figsize=(11, 4.2))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ok = ~np.isnan(wr).any(1)
    ax.plot(wr[ok, 0], wr[ok, 1], wr[ok, 2], color="#1f77b4", alpha=0.3, lw=1)
    picks = [
        int(rep.start + np.argmax(a.measures.grid["speed"][rep.start : rep.stop + 1]))
        for rep in a.measures.repetitions
    ]
    t_grid = a.measures.grid["t"]
    for k in [int(np.argmin(np.abs(np.asarray(r.t) - t_grid[p]))) for p in picks][:6] or [
        int(np.flatnonzero(ok)[0])
    ]:
        pts = np.stack([np.zeros(3), el[k], wr[k]])
        ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", color="#1f77b4", ms=3)
    ax.set_xlabel("x forward (m)"), ax.set_ylabel("y left (m)"), ax.set_zlabel("z up (m)")
    ax.set_title("the arm at each repetition's peak speed")
    ax2 = fig.add_subplot(1, 2, 2)
    g = a.measures.grid
    ax2.plot(g["t"], g["speed"], color="#1f77b4")
    for rep in a.measures.repetitions:
        ax2.axvspan(rep.onset_s, rep.offset_s, color="tab:green", alpha=0.15)
    ax2.axhline(a.measures.threshold_m_s, color="#888", ls="--")
    ax2.set_xlabel("t (s)"), ax2.set_ylabel("wrist speed (m/s)"), ax2.set_title("repetitions shaded")
    fig.tight_layout()
    comp = comparison_figure({a.mode: r}, truth, f"{a.name}: {a.mode}", camera)
    return [_png(fig), _png(comp)]


# ---------------------------------------------------------------- pages


def report_html(a: Assessment, session: Session, interactive: bool | None = None) -> str:
    """The session's report page (module docstring). ``interactive``: plotly figures (default: when
    plotly is installed), else static PNGs."""
    interactive = have_plotly() if interactive is None else interactive
    if interactive and not have_plotly():
        raise SessionError("an interactive report needs plotly: pip install 'armtrack[report]'")
    truth, camera = session.truth, session.camera
    when = a.date.strftime("%Y-%m-%d %H:%M") if a.date else "no date in session.json"
    dur = float(np.asarray(a.result.t)[-1] - np.asarray(a.result.t)[0]) if len(a.result.t) else 0.0
    sections = [
        f"<h1>armtrack report: {html.escape(a.name)}</h1>",
        f"<p>{html.escape(when)} · {dur:.1f} s · mode <b>{a.mode}</b> · {a.measures.count} repetitions"
        + (f" ({a.measures.skipped} not measured: a gap in the estimate)" if a.measures.skipped else "")
        + "</p>",
    ]
    head, rendered = "", ""
    if interactive:
        import plotly.io as pio
        from plotly.offline import get_plotlyjs

        head = f"<script>{get_plotlyjs()}</script>"
        figs = [
            ("arm3d", _arm3d_plotly(a, truth)),
            ("traces", _traces_plotly(a, truth)),
            ("speed", _speed_plotly(a)),
        ]
        divs = {
            key: pio.to_html(f, include_plotlyjs=False, full_html=False, div_id=key, auto_play=False)
            for key, f in figs
        }
        sections += [
            "<h2>The arm in 3D</h2>",
            divs["arm3d"],
            "<h2>Traces</h2>",
            divs["traces"],
            divs["speed"],
        ]
        rendered = (
            "var ids=['arm3d','traces','speed'];"
            "var ok=ids.every(function(i){var d=document.getElementById(i);return d&&d._fullLayout;});"
            "var c=document.createElement('canvas');"
            "var gl=!!(c.getContext('webgl')||c.getContext('experimental-webgl'))"
            "&&!!document.querySelector('#arm3d canvas')"
            "&&document.getElementById('arm3d').innerText.indexOf('WebGL is not supported')<0;"
            "document.body.setAttribute('data-rendered',"
            " ok ? (gl ? 'plotly-3d' : 'plotly-no-webgl') : 'failed');"
        )
    else:
        figs = _static_figures(a, truth, camera)
        sections += ["<h2>The arm and the repetitions</h2>", figs[0], "<h2>Traces</h2>", figs[1]]
    sections += [
        "<h2>Measures per repetition</h2>",
        _measures_html(a),
        "<h2>Data quality</h2>",
        _notes_html(a.quality),
    ]
    st = a.measures.settings
    sections.append(
        "<h2>How the measures are made</h2><ul class='note'>"
        f"<li>The wrist's path is low-passed at {st['cutoff_hz']:g} Hz (zero-phase Butterworth); gaps in "
        f"the estimate up to {st['max_gap_s']:g} s are bridged, longer ones leave their repetition out.</li>"
        "<li>A movement starts and ends where the wrist speed "
        f"(low-passed at {st['segment_cutoff_hz']:g} Hz) "
        f"crosses {a.measures.threshold_m_s:.3f} m/s ({st['fraction']:.0%} of the session's peak, at least "
        f"{st['min_speed']:g} m/s). A repetition leaves the rest position (the lowest place the hand dwells) "
        "and comes back to it: a reach and its return are one repetition.</li>"
        "<li>Smoothness: SPARC (spectral arc length, Balasubramanian et al. 2015) and LDLJ (log "
        "dimensionless jerk); both are negative, closer to zero is smoother. Speed peaks are counted "
        "above the threshold.</li>"
        "<li>Elbow flexion is the angle between upper arm and forearm (0° straight); humeral elevation is "
        "the upper arm's angle from hanging down; the plane of elevation is 0° forward, −90° to the "
        "side.</li>"
        + (
            "<li>Intervals: 95 %, from draws of the RTS smoother's posterior, each draw measured on the "
            "same repetitions; the spread of the draws is placed on the estimate's value.</li>"
            if a.intervals is not None
            else ""
        )
        + "</ul>"
    )
    return _page(f"armtrack report: {a.name}", sections, head, rendered)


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


def progress_html(assessments: list[Assessment], interactive: bool | None = None) -> str:
    """The progress page: each measure's session means over the dates, with intervals and trend."""
    if not assessments:
        raise ValueError("progress needs at least one assessed session")
    interactive = have_plotly() if interactive is None else interactive
    rows = progress_rows(assessments)
    trends = progress_trends(assessments)
    dates = [dt.datetime.fromisoformat(r["date"]) for r in rows]
    sections = [
        f"<h1>armtrack progress: {len(rows)} sessions</h1>",
        f"<p>{dates[0]:%Y-%m-%d} to {dates[-1]:%Y-%m-%d} · mode {assessments[0].mode} · each point is a "
        "session's mean over its repetitions, with its 95 % interval; the dashed line is the trend.</p>",
    ]
    head, rendered = "", ""
    if interactive:
        import plotly.graph_objects as go
        import plotly.io as pio
        from plotly.offline import get_plotlyjs
        from plotly.subplots import make_subplots

        head = f"<script>{get_plotlyjs()}</script>"
        cols = 2
        nrows = math.ceil(len(PROGRESS_MEASURES) / cols)
        fig = make_subplots(
            rows=nrows,
            cols=cols,
            subplot_titles=[f"{n} ({_unit_label(M.MEASURES[n][0]) or '-'})" for n in PROGRESS_MEASURES],
        )
        for k, n in enumerate(PROGRESS_MEASURES):
            scale = 100.0 if M.MEASURES[n][0] == "m" else 1.0
            m = np.array([r[n][0] for r in rows]) * scale
            lo = np.array([r[n][1] for r in rows]) * scale
            hi = np.array([r[n][2] for r in rows]) * scale
            rr, cc = k // cols + 1, k % cols + 1
            fig.add_trace(
                go.Scatter(
                    x=dates,
                    y=m,
                    mode="markers+lines",
                    showlegend=False,
                    error_y=dict(type="data", symmetric=False, array=hi - m, arrayminus=m - lo),
                    line=dict(color="#1f77b4"),
                ),
                row=rr,
                col=cc,
            )
            if np.isfinite(trends[n]):
                d0 = dates[0]
                days = np.array([(d - d0).total_seconds() / 86400 for d in dates])
                ok = np.isfinite(m)
                c = np.polyfit(days[ok], m[ok], 1)
                fig.add_trace(
                    go.Scatter(
                        x=dates,
                        y=np.polyval(c, days),
                        mode="lines",
                        showlegend=False,
                        line=dict(color="#888", dash="dash"),
                    ),
                    row=rr,
                    col=cc,
                )
        fig.update_layout(height=260 * nrows, margin=dict(l=50, r=10, t=60, b=40))
        sections.append(pio.to_html(fig, include_plotlyjs=False, full_html=False, div_id="progress"))
        rendered = (
            "var d=document.getElementById('progress');"
            "document.body.setAttribute('data-rendered', d && d._fullLayout ? 'plotly' : 'failed');"
        )
    else:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        fig = Figure(figsize=(11, 2.4 * math.ceil(len(PROGRESS_MEASURES) / 2)))
        FigureCanvasAgg(fig)
        for k, n in enumerate(PROGRESS_MEASURES):
            ax = fig.add_subplot(math.ceil(len(PROGRESS_MEASURES) / 2), 2, k + 1)
            scale = 100.0 if M.MEASURES[n][0] == "m" else 1.0
            m = np.array([r[n][0] for r in rows]) * scale
            err = np.abs(np.array([[r[n][1] for r in rows], [r[n][2] for r in rows]]) * scale - m)
            ax.errorbar(dates, m, yerr=err, fmt="-o", color="#1f77b4", ms=3)
            ax.set_title(f"{n} ({_unit_label(M.MEASURES[n][0]) or '-'})", fontsize=9)
        fig.autofmt_xdate()
        fig.tight_layout()
        sections.append(_png(fig))
    head_cells = "".join(f"<th>{n}</th>" for n in PROGRESS_MEASURES)
    body = []
    for r in rows:
        cells = "".join(
            f"<td>{_fmt(r[n][0], M.MEASURES[n][0])}<br><small>{_fmt(r[n][1], M.MEASURES[n][0])} – "
            f"{_fmt(r[n][2], M.MEASURES[n][0])}</small></td>"
            for n in PROGRESS_MEASURES
        )
        body.append(
            f"<tr><td>{r['date'][:10]}</td><td>{html.escape(r['session'])}</td>"
            f"<td>{r['repetitions']}</td>{cells}</tr>"
        )
    trend_cells = "".join(f"<td>{_fmt(trends[n], M.MEASURES[n][0])}</td>" for n in PROGRESS_MEASURES)
    sections.append(
        "<h2>Sessions</h2><table class='measures'><thead><tr><th>date</th><th>session</th><th>reps</th>"
        f"{head_cells}</tr></thead><tbody>{''.join(body)}"
        "<tr class='summary'><td colspan=3>trend per week</td>"
        f"{trend_cells}"
        "</tr></tbody></table><p class='note'>Lengths in cm.</p>"
    )
    return _page("armtrack progress", sections, head, rendered)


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
