"""Virtual sensors on a real arm: a complete armtrack session from an imported marker trial.

The arm's motion is real (a lab's optical recording); the sensors are synthesised from it, as
biomechanics tools validate inertial pipelines on optical data:

- **IMU** on the upper-arm cluster, one sample per mocap frame (or resampled to ``imu_rate_hz``:
  slerp of the orientation). Its axes in the cluster frame: x from
  the glenohumeral centre to the elbow, y along the elbow's flexion axis (``"epicondyles"``: lateral
  to medial epicondyle; ``"functional"``: the SARA axis of the upper-arm and forearm clusters;
  ``"fitted"``: normal to the plane through x that best holds the forearm's directions over the
  trial), z = x × y, the
  sign chosen so that flexion is positive, as the 4-DOF model assumes. Orientation: the cluster's
  (low-pass filtered) rotation with :mod:`sensors.simulate`'s heading drift and white noise; rate of
  turn from its derivative; specific force from the cluster centroid's twice-differentiated,
  low-pass filtered trajectory with gravity (9.81 m/s², -z of S), in M; the centroid's mean place
  in M from the glenohumeral centre is session.json's ``imu.lever_arm_m``.
- **Camera** with the shared real lens (``sensors.calibration.DEFAULT_K``/``DEFAULT_DIST``) at
  ``camera_distance_m`` from the arm's workspace, in front of the subject (azimuth 0: along +x of S;
  90: towards the other shoulder), the true wrist projected with pixel noise and outliers; frames
  where the wrist leaves the image are gaps, and ``gap_fraction`` of the frames are lost in
  0.2-1 s gaps (the band occluded).
- **Video** (``video=True``, :func:`virtual_video`): instead of the projected wrist, the trial's
  kinematics rendered through the same camera by the simulator's renderer: the torso from the two
  acromion clusters (down to the hips, 55 cm below), the head above their midpoint, the upper arm
  from the glenohumeral centre, the forearm, the hand and the band at the wrist, the shoulder target
  where asked, in the simulator's room with its lighting, and ``occlusions`` (another hand sliding
  over the band) and a circling look-alike (``distractor``) where asked. ``camera.csv`` is then
  made by ``armtrack track`` from ``video.avi``; ``truth_camera.csv`` gives the band's true pixel.
- ``session.json`` with the measured segment lengths, or lengths as a tape measure gives them
  (``taped_lengths_cm``: uniform error within ± that bound).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace

import jax
import numpy as np
from scipy.signal import butter, filtfilt

from models import so3
from models.arm import ArmGeometry
from models.camera import PinholeCamera, look_at, project

from ..calibration import DEFAULT_DIST, DEFAULT_K
from ..rotations import matrix_to_euler_deg, rotvec_to_matrix
from ..session import FORMAT, Session, Table, camera_table
from ..simulate import heading_drift, inertial_signals, noisy_pixels
from ..simulate.motion import in_view
from .convert import MocapTrial, arc_distance
from .readers import MocapError

__all__ = [
    "VirtualSensors",
    "VirtualVideo",
    "virtual_session",
    "virtual_video",
    "sensor_axes",
    "GRAVITY",
    "FLEXION_AXES",
]

FLEXION_AXES = ("epicondyles", "functional", "fitted")

GRAVITY = 9.81  # m/s^2, along -z of S
_project = jax.jit(project)
_interpolate = jax.jit(so3.interpolate)


@dataclass(frozen=True)
class VirtualSensors:
    """Options of the synthesised sensors. Angles in degrees, lengths in m, rates in Hz."""

    seed: int = 0
    flexion_axis: str = "epicondyles"  # or "functional" (SARA), "fitted"
    imu_rate_hz: float | None = None  # None: one sample per mocap frame
    imu_noise_deg: float = 1.0
    heading_drift_deg_per_s: float = 0.1
    heading_random_walk_deg: float = 0.15  # per sqrt(s)
    gyro_noise_rad_s: float = 0.01
    acc_noise_m_s2: float = 0.05
    # a magnetometer (imu.csv's mag_*): a unit field of 60 deg dip, magnetic north along S's +y (the
    # IMU's reference frame is S here), with mag_noise on each axis; its own random stream, so
    # that the other signals are the same with it or without
    magnetometer: bool = False
    mag_noise: float = 0.01
    lowpass_hz: float = 6.0  # of the cluster's pose before differentiation
    camera_rate_hz: float = 30.0
    camera_start_s: float = 0.013
    camera_distance_m: float = 2.0
    camera_azimuth_deg: float = 0.0
    camera_height_m: float = 0.0
    pixel_noise_px: float = 1.5
    outlier_fraction: float = 0.0
    outlier_px: tuple[float, float] = (20.0, 60.0)
    gap_fraction: float = 0.0  # of camera frames lost, in gaps of 0.2-1 s (the band occluded)
    # a second target on the shoulder: the glenohumeral centre projected with pixel_noise_px
    # (camera.csv's shoulder_u, shoulder_v), an ideal sticker that sits on the joint centre
    shoulder_target: bool = False
    taped_lengths_cm: float | None = None
    width: int = 640
    height: int = 480
    # video.avi rendered from the trial instead of camera.csv's projected wrist (its own random
    # stream, so that the IMU is the same with it or without); occlusions ((start_s, seconds), ...)
    # from the trial's first frame; distractor: a ball of nearby hue circling the band
    video: bool = False
    occlusions: tuple = ()
    distractor: bool = False

    def validate(self) -> VirtualSensors:
        if self.flexion_axis not in FLEXION_AXES:
            raise MocapError(f"flexion axis {self.flexion_axis!r}: expected one of {', '.join(FLEXION_AXES)}")
        if not 0.0 <= self.gap_fraction < 0.9:
            raise MocapError(f"gap fraction {self.gap_fraction}: expected 0 <= fraction < 0.9")
        if self.imu_rate_hz is not None and not self.imu_rate_hz > 0:
            raise MocapError(f"IMU rate {self.imu_rate_hz}: expected a positive rate (Hz)")
        if not self.camera_distance_m > 0.3:
            raise MocapError(f"camera distance {self.camera_distance_m} m: expected more than 0.3 m")
        for i, occlusion in enumerate(self.occlusions):
            if len(occlusion) != 2 or not (occlusion[0] >= 0 and occlusion[1] > 0):
                raise MocapError(f"occlusion {i + 1} {occlusion}: expected (start s >= 0, seconds > 0)")
        if (self.occlusions or self.distractor) and not self.video:
            raise MocapError("occlusions and a distractor are drawn in the video: they need video=True")
        return self


def sensor_axes(trial: MocapTrial, flexion_axis: str) -> np.ndarray:
    """Columns: the virtual IMU's x, y, z axes in the upper-arm cluster frame."""
    lm = trial.landmarks_local
    elbow = trial.elbow_local
    if elbow is None:
        elbow = 0.5 * (lm["lateral_epicondyle"] + lm["medial_epicondyle"])
    x = elbow - trial.glenohumeral.local_b
    x /= np.linalg.norm(x)
    if flexion_axis == "epicondyles":
        y = trial.epicondyle_axis_local()
    elif flexion_axis == "functional":
        y = trial.elbow_axis.direction_a
    else:  # "fitted": the normal, about x, of the plane that best holds the forearm's directions
        f = trial.fits["upper_arm"].to_local(trial.wrist) - elbow
        f = f[~np.isnan(f).any(-1)]
        f -= np.outer(f @ x, x)
        w, V = np.linalg.eigh(f.T @ f)
        y = V[:, 1] if abs(V[:, 0] @ x) > 0.9 else V[:, 0]  # smallest in the plane normal to x
    y = y - (y @ x) * x
    y /= np.linalg.norm(y)
    M = np.stack([x, y, np.cross(x, y)], axis=1)
    R = trial.fits["upper_arm"].R @ M
    f = np.einsum("tji,tj->ti", R, trial.wrist - trial.elbow)
    if np.nanmedian(np.arctan2(f[:, 2], f[:, 0])) < 0:  # flexion must be positive about y
        M[:, 1:] *= -1.0
    return M


