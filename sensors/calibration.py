"""Camera calibration with a printed chessboard: intrinsics, and the camera-to-shoulder pose from a
board held at a known pose relative to the shoulder.

Intrinsics follow OpenCV's recipe: ``cv2.findChessboardCorners`` on each view, sub-pixel refinement
(``cv2.cornerSubPix``, 11x11 window, criteria (30 iterations, 1e-4 px)), then ``cv2.calibrateCamera``.
The result is the ``camera`` block of a ``session.json`` without the pose (``R``, ``t``):

```json
{"width": 640, "height": 480, "K": [[...]], "dist": [k1, k2, p1, p2, k3], "rms": 0.41,
 "board": {"cols": 9, "rows": 6, "square": 0.025}, "views": [{"name": "left01.jpg", "rms": 0.19, ...}]}
```

Board frame **B** (OpenCV's object points): origin at the first inner corner that
``findChessboardCorners`` reports, x along a row of corners, y along a column, z = x × y (into the
board when its printed face looks at the camera). Units: metres.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .session import SessionError

__all__ = [
    "Board",
    "CalibrationError",
    "CalibrationResult",
    "View",
    "board_pose",
    "board_pose_std",
    "calibrate",
    "camera_pose_from_board",
    "detect",
    "load_images",
    "read_camera_json",
    "update_session_camera",
    "select_views",
    "video_views",
]

SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-4)
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")


# A generic lens for a 640x480 webcam until it is calibrated: the real lens of the chessboard views
# in tests/data/opencv-calib (OpenCV's own calibration of them). The simulator uses it too.
DEFAULT_K = ((535.9157, 0.0, 342.2832), (0.0, 535.9157, 235.5708), (0.0, 0.0, 1.0))
DEFAULT_DIST = (-0.26637, -0.03859, 0.00178, -0.00028, 0.23839)


def default_camera_json(width: int = 640, height: int = 480) -> dict:
    """The ``camera`` block of ``session.json`` for the generic lens (no pose)."""
    return {"width": width, "height": height, "K": [list(r) for r in DEFAULT_K], "dist": list(DEFAULT_DIST)}


class CalibrationError(SessionError):
    """Calibration cannot proceed from this input (no board found, unreadable image...)."""


@dataclass(frozen=True)
class Board:
    """A chessboard: ``cols`` x ``rows`` inner corners, ``square`` side in metres."""

    cols: int
    rows: int
    square: float

    @classmethod
    def parse(cls, text: str, square: float) -> Board:
        """``"9x6"`` (inner corners, columns x rows)."""
        try:
            cols, rows = (int(p) for p in text.lower().split("x"))
        except ValueError:
            raise CalibrationError(f"board {text!r}: expected COLSxROWS inner corners, e.g. 9x6") from None
        if cols < 2 or rows < 2:
            raise CalibrationError(f"board {text!r}: needs at least 2x2 inner corners")
        if not square > 0:
            raise CalibrationError(f"square {square!r}: expected a positive size in metres")
        return cls(cols, rows, float(square))

    @property
    def pattern_size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    def object_points(self) -> np.ndarray:
        """Corner positions in the board frame B, (cols*rows, 3), in OpenCV's detection order."""
        grid = np.mgrid[0 : self.cols, 0 : self.rows].T.reshape(-1, 2)
        return np.hstack([grid * self.square, np.zeros((len(grid), 1))]).astype(np.float32)

    def to_json(self) -> dict:
        return {"cols": self.cols, "rows": self.rows, "square": self.square}


@dataclass
class View:
    """One image's detection: ``corners`` (n, 2) px or ``None`` when the board was not found."""

    name: str
    size: tuple[int, int]  # (width, height)
    corners: np.ndarray | None
    rms: float = float("nan")
    outlier: bool = False


def _gray(image: np.ndarray) -> np.ndarray:
    return image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)


def detect(image: np.ndarray, board: Board, name: str = "", fast: bool = False) -> View:
    """Find the board's inner corners with sub-pixel refinement. ``fast`` uses OpenCV's quick
    rejection of images without a board (for scanning video)."""
    gray = _gray(image)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    if fast:
        flags |= cv2.CALIB_CB_FAST_CHECK
    found, corners = cv2.findChessboardCorners(gray, board.pattern_size, flags=flags)
    size = (gray.shape[1], gray.shape[0])
    if not found:
        return View(name, size, None)
    corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), SUBPIX_CRITERIA)
    return View(name, size, corners.reshape(-1, 2).astype(np.float64))


