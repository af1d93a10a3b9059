"""CAMSHIFT tracking of the coloured wristband (paper section 3), with lost-target handling.

The user (or the simulator's metadata) gives a region around the band in the first frame. Its hue
histogram (H of HSV, pixels with enough saturation and brightness only, so that grey and dark
background does not vote) is back-projected onto every frame and ``cv2.CamShift`` finds the mode.
The reported position is the centroid of the back-projection inside the converged window (the paper:
"the mean position of the detected foreground").

Lost target: when the back-projection mass in the window falls below ``lost_fraction`` of the mass
seen at initialisation, or the window collapses, the frame is reported lost (empty ``u, v``) and the
tracker searches the whole frame for the largest blob of the stored histogram, re-acquiring when
one holds enough mass.

Honesty: a position is reported only when what the window holds looks like the band did in the
last frames. CAMSHIFT alone follows whatever of the band's colour is nearest: an object of a similar
hue passing over a hidden band, a hand covering part of it. Each frame's window is checked for
*size* (its back-projection mass against the band's recent mass: more than ``max_growth`` times
means something else of its colour is in it), *shape* (its aspect ratio against the band's recent
one, within a factor ``1 / min_shape``), *motion* (its centroid against the band's predicted
position: the constant-velocity extrapolation of the last accepted positions, or the arm's
prediction when the caller gives one, within ``jump_px`` or ``jump_sizes`` band sizes) and
*colour* (the Bhattacharyya coefficient of its hue histogram against the band's, at least
``min_colour``). A window that fails is not reported (empty ``u, v``, confidence 0); the tracker
then looks for a blob of the band's size near the predicted position (the band beside the
distractor), and otherwise restarts from the prediction next frame instead of following the
distractor away. ``confidence`` is the product of the five scores (mass against the first frame's,
size, shape, motion, colour), each in [0, 1].

The arm bounds the search: the caller may give each frame the region of the image the band can
occupy (``reach``: a convex polygon in pixels, e.g. the image of the sphere of forearm length around
the IMU's elbow, ``estimator.fusion.reach.ArmReach``). The back-projection is then cut to it, so
CAMSHIFT, the checks and the whole-frame re-acquisition see nothing of the band's colour outside
it: an object of the band's colour out of the arm's reach is never taken for the band. A frame with
no position says why (``TrackPoint.reason``): ``hidden`` (nothing of the band's size found),
``outside_reach`` (a blob of the band's size and colour was there, but outside the reachable
region), ``lookalike`` (one inside it, where a look-alike is), ``unconfirmed`` (a blob followed
but held back, below), ``refused`` (a window that failed a check).

Look-alikes: the arm cannot exclude an object of the band's colour *within* its reach. Every blob
of the band's colour and size seen apart from the accepted band is followed, frame by frame over
the whole picture (nearest blob within the motion gate, its velocity kept), for
``lookalike_frames`` frames after it was last seen; the band's search has them cut out (a disc of
their size at their predicted place, but for one over the band's last position), and the band is
never re-acquired where one of them is. While the band is not accepted, no new look-alike is taken
on: the band coming back must not become one.

A band that comes back where it could hardly have gone: an object of the band's colour that first
appears while the band is hidden is not a known look-alike. Each re-acquisition is scored by the
speed (band sizes a second) the band would have needed to get there off its course from where it was
last reported; above ``confirm_speed_sizes`` it is followed but not reported (``unconfirmed``) for
``confirm_frames``, and for ``switch_frames`` after a re-acquisition a new blob of
the band's size that needed half that speed or less takes its place (the band coming back from
where it went), the first becoming a look-alike; where what was taken has not moved since it
came back (``still_px``, ``still_frames``: an object at rest), one that needed any lower speed.
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

__all__ = [
    "TrackerConfig",
    "CamShiftTracker",
    "TrackPoint",
    "LOST_REASONS",
    "roi_within",
    "read_video",
    "track_frames",
    "find_band",
    "parse_hue",
    "HUES",
]

# OpenCV hue (0-180) of common band colours, for ``find_band`` / ``armtrack track --auto-roi``
HUES = {
    "red": 0,
    "orange": 15,
    "yellow": 30,
    "green": 60,
    "cyan": 90,
    "blue": 115,
    "magenta": 150,
    "pink": 165,
}


def parse_hue(text: str) -> int:
    """A colour name of :data:`HUES` or an OpenCV hue number (0-179)."""
    from .session import SessionError

    name = text.strip().lower()
    if name in HUES:
        return HUES[name]
    try:
        hue = int(name)
    except ValueError:
        hue = -1
    if not 0 <= hue < 180:
        raise SessionError(f"--auto-roi: expected a colour ({', '.join(HUES)}) or a hue 0-179, got {text!r}")
    return hue


def find_band(image: np.ndarray, hue: int, tolerance: int = 12, min_saturation: int = 80, min_value: int = 50,
              min_area_px: int = 30) -> tuple[int, int, int, int] | None:  # fmt: skip
    """The bounding box ``(x, y, w, h)`` (px) of the largest saturated blob of ``hue`` (OpenCV units,
    within ``tolerance``, circular) in a BGR image, or None when no blob reaches ``min_area_px``."""
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    gap = np.abs(hsv[..., 0].astype(int) - int(hue))
    gap = np.minimum(gap, 180 - gap)
    mask = ((gap <= tolerance) & (hsv[..., 1] >= min_saturation) & (hsv[..., 2] >= min_value)).astype(
        np.uint8
    )
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if n <= 1:
        return None
    k = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    x, y, w, h, area = (int(v) for v in stats[k])
    return (x, y, w, h) if area >= min_area_px else None


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings. Hue in OpenCV units (0-180), saturation and value 0-255."""

    hue_bins: int = 30
    hist_floor: float = 0.2  # histogram bins below this fraction of the peak are dropped
    min_saturation: int = 60
    min_value: int = 40
    lost_fraction: float = 0.25  # window mass / initial mass below this: lost
    min_window_px: int = 4
    reacquire_fraction: float = 0.4  # blob mass / initial mass needed to re-acquire
    max_iterations: int = 10
    epsilon_px: float = 0.5
    max_growth: float = 1.6  # window mass / the band's recent mass above this: not the band alone
    jump_px: float = 12.0  # motion gate: at least this far (px) from the predicted position ...
    jump_sizes: float = 1.5  # ... or this many band sizes (the window's recent sqrt(w h))
    min_colour: float = 0.6  # Bhattacharyya coefficient of the window's hue histogram to the band's
    min_shape: float = 0.4  # the window's aspect ratio against the band's recent one (min of ratios)
    recent_frames: int = 30  # the band's recent mass: the largest of the last accepted frames
    recent_rate: float = 0.2  # how fast the band's recent size follows accepted frames
    max_doubt_frames: int = 15  # refused this many frames in a row: start afresh from CAMSHIFT
    # look-alikes: blobs of the band's colour and size seen apart from the band are followed frame
    # by frame, and the band is never (re)acquired where one of them is now; one unseen this many
    # frames is forgotten (0: no memory)
    lookalike_frames: int = 60
    # a band re-acquired after it was lost farther off its course from where it was last reported
    # than this many band sizes per second since (0.36 m/s for a 6 cm band; the shared real trials'
    # wrist was at most 19 at any moment, 1.16 m/s) is followed but not reported for
    # ``confirm_frames`` frames (0: reported at once) ...
    confirm_speed_sizes: float = 6.0
    confirm_frames: int = 30
    # ... and for ``switch_frames`` frames after any re-acquisition, while what was taken is held
    # back or still where it came back, a new blob of the band's size
    # that would have come from where the band was last reported at half that speed or less is
    # taken for the band instead (the band coming back from behind a hand, where an object of its
    # colour appeared while it was hidden); 0: never
    switch_frames: int = 60
    # ... or, where what was taken has stayed within ``still_px`` (px) of where it came back for
    # ``still_frames`` frames or more, one that needed any lower speed: an object at rest that was
    # uncovered while the band was hidden does not move, a band coming back with the arm does
    # (``still_frames`` 0: only the half speed)
    still_px: float = 1.0
    still_frames: int = 10
    frame_rate: float = 30.0  # frames per second, for frames given without their times (update's t)


