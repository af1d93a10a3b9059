"""A lab's marker trial as armtrack truth: joints in the shoulder frame S, segment lengths, report.

The shoulder frame **S** of an imported trial: origin at the glenohumeral centre in the trial's first
frame (the joint moves afterwards: ``truth.csv``'s ``shoulder_*`` columns), z up (the lab's
vertical), y horizontal towards the other shoulder, x = forward. A left arm is mirrored into the
right-arm convention (x forward, y towards the other shoulder, z up is a left-handed triple for it):
every position is reflected, rotations stay proper, and ``mirrored: true`` is said in the report.

Joints: elbow = midpoint of the epicondyles, wrist = midpoint of the styloids, both carried from the
static trial by their segment's cluster (upper arm, forearm); glenohumeral centre = the functional
joint centre of the acromion and upper-arm clusters (SCoRE). With ``elbow_centre="functional"`` the
elbow is instead the point of the functional flexion axis (SARA) nearest the epicondyles' midpoint,
found in the upper-arm and in the forearm cluster frames and averaged: a point that both segments
hold, so the forearm's length |elbow - wrist| no longer follows the upper-arm cluster's sliding.
Which markers form which cluster and landmark is a :class:`MarkerMap`; the default is the UE_ADL
marker set (``RSHO1-4`` acromion, ``RUAR1-4`` upper arm, ``RLAR1-4`` forearm, ``RLEP``/``RMEP``,
``RSPR``/``RSPU``; ``L`` for the left).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np

from models.arm import ArmGeometry
from models.arm import arc_distance as _model_arc_distance

from ..session import Table, read_json
from .readers import MarkerData, MocapError, read_markers
from .segments import (
    ClusterFit,
    HingeAxis,
    JointCentre,
    cluster_reference,
    fit_cluster,
    hinge_axis,
    joint_centre,
    landmarks_in_cluster,
)

_arc_distance = jax.jit(_model_arc_distance)

__all__ = [
    "MarkerMap",
    "UE_ADL_MAP",
    "MocapTrial",
    "import_trial",
    "shoulder_axes",
    "arc_distance",
    "flexion_angle",
]

CLUSTERS = ("acromion", "upper_arm", "forearm", "other_acromion")
LANDMARKS = {  # landmark -> the cluster that carries it
    "lateral_epicondyle": "upper_arm",
    "medial_epicondyle": "upper_arm",
    "radial_styloid": "forearm",
    "ulnar_styloid": "forearm",
}
_UP = {"x": 0, "y": 1, "z": 2}
ELBOW_CENTRES = ("epicondyles", "functional")


@dataclass(frozen=True)
class MarkerMap:
    """Marker names per cluster and landmark. ``{S}`` stands for the side's letter (R or L) and
    ``{O}`` for the other side's, so one map serves both arms."""

    clusters: dict[str, tuple[str, ...]]
    landmarks: dict[str, str]

    def names(self, side: str) -> tuple[dict[str, tuple[str, ...]], dict[str, str]]:
        other = {"R": "L", "L": "R"}[side]
        sub = lambda n: n.replace("{S}", side).replace("{O}", other)  # noqa: E731
        return (
            {k: tuple(sub(n) for n in v) for k, v in self.clusters.items()},
            {k: sub(v) for k, v in self.landmarks.items()},
        )

    @classmethod
    def from_json(cls, path: str | os.PathLike) -> MarkerMap:
        """A map file: ``{"clusters": {"acromion": [...], "upper_arm": [...], "forearm": [...],
        "other_acromion": [...]}, "landmarks": {"lateral_epicondyle": "RLEP", ...}}``; clusters and
        landmarks left out keep the UE_ADL default."""
        path = Path(path)
        obj = read_json(path)
        if not isinstance(obj, dict):
            raise MocapError(f"{path}: expected a JSON object with 'clusters' and 'landmarks'")
        unknown = set(obj) - {"clusters", "landmarks"}
        if unknown:
            raise MocapError(
                f"{path}: unknown field(s) {', '.join(sorted(unknown))}; expected clusters, landmarks"
            )
        clusters = dict(UE_ADL_MAP.clusters)
        for key, names in obj.get("clusters", {}).items():
            if key not in CLUSTERS:
                raise MocapError(
                    f"{path}: field 'clusters.{key}': unknown cluster; expected one of {', '.join(CLUSTERS)}"
                )
            if not (isinstance(names, list) and len(names) >= 3 and all(isinstance(n, str) for n in names)):
                raise MocapError(
                    f"{path}: field 'clusters.{key}': expected a list of at least 3 marker names"
                )
            clusters[key] = tuple(names)
        landmarks = dict(UE_ADL_MAP.landmarks)
        for key, name in obj.get("landmarks", {}).items():
            if key not in LANDMARKS:
                raise MocapError(
                    f"{path}: field 'landmarks.{key}': unknown landmark; "
                    f"expected one of {', '.join(LANDMARKS)}"
                )
            if not isinstance(name, str):
                raise MocapError(f"{path}: field 'landmarks.{key}': expected a marker name")
            landmarks[key] = name
        return cls(clusters, landmarks)


