"""Chessboard calibration on OpenCV's real 640x480 views (tests/data/opencv-calib, Apache-2.0),
board pose by solvePnP, and `armtrack calibrate` / `calibrate-pose --board-image`."""

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from estimator.app.cli import main
from models import so3
from sensors import calibration as cal
from tests.paths import DATA as _DATA

DATA = _DATA / "opencv-calib"
IMAGES = sorted(str(p) for p in DATA.glob("left*.jpg"))
BOARD = cal.Board.parse("9x6", 0.025)


@pytest.fixture(scope="module")
def views():
    return [cal.detect(img, BOARD, name) for name, img in cal.load_images(IMAGES)]


def test_plain_calibration_matches_opencv_reference(views):
    # SOURCES.md: plain cv2.calibrateCamera on these views: RMS ~0.409, fx ~536.07, fy ~536.02.
    res = cal.calibrate(views, BOARD)
    assert len(IMAGES) == 13 and len(res.used) == 13 and not res.failed
    assert res.K[0, 0] == pytest.approx(536.07, abs=1.0)
    assert res.K[1, 1] == pytest.approx(536.02, abs=1.0)
    assert res.K[0, 2] == pytest.approx(342.37, abs=1.0) and res.K[1, 2] == pytest.approx(235.54, abs=1.0)
    assert res.rms == pytest.approx(0.409, abs=0.02)
    # left02 is the view OpenCV's own per-view errors single out (1.18 px against ~0.2 px).
    assert [Path(v.name).name for v in res.outliers] == ["left02.jpg"]


