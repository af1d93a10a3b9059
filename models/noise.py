"""Noise models: how a measurement's (or a process step's) unwhitened residual is weighed.

A measurement model gives the residual ``r = z ⊟ h(x)``; its noise object says how much it counts.
Every consumer asks the noise object, never a field of the measurement model:

- the Kalman filters take ``covariance(dim, dtype)`` (the Gaussian covariance ``R``);
- least-squares solvers (the ``batch`` mode, self-calibration) take ``sqrt_cost(r)``, the whitened
  residual whose squared norm is the cost (for a Gaussian ``|L⁻¹ r|²``; for a robust one
  ``ρ(|L⁻¹ r|²)``);
- ``propagate(J, floor)`` is the noise of ``J r`` (plus ``floor I``), a linear map of the
  measurement: how pixel noise is pushed through a pseudo-measurement.

:class:`Isotropic`, :class:`Diagonal` and :class:`Full` are Gaussian; :class:`Robust` wraps one of
them with a :class:`Cauchy` or :class:`Huber` loss (the Gaussian filters use its base covariance).
``sigma`` is the one name for a standard deviation, in the measurement's units.
"""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from .robust import robust_sqrt

__all__ = [
    "AbstractNoise",
    "AbstractGaussian",
    "Isotropic",
    "Diagonal",
    "Full",
    "AbstractLoss",
    "Cauchy",
    "Huber",
    "Robust",
]


class AbstractNoise(eqx.Module):
    """Noise of a residual vector."""

    @abc.abstractmethod
    def covariance(self, dim: int, dtype) -> Float[Array, "d d"]:
        """The Gaussian covariance of a ``dim``-vector residual (the base one for a robust noise)."""

    @abc.abstractmethod
    def sqrt_cost(self, r: Float[Array, " d"]) -> Float[Array, " d"]:
        """The residual whose squared norm is this noise's cost of ``r`` (whitened; robust if so)."""

    @abc.abstractmethod
    def propagate(self, J: Float[Array, "e d"], floor: float = 0.0) -> "AbstractNoise":
        """The noise of ``J r`` plus ``floor`` times the identity (and a tiny relative jitter that
        keeps it positive definite when ``J`` has fewer columns than rows)."""


class AbstractGaussian(AbstractNoise):
    """A Gaussian noise: the cost is the squared Mahalanobis norm."""

    @abc.abstractmethod
    def whiten(self, r: Float[Array, " d"]) -> Float[Array, " d"]:
        """``L⁻¹ r`` with ``L Lᵀ`` the covariance."""


def _propagated(cov, J, floor) -> "Full":
    C = J @ cov @ J.T
    jitter = (floor + 1e-12 * (1.0 + jnp.trace(C))) * jnp.eye(J.shape[0], dtype=C.dtype)
    return Full.from_covariance(C + jitter)


class Isotropic(AbstractGaussian):
    """``sigma² I``: the same standard deviation ``sigma`` on every axis."""

    sigma: Float[ArrayLike, ""]

    def covariance(self, dim, dtype):
        return jnp.eye(dim, dtype=dtype) * jnp.asarray(self.sigma, dtype) ** 2

    def whiten(self, r):
        return r / self.sigma

    def sqrt_cost(self, r):
        return self.whiten(r)

    def propagate(self, J, floor=0.0):
        return _propagated(self.covariance(J.shape[1], J.dtype), J, floor)


class Diagonal(AbstractGaussian):
    """``diag(sigma)²``: one standard deviation per axis."""

    sigma: Float[ArrayLike, " d"]

    def covariance(self, dim, dtype):
        s = jnp.broadcast_to(jnp.asarray(self.sigma, dtype), (dim,))
        return jnp.diag(s**2)

    def whiten(self, r):
        return r / jnp.asarray(self.sigma, r.dtype)

    def sqrt_cost(self, r):
        return self.whiten(r)

    def propagate(self, J, floor=0.0):
        return _propagated(self.covariance(J.shape[1], J.dtype), J, floor)


class Full(AbstractGaussian):
    """A full covariance ``R`` (``covariance``) with its whitening matrix ``sqrt_information``
    (``W = L⁻¹``, ``L Lᵀ = R``; ``|W r|²`` is the Mahalanobis norm). Build it with
    :meth:`from_covariance`; unused halves cost nothing under ``jit``."""

    matrix: Float[Array, "d d"]
    sqrt_information: Float[Array, "d d"]

    @classmethod
    def from_covariance(cls, covariance) -> "Full":
        R = jnp.asarray(covariance)
        L = jnp.linalg.cholesky(R)
        W = jax.scipy.linalg.solve_triangular(L, jnp.eye(R.shape[-1], dtype=R.dtype), lower=True)
        return cls(R, W)

    def covariance(self, dim, dtype):
        return jnp.asarray(self.matrix, dtype)

    def whiten(self, r):
        return self.sqrt_information @ r

    def sqrt_cost(self, r):
        return self.whiten(r)

    def propagate(self, J, floor=0.0):
        return _propagated(self.matrix, J, floor)


class AbstractLoss(eqx.Module):
    """A robust loss ``ρ`` of the squared whitened norm; ``threshold`` in standard deviations."""

    threshold: eqx.AbstractVar[float]

    @abc.abstractmethod
    def sqrt(self, r: Float[Array, " d"]) -> Float[Array, " d"]:
        """``r`` scaled so that its squared norm is ``ρ(|r|²)``."""


class Cauchy(AbstractLoss):
    """``c² log(1 + |r|²/c²)``: all but ignores gross outliers."""

    threshold: float = 3.0

    def sqrt(self, r):
        return robust_sqrt(r, self.threshold, "cauchy")


class Huber(AbstractLoss):
    """Quadratic inside ``threshold``, linear outside."""

    threshold: float = 3.0

    def sqrt(self, r):
        return robust_sqrt(r, self.threshold, "huber")


class Robust(AbstractNoise):
    """A Gaussian ``base`` made robust by ``loss`` for least-squares consumers (the filters see the
    base Gaussian: a Kalman update has no robust form; their chi-square gate plays that role)."""

    loss: AbstractLoss
    base: AbstractGaussian

    def covariance(self, dim, dtype):
        return self.base.covariance(dim, dtype)

    def sqrt_cost(self, r):
        return self.loss.sqrt(self.base.whiten(r))

    def propagate(self, J, floor=0.0):
        return Robust(self.loss, self.base.propagate(J, floor))
