"""Score an estimate against a lab's truth: joint errors, elbow-flexion error, optional alignment.

``EST.csv`` (any mode's output) and ``truth.csv`` (e.g. from ``armtrack import-mocap``) need not
share a frame or a clock when they come from different systems. ``align``:

- ``"none"``: both are in S on one clock (a simulated or an imported session with virtual sensors);
- ``"rigid"``: the least-squares rotation and translation that carries the estimate's S onto the
  truth's frame (Kabsch over the elbow and wrist points of every frame);
- ``"rigid+lag"``: also a clock offset: a coarse lag from the cross-correlation of the wrist's speed
  (which no rigid motion changes), refined to the least aligned RMSE. ``truth time = estimate time +
  lag_s``.

Errors follow the metrics contract (cm; mean, RMSE, p95, max over the frames with an estimate), plus
the elbow-flexion angle error in degrees, what a clinician reads. Truth flexion is the angle between
the upper arm (shoulder to elbow, with the moving shoulder when ``truth.csv`` has it) and the forearm.
"""

from __future__ import annotations

import math

import numpy as np

from estimator.analysis.metrics import joint_errors
from sensors.mocap.convert import flexion_angle
from sensors.rotations import kabsch
from sensors.session import TRUTH_SCHEMA, Schema, SessionError, Table, read_table

__all__ = ["EST_SCHEMA", "ALIGNMENTS", "evaluate", "evaluate_files", "estimate_lag"]

_POSITIONS = tuple(f"{j}_{a}" for j in ("elbow", "wrist") for a in "xyz")
EST_SCHEMA = Schema(
    "EST.csv",
    ("t", *_POSITIONS),
    (("elbow_flexion",), ("shoulder_x", "shoulder_y", "shoulder_z")),
    nullable=(*_POSITIONS, "elbow_flexion", "shoulder_x", "shoulder_y", "shoulder_z"),
    empty_together=False,
)
ALIGNMENTS = ("none", "rigid", "rigid+lag")


def flexion_deg(shoulder, elbow, wrist) -> np.ndarray:
    return np.degrees(flexion_angle(shoulder, elbow, wrist))


def _interp(tq, t, X):
    return np.stack([np.interp(tq, t, X[:, i], left=np.nan, right=np.nan) for i in range(X.shape[1])], -1)


def _speed(t, X, grid):
    ok = ~np.isnan(X).any(-1)
    Xg = np.stack([np.interp(grid, t[ok], X[ok, i]) for i in range(3)], -1)
    return np.linalg.norm(np.gradient(Xg, grid, axis=0), axis=-1)


