"""Segments from markers: rigid clusters, carried landmarks, functional joint centre and hinge axis.

- **Cluster pose** per frame: the least-squares rigid motion (Kabsch / SVD) of the cluster's
  reference marker layout (from the static trial) onto the markers present in that frame, at least
  3. A marker that sits more than ``outlier_m`` off the fit of the others (a swapped or ghost
  marker) is dropped from that frame and counted in :attr:`ClusterFit.rejected`.
- **Calibrated anatomical landmarks**: a landmark marked only in the static trial (an epicondyle, a
  styloid) is fixed in its segment's cluster frame; its coordinates there are measured in the static
  trial and carried through the task trial by the cluster's pose.
- **Functional joint centre** (SCoRE, Ehrig et al. 2006): the point fixed in both clusters' frames,
  ``R_a c_a + p_a = R_b c_b + p_b`` over the frames, by linear least squares; its RMS residual says
  how well the two segments share a ball joint.
- **Functional hinge axis** (SARA, Ehrig et al. 2007): the line fixed in both frames; the direction
  is the near-null vector of the stacked system ``[R_a, -R_b]``.

Each cluster frame is the lab frame translated to the cluster's centroid at the static trial, so a
pose is the cluster's motion since the static trial. Positions in m.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..rotations import kabsch
from .readers import MarkerData, MocapError

__all__ = [
    "ClusterFit",
    "JointCentre",
    "HingeAxis",
    "cluster_reference",
    "fit_cluster",
    "landmarks_in_cluster",
    "joint_centre",
    "hinge_axis",
]


@dataclass
class ClusterFit:
    """Per-frame pose of a marker cluster: ``world = R @ local + p``; NaN where < 3 markers."""

    names: tuple[str, ...]
    local: np.ndarray  # (k, 3) reference layout in the cluster frame
    R: np.ndarray  # (T, 3, 3)
    p: np.ndarray  # (T, 3)
    rms: np.ndarray  # (T,) m
    used: np.ndarray  # (T, k) bool
    rejected: dict[str, int] = field(default_factory=dict)

    @property
    def valid(self) -> np.ndarray:
        return ~np.isnan(self.p).any(-1)

    def to_world(self, point) -> np.ndarray:
        """A point fixed in the cluster frame, in the lab per frame ``(T, 3)``."""
        return np.einsum("tij,j->ti", self.R, np.asarray(point, float)) + self.p

    def to_local(self, world) -> np.ndarray:
        """Lab points ``(T, 3)`` in the cluster frame ``(T, 3)``."""
        return np.einsum("tji,tj->ti", self.R, np.asarray(world, float) - self.p)


def cluster_reference(static: MarkerData, names) -> np.ndarray:
    """The cluster's marker layout ``(k, 3)`` from a static trial: mean positions, centroid removed."""
    xyz = static.take(names)
    seen = ~np.isnan(xyz).any(-1)
    for j, name in enumerate(names):
        if not seen[:, j].any():
            raise MocapError(f"{static.source}: marker {name!r} is never seen in the static trial")
    mean = np.nanmean(xyz, axis=0)
    return mean - mean.mean(0)


def fit_cluster(markers: MarkerData, names, local, outlier_m: float = 0.01) -> ClusterFit:
    """The cluster's pose per frame, dropping at most ``len(names) - 3`` outlier markers per frame."""
    names = tuple(names)
    world = markers.take(names).copy()
    local = np.asarray(local, float)
    rejected = dict.fromkeys(names, 0)
    R, p, rms = kabsch(local, world)
    for _ in range(len(names) - 3):
        fitted = np.einsum("tij,kj->tki", R, local) + p[:, None, :]
        resid = np.linalg.norm(fitted - world, axis=-1)  # NaN where missing
        count = (~np.isnan(world).any(-1)).sum(-1)
        worst = np.nanargmax(np.where(np.isnan(resid), -1.0, resid), axis=-1)
        bad = (np.take_along_axis(np.nan_to_num(resid, nan=0.0), worst[:, None], 1)[:, 0] > outlier_m) & (
            count > 3
        )
        if not bad.any():
            break
        frames = np.flatnonzero(bad)
        world[frames, worst[frames]] = np.nan
        for j, n in enumerate(np.bincount(worst[frames], minlength=len(names))):
            rejected[names[j]] += int(n)
        R[frames], p[frames], rms[frames] = kabsch(local, world[frames])
    used = ~np.isnan(world).any(-1)
    return ClusterFit(names, local, R, p, rms, used, {k: v for k, v in rejected.items() if v})


