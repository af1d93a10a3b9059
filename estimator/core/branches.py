"""Two ray-sphere branches held at once: a two-hypothesis filter.

Where the camera's ray meets the forearm's sphere twice and both points are arms the model allows
(the hand near the face, the forearm in the camera's viewing plane), a single filter follows the
branch it happens to be on, and when that is the wrong one it stays there for seconds: the pixels
fit either. The paper settles it by motion smoothness frame by frame. Here both are kept:

- hypothesis 0 is the filter as usual; whenever it is alone and a camera frame has another branch
  (:meth:`models.measurements.AbstractCameraMeasurement.other_branch`), a second hypothesis starts
  there: the same state and covariance but for the flexion (and the forearm's deviation) that put
  the band on the other point, flexion rate 0;
- both run the same filter step on every event (``jax.vmap`` over the pair);
- each carries a score, a log weight: the second starts at ``log(prior)`` against the first (a
  branch change is a priori unlikely), and at every camera frame each adds ``-NIS / 2``, the NIS
  capped at ``nis_cap`` so that one wild frame does not decide (the two share the covariance they
  started with, so the NIS alone compares them);
- the better one is hypothesis 0 after every event (the second takes its place once it leads by
  more than ``swap_margin``), and is what the causal filter reports;
- the second is dropped when its weight falls below ``prune`` of the first's, or when the two bands
  come within ``merge_distance`` (m) of each other (they agree).

The camera frame that starts a hypothesis does not score it: its state was built from that frame's
pixel, which it therefore fits exactly.

For the smoother the filter also keeps both hypotheses' filtered and predicted moments at every
event and what happened to them (started, swapped); :func:`lineage` follows the final better one
back through its swaps to where it started, and :func:`smoothing_history` gives that one
consistent filtered sequence to smooth (what ``rts`` and ``batch``'s start use).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from estimator.core.kalman import (
    Events,
    FilterCarry,
    FilterResult,
    StepOutput,
    System,
    init,
    scan_outputs,
    step,
)
from estimator.core.stored import stored_jit

__all__ = [
    "BranchSettings",
    "BranchRun",
    "run_branch_filter",
    "init_pair",
    "branch_step",
    "lineage",
    "smoothing_history",
]

_AXIS = "branch"


class BranchSettings(eqx.Module):
    """How the second hypothesis is started, scored and dropped (see the module's notes)."""

    prior: float = 0.1  # its starting weight against the first's
    min_separation_deg: float = 15.0  # a branch this much flexion away, at least
    merge_distance: float = 0.03  # m between the two bands: they agree
    prune: float = 1e-3  # weight ratio below which it is dropped
    nis_cap: float = 50.0  # one frame's NIS counts at most this much
    swap_margin: float = 0.0  # log weight by which the second must lead to become the first


class BranchRun(eqx.Module):
    """A two-hypothesis filter run, one row per event.

    ``filtered``: the better hypothesis after each event (the causal estimate). ``hypotheses``
    (events, 2, ...) both slots' filtered and predicted moments after the event's swap and start;
    ``active``: the second slot holds a hypothesis; ``started``: it was started at this event from
    the first slot's state; ``swapped``: the two slots changed places at this event (before the
    start); ``score``: the second slot's log weight against the first's (``-inf`` when empty)."""

    filtered: FilterResult
    hypotheses: StepOutput
    active: Bool[Array, " N"]
    started: Bool[Array, " N"]
    swapped: Bool[Array, " N"]
    score: Float[Array, " N"]


class _Carry(eqx.Module):
    pair: FilterCarry  # stacked along a leading axis of 2
    score: Float[Array, " 2"]
    active: Bool[Array, ""]


def _take(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def _swap(tree, do):
    return jax.tree_util.tree_map(lambda a: jnp.where(do, a[::-1], a), tree)


def _branch_step(filt, system: System, camera_kind: int, settings: BranchSettings, carry: _Carry, event):
    camera = system.measurements[camera_kind]
    space = system.space
    pair, outs = jax.vmap(lambda c: step(filt, system, c, event, _AXIS), axis_name=_AXIS)(carry.pair)
    seen = (event.kind == camera_kind) & event.valid
    nis = jnp.where(jnp.isfinite(outs.nis), outs.nis, settings.nis_cap)
    score = carry.score + jnp.where(seen, -0.5 * jnp.minimum(nis, settings.nis_cap), 0.0)
    score = jnp.where(carry.active, score, jnp.stack([score[0], -jnp.inf]))
    swap = carry.active & (score[1] > score[0] + settings.swap_margin)
    pair, outs, score = _swap(pair, swap), _swap(outs, swap), jnp.where(swap, score[::-1], score)
    score = score - score[0]
    active = carry.active & (score[1] >= math.log(settings.prune))
    bands = jax.vmap(lambda x: camera.seen_point(space, x))(pair.mean)
    active &= jnp.linalg.norm(bands[0] - bands[1]) >= settings.merge_distance
    # a second hypothesis on the other branch of this frame, from the first's state after it
    first = _take(pair, 0)
    other, exists = camera.other_branch(
        space, first.mean, event.z[camera_kind], min_separation=math.radians(settings.min_separation_deg)
    )
    start = ~active & seen & exists
    second = dataclasses.replace(first, mean=other)
    second = jax.tree_util.tree_map(lambda s, b: jnp.where(start, s, b[1]), second, pair)
    pair = jax.tree_util.tree_map(lambda a, s: a.at[1].set(s), pair, second)
    first_out = _take(outs, 0)
    started_out = dataclasses.replace(first_out, filtered_mean=other)  # what the new slot 1 came from
    slot1 = jax.tree_util.tree_map(lambda s, b: jnp.where(start, s, b), started_out, _take(outs, 1))
    outs = jax.tree_util.tree_map(lambda a, s: a.at[1].set(s), outs, slot1)
    active = active | start
    score = jnp.stack(
        [score[0], jnp.where(start, math.log(settings.prior), jnp.where(active, score[1], -jnp.inf))]
    )
    new = _Carry(pair, score, active)
    return new, (first_out, outs, active, start, swap, score[1])


def init_pair(x0, P0, t0, n_kinds: int) -> _Carry:
    """The two-hypothesis filter's state at time ``t0``: the first hypothesis ``(x0, P0)``, no
    second yet (the online form: :func:`branch_step`)."""
    one = init(x0, P0, t0, n_kinds)
    pair = jax.tree_util.tree_map(lambda a: jnp.stack([a, a]), one)
    return _Carry(pair, jnp.asarray([0.0, -jnp.inf], one.covariance.dtype), jnp.asarray(False))


def branch_step(filt, system: System, carry: _Carry, event, camera_kind: int, settings: BranchSettings):
    """One event of the two-hypothesis filter (online, as ``estimator.core.kalman.step``): the new state,
    the leading hypothesis after the event (a :class:`estimator.core.kalman.FilterCarry`) and
    whether the two changed places at it (the lead went over to the other)."""
    new, (_, _, _, _, swapped, _) = _branch_step(filt, system, camera_kind, settings, carry, event)
    return new, _take(new.pair, 0), swapped


@stored_jit
def run_branch_filter(
    filt,
    system: System,
    events: Events,
    x0,
    P0,
    t0,
    camera_kind: int,
    settings: BranchSettings,
    keep_predicted: bool = True,
) -> BranchRun:
    """Filter a whole event stream holding up to two ray-sphere branches (see the module's notes);
    ``camera_kind``: the event kind of the camera model (``system.measurements[camera_kind]``, an
    :class:`models.measurements.AbstractCameraMeasurement`)."""
    carry0 = init_pair(x0, P0, t0, len(system.measurements))

    def body(carry, event):
        carry, (best, both, active, started, swapped, score) = _branch_step(
            filt, system, camera_kind, settings, carry, event
        )
        if not keep_predicted:
            best = dataclasses.replace(best, predicted_mean=None, predicted_covariance=None)
        return carry, (best, both, active, started, swapped, score)

    _, (best, both, active, started, swapped, score) = jax.lax.scan(body, carry0, events)
    return BranchRun(scan_outputs(best, keep_predicted), both, active, started, swapped, score)


def lineage(run: BranchRun) -> np.ndarray:
    """For each event, the slot (0 or 1) that the final better hypothesis occupied after it,
    followed back through its swaps to the event that started it (before which it is its parent,
    in slot 0). On the host: one pass back over the events' flags."""
    started, swapped = np.asarray(run.started), np.asarray(run.swapped)
    slot = np.zeros(started.shape[0], np.int64)
    j = 0  # after the last event the better one is in slot 0
    for k in range(started.shape[0] - 1, -1, -1):
        slot[k] = j
        if started[k] and j == 1:  # it began here, from slot 0's state (after the swap)
            j = 0
        if swapped[k]:
            j = 1 - j
    return slot


def smoothing_history(run: BranchRun, keep_predicted: bool = True) -> FilterResult:
    """One filtered sequence for the smoother from a two-hypothesis run: the final better
    hypothesis's own filtered and predicted moments at each event (:func:`lineage`), one motion
    throughout. Its log-likelihood, NIS and flags are those of the causal run."""
    rows = jnp.arange(run.started.shape[0])
    slots = jax.device_put(lineage(run))
    pick = lambda a: a[rows, slots]  # noqa: E731
    h, f = run.hypotheses, run.filtered
    return FilterResult(
        jax.tree_util.tree_map(pick, h.filtered_mean),
        pick(h.filtered_covariance),
        jax.tree_util.tree_map(pick, h.predicted_mean) if keep_predicted else None,
        pick(h.predicted_covariance) if keep_predicted else None,
        f.log_likelihood,
        f.nis,
        f.accepted,
        f.rejected,
        f.noise_scale,
    )
