"""Physically plausible synthetic sessions with known truth, seeded and reproducible.

What is simulated
-----------------
- **Motion**: a rehabilitation exercise (``EXERCISES``) as smooth repetitions whose period and
  amplitude vary from one repetition to the next, plus slow postural sway. The upper arm is described
  by its elevation ``e`` (angle from hanging down), the plane of elevation ``p`` (0: forward, -90°:
  sideways for the right arm), humeral rotation ``r``, and the elbow flexion α. In the contract's
  ZYX Euler angles: ``R_SM = Rz(p) Ry(90° - e) Rx(r)``; the arm hanging down is pitch 90° (gimbal
  lock), as for every patient at rest. S: x forward, y to the subject's left, z up.
- **IMU** (MT9-like, 100 Hz): Euler angles of ``Rz(b(t)) R_SM Exp(w(t)) Exp(n)``, with n white noise
  (``imu_noise_deg`` per axis), b a heading drift (linear plus random walk) about the vertical, and w
  the soft-tissue wobble of the skin-mounted sensor: a damped 6 Hz response to the segment's angular
  acceleration plus a slow rotation with muscle contraction (flexion).
- **Camera** (30 Hz) in front of the subject with the real lens of ``../shared/data/opencv-calib``
  (K and distortion of OpenCV's own calibration), looking at the arm's workspace.
- **Video**: a cluttered room (furniture-like blocks, posters, distractors of other hues), the
  subject's torso, head and arm, and a green band around the wrist, with sensor noise, slow lighting
  changes and MJPG compression. ``truth_camera.csv`` gives the wrist's true pixel per frame.
"""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import jax
import numpy as np

from models import so3
from models.arm import ArmGeometry, elbow_position, wrist_position
from models.camera import PinholeCamera, look_at, project

from .calibration import DEFAULT_DIST, DEFAULT_K
from .rotations import euler_to_matrix, matrix_to_euler_deg, rotvec_to_matrix
from .session import FORMAT, Session, SessionError, Table, camera_table, write_session, write_table

# Compiled once per shape: eager JAX would compile every primitive separately.
_elbow = jax.jit(elbow_position)
_wrist = jax.jit(wrist_position)
_project = jax.jit(project)
_boxminus = jax.jit(so3.boxminus)
_interpolate = jax.jit(so3.interpolate)
SHOULDER_TARGET_BGR = (200, 40, 200)  # magenta (OpenCV hue ~150), far from the band's green

# What a real set-up adds on top of the sensor noise: a 2 deg sensor mounting error, 2 cm of
# shoulder-girdle motion per 90 deg of elevation, and a camera pose calibrated to 0.5 deg / 1 cm.
UNMODELLED_ERRORS = {
    "mounting_error_deg": 2.0,
    "shoulder_motion_m": 0.02,
    "extrinsics_error_deg": 0.5,
    "extrinsics_error_m": 0.01,
}

# A real set-up's systematic errors that a calibration must learn (``--realistic-setup``): arm
# lengths from a tape measure (up to 1.5 cm off), the camera pose off by 5 mm / 0.4 deg, the IMU
# strapped 3 deg off the humerus, the band's centroid 2 cm up the forearm from the wrist joint, the
# camera's clock 25 ms late, and a forearm that leaves the sensor's flexion plane (a 10 deg
# carrying angle at full extension, less when flexed), with the shoulder girdle moving.
REALISTIC_SETUP = {
    "length_error_m": 0.015,
    "extrinsics_error_deg": 0.4,
    "extrinsics_error_m": 0.005,
    "mounting_error_deg": 3.0,
    "band_offset_m": 0.02,
    "camera_delay_s": 0.025,
    "carrying_angle_deg": 10.0,
    "shoulder_motion_m": 0.02,
}

# A living room instead of a tidy wall: an object of nearby hue moving near the band, someone's
# hand passing in front of the wrist (0.5-1 s), a lamp switched off and on (brightness and colour),
# someone walking past in front of the camera, and an object of the band's own colour family (4
# hue units off) carried slowly straight across the band.
LIVING_ROOM = {
    "distractor_hue_offset": 15,
    "occlusions": ((2.0, 0.6), (5.0, 1.0)),
    "lighting_changes": ((3.5, 0.6, 0.05), (6.5, 1.25, -0.05)),
    "crossings": ((3.0, 1.0),),
    "passes": ((7.0, 1.0),),
}

__all__ = [
    "LIVING_ROOM",
    "UNMODELLED_ERRORS",
    "REALISTIC_SETUP",
    "EXERCISES",
    "SimulationConfig",
    "Simulation",
    "simulate",
    "write_simulation",
    "heading_drift",
    "inertial_signals",
    "noisy_pixels",
    "HOSTILE_KINDS",
    "hostile_session",
]


