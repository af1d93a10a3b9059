"""Error-state extended and unscented Kalman filters as pure functions over ``lax.scan``.

A :class:`System` bundles a state space (``boxplus``/``boxminus``/``constrain``, ``models.state``), a
process model and a tuple of measurement models (one per sensor kind, ``models.measurements``).
:class:`Events` is the time-ordered stream of measurements of all kinds (:func:`merge_streams`
builds it from per-sensor streams): each event predicts from the previous event's time to its own (any
``dt >= 0``) and updates with the model of its ``kind``; an invalid event (a lost camera frame) is a
masked update. The same ``step`` function serves the whole-session ``scan`` and the online
``init``/``step`` interface.

Updates are in error-state form: the correction ``δ = K y`` lives in the tangent space and is applied
with ``boxplus``; covariances use the Joseph form ``(I - K H) P (I - K H)ᵀ + K R Kᵀ`` (for the UKF with
the statistically linearised ``H = P_xzᵀ P⁻¹``; ``ukf_covariance_update="standard"`` gives the textbook
``P - K S Kᵀ`` instead) and are symmetrised after every step. Updates whose innovation exceeds the
model's chi-square ``gate`` are rejected and counted. The measurement noise ``R`` is the prepared
noise object's covariance (``models.noise``): no filter reads a model's noise fields. A model with an
enabled ``adaptation`` (:class:`models.noise.NoiseAdaptation`) has ``R`` scaled by a factor that the
filter learns from the innovations and carries between events (``FilterCarry.noise_scale``).
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PyTree

from estimator.core.stored import is_traced, stored_jit
from models.dynamics import AbstractProcess
from models.measurements import AbstractMeasurement, AbstractReacquiring
from models.state import AbstractStateSpace

__all__ = [
    "System",
    "is_traced",
    "Events",
    "Stream",
    "merge_streams",
    "FilterCarry",
    "StepOutput",
    "Update",
    "FilterResult",
    "MerweScaledSigmaPoints",
    "EKF",
    "UKF",
    "run_filter",
    "init",
    "step",
    "scan_outputs",
    "value_and_jacfwd",
]


class System(eqx.Module):
    """A state space, a process model and the measurement models of each event kind (the kind is
    the index into ``measurements``); ``names`` (optional) names each kind's sensor, so that
    callers find a kind by name (:meth:`kind`) rather than by position."""

    space: AbstractStateSpace
    process: AbstractProcess
    measurements: tuple[AbstractMeasurement, ...]
    names: tuple[str, ...] = eqx.field(static=True, default=())

    def kind(self, name: str) -> int:
        """The event kind of the sensor called ``name``."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(
                f"no sensor named {name!r}; the system has {', '.join(self.names) or 'none'}"
            ) from None


class Events(eqx.Module):
    """Time-ordered measurements. ``z[k]`` holds kind ``k``'s measurement for every event (filler
    where the event is of another kind); ``valid`` masks lost measurements."""

    t: Float[Array, " N"]
    kind: Int[Array, " N"]
    z: tuple
    valid: Bool[Array, " N"]

    def __getitem__(self, i):
        return jax.tree_util.tree_map(lambda a: a[i], self)


