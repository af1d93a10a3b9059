"""The shoulder joint's motion with the humerus, fitted on sessions with a moving-shoulder truth.

The shoulder girdle lifts and comes forward as the arm rises or crosses the body. On motion capture
(``truth.csv``'s ``shoulder_x,shoulder_y,shoulder_z``, the glenohumeral centre in S) that motion is
close to linear in the humerus direction ``u = R_SM [1, 0, 0]`` the IMU gives:
``shoulder ≈ A (u - u0)``, ``u0`` the direction at the session's first IMU sample, where an imported
trial's S has its origin (:mod:`models.arm`). :func:`fit_shoulder_rhythm` finds ``A`` (3x3, m) by
least squares over every IMU sample of the sessions, pooled; :func:`elbow_errors` says what it does
to the IMU-alone elbow. ``examples/tune_real_arms.py`` fits the library's
:data:`estimator.fusion.inputs.SHOULDER_RHYTHM` this way on the tuning subjects.

Frames: S (m), x forward, y towards the other shoulder, z up (import-mocap's; a left arm mirrored).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimator.fusion.inputs import imu_rotations, setup_parts
from models.arm import ShoulderRhythm
from sensors.session import Session

__all__ = ["RhythmFit", "fit_shoulder_rhythm", "elbow_errors", "humerus_and_truth"]


@dataclass(frozen=True)
class RhythmFit:
    """``matrix`` (3x3, m, rows S's x, y, z): the joint at ``matrix (u - u0)``; ``rms_before_cm`` and
    ``rms_after_cm``: the joint's RMS distance from where the model puts it (fixed; moving), over
    the samples fitted on; ``samples``, ``sessions``: how many; ``lower``, ``upper``: the range of
    each direction component over the samples (the rhythm holds a direction to it)."""

    matrix: tuple
    lower: tuple
    upper: tuple
    rms_before_cm: float
    rms_after_cm: float
    samples: int
    sessions: int

    def spec(self) -> dict:
        """As :data:`models.arm.REAL_ARM_RHYTHM` (a mode's ``shoulder_rhythm`` takes it)."""
        matrix = [list(r) for r in self.matrix]
        return {"matrix": matrix, "lower": list(self.lower), "upper": list(self.upper)}


def humerus_and_truth(session: Session) -> dict:
    """Per IMU sample within the truth's time span: the humerus direction ``u`` (S, the IMU's, with
    the session's set-up applied), the truth's shoulder and elbow (m, S) and the IMU-alone elbow
    (fixed joint, m). Raises ValueError when the truth has no moving shoulder."""
    truth = session.truth
    if truth is None or not truth.has("shoulder_x", "shoulder_y", "shoulder_z"):
        raise ValueError(f"{session.path}: truth.csv has no shoulder_x,shoulder_y,shoulder_z to fit on")
    geometry, mount, time_offset, _ = setup_parts(session)
    R = imu_rotations(session, np.float64) @ mount.T
    t = np.asarray(session.imu["t"], float)
    tt = np.asarray(truth["t"], float)
    keep = (t >= tt[0]) & (t <= tt[-1])
    if not keep.any():
        raise ValueError(f"{session.path}: the IMU and truth.csv do not overlap in time")

    def at(name):
        return np.stack([np.interp(t[keep], tt, np.asarray(truth[f"{name}_{a}"], float)) for a in "xyz"], 1)

    u = R[:, :, 0]
    return {
        "u": u[keep],
        "u0": u[0],
        "shoulder": at("shoulder"),
        "elbow": at("elbow"),
        "imu_elbow": float(geometry.upper_arm_length) * u[keep],
    }


def fit_shoulder_rhythm(sessions) -> RhythmFit:
    """``A`` by least squares of the truth's shoulder on ``u - u0`` over every session's samples
    (each session weighs by its samples)."""
    parts = [humerus_and_truth(s) for s in sessions]
    if not parts:
        raise ValueError("fit_shoulder_rhythm: no sessions")
    X = np.concatenate([p["u"] - p["u0"] for p in parts])
    Y = np.concatenate([p["shoulder"] for p in parts])
    A_T, *_ = np.linalg.lstsq(X, Y, rcond=None)
    after = Y - X @ A_T
    U = np.concatenate([p["u"] for p in parts])
    return RhythmFit(
        tuple(tuple(round(float(v), 4) for v in row) for row in A_T.T),
        tuple(round(float(v), 2) for v in U.min(0)),
        tuple(round(float(v), 2) for v in U.max(0)),
        100.0 * float(np.sqrt(np.mean(np.sum(Y**2, 1)))),
        100.0 * float(np.sqrt(np.mean(np.sum(after**2, 1)))),
        len(X),
        len(parts),
    )


def elbow_errors(session: Session, spec: dict | None = None) -> float:
    """The IMU-alone elbow's mean error (cm) on a session: fixed joint (``spec`` None) or moving
    by ``spec`` (``{"matrix", "lower", "upper"}``, :class:`models.arm.ShoulderRhythm`'s)."""
    p = humerus_and_truth(session)
    elbow = p["imu_elbow"]
    if spec is not None:
        rhythm = ShoulderRhythm(
            np.asarray(spec["matrix"], float), p["u0"], np.asarray(spec["lower"]), np.asarray(spec["upper"])
        )
        elbow = elbow + np.asarray(rhythm.displacement(p["u"]))
    return 100.0 * float(np.mean(np.linalg.norm(elbow - p["elbow"], axis=1)))
