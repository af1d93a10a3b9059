"""Rauch-Tung-Striebel smoothing on the error state (extended, or unscented with a UKF).

Backward over the events, with ``G_k`` the filter object's smoother gain for the step k -> k+1:

    x_k|N = x_k|k ⊞ G_k (x_k+1|N ⊟ x_k+1|k)
    P_k|N = P_k|k + G_k (P_k+1|N - P_k+1|k) G_kᵀ
    P_k,k+1|N = G_k P_k+1|N            (cross-covariance, for batch solvers and analyses)

Pure, a reverse ``lax.scan``; the same models as the filters.

:func:`lagged_posteriors` is the same step over a short window: a causal filter's posterior at a
camera frame given the events up to the first one after the frame's time (the IMU sample after
it, which a live run already waits for before it fuses the frame), the window's predictions made
again from its filtered posteriors as the filter makes them.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PyTree

from estimator.core.kalman import Events, FilterResult, System
from estimator.core.stored import stored_jit

__all__ = [
    "SmootherResult",
    "rts_smoother",
    "sample_smoothed",
    "lagged_posteriors",
    "window_posteriors",
    "lag_windows",
    "window_width",
]


class SmootherResult(eqx.Module):
    smoothed_means: PyTree
    smoothed_covariances: Float[Array, "N n n"]
    smoothed_cross_covariances: Float[Array, "N-1 n n"]  # Cov(x_k, x_k+1 | all data)


@stored_jit
def rts_smoother(filt, system: System, events: Events, filtered: FilterResult) -> SmootherResult:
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
        x_s, P_s, G = _backward_step(filt, system, *x, xs_next, Ps_next)
        return (x_s, P_s), (x_s, P_s, G @ Ps_next)

    _, (means, covs, cross) = jax.lax.scan(body, (last, filtered.filtered_covariances[-1]), xs, reverse=True)
    means = jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b[None]]), means, last)
    covs = jnp.concatenate([covs, filtered.filtered_covariances[-1:]])
    return SmootherResult(means, covs, cross)


def _backward_step(filt, system: System, x_f, P_f, x_p, P_p, dt, xs_next, Ps_next):
    """One RTS step: the posterior at k from the filtered ``(x_f, P_f)`` there, the prediction
    ``(x_p, P_p)`` of k+1 made from it, and the posterior ``(xs_next, Ps_next)`` at k+1; with
    the gain ``G_k``."""
    G = filt.smoother_gain(system, x_f, P_f, x_p, P_p, dt)
    return _gained_step(system, x_f, P_f, x_p, P_p, G, xs_next, Ps_next)


def _gained_step(system: System, x_f, P_f, x_p, P_p, G, xs_next, Ps_next):
    space = system.space
    x_s = space.constrain(space.boxplus(x_f, G @ space.boxminus(xs_next, x_p)))
    P_s = P_f + G @ (Ps_next - P_p) @ G.T
    return x_s, 0.5 * (P_s + P_s.T), G


def _window_start(filt, system: System, means, covs, t, steps):
    """The posterior at a window's first event given its events up to the ``steps``-th (0: the
    filtered one): backward over the window, each prediction made again from the filtered
    posterior before it (``dt`` as the filter's step takes it, the prediction constrained)."""
    take = lambda tree, i: jax.tree_util.tree_map(lambda a: a[i], tree)  # noqa: E731

    def body(carry, w):
        x_next, P_next = carry
        x_f, P_f = take(means, w), covs[w]
        dt = jnp.maximum(t[w + 1] - t[w], 0.0)
        x_p, P_p, G = filt.predict_with_gain(system, x_f, P_f, dt)  # one Jacobian for both
        x_s, P_s, _ = _gained_step(system, x_f, P_f, x_p, P_p, G, x_next, P_next)
        on = w < steps
        x_s = jax.tree_util.tree_map(lambda a, b: jnp.where(on, a, b), x_s, x_next)
        return (x_s, jnp.where(on, P_s, P_next)), None

    start = (take(means, steps), covs[steps])
    (x, P), _ = jax.lax.scan(body, start, jnp.arange(covs.shape[0] - 1), reverse=True)
    return x, P


def window_posteriors(filt, system: System, means, covs, t, windows, steps):
    """The posteriors at the first events of ``windows`` (``(m, W+1)`` event indices into the
    filtered ``means``, ``covs`` and times ``t``, each window from its event on), each given its
    events up to the ``steps``-th (:func:`lag_windows`). Returns the means (a tree of ``m`` rows)
    and covariances ``(m, n, n)``. Traceable (under ``vmap`` over jobs, say)."""
    take = lambda tree, i: jax.tree_util.tree_map(lambda a: a[i], tree)  # noqa: E731
    one = lambda w, k: _window_start(filt, system, take(means, w), covs[w], t[w], k)  # noqa: E731
    return jax.vmap(one)(windows, steps)


lagged_posteriors = stored_jit(window_posteriors)  # one session's, compiled (and stored)


def window_width(steps: int) -> int:
    """The steps a window of ``steps`` steps is padded to: the next power of two, at least 1 (so that
    sessions, and a live run's frames, share programs)."""
    return 1 << max(int(steps) - 1, 0).bit_length()


def lag_windows(t, index, n_events: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """For each event ``index`` (on the host): the window of events from it to the first event whose
    time is later (the IMU sample after a camera frame; events at the frame's own time, such as a
    sensor read with the frame, come with it), and its length in steps (0 where no event of the
    first ``n_events`` comes later). Windows have ``W + 1`` events, W the longest rounded up to a
    power of two (so that sessions share programs); indices past a window's end repeat its last."""
    t = np.asarray(t)
    n = len(t) if n_events is None else int(n_events)
    index = np.asarray(index, np.int64)
    later = np.searchsorted(t[:n], t[index], side="right")  # the first event with a later time
    steps = np.where(later < n, later - index, 0)
    width = window_width(steps.max(initial=1))
    windows = np.minimum(index[:, None] + np.arange(width + 1), (index + steps)[:, None])
    return windows.astype(np.int32), steps.astype(np.int32)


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