def bucket_length(n: int, smallest: int = 64) -> int:
    """The padded length for ``n`` events or frames: the smallest ``2^k`` or ``1.5 * 2^k`` (at least
    ``smallest``) that holds them. Sessions of different lengths then share compiled programs (in
    memory and in the persistent compilation cache) at the cost of at most 50 % padding, 20 % on
    average."""
    power = 1 << max(int(smallest) - 1, 0).bit_length()  # the smallest power of two >= smallest
    while True:
        for size in (power, power + power // 2):
            if size >= max(n, smallest):
                return size
        power *= 2


def pad_events(events: Events, n: int) -> Events:
    """``events`` followed by masked events up to length ``n``: each repeats the last event's time
    and kind with no valid measurement, so it predicts over ``dt = 0`` and updates nothing (the
    filter's and smoother's results at the real events are unchanged)."""
    pad = n - events.t.shape[0]
    if pad < 0:
        raise ValueError(f"cannot pad {events.t.shape[0]} events to {n}")
    if pad == 0:
        return events

    traced = is_traced(events)
    xp = jnp if traced else np  # concrete events are padded on the host (no program per length)
    put = (lambda a: a) if traced else jax.device_put  # noqa: E731

    def extend(a):
        a = xp.asarray(a)
        return put(xp.concatenate([a, xp.repeat(a[-1:], pad, axis=0)]))

    return Events(
        extend(events.t),
        extend(events.kind),
        tuple(extend(z) for z in events.z),
        put(xp.concatenate([xp.asarray(events.valid), xp.zeros(pad, bool)])),
    )


class Stream(eqx.Module):
    """One sensor's measurements for :func:`merge_streams`: times (s), values ``z`` (leading axis
    per sample), which samples are valid (default: all), and a ``filler`` value that stands in for
    this kind at the other kinds' events (it must keep the model's maths finite)."""

    t: Float[Array, " n"]
    z: Array
    filler: Array
    valid: Bool[Array, " n"] | None = None


def merge_streams(streams, dtype=None) -> tuple[Events, list[np.ndarray]]:
    """One time-ordered event sequence from several sensors' streams (kind ``k`` = ``streams[k]``;
    at equal times the lower kind comes first). Returns the events and, per stream, the event
    index of each of its samples."""
    ts = [np.asarray(s.t) for s in streams]
    n_total = sum(len(t) for t in ts)
    t = np.concatenate(ts)
    kind = np.concatenate([np.full(len(tk), k) for k, tk in enumerate(ts)])
    order = np.lexsort((kind, t))
    dtype = dtype or np.asarray(streams[0].z).dtype
    zs, valid = [], []
    offset = 0
    for s, tk in zip(streams, ts, strict=True):
        z_k = np.asarray(s.z)
        filler = np.asarray(s.filler, z_k.dtype)
        full = np.broadcast_to(filler, (n_total, *filler.shape)).copy()
        v = np.ones(len(tk), bool) if s.valid is None else np.asarray(s.valid, bool)
        full[offset : offset + len(tk)] = np.where(v.reshape(-1, *[1] * filler.ndim), z_k, filler)
        zs.append(jax.device_put(np.asarray(full[order], dtype)))
        valid.append(v)
        offset += len(tk)
    inverse = np.argsort(order)
    indices, offset = [], 0
    for tk in ts:
        indices.append(inverse[offset : offset + len(tk)])
        offset += len(tk)
    events = Events(  # converted on the host: no small program per session length
        jax.device_put(np.asarray(t[order], dtype)),
        jax.device_put(np.asarray(kind[order], np.int32)),
        tuple(zs),
        jax.device_put(np.concatenate(valid)[order]),
    )
    return events, indices


class FilterCarry(eqx.Module):
    """The online filter's state between events."""

    mean: PyTree
    covariance: Float[Array, "n n"]
    time: Float[Array, ""]  # of the last event (s)
    streak: Int[Array, " kinds"]  # each kind's consecutive gated-out updates (see :func:`step`)
    noise_scale: Float[Array, " kinds"]  # each kind's learnt noise scale (1 where not adapted)
    noise_count: Float[Array, " kinds"]  # how many measurements each kind's scale has absorbed


class Update(eqx.Module):
    """A measurement update: the posterior, the innovation, its covariance and whether the model
    could use the measurement."""

    mean: PyTree
    covariance: Float[Array, "n n"]
    innovation: Float[Array, " d"]
    innovation_covariance: Float[Array, "d d"]
    ok: Bool[Array, ""]
    noise_covariance: Float[Array, "d d"] | None = None  # the R used (scaled)


class StepOutput(eqx.Module):
    """What one event leaves: the prediction to its time and the posterior after its update."""

    predicted_mean: PyTree
    predicted_covariance: Float[Array, "n n"] | None
    filtered_mean: PyTree
    filtered_covariance: Float[Array, "n n"]
    log_likelihood: Float[Array, ""]  # of the accepted measurement (0 if none)
    nis: Float[Array, ""]  # normalised innovation squared (NaN if masked, inf if unusable)
    accepted: Bool[Array, ""]
    rejected: Bool[Array, ""]  # a valid measurement refused by the gate or by the model
    noise_scale: Float[Array, ""] | None = None  # the event kind's noise scale after the event


class FilterResult(eqx.Module):
    """Named results of a filter run, one row per event."""

    filtered_means: PyTree
    filtered_covariances: Float[Array, "N n n"]
    predicted_means: PyTree | None
    predicted_covariances: Float[Array, "N n n"] | None
    log_likelihood: Float[Array, ""]
    nis: Float[Array, " N"]  # normalised innovation squared of each update (NaN if masked)
    accepted: Bool[Array, " N"]
    rejected: Bool[Array, " N"]  # valid measurements refused by the gate or by the model
    noise_scale: Float[Array, " N"] | None = None  # each event kind's noise scale after the event


class MerweScaledSigmaPoints(eqx.Module):
    """Van der Merwe's scaled sigma points: ``2n + 1`` points ``0, ±columns of chol((n + λ) P)``,
    ``λ = α² (n + κ) - n`` (the same scheme as filterpy's ``MerweScaledSigmaPoints``)."""

    alpha: float = 0.5
    beta: float = 2.0
    kappa: float = 0.0

    def weights(self, n: int, dtype):
        lam = self.alpha**2 * (n + self.kappa) - n
        wm = jnp.full(2 * n + 1, 0.5 / (n + lam), dtype)
        wc = wm
        wm = wm.at[0].set(lam / (n + lam))
        wc = wc.at[0].set(lam / (n + lam) + 1.0 - self.alpha**2 + self.beta)
        return wm, wc

    def offsets(self, P):
        n = P.shape[0]
        lam = self.alpha**2 * (n + self.kappa) - n
        L = jnp.linalg.cholesky((n + lam) * P)
        cols = L.T  # row i = column i of L
        return jnp.concatenate([jnp.zeros((1, n), P.dtype), cols, -cols])


class EKF(eqx.Module):
    """Extended Kalman filter; Jacobians by ``jax.jacfwd`` on the tangent space."""

    def _propagate(self, system: System, x, P, dt):
        """The step's transition Jacobian F and the prediction through it."""
        space, process = system.space, system.process
        F, x_pred = _transition_jacobian(space, process, x, dt, P.dtype)
        return F, x_pred, _sym(F @ P @ F.T + process.noise(space, dt))

    def predict(self, system: System, x, P, dt):
        _, x_pred, P_pred = self._propagate(system, x, P, dt)
        return x_pred, P_pred

    def smoother_gain(self, system: System, x, P, x_pred, P_pred, dt):
        """RTS gain ``G = P Fᵀ P_pred⁻¹`` of the step from ``(x, P)`` to the prediction ``x_pred``."""
        space, process = system.space, system.process
        # x_pred is the constrained prediction; constrain moves only the Euclidean part, where ⊟ is a
        # difference, so F is the same as against the unconstrained f(x).
        F, _ = _transition_jacobian(space, process, x, dt, P.dtype)
        return jnp.linalg.solve(P_pred, F @ P).T

    def predict_with_gain(self, system: System, x, P, dt):
        """:meth:`predict` (its mean constrained) and :meth:`smoother_gain` of that step, with one
        transition Jacobian."""
        F, x_pred, P_pred = self._propagate(system, x, P, dt)
        return system.space.constrain(x_pred), P_pred, jnp.linalg.solve(P_pred, F @ P).T

    def update(self, system: System, model, x, P, z, noise_scale=1.0) -> Update:
        """The update with ``model``'s prepared noise covariance times ``noise_scale``."""
        space = system.space
        prep = model.prepare(space, x, P, z)
        Rm = noise_scale * prep.noise.covariance(model.dim, P.dtype)
        # the residual at x ⊞ 0 = x (exactly) comes with its Jacobian
        H, y = value_and_jacfwd(lambda d: model.residual(space, space.boxplus(x, d), prep.z))(
            jnp.zeros(space.dim, P.dtype)
        )
        H = -H
        S = H @ P @ H.T + Rm
        K = held_gain(space, model, spd_solve(S, H @ P).T)  # P Hᵀ S⁻¹ (S, P symmetric)
        x_new = space.constrain(space.boxplus(x, K @ y))
        return Update(x_new, _joseph(P, K, H, Rm), y, S, prep.ok, Rm)


class UKF(eqx.Module):
    """Unscented Kalman filter on the tangent space; the sigma-point scheme is an object."""

    points: MerweScaledSigmaPoints = MerweScaledSigmaPoints()
    covariance_update: str = eqx.field(static=True, default="joseph")

    def _sigmas(self, space, x, P):
        offsets = self.points.offsets(P)
        return offsets, jax.vmap(lambda d: space.boxplus(x, d))(offsets)

    def _propagate(self, system: System, x, P, dt):
        """The sigma points' offsets and images through the process, and the prediction from them."""
        space, process = system.space, system.process
        wm, wc = self.points.weights(space.dim, P.dtype)
        offsets, chi = self._sigmas(space, x, P)
        ys = jax.vmap(lambda c: process.predict(space, c, dt))(chi)
        ref = jax.tree_util.tree_map(lambda a: a[0], ys)
        e = jax.vmap(lambda y: space.boxminus(y, ref))(ys)
        e_mean = wm @ e
        dev = e - e_mean
        P_pred = _sym((wc[:, None] * dev).T @ dev + process.noise(space, dt))
        return (wm, wc, offsets, ys), space.boxplus(ref, e_mean), P_pred

    def predict(self, system: System, x, P, dt):
        _, x_pred, P_pred = self._propagate(system, x, P, dt)
        return x_pred, P_pred

    def smoother_gain(self, system: System, x, P, x_pred, P_pred, dt):
        """Unscented RTS gain ``G = C P_pred⁻¹``, C the sigma-point cross-covariance of the step."""
        space, process = system.space, system.process
        wm, wc = self.points.weights(space.dim, P.dtype)
        offsets, chi = self._sigmas(space, x, P)
        ys = jax.vmap(lambda c: process.predict(space, c, dt))(chi)
        return self._gain(space, wm, wc, offsets, ys, x_pred, P_pred)

    def _gain(self, space, wm, wc, offsets, ys, x_pred, P_pred):
        e = jax.vmap(lambda y: space.boxminus(y, x_pred))(ys)
        C = (wc[:, None] * offsets).T @ (e - wm @ e)
        return jnp.linalg.solve(P_pred, C.T).T

    def predict_with_gain(self, system: System, x, P, dt):
        """:meth:`predict` (its mean constrained) and :meth:`smoother_gain` of that step, with one
        set of sigma points carried through the process."""
        (wm, wc, offsets, ys), x_pred, P_pred = self._propagate(system, x, P, dt)
        x_pred = system.space.constrain(x_pred)
        return x_pred, P_pred, self._gain(system.space, wm, wc, offsets, ys, x_pred, P_pred)

    def update(self, system: System, model, x, P, z, noise_scale=1.0) -> Update:
        """The update with ``model``'s prepared noise covariance times ``noise_scale``."""
        space = system.space
        wm, wc = self.points.weights(space.dim, P.dtype)
        prep = model.prepare(space, x, P, z)
        Rm = noise_scale * prep.noise.covariance(model.dim, P.dtype)
        offsets, chi = self._sigmas(space, x, P)
        r = jax.vmap(lambda c: model.residual(space, c, prep.z))(chi)
        y = wm @ r
        dr = r - y
        S = (wc[:, None] * dr).T @ dr + Rm
        Pxz = -(wc[:, None] * offsets).T @ dr  # state vs predicted measurement (h = z - r)
        K = held_gain(space, model, spd_solve(S, Pxz.T).T)
        x_new = space.constrain(space.boxplus(x, K @ y))
        if self.covariance_update == "standard" and not held_blocks(space, model):
            P_new = _sym(P - K @ S @ K.T)
        else:
            H = jnp.linalg.solve(P, Pxz).T  # statistical linearisation
            P_new = _joseph(P, K, H, Rm)
        return Update(x_new, P_new, y, S, prep.ok, Rm)


def value_and_jacfwd(f, argnums=0):
    """``jax.jacfwd(f)`` that also returns ``f``'s value, from one evaluation: ``(J, f(x))``."""

    def both(*args):
        value = f(*args)
        return value, value

    return jax.jacfwd(both, argnums=argnums, has_aux=True)


def _transition_jacobian(space, process, x, dt, dtype):
    """``(F, x_pred)``: the process model's prediction and its Jacobian on the tangent space,
    ``F = ∂/∂δ [f(x ⊞ δ) ⊟ f(x)]`` at δ = 0.

    The reference ``f(x)`` is a separate evaluation, not the Jacobian's own primal held by
    ``stop_gradient``: that would also cut its dependence on the filter's parameters, and the
    likelihood's gradient (``tune``) would miss the second-order term of ``⊟`` (a test checks the
    gradient against finite differences)."""
    x_pred = process.predict(space, x, dt)

    def moved(d):
        return space.boxminus(process.predict(space, space.boxplus(x, d), dt), x_pred)

    return jax.jacfwd(moved)(jnp.zeros(space.dim, dtype)), x_pred


def held_blocks(space, model) -> dict[str, float]:
    """The state blocks of ``space`` that ``model`` moves by only a fraction of its Kalman gain
    (0: not at all), from its ``gain_fractions`` (``(block, fraction)`` pairs; a measurement model
    may carry them, none by default)."""
    return {n: float(f) for n, f in getattr(model, "gain_fractions", ()) if n in space and f != 1.0}


def held_gain(space, model, K):
    """``K`` with the rows of ``model``'s held blocks scaled by their fractions: a partial-update
    Schmidt-Kalman update (fraction 0: a "consider" block, whose uncertainty the update uses but
    which it never moves). With the Joseph form the covariance stays the true one of that
    (suboptimal) gain."""
    held = held_blocks(space, model)
    if not held:
        return K
    scale = np.ones(space.dim)
    for name, fraction in held.items():
        scale[space.index(name)] = fraction
    return K * jnp.asarray(scale, K.dtype)[:, None]


def _sym(P):
    return 0.5 * (P + P.T)


def _joseph(P, K, H, Rm):
    A = jnp.eye(P.shape[0], dtype=P.dtype) - K @ H
    return _sym(A @ P @ A.T + K @ Rm @ K.T)


# Innovation covariances are 2x2 or 3x3: below this size the Cholesky factor is written out as plain
# arithmetic (no LAPACK call per step, which dominated the cost of a vmapped filter step).
_UNROLL_MAX = 4


def _unrolled_cholesky(A):
    """Lower Cholesky factor of a small SPD matrix as nested lists of scalars (no pivoting)."""
    n = A.shape[-1]
    L = [[None] * n for _ in range(n)]
    for j in range(n):
        d = A[j, j]
        for k in range(j):
            d = d - L[j][k] * L[j][k]
        L[j][j] = jnp.sqrt(d)
        for i in range(j + 1, n):
            e = A[i, j]
            for k in range(j):
                e = e - L[i][k] * L[j][k]
            L[i][j] = e / L[j][j]
    return L


def _forward(L, b):
    y = []
    for i in range(len(L)):
        e = b[i]
        for k in range(i):
            e = e - L[i][k] * y[k]
        y.append(e / L[i][i])
    return y


def spd_solve(A, B):
    """``A⁻¹ B`` for a symmetric positive definite ``A`` (n, n) and ``B`` (n,) or (n, m): Cholesky,
    written out for n <= 4, LAPACK above."""
    n = A.shape[-1]
    if n > _UNROLL_MAX:
        return jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(A), True), B)
    L = _unrolled_cholesky(A)
    y = _forward(L, B)
    x = [None] * n
    for i in reversed(range(n)):
        e = y[i]
        for k in range(i + 1, n):
            e = e - L[k][i] * x[k]
        x[i] = e / L[i][i]
    return jnp.stack(x)


