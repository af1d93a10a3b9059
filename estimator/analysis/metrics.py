"""Error metrics against truth (contract schema of ``M.json``) and the ``EST.csv`` writer."""

from __future__ import annotations

import math

import numpy as np

from estimator.modes.results import FusionResult
from sensors.rotations import matrix_to_euler_deg
from sensors.session import Table, write_table

__all__ = ["joint_errors", "compute_metrics", "estimate_table", "write_estimates", "flexion_limit_violations"]


def _interp_positions(t_query: np.ndarray, t: np.ndarray, X: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t_query, t, X[:, i]) for i in range(3)], -1)


def joint_errors(t: np.ndarray, estimate: np.ndarray, truth_t: np.ndarray, truth: np.ndarray) -> dict:
    """Error statistics (cm) of one joint over the rows that have an estimate, with the truth
    linearly interpolated to the estimate times (rows outside the truth's time span are skipped)."""
    ok = ~np.isnan(estimate).any(axis=1) & (t >= truth_t[0]) & (t <= truth_t[-1])
    if not ok.any():
        return {"frames": 0}
    diff = estimate[ok] - _interp_positions(t[ok], truth_t, truth)
    err = np.linalg.norm(diff, axis=1) * 100.0
    return {
        "frames": int(ok.sum()),
        "mean_cm": float(err.mean()),
        "rmse_cm": float(math.sqrt(np.mean(err**2))),
        "p95_cm": float(np.percentile(err, 95)),
        "max_cm": float(err.max()),
        "rmse_xyz_cm": [float(x) for x in np.sqrt(np.mean((diff * 100.0) ** 2, axis=0))],
    }


def flexion_limit_violations(
    flexion: np.ndarray, limits_rad: tuple[float, float], tol_deg: float = 1e-6
) -> int:
    """Number of estimates whose elbow flexion lies outside the subject's limits."""
    f = np.degrees(flexion[~np.isnan(flexion)])
    lo, hi = np.degrees(limits_rad[0]), np.degrees(limits_rad[1])
    return int(((f < lo - tol_deg) | (f > hi + tol_deg)).sum())


def compute_metrics(
    mode: str,
    result: FusionResult,
    truth: Table | None,
    flexion_limits: tuple[float, float],
    runtime_s: float,
) -> dict:
    """The contract's metrics object for one mode on one session."""
    t = np.asarray(result.t, float)
    wrist = np.asarray(result.wrist, float)
    out = {
        "mode": mode,
        "frames": int(len(t)),
        "frames_with_wrist": int((~np.isnan(wrist).any(axis=1)).sum()),
        "runtime_s": float(runtime_s),
    }
    if truth is not None:
        tt = truth["t"]
        out["elbow"] = joint_errors(
            t, np.asarray(result.elbow, float), tt, truth.stack("elbow_x", "elbow_y", "elbow_z")
        )
        out["wrist"] = joint_errors(t, wrist, tt, truth.stack("wrist_x", "wrist_y", "wrist_z"))
        if result.shoulder is not None and all(f"shoulder_{a}" in truth for a in "xyz"):
            out["shoulder"] = joint_errors(
                t,
                np.asarray(result.shoulder, float),
                tt,
                truth.stack("shoulder_x", "shoulder_y", "shoulder_z"),
            )
    out["flexion_limit_violations"] = flexion_limit_violations(
        np.asarray(result.flexion, float), flexion_limits
    )
    out.update(result.diagnostics)
    return out


def estimate_table(result: FusionResult, probabilistic: bool) -> Table:
    """The contract's ``EST.csv`` columns (positions in m, angles in degrees)."""
    elbow = np.asarray(result.elbow, float)
    wrist = np.asarray(result.wrist, float)
    rpy = matrix_to_euler_deg(np.asarray(result.R, float))  # one compiled program
    data = {"t": np.asarray(result.t, float)}
    data.update({f"elbow_{a}": elbow[:, i] for i, a in enumerate("xyz")})
    data.update({f"wrist_{a}": wrist[:, i] for i, a in enumerate("xyz")})
    data.update({"roll": rpy[:, 0], "pitch": rpy[:, 1], "yaw": rpy[:, 2]})
    data["elbow_flexion"] = np.degrees(np.asarray(result.flexion, float))
    if probabilistic:
        data["wrist_std"] = np.asarray(result.wrist_std, float)
        data["elbow_std"] = np.asarray(result.elbow_std, float)
    if result.shoulder is not None:
        shoulder = np.asarray(result.shoulder, float)
        data.update({f"shoulder_{a}": shoulder[:, i] for i, a in enumerate("xyz")})
    if np.asarray(result.elbow).dtype == np.float32:  # written as float32 (0.3, not 0.30000001192092896)
        t32 = np.asarray(result.t).dtype == np.float32
        data = {k: v if (k == "t" and not t32) else v.astype(np.float32) for k, v in data.items()}
    return Table(data)


def write_estimates(path, result: FusionResult, probabilistic: bool) -> None:
    write_table(path, estimate_table(result, probabilistic))
