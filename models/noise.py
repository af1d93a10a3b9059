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

:class:`NoiseAdaptation` is a measurement model's optional rule for learning, while filtering, a
scale ``λ`` of its noise covariance (``R = λ R₀``) from the innovations (covariance matching).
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
    "NoiseAdaptation",
]


class AbstractNoise(eqx.Module):
    """Noise of a residual vector."""

    @abc.abstractmethod
    def covariance(self, dim: int, dtype) -> Float[Array, "d d"]:
        """The Gaussian covariance of a ``dim``-vector residual (the base one for a robust noise)."""

    @abc.abstractmethod
    def sqrt_cost(self, r: Float[Array, " d"]) -> Float[Array, " d"]:
        """The residual whose squared norm is this noise's cost of ``r`` (whitened; robust if so)."""

    def scaled(self, factor) -> "AbstractNoise":
        """This noise with its covariance times ``factor`` (a robust noise keeps its loss). What
        ``batch`` asks of a noise whose scale the filter learnt (``noise_adaptation``)."""
        raise NotImplementedError(
            f"{type(self).__name__} has no scaled(factor), which the noise adaptation needs"
        )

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

    def scaled(self, factor):
        return Isotropic(self.sigma * jnp.sqrt(factor))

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

    def scaled(self, factor):
        return Diagonal(jnp.asarray(self.sigma) * jnp.sqrt(factor))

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

    def scaled(self, factor):
        return Full(self.matrix * factor, self.sqrt_information / jnp.sqrt(factor))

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

    def scaled(self, factor):
        return Robust(self.loss, self.base.scaled(factor))

    def propagate(self, J, floor=0.0):
        return Robust(self.loss, self.base.propagate(J, floor))


class NoiseAdaptation(eqx.Module):
    """Innovation-based covariance matching of a measurement's noise scale: the filters use
    ``R = λ R₀`` (``R₀`` the prepared noise's covariance) and learn ``λ`` from the data.

    An innovation ``y`` has covariance ``S = H P Hᵀ + λ R₀``, so each measurement gives the estimate
    ``e = λ + (yᵀ R₀⁻¹ y − tr(R₀⁻¹ S)) / d`` of the scale (unbiased where the model is right). ``λ``
    follows ``e`` as a running mean over the first measurements (as if ``prior_count`` of them had
    given ``λ = 1``), then with exponential forgetting over ``window`` measurements; ``e`` is held to
    ``[0, cap λ]``, so that one outlier moves ``λ`` by at most ``cap − 1`` times its weight, and ``λ``
    to ``[scale_min, scale_max]`` (``scale_min = 1``: never below the stated noise). Every
    valid, usable measurement counts, the gated ones too (capped): otherwise noise larger than
    stated would gate frames without end instead of being learnt. The gate of a measurement uses
    the scale learnt before it. ``enabled`` (static) switches the rule on; off, ``λ`` stays 1.
    """

    enabled: bool = eqx.field(static=True, default=False)
    window: float = 20.0  # measurements
    prior_count: float = 2.0  # measurements
    cap: float = 4.0
    scale_min: float = 1.0
    scale_max: float = 100.0  # standard deviations up to 10x the stated ones

    def next_scale(self, scale, count, quadratic, trace, dim: int):
        """``λ`` after one measurement with ``quadratic = yᵀ R₀⁻¹ y`` and ``trace = tr(R₀⁻¹ S)``
        (``S`` the innovation covariance at the scale ``scale``), ``count`` measurements having
        been absorbed before it."""
        estimate = jnp.clip(scale + (quadratic - trace) / dim, 0.0, self.cap * scale)
        weight = 1.0 / jnp.minimum(self.prior_count + count + 1.0, self.window)
        return jnp.clip(scale + (estimate - scale) * weight, self.scale_min, self.scale_max)
