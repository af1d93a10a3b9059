"""The simulated exercises: each a flexion and upper-arm motion profile over time, with repetitions."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def _smooth_noise(rng: np.random.Generator, t: np.ndarray, scale: float, max_hz: float = 0.4) -> np.ndarray:
    """A smooth random signal (sum of a few low-frequency sines), unit-ish RMS times ``scale``."""
    out = np.zeros_like(t)
    for _ in range(4):
        f = rng.uniform(0.05, max_hz)
        out += np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return scale * out / 2.0


def _repetitions(rng: np.random.Generator, t: np.ndarray, period: float) -> np.ndarray:
    """Repetition profile in [0, ~1]: 0 at rest, 1 at the end of the movement, with period and
    amplitude varying by ~10 % from one repetition to the next, and a short hold at both ends."""
    freq = (1.0 / period) * (1.0 + _smooth_noise(rng, t, 0.1, 0.15))
    phase = np.concatenate([[0.0], np.cumsum(0.5 * (freq[1:] + freq[:-1]) * np.diff(t))])
    c = 0.5 * (1.0 - np.cos(2 * np.pi * phase))
    c = c * c * (3.0 - 2.0 * c)  # smoothstep: dwell at rest and at the target
    return c * (1.0 + _smooth_noise(rng, t, 0.08, 0.1))


def _reach(rng, t):
    c = _repetitions(rng, t, 4.5)
    e = 20.0 + 60.0 * c + _smooth_noise(rng, t, 2.0)
    p = -15.0 + _smooth_noise(rng, t, 8.0, 0.1)
    r = -25.0 + 10.0 * c + _smooth_noise(rng, t, 3.0)
    a = 95.0 - 75.0 * c + _smooth_noise(rng, t, 3.0)
    return e, p, r, a, c


def _elbow_flexion(rng, t):
    c = _repetitions(rng, t, 3.5)
    e = 15.0 + 5.0 * c + _smooth_noise(rng, t, 2.0)
    p = -20.0 + _smooth_noise(rng, t, 5.0, 0.1)
    r = -30.0 + _smooth_noise(rng, t, 3.0)
    a = 15.0 + 110.0 * c + _smooth_noise(rng, t, 3.0)
    return e, p, r, a, c


def _abduction(rng, t):
    c = _repetitions(rng, t, 5.0)
    e = 15.0 + 65.0 * c + _smooth_noise(rng, t, 2.0)
    p = -80.0 + 10.0 * c + _smooth_noise(rng, t, 4.0, 0.1)
    r = -80.0 + _smooth_noise(rng, t, 4.0)
    a = 35.0 + 15.0 * c + _smooth_noise(rng, t, 3.0)
    return e, p, r, a, c


def _mixed(rng, t):
    """Reach, then elbow flexion, then abduction, blended smoothly over the session."""
    parts = [f(rng, t) for f in (_reach, _elbow_flexion, _abduction)]
    span = t[-1] - t[0] if len(t) > 1 else 1.0
    centres = t[0] + span * np.array([1 / 6, 1 / 2, 5 / 6])
    w = np.exp(-0.5 * ((t[None, :] - centres[:, None]) / (span / 6.0)) ** 2)
    w /= w.sum(axis=0, keepdims=True)
    return tuple(sum(w[k] * parts[k][j] for k in range(3)) for j in range(5))


def _calibration(rng, t):
    """The camera self-calibration motion (docs/tutorials/home-camera.md): slow wide sweeps of the
    whole arm, elbow near straight, so that the wrist covers a large part of the image and of the
    reach sphere."""
    e = 60.0 + 45.0 * np.sin(2 * np.pi * t / 6.0) + _smooth_noise(rng, t, 3.0)
    p = -30.0 + 40.0 * np.sin(2 * np.pi * t / 4.3 + 1.0) + _smooth_noise(rng, t, 3.0)
    r = -20.0 + _smooth_noise(rng, t, 10.0)
    a = 20.0 + 15.0 * np.sin(2 * np.pi * t / 7.1) + _smooth_noise(rng, t, 3.0)
    return e, p, r, a


def _extremes(rng, t):
    """The poses at the edges of the model (for robustness tests, not an exercise): every 8 s the
    arm goes from hanging straight down (elevation 0°: the sensor's ZYX pitch at +90°, the Euler
    singularity) to straight up (180°) and back, while every 4 s the elbow goes from fully extended
    to fully flexed and back (held near each end; the flexion is clipped to 1° inside the limits).
    The band may leave the camera's view."""
    e = 90.0 - 90.0 * np.cos(2 * np.pi * t / 8.0) + _smooth_noise(rng, t, 1.0)
    p = -40.0 + 30.0 * np.sin(2 * np.pi * t / 11.0) + _smooth_noise(rng, t, 5.0)
    r = -30.0 + _smooth_noise(rng, t, 10.0)
    a = 75.0 + 85.0 * np.tanh(2.0 * np.sin(2 * np.pi * t / 4.0))
    return e, p, r, a


# name -> f(rng, t) -> (elevation, plane, rotation, flexion) in degrees at times t, optionally with
# a 5th item: the repetition profile (0 at rest, ~1 at the end of the movement)
EXERCISES: dict[str, Callable] = {
    "calibration": _calibration,
    "reach": _reach,
    "elbow_flexion": _elbow_flexion,
    "abduction": _abduction,
    "mixed": _mixed,
    "extremes": _extremes,
}
