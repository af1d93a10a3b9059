"""Clinical movement measures from an arm trajectory: repetitions, speed, smoothness and ranges.

Pure functions on positions in the shoulder frame S (m; x forward, y to the subject's left, z up)
at times ``t`` (s): an ``EST.csv``, a ``truth.csv`` or a :class:`~estimator.modes.results.FusionResult`
(:func:`trajectory_from_table`, :func:`trajectory_from_result`). What a therapist reads, after the
kinematic outcome measures recommended for upper-limb stroke rehabilitation research.

How a trajectory becomes repetitions (each step has a keyword of :func:`measure_session`):

1. Rows without an estimate are filled by linear interpolation over gaps up to ``max_gap_s``
   (0.5 s); a repetition that overlaps a longer gap is not measured (it is counted in
   ``Measures.skipped``).
2. The positions are resampled to a uniform grid at the median frame interval and low-passed with a
   zero-phase 4th-order Butterworth filter at ``cutoff_hz`` (4 Hz: the estimates' noise lies above
   it, reaching below it); speed and jerk are central differences of the filtered wrist.
3. A *movement* is a span where the wrist speed, low-passed at ``segment_cutoff_hz`` (2 Hz), exceeds
   ``threshold = max(min_speed, fraction x peak)``, peak being the session's 99th percentile of that
   speed (``fraction`` 0.2, ``min_speed`` 0.05 m/s); spans closer than ``merge_s`` (0.1 s) are
   joined, and spans shorter than ``min_movement_s`` (0.15 s) or whose speed stays below
   ``min_peak_fraction`` (0.3) of the peak (a shuffle at rest, or noise) are dropped. Onset and
   offset are the threshold crossings.
4. Between movements the wrist *dwells*. The rest position is the lowest dwell (the hand in the lap
   or on the table), unless ``rest`` is given; a dwell within ``rest_radius`` of it (the larger of
   5 cm and 40 % of the wrist's largest excursion from rest) and lasting ``min_rest_s`` (0.25 s)
   or touching the session's start or end is *at rest*. A *repetition* runs from the onset of the
   first movement after a rest to the offset of the last movement before the next rest: the wrist
   leaves rest and comes back (a reach and its return are one repetition). A session that ends with
   the wrist still away from rest (a trial that stops at the target) ends with a repetition whose
   ``returned`` is False.

Per repetition (:data:`MEASURES` lists names and units): movement time; peak wrist speed and its
time from onset; path length; straightness of the outward part (straight distance from the onset
position to the farthest point, over the path length to it: 1 is a straight line); number of speed
peaks (local maxima above the threshold with a prominence of at least ``peak_prominence`` (0.1) of
the repetition's peak speed); SPARC (spectral arc length of the speed profile, Balasubramanian et
al. 2015: 10 Hz cut-off, 0.05 amplitude threshold, 4 levels of zero padding) and log dimensionless
jerk (velocity-based: ``-ln(T^3 / v_peak^2 * integral |d2v/dt2|^2 dt)``), both closer to zero when
smoother; elbow flexion range (the angle between upper arm and forearm, from the positions);
humeral elevation (the upper arm's angle from hanging straight down) range and maximum, and the
plane of elevation at that maximum (0 deg forward, -90 deg to the side of a right arm); reach
extent (the wrist's largest distance from the shoulder); shoulder displacement (when the shoulder
moves: its largest distance from its position at onset).

:func:`summarise` gives each measure's mean, standard deviation and trend (least-squares slope per
repetition) over the session. :func:`measure_intervals` turns posterior samples of the trajectory
(e.g. :func:`estimator.modes.filters.posterior_samples`) into a confidence interval per measure, on the
repetitions of the point estimate.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import butter, find_peaks, sosfiltfilt

from sensors.mocap.convert import flexion_angle

__all__ = [
    "MEASURES",
    "REAL_ARM_INTERVALS",
    "Trajectory",
    "Repetition",
    "Measures",
    "trajectory_from_table",
    "trajectory_from_result",
    "segment",
    "measure_session",
    "summarise",
    "measure_intervals",
    "sparc",
    "log_dimensionless_jerk",
    "speed_peaks",
    "elevation_deg",
    "plane_of_elevation_deg",
]

# name -> (unit, description); the order of the report's table
MEASURES: dict[str, tuple[str, str]] = {
    "movement_time_s": ("s", "movement time, onset to offset"),
    "peak_speed_m_s": ("m/s", "peak wrist speed"),
    "peak_speed_time_s": ("s", "time of the peak speed from onset"),
    "path_length_m": ("m", "wrist path length"),
    "straightness": ("", "outward straight distance / path length (1 = straight)"),
    "speed_peaks": ("", "number of speed peaks"),
    "sparc": ("", "spectral arc length of the speed (closer to 0 = smoother)"),
    "ldlj": ("", "log dimensionless jerk (closer to 0 = smoother)"),
    "elbow_rom_deg": ("deg", "elbow flexion range of motion"),
    "elbow_max_deg": ("deg", "largest elbow flexion"),
    "elevation_range_deg": ("deg", "humeral elevation range"),
    "elevation_max_deg": ("deg", "largest humeral elevation"),
    "elevation_plane_deg": ("deg", "plane of elevation at the largest elevation (0 = forward)"),
    "reach_extent_m": ("m", "largest wrist distance from the shoulder"),
    "shoulder_displacement_m": ("m", "largest shoulder displacement from onset (free shoulder)"),
}


# The intervals' calibration on real arms (examples/interval_coverage.py, which writes
# examples/params/interval_margins.json; a test holds these to it): the posterior's 90%
# intervals, widened on either side by a margin per measure (its unit) chosen on the UE_ADL tuning
# subjects' repetitions by split conformal calibration; "coverage" is how often the truth fell inside,
# the posterior's alone on the tuning and the validation subjects and the widened one's on the
# validation subjects, which the choice never saw; "repetitions": tuning, validation. A measure without
# a margin (the speed peaks' count, the free shoulder's displacement) has no interval to trust.
REAL_ARM_INTERVALS: dict = {
    "level": 0.9,
    "draws": 100,
    "margins": {
        "movement_time_s": 0.01,
        "peak_speed_m_s": 0.0299,
        "peak_speed_time_s": 0.0133,
        "path_length_m": 0.0323,
        "straightness": 0.0127,
        "sparc": 0.0588,
        "ldlj": 0.466,
        "elbow_rom_deg": 4.07,
        "elbow_max_deg": 4.12,
        "elevation_range_deg": 0.285,
        "elevation_max_deg": 0.201,
        "elevation_plane_deg": 0.177,
        "reach_extent_m": 0.00545,
    },
    "coverage": {
        "movement_time_s": {
            "posterior_tuning": 0.848,
            "posterior_validation": 0.696,
            "validation": 0.87,
            "repetitions": [33, 23],
        },
        "peak_speed_m_s": {
            "posterior_tuning": 0.727,
            "posterior_validation": 0.609,
            "validation": 0.826,
            "repetitions": [33, 23],
        },
        "peak_speed_time_s": {
            "posterior_tuning": 0.848,
            "posterior_validation": 0.696,
            "validation": 0.739,
            "repetitions": [33, 23],
        },
        "path_length_m": {
            "posterior_tuning": 0.697,
            "posterior_validation": 0.565,
            "validation": 0.913,
            "repetitions": [33, 23],
        },
        "straightness": {
            "posterior_tuning": 0.788,
            "posterior_validation": 0.652,
            "validation": 0.913,
            "repetitions": [33, 23],
        },
        "sparc": {
            "posterior_tuning": 0.818,
            "posterior_validation": 0.696,
            "validation": 0.826,
            "repetitions": [33, 23],
        },
        "ldlj": {
            "posterior_tuning": 0.424,
            "posterior_validation": 0.304,
            "validation": 0.783,
            "repetitions": [33, 23],
        },
        "elbow_rom_deg": {
            "posterior_tuning": 0.515,
            "posterior_validation": 0.652,
            "validation": 0.913,
            "repetitions": [33, 23],
        },
        "elbow_max_deg": {
            "posterior_tuning": 0.697,
            "posterior_validation": 0.565,
            "validation": 0.87,
            "repetitions": [33, 23],
        },
        "elevation_range_deg": {
            "posterior_tuning": 0.636,
            "posterior_validation": 0.783,
            "validation": 0.957,
            "repetitions": [33, 23],
        },
        "elevation_max_deg": {
            "posterior_tuning": 0.758,
            "posterior_validation": 0.696,
            "validation": 0.826,
            "repetitions": [33, 23],
        },
        "elevation_plane_deg": {
            "posterior_tuning": 0.909,
            "posterior_validation": 0.696,
            "validation": 0.739,
            "repetitions": [33, 23],
        },
        "reach_extent_m": {
            "posterior_tuning": 0.515,
            "posterior_validation": 0.522,
            "validation": 0.957,
            "repetitions": [33, 23],
        },
    },
}


@dataclass(frozen=True)
class Trajectory:
    """Joint positions in S (m) at times ``t`` (s); NaN rows where there is no estimate. ``shoulder``
    is the origin (the fixed shoulder) unless the source has a moving one (``moving_shoulder``)."""

    t: np.ndarray
    shoulder: np.ndarray
    elbow: np.ndarray
    wrist: np.ndarray
    moving_shoulder: bool = False

    def __post_init__(self):
        n = len(self.t)
        for name in ("shoulder", "elbow", "wrist"):
            a = getattr(self, name)
            if np.shape(a) != (n, 3):
                raise ValueError(f"{name} has shape {np.shape(a)}; expected ({n}, 3) for {n} times")
        if n > 1 and not np.all(np.diff(self.t) > 0):
            raise ValueError("trajectory times must increase")


def trajectory_from_table(table) -> Trajectory:
    """A :class:`Trajectory` from an ``EST.csv`` or ``truth.csv`` table (``sensors.session.Table``)."""
    t = np.asarray(table["t"], float)
    elbow = table.stack("elbow_x", "elbow_y", "elbow_z")
    wrist = table.stack("wrist_x", "wrist_y", "wrist_z")
    moving = "shoulder_x" in table
    shoulder = table.stack("shoulder_x", "shoulder_y", "shoulder_z") if moving else np.zeros_like(elbow)
    return Trajectory(t, shoulder, elbow, wrist, moving)


def trajectory_from_result(result, upper_arm_length: float | None = None) -> Trajectory:
    """A :class:`Trajectory` from a fusion result. With the ``upper_arm_length`` (m) the fusion
    used, the shoulder joint is where the result's elbow and upper-arm orientation put it,
    ``elbow - UL R_SM [1, 0, 0]``: moving where the mode moved it (the shoulder's rhythm, a free
    shoulder), so that the elevation and the reach are measured from it as the truth's are;
    without, the fixed shoulder at the origin of S."""
    elbow = np.asarray(result.elbow, float)
    t, wrist = np.asarray(result.t, float), np.asarray(result.wrist, float)
    if upper_arm_length is None:
        return Trajectory(t, np.zeros_like(elbow), elbow, wrist)
    shoulder = elbow - float(upper_arm_length) * np.asarray(result.R, float)[:, :, 0]
    moving = bool(np.nanmax(np.abs(shoulder), initial=0.0) > 1e-4)
    return Trajectory(t, shoulder if moving else np.zeros_like(elbow), elbow, wrist, moving)


# ---------------------------------------------------------------- angles


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def elevation_deg(shoulder, elbow) -> np.ndarray:
    """Humeral elevation (deg): the upper arm's angle from hanging straight down (-z of S)."""
    u = _unit(np.asarray(elbow) - np.asarray(shoulder))
    return np.degrees(np.arccos(np.clip(-u[..., 2], -1.0, 1.0)))