@dataclass(frozen=True)
class SimulationConfig:
    """Everything that defines a synthetic session. Angles in degrees, lengths in metres."""

    seconds: float = 20.0
    seed: int = 0
    exercise: str = "reach"
    imu_rate_hz: float = 100.0
    camera_rate_hz: float = 30.0
    camera_start_s: float = 0.013  # the streams are not aligned: one clock, different phases
    upper_arm_length: float = 0.30
    forearm_length: float = 0.27
    flexion_limits_deg: tuple[float, float] = (0.0, 149.75)
    imu_noise_deg: float = 1.0
    heading_drift_deg_per_s: float = 0.1
    heading_random_walk_deg: float = 0.15  # per sqrt(s)
    soft_tissue_deg: float = 1.0
    # Error sources the 4-DOF model does not represent, off by default (see UNMODELLED_ERRORS):
    mounting_error_deg: float = 0.0  # the sensor's x axis is never exactly along the humerus
    shoulder_motion_m: float = 0.0  # shoulder-girdle lift per 90 deg of arm elevation
    extrinsics_error_deg: float = 0.0  # session.json's camera pose is a calibration, not the truth
    extrinsics_error_m: float = 0.0
    # A real set-up's systematic errors, off by default (see REALISTIC_SETUP):
    length_error_m: float = 0.0  # session.json's lengths are off by up to this (tape measure)
    band_offset_m: float = 0.0  # the band's centre lies this far up the forearm from the wrist joint
    camera_delay_s: float = 0.0  # camera timestamps are this much later than the capture
    carrying_angle_deg: float = 0.0  # the forearm's angle out of the flexion plane at full extension
    pixel_noise_px: float = 1.5  # only for camera.csv written without video
    outlier_fraction: float = 0.0  # camera.csv without video: frames off by outlier_px
    outlier_px: tuple[float, float] = (20.0, 60.0)
    camera_position: tuple[float, float, float] = (1.9, -0.6, 0.1)
    camera_target: tuple[float, float, float] = (0.2, -0.15, -0.2)
    width: int = 640
    height: int = 480
    K: tuple = DEFAULT_K
    dist: tuple = DEFAULT_DIST
    band_radius: float = 0.035
    band_width: float = 0.05
    band_bgr: tuple[int, int, int] = (40, 200, 60)  # saturated green (OpenCV hue ~ 62)
    video: bool = True
    # Scene challenges for the tracker (see LIVING_ROOM); times in s of the session clock.
    distractor_hue_offset: float | None = None  # OpenCV hue units (0-180) from the band's hue
    occlusions: tuple = ()  # ((start_s, duration_s), ...): an occluder covers the band
    # ((start_s, duration_s), ...): someone walks past in front of the camera, from the left edge
    # at start_s to the right edge at start_s + duration_s (a 0.25-image-wide figure)
    crossings: tuple = ()
    # ((t_s, duration_s), ...): an object of pass_hue_offset hue (a green mug) carried straight
    # across the image in front of the arm, over the band's position at t_s
    passes: tuple = ()
    pass_hue_offset: float = 4.0
    lighting_changes: tuple = ()  # ((time_s, gain, warmth), ...): brightness gain, colour cast
    # The shoulder's sway with the trunk (a seated patient leaning, breathing): a slow random
    # displacement in S's horizontal plane, this large at most (m), beside shoulder_motion_m's lift
    shoulder_sway_m: float = 0.0
    # Raw inertial signals in imu.csv (gyr_*, acc_*, mag_* with magnetometer), in the sensor's frame
    # (the device orientation's, without its heading drift and noise): the rate of turn with a
    # constant bias, the specific force of the sensor at sensor_offset_m (m, the humerus frame,
    # from the shoulder joint: on the upper arm's lateral side) with gravity and the shoulder's
    # motion, a unit magnetic field of 60 deg dip (north along S's +y)
    raw_imu: bool = False
    gyro_noise_rad_s: float = 0.01
    gyro_bias_rad_s: float = 0.005  # per axis, at most
    acc_noise_m_s2: float = 0.05
    sensor_offset_m: tuple[float, float, float] = (0.15, 0.0, -0.04)
    magnetometer: bool = False
    mag_noise: float = 0.01  # of the unit field
    # a second target on the shoulder joint: in the video a magenta disc 5 cm across (`armtrack
    # track` follows it from simulation.shoulder_roi); without video camera.csv's shoulder_u,
    # shoulder_v, the projected joint with shoulder_pixel_noise_px
    shoulder_target: bool = False
    shoulder_pixel_noise_px: float = 2.0

    def validate(self) -> SimulationConfig:
        if self.exercise not in EXERCISES:
            raise SessionError(
                f"exercise {self.exercise!r} unknown; expected one of {', '.join(sorted(EXERCISES))}"
            )
        if not self.seconds > 0.5:
            raise SessionError(f"seconds: expected more than 0.5 s, got {self.seconds}")
        return self


