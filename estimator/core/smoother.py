"""Rauch-Tung-Striebel smoothing on the error state (extended, or unscented with a UKF).

Backward over the events, with ``G_k`` the filter object's smoother gain for the step k -> k+1:

    x_k|N = x_k|k ⊞ G_k (x_k+1|N ⊟ x_k+1|k)
    P_k|N = P_k|k + G_k (P_k+1|N - P_k+1|k) G_kᵀ
    P_k,k+1|N = G_k P_k+1|N            (cross-covariance, for batch solvers and analyses)

Pure, a reverse ``lax.scan``; the same models as the filters.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree

from estimator.core.kalman import Events, FilterResult, System
from estimator.core.stored import stored_jit

__all__ = ["SmootherResult", "rts_smoother", "sample_smoothed"]


class SmootherResult(eqx.Module):
    smoothed_means: PyTree
    smoothed_covariances: Float[Array, "N n n"]
    smoothed_cross_covariances: Float[Array, "N-1 n n"]  # Cov(x_k, x_k+1 | all data)


@stored_jit
def rts_smoother(filt, system: System, events: Events, filtered: FilterResult) -> SmootherResult:
    space = system.space
    take = lambda tree, sl: jax.tree_util.tree_map(lambda a: a[sl], tree)  # noqa: E731
    last = take(filtered.filtered_means, -1)
    xs = (
        take(filtered.filtered_means, slice(None, -1)),
        filtered.filtered_covariances[:-1],
        take(filtered.predicted_means, slice(1, None)),
        filtered.predicted_covariances[1:],
        events.t[1:] - events.t[:-1],
    )

    def body(carry, x):
        xs_next, Ps_next = carry
        x_f, P_f, x_p, P_p, dt = x
        G = filt.smoother_gain(system, x_f, P_f, x_p, P_p, dt)
        x_s = space.constrain(space.boxplus(x_f, G @ space.boxminus(xs_next, x_p)))
        P_s = P_f + G @ (Ps_next - P_p) @ G.T
        P_s = 0.5 * (P_s + P_s.T)
        return (x_s, P_s), (x_s, P_s, G @ Ps_next)

    _, (means, covs, cross) = jax.lax.scan(body, (last, filtered.filtered_covariances[-1]), xs, reverse=True)
    means = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), means, last)
    covs = jnp.concatenate([covs, filtered.filtered_covariances[-1:]])
    return SmootherResult(means, covs, cross)


@eqx.filter_jit
def sample_smoothed(space, smoothed: SmootherResult, key, n: int):
    """``n`` joint draws of the whole trajectory from the smoother's Gaussian posterior (the
    error-state linearisation about the smoothed means), by backward sampling:

        δ_N ~ N(0, P_N|N),   δ_k | δ_k+1 ~ N(C_k P_k+1|N⁻¹ δ_k+1,  P_k|N − C_k P_k+1|N⁻¹ C_kᵀ)

    with ``C_k = P_k,k+1|N``; each draw is ``x_k = m_k ⊞ δ_k``, constrained as the filters constrain.
    Returns the states stacked as ``(n, N, ...)``."""
    P, C = smoothed.smoothed_covariances, smoothed.smoothed_cross_covariances
    dim = P.shape[-1]
    eye = jnp.eye(dim, dtype=P.dtype)

    def sqrtm(S):  # a square root that tolerates the round-off of a nearly singular covariance
        w, V = jnp.linalg.eigh(0.5 * (S + S.T))
        return V * jnp.sqrt(jnp.clip(w, 0.0))

    def one(key):
        k_last, k_rest = jax.random.split(key)
        z = jax.random.normal(k_rest, (P.shape[0] - 1, dim), P.dtype)
        d_last = sqrtm(P[-1]) @ jax.random.normal(k_last, (dim,), P.dtype)

        def body(d_next, x):
            P_k, P_next, C_k, z_k = x
            jitter = (1e-9 * jnp.trace(P_next) / dim + jnp.finfo(P.dtype).tiny) * eye
            G = jnp.linalg.solve(P_next + jitter, C_k.T).T  # C_k P_k+1⁻¹
            d = G @ d_next + sqrtm(P_k - G @ C_k.T) @ z_k
            return d, d

        _, ds = jax.lax.scan(body, d_last, (P[:-1], P[1:], C, z), reverse=True)
        ds = jnp.concatenate([ds, d_last[None]])
        return jax.vmap(lambda m, d: space.constrain(space.boxplus(m, d)))(smoothed.smoothed_means, ds)

    return jax.vmap(one)(jax.random.split(key, n))
