"""The simulated arm: the true kinematics, and the IMU and camera measurements of it."""

from __future__ import annotations

import math

import jax
import numpy as np

from models import so3
from models.arm import REAL_ARM_RHYTHM, ShoulderRhythm, elbow_position, wrist_position
from models.camera import project
from sensors.rotations import euler_to_matrix, matrix_to_euler_deg, rotvec_to_matrix
from sensors.simulate.config import SimulationConfig
from sensors.simulate.exercises import EXERCISES

# Compiled once per shape: eager JAX would compile every primitive separately.
_elbow = jax.jit(elbow_position)


_wrist = jax.jit(wrist_position)


_project = jax.jit(project)


_boxminus = jax.jit(so3.boxminus)


_interpolate = jax.jit(so3.interpolate)


def _arm_truth(cfg: SimulationConfig, rng, t):
    """True orientation, flexion (rad) and repetition profile (None for an exercise without one)."""
    e, p, r, a, *profile = EXERCISES[cfg.exercise](rng, t)
    lo, hi = cfg.flexion_limits_deg
    a = np.clip(a, lo + 1.0, hi - 1.0)
    rpy = np.radians(np.stack([r, 90.0 - e, p], -1))
    return euler_to_matrix(rpy), np.radians(a), (np.asarray(profile[0]) if profile else None)


def _imu_measurements(cfg: SimulationConfig, rng, t, R_true, flexion):
    n = len(t)
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
    # Body angular velocity and acceleration of the segment (finite differences on SO(3)).
    omega = np.asarray(_boxminus(R_true[1:], R_true[:-1])) / dt[:-1, None]
    omega = np.vstack([omega, omega[-1:]])
    alpha_dot = np.gradient(omega, t, axis=0)
    # Soft tissue: damped oscillator (6 Hz, damping 0.3) driven by angular acceleration.
    wn, zeta = 2 * np.pi * 6.0, 0.3
    wob, wob_rate = np.zeros(3), np.zeros(3)
    wobble = np.empty((n, 3))
    gain = math.radians(cfg.soft_tissue_deg) / 25.0  # ~1 unit of wobble per 25 rad/s^2
    for k in range(n):
        # semi-implicit Euler, in sub-steps where a step is long against the oscillation (below
        # ~38 Hz; one step, as always, at the usual 50-100 Hz): a 20 Hz IMU made it diverge
        sub = max(1, math.ceil(wn * dt[k]))
        h = dt[k] / sub
        for _ in range(sub):
            acc = -wn * wn * wob - 2 * zeta * wn * wob_rate - wn * wn * gain * alpha_dot[k]
            wob_rate = wob_rate + acc * h
            wob = wob + wob_rate * h
        wobble[k] = wob
    muscle_axis = rng.normal(size=3)
    muscle_axis /= np.linalg.norm(muscle_axis)
    wobble += math.radians(cfg.soft_tissue_deg) * (flexion / math.radians(150.0))[:, None] * muscle_axis
    heading = heading_drift(rng, t, cfg.heading_drift_deg_per_s, cfg.heading_random_walk_deg)
    noise = rng.normal(size=(n, 3)) * math.radians(cfg.imu_noise_deg)
    Rz = rotvec_to_matrix(np.stack([np.zeros(n), np.zeros(n), heading], -1))
    mount = _random_rotation(rng, cfg.mounting_error_deg)
    R_sensor = R_true @ mount @ rotvec_to_matrix(wobble)  # the sensor itself, on the skin
    R_meas = Rz @ R_sensor @ rotvec_to_matrix(noise)  # what its orientation filter reports
    return matrix_to_euler_deg(R_meas), heading, mount, R_sensor


def inertial_signals(t, R, position, gravity: float = 9.81) -> tuple[np.ndarray, np.ndarray]:
    """What an ideal IMU with orientation ``R`` (n, 3, 3: sensor to S, z up) at ``position`` (n, 3,
    m, S) measures at times ``t`` (s): the body angular velocity (rad/s) and the specific force
    ``Rᵀ (a + g e_z)`` (m/s²), both in the sensor frame, by central differences (one-sided at the
    ends). The simulator's raw signals and the virtual sensors on motion capture both use it."""
    t = np.asarray(t, float)
    R = np.asarray(R, float)
    span = (t[2:] - t[:-2])[:, None]
    omega = np.asarray(_boxminus(R[2:], R[:-2]), float) / span
    omega = np.vstack([omega[:1], omega, omega[-1:]])
    acc = np.gradient(np.gradient(np.asarray(position, float), t, axis=0), t, axis=0)
    force = np.einsum("tji,tj->ti", R, acc + np.array([0.0, 0.0, gravity]))
    return omega, force


