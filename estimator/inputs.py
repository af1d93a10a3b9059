"""Session arrays in the form every fusion mode consumes, built once per session."""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from models import so3
from models.arm import ArmGeometry
from models.camera import PinholeCamera
from sensors.rotations import rotvec_to_matrix
from sensors.session import Session

__all__ = ["FusionInputs", "prepare", "time_origin", "setup_parts", "device_array", "is_traced"]

_euler_to_matrix = jax.jit(so3.euler_zyx_to_matrix)


def is_traced(tree) -> bool:
    """Whether any leaf of ``tree`` is a tracer (the caller is being traced by ``jit``, ``vmap``,
    ...): host-side shortcuts such as :func:`device_array` padding do not apply then."""
    return any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(tree))


def device_array(x, dtype=None) -> jax.Array:
    """A host array as a JAX array of ``dtype``, converted on the host. (``jnp.asarray`` of a NumPy
    array compiles a small program per shape and dtype on jaxlib 0.10, a few hundredths of a second
    each, which every session of a new length paid a few dozen times.)"""
    return jax.device_put(np.asarray(x, dtype))


class FusionInputs(eqx.Module):
    """IMU orientations and camera pixels on one clock (s), plus the subject and camera models.

    ``imu_R`` maps sensor (M) coordinates to the shoulder frame S (the device's Euler angles composed
    with ``imu.reference_to_shoulder``); ``cam_uv`` holds raw pixels, NaN where the band was lost.
    A session's calibrated ``setup`` block is applied: the sensor's mounting taken out of ``imu_R``
    (``R Exp(m)ᵀ``), the camera's clock offset out of ``cam_t``, its lengths in ``geometry``, and
    ``band_offset`` (m: the band's centre up the forearm from the wrist joint) kept for the camera
    models.
    """

    imu_t: Float[Array, " n"]  # s since the session's time origin (time_origin): see prepare
    imu_R: Float[Array, "n 3 3"]
    cam_t: Float[Array, " m"]
    cam_uv: Float[Array, "m 2"]
    cam_valid: Bool[Array, " m"]
    geometry: ArmGeometry
    camera: PinholeCamera
    band_offset: Float[Array, ""] = 0.0
    # the accelerometer moved to the shoulder joint (shoulder=free, imu_model=both), where imu.csv
    # has the acc_* and gyr_* columns: sample times (s), specific force at the joint (m/s², sensor
    # frame) and S's vertical (gravity is -9.81 acc_up); None without those columns
    acc_t: Float[Array, " k"] | None = None
    acc_f: Float[Array, "k 3"] | None = None
    acc_up: Float[Array, " d"] | None = None
    acc_w: Float[Array, "k 3"] | None = None  # the gyroscope's rate at acc_t (rad/s, sensor frame)
    # the magnetometer at acc_t (imu.csv's mag_* columns: any unit, sensor frame; NaN rows: none)
    # and the rotation from S to the device's reference frame (z up, magnetic north along +y:
    # the transpose of imu.reference_to_shoulder), in which the field's heading is read
    mag: Float[Array, "k 3"] | None = None
    mag_reference: Float[Array, "3 3"] | None = None
    # the shoulder target's pixels at cam_t (camera.csv's shoulder_u, shoulder_v; NaN: not seen)
    shoulder_uv: Float[Array, "m 2"] | None = None


ACC_COLUMNS = ("acc_x", "acc_y", "acc_z")
GYR_COLUMNS = ("gyr_x", "gyr_y", "gyr_z")
MAG_COLUMNS = ("mag_x", "mag_y", "mag_z")


def shoulder_specific_force(t, gyr, acc, lever_arm, smooth: int = 5) -> np.ndarray:
    """Accelerometer samples (m/s², sensor frame) moved to the shoulder joint: less the centripetal
    and tangential terms of a sensor ``lever_arm`` (m, sensor frame) from it
    (:func:`models.inertial.lever_arm_force`), with the gyroscope's rate (rad/s) for ω and its
    central difference, averaged over ``smooth`` samples, for α."""
    from models.inertial import lever_arm_force

    t, gyr = np.asarray(t, float), np.asarray(gyr, float)
    alpha = np.gradient(gyr, t, axis=0) if len(t) > 2 else np.zeros_like(gyr)
    if smooth > 1 and len(t) > smooth:
        kernel = np.ones(smooth) / smooth
        alpha = np.stack([np.convolve(alpha[:, i], kernel, mode="same") for i in range(3)], -1)
    r = np.asarray(lever_arm, float)
    return np.asarray(acc, float) - np.asarray(lever_arm_force(gyr, alpha, r[None, :]), float)