def load_images(paths: Sequence[str | Path]) -> Iterator[tuple[str, np.ndarray]]:
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise CalibrationError(f"{p}: cannot read image")
        yield str(p), img


@dataclass
class CalibrationResult:
    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int
    rms: float
    board: Board
    views: list[View] = field(default_factory=list)
    flags: int = 0

    @property
    def used(self) -> list[View]:
        return [v for v in self.views if v.corners is not None and not np.isnan(v.rms)]

    @property
    def failed(self) -> list[View]:
        return [v for v in self.views if v.corners is None]

    @property
    def outliers(self) -> list[View]:
        return [v for v in self.views if v.outlier]

    def to_json(self) -> dict:
        """The ``camera`` block of ``session.json`` (without ``R``, ``t``) plus the calibration report."""
        return {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist.ravel().tolist(),
            "rms": self.rms,
            "board": self.board.to_json(),
            "flags": self.flags,
            "views": [
                {
                    "name": v.name,
                    "found": v.corners is not None,
                    "rms": None if np.isnan(v.rms) else v.rms,
                    "outlier": v.outlier,
                }
                for v in self.views
            ],
        }


def _view_rms(board: Board, view: View, K, dist, rvec, tvec) -> float:
    proj, _ = cv2.projectPoints(board.object_points(), rvec, tvec, K, dist)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - view.corners) ** 2, axis=1))))


def calibrate(
    images: Iterable[tuple[str, np.ndarray]] | Sequence[View],
    board: Board,
    fix_aspect_ratio: bool = False,
    outlier_factor: float = 3.0,
    drop_outliers: bool = False,
) -> CalibrationResult:
    """Intrinsics from chessboard views (``(name, BGR image)`` pairs, or :class:`View` detections).

    A view is flagged as an outlier when its reprojection RMS exceeds ``outlier_factor`` times the
    median over views (and 0.5 px); with ``drop_outliers`` those views are removed and the camera is
    calibrated again. ``fix_aspect_ratio`` is OpenCV's ``CALIB_FIX_ASPECT_RATIO`` (fx = fy).
    """
    views = [v if isinstance(v, View) else detect(v[1], board, v[0]) for v in images]
    if not views:
        raise CalibrationError("no images given")
    sizes = {v.size for v in views}
    if len(sizes) > 1:
        raise CalibrationError(
            f"images of different sizes {sorted(sizes)}: calibrate one camera mode at a time"
        )
    width, height = views[0].size
    good = [v for v in views if v.corners is not None]
    if not good:
        names = ", ".join(v.name for v in views[:3]) + (" ..." if len(views) > 3 else "")
        raise CalibrationError(
            f"no {board.cols}x{board.rows} chessboard found in any of {len(views)} images ({names}); "
            "check --board (inner corners) and the lighting"
        )
    if len(good) < 3:
        raise CalibrationError(
            f"chessboard found in only {len(good)} of {len(views)} images; need at least 3 views"
        )
    flags = cv2.CALIB_FIX_ASPECT_RATIO if fix_aspect_ratio else 0

    def run(selected: list[View]):
        obj = [board.object_points()] * len(selected)
        img = [v.corners.astype(np.float32) for v in selected]
        K0 = np.eye(3) if not fix_aspect_ratio else np.diag([1.0, 1.0, 1.0])
        rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, (width, height), K0, None, flags=flags)
        for v, r, t in zip(selected, rvecs, tvecs, strict=True):
            v.rms = _view_rms(board, v, K, dist, r, t)
        return float(rms), K, dist

    rms, K, dist = run(good)
    errs = np.array([v.rms for v in good])
    threshold = max(outlier_factor * float(np.median(errs)), 0.5)
    for v in good:
        v.outlier = v.rms > threshold
    if drop_outliers and any(v.outlier for v in good):
        kept = [v for v in good if not v.outlier]
        if len(kept) >= 3:
            for v in good:
                if v.outlier:
                    v.rms = float("nan")
            rms, K, dist = run(kept)
    return CalibrationResult(K, dist.ravel(), width, height, rms, board, views, flags)


