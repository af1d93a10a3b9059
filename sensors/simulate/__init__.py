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
- **The real arm's traits** (``REAL_ARM``, by default; ``IDEAL_ARM`` is the 4-DOF model's arm): the
  forearm out of the sensor's flexion plane (13.5°, wandering 5°), the strap 3° off the humerus, the
  shoulder joint rising with elevation and swaying with the trunk, sized on the shared real arms;
  without video, ``camera.csv``'s pixels err as the tracker does on a real arm (a steady offset, a
  slow drift, 0.4 px of white noise; the ideal arm's camera: 1.5 px of white noise).
- **Camera** (30 Hz) in front of the subject with the real lens of ``../shared/data/opencv-calib``
  (K and distortion of OpenCV's own calibration), looking at the arm's workspace.
- **Video**: a cluttered room (furniture-like blocks, posters, distractors of other hues), the
  subject's torso, head and arm, and a green band around the wrist, with sensor noise, slow lighting
  changes and MJPG compression. ``truth_camera.csv`` gives the wrist's true pixel per frame.
"""

from sensors.simulate.config import IDEAL_ARM as IDEAL_ARM
from sensors.simulate.config import LIVING_ROOM as LIVING_ROOM
from sensors.simulate.config import REAL_ARM as REAL_ARM
from sensors.simulate.config import REALISTIC_SETUP as REALISTIC_SETUP
from sensors.simulate.config import UNMODELLED_ERRORS as UNMODELLED_ERRORS
from sensors.simulate.config import Simulation as Simulation
from sensors.simulate.config import SimulationConfig as SimulationConfig
from sensors.simulate.exercises import EXERCISES as EXERCISES
from sensors.simulate.hostile import HOSTILE_KINDS as HOSTILE_KINDS
from sensors.simulate.hostile import hostile_session as hostile_session
from sensors.simulate.motion import heading_drift as heading_drift
from sensors.simulate.motion import inertial_signals as inertial_signals
from sensors.simulate.motion import noisy_pixels as noisy_pixels
from sensors.simulate.session import simulate as simulate
from sensors.simulate.session import truth_camera_table as truth_camera_table
from sensors.simulate.session import write_simulation as write_simulation

__all__ = [
    "IDEAL_ARM",
    "REAL_ARM",
    "LIVING_ROOM",
    "UNMODELLED_ERRORS",
    "REALISTIC_SETUP",
    "EXERCISES",
    "SimulationConfig",
    "Simulation",
    "simulate",
    "write_simulation",
    "truth_camera_table",
    "heading_drift",
    "inertial_signals",
    "noisy_pixels",
    "HOSTILE_KINDS",
    "hostile_session",
]
