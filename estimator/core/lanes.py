"""``vmap`` with the batch axis last: many small per-job computations vectorised along the SIMD lanes.

``jax.vmap`` puts the batch axis first. For the filters' tiny arrays (3x3 rotations, 9x9
covariances) that leaves a minor dimension of 3 or 9, and XLA:CPU's loops over such arrays barely
vectorise (docs/guide/offline.md gives the measured cost of an elementwise op on ``f32[128, 9, 9]`` against
``f32[9, 9, 128]``), and batched dots become a loop of tiny matrix products. :func:`vmap_last` runs
the same per-job function with the batch axis as the minor (last) axis of every batched array, so
that every op runs along the batch: it traces the function once for one job and evaluates its
jaxpr with batch-last rules (dot products become broadcast multiplies and sums, which XLA fuses
with their neighbours).

The maths is the traced function's; only the batching differs. Primitives without a rule here run
through ``jax.vmap``'s own rule (moved to the front and back), so every program gives ``jax.vmap``'s
results; tests compare the two.

Derivatives: the interpreter evaluates custom JVP/VJP rules inside the function as their primal
computation, so its own derivative would silently drop them. The mapped function therefore carries
a custom JVP that is ``jax.vmap``'s (the same per-job function, batch axis last): forward and reverse
mode through :func:`vmap_last` give ``jax.vmap``'s derivatives, custom rules included.

The interpreter reads jaxprs (``jax.extend.core``) and primitive parameter names, which change
between JAX releases: it declares the JAX versions it is tested on (:data:`TESTED_JAX`); under any
other version :func:`vmap_last` warns once and runs ``jax.vmap`` instead. :func:`fallback_counts`
tells how many equations of a function have no batch-last rule here (they run through
``jax.vmap``'s rule, moved to the front and back; correct, but slower).

Two batching objects choose between them: :class:`LanesBatching` (this interpreter) and
:class:`VmapBatching` (``jax.vmap`` with the batch axis last).
"""

from __future__ import annotations

import abc
import collections
import warnings
from collections.abc import Callable, Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jcore

__all__ = [
    "vmap_last",
    "to_last",
    "from_last",
    "fallback_counts",
    "TESTED_JAX",
    "AbstractBatching",
    "LanesBatching",
    "VmapBatching",
]

# (major, minor) releases of JAX the interpreter is tested on (the test suite compares every rule
# with jax.vmap); pyproject.toml keeps jax below the next untested minor.
TESTED_JAX = ((0, 10),)


def _jax_minor() -> tuple[int, int]:
    parts = jax.__version__.split(".")
    return int(parts[0]), int("".join(c for c in parts[1] if c.isdigit()) or 0)


_warned: list[bool] = []


def interpreter_supported() -> bool:
    """Whether this JAX is one the interpreter is tested on (warns once when it is not)."""
    if _jax_minor() in TESTED_JAX:
        return True
    if not _warned:
        _warned.append(True)
        warnings.warn(
            f"estimator.core.lanes: jax {jax.__version__} is not among the tested versions "
            f"{', '.join('.'.join(map(str, v)) for v in TESTED_JAX)}; batching with jax.vmap instead",
            RuntimeWarning,
            stacklevel=3,
        )
    return False


def to_last(tree):
    """Move the leading (job) axis of every array leaf to the end."""
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, 0, -1) if eqx.is_array(a) else a, tree)


def from_last(tree):
    """Inverse of :func:`to_last`."""
    return jax.tree_util.tree_map(lambda a: jnp.moveaxis(a, -1, 0) if eqx.is_array(a) else a, tree)


def vmap_last(fun: Callable, size: int, in_batched=True, axis_name: str | None = None):
    """``fun`` mapped over a batch axis of length ``size`` that is the *last* axis of its inputs and
    outputs.

    ``in_batched``: a pytree prefix of the arguments (a tuple with one entry per positional
    argument, or one bool for all) saying which array leaves carry the batch axis; the others are
    shared by all jobs. Non-array leaves are static. Every output leaf is batched. ``axis_name``
    names the batch axis for collectives inside ``fun`` (``lax.psum`` over it sums over the jobs),
    as in ``jax.vmap``. Differentiable: its JVP is ``jax.vmap``'s (see the module docstring)."""

    def mapped(*args):
        return _mapped(fun, size, in_batched, axis_name, args, interpreter_supported())

    return mapped