UE_ADL_MAP = MarkerMap(
    clusters={
        "acromion": tuple(f"{{S}}SHO{i}" for i in range(1, 5)),
        "upper_arm": tuple(f"{{S}}UAR{i}" for i in range(1, 5)),
        "forearm": tuple(f"{{S}}LAR{i}" for i in range(1, 5)),
        "other_acromion": tuple(f"{{O}}SHO{i}" for i in range(1, 5)),
    },
    landmarks={
        "lateral_epicondyle": "{S}LEP",
        "medial_epicondyle": "{S}MEP",
        "radial_styloid": "{S}SPR",
        "ulnar_styloid": "{S}SPU",
    },
)


def shoulder_axes(
    markers: MarkerData, clusters: dict, side: str, up: str = "z", frames: int = 10
) -> np.ndarray:
    """Rows: S's x, y, z axes in lab coordinates (a reflection for a left arm). y points
    horizontally from this shoulder's acromion cluster to the other's, over the first valid frames."""
    if up not in _UP:
        raise MocapError(f"up axis {up!r}: expected x, y or z")
    z = np.eye(3)[_UP[up]]
    here = np.nanmean(markers.take(clusters["acromion"]), axis=1)
    there = np.nanmean(markers.take(clusters["other_acromion"]), axis=1)
    d = there - here
    ok = ~np.isnan(d).any(-1)
    if not ok.any():
        raise MocapError(
            f"{markers.source}: no frame sees both acromion clusters "
            f"({clusters['acromion'][0]}..., {clusters['other_acromion'][0]}...) to find the other shoulder"
        )
    d = d[ok][:frames].mean(0)
    y = d - (d @ z) * z
    if np.linalg.norm(y) < 0.05:
        raise MocapError(f"{markers.source}: the shoulders are less than 5 cm apart horizontally; check --up")
    y /= np.linalg.norm(y)
    x = np.cross(y, z) if side == "R" else np.cross(z, y)
    return np.stack([x, y, z])


@dataclass
class MocapTrial:
    """One imported trial in S. Positions ``(T, 3)`` in m, NaN where a joint cannot be made."""

    t: np.ndarray
    shoulder: np.ndarray
    elbow: np.ndarray
    wrist: np.ndarray
    side: str
    fits: dict[str, ClusterFit]  # in S
    landmarks_local: dict[str, np.ndarray]  # landmark -> coordinates in its cluster frame
    glenohumeral: JointCentre
    elbow_axis: HingeAxis  # functional (SARA), upper arm -> forearm
    report: dict = field(default_factory=dict)
    elbow_local: np.ndarray | None = None  # the elbow centre in the upper-arm cluster frame

    @property
    def valid(self) -> np.ndarray:
        return ~(np.isnan(self.shoulder) | np.isnan(self.elbow) | np.isnan(self.wrist)).any(-1)

    def truth_table(self) -> Table:
        """``truth.csv``: the contract's columns plus ``shoulder_x,y,z``, rows where all joints exist."""
        ok = self.valid
        cols = {"t": self.t[ok]}
        for joint, X in (("elbow", self.elbow), ("wrist", self.wrist), ("shoulder", self.shoulder)):
            cols.update({f"{joint}_{a}": X[ok, i] for i, a in enumerate("xyz")})
        flexion = np.degrees(flexion_angle(self.shoulder[ok], self.elbow[ok], self.wrist[ok]))
        return Table(cols, {"elbow_flexion_deg": [f"{x:.3f}" for x in flexion]})

    def epicondyle_axis_local(self) -> np.ndarray:
        """Unit vector lateral -> medial epicondyle in the upper-arm cluster frame."""
        d = self.landmarks_local["medial_epicondyle"] - self.landmarks_local["lateral_epicondyle"]
        return d / np.linalg.norm(d)


def flexion_angle(shoulder, elbow, wrist) -> np.ndarray:
    """Elbow flexion (rad): angle between the upper arm's direction and the forearm's (0 = straight)."""
    u, f = elbow - shoulder, wrist - elbow
    c = np.sum(u * f, -1) / (np.linalg.norm(u, axis=-1) * np.linalg.norm(f, axis=-1))
    return np.arccos(np.clip(c, -1.0, 1.0))