@dataclass
class Simulation:
    """A simulated session and its truth. Arrays are numpy; times in s, positions in m (frame S)."""

    config: SimulationConfig
    session: Session
    imu_t: np.ndarray
    R_true: np.ndarray  # (n, 3, 3) true upper-arm orientation at imu_t
    flexion_true: np.ndarray  # (n,) rad
    cam_t: np.ndarray  # true capture times (camera.csv's stamps are camera_delay_s later)
    wrist_pixel: np.ndarray  # (m, 2) true pixel of the band's centre (the wrist unless band_offset_m)
    visible: np.ndarray  # (m,) bool: the band's centre is in the image
    frames: list[np.ndarray] | None = field(default=None, repr=False)
    heading_true: np.ndarray | None = None  # (n,) rad: the IMU's heading error about S's z axis
    camera_true: PinholeCamera | None = None  # the true camera (session.json may carry a calibration)
    band_fraction: np.ndarray | None = None  # (m,) visible fraction of the band's area per frame
    mounting: np.ndarray | None = None  # (3, 3) the sensor on the humerus: it measures R_SM @ mounting
    repetition_profile: np.ndarray | None = None  # (n,) at imu_t: 0 at rest, ~1 at the movement's end

    def repetition_count(self) -> int | None:
        """Completed repetitions of the exercise (``Measures.completed`` of the measures): the profile
        rose past 1/2, fell back and reached rest (below 0.05) before the session ended. None for an
        exercise without a profile."""
        c = self.repetition_profile
        if c is None:
            return None
        count, out = 0, False
        for x in c:
            if x > 0.5:
                out = True
            elif out and x < 0.05:
                count, out = count + 1, False
        return count


# --- exercises --------------------------------------------------------------------------------------


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, scale: float, max_hz: float = 0.4) -> np.ndarray:
    """A smooth random signal (sum of a few low-frequency sines), unit-ish RMS times ``scale``."""
    out = np.zeros_like(t)
    for _ in range(4):
        f = rng.uniform(0.05, max_hz)
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return scale * out / 2.0


def _repetitions(rng: np.random.Generator, t: np.ndarray, period: float) -> np.ndarray:
    """Repetition profile in [0, ~1]: 0 at rest, 1 at the end of the movement, with period and
    amplitude varying by ~10 % from one repetition to the next, and a short hold at both ends."""
    freq = (1.0 / period) * (1.0 + _smooth_noise(rng, t, 0.1, 0.15))
    phase = np.concatenate([[0.0], np.cumsum(0.5 * (freq[1:] + freq[:-1]) * np.diff(t))])
    c = 0.5 * (1.0 - np.cos(2 * np.pi * phase))
    c = c * c * (3.0 - 2.0 * c)  # smoothstep: dwell at rest and at the target
    return c * (1.0 + _smooth_noise(rng, t, 0.08, 0.1))


def _reach(rng, t):
    c = _repetitions(rng, t, 4.5)
    e = 20.0 + 60.0 * c + _smooth_noise(rng, t, 2.0)
    p = -15.0 + _smooth_noise(rng, t, 8.0, 0.1)
    r = -25.0 + 10.0 * c + _smooth_noise(rng, t, 3.0)
    a = 95.0 - 75.0 * c + _smooth_noise(rng, t, 3.0)
    return e, p, r, a, c


def _elbow_flexion(rng, t):
    c = _repetitions(rng, t, 3.5)
    e = 15.0 + 5.0 * c + _smooth_noise(rng, t, 2.0)
    p = -20.0 + _smooth_noise(rng, t, 5.0, 0.1)
    r = -30.0 + _smooth_noise(rng, t, 3.0)
    a = 15.0 + 110.0 * c + _smooth_noise(rng, t, 3.0)
    return e, p, r, a, c


def _abduction(rng, t):
    c = _repetitions(rng, t, 5.0)
    e = 15.0 + 65.0 * c + _smooth_noise(rng, t, 2.0)
    p = -80.0 + 10.0 * c + _smooth_noise(rng, t, 4.0, 0.1)
    r = -80.0 + _smooth_noise(rng, t, 4.0)
    a = 35.0 + 15.0 * c + _smooth_noise(rng, t, 3.0)
    return e, p, r, a, c


def _mixed(rng, t):
    """Reach, then elbow flexion, then abduction, blended smoothly over the session."""
    parts = [f(rng, t) for f in (_reach, _elbow_flexion, _abduction)]
    span = t[-1] - t[0] if len(t) > 1 else 1.0
    centres = t[0] + span * np.array([1 / 6, 1 / 2, 5 / 6])
    w = np.exp(-0.5 * ((t[None, :] - centres[:, None]) / (span / 6.0)) ** 2)
    w /= w.sum(axis=0, keepdims=True)
    return tuple(sum(w[k] * parts[k][j] for k in range(3)) for j in range(5))