def _raw_imu(cfg: SimulationConfig, t, R_sensor, position) -> dict:
    """The ``gyr_*``, ``acc_*`` (and ``mag_*``) columns: :func:`inertial_signals` with the gyroscope's
    constant bias and white noise on all (their own random stream: seed, 17)."""
    rng = np.random.default_rng([cfg.seed, 17])
    omega, force = inertial_signals(t, R_sensor, position)
    n = len(t)
    bias = rng.uniform(-1.0, 1.0, 3) * cfg.gyro_bias_rad_s
    omega = omega + bias + rng.normal(size=(n, 3)) * cfg.gyro_noise_rad_s
    force = force + rng.normal(size=(n, 3)) * cfg.acc_noise_m_s2
    out = {f"gyr_{a}": omega[:, i] for i, a in enumerate("xyz")}
    out.update({f"acc_{a}": force[:, i] for i, a in enumerate("xyz")})
    if cfg.magnetometer:
        dip = math.radians(60.0)
        field_S = np.broadcast_to(np.array([0.0, math.cos(dip), -math.sin(dip)]), (n, 3)).copy()
        for start, seconds, field in cfg.mag_disturbances:  # a magnet or steel near the sensor
            field_S[(t >= start) & (t < start + seconds)] += np.asarray(field, float)
        mag = np.einsum("tji,tj->ti", R_sensor, field_S) + rng.normal(size=(n, 3)) * cfg.mag_noise
        out.update({f"mag_{a}": mag[:, i] for i, a in enumerate("xyz")})
    return out


def heading_drift(
    rng: np.random.Generator, t: np.ndarray, deg_per_s: float, random_walk_deg: float
) -> np.ndarray:
    """An orientation sensor's heading error (rad) about the vertical: a linear drift of random sign,
    a random walk (``random_walk_deg`` per sqrt(s)) and an initial offset of up to 0.5 deg (none for
    a sensor without drift)."""
    dt = np.diff(t, append=t[-1] + (t[-1] - t[-2]))
    heading = math.radians(deg_per_s) * (t - t[0]) * rng.choice([-1.0, 1.0])
    heading += np.cumsum(rng.normal(size=len(t)) * np.sqrt(dt)) * math.radians(random_walk_deg)
    offset = rng.uniform(-1.0, 1.0) * math.radians(0.5)
    return heading + (offset if deg_per_s > 0 or random_walk_deg > 0 else 0.0)


