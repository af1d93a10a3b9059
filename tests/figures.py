"""What a written figure must show, read from its PNG: the tests of the commands that write one."""

import cv2
import numpy as np


def plotted_hues(path, min_pixels: int = 150) -> list[int]:
    """The hues (OpenCV's 0-179, in bins of 6) drawn in the figure with at least ``min_pixels``
    saturated pixels each: one per plotted line colour (greys, text and white left out)."""
    image = cv2.imread(str(path))
    assert image is not None, f"{path}: not an image"
    hsv = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)
    ink = (hsv[..., 1] > 90) & (hsv[..., 2] > 60)
    counts = np.bincount(hsv[..., 0][ink] // 6, minlength=30)
    return [int(6 * b) for b in np.flatnonzero(counts >= min_pixels)]


def assert_figure(path, min_size=(800, 600), colours: int = 1, min_pixels: int = 150) -> None:
    """``path`` is a PNG at least ``min_size`` (width, height) px with at least ``colours`` plotted
    line colours of ``min_pixels`` each (a blank or a half-drawn figure fails)."""
    image = cv2.imread(str(path))
    assert image is not None, f"{path}: not an image"
    h, w = image.shape[:2]
    assert w >= min_size[0] and h >= min_size[1], (path, w, h)
    hues = plotted_hues(path, min_pixels)
    assert len(hues) >= colours, (path, hues)