def _gaussian_loglik(y, S):
    """Log-density of the innovation ``y`` under N(0, S), and its NIS ``yᵀ S⁻¹ y``."""
    n = y.shape[0]
    if n > _UNROLL_MAX:
        L = jnp.linalg.cholesky(S)
        w = jax.scipy.linalg.solve_triangular(L, y, lower=True)
        logdet = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L)))
    else:
        Ls = _unrolled_cholesky(S)
        w = jnp.stack(_forward(Ls, y))
        logdet = 2.0 * sum(jnp.log(Ls[i][i]) for i in range(n))
    nis = jnp.sum(w * w)
    return -0.5 * (nis + logdet + n * math.log(2 * math.pi)), nis


def init(x0, P0, t0, n_kinds: int = 2) -> FilterCarry:
    """The online filter's state at time ``t0`` (s) with mean ``x0`` and covariance ``P0``."""
    P0 = jnp.asarray(P0)
    return FilterCarry(
        x0,
        P0,
        jnp.asarray(t0, P0.dtype),
        jnp.zeros(n_kinds, jnp.int32),
        jnp.ones(n_kinds, P0.dtype),
        jnp.zeros(n_kinds, P0.dtype),
    )


def step(filt, system: System, carry: FilterCarry, event: Events, batch_axis=None):
    """Advance by one event: predict to ``event.t``, update with its model (masked if invalid).

    Re-acquisition: a model that is :class:`models.measurements.AbstractReacquiring` with
    ``reset_after > 0``, whose last ``reset_after`` valid measurements were all refused by the gate
    (typically after a long gap, when the prediction has drifted off), re-seeds the state from the
    measurement with ``model.reinitialize(space, x, P, z)`` and updates without the gate. The
    re-seed is computed only when some filter needs it (a ``cond``): under ``vmap`` pass the vmapped
    axis' name as ``batch_axis``, so that the condition is "any job of the batch" (a batched
    ``cond`` would compute it at every event). Returns the new :class:`FilterCarry` and the event's
    :class:`StepOutput`.

    Noise adaptation: a model whose ``adaptation`` is enabled updates with its noise covariance
    scaled by the carried ``noise_scale`` of its kind, gated with that scale, and then moves the
    scale by the rule of :class:`models.noise.NoiseAdaptation` (every valid measurement the model
    could use, accepted or not).
    """
    x, P, streak = carry.mean, carry.covariance, carry.streak
    scale, count = carry.noise_scale, carry.noise_count
    dt = jnp.maximum(event.t - carry.time, 0.0)
    x_pred, P_pred = filt.predict(system, x, P, dt)
    x_pred = system.space.constrain(x_pred)  # a prediction may run past a limit too

    def branch(k):
        model = system.measurements[k]
        reset_after = model.reset_after if isinstance(model, AbstractReacquiring) else 0
        adaptation = getattr(model, "adaptation", None)
        adapts = adaptation is not None and adaptation.enabled

        def run(args):
            xp, Pp, z, valid, streak, scale, count = args
            do_reset = jnp.asarray(False)
            if reset_after > 0:
                do_reset = valid & (streak[k] >= reset_after)
                needed = do_reset
                if batch_axis is not None:  # any job of the batch (unbatched: a real cond)
                    needed = jax.lax.psum(do_reset.astype(jnp.int32), batch_axis) > 0

                def reseed(xp, Pp):
                    xr, Pr = model.reinitialize(system.space, xp, Pp, z[k])
                    xr = jax.tree_util.tree_map(lambda a, b: jnp.where(do_reset, a, b), xr, xp)
                    return xr, jnp.where(do_reset, Pr, Pp)

                xp, Pp = jax.lax.cond(needed, reseed, lambda xp, Pp: (xp, Pp), xp, Pp)
            up = filt.update(system, model, xp, Pp, z[k], *((scale[k],) if adapts else ()))
            ll, nis = _gaussian_loglik(up.innovation, up.innovation_covariance)
            nis = jnp.where(up.ok, nis, jnp.inf)
            accept = valid & up.ok & ((nis <= model.gate) | do_reset)
            x_out = jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), up.mean, xp)
            P_out = jnp.where(accept, up.covariance, Pp)
            streak = streak.at[k].set(jnp.where(valid, jnp.where(accept, 0, streak[k] + 1), streak[k]))
            ll = jnp.where(accept, ll, 0.0)
            if adapts:
                used = valid & up.ok
                new = _adapted_scale(adaptation, scale[k], count[k], up, model.dim)
                scale = scale.at[k].set(jnp.where(used, new, scale[k]))
                count = count.at[k].set(count[k] + jnp.where(used, 1.0, 0.0))
            nis = jnp.where(valid, nis, jnp.nan)
            return x_out, P_out, ll, nis, accept, valid & ~accept, streak, scale, count, scale[k]

        return run

    branches = [branch(k) for k in range(len(system.measurements))]
    args = (x_pred, P_pred, event.z, event.valid, streak, scale, count)
    if len(branches) == 1:
        out = branches[0](args)
    else:
        out = jax.lax.switch(event.kind, branches, args)
    x_new, P_new, ll, nis, accept, reject, streak, scale, count, kind_scale = out
    new = FilterCarry(x_new, P_new, event.t, streak, scale, count)
    return new, StepOutput(x_pred, P_pred, x_new, P_new, ll, nis, accept, reject, kind_scale)