def _vmap_reference(per_job, flags, size, axis_name):
    """``jax.vmap`` of ``per_job`` over flat leaves whose batched ones have the batch axis last."""
    return jax.vmap(
        per_job,
        in_axes=tuple(-1 if f else None for f in flags),
        out_axes=-1,
        axis_size=size,
        axis_name=axis_name,
    )


def _mapped(fun, size, in_batched, axis_name, args, use_interpreter, counter=None):
    all_leaves, tree = jax.tree_util.tree_flatten(args)
    all_flags = tree.flatten_up_to(_flags(in_batched, args))
    dyn = [k for k, a in enumerate(all_leaves) if eqx.is_array(a)]
    leaves = [all_leaves[k] for k in dyn]
    flag_leaves = [bool(all_flags[k]) for k in dyn]
    for a, f in zip(leaves, flag_leaves, strict=True):
        if f and (a.ndim == 0 or a.shape[-1] != size):
            raise ValueError(f"vmap_last: a batched input of shape {a.shape} lacks a last axis of {size}")
    avals = [
        jax.ShapeDtypeStruct(a.shape[:-1] if f else a.shape, a.dtype)
        for a, f in zip(leaves, flag_leaves, strict=True)
    ]

    def per_job(*flat):
        full = list(all_leaves)
        for k, v in zip(dyn, flat, strict=True):
            full[k] = v
        return fun(*jax.tree_util.tree_unflatten(tree, full))

    reference = _vmap_reference(per_job, flag_leaves, size, axis_name)
    if not use_interpreter:
        return reference(*leaves)
    env = [(axis_name, size)] if axis_name is not None else []
    closed, out_shape = jax.make_jaxpr(per_job, axis_env=env, return_shape=True)(*avals)
    out_tree = jax.tree_util.tree_structure(out_shape)

    @jax.custom_jvp
    def run(*flat):
        interp = _Interpreter(size, axis_name, counter)
        outs = interp.run(closed, list(zip(flat, flag_leaves, strict=True)))
        return [interp.batched(v, b) for v, b in outs]

    @run.defjvp
    def run_jvp(primals, tangents):  # jax.vmap's derivative: custom rules inside are kept
        flat_ref = lambda *flat: jax.tree_util.tree_leaves(reference(*flat))  # noqa: E731
        return jax.jvp(flat_ref, primals, tangents)

    return jax.tree_util.tree_unflatten(out_tree, run(*leaves))


def fallback_counts(
    fun: Callable, size: int, in_batched, axis_name: str | None, *args
) -> collections.Counter:
    """How many equations of ``fun`` (as :func:`vmap_last` would run it on ``args``) have no
    batch-last rule and go through ``jax.vmap``'s rule instead, by primitive name."""
    counter: collections.Counter = collections.Counter()
    jax.eval_shape(lambda *a: _mapped(fun, size, in_batched, axis_name, a, True, counter), *args)
    return counter


def _flags(in_batched, args):
    """Per-leaf batch flags from a prefix tree (bools) of ``args``."""
    if isinstance(in_batched, bool):
        return jax.tree_util.tree_map(lambda _: in_batched, args)
    return tuple(
        jax.tree_util.tree_map(lambda _, f=f: f, a) if isinstance(f, bool) else _merge(f, a)
        for f, a in zip(in_batched, args, strict=True)
    )


def _merge(prefix, tree):
    return jax.tree_util.tree_map(lambda f, sub: jax.tree_util.tree_map(lambda _: f, sub), prefix, tree)


_ELEMENTWISE = frozenset(
    """abs acos acosh add add_any and asin asinh atan atan2 atanh cbrt ceil clamp conj convert_element_type
    copy copy_p cos cosh digamma div eq erf erf_inv erfc exp exp2 expm1 floor ge gt imag integer_pow
    is_finite le lgamma log log1p logistic lt max min mul ne neg nextafter not or population_count
    pow real reduce_precision rem round rsqrt select_n shift_left shift_right_arithmetic
    shift_right_logical sign sin sinh sqrt square stop_gradient sub tan tanh xor""".split()
)