def _calibration(rng, t):
    """The camera self-calibration motion (README): slow wide sweeps of the whole arm, elbow near
    straight, so that the wrist covers a large part of the image and of the reach sphere."""
    e = 60.0 + 45.0 * np.sin(2 * np.pi * t / 6.0) + _smooth_noise(rng, t, 3.0)
    p = -30.0 + 40.0 * np.sin(2 * np.pi * t / 4.3 + 1.0) + _smooth_noise(rng, t, 3.0)
    r = -20.0 + _smooth_noise(rng, t, 10.0)
    a = 20.0 + 15.0 * np.sin(2 * np.pi * t / 7.1) + _smooth_noise(rng, t, 3.0)
    return e, p, r, a


def _extremes(rng, t):
    """The poses at the edges of the model (for robustness tests, not an exercise): every 8 s the
    arm goes from hanging straight down (elevation 0°: the sensor's ZYX pitch at +90°, the Euler
    singularity) to straight up (180°) and back, while every 4 s the elbow goes from fully extended
    to fully flexed and back (held near each end; the flexion is clipped to 1° inside the limits).
    The band may leave the camera's view."""
    e = 90.0 - 90.0 * np.cos(2 * np.pi * t / 8.0) + _smooth_noise(rng, t, 1.0)
    p = -40.0 + 30.0 * np.sin(2 * np.pi * t / 11.0) + _smooth_noise(rng, t, 5.0)
    r = -30.0 + _smooth_noise(rng, t, 10.0)
    a = 75.0 + 85.0 * np.tanh(2.0 * np.sin(2 * np.pi * t / 4.0))
    return e, p, r, a


# name -> f(rng, t) -> (elevation, plane, rotation, flexion) in degrees at times t, optionally with
# a 5th item: the repetition profile (0 at rest, ~1 at the end of the movement)
EXERCISES: dict[str, Callable] = {
    "calibration": _calibration,
    "reach": _reach,
    "elbow_flexion": _elbow_flexion,
    "abduction": _abduction,
    "mixed": _mixed,
    "extremes": _extremes,
}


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
        field_S = np.array([0.0, math.cos(dip), -math.sin(dip)])
        mag = np.einsum("tji,j->ti", R_sensor, field_S) + rng.normal(size=(n, 3)) * cfg.mag_noise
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


def carrying_angle(cfg: SimulationConfig, flexion) -> np.ndarray:
    """The true forearm's deviation out of the flexion plane (rad): ``carrying_angle_deg`` at full
    extension, falling to a third of it at 90 deg of flexion and beyond (as the carrying angle does)."""
    fade = 1.0 - (2.0 / 3.0) * np.clip(np.asarray(flexion) / (np.pi / 2), 0.0, 1.0)
    return math.radians(cfg.carrying_angle_deg) * fade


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
        for _ in range(3):
            f, phase = rng.uniform(0.08, 0.4), rng.uniform(0, 2 * np.pi)
            out[:, axis] += share * np.sin(2 * np.pi * f * t + phase) / 3.0
    return cfg.shoulder_sway_m * out


def _joints(cfg: SimulationConfig, R, flexion, geom, t=None):
    """True shoulder, elbow and wrist in S. The shoulder joint rises (and moves slightly forward and
    out) with arm elevation, as the shoulder girdle does, and sways with the trunk (at times ``t``);
    the 4-DOF model assumes it fixed. With a carrying angle the forearm leaves the flexion plane
    (``models.arm``'s deviation)."""
    elevation = np.arccos(np.clip(-R[:, 2, 0], -1.0, 1.0))
    direction = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    shoulder = cfg.shoulder_motion_m * (elevation / (np.pi / 2))[:, None] * direction
    if t is not None:
        shoulder = shoulder + _sway(cfg, t)
    elbow = np.asarray(_elbow(R, geom))
    wrist = np.asarray(_wrist(R, flexion, geom, carrying_angle(cfg, flexion)))
    return shoulder, shoulder + elbow, shoulder + wrist


def _band_centre(cfg: SimulationConfig, elbow, wrist):
    """Where the tracked band's centre is: ``band_offset_m`` up the forearm from the wrist joint."""
    forearm = wrist - elbow
    return wrist - cfg.band_offset_m * forearm / np.linalg.norm(forearm, axis=-1, keepdims=True)


def _interp_truth(t_query, t, R, flexion):
    Rq = np.asarray(_interpolate(t_query, t, R))
    return Rq, np.interp(t_query, t, flexion)