def plane_of_elevation_deg(shoulder, elbow) -> np.ndarray:
    """Plane of elevation (deg): the upper arm's heading in the horizontal plane, 0 forward (+x),
    -90 towards -y (the side of a right arm), +90 towards +y."""
    u = np.asarray(elbow) - np.asarray(shoulder)
    return np.degrees(np.arctan2(u[..., 1], u[..., 0]))


# ---------------------------------------------------------------- smoothness


def sparc(speed: np.ndarray, fs: float, pad_level: int = 4, cutoff_hz: float = 10.0, amp_threshold=0.05):
    """Spectral arc length of a speed profile sampled at ``fs`` Hz (Balasubramanian et al. 2015):
    minus the arc length of the normalised Fourier magnitude spectrum, up to the last frequency
    below ``cutoff_hz`` where the magnitude is above ``amp_threshold``. Dimensionless, negative;
    closer to 0 is smoother. NaN for fewer than 3 samples."""
    v = np.asarray(speed, float)
    if v.size < 3 or not np.all(np.isfinite(v)):
        return math.nan
    nfft = int(2 ** (math.ceil(math.log2(v.size)) + pad_level))
    mag = np.abs(np.fft.rfft(v, nfft))
    if mag[0] <= 0:
        return math.nan
    mag = mag / mag.max()
    f = np.arange(mag.size) * fs / nfft
    keep = f <= cutoff_hz
    f, mag = f[keep], mag[keep]
    above = np.flatnonzero(mag >= amp_threshold)
    f, mag = f[: above[-1] + 1], mag[: above[-1] + 1]
    if f.size < 2:
        return 0.0
    df = np.diff(f) / (f[-1] - f[0])
    return float(-np.sum(np.sqrt(df**2 + np.diff(mag) ** 2)))


