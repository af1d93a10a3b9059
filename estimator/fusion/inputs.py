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
from models.arm import REAL_ARM_RHYTHM, TRACKED_HAND_COVER_M, ArmGeometry, ShoulderRhythm
from models.camera import PinholeCamera, camera_center
from sensors.rotations import rotvec_to_matrix
from sensors.session import Session

__all__ = [
    "FusionInputs",
    "SensorStream",
    "STANDARD_READERS",
    "prepare",
    "time_origin",
    "setup_parts",
    "tracked_pixels",
    "hand_cover_of",
    "hand_cover_for",
    "imu_rotations",
    "device_array",
    "is_traced",
    "SHOULDER_RHYTHM",
    "shoulder_rhythm_setting",
    "rhythm_spec",
    "with_shoulder_rhythm",
    "joint_of",
]

# The shoulder joint's motion on real arms (models.arm.REAL_ARM_RHYTHM): what a mode's
# ``shoulder_rhythm: true`` stands for.
SHOULDER_RHYTHM = REAL_ARM_RHYTHM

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
    models, as is ``hand_cover`` (m: :func:`hand_cover_of`).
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
    # m: how far the centroid of the band's visible part moves where the hand covers it
    hand_cover: Float[Array, ""] = 0.0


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
        jnp.asarray(hand_cover_of(session, setup), dtype),
    )


def tracked_pixels(session: Session) -> bool:
    """Whether the session's camera.csv holds a tracker's pixels: ``armtrack track`` and ``live``
    write its ``lost_reason`` column; projected points (a virtual camera, a marker system) have
    none."""
    cam = session.camera
    return cam is not None and "lost_reason" in cam.extra


def hand_cover_of(session: Session, setup: bool = True) -> float:
    """How far (m) the tracked pixel's point lies from the band's centre where the hand covers the
    band (:func:`models.arm.hand_cover_shift`): the set-up's ``hand_cover_m`` where it has one
    (``setup``), else :data:`models.arm.TRACKED_HAND_COVER_M` for a tracker's pixels
    (:func:`tracked_pixels`: the centroid of what the tracker sees of the band) and 0 for
    projected points."""
    return hand_cover_for(session.setup["hand_cover_m"] if setup else None, tracked_pixels(session))


def hand_cover_for(value: float | None, tracked: bool) -> float:
    """The hand's cover (m): a set-up's ``value``, else the tracker's default for ``tracked``
    pixels and 0 for projected points (:func:`hand_cover_of`, ``armtrack live``)."""
    if value is not None:
        return float(value)
    return TRACKED_HAND_COVER_M if tracked else 0.0


def shoulder_rhythm_setting(value):
    """A mode's ``shoulder_rhythm`` setting as the mode holds it: True (:data:`SHOULDER_RHYTHM`),
    False (the fixed joint), or a user's own: a 3x3 matrix (m; rows S's x, y, z), or a mapping
    ``{"matrix": ..., "lower": ..., "upper": ...}`` (the direction's range it holds to, as
    ``examples/params/shoulder_rhythm.json`` has it), held as ``(matrix rows, lower, upper)``.
    Raises ValueError on anything else."""
    if isinstance(value, bool | np.bool_) or value is None:
        return bool(value)
    lower, upper = (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)
    if isinstance(value, dict):
        unknown = set(value) - {"matrix", "lower", "upper"}
        if unknown or "matrix" not in value:
            raise ValueError(
                f"shoulder_rhythm: expected the keys matrix, lower, upper, got {', '.join(sorted(value))}"
            )
        lower, upper = value.get("lower", lower), value.get("upper", upper)
        value = value["matrix"]
    try:
        A = np.asarray(value, float)
        lo, hi = np.asarray(lower, float), np.asarray(upper, float)
    except (TypeError, ValueError):
        A = lo = hi = np.zeros(0)
    if A.shape != (3, 3) or not np.isfinite(A).all() or np.abs(A).max() > 1.0:
        raise ValueError(
            f"shoulder_rhythm {value!r}: expected true, false or a 3x3 matrix of finite metres (at most 1)"
        )
    if lo.shape != (3,) or hi.shape != (3,) or not (np.isfinite([*lo, *hi]).all() and (lo < hi).all()):
        raise ValueError(
            f"shoulder_rhythm: lower {lower!r}, upper {upper!r}: expected 3 numbers each, lower < upper"
        )
    return (tuple(tuple(float(v) for v in row) for row in A), tuple(lo.tolist()), tuple(hi.tolist()))


