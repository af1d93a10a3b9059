"""The hand's cover of the band, fitted on tracked videos with the band's true pixel.

A tracker reports the centroid of what it sees of the band. Where the forearm points towards the
camera the hand's image lies over the band's distal side, and that centroid moves towards the
elbow's image (:func:`models.arm.hand_cover_shift`). On sessions whose ``truth_camera.csv`` gives
the band's true pixel (``import-mocap --video``, ``simulate``), tracked by ``armtrack track``,
:func:`fit_hand_cover` finds the shift's size at the nodes of :data:`models.arm.HAND_COVER_SHAPE`
by least squares on the pixels: the tracked pixel minus the true one against the model's pixel
shift, per frame. ``examples/fit_hand_cover.py`` fits :data:`models.arm.TRACKED_HAND_COVER_M` (the
largest) and the shape this way on the tuning subjects' rendered trials.

Frames: S (m); pixels raw (distorted), as camera.csv's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from models.arm import HAND_COVER_SHAPE, forearm_view, hand_cover_shift
from models.camera import camera_center, project
from sensors.session import Session, Table

__all__ = ["HandCoverSamples", "HandCoverFit", "hand_cover_samples", "fit_hand_cover"]

_STEP_M = 0.01  # the size of the unit shifts whose pixels the fit combines (m)
_SIN_BINS = (0.0, 0.1, 0.17, 0.25, 0.4, 0.55, 0.7, 0.85, 1.0)


@dataclass(frozen=True)
class HandCoverSamples:
    """Per frame with a tracked pixel and the band in view (at least half of it uncovered):
    ``residual`` ``(n, 2)`` (px) the tracked pixel minus the band's true one, ``basis``
    ``(n, 2, k)`` (px per m) the model's pixel shift per m of each interior node of the shape,
    ``sin_a`` ``(n,)`` and ``toward`` ``(n,)`` (whether the forearm points towards the camera)."""

    residual: np.ndarray
    basis: np.ndarray
    sin_a: np.ndarray
    toward: np.ndarray


@dataclass(frozen=True)
class HandCoverFit:
    """``cover_m``: the largest shift (m); ``shape``: nodes ``(sin a, share)`` as
    :data:`models.arm.HAND_COVER_SHAPE`; ``frames``, ``sessions``: how many were fitted on
    (``dropped``: frames left out as outliers, the head or a hand over the band); ``bias_before_px``
    and ``bias_after_px``: the tracked pixels' mean distance from the true ones without and with the
    model, on the frames fitted; ``bins``: per range of ``sin a`` the frames, the mean shift
    measured along the model's direction and the model's (px)."""

    cover_m: float
    shape: tuple
    frames: int
    sessions: int
    dropped: int
    bias_before_px: float
    bias_after_px: float
    bins: tuple

    def spec(self) -> dict:
        return {"hand_cover_m": round(self.cover_m, 5), "shape": [list(self.shape[0]), list(self.shape[1])]}


def _interior(shape) -> range:
    return range(1, len(shape[1]) - 1)


def hand_cover_samples(session: Session, tracked: Table, truth_camera: Table, shape=HAND_COVER_SHAPE):
    """:class:`HandCoverSamples` of one session: its ``truth.csv`` joints (m, S) at the camera
    frames, its camera, the tracker's ``tracked`` table and ``truth_camera`` (the band's true pixel,
    ``visible`` and ``band_fraction``)."""
    truth = session.truth
    if truth is None:
        raise ValueError(f"{session.path}: no truth.csv to fit the hand's cover on")
    cam = session.camera_model
    t = np.asarray(truth_camera["t"], float)
    tt = np.asarray(truth["t"], float)
    joint = lambda name: np.stack(  # noqa: E731
        [np.interp(t, tt, np.asarray(truth[f"{name}_{a}"], float)) for a in "xyz"], 1
    )
    elbow, wrist = joint("elbow"), joint("wrist")
    true_px = truth_camera.stack("u", "v")
    extra = truth_camera.extra
    fraction = np.array([float(x) for x in extra.get("band_fraction", ["1"] * len(t))])
    visible = np.array([x == "1" for x in extra.get("visible", ["1"] * len(t))])
    residual = tracked.stack("u", "v") - true_px
    keep = visible & (fraction >= 0.5) & np.isfinite(residual).all(1)
    elbow, wrist = elbow[keep], wrist[keep]
    centre = np.asarray(camera_center(cam))
    columns = []
    for j in _interior(shape):
        hat = (shape[0], tuple(1.0 if i == j else 0.0 for i in range(len(shape[1]))))
        shifted = wrist + np.asarray(hand_cover_shift(elbow, wrist, centre, _STEP_M, hat))
        columns.append((np.asarray(project(cam, shifted)) - np.asarray(project(cam, wrist))) / _STEP_M)
    c, sin_a, _ = forearm_view(elbow, wrist, centre, xp=np)
    return HandCoverSamples(residual[keep], np.stack(columns, -1), sin_a[:, 0], c[:, 0] > 0)


def fit_hand_cover(samples: list[HandCoverSamples], shape=HAND_COVER_SHAPE, outlier_px: float = 3.0):
    """:class:`HandCoverFit` over the sessions' samples pooled: the shift at the shape's interior
    nodes by least squares on the pixels, refitted without the frames whose residual stays more
    than ``outlier_px`` from the model."""
    if not samples:
        raise ValueError("no sessions to fit the hand's cover on")
    res = np.concatenate([s.residual for s in samples])
    basis = np.concatenate([s.basis for s in samples])
    sin_a = np.concatenate([s.sin_a for s in samples])
    if len(res) < 10:
        raise ValueError(f"{len(res)} frames with a tracked pixel: too few to fit the hand's cover")
    A = basis.reshape(-1, basis.shape[-1])  # (2n, k)
    b = res.reshape(-1)
    keep = np.ones(len(res), bool)
    for _ in range(2):
        rows = np.repeat(keep, 2)
        values, *_ = np.linalg.lstsq(A[rows], b[rows], rcond=None)
        after = np.linalg.norm(res - basis @ values, axis=1)
        keep = after <= outlier_px
    peak = float(values.max())
    if not peak > 0:
        raise ValueError(
            f"the tracked pixels show no shift towards the elbow (largest {100 * peak:.2f} cm): "
            "no hand's cover to fit"
        )
    interior = _interior(shape)
    share = list(shape[1])
    for j, v in zip(interior, values, strict=True):
        share[j] = round(float(v) / peak, 3)
    model = basis @ values
    bins = []
    for lo, hi in zip(_SIN_BINS[:-1], _SIN_BINS[1:], strict=True):
        m = keep & (sin_a >= lo) & (sin_a < hi)
        if not m.any():
            continue
        norm = np.linalg.norm(model[m], axis=1, keepdims=True)
        d = np.where(norm > 1e-9, model[m] / np.maximum(norm, 1e-9), 0.0)
        bins.append((lo, hi, int(m.sum()), float((res[m] * d).sum(1).mean()), float(norm.mean())))
    return HandCoverFit(
        cover_m=peak,
        shape=(tuple(shape[0]), tuple(share)),
        frames=int(keep.sum()),
        sessions=len(samples),
        dropped=int((~keep).sum()),
        bias_before_px=float(np.linalg.norm(res[keep], axis=1).mean()),
        bias_after_px=float(np.linalg.norm(res[keep] - model[keep], axis=1).mean()),
        bins=tuple(bins),
    )
