"""The comparison plot of ``armtrack replay --plot`` and ``armtrack demo``: what each mode estimated,
how far off it is, and where the camera lost the band.

Layout (``comparison_figure``): columns elbow and wrist; rows x, y, z of the joint in the shoulder
frame S (cm) with the truth in black and each mode in its own colour and line style, the
probabilistic modes' ±2σ band shaded (per axis, from their covariance); then, with truth, the error
|estimate − truth| (cm) per mode; and the elbow flexion angle (deg) of each mode (and the truth's,
when it has ``elbow_flexion_deg``). Frames where the tracker lost the band are shaded grey in every
panel.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from estimator.modes.results import FusionResult
from sensors.session import Table

__all__ = ["plot_comparison", "comparison_figure"]

_STYLES = [
    ("tab:blue", "-"),
    ("tab:orange", "--"),
    ("tab:green", "-."),
    ("tab:red", ":"),
    ("tab:purple", (0, (5, 1, 1, 1))),
    ("tab:brown", (0, (3, 1))),
]


def _lost_spans(camera: Table | None):
    """(start, end) times (s) of runs of camera frames without a tracked band."""
    if camera is None or len(camera) == 0:
        return []
    t = np.asarray(camera["t"], float)
    lost = np.isnan(camera.stack("u", "v")).any(axis=1)
    spans, k = [], 0
    half = 0.5 * float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    while k < len(t):
        if lost[k]:
            j = k
            while j + 1 < len(t) and lost[j + 1]:
                j += 1
            spans.append((t[k] - half, t[j] + half))
            k = j + 1
        else:
            k += 1
    return spans


def _truth_at(truth: Table, joint: str, t: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, truth["t"], truth[f"{joint}_{a}"]) for a in "xyz"], -1)


def comparison_figure(
    results: Mapping[str, FusionResult],
    truth: Table | None,
    title: str = "",
    camera: Table | None = None,
) -> Figure:
    """The comparison figure (see the module docstring); ``camera`` (the session's ``camera.csv``)
    shades the frames where the band was lost."""
    has_truth = truth is not None
    rows = 3 + (1 if has_truth else 0) + 1
    fig = Figure(figsize=(12, 2.2 * rows + 0.8))
    FigureCanvasAgg(fig)  # a Figure of its own with the Agg canvas: no pyplot, no process-wide backend
    axes = fig.subplots(rows, 2, sharex=True, squeeze=False)
    spans = _lost_spans(camera)
    styles = {name: _STYLES[k % len(_STYLES)] for k, name in enumerate(results)}
    for col, joint in enumerate(("elbow", "wrist")):
        for row, axis in enumerate("xyz"):
            ax = axes[row, col]
            if has_truth:
                ax.plot(truth["t"], 100 * truth[f"{joint}_{axis}"], color="k", lw=1.8, label="truth")
            for name, res in results.items():
                colour, ls = styles[name]
                t = np.asarray(res.t)
                x = 100 * np.asarray(getattr(res, joint))[:, row]
                ax.plot(t, x, color=colour, ls=ls, lw=1.1, label=name)
                cov = getattr(res, f"{joint}_cov")
                if cov is not None:
                    s = 100 * np.sqrt(np.maximum(np.asarray(cov)[:, row, row], 0.0))
                    ax.fill_between(t, x - 2 * s, x + 2 * s, color=colour, alpha=0.15, lw=0)
            ax.set_ylabel(f"{joint} {axis} (cm)")
        axes[0, col].set_title(f"{joint.capitalize()} position (shoulder frame, cm)")
    row = 3
    if has_truth:
        for col, joint in enumerate(("elbow", "wrist")):
            ax = axes[row, col]
            for name, res in results.items():
                colour, ls = styles[name]
                t = np.asarray(res.t)
                diff = np.asarray(getattr(res, joint)) - _truth_at(truth, joint, t)
                err = 100 * np.linalg.norm(diff, axis=1)
                ax.plot(t, err, color=colour, ls=ls, lw=1.1, label=name)
            ax.set_ylabel(f"{joint} error (cm)")
            ax.set_ylim(bottom=0)
        row += 1
    ax = axes[row, 0]
    if has_truth and "elbow_flexion_deg" in truth.extra:
        flex = np.asarray([float(v) if v else np.nan for v in truth.extra["elbow_flexion_deg"]])
        ax.plot(truth["t"], flex, color="k", lw=1.8, label="truth")
    for name, res in results.items():
        colour, ls = styles[name]
        flexion = np.degrees(np.asarray(res.flexion))
        ax.plot(np.asarray(res.t), flexion, color=colour, ls=ls, lw=1.1, label=name)
    ax.set_ylabel("elbow flexion (deg)")
    ax.set_title("Elbow flexion angle (0 = straight arm)")
    legend_ax = axes[row, 1]
    legend_ax.axis("off")
    handles, labels = axes[0, 1].get_legend_handles_labels()
    if spans:
        from matplotlib.patches import Patch

        handles.append(Patch(color="0.8", label="band lost by the tracker"))
        labels.append("band lost by the tracker")
    legend_ax.legend(handles, labels, loc="center", fontsize=10, frameon=False)
    for ax in axes.flat:
        if ax is legend_ax:
            continue
        for a, b in spans:
            ax.axvspan(a, b, color="0.8", alpha=0.6, lw=0)
        ax.grid(alpha=0.3)
    for ax in (axes[rows - 1, 0], axes[rows - 2, 1]):  # the lowest panel of each column
        ax.set_xlabel("time (s)")
        ax.xaxis.set_tick_params(labelbottom=True)
    fig.suptitle(title or "Elbow and wrist: estimates against the truth")
    fig.tight_layout()
    return fig


def plot_comparison(
    results: Mapping[str, FusionResult],
    truth: Table | None,
    path: str | Path,
    title: str = "",
    camera: Table | None = None,
) -> Path:
    """Save :func:`comparison_figure` as an image (PNG by the file's suffix)."""
    fig = comparison_figure(results, truth, title, camera)
    path = Path(path)
    fig.savefig(path, dpi=100)
    return path
