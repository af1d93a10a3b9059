"""vmap_last (the batch axis minor) gives jax.vmap's results for every primitive kind it rewrites."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimator.core.lanes import LanesBatching, VmapBatching, fallback_counts, from_last, to_last, vmap_last
from models import so3

B = 5


def _data(shape, seed, batched=True):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.normal(size=((B,) if batched else ()) + shape))


def check(fun, args, batched, axis_name=None, rtol=1e-12):
    """vmap_last on batch-last copies of ``args`` against jax.vmap on the batch-first ones."""
    want = jax.vmap(fun, in_axes=tuple(0 if b else None for b in batched), axis_name=axis_name)(*args)
    last = tuple(to_last(a) if b else a for a, b in zip(args, batched, strict=True))
    got = jax.jit(vmap_last(fun, B, tuple(batched), axis_name))(*last)
    got = from_last(got)
    flat_w, tree_w = jax.tree_util.tree_flatten(want)
    flat_g, tree_g = jax.tree_util.tree_flatten(got)
    assert tree_w == tree_g
    for w, g in zip(flat_w, flat_g, strict=True):
        assert g.shape == w.shape and g.dtype == w.dtype
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=rtol, atol=1e-12)
    return got


def test_elementwise_with_shared_operands_scalars_and_size_one_axes():
    def f(a, s, c):
        y = jnp.where(a > 0.2, jnp.sin(a) * s + 1.0, jnp.clip(a, -0.5, 0.5)) ** 2
        return y * c[:1], jnp.maximum(a, c), (a > 0).astype(jnp.int32) + 3, jnp.arctan2(a, c + 2.0)

    check(f, (_data((3, 4), 0), _data((), 1), _data((3, 4), 2, False)), (True, True, False))
    check(f, (_data((3, 4), 0), _data((), 1, False), _data((3, 4), 2)), (True, False, True))


@pytest.mark.slow
def test_dot_products_of_every_shape():
    def f(A, M, v, T):
        return (
            A @ M,
            A @ v,
            v @ A,
            jnp.einsum("ij,kj->ik", A, M),
            jnp.outer(v, v),
            jnp.einsum("bij,bjk->bik", T, T),
            jnp.einsum("bij,j->bi", T, v[:3]),
            jnp.vdot(v, v),
        )

    args = (_data((4, 4), 0), _data((4, 4), 1), _data((4,), 2), _data((2, 3, 3), 3))
    check(f, args, (True, True, True, True))
    check(f, (args[0][0], *args[1:]), (False, True, True, True))  # a shared matrix
    check(f, (*args[:2], args[2][0], args[3]), (True, True, False, True))


@pytest.mark.slow
def test_indexing_slicing_and_updates():
    def f(x, i):
        return (
            x[1:3],
            x[::2],
            x[i],
            x[:, i],
            x.at[2].set(7.0),
            x.at[1, 0].add(x[0, 1]),
            x[jnp.array([2, 0])],
            jax.lax.dynamic_slice(x, (i, 0), (2, 2)),
            jax.lax.dynamic_update_slice(x, x[:2, :2] * 2.0, (i, 1)),
        )

    x = _data((4, 3), 0)
    check(f, (x, jnp.asarray(1)), (True, False))
    check(f, (x, jnp.asarray([0, 1, 2, 1, 0])), (True, True))  # per-job indices (vmap's own rules)
    check(lambda x, u: x.at[1].set(u), (x[0], _data((3,), 1)), (False, True))  # a batched update


def test_shapes_and_reductions():
    def f(x, y):
        return (
            x.reshape(6, 2),
            x.T,
            jnp.concatenate([x, y]),
            jnp.stack([x, y], axis=1),
            jnp.split(x, [1, 3]),
            jnp.pad(x, ((1, 0), (0, 2)), constant_values=3.0),
            jnp.cumsum(x, axis=1),
            jnp.argmax(x, axis=0),
            jnp.max(x, axis=1),
            jnp.sum(x * y),
            jnp.expand_dims(x, 1)[:, 0],
            jnp.flip(x, 0),
        )

    check(f, (_data((4, 3), 0), _data((4, 3), 1)), (True, True))
    check(f, (_data((4, 3), 0), _data((4, 3), 1, False)), (True, False))


def test_control_flow_with_shared_and_per_job_conditions():
    def f(x, k, n):
        a = jax.lax.cond(x[0] > 0, lambda v: v * 2.0, lambda v: v - 1.0, x)  # per-job predicate
        b = jax.lax.switch(k, [lambda v: v, lambda v: jnp.sin(v), lambda v: v**2], x)
        c = jax.lax.fori_loop(0, 4, lambda i, v: v * 0.5 + jnp.cos(v) * i, x)  # a scan or while
        d = jax.lax.while_loop(lambda s: s[0] < n, lambda s: (s[0] + 1, s[1] * 1.1), (0, x))[1]
        e, ys = jax.lax.scan(lambda c, xi: (c + xi, c * xi), jnp.zeros(()), x)
        return a, b, c, d, e, ys

    x = _data((3,), 0)
    check(f, (x, jnp.asarray(2), jnp.asarray(3)), (True, False, False))
    check(f, (x, jnp.asarray([0, 1, 2, 1, 0]), jnp.asarray([0, 1, 2, 3, 4])), (True, True, True))


def test_collectives_over_the_named_axis():
    def f(x):
        centred = x - jax.lax.psum(x, "jobs") / B
        anyone = jax.lax.psum((x[0] > 1.0).astype(jnp.int32), "jobs") > 0
        return centred, jax.lax.cond(anyone, lambda v: v + 1.0, lambda v: v, x)

    check(f, (_data((2,), 0),), (True,), axis_name="jobs")
    check(f, (_data((2,), 0) * 0.01,), (True,), axis_name="jobs")  # nobody: the other branch


@pytest.mark.slow
def test_custom_derivative_rules_and_library_calls_evaluate_forward():
    def f(w, A):
        R = so3.exp(w)
        S = A @ A.T + jnp.eye(3)
        return R, so3.log(R), jnp.linalg.cholesky(S), jnp.linalg.solve(S, w), jnp.linalg.det(S)

    check(f, (_data((3,), 0), _data((3, 3), 1)), (True, True), rtol=1e-10)


def test_float32_and_integer_dtypes_are_kept():
    def f(x, i):
        return x * 2, i + 1, (x @ x.T).astype(jnp.float32), jax.lax.psum(i, "jobs")

    x = _data((3, 3), 0).astype(jnp.float32)
    i = jnp.arange(B, dtype=jnp.int32)
    got = check(f, (x, i), (True, True), axis_name="jobs", rtol=1e-6)
    assert got[1].dtype == jnp.int32 and got[0].dtype == jnp.float32


def test_a_batched_input_without_the_batch_axis_last_is_refused():
    with pytest.raises(ValueError, match="last axis of 5"):
        vmap_last(lambda x: x, B)(jnp.ones((B, 3)))


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_the_vectorised_filter_equals_its_vmap_batching(dtype):
    """The arm ekf over sessions of different lengths and schedules (a batched kind: every branch
    then a select), lanes against jax.vmap: every named result, in float32 and float64."""
    import equinox as eqx

    from estimator.fusion.inputs import prepare
    from estimator.many import shared_schedule, stack_jobs, vmapped_filter
    from estimator.modes import get_mode
    from sensors.simulate import simulate

    sessions = [simulate(seconds=s, seed=k, video=False).session for k, s in enumerate([1.5, 2.0])]
    mode = get_mode("ekf")
    st = stack_jobs([(prepare(s, jnp.dtype(dtype)), mode) for s in sessions])
    sy, ev, x0, P0, t0 = st.system, st.events, st.x0, st.P0, st.t0
    assert not shared_schedule(ev)
    run = eqx.filter_jit(vmapped_filter)
    ref = run(mode.filter_algorithm(), sy, ev, x0, P0, t0, False, True, None)
    tol = 2e-4 if dtype == "float32" else 1e-9
    # VmapBatching once (float64): it is jax.vmap's own batching, the reference in all but layout
    for batching in (LanesBatching(), VmapBatching()) if dtype == "float64" else (LanesBatching(),):
        fast = run(mode.filter_algorithm(), sy, ev, x0, P0, t0, False, True, batching)
        for got, want in zip(jax.tree_util.tree_leaves(fast), jax.tree_util.tree_leaves(ref), strict=True):
            assert got.shape == want.shape and got.dtype == want.dtype
            np.testing.assert_allclose(np.asarray(got, float), np.asarray(want, float), rtol=tol, atol=tol)
        assert fast.filtered_covariances.dtype == jnp.dtype(dtype)


def _straight_through(x):
    @jax.custom_jvp
    def rounded(x):
        return jnp.round(x)

    @rounded.defjvp
    def _(primals, tangents):
        return rounded(primals[0]), tangents[0]

    return rounded(x) * x


def test_derivatives_are_jax_vmaps_custom_rules_included():
    """The interpreter inlines custom JVPs as their primal; its derivative must still be jax.vmap's
    (here a straight-through rounding: d/dx round(x) x = round(x) + x), forward and reverse."""
    x = jnp.array([0.2, 1.01, 1.94, 2.85])
    want = jax.grad(lambda x: jnp.sum(jax.vmap(_straight_through)(x)))(x)
    got = jax.grad(lambda x: jnp.sum(vmap_last(_straight_through, 4)(x)))(x)
    np.testing.assert_allclose(got, [0.2, 2.01, 3.94, 5.85], rtol=1e-12)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    jvp = jax.jvp(jax.jit(vmap_last(_straight_through, 4)), (x,), (jnp.ones(4),))[1]
    np.testing.assert_allclose(jvp, want, rtol=1e-12)
    # and the primal is still the interpreter's, equal to jax.vmap's
    np.testing.assert_allclose(jax.jit(vmap_last(_straight_through, 4))(x), jax.vmap(_straight_through)(x))


def test_an_untested_jax_falls_back_to_vmap_with_one_warning(monkeypatch):
    import estimator.core.lanes as lanes

    monkeypatch.setattr(lanes, "TESTED_JAX", ((0, 1),))
    monkeypatch.setattr(lanes, "_warned", [])
    counter = []
    monkeypatch.setattr(lanes, "_Interpreter", lambda *a: counter.append(a))  # must not be used
    x = _data((3,), 0)
    with pytest.warns(RuntimeWarning, match="not among the tested versions"):
        got = vmap_last(jnp.sin, B)(to_last(x))
    got_again = vmap_last(jnp.sin, B)(to_last(x))  # no second warning (filterwarnings = error)
    np.testing.assert_allclose(from_last(got), jnp.sin(x))
    np.testing.assert_allclose(from_last(got_again), jnp.sin(x))
    assert counter == []


@pytest.mark.slow
def test_the_filter_steps_fall_back_to_jax_vmap_no_more_than_today():
    """Equations without a batch-last rule run through jax.vmap's (slower); the ekf step has none
    left (add_any was the last: 34 per step), the others only their library calls."""
    from estimator.core.kalman import Events, FilterCarry, init, step
    from estimator.fusion.inputs import prepare
    from estimator.many import stack_jobs
    from estimator.modes import get_mode
    from sensors.simulate import simulate

    sessions = [simulate(seconds=0.6, seed=k, video=False).session for k in range(2)]
    allowed = {
        ("ekf", "pixel"): {},
        ("ekf", "adaptive"): {},  # the camera noise's learnt scale: no fallback either
        ("ukf", "pixel"): {"cholesky": 3, "lu": 2, "custom_linear_solve": 2},
        ("ekf", "ray_sphere"): {
            "cholesky": 3,
            "triangular_solve": 3,
            "lu": 1,
            "custom_linear_solve": 1,
            "dynamic_slice": 3,
        },
    }
    for (name, camera), limit in allowed.items():
        adaptive = camera == "adaptive"
        mode = get_mode(name, camera_model="pixel" if adaptive else camera, noise_adaptation=adaptive)
        st = stack_jobs([(prepare(s), mode) for s in sessions])
        sy, ev, x0, P0, t0 = st.system, st.events, st.x0, st.P0, st.t0
        first = jax.tree_util.tree_map(lambda a: to_last(a)[0], ev)
        event = Events(first.t, first.kind, first.z, first.valid)
        types = init(x0, P0, t0, 2)
        carry = FilterCarry(
            to_last(x0),
            to_last(P0),
            types.time,
            jnp.zeros((2, 2), jnp.int32),
            jnp.ones((2, 2), P0.dtype),
            jnp.zeros((2, 2), P0.dtype),
        )
        counts = fallback_counts(
            lambda s, c, e, m=mode: step(m.filter_algorithm(), s, c, e, "jobs"),
            2,
            (True, True, True),
            "jobs",
            to_last(sy),
            carry,
            event,
        )
        assert dict(counts) == limit, (name, camera, dict(counts))