def log_dimensionless_jerk(velocity: np.ndarray, fs: float) -> float:
    """Velocity-based log dimensionless jerk of a movement (velocity ``(n, 3)`` or ``(n,)``, m/s,
    sampled at ``fs`` Hz): ``-ln(T^3 / v_peak^2 * integral |jerk|^2 dt)``. A minimum-jerk reach
    gives -ln(204.8) = -5.32 whatever its length and duration; jerkier movements are more negative."""
    v = np.asarray(velocity, float)
    v = v[:, None] if v.ndim == 1 else v
    if len(v) < 5:
        return math.nan
    dt = 1.0 / fs
    jerk = np.gradient(np.gradient(v, dt, axis=0), dt, axis=0)
    duration = (len(v) - 1) * dt
    peak = np.max(np.linalg.norm(v, axis=1))
    if peak <= 0:
        return math.nan
    integral = np.trapezoid(np.sum(jerk**2, axis=1), dx=dt)
    return float(-np.log(duration**3 / peak**2 * integral))


def speed_peaks(speed: np.ndarray, height: float, prominence: float) -> int:
    """Number of local maxima of ``speed`` above ``height`` with at least ``prominence``; a
    plateau counts once. A rise that ends at the profile's edge counts as a peak too."""
    v = np.concatenate([[-np.inf], np.asarray(speed, float), [-np.inf]])
    peaks, _ = find_peaks(v, height=height, prominence=prominence)
    return int(peaks.size)


