"""Plausibility checks of a session: the mistakes that give wrong results without an error.

``check_session(session)`` looks at what the format cannot reject (each value is valid on its
own) but that points to a unit or set-up mistake, and says which number triggered it:

- ``length_units``: an arm length outside human ranges (upper arm 0.15–0.50 m, forearm 0.12–0.45 m;
  a value 100 or 1000 times larger is named as centimetres or millimetres). One outside
  :data:`POSSIBLE_LENGTH_M` (no arm's segment, not metres) is an *error* (``Finding.error``): the
  command line refuses the session (exit 2) instead of fusing it;
- ``imu_radians``: IMU angles that all stay within ±π over a session that moves: radians where
  degrees are expected;
- ``camera_uncalibrated``: ``camera.pose`` says ``uncalibrated`` (``new-session``'s placeholder);
- ``camera_pose``: most tracked rays miss the sphere of forearm length about the elbow the IMU
  gives (the paper's geometry cannot place the wrist): the camera pose, the lengths or the IMU's
  reference frame is off;
- ``pixels_outside_image``: tracked pixels outside the image the camera block describes;
- ``streams_overlap``: camera frames outside the IMU's time span (they get no estimate);
- ``rate``: a stream's measured rate more than 20 % from the stated ``rate_hz``.

After a fusion, :func:`check_result` adds ``camera_gated`` when the filter's gate refused more than
20 % of the camera frames. Findings are warnings: ``armtrack check`` lists them (``--strict``: exit
2), ``armtrack replay`` prints them on stderr and stores them in the metrics (``warnings``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sensors.session import Session

__all__ = ["Finding", "check_session", "check_result", "HUMAN_LENGTHS_M", "POSSIBLE_LENGTH_M"]

HUMAN_LENGTHS_M = {"upper_arm_length": (0.15, 0.50), "forearm_length": (0.12, 0.45)}
# a segment length outside this (m) is no arm's: the file's unit is not metres
POSSIBLE_LENGTH_M = (0.05, 1.0)
MISS_MARGIN_M = 0.05  # a ray this far outside the forearm's sphere cannot be the wrist
GATED_FRACTION = 0.2
RATE_TOLERANCE = 0.2


@dataclass(frozen=True)
class Finding:
    """One plausibility warning: a stable ``code`` and a one-line ``message`` naming the file or
    field and the number that triggered it. ``error``: the session cannot be right as it is (the
    command line refuses it rather than warn)."""

    code: str
    message: str
    error: bool = False

    def __str__(self) -> str:
        return self.message


def _where(session: Session, name: str) -> str:
    return str(session.path / name) if session.path is not None else name


def _lengths(session: Session) -> list[Finding]:
    out = []
    meta = session.meta
    blocks = [("subject", meta.get("subject", {}))]
    if isinstance(meta.get("setup"), dict):
        blocks.append(("setup", meta["setup"]))
    for block, values in blocks:
        for key, (lo, hi) in HUMAN_LENGTHS_M.items():
            v = values.get(key)
            if not isinstance(v, int | float) or lo <= v <= hi:
                continue
            hint = ""
            if lo <= v / 100 <= hi:
                hint = f": centimetres? expected metres ({v / 100:g} m)"
            elif lo <= v / 1000 <= hi:
                hint = f": millimetres? expected metres ({v / 1000:g} m)"
            out.append(
                Finding(
                    "length_units",
                    f"{_where(session, 'session.json')}: field '{block}.{key}' = {v:g} m is outside "
                    f"human ranges ({lo:g}-{hi:g} m){hint}",
                    error=not POSSIBLE_LENGTH_M[0] <= v <= POSSIBLE_LENGTH_M[1],
                )
            )
    return out


def _radians(session: Session) -> list[Finding]:
    imu = session.imu
    angles = imu.stack("roll", "pitch", "yaw")
    biggest = float(np.nanmax(np.abs(angles))) if angles.size else 0.0
    spread = float(np.nanmax(np.ptp(angles, axis=0))) if len(angles) > 1 else 0.0
    if biggest <= math.pi + 1e-6 and spread > 0.05:
        return [
            Finding(
                "imu_radians",
                f"{_where(session, 'imu.csv')}: roll, pitch and yaw stay within ±π (largest |angle| "
                f"{biggest:.3g}) over a session that moves: radians? expected degrees",
            )
        ]
    return []


def _rates(session: Session) -> list[Finding]:
    out = []
    streams = [("imu", session.imu, "imu.csv")]
    if session.camera is not None:
        streams.append(("camera", session.camera, "camera.csv"))
    for block, table, name in streams:
        stated = session.meta.get(block, {}).get("rate_hz")
        if not isinstance(stated, int | float) or stated <= 0 or len(table) < 3:
            continue
        measured = 1.0 / float(np.median(np.diff(table["t"])))
        if abs(measured - stated) > RATE_TOLERANCE * stated:
            out.append(
                Finding(
                    "rate",
                    f"{_where(session, name)}: measured rate {measured:.3g} Hz, but session.json's "
                    f"'{block}.rate_hz' says {stated:g} Hz",
                )
            )
    return out


def _geometric_inputs(session: Session):
    """What the camera check's geometric pass runs on: the session's inputs with the paper's fixed
    joint given as the arm filters carry it (a zero rhythm: the same numbers as none), so that
    the pass and a filter's start (its first flexion) share one compiled program."""
    from estimator.fusion.inputs import prepare, with_shoulder_rhythm

    return with_shoulder_rhythm(prepare(session), None)