# primitives whose axis parameters refer to the per-job axes and stay valid with the batch last
_SAME_PARAMS = frozenset(
    """reduce_sum reduce_max reduce_min reduce_prod reduce_and reduce_or reduce_xor argmax argmin
    cumsum cumprod cummax cummin cumlogsumexp squeeze split stack concatenate optimization_barrier""".split()
)


class _Interpreter:
    def __init__(self, size: int, axis_name, counter: collections.Counter | None = None):
        self.size = size
        self.axis_name = axis_name
        self.counter = counter

    # values: (array, batched); a batched array has the batch axis last

    def batched(self, v, b):
        if b:
            return v
        v = jnp.asarray(v)
        return lax.broadcast_in_dim(v, (*v.shape, self.size), tuple(range(v.ndim)))

    def run(self, closed, args: Sequence):
        return self.eval(closed.jaxpr, [(c, False) for c in closed.consts], args)

    def eval(self, jaxpr, consts, args):
        env: dict = {}

        def read(v):
            if isinstance(v, jcore.Literal):
                return v.val, False
            return env[v]

        for var, val in zip(jaxpr.constvars, consts, strict=True):
            env[var] = val
        for var, val in zip(jaxpr.invars, args, strict=True):
            env[var] = val
        for eqn in jaxpr.eqns:
            ins = [read(v) for v in eqn.invars]
            outs = self.apply(eqn, ins)
            if not eqn.primitive.multiple_results:
                outs = [outs]
            for var, out in zip(eqn.outvars, outs, strict=True):
                got = jnp.shape(out[0])[:-1] if out[1] else jnp.shape(out[0])
                dtype = jnp.result_type(out[0])
                if got != var.aval.shape or dtype != var.aval.dtype:  # a wrong rule: fail, never guess
                    raise AssertionError(
                        f"vmap_last: {eqn.primitive} gave {dtype}{list(got)}, "
                        f"expected {var.aval.dtype}{list(var.aval.shape)}"
                    )
                if not isinstance(var, jcore.DropVar):
                    env[var] = out
        return [read(v) for v in jaxpr.outvars]

    def apply(self, eqn, ins):
        prim, params = eqn.primitive, eqn.params
        name = prim.name
        if not any(b for _, b in ins) and name not in ("psum",) and not _has_subjaxpr(params):
            out = prim.bind(*[v for v, _ in ins], **params)
            return [(o, False) for o in out] if prim.multiple_results else (out, False)
        rule = getattr(self, "_p_" + name, None)
        if rule is not None:
            return rule(prim, ins, **params)
        if name in _ELEMENTWISE:
            return self._elementwise(prim, ins, params)
        if name in _SAME_PARAMS:
            vals = [self.batched(v, b) for v, b in ins]
            out = prim.bind(*vals, **params)
            return [(o, True) for o in out] if prim.multiple_results else (out, True)
        return self._fallback(prim, ins, params)

    # --- generic ---------------------------------------------------------------------------

    def _fallback(self, prim, ins, params):
        """``jax.vmap``'s own rule for this primitive, batch axis moved to the front and back."""
        if self.counter is not None:
            self.counter[prim.name] += 1
        vals = [v for v, _ in ins]
        axes = tuple(-1 if b else None for _, b in ins)
        fn = jax.vmap(
            lambda *a: prim.bind(*a, **params),
            in_axes=axes,
            out_axes=-1,
            axis_size=self.size,
            axis_name=self.axis_name,
        )
        out = fn(*vals)
        return [(o, True) for o in out] if prim.multiple_results else (out, True)

    def _elementwise(self, prim, ins, params):
        shapes = [jnp.shape(v)[:-1] if b else jnp.shape(v) for v, b in ins]
        full = tuple(np.broadcast_shapes(*shapes))  # jaxprs broadcast scalars and size-1 axes
        vals = []
        for (v, b), s in zip(ins, shapes, strict=True):
            lead = tuple(range(len(full) - len(s), len(full)))
            if b:
                if s != full:
                    v = lax.broadcast_in_dim(v, (*full, self.size), (*lead, len(full)))
            else:  # shared by all jobs (scalars too: select_n and clamp want equal shapes)
                v = lax.broadcast_in_dim(v, (*full, self.size), lead)
            vals.append(v)
        return prim.bind(*vals, **params), True

    # --- shapes ----------------------------------------------------------------------------

    def _p_broadcast_in_dim(self, prim, ins, shape, broadcast_dimensions, sharding=None, **rest):
        (v, _), *dyn = ins
        if dyn:
            return self._fallback(
                prim,
                ins,
                dict(shape=shape, broadcast_dimensions=broadcast_dimensions, sharding=sharding, **rest),
            )
        return lax.broadcast_in_dim(v, (*shape, self.size), (*broadcast_dimensions, len(shape))), True

    def _p_reshape(self, prim, ins, new_sizes, dimensions=None, **rest):
        (v, _), *dyn = ins
        if dimensions is not None or dyn:
            return self._fallback(prim, ins, dict(new_sizes=new_sizes, dimensions=dimensions, **rest))
        return lax.reshape(v, (*new_sizes, self.size)), True

    def _p_transpose(self, prim, ins, permutation):
        (v, _) = ins[0]
        return lax.transpose(v, (*permutation, len(permutation))), True

    def _p_slice(self, prim, ins, start_indices, limit_indices, strides):
        (v, _) = ins[0]
        strides = None if strides is None else (*strides, 1)
        return lax.slice(v, (*start_indices, 0), (*limit_indices, self.size), strides), True

    def _p_dynamic_slice(self, prim, ins, slice_sizes):
        (v, _), *idx = ins
        if any(b for _, b in idx):
            return self._fallback(prim, ins, dict(slice_sizes=slice_sizes))
        zero = jnp.zeros((), jnp.result_type(idx[0][0]) if idx else jnp.int32)
        return prim.bind(v, *[i for i, _ in idx], zero, slice_sizes=(*slice_sizes, self.size)), True

    def _p_dynamic_update_slice(self, prim, ins, **params):
        (v, vb), (u, ub), *idx = ins
        if any(b for _, b in idx):
            return self._fallback(prim, ins, params)
        zero = jnp.zeros((), jnp.result_type(idx[0][0]) if idx else jnp.int32)
        v, u = self.batched(v, vb), self.batched(u, ub)
        return prim.bind(v, u, *[i for i, _ in idx], zero, **params), True

    def _p_pad(self, prim, ins, padding_config):
        (v, _), (pv, pb) = ins
        if pb:
            return self._fallback(prim, ins, dict(padding_config=padding_config))
        return lax.pad(v, pv, (*padding_config, (0, 0, 0))), True

    def _p_gather(self, prim, ins, dimension_numbers, slice_sizes, **params):
        (v, vb), (idx, ib) = ins
        if ib:
            return self._fallback(
                prim, ins, dict(dimension_numbers=dimension_numbers, slice_sizes=slice_sizes, **params)
            )
        d = dimension_numbers
        out_rank = (jnp.ndim(idx) - 1) + len(d.offset_dims)  # per job: the indices' batch dims + offsets
        dn = d._replace(offset_dims=(*d.offset_dims, out_rank))
        return prim.bind(v, idx, dimension_numbers=dn, slice_sizes=(*slice_sizes, self.size), **params), True

    def _p_scatter(self, prim, ins, dimension_numbers, **params):
        (v, vb), (idx, ib), (u, ub) = ins
        if ib:
            return self._fallback(prim, ins, dict(dimension_numbers=dimension_numbers, **params))
        v, u = self.batched(v, vb), self.batched(u, ub)
        d = dimension_numbers
        dn = d._replace(update_window_dims=(*d.update_window_dims, u.ndim - 1))
        return prim.bind(v, idx, u, dimension_numbers=dn, **params), True

    _p_scatter_add = _p_scatter

    # --- products --------------------------------------------------------------------------

    def _p_dot_general(self, prim, ins, dimension_numbers, preferred_element_type=None, **params):
        """A batched dot as a broadcast multiply and a sum over the contracted axes (fused by XLA)."""
        (x, xb), (y, yb) = ins
        (lc, rc), (lbd, rbd) = dimension_numbers
        xn, yn = jnp.ndim(x) - xb, jnp.ndim(y) - yb
        lfree = [d for d in range(xn) if d not in lc and d not in lbd]
        rfree = [d for d in range(yn) if d not in rc and d not in rbd]
        nb, nl, nr, nc = len(lbd), len(lfree), len(rfree), len(lc)
        xshape, yshape = jnp.shape(x), jnp.shape(y)
        shape = (
            *[xshape[d] for d in lbd],
            *[xshape[d] for d in lfree],
            *[yshape[d] for d in rfree],
            *[xshape[d] for d in lc],
            self.size,
        )
        rank = nb + nl + nr + nc
        batch_pos, l_pos = list(range(nb)), list(range(nb, nb + nl))
        r_pos, c_pos = list(range(nb + nl, nb + nl + nr)), list(range(nb + nl + nr, rank))
        dtype = preferred_element_type or jnp.result_type(x, y)

        def spread(v, vb, bd, free, c, free_pos):
            order = [*bd, *free, *c]
            dims = [*batch_pos, *free_pos, *c_pos]
            if vb:
                order.append(len(order))
                dims.append(rank)
            v = lax.transpose(v, tuple(order)) if order != sorted(order) else v
            return lax.broadcast_in_dim(v.astype(dtype), shape, tuple(dims))

        prod = spread(x, xb, lbd, lfree, lc, l_pos) * spread(y, yb, rbd, rfree, rc, r_pos)
        return (jnp.sum(prod, axis=tuple(c_pos), dtype=prod.dtype) if nc else prod), True

    # --- collectives -----------------------------------------------------------------------

    def _p_psum(self, prim, ins, axes, **params):
        if self.axis_name not in axes:
            return self._fallback(prim, ins, dict(axes=axes, **params))
        rest = tuple(a for a in axes if a != self.axis_name)
        outs = []
        for v, b in ins:
            v = jnp.asarray(v)
            s = jnp.sum(v, axis=-1, dtype=v.dtype) if b else v * jnp.asarray(self.size, v.dtype)
            if rest:
                s = jax.lax.psum(s, rest)
            outs.append((s, False))
        return outs if prim.multiple_results else outs[0]

    # --- control flow ----------------------------------------------------------------------

    def _call(self, closed, ins):
        return self.eval(closed.jaxpr, [(c, False) for c in closed.consts], ins)

    def _p_jit(self, prim, ins, jaxpr, **params):
        return self._call(jaxpr, ins)

    _p_pjit = _p_jit

    def _p_closed_call(self, prim, ins, call_jaxpr, **params):
        return self._call(call_jaxpr, ins)

    def _p_custom_jvp_call(self, prim, ins, call_jaxpr, num_consts=0, **params):
        return self._call(call_jaxpr, ins)

    def _p_custom_vjp_call(self, prim, ins, call_jaxpr=None, fun_jaxpr=None, **params):
        return self._call(call_jaxpr if call_jaxpr is not None else fun_jaxpr, ins)

    _p_custom_vjp_call_jaxpr = _p_custom_vjp_call

    def _p_cond(self, prim, ins, branches, **params):
        (index, ib), *ops = ins
        if ib:  # every branch, then a select per job
            outs = [self._call(br, ops) for br in branches]
            res = []
            for k in range(len(outs[0])):
                cases = [self.batched(*o[k]) for o in outs]
                if len(cases) == 1:
                    res.append((cases[0], True))
                    continue
                shape = cases[0].shape
                sel = lax.broadcast_in_dim(index, shape, (len(shape) - 1,))
                res.append((lax.select_n(sel, *cases), True))
            return res
        flags = [b for _, b in ops]

        def branch(br):
            def run(*vals):
                return [self.batched(v, b) for v, b in self._call(br, list(zip(vals, flags, strict=True)))]

            return run

        out = lax.switch(index, [branch(br) for br in branches], *[v for v, _ in ops])
        return [(o, True) for o in out]

    def _p_scan(self, prim, ins, jaxpr, num_consts, num_carry, length, reverse, unroll, **params):
        consts, carry, xs = (
            ins[:num_consts],
            ins[num_consts : num_consts + num_carry],
            ins[num_consts + num_carry :],
        )
        cflags = self._carry_flags(jaxpr, consts, [b for _, b in carry], [b for _, b in xs])
        init = [self.batched(v, b) if f else v for (v, b), f in zip(carry, cflags, strict=True)]
        xflags = [b for _, b in xs]

        def body(c, x):
            outs = self._call(jaxpr, [*consts, *zip(c, cflags, strict=True), *zip(x, xflags, strict=True)])
            new = [self.batched(v, b) if f else v for (v, b), f in zip(outs[:num_carry], cflags, strict=True)]
            return new, [self.batched(v, b) for v, b in outs[num_carry:]]

        c, ys = lax.scan(body, init, [v for v, _ in xs], length=length, reverse=reverse, unroll=unroll)
        return [*zip(c, cflags, strict=True), *[(y, True) for y in ys]]

    def _out_flags(self, closed, fixed, flags) -> list[bool]:
        """Which outputs of ``closed`` come out batched, for leading inputs ``fixed`` (value, batched)
        and the rest batched as ``flags`` (traced abstractly, nothing computed)."""
        found: list[bool] = []

        def probe(*vals):
            outs = self._call(closed, [*fixed, *zip(vals, flags, strict=True)])
            found[:] = [b for _, b in outs]
            return [v for v, _ in outs]

        rest = closed.jaxpr.invars[len(fixed) :]
        avals = [
            jax.ShapeDtypeStruct(v.aval.shape + ((self.size,) if f else ()), v.aval.dtype)
            for v, f in zip(rest, flags, strict=True)
        ]
        jax.eval_shape(probe, *avals)
        return found

    def _carry_flags(self, closed, consts, carry_flags, x_flags) -> list[bool]:
        """Fixed point of 'batched' over a loop body: a carry is batched once anything feeding it is."""
        flags = list(carry_flags)
        while True:
            out = self._out_flags(closed, consts, [*flags, *x_flags])[: len(flags)]
            new = [f or o for f, o in zip(flags, out, strict=True)]
            if new == flags:
                return flags
            flags = new

    def _p_while(self, prim, ins, cond_jaxpr, body_jaxpr, cond_nconsts, body_nconsts):
        cconsts, bconsts = ins[:cond_nconsts], ins[cond_nconsts : cond_nconsts + body_nconsts]
        carry = ins[cond_nconsts + body_nconsts :]
        flags = self._carry_flags(body_jaxpr, bconsts, [b for _, b in carry], [])
        init = [self.batched(v, b) if f else v for (v, b), f in zip(carry, flags, strict=True)]
        if self._out_flags(cond_jaxpr, cconsts, flags)[0]:  # jobs stop at different times
            params = dict(
                cond_jaxpr=cond_jaxpr,
                body_jaxpr=body_jaxpr,
                cond_nconsts=cond_nconsts,
                body_nconsts=body_nconsts,
            )
            return self._fallback(prim, ins, params)

        def cond(c):
            return self._call(cond_jaxpr, [*cconsts, *zip(c, flags, strict=True)])[0][0]

        def body(c):
            outs = self._call(body_jaxpr, [*bconsts, *zip(c, flags, strict=True)])
            return [self.batched(v, b) if f else v for (v, b), f in zip(outs, flags, strict=True)]

        out = lax.while_loop(cond, body, init)
        return list(zip(out, flags, strict=True))


