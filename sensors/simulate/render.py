"""The simulated video: a room, the arm and the band, lighting, occluders and look-alikes."""

from __future__ import annotations

import math

import cv2
import numpy as np

from sensors.simulate.config import SHOULDER_TARGET_BGR, SimulationConfig
from sensors.simulate.motion import _band_centre, _joints, _project


def _background(cfg: SimulationConfig, rng: np.random.Generator) -> np.ndarray:
    h, w = cfg.height, cfg.width
    y = np.linspace(0, 1, h)[:, None, None]
    wall = np.array([150, 160, 175]) * (0.85 + 0.15 * y) + np.zeros((h, w, 3))
    img = wall.astype(np.uint8)
    band_hue = _hue(cfg.band_bgr)
    # Furniture, posters, shelves: colours well away from the band's hue.
    for _ in range(28):
        colour = _random_colour(rng, band_hue, min_gap=30)
        x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))
        x1, y1 = x0 + int(rng.integers(20, 180)), y0 + int(rng.integers(15, 140))
        if rng.random() < 0.7:
            cv2.rectangle(img, (x0, y0), (x1, y1), colour, -1)
        else:
            cv2.circle(img, (x0, y0), int(rng.integers(8, 50)), colour, -1)
    for _ in range(15):
        colour = _random_colour(rng, band_hue, min_gap=30)
        p0 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        p1 = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.line(img, p0, p1, colour, int(rng.integers(1, 5)))
    # A distractor of nearby hue (a plant pot) in a corner the arm does not reach.
    cv2.circle(img, (int(w * 0.93), int(h * 0.1)), 18, _bgr_from_hsv(band_hue + 22, 200, 170), -1)
    return img


def _hue(bgr) -> int:
    return int(cv2.cvtColor(np.uint8([[bgr]]), cv2.COLOR_BGR2HSV)[0, 0, 0])


def _bgr_from_hsv(h, s, v) -> tuple[int, int, int]:
    px = cv2.cvtColor(np.uint8([[[int(h) % 180, int(s), int(v)]]]), cv2.COLOR_HSV2BGR)[0, 0]
    return tuple(int(c) for c in px)


def _random_colour(rng, avoid_hue: int, min_gap: int) -> tuple[int, int, int]:
    while True:
        h = int(rng.integers(0, 180))
        if min(abs(h - avoid_hue), 180 - abs(h - avoid_hue)) >= min_gap:
            return _bgr_from_hsv(h, rng.integers(30, 220), rng.integers(60, 230))