def landmarks_in_cluster(static: MarkerData, fit: ClusterFit, names) -> dict[str, np.ndarray]:
    """Each landmark's coordinates in the cluster frame: the median over the static trial's frames
    (robust to a marker's reconstruction jumps)."""
    out = {}
    for name in names:
        local = fit.to_local(static[name])
        if np.isnan(local).any(-1).all():
            raise MocapError(
                f"{static.source}: landmark {name!r} is never seen with its cluster in the static trial"
            )
        out[name] = np.nanmedian(local, axis=0)
    return out


# A SCoRE fit's condition number above this: the joint moved too little in too few directions to
# locate its centre well. Measured on UE_ADL (the 44 trials of ADL001-005): one trial alone 19-176
# (the reaching tasks mostly above 60, their centres 13-66 mm from the subject's pooled one, the
# upper arm up to 1.8 cm off), the subject's trials pooled 7-12.
POORLY_DETERMINED_CONDITION = 60.0


@dataclass(frozen=True)
class JointCentre:
    """A ball joint between two clusters: its coordinates in each frame and its residual."""

    local_a: np.ndarray
    local_b: np.ndarray
    rms_m: float  # RMS distance between the two clusters' versions of the centre
    frames: int
    condition: float  # of the stacked system; large: too little motion to locate the centre

    def world(self, a: ClusterFit, b: ClusterFit) -> np.ndarray:
        """The centre per frame (mean of the two clusters' versions), NaN where either is missing."""
        return 0.5 * (a.to_world(self.local_a) + b.to_world(self.local_b))


def _stacked(a: ClusterFit, b: ClusterFit, more=()) -> tuple[np.ndarray, np.ndarray, int]:
    """The stacked SCoRE/SARA system of the pair ``(a, b)`` and of the ``more`` pairs (the same two
    segments in other trials, with the same cluster layouts: pooled functional trials)."""
    blocks, rhs, n = [], [], 0
    for a_, b_ in ((a, b), *more):
        ok = a_.valid & b_.valid
        blocks.append(np.concatenate([a_.R[ok], -b_.R[ok]], axis=2).reshape(-1, 6))
        rhs.append((b_.p[ok] - a_.p[ok]).reshape(-1))
        n += int(ok.sum())
    if n < 10:
        raise MocapError(f"only {n} frames see both clusters; a joint needs at least 10")
    return np.concatenate(blocks), np.concatenate(rhs), n


def joint_centre(a: ClusterFit, b: ClusterFit, min_motion_deg: float = 15.0, more=()) -> JointCentre:
    """SCoRE: the point fixed in both frames. Needs the segments to rotate relative to each other
    (at least ``min_motion_deg``), or the centre is not determined; that raises a MocapError.
    ``more``: the same pair of clusters in other trials (fitted with the same layouts), pooled
    into one fit, as labs find joint centres from several trials."""
    A, rhs, n = _stacked(a, b, more)
    x, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    s = np.linalg.svd(A, compute_uv=False)
    rel = np.concatenate(
        [
            np.einsum("tji,tjk->tik", a_.R[a_.valid & b_.valid], b_.R[a_.valid & b_.valid])
            for a_, b_ in ((a, b), *more)
        ]
    )
    angle = np.degrees(np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    if np.ptp(angle) < min_motion_deg:
        raise MocapError(
            f"the joint turns by {np.ptp(angle):.1f} deg only (at least {min_motion_deg:g} needed) "
            "to locate its centre functionally"
        )
    resid = (A @ x - rhs).reshape(n, 3)
    rms = float(np.sqrt(np.mean(np.sum(resid**2, -1))))
    return JointCentre(x[:3], x[3:], rms, n, float(s[0] / s[-1]))


@dataclass(frozen=True)
class HingeAxis:
    """A hinge between two clusters: a point and a unit direction in each frame."""

    point_a: np.ndarray
    direction_a: np.ndarray
    point_b: np.ndarray
    direction_b: np.ndarray
    rms_m: float
    frames: int


def hinge_axis(a: ClusterFit, b: ClusterFit, more=()) -> HingeAxis:
    """SARA: the axis fixed in both frames (direction: the stacked system's near-null vector);
    ``more`` as in :func:`joint_centre`."""
    A, rhs, n = _stacked(a, b, more)
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    v = Vt[-1]
    x = Vt[:-1].T @ ((U[:, :-1].T @ rhs) / s[:-1])
    resid = (A @ x - rhs).reshape(n, 3)
    da, db = v[:3] / np.linalg.norm(v[:3]), v[3:] / np.linalg.norm(v[3:])
    return HingeAxis(x[:3], da, x[3:], db, float(np.sqrt(np.mean(np.sum(resid**2, -1)))), n)