def simulate(config: SimulationConfig | None = None, **overrides) -> Simulation:
    """Simulate a session (in memory). Keyword overrides replace fields of ``config``."""
    cfg = replace(config or SimulationConfig(), **overrides).validate()
    rng = np.random.default_rng(cfg.seed)
    imu_t = np.arange(0.0, cfg.seconds, 1.0 / cfg.imu_rate_hz)
    R_true, flexion, profile = _arm_truth(cfg, rng, imu_t)
    euler_deg, heading, mount, R_sensor = _imu_measurements(cfg, rng, imu_t, R_true, flexion)
    geom = ArmGeometry.from_degrees(cfg.upper_arm_length, cfg.forearm_length, cfg.flexion_limits_deg)
    shoulder, elbow, wrist = _joints(cfg, R_true, flexion, geom, imu_t)

    R_cam, t_cam = (np.asarray(a) for a in look_at(cfg.camera_position, cfg.camera_target))
    cam = PinholeCamera(np.asarray(cfg.K), np.asarray(cfg.dist), R_cam, t_cam, cfg.width, cfg.height)
    # What a calibration of this camera would report: the true pose, slightly off.
    R_cal = R_cam @ _random_rotation(rng, cfg.extrinsics_error_deg)
    offset = rng.normal(size=3)
    t_cal = t_cam + cfg.extrinsics_error_m * offset / np.linalg.norm(offset)
    cam_t = np.arange(cfg.camera_start_s, imu_t[-1], 1.0 / cfg.camera_rate_hz)
    Rc, flex_c = _interp_truth(cam_t, imu_t, R_true, flexion)
    shoulder_c, elbow_c, wrist_c = _joints(cfg, Rc, flex_c, geom, cam_t)
    band_c = _band_centre(cfg, elbow_c, wrist_c)
    wrist_px = np.asarray(_project(cam, band_c))  # what the tracker follows: the band's centre
    depth = (band_c @ R_cam.T + t_cam)[:, 2]
    margin = 4.0
    visible = (
        (depth > 0.1)
        & (wrist_px[:, 0] > margin)
        & (wrist_px[:, 0] < cfg.width - margin)
        & (wrist_px[:, 1] > margin)
        & (wrist_px[:, 1] < cfg.height - margin)
    )

    stated_ul, stated_fl = cfg.upper_arm_length, cfg.forearm_length
    if cfg.length_error_m > 0:  # a tape measure: each length off by up to length_error_m
        stated_ul, stated_fl = np.array([stated_ul, stated_fl]) + rng.uniform(-1, 1, 2) * cfg.length_error_m
    stamps = cam_t + cfg.camera_delay_s  # the camera's clock: late by camera_delay_s
    meta = {
        "format": FORMAT,
        "subject": {
            "upper_arm_length": float(stated_ul),
            "forearm_length": float(stated_fl),
            "elbow_flexion_limits_deg": list(cfg.flexion_limits_deg),
        },
        "imu": {"euler": "zyx-deg", "reference_to_shoulder": np.eye(3).tolist(), "rate_hz": cfg.imu_rate_hz},
        "camera": {
            "width": cfg.width,
            "height": cfg.height,
            "K": [list(r) for r in cfg.K],
            "dist": list(cfg.dist),
            "R": R_cal.tolist(),
            "t": t_cal.tolist(),
            "rate_hz": cfg.camera_rate_hz,
        },
        "simulation": {"generator": "armtrack.sensors.simulate", **_jsonable(asdict(cfg))},
    }
    imu_columns = {"t": imu_t, "roll": euler_deg[:, 0], "pitch": euler_deg[:, 1], "yaw": euler_deg[:, 2]}
    if cfg.raw_imu:
        offset = np.asarray(cfg.sensor_offset_m, float)
        imu_columns.update(_raw_imu(cfg, imu_t, R_sensor, shoulder + R_true @ offset))
        meta["imu"]["lever_arm_m"] = (mount.T @ offset).tolist()
    imu = Table(imu_columns)
    truth = Table(
        {
            "t": imu_t,
            **{f"elbow_{a}": elbow[:, i] for i, a in enumerate("xyz")},
            **{f"wrist_{a}": wrist[:, i] for i, a in enumerate("xyz")},
            **{f"shoulder_{a}": shoulder[:, i] for i, a in enumerate("xyz")},
        },
        {"elbow_flexion_deg": [repr(float(x)) for x in np.degrees(flexion)]},
    )
    frames = None
    camera = None
    band_fraction = visible.astype(float)
    if cfg.video:
        frames, roi, band_fraction, shoulder_roi = _render(cfg, rng, cam, Rc, flex_c, geom, visible, cam_t)
        meta["video"] = "video.avi"
        meta["video_fps"] = cfg.camera_rate_hz
        meta["video_t0"] = float(stamps[0])
        meta["simulation"]["band_roi"] = roi
        if shoulder_roi is not None:
            meta["simulation"]["shoulder_roi"] = shoulder_roi
    else:
        noisy, outliers = noisy_pixels(
            rng, wrist_px, cfg.pixel_noise_px, cfg.outlier_fraction, cfg.outlier_px
        )
        meta["simulation"]["outlier_frames"] = np.flatnonzero(outliers).tolist()
        noisy[~visible] = np.nan
        shoulder_px = None
        if cfg.shoulder_target:  # its own random stream (seed, 18)
            shoulder_px = np.asarray(_project(cam, shoulder_c), float)
            noise = np.random.default_rng([cfg.seed, 18]).normal(size=shoulder_px.shape)
            shoulder_px = shoulder_px + noise * cfg.shoulder_pixel_noise_px
        camera = camera_table(stamps, noisy, shoulder_uv=shoulder_px)
    session = Session(meta, imu, camera, truth)
    return Simulation(
        cfg,
        session,
        imu_t,
        R_true,
        flexion,
        cam_t,
        wrist_px,
        visible,
        frames,
        heading,
        cam,
        band_fraction,
        mount,
        profile,
    )