def test_fixed_aspect_calibration_matches_left_intrinsics_yml(views):
    ref = cv2.FileStorage(str(DATA / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K_ref, rms_ref = ref.getNode("camera_matrix").mat(), ref.getNode("avg_reprojection_error").real()
    ref.release()
    res = cal.calibrate(views, BOARD, fix_aspect_ratio=True)
    assert res.K[0, 0] == pytest.approx(res.K[1, 1], abs=1e-9)
    assert res.K[0, 0] == pytest.approx(K_ref[0, 0], abs=1.0)
    assert res.rms == pytest.approx(rms_ref, abs=0.02)


def test_drop_outliers_recalibrates_without_them(views):
    res = cal.calibrate([cal.View(v.name, v.size, v.corners) for v in views], BOARD, drop_outliers=True)
    assert len(res.used) == 12 and res.rms < 0.3


def test_select_views_spreads_over_the_image(views):
    picked = cal.select_views(views, 4)
    assert len(picked) == 4
    centres = np.array([v.corners.mean(0) for v in picked])
    assert np.ptp(centres[:, 0]) > 100 or np.ptp(centres[:, 1]) > 100


@pytest.mark.slow
def test_board_pose_recovers_a_rendered_board():
    """Render the board with a known pose through the real calibration's camera, then solvePnP."""
    K = np.array([[536.0, 0, 342.3], [0, 536.0, 235.5], [0, 0, 1]])
    dist = np.array([-0.266, -0.039, 0.0018, -0.0003, 0.238])
    R_CB = np.asarray(so3.exp(np.radians([10.0, -20.0, 5.0])))
    t_CB = np.array([-0.1, -0.06, 0.6])
    img = _render_board(K, dist, R_CB, t_CB)
    view = cal.detect(img, BOARD, "rendered")
    R, t, rms = cal.board_pose(view, BOARD, K, dist)
    assert rms < 0.3
    assert np.degrees(float(so3.rotation_angle(R.T @ R_CB))) < 0.2
    assert np.linalg.norm(t - t_CB) < 2e-3
    # And the shoulder-frame composition: board origin 10 cm in front of the shoulder.
    R_SB, t_SB = np.asarray(so3.exp(np.array([0.0, 0.0, 0.3]))), np.array([0.1, 0.0, 0.0])
    Rc, tc = cal.camera_pose_from_board(R_CB, t_CB, R_SB, t_SB)
    X_B = BOARD.object_points()[7].astype(float)
    np.testing.assert_allclose(Rc @ (R_SB @ X_B + t_SB) + tc, R_CB @ X_B + t_CB, atol=1e-12)


@pytest.mark.slow
def test_board_pose_std_matches_the_spread_of_repeated_solves():
    """The camera pose's 1-sigma that calibrate-pose reports (centre in S, rotation about S's axes)
    equals the spread of the poses solved from 200 noisy detections of one board, within 15 %."""
    K = np.array([[536.0, 0, 342.3], [0, 536.0, 235.5], [0, 0, 1]])
    dist = np.array([-0.266, -0.039, 0.0018, -0.0003, 0.238])
    R_CB, t_CB = np.asarray(so3.exp(np.radians([10.0, -20.0, 5.0]))), np.array([-0.1, -0.06, 0.6])
    R_SB, t_SB = np.asarray(so3.exp(np.array([0.0, 0.0, 0.3]))), np.array([0.1, 0.0, 0.0])
    exact = cv2.projectPoints(BOARD.object_points().astype(float), cv2.Rodrigues(R_CB)[0], t_CB, K, dist)[0]
    R_hat, _ = cal.camera_pose_from_board(R_CB, t_CB, R_SB, t_SB)
    rng = np.random.default_rng(0)
    poses, stds = [], []
    for _ in range(200):
        view = cal.View("noisy", (640, 480), exact.reshape(-1, 2) + rng.normal(0.0, 0.5, (len(exact), 2)))
        R1, t1, _ = cal.board_pose(view, BOARD, K, dist)
        R, t = cal.camera_pose_from_board(R1, t1, R_SB, t_SB)
        poses.append(np.concatenate([-R.T @ t, np.degrees(np.asarray(so3.log(R_hat.T @ R)))]))
        stds.append(np.concatenate(cal.board_pose_std(view, BOARD, K, dist, R1, t1, R_SB, t_SB)))
    spread, predicted = np.std(poses, axis=0), np.median(stds, axis=0)
    assert 2e-3 < spread[:3].max() < 5e-3 and 0.2 < spread[3:].max() < 0.5  # a real spread to match
    np.testing.assert_allclose(predicted, spread, rtol=0.15)


def _render_board(K, dist, R_CB, t_CB, size=(640, 480), px_per_square=40, board=BOARD, ss=4):
    """The printed board seen through (K, dist) at pose (R_CB, t_CB); ``ss``x supersampled."""
    K = np.array(K, float)
    K[:2] *= ss
    K[:2, 2] += 0.5 * (ss - 1)  # pixel centres of the fine grid
    hi = _render_board_once(K, dist, R_CB, t_CB, (size[0] * ss, size[1] * ss), px_per_square, board)
    return cv2.resize(hi, size, interpolation=cv2.INTER_AREA)


def _render_board_once(K, dist, R_CB, t_CB, size, px_per_square, BOARD):
    cols, rows = BOARD.cols + 1, BOARD.rows + 1
    board = np.full(((rows + 2) * px_per_square, (cols + 2) * px_per_square), 255, np.uint8)
    for r in range(rows):
        for c in range(cols):
            if (r + c) % 2 == 0:
                y0, x0 = (r + 1) * px_per_square, (c + 1) * px_per_square
                board[y0 : y0 + px_per_square, x0 : x0 + px_per_square] = 0
    # Board texture pixel -> board-frame metres (first inner corner at the origin), then project.
    s = BOARD.square / px_per_square
    ys, xs = np.mgrid[0 : size[1], 0 : size[0]].astype(np.float32)
    # Inverse mapping by ray-plane intersection in the camera frame (undistorted rays).
    pts = cv2.undistortPoints(np.stack([xs.ravel(), ys.ravel()], -1)[:, None, :], K, dist).reshape(-1, 2)
    rays = np.hstack([pts, np.ones((len(pts), 1))])
    n, d0 = R_CB[:, 2], R_CB[:, 2] @ t_CB
    lam = d0 / (rays @ n)
    X_C = rays * lam[:, None]
    X_B = (X_C - t_CB) @ R_CB
    u = (X_B[:, 0] / s + 2 * px_per_square).reshape(size[1], size[0]).astype(np.float32)
    v = (X_B[:, 1] / s + 2 * px_per_square).reshape(size[1], size[0]).astype(np.float32)
    img = cv2.remap(board, u, v, cv2.INTER_LINEAR, borderValue=200)
    return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)


def test_cli_calibrate_writes_camera_json(tmp_path, capsys):
    out = tmp_path / "camera.json"
    assert main(["calibrate", *IMAGES[:6], "--board", "9x6", "--square", "0.025", "--out", str(out)]) == 0
    cam = json.loads(out.read_text())
    assert cam["width"] == 640 and cam["height"] == 480 and len(cam["dist"]) == 5
    assert len(cam["views"]) == 6 and cam["rms"] < 0.6
    assert "RMS reprojection error" in capsys.readouterr().out


def test_cli_calibrate_without_a_board_is_status_2(tmp_path, capsys):
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((480, 640, 3), 128, np.uint8))
    assert main(["calibrate", str(blank), "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert "no 9x6 chessboard found" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "c.json").exists()


def test_cli_calibrate_on_a_video_without_a_board_says_so(tmp_path, capsys):
    clip = tmp_path / "blank.avi"
    writer = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (320, 240))
    for k in range(30):
        writer.write(np.full((240, 320, 3), 100 + k, np.uint8))
    writer.release()
    assert main(["calibrate", str(clip), "--out", str(tmp_path / "c.json")]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err == (
        f"armtrack: error: {clip}: no 9x6 chessboard found in any of the 6 frames scanned (every 5th); "
        "check --board (inner corners), the lighting and that the whole board is in the picture"
    )
    assert captured.out == "" and not (tmp_path / "c.json").exists()


def test_cli_calibrate_unreadable_video_is_status_2(tmp_path, capsys):
    bad = tmp_path / "clip.avi"
    bad.write_bytes(b"not a video")
    assert main(["calibrate", str(bad), "--out", str(tmp_path / "c.json")]) == 2
    assert "cannot open video" in capsys.readouterr().err or "no frames" in capsys.readouterr().err


@pytest.mark.slow
def test_cli_calibrate_pose_from_board_image(tmp_path, short_video_sim, capsys):
    from sensors.simulate import write_simulation

    folder = write_simulation(short_video_sim, tmp_path / "s")
    cam = short_video_sim.session.meta["camera"]
    K, dist = np.asarray(cam["K"]), np.asarray(cam["dist"])
    # The board held in front of the shoulder, its printed face to the camera (board x to the
    # image's right, y down, as the user guide tells): its pose in S is what the user states.
    R_true, t_true = np.asarray(short_video_sim.camera_true.R), np.asarray(short_video_sim.camera_true.t)
    R_SB = R_true.T @ np.asarray(so3.exp(np.radians([10.0, -15.0, 5.0])))
    t_SB = np.array([0.3, -0.2, 0.0])
    R_CB, t_CB = R_true @ R_SB, R_true @ t_SB + t_true
    big = cal.Board(9, 6, 0.05)  # 50 x 35 cm: the user guide asks for squares of at least 4 cm here
    img = _render_board(K, dist, R_CB, t_CB, board=big)
    cv2.imwrite(str(tmp_path / "board.png"), img)
    rpy = np.degrees(np.asarray(so3.matrix_to_euler_zyx(R_SB)))
    args = ["calibrate-pose", str(folder), "--board-image", str(tmp_path / "board.png"), "--square", "0.05"]
    args += ["--board-origin=0.3,-0.2,0", "--board-rpy=" + ",".join(f"{a:.9f}" for a in rpy)]
    assert main(args) == 0
    meta = json.loads((folder / "session.json").read_text())
    assert np.degrees(float(so3.rotation_angle(np.asarray(meta["camera"]["R"]).T @ R_true))) < 0.3
    assert np.linalg.norm(np.asarray(meta["camera"]["t"]) - t_true) < 0.01
    assert meta["camera"]["calibration"]["method"] == "board"
    # the pose's 1-sigma is stored and printed, rounded: mm and hundredths of a degree
    calib = meta["camera"]["calibration"]
    assert 0 < max(calib["centre_std_m"]) < 0.01 and 0 < max(calib["rotation_std_deg"]) < 0.5
    out = capsys.readouterr().out
    line = next(s for s in out.splitlines() if s.startswith("camera centre in S:"))
    assert " m ± [" in line and " mm; rotation ± [" in line and re.search(r"\d\.\d{4}", line) is None
    assert (folder / "session.json.bak").exists()
    assert json.loads((folder / "session.json.bak").read_text())["camera"]["R"] == cam["R"]


@pytest.mark.slow
def test_cli_calibrate_from_a_video_picks_views(tmp_path, capsys):
    K = np.array([[536.0, 0, 342.3], [0, 536.0, 235.5], [0, 0, 1]])
    dist = np.array([-0.266, -0.039, 0.0018, -0.0003, 0.238])
    path = tmp_path / "board.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    rng = np.random.default_rng(1)
    for _ in range(10):
        R = np.asarray(so3.exp(np.radians(rng.uniform(-25, 25, 3))))
        t = np.array([rng.uniform(-0.12, 0.02), rng.uniform(-0.1, 0.0), rng.uniform(0.45, 0.7)])
        img = _render_board(K, dist, R, t)
        for _k in range(5):  # the board held still for half a second per pose
            writer.write(img)
    writer.release()
    out = tmp_path / "camera.json"
    assert main(["calibrate", str(path), "--views", "8", "--out", str(out)]) == 0
    cam = json.loads(out.read_text())
    assert len(cam["views"]) == 8
    assert cam["K"][0][0] == pytest.approx(536.0, abs=5.0) and cam["rms"] < 0.5
    assert "scanned 10 frames" in capsys.readouterr().out
