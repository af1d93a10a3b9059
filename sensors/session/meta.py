"""session.json: its format, fields and validation."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # the models (JAX) load when a session's geometry or camera model is asked for
    pass
from sensors.session.errors import SessionError

FORMAT = "armtrack-session/1"


def _describe(shape: tuple[int, ...]) -> str:
    return "x".join(map(str, shape)) + " numbers" if len(shape) > 1 else f"{shape[0]} numbers"


def _matrix(meta: Mapping, key: str, shape: tuple[int, ...], display: str) -> np.ndarray:
    obj = meta
    for part in key.split("."):
        if not isinstance(obj, Mapping) or part not in obj:
            raise SessionError(f"{display}: field '{key}' is missing; expected {_describe(shape)}")
        obj = obj[part]
    try:
        arr = np.asarray(obj, dtype=float)
    except (TypeError, ValueError):
        raise SessionError(f"{display}: field '{key}': expected numbers, got {obj!r}") from None
    if arr.shape != shape:
        want = "x".join(map(str, shape)) if len(shape) > 1 else f"{shape[0]} numbers"
        got = "x".join(map(str, arr.shape)) or "a scalar"
        raise SessionError(f"{display}: field '{key}': expected {want}, got {got}")
    if not np.all(np.isfinite(arr)):
        raise SessionError(f"{display}: field '{key}': expected finite numbers")
    return arr


def _rotation(meta: Mapping, key: str, display: str) -> np.ndarray:
    R = _matrix(meta, key, (3, 3), display)
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-5 or np.linalg.det(R) < 0:
        raise SessionError(f"{display}: field '{key}': expected a rotation matrix (orthonormal, det +1)")
    return R


def _positive(meta: Mapping, section: str, key: str, display: str) -> float:
    value = meta.get(section, {}).get(key)
    if not isinstance(value, int | float) or isinstance(value, bool) or not value > 0:
        raise SessionError(
            f"{display}: field '{section}.{key}': expected a positive number (m), got {value!r}"
        )
    return float(value)


# session.json's optional ``setup`` block (written by ``armtrack calibrate-setup``): the set-up's
# calibrated parameters, applied by every fusion mode; name -> (shape, positive, default)
SETUP_FIELDS = {
    "mounting_deg": ((3,), False, (0.0, 0.0, 0.0)),  # rotation vector of the sensor on the humerus
    "band_offset_m": ((), False, 0.0),  # the band's centre, up the forearm from the wrist joint
    "time_offset_s": ((), False, 0.0),  # camera stamps minus the capture time
    # m, the hand's cover of the band (models.arm.hand_cover_shift); None: by the pixels' source
    "hand_cover_m": ((), False, None),
    "upper_arm_length": ((), True, None),  # m; None: subject.upper_arm_length
    "forearm_length": ((), True, None),  # m; None: subject.forearm_length
}


def _validate_setup(meta: dict, display: str) -> None:
    block = meta["setup"]
    if not isinstance(block, dict):
        raise SessionError(f"{display}: field 'setup': expected an object")
    for name, (shape, positive, _) in SETUP_FIELDS.items():
        if name not in block:
            continue
        value = block[name]
        if shape == ():
            if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
                raise SessionError(f"{display}: field 'setup.{name}': expected a number, got {value!r}")
            if positive and not value > 0:
                raise SessionError(
                    f"{display}: field 'setup.{name}': expected a positive number, got {value!r}"
                )
        else:
            _matrix(meta, f"setup.{name}", shape, display)
    cover = block.get("hand_cover_m", 0.0)
    if not 0.0 <= cover <= 0.05:
        raise SessionError(
            f"{display}: field 'setup.hand_cover_m': expected 0 to 0.05 m (the hand's cover of the band), "
            f"got {cover!r}"
        )
    band = block.get("band_offset_m", 0.0)
    forearm = block.get("forearm_length", meta["subject"].get("forearm_length"))
    if isinstance(forearm, int | float) and not abs(band) < 0.5 * forearm:
        raise SessionError(
            f"{display}: field 'setup.band_offset_m': expected less than half the forearm "
            f"({0.5 * forearm:g} m), got {band!r}"
        )


def validate_meta(meta: object, display: str = "session.json") -> dict:
    """Check ``session.json`` content; returns it unchanged (unknown fields are kept)."""
    if not isinstance(meta, dict):
        raise SessionError(f"{display}: expected a JSON object at the top level")
    fmt = meta.get("format")
    if fmt != FORMAT:
        raise SessionError(f"{display}: field 'format': expected {FORMAT!r}, got {fmt!r}")
    for section in ("subject", "imu", "camera"):
        if not isinstance(meta.get(section), dict):
            raise SessionError(f"{display}: field '{section}': expected an object")
    _positive(meta, "subject", "upper_arm_length", display)
    _positive(meta, "subject", "forearm_length", display)
    if "elbow_flexion_limits_deg" in meta["subject"]:
        lo, hi = _matrix(meta, "subject.elbow_flexion_limits_deg", (2,), display)
        if not lo < hi:
            raise SessionError(
                f"{display}: field 'subject.elbow_flexion_limits_deg': expected [min, max] with min < max"
            )
    euler = meta["imu"].get("euler", "zyx-deg")
    if euler != "zyx-deg":
        raise SessionError(f"{display}: field 'imu.euler': expected 'zyx-deg', got {euler!r}")
    if "reference_to_shoulder" in meta["imu"]:
        _rotation(meta, "imu.reference_to_shoulder", display)
    if "lever_arm_m" in meta["imu"]:
        r = _matrix(meta, "imu.lever_arm_m", (3,), display)
        if not np.linalg.norm(r) < 1.0:
            raise SessionError(
                f"{display}: field 'imu.lever_arm_m': expected the sensor's offset from the shoulder"
                " joint in m (under 1 m)"
            )
    cam = meta["camera"]
    for key in ("width", "height"):
        v = cam.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
            raise SessionError(
                f"{display}: field 'camera.{key}': expected a positive integer (px), got {v!r}"
            )
    K = _matrix(meta, "camera.K", (3, 3), display)
    if not (K[0, 0] > 0 and K[1, 1] > 0 and np.allclose(K[2], [0, 0, 1]) and K[1, 0] == 0):
        raise SessionError(f"{display}: field 'camera.K': expected [[fx,s,cx],[0,fy,cy],[0,0,1]], fx, fy > 0")
    dist = cam.get("dist", [0.0] * 5)
    if not isinstance(dist, list) or len(dist) not in (4, 5):
        raise SessionError(f"{display}: field 'camera.dist': expected 4 or 5 numbers [k1,k2,p1,p2(,k3)]")
    _matrix(meta, "camera.dist", (len(dist),), display)
    _rotation(meta, "camera.R", display)
    _matrix(meta, "camera.t", (3,), display)
    if "setup" in meta:
        _validate_setup(meta, display)
    video = meta.get("video")
    if video is not None and not isinstance(video, str):
        raise SessionError(f"{display}: field 'video': expected a file name, got {video!r}")
    return meta


def read_json(path: Path):
    """A JSON file, or a SessionError naming the file (and line) when it is missing or malformed."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SessionError(f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise SessionError(f"{path}:{exc.lineno}: invalid JSON ({exc.msg})") from None
    except IsADirectoryError:
        raise SessionError(f"{path}: is a folder; expected a JSON file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SessionError(f"{path}: cannot be read ({exc})") from None
