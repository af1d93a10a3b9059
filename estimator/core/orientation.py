"""Orientation on its own from raw inertial data: gyroscope, accelerometer, optional magnetometer.

:func:`estimate_orientation` runs the library's error-state EKF (``estimator.core.kalman``), and with
``smooth=True`` its RTS smoother, on the state of ``models.inertial.orientation_space``
(orientation, angular velocity, gyroscope bias) with the gyroscope, accelerometer and magnetometer
models of ``models.inertial``: no filter code of its own. Each IMU sample is up to three events at
the same time (gyroscope, accelerometer, magnetometer, in that order).

Frames: the result ``R`` (and the quaternion ``[w, x, y, z]``) maps sensor coordinates to the
reference frame, z up. With the magnetometer the reference is east-north-up (magnetic north along
+y, rotated by ``declination``); without it the heading is free and starts at 0.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

__all__ = [
    "OrientationParams",
    "OrientationResult",
    "estimate_orientation",
    "hard_iron_offsets",
    "initial_orientation",
    "orientation_errors",
]


@dataclasses.dataclass(frozen=True)
class OrientationParams:
    """Noise, motion and start-up settings of :func:`estimate_orientation` (SI units, radians).

    Sensors: ``gyro_noise`` (rad/s) and ``acc_noise`` (m/s²) are per-sample standard deviations;
    ``acceleration_gain`` grows the accelerometer's by that times ``| |f| - g |`` (motion the state
    cannot follow; the quasi-static model's main defence, ``linear=False``); ``acc_gate`` is the
    chi-square threshold on its 3-D innovation (a tap or a knock is refused instead of tilting the
    estimate), lifted for one sample after ``acc_reset_after`` refusals in a row (motion harder
    than the model's, not a knock). ``mag_noise`` (rad) is the heading noise of one magnetometer
    sample; a sample is refused when the field's norm is off the undisturbed one by more than
    ``mag_norm_tolerance`` (a fraction) or its dip by more than ``mag_dip_tolerance`` (rad).
    ``declination`` (rad, east) turns magnetic north into the reference's +y. ``gyro_delay`` (s):
    how late the gyroscope's samples are stamped against the accelerometer's (an IMU's internal
    filter delay); ``mag_delay`` (s) the same for the magnetometer's.

    Motion: ``q_rotation`` (rad²/s³) is the angular acceleration density, ``q_bias``
    ((rad/s)²/s) the bias random walk. With ``linear`` the sensor's position, velocity and
    acceleration are in the state, held near one place (``models.inertial.MeanRevertingTranslation``:
    ``position_std`` m, ``hold_time_constant`` s, ``acceleration_time_constant`` s), so that the
    accelerometer's motion part is told from gravity instead of being noise.

    Hard iron (a magnet that moves with the sensor): every second, a sphere is fitted to the last
    ``hard_iron_window`` seconds of the field and to each half of them (:func:`hard_iron_offsets`;
    0 turns it off); where each fits (RMS residual under ``hard_iron_residual``, radius within
    ``mag_norm_tolerance`` of the undisturbed norm, directions spread: the smallest eigenvalue of
    their covariance over ``hard_iron_spread``) and the centres agree within
    ``hard_iron_agreement``, the centre, where larger than ``hard_iron_min``, is taken off the
    samples that follow, before the norm and dip checks (residual, agreement and size are
    fractions of the undisturbed field's norm).

    Start: the first ``init_window`` seconds (mean specific force, mean field), with standard
    deviations ``init_orientation_std`` (rad) and ``init_bias_std`` (rad/s).

    Rest: where the sensor has been still for ``rest_min_time`` s (:func:`rest_samples`: the rate
    within ``rest_gyro`` rad/s of zero and of its trailing ``rest_window``-second mean, the specific
    force within ``rest_acc`` m/s² of its own), every ``rest_every``-th sample is a zero-rate update
    (``models.inertial.AtRest``, ``rest_noise`` rad/s; 0 turns it off): the gyroscope's reading
    there is its bias on every axis, the heading's included, which the accelerometer cannot see.

    The defaults were chosen on the BROAD trials (docs/concepts/orientation.md), so they are not a held-out
    result there."""

    gyro_noise: float = 0.005
    acc_noise: float = 0.1
    acceleration_gain: float = 0.0
    acc_gate: float = 100.0
    acc_reset_after: int = 5
    mag_noise: float = math.radians(20.0)
    mag_norm_tolerance: float = 0.05
    mag_dip_tolerance: float = math.radians(3.0)
    mag_gate: float = math.inf
    declination: float = 0.0
    gyro_delay: float = 0.0
    mag_delay: float = 0.0
    hard_iron_window: float = 10.0
    hard_iron_residual: float = 0.03
    hard_iron_spread: float = 0.02
    hard_iron_agreement: float = 0.02
    hard_iron_min: float = 0.1
    q_rotation: float = 1.0
    q_bias: float = 1e-9
    linear: bool = True
    position_std: float = 0.15
    hold_time_constant: float = 0.4
    acceleration_time_constant: float = 0.05
    init_window: float = 0.5
    rest_noise: float = 0.005
    rest_gyro: float = math.radians(2.0)
    rest_acc: float = 0.5
    rest_window: float = 0.5
    rest_min_time: float = 1.5
    rest_every: int = 10
    init_orientation_std: float = math.radians(5.0)
    init_bias_std: float = 0.01

    def replace(self, **changes) -> OrientationParams:
        """A copy with some parameters changed (a clear error naming an unknown one)."""
        fields = {f.name: f for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - set(fields))
        if unknown:
            raise ValueError(
                f"unknown orientation parameter(s) {', '.join(unknown)}; known: {', '.join(fields)}"
            )
        out = {}
        for k, v in changes.items():
            if fields[k].type in ("bool", bool):
                if not isinstance(v, bool):
                    raise ValueError(f"orientation parameter {k}: expected true or false, got {v!r}")
                out[k] = v
            elif fields[k].type in ("int", int):
                if isinstance(v, bool) or not isinstance(v, int | float) or v != int(v) or v < 0:
                    raise ValueError(f"orientation parameter {k}: expected a whole number >= 0, got {v!r}")
                out[k] = int(v)
            else:
                if (
                    isinstance(v, bool)
                    or not isinstance(v, int | float)
                    or not math.isfinite(v)
                    and v != math.inf
                ):
                    raise ValueError(f"orientation parameter {k}: expected a number, got {v!r}")
                out[k] = float(v)
        return dataclasses.replace(self, **out)


@dataclasses.dataclass(frozen=True)
class OrientationResult:
    """Per IMU sample: time (s), ``R`` (N, 3, 3) sensor to reference, ``quat`` (N, 4) ``[w, x, y, z]``,
    gyroscope bias (N, 3, rad/s), orientation standard deviation (N, 3, rad, body axes), whether the
    sensor was found at rest (``at_rest``, all false with the rest update off); how many
    accelerometer and magnetometer samples the filter refused; the hard-iron offset taken off each
    magnetometer sample (``mag_offset``, N x 3, the field's units; zero where none was found, None
    without a magnetometer)."""

    t: np.ndarray
    R: np.ndarray
    quat: np.ndarray
    gyro_bias: np.ndarray
    orientation_std: np.ndarray
    at_rest: np.ndarray
    acc_refused: int
    mag_refused: int
    mag_used: bool
    smoothed: bool
    mag_offset: np.ndarray | None = None


def _rotation_between(a, b):
    """The smallest rotation taking unit vector ``a`` to unit vector ``b`` (NumPy)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if c < -1 + 1e-12:  # opposite: half a turn about any axis perpendicular to a
        axis = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(axis) < 1e-6:
            axis = np.cross(a, [0.0, 1.0, 0.0])
        axis /= np.linalg.norm(axis)
        return 2 * np.outer(axis, axis) - np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + K + K @ K / (1 + c)


def initial_orientation(acc, mag=None, declination: float = 0.0) -> np.ndarray:
    """The orientation (sensor to reference) from a mean specific force (m/s², sensor frame) and,
    optionally, a mean field: tilt from the first, heading from the second (else heading 0)."""
    acc = np.asarray(acc, float)
    if not np.all(np.isfinite(acc)) or np.linalg.norm(acc) < 1e-6:
        raise ValueError("the accelerometer's first samples are zero or not finite: no tilt to start from")
    R = _rotation_between(acc / np.linalg.norm(acc), np.array([0.0, 0.0, 1.0]))
    if mag is not None:
        m = R @ np.asarray(mag, float)
        psi = math.atan2(m[0], m[1]) + declination
        c, s = math.cos(psi), math.sin(psi)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
    return R


def rest_samples(t, gyr, acc, params: OrientationParams | None = None):
    """Per sample: whether the sensor has been at rest for the last ``rest_min_time`` seconds of
    ``params`` (causal): every sample there with its rate and its trailing ``rest_window``-second
    mean rate within ``rest_gyro`` (rad/s) of zero and of each other, and its specific force within
    ``rest_acc`` (m/s²) of its trailing mean."""
    p = params or OrientationParams()
    gyro, acc_tol, window, min_time = p.rest_gyro, p.rest_acc, p.rest_window, p.rest_min_time
    t, gyr, acc = np.asarray(t, float), np.asarray(gyr, float), np.asarray(acc, float)

    def trailing_mean(a):
        start = np.searchsorted(t, t - window)
        c = np.concatenate([np.zeros((1, 3)), np.cumsum(a, axis=0)])
        count = (np.arange(len(t)) + 1 - start)[:, None]
        return (c[1:] - c[start]) / count

    g_mean, a_mean = trailing_mean(gyr), trailing_mean(acc)
    still = (
        (np.linalg.norm(gyr, axis=1) < gyro)
        & (np.linalg.norm(gyr - g_mean, axis=1) < gyro)
        & (np.linalg.norm(g_mean, axis=1) < gyro)
        & (np.linalg.norm(acc - a_mean, axis=1) < acc_tol)
    )
    last_moving = np.maximum.accumulate(np.where(still, -np.inf, t))
    return (t - last_moving >= min_time) & (t - t[0] >= min_time)


def _sphere_centre(m, norm, p: OrientationParams, spread: bool = True):
    """The centre of the sphere fitted to field samples ``m`` (linear least squares,
    ``|m|² = 2 m·b + c``), or None where they are not such a sphere: an RMS residual over
    ``hard_iron_residual`` of ``norm``, a radius off ``norm`` by more than ``mag_norm_tolerance``,
    or, with ``spread``, directions about the centre too few (the smallest eigenvalue of their
    covariance under ``hard_iron_spread``: turning about one axis leaves the centre along it
    unknown)."""
    if len(m) < 10:
        return None
    sol = np.linalg.lstsq(np.c_[2 * m, np.ones(len(m))], (m**2).sum(1), rcond=None)[0]
    b, radius2 = sol[:3], sol[3] + sol[:3] @ sol[:3]
    if radius2 <= 0:
        return None
    radius = math.sqrt(radius2)
    d = np.linalg.norm(m - b, axis=1)
    if np.sqrt(np.mean((d - radius) ** 2)) >= p.hard_iron_residual * norm:
        return None
    if abs(radius - norm) >= p.mag_norm_tolerance * norm:
        return None
    if spread and np.linalg.eigvalsh(np.cov(((m - b) / d[:, None]).T))[0] <= p.hard_iron_spread:
        return None
    return b


def hard_iron_offsets(t, mag, norm, params: OrientationParams | None = None) -> np.ndarray:
    """Per sample, the offset of a magnet that turns with the sensor (hard iron), to take off the
    magnetometer's sample (the field's units; causal: from fits to earlier samples only).

    A magnet fixed to the sensor adds a constant vector to its field in the sensor's frame, so
    as the sensor turns, its samples lie on a sphere of the earth field's norm about that vector.
    Every second, a sphere is fitted to the last ``hard_iron_window`` seconds and to each half of
    them (:func:`_sphere_centre`; the halves need not have turned about every axis). Where all
    three fit and their centres agree within ``hard_iron_agreement`` of ``norm`` (one magnet
    through the whole window), the window's centre is the offset from there on, or zero where it is
    within ``hard_iron_min`` of ``norm`` (an undisturbed sensor's own calibration residual: on
    BROAD's tapping trial such fits reach 5 % of the field, and taking them off made the smoothed
    heading worse). A field that changes with where the sensor is rather than with how it turns (a
    magnet in the room) is no sphere of the field's norm, and a window that holds a change of
    magnet does not fit one sphere in both halves."""
    p = params or OrientationParams()
    t, mag = np.asarray(t, float), np.asarray(mag, float)
    offsets = np.zeros_like(mag)
    if p.hard_iron_window <= 0 or t[-1] - t[0] < p.hard_iron_window:
        return offsets
    current = np.zeros(3)
    fit_times = np.arange(t[0] + p.hard_iron_window, t[-1] + 1e-9, 1.0)
    bounds = np.searchsorted(t, np.r_[fit_times, np.inf], side="right")
    for k, tf in enumerate(fit_times):
        lo, mid = np.searchsorted(t, [tf - p.hard_iron_window, tf - p.hard_iron_window / 2], side="right")
        centres = [_sphere_centre(mag[lo : bounds[k]], norm, p)]  # each half may have turned less
        centres += [_sphere_centre(mag[a:b], norm, p, spread=False) for a, b in ((lo, mid), (mid, bounds[k]))]
        if all(c is not None for c in centres) and all(
            np.linalg.norm(c - centres[0]) < p.hard_iron_agreement * norm for c in centres[1:]
        ):
            b = centres[0]
            current = b if np.linalg.norm(b) > p.hard_iron_min * norm else np.zeros(3)
        offsets[bounds[k] : bounds[k + 1]] = current
    return offsets


def _check(name, a, n):
    a = np.asarray(a, float)
    if a.shape != (n, 3):
        raise ValueError(f"{name}: expected shape ({n}, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        row = int(np.argmax(~np.all(np.isfinite(a), axis=1)))
        raise ValueError(f"{name}: sample {row} is not finite")
    return a


def estimate_orientation(
    t,
    gyr,
    acc,
    mag=None,
    *,
    smooth: bool = False,
    params: OrientationParams | None = None,
    dtype=None,
) -> OrientationResult:
    """The sensor's orientation at every sample from gyroscope (rad/s), accelerometer (m/s²) and
    optionally magnetometer (any unit) samples in the sensor frame, times ``t`` (s, increasing).

    Forward filtered (causal) by default; ``smooth=True`` adds the RTS smoother (uses the whole
    recording). ``dtype``: float64 unless given (long recordings integrate many small rotations)."""
    import jax
    import jax.numpy as jnp

    from estimator.core.kalman import EKF, Stream, System, merge_streams, run_filter
    from estimator.core.smoother import rts_smoother
    from models import so3
    from models.dynamics import JointProcess
    from models.inertial import (
        Accelerometer,
        AtRest,
        ConstantRateRotation,
        Gyroscope,
        MagnetometerHeading,
        MeanRevertingTranslation,
        field_dip,
        orientation_space,
    )
    from models.noise import Isotropic

    p = params or OrientationParams()
    t = np.asarray(t, float)
    n = t.shape[0]
    if t.ndim != 1 or n < 2:
        raise ValueError(f"t: expected at least 2 sample times, got shape {t.shape}")
    if not np.all(np.diff(t) > 0):
        row = int(np.argmax(~(np.diff(t) > 0))) + 1
        raise ValueError(f"t: times must increase; sample {row} ({t[row]:g} s) is not after {t[row - 1]:g} s")
    gyr, acc = _check("gyr", gyr, n), _check("acc", acc, n)
    mag = None if mag is None else _check("mag", mag, n)
    if dtype is None:
        dtype = jnp.float64 if jax.config.jax_enable_x64 else jnp.float32

    start = t <= t[0] + p.init_window
    R0 = initial_orientation(acc[start].mean(0), None if mag is None else mag[start].mean(0), p.declination)
    space = orientation_space(bool(p.linear))
    models = [
        Gyroscope(Isotropic(p.gyro_noise)),
        Accelerometer(
            Isotropic(p.acc_noise), p.acceleration_gain, gate=p.acc_gate, reset_after=int(p.acc_reset_after)
        ),
    ]
    streams = [Stream(t - p.gyro_delay, gyr, np.zeros(3)), Stream(t, acc, np.array([0.0, 0.0, 9.81]))]
    offsets = None
    if mag is not None:
        norm = float(np.median(np.linalg.norm(mag[start], axis=1)))
        offsets = hard_iron_offsets(t, mag, norm, p)
        mag = mag - offsets
        dip = float(field_dip(jnp.asarray(R0), jnp.asarray(mag[start].mean(0))))
        models.append(
            MagnetometerHeading(
                Isotropic(p.mag_noise),
                field_norm=norm,
                dip=dip,
                norm_tolerance=p.mag_norm_tolerance,
                dip_tolerance=p.mag_dip_tolerance,
                declination=p.declination,
                gate=p.mag_gate,
            )
        )
        streams.append(Stream(t - p.mag_delay, mag, np.array([0.0, 1.0, 0.0])))
    rest = np.zeros(n, bool)
    if p.rest_noise > 0:
        rest = rest_samples(t, gyr, acc, p)
        rest_t = t[rest][:: max(int(p.rest_every), 1)]
        if rest_t.size:
            models.append(AtRest(Isotropic(p.rest_noise)))
            streams.append(Stream(rest_t, np.zeros((rest_t.size, 3)), np.zeros(3)))
    process = ConstantRateRotation(p.q_rotation, p.q_bias)
    if p.linear:
        held = MeanRevertingTranslation(p.position_std, p.hold_time_constant, p.acceleration_time_constant)
        process = JointProcess((process, held))
    system = System(space, process, tuple(models))
    events, index = merge_streams(streams, np.dtype(dtype))
    x0 = space.make(dtype, orientation=jnp.asarray(R0, dtype), angular_velocity=jnp.asarray(gyr[0], dtype))
    sig = {"orientation": p.init_orientation_std, "angular_velocity": 0.1, "gyro_bias": p.init_bias_std}
    if p.linear:
        std = np.asarray(held.stationary_std(np.dtype(dtype)))
        sig.update(position=std[0], velocity=std[1], acceleration=std[2])
    P0 = space.diagonal(sig, dtype)
    filt = EKF()
    result = run_filter(filt, system, events, x0, P0, jnp.asarray(t[0], dtype), keep_predicted=smooth)
    means, covs = result.filtered_means, result.filtered_covariances
    if smooth:
        sm = rts_smoother(filt, system, events, result)
        means, covs = sm.smoothed_means, sm.smoothed_covariances
    last = np.max(np.stack(index[: 2 + (mag is not None)]), axis=0)  # each sample's last event
    R = np.asarray(means["orientation"])[last].astype(float)
    bias = np.asarray(means["gyro_bias"])[last].astype(float)
    std = np.sqrt(np.clip(np.diagonal(np.asarray(covs)[last][:, :3, :3], axis1=1, axis2=2), 0, None))
    quat = np.asarray(so3.matrix_to_quat(jnp.asarray(R)))
    rejected = np.asarray(result.rejected)
    return OrientationResult(
        t=t,
        R=R,
        quat=quat,
        gyro_bias=bias,
        orientation_std=std,
        at_rest=rest,
        acc_refused=int(rejected[index[1]].sum()),
        mag_refused=int(rejected[index[2]].sum()) if mag is not None else 0,
        mag_used=mag is not None,
        smoothed=smooth,
        mag_offset=offsets,
    )


def _quat_multiply(a, b):
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        -1,
    )


def orientation_errors(q_est, q_ref, mask=None) -> dict:
    """RMSE (degrees) of estimated against reference orientations, quaternions ``[w, x, y, z]`` of
    the sensor in the reference frame, by the BROAD benchmark's definitions: with
    ``q_err = q_est conj(q_ref)`` (the error in the reference frame), total ``2 acos|w|``, heading
    ``2 atan|z / w|`` and inclination ``2 acos sqrt(w² + z²)``. Samples where ``mask`` is false or
    the reference is not finite are left out. A 6D estimate (no magnetometer) has no absolute
    heading: compare its inclination only."""
    q_est, q_ref = np.asarray(q_est, float), np.asarray(q_ref, float)
    keep = np.all(np.isfinite(q_ref), axis=1) & np.all(np.isfinite(q_est), axis=1)
    if mask is not None:
        keep &= np.asarray(mask, bool)
    if not keep.any():
        raise ValueError("no sample with both an estimate and a reference to compare")
    q_est = q_est[keep] / np.linalg.norm(q_est[keep], axis=1, keepdims=True)
    q_ref = q_ref[keep] / np.linalg.norm(q_ref[keep], axis=1, keepdims=True)
    e = _quat_multiply(q_est, q_ref * np.array([1.0, -1.0, -1.0, -1.0]))
    w, z = np.abs(e[:, 0]), e[:, 3]
    total = 2 * np.arccos(np.clip(w, 0.0, 1.0))
    heading = 2 * np.arctan(np.abs(z) / np.maximum(w, 1e-12))
    inclination = 2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + z**2), 0.0, 1.0))
    rmse = lambda a: float(np.degrees(np.sqrt(np.mean(a**2))))  # noqa: E731
    return {
        "total_deg": rmse(total),
        "heading_deg": rmse(heading),
        "inclination_deg": rmse(inclination),
        "samples": int(keep.sum()),
    }