def _lowpass(x: np.ndarray, rate_hz: float, cutoff_hz: float) -> np.ndarray:
    b, a = butter(2, cutoff_hz / (0.5 * rate_hz))
    return filtfilt(b, a, x, axis=0, padlen=min(len(x) - 1, 3 * max(len(a), len(b))))


def _nearest_rotation(R: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(R)
    d = np.sign(np.linalg.det(U @ Vt))
    U[..., :, 2] *= d[..., None]
    return U @ Vt


def _gaps(rng: np.random.Generator, t: np.ndarray, fraction: float) -> np.ndarray:
    """Frames lost in whole gaps of 0.2-1 s until ``fraction`` of them is lost."""
    lost = np.zeros(len(t), bool)
    for _ in range(1000):
        if lost.mean() >= fraction:
            break
        start, length = rng.uniform(t[0], t[-1]), rng.uniform(0.2, 1.0)
        lost |= (t >= start) & (t < start + length)
    return lost


def virtual_session(
    trial: MocapTrial, options: VirtualSensors | None = None, video: VirtualVideo | None = None
) -> tuple[Session, dict]:
    """The session (meta, imu, camera, truth) and the model's floors on it (``floors``: shoulder
    displacement, distance of the true wrist from the model's flexion arc for each axis of
    ``FLEXION_AXES``). With ``options.video`` the session has no camera table but a video (``video``:
    the trial's :func:`virtual_video` when already rendered)."""
    cfg = (options or VirtualSensors()).validate()
    rng = np.random.default_rng(cfg.seed)
    fit = trial.fits["upper_arm"]
    ok = fit.valid & trial.valid
    if ok.sum() < 20:
        raise MocapError(
            f"{trial.report.get('trial')}: fewer than 20 frames with the upper arm and all joints"
        )
    first = int(np.flatnonzero(ok)[0])
    imu, imu_meta, M = _virtual_imu(trial, cfg, rng, ok)
    camera, camera_meta, sim = _virtual_camera(trial, cfg, rng)
    video_meta = {}
    if cfg.video:  # the camera is a video to track: camera.csv comes from armtrack track
        view = video if video is not None else virtual_video(trial, cfg)
        camera = None
        video_meta = {"video": "video.avi", "video_fps": cfg.camera_rate_hz, "video_t0": float(view.t[0])}
        sim["band_roi"] = view.band_roi
        if view.shoulder_roi is not None:
            sim["shoulder_roi"] = view.shoulder_roi
    report = trial.report
    ul, fl = report["upper_arm_length_m"], report["forearm_length_m"]
    if cfg.taped_lengths_cm:
        ul += rng.uniform(-1, 1) * cfg.taped_lengths_cm / 100.0
        fl += rng.uniform(-1, 1) * cfg.taped_lengths_cm / 100.0
    truth = trial.truth_table()
    truth.data["t"] = truth["t"] - trial.t[first]
    floors = _floors(trial)
    meta = {
        "format": FORMAT,
        "subject": {
            "upper_arm_length": float(ul),
            "forearm_length": float(fl),
            "elbow_flexion_limits_deg": [0.0, 149.75],
        },
        "imu": imu_meta,
        "camera": camera_meta,
        **video_meta,
        "mocap": dict(report, floors=floors),
        "virtual_sensors": {
            **{k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
            "sensor_axes_in_upper_arm_cluster": M.tolist(),
            **sim,
        },
    }
    return Session(meta, imu, camera, truth), floors


def _virtual_imu(trial: MocapTrial, cfg: VirtualSensors, rng, ok):
    """imu.csv of an Xsens-like sensor on the upper-arm cluster (where the cluster was seen), its
    ``session.json`` block and the sensor's axes in the cluster."""
    fit = trial.fits["upper_arm"]
    first, last = np.flatnonzero(ok)[[0, -1]]
    span = np.arange(first, last + 1)
    rate = float(trial.report["rate_hz"])
    t = trial.t[span] - trial.t[first]
    fill = lambda X: np.stack(  # noqa: E731  (linear over gaps, for the filters)
        [np.interp(t, t[ok[span]], X[span][ok[span], i]) for i in range(X.shape[-1])], -1
    )
    R_cluster = _nearest_rotation(
        _lowpass(fill(fit.R.reshape(-1, 9)), rate, cfg.lowpass_hz).reshape(-1, 3, 3)
    )
    position = _lowpass(fill(fit.p), rate, cfg.lowpass_hz)
    M = sensor_axes(trial, cfg.flexion_axis)
    R_true = R_cluster @ M
    # the accelerometer's place on the arm: the cluster centroid from the glenohumeral centre, in
    # the sensor frame (its mean over the trial; skin motion moves it by millimetres)
    lever_arm = np.einsum("tji,tj->ti", R_true, position - fill(trial.shoulder)).mean(0)
    omega, acc = inertial_signals(t, R_true, position, GRAVITY)
    seen = ok[span]  # the IMU reports only where the cluster was seen
    if cfg.imu_rate_hz and cfg.imu_rate_hz != rate:  # resample: slerp / linear, nearest frame's visibility
        t_imu = np.arange(0.0, t[-1] + 0.5 / cfg.imu_rate_hz, 1.0 / cfg.imu_rate_hz)
        t_imu = t_imu[t_imu <= t[-1]]
        R_true = np.asarray(_interpolate(t_imu, t, R_true), float)
        omega, acc = (np.stack([np.interp(t_imu, t, X[:, i]) for i in range(3)], -1) for X in (omega, acc))
        seen = seen[np.clip(np.rint(t_imu * rate).astype(int), 0, len(t) - 1)]
        t = t_imu
    n = len(t)

    heading = heading_drift(rng, t, cfg.heading_drift_deg_per_s, cfg.heading_random_walk_deg)
    Rz = rotvec_to_matrix(np.stack([np.zeros(n), np.zeros(n), heading], -1))
    noise = rotvec_to_matrix(rng.normal(size=(n, 3)) * math.radians(cfg.imu_noise_deg))
    euler = matrix_to_euler_deg(Rz @ R_true @ noise)
    omega = omega + rng.normal(size=(n, 3)) * cfg.gyro_noise_rad_s
    acc = acc + rng.normal(size=(n, 3)) * cfg.acc_noise_m_s2
    keep = seen
    mag = {}
    if cfg.magnetometer:
        dip = math.radians(60.0)
        field = np.array([0.0, math.cos(dip), -math.sin(dip)])
        m = np.einsum("tji,j->ti", R_true, field)
        m = m + np.random.default_rng([cfg.seed, 23]).normal(size=(n, 3)) * cfg.mag_noise
        mag = {f"mag_{a}": m[keep, i] for i, a in enumerate("xyz")}
    imu = Table(
        {
            "t": t[keep],
            **{k: euler[keep, i] for i, k in enumerate(("roll", "pitch", "yaw"))},
            **{f"gyr_{a}": omega[keep, i] for i, a in enumerate("xyz")},
            **{f"acc_{a}": acc[keep, i] for i, a in enumerate("xyz")},
            **mag,
        }
    )
    meta = {
        "euler": "zyx-deg",
        "reference_to_shoulder": np.eye(3).tolist(),
        "rate_hz": float(cfg.imu_rate_hz or rate),
        "lever_arm_m": lever_arm.tolist(),
    }
    return imu, meta, M


def _camera_view(trial: MocapTrial, cfg: VirtualSensors):
    """The virtual camera (in front of the arm's workspace), its frame times from the trial's first
    frame with the upper arm (s), and the trial's times of the frames with all joints on that clock."""
    fit = trial.fits["upper_arm"]
    first = int(np.flatnonzero(fit.valid & trial.valid)[0])
    valid = trial.valid
    tv = trial.t[valid] - trial.t[first]
    wrist, elbow = trial.wrist[valid], trial.elbow[valid]
    target = 0.5 * (wrist + elbow).mean(0)
    az = math.radians(cfg.camera_azimuth_deg)
    position_cam = target + np.array(
        [cfg.camera_distance_m * math.cos(az), cfg.camera_distance_m * math.sin(az), cfg.camera_height_m]
    )
    R_cam, t_cam = (np.asarray(a, float) for a in look_at(position_cam, target))
    cam = PinholeCamera(np.asarray(DEFAULT_K), np.asarray(DEFAULT_DIST), R_cam, t_cam, cfg.width, cfg.height)
    cam_t = np.arange(cfg.camera_start_s, tv[-1], 1.0 / cfg.camera_rate_hz)
    return cam, cam_t, tv, position_cam


def _at(times, tv, X):
    """``X`` (rows at ``tv``) linearly interpolated at ``times``."""
    return np.stack([np.interp(times, tv, X[:, i]) for i in range(X.shape[-1])], -1)


@dataclass
class VirtualVideo:
    """A trial rendered through the virtual camera: frames (BGR), their times (s, the session's
    clock), the band's true pixel and visible fraction per frame, and the boxes to start tracking."""

    frames: list
    t: np.ndarray
    band_px: np.ndarray  # (m, 2)
    visible: np.ndarray  # (m,) the band's centre in the image, in front of the camera
    band_fraction: np.ndarray  # (m,) of the band's area not covered (by the hand, an occluder)
    band_roi: list | None
    shoulder_roi: list | None


def virtual_video(trial: MocapTrial, options: VirtualSensors | None = None) -> VirtualVideo:
    """The trial's kinematics rendered by the simulator's renderer through the virtual camera of
    :func:`virtual_session` (the same pose and lens), with ``options``' shoulder target, occlusions
    and distractor; seeded by ``(seed, 31)``."""
    from ..simulate import SimulationConfig
    from ..simulate.motion import _band_centre
    from ..simulate.render import render_figure

    cfg = replace(options or VirtualSensors(), video=True).validate()
    cam, cam_t, tv, _ = _camera_view(trial, cfg)
    valid = trial.valid
    shoulder, elbow, wrist = (_at(cam_t, tv, X[valid]) for X in (trial.shoulder, trial.elbow, trial.wrist))
    torso, head = _torso_and_head(trial, cam_t, tv, shoulder)
    scene = SimulationConfig(
        width=cfg.width,
        height=cfg.height,
        camera_rate_hz=cfg.camera_rate_hz,
        shoulder_target=cfg.shoulder_target,
        occlusions=tuple((float(a), float(d)) for a, d in cfg.occlusions),
        distractor_hue_offset=15 if cfg.distractor else None,
        seed=cfg.seed,
    )
    band = _band_centre(scene, elbow, wrist)
    px = np.asarray(_project(cam, band), float)
    depth = (band @ np.asarray(cam.R).T + np.asarray(cam.t))[:, 2]
    visible = in_view(px, depth, cfg.width, cfg.height)
    rng = np.random.default_rng([cfg.seed, 31])
    frames, roi, fraction, shoulder_roi = render_figure(
        scene, rng, cam, shoulder, elbow, wrist, torso, head, visible, cam_t, roi_inside=True
    )
    return VirtualVideo(frames, cam_t, px, visible, fraction, roi, shoulder_roi)


def _torso_and_head(trial: MocapTrial, cam_t, tv, shoulder):
    """The torso's corners ``(m, 4, 3)`` (the two acromion clusters' centres, and 55 cm below them:
    a seated subject's hips) and the head's centre ``(m, 3)`` (26 cm above their midpoint), at the
    frame times; without the other side's cluster, the simulator's torso moved with the shoulder."""
    from ..simulate.render import HEAD, TORSO

    valid = trial.valid
    fits = trial.fits
    both = [fits.get(name) for name in ("acromion", "other_acromion")]
    if any(f is None or f.valid[valid].sum() < 2 for f in both):
        offset = shoulder - trial.shoulder[valid][0]
        return TORSO[None] + offset[:, None], HEAD[None] + offset
    here, there = (_at(cam_t, tv[f.valid[valid]], f.p[valid][f.valid[valid]]) for f in both)
    down = np.array([0.0, 0.0, -0.55])
    torso = np.stack([here, there, there + down, here + down], 1)
    head = 0.5 * (here + there) + np.array([0.0, 0.0, 0.26])
    return torso, head


def _virtual_camera(trial: MocapTrial, cfg: VirtualSensors, rng):
    """camera.csv of a camera looking at the arm (the true wrist projected, with noise, outliers,
    gaps and, where asked, the shoulder target), its ``session.json`` block and what was simulated
    (the outlier and gap frames, the camera's position)."""
    valid = trial.valid
    cam, cam_t, tv, position_cam = _camera_view(trial, cfg)
    R_cam, t_cam = np.asarray(cam.R), np.asarray(cam.t)
    wrist = trial.wrist[valid]
    wrist_c = _at(cam_t, tv, wrist)
    px = np.asarray(_project(cam, wrist_c), float)
    depth = (wrist_c @ R_cam.T + t_cam)[:, 2]
    visible = in_view(px, depth, cfg.width, cfg.height)
    noisy, outliers = noisy_pixels(rng, px, cfg.pixel_noise_px, cfg.outlier_fraction, cfg.outlier_px)
    noisy[~visible] = np.nan
    gaps = _gaps(rng, cam_t, cfg.gap_fraction) if cfg.gap_fraction > 0 else np.zeros(len(cam_t), bool)
    noisy[gaps] = np.nan
    shoulder_px = None
    if cfg.shoulder_target:
        shoulder = trial.shoulder[valid]
        shoulder_c = _at(cam_t, tv, shoulder)
        shoulder_px = np.asarray(_project(cam, shoulder_c), float)
        shoulder_px = shoulder_px + rng.normal(size=shoulder_px.shape) * cfg.pixel_noise_px
    meta = {
        "width": cfg.width,
        "height": cfg.height,
        "K": [list(r) for r in DEFAULT_K],
        "dist": list(DEFAULT_DIST),
        "R": R_cam.tolist(),
        "t": t_cam.tolist(),
        "rate_hz": cfg.camera_rate_hz,
    }
    simulated = {
        "outlier_frames": np.flatnonzero(outliers).tolist(),
        "gap_frames": np.flatnonzero(gaps).tolist(),
        "camera_position_m": position_cam.tolist(),
    }
    return camera_table(cam_t, noisy, shoulder_uv=shoulder_px), meta, simulated


def _floors(trial: MocapTrial) -> dict:
    """What no arm model of a hinge on a fixed shoulder can beat on the trial: the true wrist's
    distance from the flexion arc for each axis of ``FLEXION_AXES`` (cm), the shoulder's
    displacement (cm)."""
    valid, report = trial.valid, trial.report
    elbow, wrist = trial.elbow[valid], trial.wrist[valid]
    floors = {}
    geometry = ArmGeometry.from_degrees(report["upper_arm_length_m"], report["forearm_length_m"])
    for axis in FLEXION_AXES:
        Rm = (trial.fits["upper_arm"].R @ sensor_axes(trial, axis))[valid]
        d = arc_distance(Rm, elbow, wrist, geometry)
        floors[f"arc_distance_{axis}_mean_cm"] = float(100 * d.mean())
        floors[f"arc_distance_{axis}_p95_cm"] = float(100 * np.percentile(d, 95))
    floors["shoulder_displacement_mean_cm"] = report["shoulder_displacement_mean_cm"]
    floors["shoulder_displacement_max_cm"] = report["shoulder_displacement_max_cm"]
    return floors