# ---------------------------------------------------------------- segmentation


@dataclass(frozen=True)
class Repetition:
    """One repetition: grid indices ``[start, stop]`` (inclusive) and its movements (index pairs)."""

    index: int
    start: int
    stop: int
    movements: tuple[tuple[int, int], ...]
    onset_s: float
    offset_s: float
    returned: bool = True  # False: the session ended with the wrist still away from rest


@dataclass
class Measures:
    """A session's repetitions and measures. ``rows`` has one dict per repetition (keys of
    :data:`MEASURES` plus ``repetition``, ``onset_s``, ``offset_s``, ``returned``); ``settings``
    the segmentation parameters used, ``threshold_m_s`` the speed threshold, ``skipped`` the
    repetitions not measured for a gap in the estimate."""

    rows: list[dict]
    repetitions: list[Repetition]
    threshold_m_s: float
    rest_position: np.ndarray
    fs: float
    settings: dict
    skipped: int = 0
    grid: dict = field(default_factory=dict, repr=False)  # t, shoulder, elbow, wrist, speed on the grid

    @property
    def count(self) -> int:
        """Repetitions measured, a last one that did not return to rest included."""
        return len(self.rows)

    @property
    def completed(self) -> int:
        """Repetitions that returned to rest."""
        return sum(bool(r["returned"]) for r in self.rows)

    def column(self, name: str) -> np.ndarray:
        return np.array([r[name] for r in self.rows], float)

    @property
    def summary_rows(self) -> list[dict]:
        """The repetitions a session summary is over: the completed ones when there are any (a
        last one cut short by the end of the recording would bias them), else all (a recording of
        one reach to a target)."""
        return [r for r in self.rows if r["returned"]] or self.rows


DEFAULTS = dict(
    max_gap_s=0.5,
    cutoff_hz=4.0,
    segment_cutoff_hz=2.0,
    min_peak_fraction=0.3,
    fraction=0.2,
    min_speed=0.05,
    merge_s=0.1,
    min_movement_s=0.15,
    min_rest_s=0.25,
    peak_prominence=0.1,
    rest_radius=None,
)


