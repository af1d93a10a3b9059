"""Process-wide XLA settings, applied when ``estimator`` is imported, before JAX's CPU backend starts.

Two XLA:CPU defaults are turned off (each only if ``XLA_FLAGS`` does not set it already):

- ``--xla_cpu_multi_thread_eigen=false``. XLA:CPU's multi-threaded Eigen pool can wedge: a
  computation that never completes, with no CPU use, the process parked in ``block_until_ready``.
  It was seen here on the batch mode's solve inside longer processes (the test suite, the demo), and
  the same symptom, cured by the same flag, is reported for other JAX projects with large vmapped
  graphs. armtrack computes with small matrices, where that pool brings nothing measurable.
- ``--xla_cpu_experimental_ynn_fusion_type=`` (empty: no YNNPACK fusions; jaxlib >= 0.10). jaxlib
  0.10.2 hands small dots and reductions to YNNPACK, which (a) computes a vmapped 3x3 matrix-vector
  product followed by a sum wrongly under ``jit`` (a public report; reproduced here, and
  ``tests/test_runtime.py`` checks it stays right), and (b) runs the filters' batched 3x3 and 9x9
  products several times slower than XLA's own kernels (ekf over 128 sessions: 1.7x slower per step).

``ARMTRACK_KEEP_XLA_FLAGS=1`` leaves ``XLA_FLAGS`` alone. The flags only take effect when no JAX
computation ran before ``estimator`` was imported (XLA reads its flags once).
"""

from __future__ import annotations

import os
from importlib import metadata

__all__ = ["EIGEN_FLAG", "YNN_FLAG", "configure_xla", "wanted_flags"]

EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"
YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="


def _version(package: str) -> tuple[int, ...]:
    try:
        text = metadata.version(package)
    except metadata.PackageNotFoundError:
        return ()
    parts = []
    for piece in text.split(".")[:3]:
        digits = "".join(c for c in piece if c.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def wanted_flags() -> list[str]:
    """The flags this jaxlib understands (XLA aborts on an unknown flag): YNN from jaxlib 0.10 on."""
    flags = [EIGEN_FLAG]
    if _version("jaxlib") >= (0, 10):
        flags.append(YNN_FLAG)
    return flags


def configure_xla() -> bool:
    """Add the :func:`wanted_flags` missing from ``XLA_FLAGS`` if allowed and still in time. True if
    all of them are in effect (set here or before, with these values)."""
    flags = os.environ.get("XLA_FLAGS", "")
    given = flags.split()
    names = {f.split("=", 1)[0] for f in given}
    missing = [f for f in wanted_flags() if f.split("=", 1)[0] not in names]
    in_effect = all(f in given for f in wanted_flags() if f not in missing)
    if not missing:
        return in_effect
    if os.environ.get("ARMTRACK_KEEP_XLA_FLAGS") == "1":
        return False
    try:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return False
    except (ImportError, AttributeError):  # a jax without this helper: set them anyway
        pass
    os.environ["XLA_FLAGS"] = " ".join([*given, *missing])
    return in_effect