def _adapted_scale(adaptation, scale, count, up: Update, dim: int):
    """The noise scale after an update whose ``R = scale R₀`` (``up.noise_covariance``):
    ``yᵀ R₀⁻¹ y`` and ``tr(R₀⁻¹ S)`` for :meth:`models.noise.NoiseAdaptation.next_scale`."""
    y, S = up.innovation, up.innovation_covariance
    solved = spd_solve(up.noise_covariance, jnp.concatenate([y[:, None], S], axis=1))
    quadratic = scale * jnp.dot(y, solved[:, 0])
    trace = scale * jnp.trace(solved[:, 1:])
    return adaptation.next_scale(scale, count, quadratic, trace, dim)


def scan_outputs(outputs: StepOutput, keep_predicted: bool = True) -> FilterResult:
    """A :class:`FilterResult` from the stacked per-event outputs (event axis first)."""
    return FilterResult(
        outputs.filtered_mean,
        outputs.filtered_covariance,
        outputs.predicted_mean if keep_predicted else None,
        outputs.predicted_covariance if keep_predicted else None,
        jnp.sum(outputs.log_likelihood, axis=0),
        outputs.nis,
        outputs.accepted,
        outputs.rejected,
        outputs.noise_scale,
    )


@stored_jit
def run_filter(
    filt, system: System, events: Events, x0, P0, t0, keep_predicted: bool = True, batch_axis=None
) -> FilterResult:
    """Filter a whole event stream (``lax.scan``); compiled once per shape and model structure.

    ``keep_predicted=False`` leaves the predicted means and covariances out of the result (None):
    only the smoothers need them. ``batch_axis``: the axis name when this runs under ``vmap`` (see
    :func:`step`)."""

    def body(carry, event):
        carry, out = step(filt, system, carry, event, batch_axis)
        if not keep_predicted:
            out = dataclasses.replace(out, predicted_mean=None, predicted_covariance=None)
        return carry, out

    carry0 = init(x0, P0, t0, len(system.measurements))
    _, outputs = jax.lax.scan(body, carry0, events)
    return scan_outputs(outputs, keep_predicted)
