"""The report's and the progress page's HTML (self-contained: they open with no network)."""

from __future__ import annotations

import datetime as dt
import html
import math

import numpy as np

from estimator.analysis import measures as M
from estimator.app.report.assessment import (
    PROGRESS_MEASURES,
    Assessment,
    have_plotly,
    progress_rows,
    progress_trends,
)
from estimator.app.report.figures import _arm3d_plotly, _png, _speed_plotly, _static_figures, _traces_plotly
from sensors.session import Session, SessionError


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


def _posterior_range(cal: dict) -> str:
    """The posterior intervals' coverage on the validation repetitions, lowest to highest."""
    c = [v["posterior_validation"] for v in cal["coverage"].values()]
    return f"{100 * min(c):.0f}–{100 * max(c):.0f} %"


def _measures_html(a: Assessment) -> str:
    names = [n for n in M.MEASURES if np.isfinite(a.measures.column(n)).any()] if a.measures.rows else []
    if not names:
        return "<p>No complete repetition was found (see the segmentation rule below).</p>"
    cal = a.calibration if a.intervals is not None else None

    def trust(n):  # beside each heading: how far its interval can be believed on a real arm
        if cal is None:
            return ""
        c = cal["coverage"].get(n)
        if c is None:
            return "<br><small class='note'>no interval: not held to real arms</small>"
        return f"<br><small class='note'>interval held {100 * c['validation']:.0f} % on real arms</small>"

    head = "".join(
        f"<th title='{html.escape(M.MEASURES[n][1])}'>{LABELS[n]}"
        f"<br><small>{_unit_label(M.MEASURES[n][0])}</small>{trust(n)}</th>"
        for n in names
    )
    body = []
    for k, row in enumerate(a.measures.rows):
        cells = []
        for n in names:
            unit = M.MEASURES[n][0]
            v = _fmt(row[n], unit)
            if a.intervals is not None and np.isfinite(a.intervals[k][n]).all():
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
    ci = ""
    if a.intervals is not None:
        ci = (
            f"; below each value its {100 * cal['level']:g} % interval, widened by what real arms showed the "
            "model leaves out (under each heading: how often it held the truth on the repetitions of "
            "subjects the widening was not chosen on; a measure without one is shown without an interval)"
            if cal is not None
            else "; below each value its 95 % interval (the posterior's own)"
        )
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
            "<li>Intervals: from draws of the RTS smoother's posterior, each draw measured on the "
            "same repetitions; the spread of the draws is placed on the estimate's value. "
            + (
                f"At {100 * a.calibration['level']:g} %, widened on either side by a margin per measure "
                "chosen on real arm motion (motion capture of three subjects, split conformal "
                "calibration) and checked on two others: the posterior alone held the truth on only "
                f"{_posterior_range(a.calibration)} of those repetitions, for it knows only the errors its "
                "model has (not the shoulder's motion, not the forearm leaving its plane).</li>"
                if a.calibration is not None
                else "At 95 %: the posterior's own, which knows only the errors its model has.</li>"
            )
            if a.intervals is not None
            else ""
        )
        + "</ul>"
    )
    return _page(f"armtrack report: {a.name}", sections, head, rendered)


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