def _band_outline(wrist, forearm_dir, cfg: SimulationConfig, n: int = 16) -> np.ndarray:
    """3D points on the rims of the band: a short cylinder around the forearm at the wrist."""
    d = forearm_dir / np.linalg.norm(forearm_dir)
    a = np.cross(d, [0.0, 0.0, 1.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(d, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(d, a)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = cfg.band_radius * (np.cos(ang)[:, None] * a + np.sin(ang)[:, None] * b)
    half = 0.5 * cfg.band_width * d
    return np.concatenate([wrist + half + ring, wrist - half + ring])


def _lighting(cfg: SimulationConfig, t: float) -> tuple[float, float]:
    gain, warmth = 1.0, 0.0
    for t0, g, w in sorted(cfg.lighting_changes):
        if t >= t0:
            gain, warmth = g, w
    return gain, warmth


def _occluded(cfg: SimulationConfig, t: float) -> float:
    """How far an occluder has slid over the band (0: clear, 1: covered); 2 frames to slide."""
    slide = 2.0 / cfg.camera_rate_hz
    cover = 0.0
    for t0, d in cfg.occlusions:
        cover = max(cover, min(1.0, max(0.0, min(t - t0 + slide, t0 + d - t + slide) / slide)))
    return cover


# the simulated subject's torso (corners: shoulders, then hips) and head centre in S, m
TORSO = np.array([[0.0, 0.05, 0.05], [0.0, 0.38, 0.05], [0.02, 0.33, -0.55], [0.02, 0.02, -0.55]])
HEAD = np.array([0.0, 0.19, 0.28])


def _render(cfg, rng, cam, Rc, flex_c, geom, visible, cam_t, u0=None):
    """Render the simulated arm's video frames (:func:`render_figure` on the model's joints)."""
    shoulder_c, elbow, wrist = _joints(cfg, Rc, flex_c, geom, cam_t, u0)
    return render_figure(cfg, rng, cam, shoulder_c, elbow, wrist, TORSO, HEAD, visible, cam_t)


def render_figure(cfg, rng, cam, shoulder_c, elbow, wrist, torso, head, visible, cam_t, roi_inside=False):
    """Render video frames of a figure in the simulator's room: the torso (``(4, 3)`` corners, or
    ``(m, 4, 3)`` per frame), the head (``(3,)`` or ``(m, 3)``, 10 cm radius), the upper arm, the
    forearm, the hand (11 cm on from the wrist, along the forearm), the band ``cfg.band_offset_m`` up
    the forearm, the shoulder target where ``cfg.shoulder_target``, and ``cfg``'s lighting,
    occluders and look-alikes. Joints ``(m, 3)`` in S (m) at the frame times ``cam_t``; the band is
    drawn where ``visible``. Returns the frames, the band's box in its first visible frame (the inner
    half of its outline's box, as a user would draw it; ``roi_inside``: the largest square of band
    pixels, as a careful user draws it where the band is seen end-on, a ring around the hand), the
    visible fraction of the band per frame, and the shoulder target's box (None without it)."""
    background = _background(cfg, rng)
    forearm = wrist - elbow
    unit = forearm / np.linalg.norm(forearm, axis=-1, keepdims=True)
    hand_start = wrist + (0.5 * cfg.band_width + 0.035) * unit
    hand = wrist + 0.11 * unit
    R_cam, t_cam = np.asarray(cam.R), np.asarray(cam.t)
    m = len(wrist)
    torso, head = np.asarray(torso, float), np.asarray(head, float)
    if torso.ndim == 2:  # fixed in the room: projected once
        fixed_px = np.broadcast_to(np.asarray(_project(cam, np.vstack([torso, head[None]]))), (m, 5, 2))
        head = np.broadcast_to(head, (m, 3))
    else:
        body = np.concatenate([torso, head[:, None]], 1)
        fixed_px = np.asarray(_project(cam, body.reshape(-1, 3))).reshape(m, 5, 2)
    shoulder_px = np.asarray(_project(cam, shoulder_c))
    band = _band_centre(cfg, elbow, wrist)
    band_pts = np.stack([_band_outline(band[k], forearm[k], cfg) for k in range(m)])
    band_px = np.asarray(_project(cam, band_pts.reshape(-1, 3))).reshape(m, -1, 2)
    arm_px = np.asarray(_project(cam, np.stack([elbow, wrist, hand_start, hand], 1).reshape(-1, 3)))
    arm_px = arm_px.reshape(m, 4, 2)
    depth = lambda X: (X @ R_cam.T + t_cam)[..., 2]  # noqa: E731
    f = float(cam.K[0, 0])
    skin, shirt = (120, 160, 215), (110, 70, 60)
    noise = np.empty((cfg.height, cfg.width, 3), np.uint8)
    # the sensor noise below is OpenCV's (cv2.randn, fast), whose generator is the process's own:
    # seeded here from the simulation's seed (its own stream), the frames do not depend on what else
    # the process drew from it before (another rendered clip)
    cv2.setRNGSeed(int(np.random.default_rng([cfg.seed, 31]).integers(1, 2**31 - 1)))
    frames = []
    fractions = np.zeros(m)
    roi = None
    light_phase = rng.uniform(0, 2 * np.pi)
    band_hue = _hue(cfg.band_bgr)
    if cfg.distractor_hue_offset is not None:
        distractor_bgr = _bgr_from_hsv(band_hue + cfg.distractor_hue_offset, 200, 190)
    label = np.zeros((cfg.height, cfg.width), np.uint8)
    shoulder_roi = None
    for k in range(m):
        img = background.copy()
        label[:] = 0
        cv2.fillConvexPoly(img, np.round(fixed_px[k, :4]).astype(np.int32), shirt)
        head_c, head_r = tuple(int(round(c)) for c in fixed_px[k, 4]), int(f * 0.1 / depth(head[k]))
        # the band behind the head (the hand at the back of it): the head is drawn over it
        head_in_front = depth(head[k]) < depth(band[k])
        if not head_in_front:
            cv2.circle(img, head_c, head_r, skin, -1)
        sh = tuple(int(round(c)) for c in shoulder_px[k])
        el, wr, hs, ha = (tuple(int(round(c)) for c in arm_px[k, j]) for j in range(4))
        cv2.line(img, sh, el, shirt, max(2, int(f * 0.09 / depth(elbow[k]))))
        cv2.line(img, el, wr, skin, max(2, int(f * 0.065 / depth(wrist[k]))))
        if cfg.shoulder_target:  # a magenta sticker on the shoulder joint, 5 cm across
            r_px = max(3, int(round(f * 0.025 / depth(shoulder_c[k]))))
            cv2.circle(img, sh, r_px, SHOULDER_TARGET_BGR, -1, lineType=cv2.LINE_AA)
            if shoulder_roi is None:  # the inner half of its box in the first frame
                shoulder_roi = [sh[0] - r_px // 2, sh[1] - r_px // 2, max(2, r_px), max(2, r_px)]
        hull = cv2.convexHull(np.round(band_px[k] * 16).astype(np.int32))
        hand_in_front = depth(hand[k]) < depth(wrist[k])
        if not hand_in_front:
            cv2.line(img, hs, ha, skin, max(2, int(f * 0.035 / depth(hand[k]))))
        if visible[k]:
            cv2.fillConvexPoly(img, hull, cfg.band_bgr, lineType=cv2.LINE_AA, shift=4)
            cv2.fillConvexPoly(label, hull, 1, shift=4)
            if roi is None and not roi_inside:
                # The inner half of the band's bounding box, as a user would draw it.
                x, y, w, h = cv2.boundingRect(hull // 16)
                roi = [int(x + w // 4), int(y + h // 4), max(2, w // 2), max(2, h // 2)]
        band_area = max(int(cv2.countNonZero(label)), 1) if visible[k] else 0
        if hand_in_front:
            cv2.line(img, hs, ha, skin, max(2, int(f * 0.035 / depth(hand[k]))))
            cv2.line(label, hs, ha, 0, max(2, int(f * 0.035 / depth(hand[k]))))
        if head_in_front:
            cv2.circle(img, head_c, head_r, skin, -1)
            cv2.circle(label, head_c, head_r, 0, -1)
        bx, by, bw, bh = cv2.boundingRect(hull // 16)
        centre = np.array([bx + bw / 2, by + bh / 2])
        if cfg.distractor_hue_offset is not None:
            # A ball of nearby hue circling the wrist at 1.5-3 band sizes (someone playing nearby).
            ang = 2 * np.pi * 0.25 * cam_t[k]
            radius = (1.5 + 0.75 * (1 + np.sin(0.7 * cam_t[k]))) * max(bw, bh, 12)
            c = centre + radius * np.array([np.cos(ang), np.sin(ang)])
            r_px = int(0.6 * max(bw, bh, 12))
            cv2.circle(img, (int(c[0]), int(c[1])), r_px, distractor_bgr, -1, lineType=cv2.LINE_AA)
        cover = _occluded(cfg, cam_t[k])
        if cover > 0:
            # Another hand passes in front of the wrist, sliding in from the left.
            size = 1.6 * max(bw, bh, 12)
            x1 = int(centre[0] - size + 2 * size * cover)
            x0 = x1 - int(3 * size)
            y0, y1 = int(centre[1] - size), int(centre[1] + size)
            cv2.rectangle(img, (x0, y0), (x1, y1), (95, 130, 180), -1)
            cv2.rectangle(label, (x0, y0), (x1, y1), 0, -1)
        for t0, d in cfg.crossings:
            # Someone walking past: a dark figure crossing the whole image in front of the arm.
            u = (cam_t[k] - t0) / d
            if 0.0 <= u <= 1.0:
                wide = int(0.25 * cfg.width)
                x0 = int(-wide + u * (cfg.width + wide))
                cv2.rectangle(img, (x0, 0), (x0 + wide, cfg.height), (60, 62, 70), -1)
                cv2.rectangle(label, (x0, 0), (x0 + wide, cfg.height), 0, -1)
        for t0, d in cfg.passes:
            # An object of the band's colour family carried across, over the band at t0.
            if abs(cam_t[k] - t0) <= d / 2:
                k0 = int(np.argmin(np.abs(cam_t - t0)))
                bx0, by0, bw0, bh0 = cv2.boundingRect(np.round(band_px[k0]).astype(np.int32))
                at = np.array([bx0 + bw0 / 2, by0 + bh0 / 2])
                speed = np.array([0.12, -0.06]) * cfg.width / d  # carried: ~85 px/s at 640 px
                c = at + speed * (cam_t[k] - t0)
                r_px = int(0.9 * max(bw0, bh0, 12))
                pass_bgr = _bgr_from_hsv(band_hue + cfg.pass_hue_offset, 190, 180)
                cv2.circle(img, (int(c[0]), int(c[1])), r_px, pass_bgr, -1, lineType=cv2.LINE_AA)
                cv2.circle(label, (int(c[0]), int(c[1])), r_px, 0, -1)
        fractions[k] = cv2.countNonZero(label) / band_area if band_area else 0.0
        if roi is None and roi_inside and visible[k]:
            inside = cv2.distanceTransform(label, cv2.DIST_L2, 3)
            y, x = np.unravel_index(int(np.argmax(inside)), inside.shape)
            r = int(inside[y, x] / math.sqrt(2))
            if r >= 1:  # a 3x3 square at least, all band
                roi = [int(x) - r, int(y) - r, 2 * r + 1, 2 * r + 1]
        gain = 1.0 + 0.06 * math.sin(2 * math.pi * 0.07 * k / cfg.camera_rate_hz + light_phase)
        lamp, warmth = _lighting(cfg, cam_t[k])
        if lamp != 1.0 or warmth != 0.0:
            img = cv2.multiply(img, np.array([lamp * (1 - warmth), lamp, lamp * (1 + warmth), 0.0]))
        cv2.randn(noise, (128, 128, 128), (3, 3, 3))
        frames.append(cv2.addWeighted(img, gain, noise, 1.0, -128.0))
    return frames, roi, fractions, shoulder_roi