def _fill_gaps(t, X, max_gap_s):
    """Interpolate NaN rows over gaps up to ``max_gap_s``; returns filled positions and the mask of
    rows inside longer gaps (still NaN-marked)."""
    ok = ~np.isnan(X).any(-1)
    if ok.sum() < 2:
        raise ValueError("the trajectory has fewer than 2 rows with an estimate")
    filled = np.stack([np.interp(t, t[ok], X[ok, i]) for i in range(3)], -1)
    long_gap = np.zeros(len(t), bool)
    bad = np.flatnonzero(~ok)
    if bad.size:
        runs = np.split(bad, np.flatnonzero(np.diff(bad) > 1) + 1)
        for r in runs:
            lo, hi = r[0] - 1, r[-1] + 1
            t0 = t[lo] if lo >= 0 else t[0]
            t1 = t[hi] if hi < len(t) else t[-1]
            if t1 - t0 > max_gap_s or lo < 0 or hi >= len(t):
                long_gap[r] = True
    return filled, long_gap


def _resample(t, X, grid, cutoff_hz, fs):
    Xg = np.stack([np.interp(grid, t, X[:, i]) for i in range(3)], -1)
    if cutoff_hz and cutoff_hz < 0.5 * fs and len(grid) > 15:
        sos = butter(4, cutoff_hz, fs=fs, output="sos")
        Xg = sosfiltfilt(sos, Xg, axis=0)
    return Xg


def _runs(mask):
    """(start, stop) inclusive index pairs of the True runs of ``mask``."""
    m = np.concatenate([[False], mask, [False]]).astype(np.int8)
    d = np.diff(m)
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1, strict=True))


def _prepare(traj: Trajectory, s: dict):
    """The trajectory on a uniform grid: filtered joints (``cutoff_hz``), the wrist's velocity and
    speed, the slower speed that segmentation reads (``segment_cutoff_hz``) and the long gaps."""
    t = traj.t
    if len(t) < 4:
        raise ValueError(f"the trajectory has {len(t)} rows; at least 4 are needed to measure movements")
    dt = float(np.median(np.diff(t)))
    fs = 1.0 / dt
    grid = t[0] + dt * np.arange(int(round((t[-1] - t[0]) / dt)) + 1)
    out = {"t": grid}
    gap = np.zeros(len(grid), bool)
    filled = {}
    for name in ("shoulder", "elbow", "wrist"):
        filled[name], long_gap = _fill_gaps(t, getattr(traj, name), s["max_gap_s"])
        out[name] = _resample(t, filled[name], grid, s["cutoff_hz"], fs)
        gap |= np.interp(grid, t, long_gap.astype(float)) > 0
    out["velocity"] = np.gradient(out["wrist"], dt, axis=0)
    out["speed"] = np.linalg.norm(out["velocity"], axis=1)
    slow = _resample(t, filled["wrist"], grid, s["segment_cutoff_hz"], fs)
    out["segment_speed"] = np.linalg.norm(np.gradient(slow, dt, axis=0), axis=1)
    out["gap"] = gap
    return out, fs


def segment(grid: dict, fs: float, settings: Mapping, rest=None):
    """Movements and repetitions of a resampled trajectory (see the module's steps 3 and 4).
    Returns ``(threshold, movements, repetitions, rest_position)``."""
    s = {**DEFAULTS, **settings}
    speed, wrist = grid["segment_speed"], grid["wrist"]
    peak = float(np.percentile(speed, 99))
    threshold = max(s["min_speed"], s["fraction"] * peak)
    moving = speed > threshold
    runs = _runs(moving)
    merged: list[list[int]] = []
    for a, b in runs:
        if merged and (a - merged[-1][1] - 1) / fs < s["merge_s"]:
            merged[-1][1] = b
        else:
            merged.append([a, b])
    movements = [
        (a, b)
        for a, b in merged
        if (b - a) / fs >= s["min_movement_s"] and speed[a : b + 1].max() >= s["min_peak_fraction"] * peak
    ]
    # dwells: the spans between movements (and before the first, after the last)
    edges = [-1] + [i for m in movements for i in m] + [len(speed)]
    dwells = [(edges[k] + 1, edges[k + 1] - 1) for k in range(0, len(edges), 2)]
    dwells = [(a, b) for a, b in dwells if b >= a]
    if rest is None:
        if not dwells:
            rest = wrist[int(np.argmin(wrist[:, 2]))]
        else:
            centres = [wrist[a : b + 1].mean(0) for a, b in dwells]
            rest = centres[int(np.argmin([c[2] for c in centres]))]
    rest = np.asarray(rest, float)
    excursion = float(np.max(np.linalg.norm(wrist - rest, axis=1)))
    radius = s["rest_radius"] if s["rest_radius"] is not None else max(0.05, 0.4 * excursion)
    n = len(speed)
    at_rest = [
        bool(np.linalg.norm(wrist[a : b + 1].mean(0) - rest) < radius)
        and ((b - a) / fs >= s["min_rest_s"] or a == 0 or b == n - 1)
        for a, b in dwells
    ]
    # a repetition: the movements between a dwell at rest and the next dwell at rest
    reps, current, started = [], [], False
    order = sorted(
        [(a, "d", i) for i, (a, _) in enumerate(dwells)] + [(a, "m", i) for i, (a, _) in enumerate(movements)]
    )
    for _, kind, i in order:
        if kind == "d":
            if at_rest[i]:
                if started and current:
                    reps.append(tuple(current))
                current, started = [], True
        elif started:
            current.append(movements[i])
    returned = [True] * len(reps)
    if started and current and dwells and dwells[-1][1] == n - 1 and dwells[-1][0] > current[-1][1]:
        reps.append(tuple(current))  # the session ends with the wrist still away from rest: a reach
        returned.append(False)
    t = grid["t"]
    repetitions = [
        Repetition(k, ms[0][0], ms[-1][1], ms, float(t[ms[0][0]]), float(t[ms[-1][1]]), back)
        for k, (ms, back) in enumerate(zip(reps, returned, strict=True))
    ]
    return threshold, movements, repetitions, rest