# --- views from video -------------------------------------------------------------------------------


def _view_features(view: View) -> np.ndarray:
    """Where the board is, how large, and how tilted: for picking well-spread views."""
    w, h = view.size
    c = view.corners
    centre = c.mean(0) / np.array([w, h])
    hull = cv2.convexHull(c.astype(np.float32))
    area = np.sqrt(cv2.contourArea(hull) / (w * h))
    # Tilt shows as the corners' bounding rectangle stretching away from the board's own shape.
    (rw, rh) = cv2.minAreaRect(c.astype(np.float32))[1]
    elong = np.log((max(rw, rh) + 1e-6) / (min(rw, rh) + 1e-6))
    return np.array([centre[0], centre[1], 2.0 * area, 0.5 * elong])


def select_views(views: Sequence[View], count: int) -> list[View]:
    """Greedy farthest-point choice of ``count`` detected views over board position, size and tilt."""
    found = [v for v in views if v.corners is not None]
    if len(found) <= count:
        return found
    feats = np.stack([_view_features(v) for v in found])
    chosen = [int(np.argmax(feats[:, 2]))]  # start from the largest board
    dist = np.linalg.norm(feats - feats[chosen[0]], axis=1)
    while len(chosen) < count:
        k = int(np.argmax(dist))
        chosen.append(k)
        dist = np.minimum(dist, np.linalg.norm(feats - feats[k], axis=1))
    return [found[k] for k in sorted(chosen)]


def video_views(
    frames: Iterable[tuple[float, np.ndarray]], board: Board, count: int = 20, stride: int = 5
) -> tuple[list[View], int]:
    """Detect the board on every ``stride``-th frame of ``(t, frame)`` pairs and keep ``count``
    well-spread views. Returns the views and the number of frames scanned."""
    views, scanned = [], 0
    for k, (ts, frame) in enumerate(frames):
        if k % stride:
            continue
        scanned += 1
        v = detect(frame, board, name=f"frame {k} (t={ts:.2f} s)", fast=True)
        if v.corners is not None:
            views.append(v)
    return select_views(views, count), scanned


# --- camera pose from a board at a known pose -------------------------------------------------------