def _jsonable(d):
    return {
        k: ([list(x) if isinstance(x, tuple) else x for x in v] if isinstance(v, tuple) else v)
        for k, v in d.items()
    }


# --- rendering --------------------------------------------------------------------------------------


def _background(cfg: SimulationConfig, rng: np.random.Generator) -> np.ndarray:
    h, w = cfg.height, cfg.width
    y = np.linspace(0, 1, h)[:, None, None]
    wall = np.array([150, 160, 175]) * (0.85 + 0.15 * y) + np.zeros((h, w, 3))
    img = wall.astype(np.uint8)
    band_hue = _hue(cfg.band_bgr)
    # Furniture, posters, shelves: colours well away from the band's hue.
    for _ in range(28):
        colour = _random_colour(rng, band_hue, min_gap=30)
        x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
        x1, y1 = x0 + int(rng.integers(20, 180)), y0 + int(rng.integers(15, 140))
        if rng.random() < 0.7:
            cv2.rectangle(img, (x0, y0), (x1, y1), colour, -1)
        else:
            cv2.circle(img, (x0, y0), int(rng.integers(8, 50)), colour, -1)
    for _ in range(15):
        colour = _random_colour(rng, band_hue, min_gap=30)
        p0 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        p1 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.line(img, p0, p1, colour, int(rng.integers(1, 5)))
    # A distractor of nearby hue (a plant pot) in a corner the arm does not reach.
    cv2.circle(img, (int(w * 0.93), int(h * 0.1)), 18, _bgr_from_hsv(band_hue + 22, 200, 170), -1)
    return img


def _hue(bgr) -> int:
    return int(cv2.cvtColor(np.uint8([[bgr]]), cv2.COLOR_BGR2HSV)[0, 0, 0])


def _bgr_from_hsv(h, s, v) -> tuple[int, int, int]:
    px = cv2.cvtColor(np.uint8([[[int(h) % 180, int(s), int(v)]]]), cv2.COLOR_HSV2BGR)[0, 0]
    return tuple(int(c) for c in px)


def _random_colour(rng, avoid_hue: int, min_gap: int) -> tuple[int, int, int]:
    while True:
        h = int(rng.integers(0, 180))
        if min(abs(h - avoid_hue), 180 - abs(h - avoid_hue)) >= min_gap:
            return _bgr_from_hsv(h, rng.integers(30, 220), rng.integers(60, 230))