def noisy_pixels(
    rng: np.random.Generator, px: np.ndarray, noise_px: float, outlier_fraction: float, outlier_px: tuple
) -> tuple[np.ndarray, np.ndarray]:
    """Tracked pixels from true ones: white noise, and a fraction of frames off by an outlier
    distance in a random direction. Returns the pixels and the outlier mask."""
    noisy = px + rng.normal(size=px.shape) * noise_px
    outliers = rng.random(len(noisy)) < outlier_fraction
    angle = rng.uniform(0, 2 * np.pi, outliers.sum())
    dist = rng.uniform(*outlier_px, outliers.sum())
    noisy[outliers] += dist[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    return noisy, outliers


def _random_rotation(rng, angle_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return rotvec_to_matrix(axis / np.linalg.norm(axis) * math.radians(angle_deg))


def carrying_angle(cfg: SimulationConfig, flexion, t=None) -> np.ndarray:
    """The true forearm's deviation out of the flexion plane (rad): ``carrying_angle_deg`` at full
    extension, losing ``carrying_angle_fade`` of it by 90 deg of flexion (the anatomical carrying
    angle's two thirds; the real arms' angle to the IMU's plane keeps it), plus, at times ``t``, a
    slow random wander of ``forearm_wander_deg`` (std; its own random stream (seed, 17))."""
    fade = 1.0 - cfg.carrying_angle_fade * np.clip(np.asarray(flexion) / (np.pi / 2), 0.0, 1.0)
    angle = math.radians(cfg.carrying_angle_deg) * fade
    if t is not None and cfg.forearm_wander_deg > 0:
        wander = np.sqrt(0.5) * _sines(np.random.default_rng([cfg.seed, 17]), t, (0.05, 0.3), 4)  # std 1
        angle = angle + math.radians(cfg.forearm_wander_deg) * wander
    return angle


def _sines(rng, t, bands: tuple[float, float], terms: int) -> np.ndarray:
    """A smooth random signal at times ``t`` (s): the sum of ``terms`` unit sines with frequencies
    drawn from ``bands`` (Hz) and random phases (each term draws its frequency, then its phase)."""
    t = np.asarray(t, float)
    out = np.zeros(len(t))
    for _ in range(terms):
        f, phase = rng.uniform(*bands), rng.uniform(0, 2 * np.pi)
        out += np.sin(2 * np.pi * f * t + phase)
    return out


def tracker_error(cfg: SimulationConfig, t) -> np.ndarray:
    """The tracker's correlated pixel error at frame times ``t`` (px, (N, 2)) for camera.csv written
    without video: a steady offset (``tracker_offset_px`` per axis, std) and a slow drift
    (``tracker_drift_px`` per axis, std; sums of sines between 0.1 and 0.8 Hz). Its own random
    stream (seed, 19): sessions without it are unchanged."""
    t = np.asarray(t, float)
    out = np.zeros((len(t), 2))
    if cfg.tracker_offset_px <= 0 and cfg.tracker_drift_px <= 0:
        return out
    rng = np.random.default_rng([cfg.seed, 19])
    out += rng.normal(size=2) * cfg.tracker_offset_px
    for axis in range(2):
        out[:, axis] += cfg.tracker_drift_px * np.sqrt(0.5) * _sines(rng, t, (0.1, 0.8), 4)  # std 1
    return out


def _sway(cfg: SimulationConfig, t) -> np.ndarray:
    """The shoulder's sway with the trunk at times ``t`` (m, S): smooth, below 0.4 Hz, at most
    ``shoulder_sway_m`` from the rest point, mostly forwards and back (x) with some sideways (y).
    Its own random stream (seed, 16): sessions without sway are unchanged by it."""
    t = np.asarray(t, float)
    if cfg.shoulder_sway_m <= 0:
        return np.zeros((len(t), 3))
    rng = np.random.default_rng([cfg.seed, 16])
    out = np.zeros((len(t), 3))
    for axis, share in ((0, 1.0), (1, 0.5)):
        out[:, axis] = share * _sines(rng, t, (0.08, 0.4), 3) / 3.0
    return cfg.shoulder_sway_m * out


def _joints(cfg: SimulationConfig, R, flexion, geom, t=None, u0=None):
    """True shoulder, elbow and wrist in S. The shoulder joint moves with the humerus as real arms'
    joints do (``shoulder_rhythm`` times :data:`models.arm.REAL_ARM_RHYTHM`, from where it was with
    the humerus along ``u0``, the first sample's: S's origin), rises (and moves slightly forward and
    out) with arm elevation by ``shoulder_motion_m``, and sways with the trunk (at times ``t``); the
    4-DOF model assumes it fixed. With a carrying angle the forearm leaves the flexion plane
    (``models.arm``'s deviation)."""
    elevation = np.arccos(np.clip(-R[:, 2, 0], -1.0, 1.0))
    direction = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    shoulder = cfg.shoulder_motion_m * (elevation / (np.pi / 2))[:, None] * direction
    if cfg.shoulder_rhythm:
        rh = REAL_ARM_RHYTHM
        u0 = R[0, :, 0] if u0 is None else np.asarray(u0, float)
        rhythm = ShoulderRhythm(*(np.asarray(a, float) for a in (rh["matrix"], u0, rh["lower"], rh["upper"])))
        shoulder = shoulder + cfg.shoulder_rhythm * np.asarray(rhythm.displacement(R[:, :, 0]))
    if t is not None:
        shoulder = shoulder + _sway(cfg, t)
    elbow = np.asarray(_elbow(R, geom))
    wrist = np.asarray(_wrist(R, flexion, geom, carrying_angle(cfg, flexion, t)))
    return shoulder, shoulder + elbow, shoulder + wrist


def in_view(px, depth, width: int, height: int, margin: float = 4.0) -> np.ndarray:
    """Points a camera sees: in front of it (depth > 0.1 m) and ``margin`` px inside the image."""
    px = np.asarray(px)
    return (
        (np.asarray(depth) > 0.1)
        & (px[..., 0] > margin)
        & (px[..., 0] < width - margin)
        & (px[..., 1] > margin)
        & (px[..., 1] < height - margin)
    )


def _band_centre(cfg: SimulationConfig, elbow, wrist):
    """Where the tracked band's centre is: ``band_offset_m`` up the forearm from the wrist joint."""
    forearm = wrist - elbow
    return wrist - cfg.band_offset_m * forearm / np.linalg.norm(forearm, axis=-1, keepdims=True)


def _interp_truth(t_query, t, R, flexion):
    Rq = np.asarray(_interpolate(t_query, t, R))
    return Rq, np.interp(t_query, t, flexion)