def _measure_one(grid, fs, rep: Repetition, threshold, s, moving_shoulder):
    sl = slice(rep.start, rep.stop + 1)
    t, speed, vel = grid["t"][sl], grid["speed"][sl], grid["velocity"][sl]
    sh, el, wr = grid["shoulder"][sl], grid["elbow"][sl], grid["wrist"][sl]
    k_peak = int(np.argmax(speed))
    steps = np.linalg.norm(np.diff(wr, axis=0), axis=1)
    path = float(steps.sum())
    far = int(np.argmax(np.linalg.norm(wr - wr[0], axis=1)))
    out_path = float(steps[:far].sum())
    straight = float(np.linalg.norm(wr[far] - wr[0]) / out_path) if out_path > 0 else math.nan
    flex = np.degrees(flexion_angle(sh, el, wr))
    elev = elevation_deg(sh, el)
    k_elev = int(np.argmax(elev))
    reach = np.linalg.norm(wr - sh, axis=1)
    return {
        "repetition": rep.index + 1,
        "onset_s": rep.onset_s,
        "offset_s": rep.offset_s,
        "returned": rep.returned,
        "movement_time_s": rep.offset_s - rep.onset_s,
        "peak_speed_m_s": float(speed[k_peak]),
        "peak_speed_time_s": float(t[k_peak] - t[0]),
        "path_length_m": path,
        "straightness": straight,
        "speed_peaks": speed_peaks(speed, threshold, s["peak_prominence"] * float(speed[k_peak])),
        "sparc": sparc(speed, fs),
        "ldlj": log_dimensionless_jerk(vel, fs),
        "elbow_rom_deg": float(flex.max() - flex.min()),
        "elbow_max_deg": float(flex.max()),
        "elevation_range_deg": float(elev.max() - elev.min()),
        "elevation_max_deg": float(elev[k_elev]),
        "elevation_plane_deg": float(plane_of_elevation_deg(sh[k_elev], el[k_elev])),
        "reach_extent_m": float(reach.max()),
        "shoulder_displacement_m": (
            float(np.max(np.linalg.norm(sh - sh[0], axis=1))) if moving_shoulder else math.nan
        ),
    }


def measure_session(traj: Trajectory, rest=None, **settings) -> Measures:
    """Repetitions and their measures (module docstring; keywords as in ``DEFAULTS``)."""
    unknown = set(settings) - set(DEFAULTS)
    if unknown:
        raise TypeError(f"unknown measure setting(s) {sorted(unknown)}; expected some of {sorted(DEFAULTS)}")
    s = {**DEFAULTS, **settings}
    grid, fs = _prepare(traj, s)
    threshold, _, reps, rest_pos = segment(grid, fs, s, rest)
    rows, kept, skipped = [], [], 0
    for rep in reps:
        if grid["gap"][rep.start : rep.stop + 1].any():
            skipped += 1
            continue
        kept.append(rep)
        rows.append(_measure_one(grid, fs, rep, threshold, s, traj.moving_shoulder))
    return Measures(rows, kept, threshold, rest_pos, fs, s, skipped, grid)


