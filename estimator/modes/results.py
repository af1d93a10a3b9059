"""The named result every fusion mode returns."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

__all__ = ["FusionResult"]


class FusionResult(eqx.Module):
    """Estimates at the camera frame times ``t`` (s), in the shoulder frame S (m). A mode's
    ``run`` counts ``t`` on its inputs' clock, from :func:`estimator.fusion.inputs.time_origin` (the
    session's first IMU sample); :func:`estimator.replay.replay` reports the session's own times.

    Rows without an estimate hold NaN (empty cells in ``EST.csv``). ``flexion`` is in rad;
    ``elbow_std``/``wrist_std`` (m, root of the trace of the position covariance) and the
    covariances themselves, ``elbow_cov``/``wrist_cov`` (m²), are None for deterministic
    modes. ``diagnostics`` holds per-mode counts (e.g. the geometric cases). ``shoulder`` (m, S) is
    the estimated shoulder joint of a free-shoulder mode, None where the shoulder is fixed at the
    origin.
    """

    t: Float[Array, " m"]
    elbow: Float[Array, "m 3"]
    wrist: Float[Array, "m 3"]
    R: Float[Array, "m 3 3"]
    flexion: Float[Array, " m"]
    elbow_std: Float[Array, " m"] | None = None
    wrist_std: Float[Array, " m"] | None = None
    elbow_cov: Float[Array, "m 3 3"] | None = None
    wrist_cov: Float[Array, "m 3 3"] | None = None
    diagnostics: dict = eqx.field(static=True, default_factory=dict)
    shoulder: Float[Array, "m 3"] | None = None  # the shoulder joint (free-shoulder modes; else None)
    shoulder_cov: Float[Array, "m 3 3"] | None = None  # its covariance (m²)

    def without_rows(self, rows, **diagnostics) -> FusionResult:
        """The same result with the estimates of ``rows`` (a boolean mask) set to NaN ("no
        estimate"), and ``diagnostics`` added."""
        rows = np.asarray(rows, bool)

        def blank(x):
            if x is None:
                return None
            x = np.array(x, dtype=float, copy=True)
            x[rows] = np.nan
            return x

        fields = (
            "elbow",
            "wrist",
            "R",
            "flexion",
            "elbow_std",
            "wrist_std",
            "elbow_cov",
            "wrist_cov",
            "shoulder",
            "shoulder_cov",
        )
        return dataclasses.replace(
            self,
            **{f: blank(getattr(self, f)) for f in fields},
            diagnostics={**self.diagnostics, **diagnostics},
        )