def _band_outline(wrist, forearm_dir, cfg: SimulationConfig, n: int = 16) -> np.ndarray:
    """3D points on the rims of the band: a short cylinder around the forearm at the wrist."""
    d = forearm_dir / np.linalg.norm(forearm_dir)
    a = np.cross(d, [0.0, 0.0, 1.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(d, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(d, a)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = cfg.band_radius * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)
    half = 0.5 * cfg.band_width * d
    return np.concatenate([wrist + half + ring, wrist - half + ring])


def _lighting(cfg: SimulationConfig, t: float) -> tuple[float, float]:
    gain, warmth = 1.0, 0.0
    for t0, g, w in sorted(cfg.lighting_changes):
        if t >= t0:
            gain, warmth = g, w
    return gain, warmth


def _occluded(cfg: SimulationConfig, t: float) -> float:
    """How far an occluder has slid over the band (0: clear, 1: covered); 2 frames to slide."""
    slide = 2.0 / cfg.camera_rate_hz
    cover = 0.0
    for t0, d in cfg.occlusions:
        cover = max(cover, min(1.0, max(0.0, min(t - t0 + slide, t0 + d - t + slide) / slide)))
    return cover


def _render(cfg, rng, cam, Rc, flex_c, geom, visible, cam_t):
    """Render the video frames; returns the frames, the band's bounding box in the first frame, and
    the visible fraction of the band per frame."""
    background = _background(cfg, rng)
    shoulder_c, elbow, wrist = _joints(cfg, Rc, flex_c, geom, cam_t)
    forearm = wrist - elbow
    unit = forearm / np.linalg.norm(forearm, axis=-1, keepdims=True)
    hand_start = wrist + (0.5 * cfg.band_width + 0.035) * unit
    hand = wrist + 0.11 * unit
    R_cam, t_cam = np.asarray(cam.R), np.asarray(cam.t)
    torso = np.array([[0.0, 0.05, 0.05], [0.0, 0.38, 0.05], [0.02, 0.33, -0.55], [0.02, 0.02, -0.55]])
    head = np.array([0.0, 0.19, 0.28])
    fixed_px = np.asarray(_project(cam, np.vstack([torso, head[None]])))
    shoulder_px = np.asarray(_project(cam, shoulder_c))
    m = len(Rc)
    band = _band_centre(cfg, elbow, wrist)
    band_pts = np.stack([_band_outline(band[k], forearm[k], cfg) for k in range(m)])
    band_px = np.asarray(_project(cam, band_pts.reshape(-1, 3))).reshape(m, -1, 2)
    arm_px = np.asarray(_project(cam, np.stack([elbow, wrist, hand_start, hand], 1).reshape(-1, 3)))
    arm_px = arm_px.reshape(m, 4, 2)
    depth = lambda X: (X @ R_cam.T + t_cam)[..., 2]  # noqa: E731
    f = float(cam.K[0, 0])
    skin, shirt = (120, 160, 215), (110, 70, 60)
    noise = np.empty((cfg.height, cfg.width, 3), np.uint8)
    frames = []
    fractions = np.zeros(m)
    roi = None
    light_phase = rng.uniform(0, 2 * np.pi)
    band_hue = _hue(cfg.band_bgr)
    if cfg.distractor_hue_offset is not None:
        distractor_bgr = _bgr_from_hsv(band_hue + cfg.distractor_hue_offset, 200, 190)
    label = np.zeros((cfg.height, cfg.width), np.uint8)
    shoulder_roi = None
    for k in range(m):
        img = background.copy()
        label[:] = 0
        cv2.fillConvexPoly(img, np.round(fixed_px[:4]).astype(np.int32), shirt)
        cv2.circle(img, tuple(int(round(c)) for c in fixed_px[4]), int(f * 0.1 / depth(head)), skin, -1)
        sh = tuple(int(round(c)) for c in shoulder_px[k])
        el, wr, hs, ha = (tuple(int(round(c)) for c in arm_px[k, j]) for j in range(4))
        cv2.line(img, sh, el, shirt, max(2, int(f * 0.09 / depth(elbow[k]))))
        cv2.line(img, el, wr, skin, max(2, int(f * 0.065 / depth(wrist[k]))))
        if cfg.shoulder_target:  # a magenta sticker on the shoulder joint, 5 cm across
            r_px = max(3, int(round(f * 0.025 / depth(shoulder_c[k]))))
            cv2.circle(img, sh, r_px, SHOULDER_TARGET_BGR, -1, lineType=cv2.LINE_AA)
            if shoulder_roi is None:  # the inner half of its box in the first frame
                shoulder_roi = [sh[0] - r_px // 2, sh[1] - r_px // 2, max(2, r_px), max(2, r_px)]
        hull = cv2.convexHull(np.round(band_px[k] * 16).astype(np.int32))
        hand_in_front = depth(hand[k]) < depth(wrist[k])
        if not hand_in_front:
            cv2.line(img, hs, ha, skin, max(2, int(f * 0.035 / depth(hand[k]))))
        if visible[k]:
            cv2.fillConvexPoly(img, hull, cfg.band_bgr, lineType=cv2.LINE_AA, shift=4)
            cv2.fillConvexPoly(label, hull, 1, shift=4)
            if roi is None:
                # The inner half of the band's bounding box, as a user would draw it.
                x, y, w, h = cv2.boundingRect(hull // 16)
                roi = [int(x + w // 4), int(y + h // 4), max(2, w // 2), max(2, h // 2)]
        band_area = max(int(cv2.countNonZero(label)), 1) if visible[k] else 0
        if hand_in_front:
            cv2.line(img, hs, ha, skin, max(2, int(f * 0.035 / depth(hand[k]))))
            cv2.line(label, hs, ha, 0, max(2, int(f * 0.035 / depth(hand[k]))))
        bx, by, bw, bh = cv2.boundingRect(hull // 16)
        centre = np.array([bx + bw / 2, by + bh / 2])
        if cfg.distractor_hue_offset is not None:
            # A ball of nearby hue circling the wrist at 1.5-3 band sizes (someone playing nearby).
            ang = 2 * np.pi * 0.25 * cam_t[k]
            radius = (1.5 + 0.75 * (1 + np.sin(0.7 * cam_t[k]))) * max(bw, bh, 12)
            c = centre + radius * np.array([np.cos(ang), np.sin(ang)])
            r_px = int(0.6 * max(bw, bh, 12))
            cv2.circle(img, (int(c[0]), int(c[1])), r_px, distractor_bgr, -1, lineType=cv2.LINE_AA)
        cover = _occluded(cfg, cam_t[k])
        if cover > 0:
            # Another hand passes in front of the wrist, sliding in from the left.
            size = 1.6 * max(bw, bh, 12)
            x1 = int(centre[0] - size + 2 * size * cover)
            x0 = x1 - int(3 * size)
            y0, y1 = int(centre[1] - size), int(centre[1] + size)
            cv2.rectangle(img, (x0, y0), (x1, y1), (95, 130, 180), -1)
            cv2.rectangle(label, (x0, y0), (x1, y1), 0, -1)
        for t0, d in cfg.crossings:
            # Someone walking past: a dark figure crossing the whole image in front of the arm.
            u = (cam_t[k] - t0) / d
            if 0.0 <= u <= 1.0:
                wide = int(0.25 * cfg.width)
                x0 = int(-wide + u * (cfg.width + wide))
                cv2.rectangle(img, (x0, 0), (x0 + wide, cfg.height), (60, 62, 70), -1)
                cv2.rectangle(label, (x0, 0), (x0 + wide, cfg.height), 0, -1)
        for t0, d in cfg.passes:
            # An object of the band's colour family carried across, over the band at t0.
            if abs(cam_t[k] - t0) <= d / 2:
                k0 = int(np.argmin(np.abs(cam_t - t0)))
                bx0, by0, bw0, bh0 = cv2.boundingRect(np.round(band_px[k0]).astype(np.int32))
                at = np.array([bx0 + bw0 / 2, by0 + bh0 / 2])
                speed = np.array([0.12, -0.06]) * cfg.width / d  # carried: ~85 px/s at 640 px
                c = at + speed * (cam_t[k] - t0)
                r_px = int(0.9 * max(bw0, bh0, 12))
                pass_bgr = _bgr_from_hsv(band_hue + cfg.pass_hue_offset, 190, 180)
                cv2.circle(img, (int(c[0]), int(c[1])), r_px, pass_bgr, -1, lineType=cv2.LINE_AA)
                cv2.circle(label, (int(c[0]), int(c[1])), r_px, 0, -1)
        fractions[k] = cv2.countNonZero(label) / band_area if band_area else 0.0
        gain = 1.0 + 0.06 * math.sin(2 * math.pi * 0.07 * k / cfg.camera_rate_hz + light_phase)
        lamp, warmth = _lighting(cfg, cam_t[k])
        if lamp != 1.0 or warmth != 0.0:
            img = cv2.multiply(img, np.array([lamp * (1 - warmth), lamp, lamp * (1 + warmth), 0.0]))
        cv2.randn(noise, (128, 128, 128), (3, 3, 3))
        frames.append(cv2.addWeighted(img, gain, noise, 1.0, -128.0))
    return frames, roi, fractions, shoulder_roi


def write_simulation(sim: Simulation, folder: str | Path, overwrite: bool = False) -> Path:
    """Write a simulated session folder: the contract's files, the video, and ``truth_camera.csv``
    (true wrist pixel and visibility per video frame)."""
    folder = Path(folder)
    if (folder / "session.json").exists() and not overwrite:
        raise SessionError(f"{folder}: already holds a session; choose another folder")
    folder.mkdir(parents=True, exist_ok=True)
    if sim.frames is not None:
        tmp = folder / ".video.tmp.avi"
        writer = cv2.VideoWriter(
            str(tmp),
            cv2.VideoWriter_fourcc(*"MJPG"),
            sim.config.camera_rate_hz,
            (sim.config.width, sim.config.height),
        )
        if not writer.isOpened():
            raise OSError(f"{tmp}: OpenCV cannot write MJPG video here")
        for frame in sim.frames:
            writer.write(frame)
        writer.release()
        tmp.replace(folder / sim.session.meta["video"])
    write_table(
        folder / "truth_camera.csv",
        Table(
            {
                "t": sim.cam_t + sim.config.camera_delay_s,
                "u": sim.wrist_pixel[:, 0],
                "v": sim.wrist_pixel[:, 1],
            },
            {
                "visible": [str(int(v)) for v in sim.visible],
                "band_fraction": [f"{x:.3f}" for x in sim.band_fraction],
            },
        ),
    )
    return write_session(sim.session, folder)


# --- hostile sessions (robustness tests) -------------------------------------------------------------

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
    cutting, and sessions of new lengths would compile the simulator's JAX parts anew)."""
    return simulate(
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
