"""The report's figures: the arm in 3D, the traces and the wrist speed (plotly), or static PNGs."""

from __future__ import annotations

import base64
import io

import numpy as np

from estimator.app.report.assessment import Assessment
from sensors.session import Table


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return (
        "<img class='figure' alt='figure' src='data:image/png;base64,"
        + base64.b64encode(buf.getvalue()).decode()
        + "'>"
    )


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