def _measures_on(traj: Trajectory, base: Measures, window_s: float = 0.5) -> list[dict]:
    """The measures of ``traj`` on ``base``'s repetitions: each onset and offset found again on
    ``traj``'s own speed (the first and last crossing of ``base``'s threshold within ``window_s``
    of ``base``'s), so that timing measures vary with the trajectory too."""
    grid, fs = _prepare(traj, base.settings)
    speed, n, w = grid["segment_speed"], len(grid["t"]), int(round(window_s * fs))
    rows = []
    for rep in base.repetitions:
        lo = np.flatnonzero(speed[max(rep.start - w, 0) : rep.start + w + 1] > base.threshold_m_s)
        hi = np.flatnonzero(speed[max(rep.stop - w, 0) : min(rep.stop + w + 1, n)] > base.threshold_m_s)
        start = max(rep.start - w, 0) + lo[0] if lo.size else rep.start
        stop = max(rep.stop - w, 0) + hi[-1] if hi.size else rep.stop
        if stop <= start:
            start, stop = rep.start, rep.stop
        t = grid["t"]
        moved = Repetition(
            rep.index, int(start), int(stop), rep.movements, float(t[start]), float(t[stop]), rep.returned
        )
        rows.append(_measure_one(grid, fs, moved, base.threshold_m_s, base.settings, traj.moving_shoulder))
    return rows


def measure_intervals(
    base: Measures,
    samples: Sequence[Trajectory],
    level: float = 0.95,
    margins: Mapping[str, float] | None = None,
) -> list[dict[str, tuple[float, float]]]:
    """Per repetition of ``base``, a ``level`` confidence interval of each measure from trajectory
    ``samples`` (draws from a smoother's posterior, :func:`estimator.modes.filters.posterior_samples`),
    measured on ``base``'s repetitions.

    A draw carries the posterior's frame-to-frame noise, which the posterior mean does not: ranges
    of a draw are wider and its smoothness lower than the mean's. The interval is therefore the
    draws' spread about their own median, placed on ``base``'s value: ``[v + q_lo - q_50, v + q_hi
    - q_50]`` (a percentile-basic interval).

    ``margins`` (measure -> amount in its unit, e.g. :data:`REAL_ARM_INTERVALS`'s) widen each
    interval by that much on either side: what the posterior's model leaves out. With ``margins``,
    a measure that has none gets no interval (NaN): its posterior interval alone is not to be
    trusted."""
    if not samples:
        raise ValueError("measure_intervals needs at least one sample trajectory")
    per_sample = [_measures_on(s, base) for s in samples]
    lo, hi = 50 * (1 - level), 50 * (1 + level)
    out = []
    for k, row in enumerate(base.rows):
        ci = {}
        for name in MEASURES:
            vals = np.array([ps[k][name] for ps in per_sample], float)
            vals = vals[np.isfinite(vals)]
            widen = 0.0 if margins is None else margins.get(name, math.nan)
            if vals.size and np.isfinite(row[name]) and math.isfinite(widen):
                q_lo, q_mid, q_hi = np.percentile(vals, [lo, 50, hi])
                ci[name] = (float(row[name] + q_lo - q_mid - widen), float(row[name] + q_hi - q_mid + widen))
            else:
                ci[name] = (math.nan, math.nan)
        out.append(ci)
    return out


def summarise(measures: Measures) -> dict[str, dict[str, float]]:
    """Per measure over the repetitions: ``mean``, ``sd`` (sample standard deviation, NaN for one
    repetition), ``trend`` (least-squares slope per repetition, NaN for fewer than 3) and ``n``,
    over ``measures.summary_rows``."""
    rows = measures.summary_rows
    out = {}
    for name in MEASURES:
        x = np.array([r[name] for r in rows], float)
        ok = np.isfinite(x)
        x = x[ok]
        n = x.size
        idx = np.array([r["repetition"] for r in rows], float)[ok]
        out[name] = {
            "mean": float(x.mean()) if n else math.nan,
            "sd": float(x.std(ddof=1)) if n > 1 else math.nan,
            "trend": float(np.polyfit(idx, x, 1)[0]) if n > 2 else math.nan,
            "n": int(n),
        }
    return out