def _accelerometer(session: Session, mount: np.ndarray):
    """``(t, specific force at the shoulder, S's vertical, rate of turn, magnetometer)`` from
    imu.csv's raw columns (rotated by the set-up's mounting like the orientations; the magnetometer
    None without its columns, NaN where its cells are empty), or None without the gyroscope and
    accelerometer. The sensor's lever arm is ``imu.lever_arm_m`` of session.json (m, sensor frame),
    by default half the upper arm along its x axis."""
    imu = session.imu
    if not all(c in imu for c in ACC_COLUMNS + GYR_COLUMNS):
        return None
    acc, gyr = imu.stack(*ACC_COLUMNS), imu.stack(*GYR_COLUMNS)
    ok = np.isfinite(acc).all(axis=1) & np.isfinite(gyr).all(axis=1)
    t = np.asarray(imu["t"], float)[ok]
    default = [0.5 * float(session.geometry.upper_arm_length), 0.0, 0.0]
    lever = np.asarray(session.meta["imu"].get("lever_arm_m", default), float)
    rate = gyr[ok] @ mount.T
    force = shoulder_specific_force(t, rate, acc[ok] @ mount.T, mount @ lever)
    up = session.reference_to_shoulder @ np.array([0.0, 0.0, 1.0])
    mag = imu.stack(*MAG_COLUMNS)[ok] @ mount.T if all(c in imu for c in MAG_COLUMNS) else None
    return t, force, up, rate, mag


def time_origin(session: Session) -> float:
    """The instant (s, the session's clock) that :func:`prepare` counts the inputs' times from:
    the first IMU sample. Recordings stamped with a wall clock (Unix times near 1.7e9 s) keep
    their resolution in float32, which holds only 7 digits: 1.7e9 s would be rounded to 128 s."""
    return float(session.imu["t"][0])


def prepare(session: Session, dtype=None, setup: bool = True) -> FusionInputs:
    """Convert a session (Euler degrees, CSV columns) to :class:`FusionInputs`, with its calibrated
    set-up applied (``setup=False``: as recorded). Times are counted from :func:`time_origin`
    (in float64, before the cast to ``dtype``); :func:`estimator.replay.finish` reports results at
    the session's own times."""
    from .kalman import bucket_length

    cam = session.require_camera()
    dtype = dtype or jnp.zeros(()).dtype
    imu = session.imu
    rpy = np.radians(imu.stack("roll", "pitch", "yaw")).astype(dtype)
    n = len(rpy)
    padded = np.concatenate([rpy, np.zeros((bucket_length(n) - n, 3), dtype)])  # one program per bucket
    R = session.reference_to_shoulder @ np.asarray(_euler_to_matrix(device_array(padded)))[:n]
    uv = cam.stack("u", "v")
    valid = ~np.isnan(uv).any(axis=1)
    origin = time_origin(session)
    cam_t = np.asarray(cam["t"], float) - origin
    geometry, band_offset, mount = session.geometry, 0.0, np.eye(3)
    if setup:
        geometry, mount, time_offset, band_offset = setup_parts(session)
        R = R @ mount.T
        cam_t = cam_t - time_offset
    extra = {}
    acc = _accelerometer(session, mount)
    if acc is not None:
        extra.update(
            acc_t=device_array(acc[0] - origin, dtype),
            acc_f=device_array(acc[1], dtype),
            acc_up=device_array(acc[2], dtype),
            acc_w=device_array(acc[3], dtype),
        )
        if acc[4] is not None:
            extra["mag"] = device_array(acc[4], dtype)
            extra["mag_reference"] = device_array(np.asarray(session.reference_to_shoulder).T, dtype)
    if "shoulder_u" in cam:
        extra["shoulder_uv"] = device_array(cam.stack("shoulder_u", "shoulder_v"), dtype)
    return FusionInputs(
        device_array(np.asarray(imu["t"], float) - origin, dtype),
        device_array(R, dtype),
        device_array(cam_t, dtype),
        device_array(uv, dtype),
        device_array(valid),
        jax_tree_astype(geometry, dtype),
        jax_tree_astype(session.camera_model, dtype),
        jnp.asarray(band_offset, dtype),
        **extra,
    )


def setup_parts(session: Session):
    """A session's calibrated set-up as ``(geometry, mounting, time_offset, band_offset)``: the
    geometry with the set-up's lengths, the mounting as a rotation matrix ``Exp(m)`` (orientations
    are corrected as ``R Exp(m)ᵀ``), the clock offset (s) and the band offset (m). Without a
    ``setup`` block: the subject's geometry, the identity, 0 and 0."""
    geometry = session.geometry
    s = session.setup
    mount = rotvec_to_matrix(np.radians(np.asarray(s["mounting_deg"], float)))  # one compiled program
    lengths = {k: s[k] for k in ("upper_arm_length", "forearm_length") if s[k] is not None}
    geometry = dataclasses.replace(geometry, **lengths) if lengths else geometry
    return geometry, mount, float(s["time_offset_s"]), float(s["band_offset_m"])


def jax_tree_astype(tree, dtype):
    """Cast every floating leaf of a pytree (a geometry, a camera, FusionInputs) to ``dtype``;
    integer and boolean leaves are kept."""

    def cast(x):
        x = jnp.asarray(x)
        return x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x

    return jax.tree_util.tree_map(cast, tree)
