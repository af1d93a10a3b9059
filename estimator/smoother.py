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

from .kalman import Events, FilterResult, System

__all__ = ["SmootherResult", "rts_smoother"]


class SmootherResult(eqx.Module):
    smoothed_means: PyTree
    smoothed_covariances: Float[Array, "N n n"]
    smoothed_cross_covariances: Float[Array, "N-1 n n"]  # Cov(x_k, x_k+1 | all data)


@eqx.filter_jit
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