def arc_distance(R_SM, elbow, wrist, geometry: ArmGeometry) -> np.ndarray:
    """Distance (m) of the true wrist from the 4-DOF model's reachable arc (radius = forearm
    length about the true elbow in the x-z plane of M, within the flexion limits): the floor any
    mode that keeps that model sits on. :func:`models.arm.arc_distance` about the true elbow."""
    R_SM = np.asarray(R_SM, float)
    model_elbow = R_SM[..., :, 0] * float(geometry.upper_arm_length)
    return np.asarray(_arc_distance(R_SM, np.asarray(wrist) - elbow + model_elbow, geometry), float)


def import_trial(
    trial: str | os.PathLike | MarkerData,
    static: str | os.PathLike | MarkerData,
    side: str,
    marker_map: MarkerMap = UE_ADL_MAP,
    up: str = "z",
    outlier_m: float = 0.01,
    elbow_centre: str = "epicondyles",
    functional: Sequence[str | os.PathLike | MarkerData] = (),
) -> MocapTrial:
    """Import one task trial with its static calibration trial (paths or :class:`MarkerData`).
    ``elbow_centre``: ``"epicondyles"`` (their midpoint, carried by the upper-arm cluster) or
    ``"functional"`` (that point moved onto the functional flexion axis; the module says how).
    ``functional``: the subject's other trials of the same arm (paths or :class:`MarkerData`),
    pooled with this one to locate the shoulder's centre and the elbow's axis (one 3-5 s task
    alone may move the joint too little); the report then gives the single trial's fit beside
    the pooled one."""
    side = side.upper()
    if side not in ("R", "L"):
        raise MocapError(f"side {side!r}: expected R or L")
    if elbow_centre not in ELBOW_CENTRES:
        raise MocapError(f"elbow centre {elbow_centre!r}: expected one of {', '.join(ELBOW_CENTRES)}")
    trial = trial if isinstance(trial, MarkerData) else read_markers(trial)
    static = static if isinstance(static, MarkerData) else read_markers(static)
    clusters, landmark_names = marker_map.names(side)
    for data in (trial, static):
        missing = [n for names in clusters.values() for n in names if n not in data]
        if missing:
            raise MocapError(f"{data.source}: marker(s) {', '.join(missing)} not in the file (see --markers)")
    missing = [n for n in landmark_names.values() if n not in static]
    if missing:
        raise MocapError(f"{static.source}: landmark marker(s) {', '.join(missing)} not in the static trial")
    A = shoulder_axes(trial, clusters, side, up)
    trial_s, static_s = trial.transformed(A), static.transformed(A)  # lab axes -> S axes (mirror: L)

    fits, fits_static = {}, {}
    for key in ("acromion", "upper_arm", "forearm"):
        local = cluster_reference(static_s, clusters[key])
        fits_static[key] = fit_cluster(static_s, clusters[key], local, outlier_m)
        fits[key] = fit_cluster(trial_s, clusters[key], local, outlier_m)
    local_lm, static_residual = {}, {}
    for lm, name in landmark_names.items():
        key = LANDMARKS[lm]
        local_lm[lm] = landmarks_in_cluster(static_s, fits_static[key], [name])[name]
        carried = fits_static[key].to_world(local_lm[lm])
        err = np.linalg.norm(carried - static_s[name], axis=-1)
        static_residual[lm] = {"median": float(1000 * np.nanmedian(err)), "max": float(1000 * np.nanmax(err))}
    pooled, sources = [], [trial.source]
    for other in functional:
        other = other if isinstance(other, MarkerData) else read_markers(other)
        sources.append(other.source)
        missing = [n for names in clusters.values() for n in names if n not in other]
        if missing:
            raise MocapError(
                f"{other.source}: marker(s) {', '.join(missing)} not in the file (see --markers)"
            )
        other_s = other.transformed(A)  # the same axes as this trial: one set of cluster frames
        pooled.append(
            {
                k: fit_cluster(other_s, clusters[k], fits[k].local, outlier_m)
                for k in ("acromion", "upper_arm", "forearm")
            }
        )
    try:
        gh = joint_centre(
            fits["acromion"], fits["upper_arm"], more=[(f["acromion"], f["upper_arm"]) for f in pooled]
        )
        axis = hinge_axis(
            fits["upper_arm"], fits["forearm"], more=[(f["upper_arm"], f["forearm"]) for f in pooled]
        )
    except MocapError as exc:
        raise MocapError(f"{trial.source}: {exc}") from None
    single = None
    if pooled:  # this trial's own fit, for the report
        try:
            single = joint_centre(fits["acromion"], fits["upper_arm"])
        except MocapError as exc:
            single = str(exc)
    shoulder = gh.world(fits["acromion"], fits["upper_arm"])
    carry = lambda lm: fits[LANDMARKS[lm]].to_world(local_lm[lm])  # noqa: E731
    wrist = 0.5 * (carry("radial_styloid") + carry("ulnar_styloid"))
    mid_upper = 0.5 * (local_lm["lateral_epicondyle"] + local_lm["medial_epicondyle"])
    epicondyles = fits["upper_arm"].to_world(mid_upper)
    # The same midpoint in the forearm cluster's frame (from the static trial's epicondyle markers),
    # each moved onto the hinge axis as that frame sees it.
    epi_names = [landmark_names["lateral_epicondyle"], landmark_names["medial_epicondyle"]]
    in_forearm = landmarks_in_cluster(static_s, fits_static["forearm"], epi_names)
    mid_forearm = 0.5 * (in_forearm[epi_names[0]] + in_forearm[epi_names[1]])
    on_axis = lambda p, q, d: q + ((p - q) @ d) * d  # noqa: E731  the axis point nearest p
    centre_upper = on_axis(mid_upper, axis.point_a, axis.direction_a)
    centre_forearm = on_axis(mid_forearm, axis.point_b, axis.direction_b)
    functional = 0.5 * (fits["upper_arm"].to_world(centre_upper) + fits["forearm"].to_world(centre_forearm))
    elbow = functional if elbow_centre == "functional" else epicondyles
    ok = ~(np.isnan(shoulder) | np.isnan(elbow) | np.isnan(wrist)).any(-1)
    if not ok.any():
        raise MocapError(f"{trial.source}: no frame has all three clusters (acromion, upper arm, forearm)")
    origin = shoulder[np.flatnonzero(ok)[0]].copy()
    shoulder, elbow, wrist = shoulder - origin, elbow - origin, wrist - origin
    epicondyles, functional = epicondyles - origin, functional - origin
    for f in fits.values():
        f.p = f.p - origin
    ul = np.linalg.norm(elbow - shoulder, axis=-1)[ok]
    fl = np.linalg.norm(wrist - elbow, axis=-1)[ok]
    shift = np.linalg.norm((functional - epicondyles)[ok], axis=-1)
    fl_std = {  # mm, for both elbow centres
        name: float(1000 * np.linalg.norm(wrist - e, axis=-1)[ok].std())
        for name, e in (("epicondyles", epicondyles), ("functional", functional))
    }
    move = np.linalg.norm(shoulder[ok] - shoulder[ok][0], axis=-1)
    report = {
        "trial": trial.source,
        "static": static.source,
        "format": trial.meta.get("format"),
        "subject_prefix": trial.subject,
        "side": side,
        "mirrored": side == "L",
        "lab_to_shoulder_axes": A.tolist(),
        "lab_origin_m": (origin @ A).tolist(),  # S = A (lab - lab_origin)
        "rate_hz": trial.rate_hz,
        "frames": len(trial),
        "frames_with_truth": int(ok.sum()),
        "glenohumeral_residual_mm": 1000 * gh.rms_m,
        "glenohumeral_condition": gh.condition,
        "functional_trials": sources,  # the trials the joint centres were located from
        "elbow_axis_residual_mm": 1000 * axis.rms_m,
        "static_landmark_residual_mm": static_residual,
        "rejected_markers": {k: f.rejected for k, f in fits.items() if f.rejected},
        "upper_arm_length_m": float(np.median(ul)),
        "forearm_length_m": float(np.median(fl)),
        "forearm_length_std_mm": float(1000 * fl.std()),
        "upper_arm_length_std_mm": float(1000 * ul.std()),
        "elbow_centre": elbow_centre,
        "forearm_length_std_mm_by_elbow_centre": fl_std,
        # how far the functional centre lies from the epicondyles' midpoint (median over frames)
        "elbow_centre_shift_mm": float(1000 * np.median(shift)),
        "shoulder_displacement_mean_cm": float(100 * move.mean()),
        "shoulder_displacement_max_cm": float(100 * move.max()),
    }
    if isinstance(single, JointCentre):
        own = single.world(fits["acromion"], fits["upper_arm"])  # the fits are already shifted by origin
        report["single_trial"] = {
            "glenohumeral_residual_mm": 1000 * single.rms_m,
            "glenohumeral_condition": single.condition,
            "upper_arm_length_m": float(np.nanmedian(np.linalg.norm(elbow - own, axis=-1)[ok])),
            "shoulder_centre_shift_mm": float(
                1000 * np.nanmedian(np.linalg.norm(own - shoulder, axis=-1)[ok])
            ),
        }
    elif single is not None:
        report["single_trial"] = {"error": single}
    elbow_local = centre_upper if elbow_centre == "functional" else mid_upper
    return MocapTrial(trial.t, shoulder, elbow, wrist, side, fits, local_lm, gh, axis, report, elbow_local)
