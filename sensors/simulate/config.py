"""What defines a synthetic session (SimulationConfig) and what one holds (Simulation); preset error sets."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.camera import PinholeCamera
from sensors.calibration import DEFAULT_DIST, DEFAULT_K
from sensors.session import Session, SessionError
from sensors.simulate.exercises import EXERCISES

SHOULDER_TARGET_BGR = (200, 40, 200)  # magenta (OpenCV hue ~150), far from the band's green


# What a real set-up adds on top of the sensor noise (``--unmodelled-errors``; made for the ideal
# arm, whose values of the first two it sets; on the real arm it sets them lower): a 2 deg sensor
# mounting error, 2 cm of shoulder-girdle motion per 90 deg of elevation, and a camera pose
# calibrated to 0.5 deg / 1 cm.
UNMODELLED_ERRORS = {
    "mounting_error_deg": 2.0,
    "shoulder_motion_m": 0.02,
    "extrinsics_error_deg": 0.5,
    "extrinsics_error_m": 0.01,
}


# The real arm's traits that the 4-DOF model leaves out, on by default, sized from the shared real
# arms' tuning subjects (examples/simulator_traits.py): the forearm out of the sensor's flexion
# plane (a carrying angle that flexion keeps, wandering a few degrees), the sensor strapped a few
# degrees off the humerus, and the shoulder joint moving with the humerus as the tuning subjects'
# joints do (models.arm.REAL_ARM_RHYTHM: fitted on their motion capture, 1.6 cm RMS of their
# joint's motion left about it) and swaying with the trunk. Without
# video, camera.csv's pixels err as the tracker's do on rendered real arm motion (the tuning
# subjects' 28 rendered trials, docs/concepts/tracker.md): a steady offset per session (1.8 px: the
# band's visible part, beside the hand), a slow drift of 1.0 px per axis and 0.4 px of white noise,
# where the ideal arm's camera has 1.5 px of white noise.
REAL_ARM = {
    "carrying_angle_deg": 13.5,
    "carrying_angle_fade": 0.0,
    "forearm_wander_deg": 5.0,
    "mounting_error_deg": 3.0,
    "shoulder_motion_m": 0.0,
    "shoulder_rhythm": 1.0,
    "shoulder_sway_m": 0.025,
    "pixel_noise_px": 0.4,
    "tracker_offset_px": 1.55,
    "tracker_drift_px": 1.0,
}
# The arm the 4-DOF model describes (``--ideal-arm``): for tests of the maths.
IDEAL_ARM = {
    "carrying_angle_deg": 0.0,
    "carrying_angle_fade": 2.0 / 3.0,
    "forearm_wander_deg": 0.0,
    "mounting_error_deg": 0.0,
    "shoulder_motion_m": 0.0,
    "shoulder_rhythm": 0.0,
    "shoulder_sway_m": 0.0,
    "pixel_noise_px": 1.5,
    "tracker_offset_px": 0.0,
    "tracker_drift_px": 0.0,
}


# A real set-up's systematic errors that a calibration must learn (``--realistic-setup``), on
# whichever arm: arm lengths from a tape measure (up to 1.5 cm off), the camera pose off by 5 mm /
# 0.4 deg, the IMU strapped 3 deg off the humerus, the band's centroid 2 cm up the forearm from the
# wrist joint, the camera's clock 25 ms late. (Before the real arm was the default this preset also
# held the arm's traits: a 10 deg carrying angle losing two thirds by 90 deg of flexion and 2 cm of
# shoulder motion; ``{**IDEAL_ARM, **REALISTIC_SETUP, "carrying_angle_deg": 10.0,
# "shoulder_motion_m": 0.02}`` is that session.)
REALISTIC_SETUP = {
    "length_error_m": 0.015,
    "extrinsics_error_deg": 0.4,
    "extrinsics_error_m": 0.005,
    "mounting_error_deg": 3.0,
    "band_offset_m": 0.02,
    "camera_delay_s": 0.025,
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
    # The real arm's traits that the 4-DOF model does not represent, on by default (REAL_ARM;
    # IDEAL_ARM turns them off; shoulder_sway_m below is one of them):
    mounting_error_deg: float = REAL_ARM["mounting_error_deg"]  # the strap is never along the humerus
    shoulder_motion_m: float = REAL_ARM["shoulder_motion_m"]  # shoulder-girdle lift per 90 deg of elevation
    # the joint moving with the humerus from where it was at the first sample, as real arms' joints
    # do (models.arm.REAL_ARM_RHYTHM, the filters' default shoulder_rhythm), times this
    shoulder_rhythm: float = REAL_ARM["shoulder_rhythm"]
    carrying_angle_deg: float = REAL_ARM["carrying_angle_deg"]  # the forearm out of the flexion plane
    carrying_angle_fade: float = REAL_ARM["carrying_angle_fade"]  # the share of it lost by 90 deg of flexion
    forearm_wander_deg: float = REAL_ARM["forearm_wander_deg"]  # its slow random change (std, below 0.3 Hz)
    # A calibrated camera pose, off by default (see UNMODELLED_ERRORS):
    extrinsics_error_deg: float = 0.0  # session.json's camera pose is a calibration, not the truth
    extrinsics_error_m: float = 0.0
    # A real set-up's systematic errors, off by default (see REALISTIC_SETUP):
    length_error_m: float = 0.0  # session.json's lengths are off by up to this (tape measure)
    band_offset_m: float = 0.0  # the band's centre lies this far up the forearm from the wrist joint
    camera_delay_s: float = 0.0  # camera timestamps are this much later than the capture
    # camera.csv written without video: white noise, and the tracker's correlated error on a real
    # arm (per axis: a steady offset's std, a slow drift's std, below 0.8 Hz; own random stream)
    pixel_noise_px: float = REAL_ARM["pixel_noise_px"]
    tracker_offset_px: float = REAL_ARM["tracker_offset_px"]
    tracker_drift_px: float = REAL_ARM["tracker_drift_px"]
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
    shoulder_sway_m: float = REAL_ARM["shoulder_sway_m"]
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
    # magnetic disturbances ((start_s, seconds, (dx, dy, dz)), ...): a steel object or a magnet near
    # the sensor, a field (in S, units of the earth's) added to the earth's for that long
    mag_disturbances: tuple = ()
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
