"""The paper's Fig. 11 layout: x, y, z of the elbow and the wrist over time, estimates vs truth."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from sensors.session import Table

from ..results import FusionResult

__all__ = ["plot_comparison"]


def plot_comparison(
    results: Mapping[str, FusionResult], truth: Table | None, path: str | Path, title: str = ""
) -> Path:
    """Save a 3x2 grid (rows x, y, z; columns elbow, wrist) in cm, one line per mode plus truth."""
    # a Figure of its own with the Agg canvas: no pyplot, no process-wide backend
    fig = Figure(figsize=(11, 7.5))
    FigureCanvasAgg(fig)
    axes = fig.subplots(3, 2, sharex=True)
    for col, joint in enumerate(("elbow", "wrist")):
        for row, axis in enumerate("xyz"):
            ax = axes[row, col]
            if truth is not None:
                ax.plot(truth["t"], 100 * truth[f"{joint}_{axis}"], color="k", lw=1.6, label="truth")
            for name, res in results.items():
                ax.plot(np.asarray(res.t), 100 * np.asarray(getattr(res, joint))[:, row], lw=1.0, label=name)
            ax.set_ylabel(f"{joint} {axis} (cm)")
            ax.grid(alpha=0.3)
        axes[2, col].set_xlabel("time (s)")
    axes[0, 0].legend(loc="best", fontsize=8)
    fig.suptitle(title or "armtrack: estimates vs truth (shoulder frame S)")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=110)
    return path