def board_pose(
    view: View, board: Board, K: np.ndarray, dist: np.ndarray
) -> tuple[np.ndarray, np.ndarray, float]:
    """``cv2.solvePnP`` of one detected view: ``R_CB, t_CB`` (``X_C = R_CB X_B + t_CB``) and the RMS
    reprojection error (px)."""
    if view.corners is None:
        raise CalibrationError(f"{view.name}: no {board.cols}x{board.rows} chessboard found")
    obj = board.object_points().astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, view.corners, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError(f"{view.name}: solvePnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(obj, view.corners, K, dist, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    return R, tvec.ravel(), _view_rms(board, view, K, dist, rvec, tvec)


def camera_pose_from_board(
    R_CB: np.ndarray, t_CB: np.ndarray, R_SB: np.ndarray, t_SB: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The session's camera pose (``X_C = R X_S + t``) from the board's pose in the camera and its
    known pose in the shoulder frame (``X_S = R_SB X_B + t_SB``)."""
    R = R_CB @ R_SB.T
    return R, t_CB - R @ t_SB


def board_pose_std(
    view: View, board: Board, K: np.ndarray, dist: np.ndarray, R_CB, t_CB, R_SB, t_SB
) -> tuple[np.ndarray, np.ndarray]:
    """1-sigma of the camera pose that :func:`camera_pose_from_board` gives from this view: the camera
    centre in S (m) and the rotation about S's x, y, z (deg, ``R = R̂ exp(δ)``). From the corners'
    reprojection Jacobian, ``s² (JᵀJ)⁻¹`` with ``s²`` the residuals' mean square per degree of
    freedom, carried to the centre and rotation by central differences. Statistical only: the board's
    placement in S (``board_origin``, ``board_rpy``) is taken as exact."""
    obj = board.object_points().astype(np.float64)
    rvec0 = cv2.Rodrigues(np.asarray(R_CB, float))[0].ravel()
    p0 = np.concatenate([rvec0, np.asarray(t_CB, float).ravel()])
    proj, J = cv2.projectPoints(obj, p0[:3], p0[3:], K, dist)
    r = (proj.reshape(-1, 2) - view.corners.reshape(-1, 2)).ravel()
    s2 = float(r @ r) / max(r.size - 6, 1)
    cov = s2 * np.linalg.inv(J[:, :6].T @ J[:, :6])
    R_hat, t_hat = camera_pose_from_board(R_CB, t_CB, R_SB, t_SB)

    def pose(p):  # (δ, centre) of the camera pose from board pose p; δ near 0 (sin δ = δ to 1e-18)
        R, t = camera_pose_from_board(cv2.Rodrigues(p[:3])[0], p[3:], R_SB, t_SB)
        A = R_hat.T @ R
        return np.concatenate(
            [0.5 * np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]]), -R.T @ t]
        )

    h = 1e-6
    G = np.stack([(pose(p0 + h * e) - pose(p0 - h * e)) / (2 * h) for e in np.eye(6)], axis=1)
    std = np.sqrt(np.diag(G @ cov @ G.T))
    return std[3:], np.degrees(std[:3])


# --- files ------------------------------------------------------------------------------------------


def pose_from_board_image(image, board: Board, K, dist, board_origin, board_rpy_deg):
    """Camera pose ``(R, t, provenance)`` (``X_C = R X_S + t``) from one image of a chessboard at a
    known pose in S: the board's first inner corner at ``board_origin`` (m) and its axes rotated by
    ZYX roll, pitch, yaw ``board_rpy_deg`` (deg). ``provenance`` records the image, the board and
    the reprojection RMS (px) for ``session.json``."""
    from models import so3

    _, pixels = next(load_images([image]))
    det = detect(pixels, board, str(image))
    R_CB, t_CB, rms = board_pose(det, board, np.asarray(K, float), np.asarray(dist, float))
    R_SB = np.asarray(so3.euler_zyx_to_matrix(np.radians(np.asarray(board_rpy_deg, float))))
    t_SB = np.asarray(board_origin, float)
    R, t = camera_pose_from_board(R_CB, t_CB, R_SB, t_SB)
    centre_std, rotation_std = board_pose_std(
        det, board, np.asarray(K, float), np.asarray(dist, float), R_CB, t_CB, R_SB, t_SB
    )
    provenance = {
        "method": "board",
        "image": str(image),
        "rms_px": rms,
        "board": board.to_json(),
        "centre_std_m": centre_std.tolist(),
        "rotation_std_deg": rotation_std.tolist(),
    }
    return R, t, provenance


def read_camera_json(path: Path) -> dict:
    """Intrinsics written by ``armtrack calibrate`` (or any JSON with width, height, K, dist)."""
    from .session import read_json

    obj = read_json(path)
    if not isinstance(obj, dict):
        raise CalibrationError(f"{path}: expected a JSON object with width, height, K, dist")
    for key in ("width", "height", "K", "dist"):
        if key not in obj:
            raise CalibrationError(
                f"{path}: field '{key}': missing (expected the output of armtrack calibrate)"
            )
    K = np.asarray(obj["K"], float)
    if K.shape != (3, 3):
        raise CalibrationError(f"{path}: field 'K': expected a 3x3 matrix")
    return {k: obj[k] for k in ("width", "height", "K", "dist")}


def update_session_camera(folder: Path, updates: dict, provenance: dict, subject: dict | None = None) -> Path:
    """Write ``updates`` into ``session.json``'s camera block (and ``subject`` into its subject
    block), keeping the previous file as ``session.json.bak`` (or ``.bak.1``, ``.bak.2`` ... if
    backups exist). Returns the backup path. The new file is validated before it replaces the old
    one, and written atomically, once. A pose (``R``, ``t``) replaces ``new-session``'s placeholder
    mark ``"pose": "uncalibrated"``, which would otherwise keep ``check`` and the report warning."""
    from .session import update_session_json

    def change(meta):
        if not isinstance(meta.get("camera"), dict):
            raise CalibrationError(f"{Path(folder) / 'session.json'}: field 'camera': expected an object")
        new = dict(meta)
        new["camera"] = {**meta["camera"], **updates, "calibration": provenance}
        if "R" in updates or "t" in updates:
            new["camera"].pop("pose", None)
        if subject:
            new["subject"] = {**meta.get("subject", {}), **subject}
        return new

    return update_session_json(folder, change)
