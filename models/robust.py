"""Robust losses as square-root residuals, so that least-squares solvers (Gauss-Newton,
Levenberg-Marquardt) minimise them: ``|ρ_r(r)|² = ρ(|r|²)`` for a whitened residual vector ``r``
(the last axis; use a trailing axis of 1 for elementwise losses)."""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["ROBUST_LOSSES", "robust_sqrt"]

ROBUST_LOSSES = ("cauchy", "huber")


def robust_sqrt(r, threshold, loss: str = "cauchy"):
    """Residual whose squared norm is the robust cost of ``|r|²``: Huber (quadratic inside
    ``threshold``, then linear) or Cauchy (``c² log(1 + |r|²/c²)``, which all but ignores gross
    outliers). Equal to ``r`` near zero, with finite gradients there."""
    s = jnp.sum(r * r, axis=-1, keepdims=True)
    c2 = threshold**2
    if loss == "huber":
        big = s > c2
        safe = jnp.where(big, s, 1.0)
        return r * jnp.where(big, jnp.sqrt((2.0 * threshold * jnp.sqrt(safe) - c2) / safe), 1.0)
    if loss != "cauchy":
        raise ValueError(f"robust loss {loss!r}: expected one of {', '.join(ROBUST_LOSSES)}")
    z = s / c2
    small = z < 1e-8  # log1p(z)/z -> 1 - z/2: the safe branch keeps gradients finite at r = 0
    safe = jnp.where(small, 1.0, z)
    return r * jnp.sqrt(jnp.where(small, 1.0 - 0.5 * z, jnp.log1p(safe) / safe))
