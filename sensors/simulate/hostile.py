"""Hostile sessions for the robustness tests: one session broken in one of many ways."""

from __future__ import annotations

import copy
import functools

import numpy as np

from sensors.session import Session, Table
from sensors.simulate.config import IDEAL_ARM, Simulation
from sensors.simulate.session import simulate

HOSTILE_KINDS = (
    "time_gap",  # both streams pause for 10 s to 1000 s (a huge time step)
    "imu_stop",  # the IMU stream stops for 0.5 s to most of the session; the camera goes on
    "camera_lost",  # no camera frame has a position
    "camera_gap",  # the band is lost for a span
    "tiny_steps",  # IMU samples 1 µs apart, camera frames at exactly the IMU's times (zero steps)
    "still",  # the arm held still for a long time (still_seconds)
    "extremes",  # the arm straight down (Euler singularity) to straight up, the elbow at its limits
    "pixel_garbage",  # a tenth of the frames hold absurd pixels (1e6 px, negative, anywhere)
    "rate_drop",  # the camera falls to 5 fps for the second half
    "camera_early",  # the camera starts 5 s to 100 s before the IMU
    "wall_clock",  # stamped with Unix times (about 1.7e9 s), as many loggers do
)


def _shift_after(table: Table, tau: float, gap: float) -> None:
    t = table.data["t"]
    table.data["t"] = np.where(t > tau, t + gap, t)


def _take(table: Table, rows: np.ndarray) -> Table:
    """A new table of ``rows`` (a boolean mask or indices, repeats allowed) of ``table``."""
    idx = np.flatnonzero(rows) if np.asarray(rows).dtype == bool else np.asarray(rows, int)
    return Table(
        {k: np.array(v[idx]) for k, v in table.data.items()},
        {k: [v[i] for i in idx] for k, v in table.extra.items()},
        list(table.columns),
    )


@functools.lru_cache(maxsize=128)
def _hostile_base(
    exercise: str, imu_rate_hz: float, camera_rate_hz: float, seconds: float, seed: int
) -> Simulation:
    """The simulations hostile sessions are cut from (cached: simulating costs far more than
    cutting, and sessions of new lengths would compile the simulator's JAX parts anew), on the
    ideal arm: what they break is the streams, not the arm's model."""
    return simulate(
        **IDEAL_ARM,
        seconds=seconds,
        seed=seed,
        exercise=exercise,
        video=False,
        imu_rate_hz=imu_rate_hz,
        camera_rate_hz=camera_rate_hz,
    )


