"""Process-wide XLA settings, applied when ``estimator`` is imported, before JAX's CPU backend starts.

XLA:CPU's multi-threaded Eigen pool can wedge: a computation that never completes, with no CPU use,
the process parked in ``block_until_ready``. It was seen here on the batch mode's solve inside
longer processes (the test suite, the demo), and the same symptom, cured by the same flag, is
reported for other JAX projects with large vmapped graphs. armtrack computes with small matrices,
where that pool brings nothing measurable, so ``--xla_cpu_multi_thread_eigen=false`` is added to
``XLA_FLAGS`` unless the flag is already there or ``ARMTRACK_KEEP_XLA_FLAGS=1``. It only takes
effect when no JAX computation ran before ``estimator`` was imported (XLA reads its flags once).
"""

from __future__ import annotations

import os

__all__ = ["EIGEN_FLAG", "configure_xla"]

EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"


def configure_xla() -> bool:
    """Add :data:`EIGEN_FLAG` to ``XLA_FLAGS`` if allowed and still in time; True if it is in effect."""
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_multi_thread_eigen" in flags:
        return EIGEN_FLAG in flags.split()
    if os.environ.get("ARMTRACK_KEEP_XLA_FLAGS") == "1":
        return False
    try:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            return False
    except (ImportError, AttributeError):  # a jax without this helper: set it anyway
        pass
    os.environ["XLA_FLAGS"] = f"{flags} {EIGEN_FLAG}".strip()
    return True