def _has_subjaxpr(params) -> bool:
    return any(isinstance(p, jcore.ClosedJaxpr | jcore.Jaxpr) for p in params.values()) or any(
        isinstance(p, tuple) and p and isinstance(p[0], jcore.ClosedJaxpr | jcore.Jaxpr)
        for p in params.values()
    )


class AbstractBatching(eqx.Module):
    """How a per-job function is mapped over jobs whose axis is the *last* of every batched leaf."""

    @abc.abstractmethod
    def map_last(self, fun: Callable, size: int, in_batched, axis_name: str | None = None) -> Callable:
        """``fun`` mapped over a last batch axis of ``size`` (see :func:`vmap_last` for the arguments)."""


class LanesBatching(AbstractBatching):
    """The batch-last interpreter (:func:`vmap_last`): every op runs along the jobs; the fastest on
    CPU for the filters' small arrays (``armtrack bench --what many``)."""

    def map_last(self, fun, size, in_batched, axis_name=None):
        return vmap_last(fun, size, in_batched, axis_name)


class VmapBatching(AbstractBatching):
    """``jax.vmap`` with the batch axis last (XLA's own batching rules)."""

    def map_last(self, fun, size, in_batched, axis_name=None):
        def mapped(*args):
            return _mapped(fun, size, in_batched, axis_name, args, False)

        return mapped