def hostile_session(
    seed: int, kinds: tuple[str, ...] | None = None, seconds: float = 2.0, still_seconds: float = 60.0
) -> Session:
    """A short simulated session made hostile (in memory, no video): one to three of
    :data:`HOSTILE_KINDS` (random with ``seed`` unless ``kinds`` is given), applied to a window of
    about ``seconds`` (``still_seconds`` for ``still``) cut at random from one of a few cached
    simulations of each exercise and rate. ``session.meta["hostile"]`` lists the kinds. The truth
    follows every change of time, so errors stay meaningful. What the robustness property test
    and ``examples/robustness.py`` feed the filters."""
    rng = np.random.default_rng(seed)
    if kinds is None:
        kinds = tuple(rng.choice(HOSTILE_KINDS, size=int(rng.integers(1, 4)), replace=False).tolist())
    unknown = sorted(set(kinds) - set(HOSTILE_KINDS))
    if unknown:
        raise ValueError(f"unknown hostile kind(s) {', '.join(unknown)}; expected {', '.join(HOSTILE_KINDS)}")
    still = "still" in kinds
    if "extremes" in kinds:
        exercise = "extremes"
    else:
        exercise = str(rng.choice(["reach", "elbow_flexion", "abduction", "mixed"]))
    # a few bases (exercise, rates, seed), windows of random length and start cut from them
    imu_hz, cam_hz = (20.0, 10.0) if still else ((100.0, 30.0), (50.0, 15.0))[int(rng.integers(2))]
    if still:
        base_len = length = float(still_seconds)
    else:
        base_len, length = round(max(8.0, 4.0 * seconds), 1), float(rng.uniform(0.8, 1.2) * seconds)
    sim = _hostile_base(exercise, imu_hz, cam_hz, base_len, int(rng.integers(2)))
    start = float(rng.uniform(0.0, base_len - length)) if base_len > length else 0.0
    base = sim.session
    imu, cam, truth = (
        _take(tb, (tb["t"] >= start) & (tb["t"] <= start + length))
        for tb in (base.imu, base.camera, base.truth)
    )
    pixel0 = sim.wrist_pixel[np.searchsorted(sim.cam_t, start).clip(0, len(sim.cam_t) - 1)]
    session = Session(copy.deepcopy(base.meta), imu, cam, truth)
    if still:  # every sample of the first pose, with the sensors' noise
        n, m = len(imu), len(cam)
        for c in ("roll", "pitch", "yaw"):
            imu.data[c] = imu.data[c][0] + rng.normal(0.0, 0.5, n)
        for c in ("u", "v"):
            cam.data[c] = pixel0["uv".index(c)] + rng.normal(0.0, 1.5, m)
        for c in truth.data:
            if c != "t":
                truth.data[c] = np.full(len(truth), truth.data[c][0])
        truth.extra = {k: [v[0]] * len(truth) for k, v in truth.extra.items()}
    t0, t1 = float(imu["t"][0]), float(imu["t"][-1])
    if "camera_lost" in kinds:
        cam.data["u"] = np.full(len(cam), np.nan)
        cam.data["v"] = np.full(len(cam), np.nan)
    if "camera_gap" in kinds:
        a = rng.uniform(t0, t1)
        lost = (cam["t"] > a) & (cam["t"] < a + rng.uniform(0.2, 0.6) * (t1 - t0))
        cam.data["u"] = np.where(lost, np.nan, cam["u"])
        cam.data["v"] = np.where(lost, np.nan, cam["v"])
    if "pixel_garbage" in kinds:
        bad = rng.random(len(cam)) < 0.1
        garbage = rng.choice([1e6, -1e6, -5.0, 1e4], size=(len(cam), 2)) * rng.random((len(cam), 2))
        anywhere = rng.uniform(0, 640, (len(cam), 2))
        pick = rng.random(len(cam)) < 0.5
        garbage = np.where(pick[:, None], garbage, anywhere)
        cam.data["u"] = np.where(bad, garbage[:, 0], cam["u"])
        cam.data["v"] = np.where(bad, garbage[:, 1], cam["v"])
    if "rate_drop" in kinds:
        half = cam["t"] > 0.5 * (t0 + t1)
        keep = ~half | (np.cumsum(half) % max(1, round(session.meta["camera"]["rate_hz"] / 5.0)) == 0)
        cam = _take(cam, keep)
    if "imu_stop" in kinds:
        a = rng.uniform(t0, t0 + 0.7 * (t1 - t0))
        gone = (imu["t"] > a) & (imu["t"] < a + rng.uniform(0.5, 0.6 * max(t1 - t0, 1.0)))
        gone[0] = gone[-1] = False
        imu = _take(imu, ~gone)
    if "tiny_steps" in kinds:
        k = np.flatnonzero(rng.random(len(imu) - 1) < 0.2)
        rows = np.sort(np.concatenate([np.arange(len(imu)), np.repeat(k, 3)]))
        imu = _take(imu, rows)  # each repeat 1 µs after the one before it
        imu.data["t"] = imu.data["t"] + 1e-6 * (np.arange(len(rows)) - np.searchsorted(rows, rows))
        # camera frames at exactly the IMU's (original) times: a zero step between the streams
        idx = np.searchsorted(imu["t"], cam["t"]).clip(0, len(imu) - 1)
        snapped = imu["t"][idx]
        _, first = np.unique(snapped, return_index=True)
        keep = np.zeros(len(cam), bool)
        keep[first] = True
        cam.data["t"] = snapped
        cam = _take(cam, keep)
    if "time_gap" in kinds:
        tau, gap = rng.uniform(t0, t1), float(10.0 ** rng.uniform(1, 3))
        for table in (imu, cam, truth):
            _shift_after(table, tau, gap)
    if "camera_early" in kinds:
        lead = float(rng.uniform(5.0, 100.0))
        cam = _take(cam, np.r_[0, np.arange(len(cam))])  # the first frame again, `lead` s earlier
        cam.data["t"][0] = cam.data["t"][1] - lead
    if "wall_clock" in kinds:
        epoch = 1.7e9 + float(rng.uniform(0.0, 1e8))
        for table in (imu, cam, truth):
            table.data["t"] = table.data["t"] + epoch
    session.meta["hostile"] = list(kinds)
    session.imu, session.camera, session.truth = imu, cam, truth
    return session