# why a frame has no position (camera.csv's lost_reason; empty where the band was tracked)
LOST_REASONS = ("hidden", "outside_reach", "refused", "repeated_frame", "lookalike", "unconfirmed")


@dataclass(frozen=True)
class TrackPoint:
    """One frame's result: centroid (px, raw image) or NaN when lost; back-projection mass ratio;
    where lost, why (one of :data:`LOST_REASONS`; empty when tracked)."""

    u: float
    v: float
    confidence: float
    reason: str = ""

    @property
    def tracked(self) -> bool:
        return not np.isnan(self.u)


class _Origin(NamedTuple):
    """The band's last report before it was lost: where (px), when (s), its mass, its motion a frame."""

    at: np.ndarray
    t: float
    mass: float | None
    velocity: np.ndarray


@dataclass
class _Lookalike:
    """An object of the band's colour and size seen apart from the band: where it was (px), its
    motion per frame and the frames since it was last seen."""

    at: np.ndarray
    velocity: np.ndarray
    size: float  # sqrt(w h) of its blob (px)
    unseen: int = 0

    def predicted(self) -> np.ndarray:
        """Where it is now: carried by its motion for at most 3 frames unseen (then it is where the
        motion would have left it; a guess further on would cut the picture at random)."""
        return self.at + self.velocity * min(self.unseen + 1, 3)

    def radius(self) -> float:
        """How far (px) from its predicted place it may be: its half size, more as it moves unseen,
        by at most its size."""
        spread = min(float(np.hypot(*self.velocity)) * self.unseen, self.size)
        return 0.6 * self.size + 1.0 + spread


