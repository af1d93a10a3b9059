"""Numerical invariants of a fusion result, for hostile sessions (issue 17, part 4).

:func:`problems` lists what is wrong with a replay: an estimate that is not finite where the IMU
covers the frame, a flexion outside the subject's limits, a position covariance that is not finite,
not symmetric or not positive semi-definite. :func:`state_covariance_problems` checks a filter's
full state covariance at every event (symmetric, positive definite, finite). The property test
(``tests/estimator/analysis/test_robustness.py``) and ``examples/robustness.py`` run them over
:func:`sensors.simulate.hostile_session` sessions.
"""

from __future__ import annotations

import numpy as np

__all__ = ["problems", "state_covariance_problems", "replay_hostile", "FLEXION_SLACK_RAD"]

FLEXION_SLACK_RAD = 1e-6  # float32 rounding of a limit that is held exactly


def _psd_problems(name: str, C: np.ndarray, rows: np.ndarray, strict: bool) -> list[str]:
    out = []
    C = C[rows]
    if not C.size:
        return out
    if not np.isfinite(C).all():
        return [f"{name}: not finite at {int((~np.isfinite(C)).any(axis=(1, 2)).sum())} rows"]
    scale = np.maximum(np.abs(C).max(axis=(1, 2)), np.finfo(float).tiny)
    asym = np.abs(C - np.swapaxes(C, 1, 2)).max(axis=(1, 2)) / scale
    if (asym > 1e-5).any():
        out.append(f"{name}: not symmetric (relative {asym.max():.1e})")
    eig = np.linalg.eigvalsh(0.5 * (C + np.swapaxes(C, 1, 2)))
    low = eig.min(axis=1) / scale
    # semi-definite: rounding may take a zero eigenvalue a little below 0
    if (low <= 0.0 if strict else low < -1e-5).any():
        k = int(np.argmin(low))
        out.append(
            f"{name}: not positive {'definite' if strict else 'semi-definite'} (row {k}: {low[k]:.1e})"
        )
    return out


def problems(session, replay) -> list[str]:
    """What breaks the invariants in ``replay`` (a :class:`estimator.replay.Replay` of
    ``session``); empty when nothing does. Rows outside the IMU's span carry no estimate by
    design and are not checked."""
    r = replay.result
    out = []
    t = np.asarray(r.t, float)
    imu_t = np.asarray(session.imu["t"], float)
    slack = float(np.median(np.diff(imu_t))) if len(imu_t) > 1 else 0.0
    inside = (t >= imu_t[0] - slack) & (t <= imu_t[-1] + slack)
    for name in ("elbow", "wrist", "flexion", "R"):
        a = np.asarray(getattr(r, name), float)
        bad = ~np.isfinite(a.reshape(len(t), -1)).all(axis=1) & inside
        if bad.any():
            out.append(f"{name}: not finite at {int(bad.sum())} of {int(inside.sum())} frames")
    g = session.geometry
    flex = np.asarray(r.flexion, float)[inside]
    lo, hi = float(g.flexion_min) - FLEXION_SLACK_RAD, float(g.flexion_max) + FLEXION_SLACK_RAD
    outside = np.isfinite(flex) & ((flex < lo) | (flex > hi))
    if outside.any():
        worst = np.degrees(flex[outside]).max()
        out.append(f"flexion: {int(outside.sum())} frames outside the limits (to {worst:.2f} deg)")
    for name in ("elbow_cov", "wrist_cov"):
        C = getattr(r, name)
        if C is not None:
            out += _psd_problems(name, np.asarray(C, float), inside, strict=False)
    return out


def state_covariance_problems(covariances) -> list[str]:
    """The filter's state covariances ``(events, n, n)``: finite, symmetric, positive definite."""
    C = np.asarray(covariances, float)
    return _psd_problems("state covariance", C, np.ones(len(C), bool), strict=True)


def replay_hostile(
    seeds,
    mode: str = "ekf",
    seconds: float = 1.0,
    still_seconds: float = 60.0,
    chunk_size: int = 64,
    dtype=None,
):
    """:func:`sensors.simulate.hostile_session` for each seed, replayed with ``mode`` by
    :func:`estimator.many.replay_many` in groups of one padded length (one compiled program per
    group, vectorised for the filter modes). Returns ``(sessions, replays)`` in seed order."""
    import collections

    from estimator.core.kalman import bucket_length
    from estimator.many import replay_many
    from sensors.simulate import hostile_session

    sessions = [hostile_session(int(k), seconds=seconds, still_seconds=still_seconds) for k in seeds]
    groups = collections.defaultdict(list)
    for k, s in enumerate(sessions):
        groups[bucket_length(len(s.imu) + len(s.camera) + 1)].append(k)
    replays = [None] * len(sessions)
    for _, idx in sorted(groups.items()):
        fused = replay_many([sessions[k] for k in idx], mode, dtype=dtype, chunk_size=chunk_size)
        for k, (r,) in zip(idx, fused, strict=True):
            replays[k] = r
    return sessions, replays