def _camera(session: Session) -> list[Finding]:
    from estimator.fusion.geometric import HOLD, NEAR_MISS, geometric_fusion

    out = []
    cam_meta = session.meta.get("camera", {})
    if cam_meta.get("pose") == "uncalibrated":
        out.append(
            Finding(
                "camera_uncalibrated",
                f"{_where(session, 'session.json')}: field 'camera.pose' is 'uncalibrated': the camera's R "
                "and t are placeholders; run `armtrack calibrate-pose` first",
            )
        )
    cam = session.camera
    if cam is None or len(cam) == 0:
        return out
    uv = cam.stack("u", "v")
    tracked = ~np.isnan(uv).any(axis=1)
    if not tracked.any():
        return out
    w, h = cam_meta.get("width"), cam_meta.get("height")
    outside = tracked & ((uv[:, 0] < 0) | (uv[:, 0] > w) | (uv[:, 1] < 0) | (uv[:, 1] > h))
    if outside.any():
        out.append(
            Finding(
                "pixels_outside_image",
                f"{_where(session, 'camera.csv')}: {int(outside.sum())} of {int(tracked.sum())} tracked "
                f"pixels lie outside the {w}x{h} image of session.json's camera block",
            )
        )
    t, imu_t = cam["t"], session.imu["t"]
    beyond = (t < imu_t[0]) | (t > imu_t[-1])
    if beyond.any():
        out.append(
            Finding(
                "streams_overlap",
                f"{_where(session, 'camera.csv')}: {int(beyond.sum())} of {len(t)} camera frames lie outside "
                f"the IMU's time span ({imu_t[0]:.3f}-{imu_t[-1]:.3f} s); they get no estimate",
            )
        )
    g = geometric_fusion(_geometric_inputs(session), MISS_MARGIN_M, 0.05)
    case = np.asarray(g.case)[tracked & ~beyond]
    if len(case):
        miss = float(np.mean(case == HOLD))
        near = float(np.mean(case == NEAR_MISS))
        if miss > 0.3:
            out.append(
                Finding(
                    "camera_pose",
                    f"{_where(session, 'session.json')}: {100 * miss:.0f} % of the tracked rays miss the "
                    f"forearm's sphere about the IMU's elbow by more than {100 * MISS_MARGIN_M:g} cm "
                    f"({100 * near:.0f} % more within it): check the camera pose (camera.R, camera.t), "
                    "the arm lengths and imu.reference_to_shoulder",
                )
            )
    return out


def check_session(session: Session) -> list[Finding]:
    """Plausibility warnings of a session (see the module docstring); empty when nothing looks off."""
    return _lengths(session) + _radians(session) + _rates(session) + _camera(session)


SHOULDER_DETERMINED = 0.9  # of the frames: fewer with a determined free shoulder is a warning


def check_result(session: Session, metrics: dict) -> list[Finding]:
    """Warnings from a fusion's metrics: ``camera_gated`` when more than 20 % of the camera frames
    were refused by the gate; ``shoulder_undetermined`` when a free shoulder was not determined by
    the data on more than 10 % of the frames (they hold the fixed shoulder's estimate)."""
    found = []
    shoulder_frames, determined = metrics.get("shoulder_frames"), metrics.get("shoulder_determined_frames")
    if shoulder_frames and determined is not None and determined < SHOULDER_DETERMINED * shoulder_frames:
        found.append(
            Finding(
                "shoulder_undetermined",
                f"the free shoulder was determined by the data on {determined} of {shoulder_frames} frames "
                f"({100 * determined / shoulder_frames:.0f} %); the others hold the fixed shoulder's "
                "estimate (the accelerometer alone cannot tell a slow shoulder motion from a tilt error: "
                "a shoulder target, camera.csv's shoulder_u,shoulder_v, can)",
            )
        )
    frames, rejected = metrics.get("frames") or 0, metrics.get("camera_rejected")
    if rejected is None or frames == 0 or rejected <= GATED_FRACTION * frames:
        return found
    return found + [
        Finding(
            "camera_gated",
            f"{_where(session, 'camera.csv')}: the {metrics.get('mode')} gate refused {rejected} of {frames} "
            "camera frames: the noise or the set-up does not match this session (check the camera pose "
            "and the lengths; a noisy tracker: a larger pixel_noise_px)",
        )
    ]
