"""A synthetic session from a configuration (simulate), and writing it as a session folder."""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

from models.arm import ArmGeometry
from models.camera import PinholeCamera, look_at
from sensors.session import FORMAT, Session, SessionError, Table, camera_table, write_session, write_table
from sensors.simulate.config import Simulation, SimulationConfig
from sensors.simulate.motion import (
    _arm_truth,
    _band_centre,
    _imu_measurements,
    _interp_truth,
    _joints,
    _project,
    _random_rotation,
    _raw_imu,
    in_view,
    noisy_pixels,
    tracker_error,
)
from sensors.simulate.render import _render
from sensors.video import write_video


def simulate(config: SimulationConfig | None = None, **overrides) -> Simulation:
    """Simulate a session (in memory). Keyword overrides replace fields of ``config``."""
    cfg = replace(config or SimulationConfig(), **overrides).validate()
    rng = np.random.default_rng(cfg.seed)
    imu_t = np.arange(0.0, cfg.seconds, 1.0 / cfg.imu_rate_hz)
    R_true, flexion, profile = _arm_truth(cfg, rng, imu_t)
    euler_deg, heading, mount, R_sensor = _imu_measurements(cfg, rng, imu_t, R_true, flexion)
    geom = ArmGeometry.from_degrees(cfg.upper_arm_length, cfg.forearm_length, cfg.flexion_limits_deg)
    u0 = R_true[0, :, 0]  # the humerus where S's origin is the joint (the first sample)
    shoulder, elbow, wrist = _joints(cfg, R_true, flexion, geom, imu_t, u0)

    R_cam, t_cam = (np.asarray(a) for a in look_at(cfg.camera_position, cfg.camera_target))
    cam = PinholeCamera(np.asarray(cfg.K), np.asarray(cfg.dist), R_cam, t_cam, cfg.width, cfg.height)
    # What a calibration of this camera would report: the true pose, slightly off.
    R_cal = R_cam @ _random_rotation(rng, cfg.extrinsics_error_deg)
    offset = rng.normal(size=3)
    t_cal = t_cam + cfg.extrinsics_error_m * offset / np.linalg.norm(offset)
    cam_t = np.arange(cfg.camera_start_s, imu_t[-1], 1.0 / cfg.camera_rate_hz)
    Rc, flex_c = _interp_truth(cam_t, imu_t, R_true, flexion)
    shoulder_c, elbow_c, wrist_c = _joints(cfg, Rc, flex_c, geom, cam_t, u0)
    band_c = _band_centre(cfg, elbow_c, wrist_c)
    wrist_px = np.asarray(_project(cam, band_c))  # what the tracker follows: the band's centre
    depth = (band_c @ R_cam.T + t_cam)[:, 2]
    visible = in_view(wrist_px, depth, cfg.width, cfg.height)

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
        frames, roi, band_fraction, shoulder_roi = _render(
            cfg, rng, cam, Rc, flex_c, geom, visible, cam_t, u0
        )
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
        noisy = noisy + tracker_error(cfg, cam_t)  # the tracker's on a real arm (REAL_ARM)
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


def write_simulation(sim: Simulation, folder: str | Path, overwrite: bool = False) -> Path:
    """Write a simulated session folder: the contract's files, the video, and ``truth_camera.csv``
    (true wrist pixel and visibility per video frame)."""
    folder = Path(folder)
    if (folder / "session.json").exists() and not overwrite:
        raise SessionError(f"{folder}: already holds a session; choose another folder")
    folder.mkdir(parents=True, exist_ok=True)
    if sim.frames is not None:
        write_video(folder / sim.session.meta["video"], sim.frames, sim.config.camera_rate_hz)
    write_table(
        folder / "truth_camera.csv",
        truth_camera_table(
            sim.cam_t + sim.config.camera_delay_s, sim.wrist_pixel, sim.visible, sim.band_fraction
        ),
    )
    return write_session(sim.session, folder)


def truth_camera_table(t, band_px, visible, band_fraction) -> Table:
    """``truth_camera.csv``: the band's true pixel per video frame (s, px), whether its centre is in
    the image, and the fraction of its area not covered."""
    return Table(
        {"t": np.asarray(t, float), "u": band_px[:, 0], "v": band_px[:, 1]},
        {
            "visible": [str(int(v)) for v in visible],
            "band_fraction": [f"{x:.3f}" for x in band_fraction],
        },
    )