def estimate_lag(t_est, wrist_est, t_truth, wrist_truth, max_lag_s: float = 2.0) -> float:
    """Clock offset (s, ``truth time = estimate time + lag``) from the cross-correlation of the
    wrist's speed on the truth's sample grid, with a parabolic peak refinement."""
    dt = float(np.median(np.diff(t_truth)))
    grid = np.arange(t_truth[0], t_truth[-1], dt)
    if np.sum(~np.isnan(wrist_est).any(-1)) < 10 or len(grid) < 20:
        raise SessionError("EST.csv: too few frames with a wrist estimate to find a time offset")
    s_truth = _speed(t_truth, wrist_truth, grid)
    s_est = _speed(t_est, wrist_est, grid)
    a, b = s_truth - s_truth.mean(), s_est - s_est.mean()
    n = len(grid)
    max_k = min(int(round(max_lag_s / dt)), n // 2)
    lags = np.arange(-max_k, max_k + 1)
    score = np.empty(len(lags))
    for i, k in enumerate(lags):  # estimate at grid[j] matches truth at grid[j + k]
        x, y = (b[: n - k], a[k:]) if k >= 0 else (b[-k:], a[: n + k])
        score[i] = np.dot(x, y) / (np.linalg.norm(x) * np.linalg.norm(y) + 1e-12)
    i = int(np.argmax(score))
    frac = 0.0
    if 0 < i < len(lags) - 1:
        den = score[i - 1] - 2 * score[i] + score[i + 1]
        frac = 0.5 * (score[i - 1] - score[i + 1]) / den if den < 0 else 0.0
    return float((lags[i] + frac) * dt)


def _aligned(t, est_elbow, est_wrist, truth: Table, lag: float):
    tt = truth["t"]
    te = _interp(t + lag, tt, truth.stack("elbow_x", "elbow_y", "elbow_z"))
    tw = _interp(t + lag, tt, truth.stack("wrist_x", "wrist_y", "wrist_z"))
    local = np.concatenate([est_elbow, est_wrist])
    world = np.concatenate([te, tw])
    world[np.isnan(local).any(-1)] = np.nan
    R, p, rms = kabsch(local, world)
    if np.isnan(rms):
        raise SessionError("EST.csv: fewer than 3 estimated points overlap the truth in time; cannot align")
    return R, p, float(rms)


def _angle_stats(err: np.ndarray) -> dict:
    ok = ~np.isnan(err)
    if not ok.any():
        return {"frames": 0}
    e = err[ok]
    a = np.abs(e)
    return {
        "frames": int(ok.sum()),
        "mean_abs_deg": float(a.mean()),
        "rmse_deg": float(math.sqrt(np.mean(e**2))),
        "p95_deg": float(np.percentile(a, 95)),
        "max_deg": float(a.max()),
        "bias_deg": float(e.mean()),
    }


def evaluate(est: Table, truth: Table, align: str = "none", max_lag_s: float = 2.0) -> dict:
    """Errors of ``est`` (``EST.csv`` columns) against ``truth`` (``truth.csv`` columns)."""
    if align not in ALIGNMENTS:
        raise SessionError(f"--align {align!r}: expected one of {', '.join(ALIGNMENTS)}")
    t = np.asarray(est["t"], float)
    elbow = est.stack("elbow_x", "elbow_y", "elbow_z")
    wrist = est.stack("wrist_x", "wrist_y", "wrist_z")
    out: dict = {"align": align, "frames": int(len(t))}
    lag = 0.0
    R, p = np.eye(3), np.zeros(3)
    if align == "rigid+lag":
        coarse = estimate_lag(t, wrist, truth["t"], truth.stack("wrist_x", "wrist_y", "wrist_z"), max_lag_s)
        dt = float(np.median(np.diff(truth["t"])))
        cands = coarse + dt * np.linspace(-3, 3, 25)
        rms = [_aligned(t, elbow, wrist, truth, c)[2] for c in cands]
        lag = float(cands[int(np.argmin(rms))])
        out["lag_from_speed_correlation_s"] = coarse
    if align != "none":
        R, p, rms = _aligned(t, elbow, wrist, truth, lag)
        elbow, wrist = elbow @ R.T + p, wrist @ R.T + p
        angle = math.degrees(math.acos(max(-1.0, min(1.0, (np.trace(R) - 1) / 2))))
        out["alignment"] = {
            "R": R.tolist(),
            "t_m": p.tolist(),
            "rotation_deg": angle,
            "lag_s": lag,
            "rms_cm": 100 * rms,
        }
    tq = t + lag
    tt = truth["t"]
    out["elbow"] = joint_errors(tq, elbow, tt, truth.stack("elbow_x", "elbow_y", "elbow_z"))
    out["wrist"] = joint_errors(tq, wrist, tt, truth.stack("wrist_x", "wrist_y", "wrist_z"))
    truth_sh = (
        truth.stack("shoulder_x", "shoulder_y", "shoulder_z")
        if "shoulder_x" in truth
        else np.zeros((len(tt), 3))
    )
    tf = flexion_deg(
        _interp(tq, tt, truth_sh),
        _interp(tq, tt, truth.stack("elbow_x", "elbow_y", "elbow_z")),
        _interp(tq, tt, truth.stack("wrist_x", "wrist_y", "wrist_z")),
    )
    if "elbow_flexion" in est:
        ef = np.asarray(est["elbow_flexion"], float)
    else:
        sh = (
            est.stack("shoulder_x", "shoulder_y", "shoulder_z") @ R.T + p
            if "shoulder_x" in est
            else np.zeros(3) @ R.T + p
        )
        ef = flexion_deg(sh, elbow, wrist)
    ef = np.where(np.isnan(wrist).any(-1), np.nan, ef)  # no wrist, no flexion to score
    out["elbow_flexion"] = _angle_stats(ef - tf)
    return out


def evaluate_files(
    est_path, truth_path, align: str = "none", max_lag_s: float = 2.0, on_bad_rows: str = "error"
) -> dict:
    """:func:`evaluate` on an ``EST.csv`` and a ``truth.csv`` (bad files: a one-line SessionError;
    ``on_bad_rows`` as in :func:`sensors.session.read_table`, what was skipped under
    ``dropped_rows``)."""
    est = read_table(est_path, EST_SCHEMA, on_bad_rows=on_bad_rows)
    truth = read_table(truth_path, TRUTH_SCHEMA, on_bad_rows=on_bad_rows)
    out = evaluate(est, truth, align, max_lag_s)
    dropped = {str(p): t.dropped_summary() for p, t in ((est_path, est), (truth_path, truth)) if t.dropped}
    if dropped:
        out["dropped_rows"] = dropped
    return {"estimate": str(est_path), "truth": str(truth_path), **out}