class CamShiftTracker:
    """Stateful CAMSHIFT over a frame sequence. ``roi`` is ``(x, y, w, h)`` in the first frame (px)."""

    def __init__(
        self, first_frame: np.ndarray, roi: tuple[int, int, int, int], config: TrackerConfig | None = None
    ):
        self.config = config or TrackerConfig()
        h_img, w_img = first_frame.shape[:2]
        x, y, w, h = (int(round(c)) for c in roi)
        x, y = max(0, x), max(0, y)
        w, h = min(w, w_img - x), min(h, h_img - y)
        if w < 2 or h < 2:
            raise ValueError(
                f"roi {roi}: expected a region of at least 2x2 px inside the {w_img}x{h_img} image"
            )
        hsv = cv2.cvtColor(first_frame, cv2.COLOR_BGR2HSV)
        mask = self._mask(hsv)
        patch, patch_mask = hsv[y : y + h, x : x + w], mask[y : y + h, x : x + w]
        if cv2.countNonZero(patch_mask) < 4:
            raise ValueError(f"roi {roi}: no saturated colour in the region; is the band inside it?")
        hist = cv2.calcHist([patch], [0], patch_mask, [self.config.hue_bins], [0, 180])
        # A region drawn around the band also catches some skin or background: keep the dominant hues.
        hist[hist < self.config.hist_floor * hist.max()] = 0
        cv2.normalize(hist, hist, 0, 255, cv2.NORM_MINMAX)
        self.hist = hist
        self.window = (x, y, w, h)
        self.reference_mass = max(float(self._backproject(hsv, mask)[y : y + h, x : x + w].sum()), 1.0)
        self.lost = False
        ref = hist.ravel().astype(float)
        self._ref_hue = ref / ref.sum()  # the band's hue distribution (the colour score's reference)
        # the band's recent appearance: from the first frame CAMSHIFT converges on (the region a
        # user draws is a part of the band, or more than it)
        self._masses: deque = deque(maxlen=self.config.recent_frames)
        self.recent_size = float(np.sqrt(w * h))
        self.recent_aspect = w / h  # the window's width / height
        self._doubts = 0  # frames refused in a row
        self._last: np.ndarray | None = None  # last accepted position (px) ...
        self._velocity = np.zeros(2)  # ... and its motion per frame
        self._gap = 0  # frames since then
        self._why = "hidden"  # why the frame being tracked has no position, when it has none
        self._lookalikes: list[_Lookalike] = []  # objects of the band's colour seen apart from it
        # where the band was last reported (px) and when (s: the frame's time, or its number over
        # the frame rate where frames come without times)
        self._frame, self._now = 0, 0.0
        self._known, self._known_t = np.array([x + 0.5 * w, y + 0.5 * h]), 0.0
        self._reacquired = False  # the window came from a re-acquisition, not yet accepted
        self._origin = _Origin(self._known, 0.0, None, np.zeros(2))
        self._first_t: float | None = None  # the first frame's time (s), where frames have times
        self._arrival = 0.0  # the implied speed (band sizes a second) of the band's last re-acquisition
        self._arrived_at = self._known  # and where it was re-acquired (px)
        self._still = 0  # frames since then that it has stayed within still_px of there (-1: moved)
        self._unconfirmed = -1  # frames an unconfirmed band has been followed (-1: confirmed)
        self._switchable = 0  # frames left in which a rival may take the band

    def _mask(self, hsv: np.ndarray) -> np.ndarray:
        c = self.config
        return cv2.inRange(hsv, (0, c.min_saturation, c.min_value), (180, 255, 255))

    def _backproject(self, hsv: np.ndarray, mask: np.ndarray) -> np.ndarray:
        prob = cv2.calcBackProject([hsv], [0], self.hist, [0, 180], 1)
        prob &= mask
        return prob

    def _blobs(self, prob: np.ndarray, min_mass: float = 0.0):
        """Connected blobs (8-connected) of the back-projection above a quarter of its range:
        ``(box, mass, centroid)`` each, of those that can hold ``min_mass`` (at most 255 a pixel).
        By their outer contours: a frame's few blobs cost a few tens of microseconds, where
        labelling every pixel cost 1.8 ms (640x480, one thread)."""
        _, binary = cv2.threshold(prob, 64, 255, cv2.THRESH_BINARY)
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        out = []
        for contour in contours:
            x, y, w, h = cv2.boundingRect(contour)
            if 255.0 * w * h < min_mass:
                continue
            inside = np.zeros((h, w), np.uint8)
            cv2.drawContours(inside, [contour - np.array([x, y], np.int32)], -1, 255, cv2.FILLED)
            inside &= binary[y : y + h, x : x + w]  # the blob's own pixels (not its holes)
            m = cv2.moments(inside, binaryImage=True)
            if m["m00"] <= 0:
                continue
            mass = float(prob[y : y + h, x : x + w][inside > 0].sum())
            out.append(((x, y, w, h), mass, np.array([x + m["m10"] / m["m00"], y + m["m01"] / m["m00"]])))
        return out

    def _mass_range(self, fraction: float, recent: float | None) -> tuple[float, float]:
        """A blob that could be the band holds from ``fraction`` of the first frame's mass to
        ``max_growth`` times the band's ``recent`` mass (no upper bound before there is one)."""
        c = self.config
        return fraction * self.reference_mass, c.max_growth * recent if recent else np.inf

    def _reacquire(self, prob: np.ndarray, lookalikes: bool = False) -> tuple[int, int, int, int] | None:
        """The heaviest blob of the band's size (from ``reacquire_fraction`` of the first frame's
        mass to ``max_growth`` times the recent mass), not where a followed look-alike is (unless
        ``lookalikes``), or None."""
        lo, hi = self._mass_range(self.config.reacquire_fraction, self.recent_mass)
        fits = [
            (mass, box)
            for box, mass, centre in self._blobs(prob)
            if lo <= mass <= hi and (lookalikes or not self._is_lookalike(centre))
        ]
        return max(fits)[1] if fits else None

    def _near(self, prob: np.ndarray, at: np.ndarray, gate: float):
        """The blob of the band's size nearest to ``at`` within ``gate`` px, or None."""
        lo, hi = self._mass_range(self.config.lost_fraction, self.recent_mass)
        fits = [
            (float(np.hypot(*(centre - at))), box)
            for box, mass, centre in self._blobs(prob)
            if lo <= mass <= hi and np.hypot(*(centre - at)) <= gate and not self._is_lookalike(centre)
        ]
        return min(fits)[1] if fits else None

    def _separation(self) -> float:
        """How far (px) a blob's centre must be from another's to be a different object: the
        motion gate's base, ``jump_px`` or ``jump_sizes`` band sizes."""
        c = self.config
        return max(c.jump_px, c.jump_sizes * self.recent_size)

    def _is_lookalike(self, centre) -> bool:
        """Whether ``centre`` (px) is where a followed look-alike is now (:meth:`_Lookalike.radius`)."""
        return any(np.hypot(*(centre - o.predicted())) <= o.radius() for o in self._lookalikes)

    def _without_lookalikes(self, prob: np.ndarray) -> np.ndarray:
        """``prob`` with the followed look-alikes cut out (a disc of :meth:`_Lookalike.radius` at
        each predicted place), but for one over the band's last position (the band is not cut)."""
        cut = None
        for o in self._lookalikes:
            at = o.predicted()
            if self._last is not None and np.hypot(*(at - self._last)) < o.radius():
                continue
            cut = prob.copy() if cut is None else cut
            cv2.circle(cut, (int(round(at[0])), int(round(at[1]))), int(np.ceil(o.radius())), 0, -1)
        return prob if cut is None else cut

    def _follow_lookalikes(self, prob: np.ndarray, band: np.ndarray | None) -> None:
        """Follow the look-alikes in this frame's back-projection: each to the nearest blob within
        its motion gate that holds a quarter of the band's mass (one partly hidden, or at the
        picture's edge, is still followed). Where the band was accepted (``band``, px), blobs that
        could be taken for it (its re-acquisition mass, at least half its size) apart from it that
        no look-alike took are new ones; where it was not, none is added (the band coming back
        must not become a look-alike)."""
        c = self.config
        if not c.lookalike_frames:
            return
        lo, hi = self._mass_range(c.lost_fraction, self.recent_mass)
        sep = self._separation()
        found = [
            (np.asarray(centre, float), float(np.sqrt(box[2] * box[3])), mass)
            for box, mass, centre in self._blobs(prob, lo)
            if lo <= mass <= hi and (band is None or np.hypot(*(centre - band)) > sep)
        ]
        taken = set()
        for o in sorted(self._lookalikes, key=lambda o: o.unseen):
            gate = sep * (1.0 + 0.5 * o.unseen)
            options = [
                (float(np.hypot(*(x - o.predicted()))), i)
                for i, (x, _, _) in enumerate(found)
                if i not in taken
            ]
            d, i = min(options) if options else (np.inf, -1)
            if d <= gate:
                x, size, _ = found[i]
                o.velocity = 0.5 * o.velocity + 0.5 * (x - o.at) / (o.unseen + 1)
                o.at, o.size, o.unseen = x, max(size, 0.5 * o.size), 0
                taken.add(i)
            else:
                o.unseen += 1
        self._lookalikes = [o for o in self._lookalikes if o.unseen < c.lookalike_frames]
        if band is not None:  # what could be taken for the band (not the specks of a room's texture)
            strong = c.reacquire_fraction * self.reference_mass
            self._lookalikes += [
                _Lookalike(x, np.zeros(2), size)
                for i, (x, size, mass) in enumerate(found)
                if i not in taken and mass >= strong and size >= 0.5 * self.recent_size
            ]

    def _colour(self, hsv: np.ndarray, mask: np.ndarray, window) -> float:
        x, y, w, h = window
        hist = cv2.calcHist(
            [hsv[y : y + h, x : x + w]], [0], mask[y : y + h, x : x + w], [self.config.hue_bins], [0, 180]
        )
        total = float(hist.sum())
        if total <= 0:
            return 0.0
        return float(np.sum(np.sqrt(hist.ravel() / total * self._ref_hue)))

    def _measure(self, prob, hsv, mask, window):
        """Mass, centroid (px) and colour score of the back-projection in ``window``."""
        x, y, w, h = window
        sub = prob[y : y + h, x : x + w]
        m = cv2.moments(sub)
        if m["m00"] <= 0:
            return float(sub.sum()), None, 0.0
        # Pixel centres: column index i covers [i - 0.5, i + 0.5] in OpenCV's sub-pixel convention.
        centre = np.array([x + m["m10"] / m["m00"], y + m["m01"] / m["m00"]])
        return float(sub.sum()), centre, self._colour(hsv, mask, window)

    @property
    def recent_mass(self) -> float | None:
        """The band's recent back-projection mass: the largest of the last accepted frames (a hand
        or an object covering part of it for a moment does not lower it)."""
        return max(self._masses) if self._masses else None

    def _lose(self, confidence: float = 0.0) -> TrackPoint:
        self.lost = True
        self._last = None
        return TrackPoint(np.nan, np.nan, confidence, self._why)

    def _reason(self, reachable: np.ndarray, outside: np.ndarray | None) -> str:
        """Why a frame has no position when nothing of the band's size was found: a blob of its
        size in the back-projection ``outside`` the reachable region, one in the ``reachable``
        back-projection (look-alikes not cut out) where a followed look-alike is (``lookalike``),
        or hidden."""
        if outside is not None and self._reacquire(outside, lookalikes=True) is not None:
            return "outside_reach"
        if self._lookalikes and self._reacquire(reachable, lookalikes=True) is not None:
            return "lookalike"
        return "hidden"

    def update(
        self,
        frame: np.ndarray,
        predicted: tuple[float, float] | None = None,
        reach: np.ndarray | None = None,
        t: float | None = None,
    ) -> TrackPoint:
        """Track one BGR frame. ``predicted``: where the arm's model expects the band (px), when
        the caller has a prediction; else the band's own constant-velocity extrapolation.
        ``reach``: the convex region (``(k, 2)`` polygon, px) the band can occupy in this frame;
        nothing outside it is taken for the band (None: the whole frame). ``t``: the frame's time
        (s), so that a stalled or dropping camera's gaps count (None: frames ``frame_rate`` apart)."""
        if t is not None and np.isfinite(t):
            if self._first_t is None:  # times from the first frame's, which the tracker began at
                self._first_t = float(t) - self._frame / self.config.frame_rate
            self._now = float(t) - self._first_t
        else:
            self._now = self._now + 1.0 / self.config.frame_rate if self._frame else 0.0
        hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
        mask = self._mask(hsv)
        prob = whole = self._backproject(hsv, mask)
        outside = None
        if reach is not None:
            inside = np.zeros(prob.shape, np.uint8)
            cv2.fillConvexPoly(inside, np.round(np.asarray(reach, float)).astype(np.int32), 255)
            outside = cv2.bitwise_and(prob, cv2.bitwise_not(inside))
            prob = cv2.bitwise_and(prob, inside)
        search = self._without_lookalikes(prob)  # the band's: within reach, the look-alikes cut out
        point = self._track(hsv, mask, prob, search, outside, predicted)
        band = None
        if point.tracked:
            point = self._arrived(point, search, hsv, mask)
            band = np.array([point.u, point.v])
        # look-alikes are followed over the whole frame: one that leaves the arm's reach and comes back
        # while the band is hidden is still known
        self._follow_lookalikes(whole, band)
        self._frame += 1
        if point.reason:  # not reported (a band not yet confirmed keeps its position until here)
            return TrackPoint(np.nan, np.nan, 0.0, point.reason)
        return point

    def _speed(self, centre) -> float:
        """How fast (band sizes a second) the band would have had to move off its course to be at
        ``centre`` (px) in this frame: from where it was last reported before it was lost, standing
        there or going on at its motion then, whichever is nearer (less half a band size for where
        in it a centroid lies)."""
        o = self._origin
        seconds = max(self._now - o.t, 1.0 / self.config.frame_rate)
        frames = seconds * self.config.frame_rate  # the motion a frame, at the frame rate
        centre = np.asarray(centre)
        off = min(np.hypot(*(centre - o.at)), np.hypot(*(centre - o.at - o.velocity * frames)))
        gap = max(float(off) - 0.5 * self.recent_size, 0.0)
        return gap / max(self.recent_size, 1.0) / seconds

    def _arrived(self, point: TrackPoint, search, hsv, mask) -> TrackPoint:
        """Where the band came back after it was lost (a re-acquisition, or a rival of it): whether
        it is reported yet (:attr:`TrackerConfig.confirm_speed_sizes`), and the rival in this
        frame's ``search`` that takes it when one arrives from where the band was last reported at
        half the speed or less. A point withheld keeps its position with the reason
        ``unconfirmed`` (:meth:`update` drops it)."""
        c = self.config
        centre = np.array([point.u, point.v])
        if self._reacquired:  # the first frame accepted since the band was re-acquired
            self._reacquired = False
            self._origin = _Origin(self._known, self._known_t, self.recent_mass, self._velocity.copy())
            self._arrive(centre, self._speed(centre))
            self._switchable = c.switch_frames
        elif self._switchable > 0 and (
            # not yet reported, or still where it came back
            self._unconfirmed >= 0 or np.hypot(*(centre - self._arrived_at)) <= self.recent_size
        ):
            if self._still >= 0:
                self._still = self._still + 1 if np.hypot(*(centre - self._arrived_at)) <= c.still_px else -1
            at_rest = c.still_frames > 0 and self._still >= c.still_frames
            rival = self._rival(search, centre, 1.0 if at_rest else 0.5)
            if rival is not None:
                box, speed = rival
                mass, at, colour = self._measure(search, hsv, mask, box)
                if at is not None:
                    # the band it was taken for is an object of its colour, seen apart from the band
                    self._lookalikes.append(_Lookalike(centre, self._velocity.copy(), self.recent_size))
                    self.window, self._last, self._velocity, self._gap = box, at, np.zeros(2), 0
                    self._masses.append(mass)
                    centre = at
                    self._arrive(at, speed)
                    score = min(mass / self.reference_mass, 1.0) * colour
                    point = TrackPoint(float(at[0]), float(at[1]), score)
        self._switchable = max(self._switchable - 1, 0)
        if self._unconfirmed >= 0:
            self._unconfirmed += 1
            if self._unconfirmed <= c.confirm_frames:
                return TrackPoint(point.u, point.v, 0.0, "unconfirmed")
            self._unconfirmed = -1
        self._known, self._known_t = centre, self._now
        return point

    def _arrive(self, centre: np.ndarray, speed: float) -> None:
        """The band taken at ``centre`` (px), ``speed`` band sizes a second off its course: held
        back when that is above ``confirm_speed_sizes``."""
        c = self.config
        self._arrival, self._arrived_at, self._still = speed, centre, 0
        self._unconfirmed = 0 if c.confirm_frames and speed > c.confirm_speed_sizes else -1

    def _rival(self, search: np.ndarray, band: np.ndarray, fraction: float = 0.5):
        """A blob of the band's size in ``search``, apart from the band (``band``, px) and from the
        look-alikes, that would have come from where the band was last reported at ``fraction`` of
        the speed of the band's last re-acquisition or less (below it where ``fraction`` is 1):
        ``(box, speed)``, or None. Its mass is weighed against the band's before it was lost."""
        lo, hi = self._mass_range(self.config.reacquire_fraction, self._origin.mass)
        sep = self._separation()
        options = [
            (self._speed(centre), box)
            for box, mass, centre in self._blobs(search, lo)
            if lo <= mass <= hi
            and np.sqrt(box[2] * box[3]) >= 0.5 * self.recent_size
            and np.hypot(*(centre - band)) > sep
            and not self._is_lookalike(centre)
        ]
        if not options:
            return None
        speed, box = min(options)
        ok = speed < self._arrival if fraction >= 1.0 else speed <= fraction * self._arrival
        return (box, speed) if ok else None

    def _track(self, hsv, mask, reachable, prob, outside, predicted) -> TrackPoint:
        c = self.config
        self._why = "hidden"
        returning = self.lost or self._gap > 0  # the band was not accepted on the last frame
        if self.lost:
            found = self._reacquire(prob)
            if found is None:
                return TrackPoint(np.nan, np.nan, 0.0, self._reason(reachable, outside))
            self.window, self.lost, self._reacquired = found, False, True
        criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, c.max_iterations, c.epsilon_px)
        _, window = cv2.CamShift(prob, self.window, criteria)
        x, y, w, h = window
        if w < c.min_window_px or h < c.min_window_px:
            self._why = self._reason(reachable, outside)
            return self._lose()
        mass, centre, colour = self._measure(prob, hsv, mask, window)
        self._gap += 1
        at = None
        if predicted is not None:
            at = np.asarray(predicted, float)
        elif self._last is not None:
            at = self._last + self._velocity * self._gap
        gate = max(c.jump_px, c.jump_sizes * self.recent_size) * (1.0 + 0.5 * (self._gap - 1))
        if centre is None or mass < c.lost_fraction * self.reference_mass:
            near = self._near(prob, at, gate) if at is not None else None  # the band moved on
            if near is None:
                self._why = self._reason(reachable, outside)
                return self._lose(mass / self.reference_mass)
            window = near
            mass, centre, colour = self._measure(prob, hsv, mask, window)
            if centre is None:
                return self._lose()
        jump = float(np.hypot(*(centre - at))) if at is not None else 0.0
        if self._doubts >= c.max_doubt_frames:  # refused for long: the band may have changed
            self._masses.clear()
            self._last, self._doubts = None, 0
            at, jump = None, 0.0
            self._reacquired = True  # taken afresh: scored as a re-acquisition
        if not self._masses:
            self._masses.append(mass)
            self.recent_size = float(np.sqrt(window[2] * window[3]))
            self.recent_aspect = window[2] / window[3]
        growth = mass / self.recent_mass
        shape = self._shape(window)
        lookalike = returning and self._is_lookalike(centre)  # coming back onto an object seen apart
        if growth > c.max_growth or jump > gate or colour < c.min_colour or shape < c.min_shape or lookalike:
            # Not the band alone (something of its colour over or beside it, or the window ran off
            # its path): the band's size of blob near where it should be, if there is one.
            near = self._near(prob, at if at is not None else centre, gate)
            if near is None:
                self._doubts += 1
                if at is not None:  # restart from the prediction, not from the distractor
                    half = 0.5 * self.recent_size
                    self.window = (
                        int(at[0] - half),
                        int(at[1] - half),
                        max(int(2 * half), 2),
                        max(int(2 * half), 2),
                    )
                    self.window = self._clip(self.window, prob.shape)
                return TrackPoint(np.nan, np.nan, 0.0, "refused")
            window = near
            mass, centre, colour = self._measure(prob, hsv, mask, window)
            if centre is None:
                self._doubts += 1
                return TrackPoint(np.nan, np.nan, 0.0, "refused")
            jump = float(np.hypot(*(centre - at))) if at is not None else 0.0
            growth, shape = mass / self.recent_mass, self._shape(window)
        self.window = window
        self._doubts = 0
        self._masses.append(mass)
        r = c.recent_rate
        self.recent_size += r * (np.sqrt(window[2] * window[3]) - self.recent_size)
        self.recent_aspect += r * (window[2] / window[3] - self.recent_aspect)
        if self._last is not None:
            self._velocity = (centre - self._last) / self._gap
        self._last, self._gap = centre, 0
        scores = (
            min(mass / self.reference_mass, 1.0),
            min(growth, 1.0 / growth),
            shape,
            max(0.0, 1.0 - jump / gate) if at is not None else 1.0,
            colour,
        )
        return TrackPoint(float(centre[0]), float(centre[1]), float(np.prod(scores)))

    def _shape(self, window) -> float:
        a = window[2] / max(window[3], 1)
        return float(min(a / self.recent_aspect, self.recent_aspect / a))

    @staticmethod
    def _clip(window, shape):
        x, y, w, h = window
        x = min(max(x, 0), shape[1] - w)
        y = min(max(y, 0), shape[0] - h)
        return (x, y, w, h)


