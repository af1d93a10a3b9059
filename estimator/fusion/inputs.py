"""Session arrays in the form every fusion mode consumes, built once per session."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from estimator.core.kalman import bucket_length, is_traced
from estimator.fusion.base import AbstractSensor, ReadContext, SensorStream
from estimator.fusion.presets import STANDARD_READERS
from models import so3
from models.arm import ArmGeometry
from models.camera import PinholeCamera
from sensors.rotations import rotvec_to_matrix
from sensors.session import Session

__all__ = [
    "FusionInputs",
    "SensorStream",
    "STANDARD_READERS",
    "prepare",
    "time_origin",
    "setup_parts",
    "imu_rotations",
    "device_array",
    "is_traced",
]

_euler_to_matrix = jax.jit(so3.euler_zyx_to_matrix)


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
    # the device's reference frame in S (imu.reference_to_shoulder: z up, magnetic north along +y)
    reference: Float[Array, "3 3"] | None = None
    # the sensors' own streams beyond the orientation and the wrist, keyed by the sensor's name
    # (estimator.fusion: "accelerometer", "gyroscope", "magnetometer", "shoulder_target", a
    # user's sensor); a stream the session lacks is absent
    streams: dict[str, SensorStream] = eqx.field(default_factory=dict)


def time_origin(session: Session) -> float:
    """The instant (s, the session's clock) that :func:`prepare` counts the inputs' times from:
    the first IMU sample. Recordings stamped with a wall clock (Unix times near 1.7e9 s) keep
    their resolution in float32, which holds only 7 digits: 1.7e9 s would be rounded to 128 s."""
    return float(session.imu["t"][0])


def prepare(
    session: Session, dtype=None, setup: bool = True, sensors: Sequence[AbstractSensor] = ()
) -> FusionInputs:
    """Convert a session (Euler degrees, CSV columns) to :class:`FusionInputs`, with its calibrated
    set-up applied (``setup=False``: as recorded). Times are counted from :func:`time_origin`
    (in float64, before the cast to ``dtype``); :func:`estimator.replay.finish` reports results at
    the session's own times. The streams of :data:`STANDARD_READERS` and of ``sensors`` (a mode's
    own: ``FusionMode.sensors_to_read``) are read where the session has them."""
    cam = session.require_camera()
    dtype = dtype or jnp.zeros(()).dtype
    imu = session.imu
    R = imu_rotations(session, dtype)
    uv = cam.stack("u", "v")
    valid = ~np.isnan(uv).any(axis=1)
    origin = time_origin(session)
    cam_t = np.asarray(cam["t"], float) - origin
    geometry, band_offset, mount, time_offset = session.geometry, 0.0, np.eye(3), 0.0
    if setup:
        geometry, mount, time_offset, band_offset = setup_parts(session)
        R = R @ mount.T
        cam_t = cam_t - time_offset
    context = ReadContext(origin, time_offset, mount, dtype)
    streams = {}
    for sensor in (*STANDARD_READERS, *sensors):
        stream = sensor.read(session, context)
        if stream is not None:
            streams[sensor.name] = stream
    return FusionInputs(
        device_array(np.asarray(imu["t"], float) - origin, dtype),
        device_array(R, dtype),
        device_array(cam_t, dtype),
        device_array(uv, dtype),
        device_array(valid),
        jax_tree_astype(geometry, dtype),
        jax_tree_astype(session.camera_model, dtype),
        jnp.asarray(band_offset, dtype),
        device_array(session.reference_to_shoulder, dtype),
        streams,
    )


def imu_rotations(session: Session, dtype) -> np.ndarray:
    """``imu.csv``'s orientations as rotation matrices ``(n, 3, 3)`` of M in S (the device's Euler
    angles composed with ``imu.reference_to_shoulder``), as recorded: no mounting taken out."""
    rpy = np.radians(session.imu.stack("roll", "pitch", "yaw")).astype(dtype)
    n = len(rpy)
    padded = np.concatenate([rpy, np.zeros((bucket_length(n) - n, 3), dtype)])  # one program per bucket
    return session.reference_to_shoulder @ np.asarray(_euler_to_matrix(device_array(padded)))[:n]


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