def rhythm_spec(setting) -> dict | None:
    """The rhythm (``{"matrix", "lower", "upper"}``) a ``shoulder_rhythm`` setting stands for, or
    None (off)."""
    if setting is True:
        return SHOULDER_RHYTHM
    if not setting:
        return None
    matrix, lower, upper = setting
    return {"matrix": matrix, "lower": lower, "upper": upper}


TRUNK_FROM_CAMERA_DEG = 45.0


def trunk_axes(camera) -> np.ndarray:
    """The trunk's axes in S (3x3; columns forward, towards the other shoulder, up) that the
    shoulder's rhythm is given in: S's own where the camera stands within
    :data:`TRUNK_FROM_CAMERA_DEG` of S's +x (an imported trial's S, the simulator's, a board
    placed so: x forward), else turned about z to face the camera, whose direction then is the
    best guess of forward (a session whose S is the IMU's reference frame: north along +y). The
    patient faces the camera."""
    if is_traced(camera.R) or is_traced(camera.t):
        return np.eye(3)
    c = np.asarray(camera_center(camera), float)
    azimuth = float(np.arctan2(c[1], c[0]))
    if abs(np.degrees(azimuth)) <= TRUNK_FROM_CAMERA_DEG:
        return np.eye(3)
    return rotvec_to_matrix(np.array([0.0, 0.0, azimuth]))


def with_shoulder_rhythm(inputs: FusionInputs, spec: dict | None, origin=None) -> FusionInputs:
    """``inputs`` whose geometry moves the shoulder joint with the humerus by ``spec`` (a
    :func:`rhythm_spec`; None: a zero matrix, the fixed joint) from its place at the first IMU
    sample (the humerus direction there: where an imported trial's S has its origin), in the
    trunk's axes (:func:`trunk_axes`). Idempotent:
    the rhythm is set, not added. Arm filters always carry it (zeros when off), so that sessions
    with and without it share one vectorised program. ``origin``: the humerus direction at the
    first sample, where the inputs do not begin there."""
    R = inputs.imu_R
    dtype = R.dtype
    if origin is not None:  # a caller's first sample (armtrack live: inputs of one frame)
        origin = device_array(np.asarray(origin, float), dtype)
    elif is_traced(R):
        origin = R[0, :, 0]
    else:
        origin = device_array(np.asarray(R)[0, :, 0], dtype)
    if spec is None:
        spec = {"matrix": np.zeros((3, 3)), "lower": -np.ones(3), "upper": np.ones(3)}
    rhythm = ShoulderRhythm(
        device_array(np.asarray(spec["matrix"], float), dtype),
        origin,
        device_array(np.asarray(spec["lower"], float), dtype),
        device_array(np.asarray(spec["upper"], float), dtype),
        device_array(trunk_axes(inputs.camera), dtype),
    )
    return dataclasses.replace(inputs, geometry=inputs.geometry.with_rhythm(rhythm))


def joint_of(geometry: ArmGeometry, elbow, R) -> np.ndarray:
    """The shoulder joint (m, S, on the host) where an estimate's elbow and upper-arm orientation
    put it: ``elbow - R_SM [UL, 0, 0]`` (the shoulder's rhythm, a free shoulder's state, both)."""
    elbow = np.asarray(elbow)
    ul = float(geometry.upper_arm_length)
    return (elbow - ul * np.asarray(R)[..., :, 0]).astype(elbow.dtype)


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