def read_video(path: str | Path) -> Iterator[tuple[float, np.ndarray]]:
    """Frames of a video file with their container timestamps (s); see :mod:`sensors.video`."""
    from .video import VideoSource

    with VideoSource.open(path) as source:
        for f in source:
            yield f.t, f.image


def track_frames(
    frames: Iterable[np.ndarray], roi: tuple[int, int, int, int], config: TrackerConfig | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Track every frame; returns ``(uv, confidence)`` with ``uv`` NaN where the band was lost."""
    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        raise ValueError("no frames to track") from None
    ((uv, confidence),) = track_targets(itertools.chain([first], it), [roi], config)
    return uv, confidence


def track_targets(
    frames: Iterable[np.ndarray],
    rois: Sequence[tuple[int, int, int, int]],
    config: TrackerConfig | None = None,
    reach: Callable[[int], np.ndarray | None] | None = None,
    reasons: list[str] | None = None,
    times: Callable[[int], float] | None = None,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """One tracker per region of the first frame (the band, a shoulder target), all in one pass
    over the frames; ``(uv, confidence)`` per region, ``uv`` NaN where that target was lost.
    ``reach(k)``: the region (convex polygon, px) the first target (the band) can occupy in frame
    ``k``, or None (see :meth:`CamShiftTracker.update`). ``reasons``, when given, receives the
    first target's :attr:`TrackPoint.reason` per frame. ``times(k)``: frame ``k``'s time (s; None:
    frames ``TrackerConfig.frame_rate`` apart)."""
    it = iter(frames)
    try:
        first = next(it)
    except StopIteration:
        raise ValueError("no frames to track") from None
    trackers = [CamShiftTracker(first, tuple(roi), config) for roi in rois]
    points: list[list[TrackPoint]] = [[] for _ in trackers]
    for k, frame in enumerate(itertools.chain([first], it)):
        at = times(k) if times is not None else None
        for j, (t, out) in enumerate(zip(trackers, points, strict=True)):
            out.append(t.update(frame, reach=reach(k) if reach is not None and j == 0 else None, t=at))
    if reasons is not None:
        reasons[:] = [p.reason for p in points[0]]
    return [
        (np.array([[p.u, p.v] for p in pts], float), np.array([p.confidence for p in pts], float))
        for pts in points
    ]


def roi_within(roi, polygon) -> bool:
    """Whether the centre of ``roi`` (X, Y, W, H, px) lies inside ``polygon`` (the arm's reach)."""
    x, y, w, h = roi
    contour = np.asarray(polygon, np.float32).reshape(-1, 1, 2)
    return cv2.pointPolygonTest(contour, (float(x + w / 2), float(y + h / 2)), False) >= 0


def outside_reach_message(roi) -> str:
    """What is said when the band's first region lies outside the arm's reach."""
    return (
        f"the band's region {tuple(roi)} lies outside where the arm can put it (session.json's camera "
        "pose or lengths disagree with the video); tracking over the whole frame"
    )


def track_session(
    session,
    roi: tuple[int, int, int, int] | None = None,
    config: TrackerConfig | None = None,
    shoulder_roi: tuple[int, int, int, int] | None = None,
    reach: Callable[[float], np.ndarray | None] | None = None,
):
    """CAMSHIFT over a session's video; returns the ``camera.csv`` table (with ``confidence`` and
    ``lost_reason`` columns, see :data:`LOST_REASONS`; a frame whose picture repeats the previous
    one, a frozen camera, gets no position). ``reach(t)``: the region (convex polygon, px) the band
    can occupy at frame time ``t`` (s, the session's clock), e.g.
    ``estimator.fusion.reach.ArmReach(session)``; where the band's region in the first frame lies
    outside it (a wrong camera pose or lengths), it is not used, with a warning.
    Frame times come from ``video_t0``/``video_fps`` in ``session.json`` when given, else from the
    container's timestamps. ``roi`` defaults to the renderer's box (``simulation.band_roi``, or
    ``virtual_sensors.band_roi`` of a video rendered from motion capture), else to the box a
    previous ``armtrack track`` stored (``tracking.band_roi``). ``shoulder_roi`` (default: the
    same blocks' ``shoulder_roi`` where given) is a second target's
    region, on the shoulder: the table gains ``shoulder_u, shoulder_v``."""
    from .session import SessionError, camera_table

    video = session.video_path
    if video is None:
        raise SessionError(
            f"{session.path / 'session.json'}: field 'video': missing; this session has no video to track"
        )
    if not video.exists():
        raise SessionError(f"{video}: video named in session.json not found")
    rendered = [session.meta.get(k, {}) for k in ("simulation", "virtual_sensors", "tracking")]
    if roi is None:
        roi = next((block["band_roi"] for block in rendered if block.get("band_roi")), None)
        if roi is None:
            raise SessionError(
                f"{session.path}: no default region for the band; give --roi X,Y,W,H (px, first frame) "
                "or --auto-roi COLOUR"
            )
    if shoulder_roi is None:
        shoulder_roi = next((block["shoulder_roi"] for block in rendered if block.get("shoulder_roi")), None)
    from .video import VideoSource

    rois = [tuple(roi)] + ([tuple(shoulder_roi)] if shoulder_roi is not None else [])
    stamps, repeated = [], []
    meta = session.meta
    recorded = None
    if "video_timestamps" in meta:  # a recording: frame times on the session clock
        from .session import Schema, read_table

        name = meta["video_timestamps"]
        recorded = read_table(session.path / name, Schema(name, ("t",)))["t"]

    def frame_time(k: int) -> float:
        if recorded is not None:
            return float(recorded[k]) if k < len(recorded) else float("nan")
        if "video_fps" in meta:
            return float(meta.get("video_t0", 0.0)) + k / float(meta["video_fps"])
        return stamps[k] + float(meta.get("video_t0", 0.0))

    use_reach = reach is not None

    def region(k: int):
        nonlocal use_reach
        if not use_reach:
            return None
        polygon = reach(frame_time(k))
        if k == 0 and polygon is not None and not roi_within(rois[0], polygon):
            import warnings

            warnings.warn(f"{session.path}: {outside_reach_message(rois[0])}", stacklevel=3)
            use_reach = False
            return None
        return polygon

    reasons: list[str] = []
    with VideoSource.open(video) as source:

        def frames_of():
            for f in source:
                stamps.append(f.t)
                repeated.append(f.repeated)
                yield f.image

        try:
            tracked = track_targets(frames_of(), rois, config, region, reasons, frame_time)
            (uv, confidence), shoulder = tracked[0], tracked[1:]
        except SessionError:
            raise
        except ValueError as exc:
            raise SessionError(f"{video}: {exc}") from None
    # a frozen camera's repeated pictures hold no position at their times (sensors.video)
    again = np.asarray(repeated[: len(uv)], bool)
    uv[again], confidence[again] = np.nan, 0.0
    reasons = ["repeated_frame" if r else why for why, r in zip(reasons, again, strict=True)]
    shoulder_uv = shoulder[0][0] if shoulder else None
    if shoulder_uv is not None:
        shoulder_uv[again] = np.nan
    if source.dropped:
        import warnings

        warnings.warn(
            f"{video}: {source.dropped} dropped frames detected in {len(source.gaps)} gaps", stacklevel=2
        )
    if recorded is not None:
        n = min(len(recorded), len(uv))  # a killed recording may hold one more time than frames, or fewer
        uv, confidence, t, reasons = uv[:n], confidence[:n], recorded[:n], reasons[:n]
        shoulder_uv = None if shoulder_uv is None else shoulder_uv[:n]
    elif "video_fps" in meta and not source.dropped:
        t = float(meta.get("video_t0", 0.0)) + np.arange(len(uv)) / float(meta["video_fps"])
    else:
        t = np.asarray(stamps) + float(meta.get("video_t0", 0.0))
    extra = {"confidence": [f"{c:.3f}" for c in confidence], "lost_reason": list(reasons)}
    return camera_table(t, uv, extra, shoulder_uv)


def tracking_errors(tracked, truth) -> dict:
    """How far tracked pixels are from true ones (two ``camera.csv``-like tables, row for row, e.g.
    a simulation's ``truth_camera.csv``): frame count, frames lost (no position) and the median
    and 95th percentile of the error over the others (px)."""
    err = np.linalg.norm(tracked.stack("u", "v") - truth.stack("u", "v"), axis=1)
    found = ~np.isnan(err)
    return {
        "frames": len(tracked),
        "lost": int((~found).sum()),
        "median_px": float(np.median(err[found])) if found.any() else None,
        "p95_px": float(np.percentile(err[found], 95)) if found.any() else None,
    }
