"""State spaces as products of named blocks: an SO(3) block and named Euclidean blocks.

A state is a dict ``{block name: value}`` (a pytree). A :class:`StateSpace` lists its blocks in
order; the tangent vector is the blocks' tangents concatenated in that order, so
``boxplus(x, δ)``, ``boxminus(x1, x0)``, the covariance layout and ``Q`` all follow from the blocks.
Filters, smoothers and solvers move states only through ``boxplus``/``boxminus``/``constrain``;
process and measurement models address blocks by name (``x["flexion"]``, ``space.index("flexion")``),
so a new block (a shoulder position, a sensor bias) touches no filter.

The arm (:func:`arm_space`, tangent dimension 8, or 9 with the heading bias)::

    orientation        upper-arm orientation R_SM (3x3)   tangent: body-frame rotation vector (rad)
    flexion            elbow flexion α (rad)              1
    angular_velocity   body angular velocity ω (rad/s)    3
    flexion_rate       α̇ (rad/s)                          1
    heading_bias       IMU heading bias b (rad)           1, optional
    forearm_deviation  forearm out of the flexion plane β 1, optional (rad; see models.arm)

No Euler angles anywhere in the state: the arm hanging down (pitch 90°) is an ordinary point.
"""

import abc
import math

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from . import so3

__all__ = [
    "AbstractBlock",
    "SO3Block",
    "VectorBlock",
    "AbstractConstraint",
    "BoxLimits",
    "AbstractStateSpace",
    "StateSpace",
    "EuclideanSpace",
    "arm_space",
    "ORIENTATION",
    "FLEXION",
    "ANGULAR_VELOCITY",
    "FLEXION_RATE",
    "HEADING_BIAS",
    "SHOULDER_POSITION",
    "SHOULDER_VELOCITY",
    "SHOULDER_ACCELERATION",
    "SHOULDER_ACCELERATION_BIAS",
    "FOREARM_DEVIATION",
]

ORIENTATION = "orientation"
FLEXION = "flexion"
ANGULAR_VELOCITY = "angular_velocity"
FLEXION_RATE = "flexion_rate"
HEADING_BIAS = "heading_bias"
SHOULDER_POSITION = "shoulder_position"  # free-shoulder extensions: the joint centre in S (m)
SHOULDER_VELOCITY = "shoulder_velocity"  # its velocity in S (m/s)
SHOULDER_ACCELERATION = "shoulder_acceleration"  # its acceleration in S (m/s²)
# what the accelerometer at the joint reads beyond it, in S (m/s²): a tilt error times g, the sensor's bias
SHOULDER_ACCELERATION_BIAS = "shoulder_acceleration_bias"
FOREARM_DEVIATION = "forearm_deviation"  # the forearm's angle out of the sensor's flexion plane (rad)
# The largest forearm deviation a real arm shows (rad): a carrying angle and the strap's roll about
# the humerus, 32.7 deg at most on the shared real arms' tuning subjects (24.0 on the validation
# subjects; examples/simulator_traits.py's frame). The state's deviation is held within it.
DEVIATION_LIMIT = math.radians(35.0)


class AbstractBlock(eqx.Module):
    """One named block of a state: its value's shape, tangent dimension and ⊞/⊟."""

    name: eqx.AbstractVar[str]

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """Tangent dimension."""

    @abc.abstractmethod
    def boxplus(self, value, delta: Float[Array, " d"]):
        """``value ⊞ delta``."""

    @abc.abstractmethod
    def boxminus(self, a, b) -> Float[Array, " d"]:
        """``a ⊟ b`` (tangent at ``b``)."""

    @abc.abstractmethod
    def identity(self, dtype):
        """The block's origin (identity rotation, zero vector)."""

    @abc.abstractmethod
    def to_vector(self, value) -> Float[Array, " d"]:
        """Plain-vector coordinates (rotation vector for SO(3)): for libraries without manifolds."""

    @abc.abstractmethod
    def from_vector(self, vec: Float[Array, " d"]):
        """Inverse of :meth:`to_vector`."""


class SO3Block(AbstractBlock):
    """A rotation matrix; tangent: the body-frame rotation vector, ``R ⊞ δ = R Exp(δ)``."""

    name: str = eqx.field(static=True)

    @property
    def dim(self) -> int:
        return 3

    def boxplus(self, value, delta):
        return so3.boxplus(value, delta)

    def boxminus(self, a, b):
        return so3.boxminus(a, b)

    def identity(self, dtype):
        return jnp.eye(3, dtype=dtype)

    def to_vector(self, value):
        return so3.log(value)

    def from_vector(self, vec):
        return so3.exp(vec)


class VectorBlock(AbstractBlock):
    """A Euclidean block: a scalar (``size=None``, value shape ``()``) or a vector of ``size``."""

    name: str = eqx.field(static=True)
    size: int | None = eqx.field(static=True, default=None)

    @property
    def dim(self) -> int:
        return 1 if self.size is None else self.size

    def boxplus(self, value, delta):
        return value + (delta[0] if self.size is None else delta)

    def boxminus(self, a, b):
        d = a - b
        return d[None] if self.size is None else d

    def identity(self, dtype):
        return jnp.zeros(() if self.size is None else (self.size,), dtype)

    def to_vector(self, value):
        return jnp.reshape(value, (self.dim,))

    def from_vector(self, vec):
        return vec[0] if self.size is None else vec


class AbstractConstraint(eqx.Module):
    """A constraint on the state: ``project`` (the filters' estimate projection) and ``penalty``
    (a residual, zero where the constraint holds, for least-squares solvers)."""

    @abc.abstractmethod
    def project(self, x: dict) -> dict:
        """The nearest state that satisfies the constraint."""

    @abc.abstractmethod
    def penalty(self, x: dict) -> Float[Array, " p"]:
        """Hinge residual of the violation, in units of ``scale`` (zero inside)."""


class BoxLimits(AbstractConstraint):
    """``lower <= x[block] <= upper`` for a scalar block (the elbow-flexion limits, rad).

    Projection clips the value; when it is active, a rate (``rate_block``) pointing further out of
    the range is zeroed as well. The covariance is left as it is. ``penalty`` is
    ``max(0, x - upper, lower - x) / scale``: a violation of ``scale`` costs one standard deviation.
    """

    lower: Float[ArrayLike, ""]
    upper: Float[ArrayLike, ""]
    block: str = eqx.field(static=True, default=FLEXION)
    rate_block: str | None = eqx.field(static=True, default=FLEXION_RATE)
    scale: float = eqx.field(static=True, default=1e-3)

    def _bounds(self, a):
        return jnp.asarray(self.lower, a.dtype), jnp.asarray(self.upper, a.dtype)

    def project(self, x):
        a = x[self.block]
        lo, hi = self._bounds(a)
        out = dict(x)
        out[self.block] = jnp.clip(a, lo, hi)
        if self.rate_block is not None and self.rate_block in x:
            rate = x[self.rate_block]
            out[self.rate_block] = jnp.where(((a <= lo) & (rate < 0)) | ((a >= hi) & (rate > 0)), 0.0, rate)
        return out

    def penalty(self, x):
        a = x[self.block]
        lo, hi = self._bounds(a)
        return jnp.reshape((jnp.maximum(a - hi, 0.0) + jnp.maximum(lo - a, 0.0)) / self.scale, (1,))


class AbstractStateSpace(eqx.Module):
    """What filters, smoothers and solvers use of a state space."""

    @property
    @abc.abstractmethod
    def dim(self) -> int:
        """Tangent dimension."""

    @abc.abstractmethod
    def boxplus(self, x, delta):
        """``x ⊞ δ``."""

    @abc.abstractmethod
    def boxminus(self, x1, x0):
        """``x1 ⊟ x0``, a tangent vector at ``x0``."""

    @abc.abstractmethod
    def constrain(self, x):
        """The constraints' projection of ``x``."""

    @abc.abstractmethod
    def penalty(self, x):
        """The constraints' hinge residuals (empty without constraints)."""

    @abc.abstractmethod
    def to_vector(self, x):
        """Plain-vector coordinates (for libraries without manifolds, such as filterpy)."""

    @abc.abstractmethod
    def from_vector(self, vec):
        """Inverse of :meth:`to_vector`."""


class EuclideanSpace(AbstractStateSpace):
    """R^n with plain-array states and ordinary addition: for linear-Gaussian reductions and
    filterpy cross-checks."""

    n: int = eqx.field(static=True)

    @property
    def dim(self) -> int:
        return self.n

    def boxplus(self, x, delta):
        return x + delta

    def boxminus(self, x1, x0):
        return x1 - x0

    def constrain(self, x):
        return x

    def penalty(self, x):
        return jnp.zeros((0,), x.dtype)

    def to_vector(self, x):
        return x

    def from_vector(self, vec):
        return vec


class StateSpace(AbstractStateSpace):
    """The product of ``blocks`` (in tangent order), with ``constraints`` applied by ``constrain``."""

    blocks: tuple[AbstractBlock, ...]
    constraints: tuple[AbstractConstraint, ...] = ()

    def __check_init__(self):
        names = [b.name for b in self.blocks]
        if len(set(names)) != len(names):
            raise ValueError(f"state blocks must have distinct names, got {names}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(b.name for b in self.blocks)

    @property
    def dim(self) -> int:
        return sum(b.dim for b in self.blocks)

    def __contains__(self, name: str) -> bool:
        return name in self.names

    def block(self, name: str) -> AbstractBlock:
        for b in self.blocks:
            if b.name == name:
                return b
        raise KeyError(f"this state has no block {name!r}; it has {', '.join(self.names)}")

    def index(self, name: str) -> slice:
        """The block's slice of the tangent vector."""
        start = 0
        for b in self.blocks:
            if b.name == name:
                return slice(start, start + b.dim)
            start += b.dim
        raise KeyError(f"this state has no block {name!r}; it has {', '.join(self.names)}")

    def _split(self, delta):
        out, start = {}, 0
        for b in self.blocks:
            out[b.name] = delta[start : start + b.dim]
            start += b.dim
        return out

    def boxplus(self, x: dict, delta: Float[Array, " n"]) -> dict:
        parts = self._split(delta)
        return {b.name: b.boxplus(x[b.name], parts[b.name]) for b in self.blocks}

    def boxminus(self, x1: dict, x0: dict) -> Float[Array, " n"]:
        return jnp.concatenate([b.boxminus(x1[b.name], x0[b.name]) for b in self.blocks])

    def constrain(self, x: dict) -> dict:
        for c in self.constraints:
            x = c.project(x)
        return x

    def penalty(self, x: dict) -> Float[Array, " p"]:
        """All constraints' hinge residuals (empty without constraints)."""
        parts = [c.penalty(x) for c in self.constraints]
        if not parts:
            leaf = x[self.blocks[0].name]
            return jnp.zeros((0,), leaf.dtype)
        return jnp.concatenate(parts)

    def make(self, dtype=None, **values) -> dict:
        """A state from named values; blocks not given start at their identity (zero rates)."""
        unknown = sorted(set(values) - set(self.names))
        if unknown:
            raise KeyError(f"this state has no block {', '.join(unknown)}; it has {', '.join(self.names)}")
        if dtype is None:
            given = [jnp.asarray(v) for v in values.values()]
            dtype = jnp.result_type(*given) if given else jnp.zeros(()).dtype
        out = {}
        for b in self.blocks:
            ident = b.identity(dtype)
            out[b.name] = (
                ident
                if b.name not in values
                else jnp.broadcast_to(jnp.asarray(values[b.name], dtype), ident.shape)
            )
        return out

    def block_matrix(self, entries: dict, dtype) -> Float[Array, "n n"]:
        """An (n, n) matrix in the tangent layout from named blocks: ``entries[(a, b)]`` is the
        (dim a, dim b) block (a scalar for 1x1); ``(a, b)`` with ``a != b`` also sets ``(b, a)``
        to its transpose. Unlisted blocks are zero."""
        M = jnp.zeros((self.dim, self.dim), dtype)
        for (a, b), value in entries.items():
            ia, ib = self.index(a), self.index(b)
            blk = jnp.reshape(jnp.asarray(value, dtype), (ia.stop - ia.start, ib.stop - ib.start))
            M = M.at[ia, ib].set(blk)
            if a != b:
                M = M.at[ib, ia].set(blk.T)
        return M

    def diagonal(self, sigmas: dict, dtype) -> Float[Array, "n n"]:
        """Diagonal covariance from per-block standard deviations (a scalar or one per axis)."""
        entries = {}
        for name, s in sigmas.items():
            d = self.block(name).dim
            entries[(name, name)] = jnp.diag(jnp.broadcast_to(jnp.asarray(s, dtype), (d,)) ** 2)
        return self.block_matrix(entries, dtype)

    def to_vector(self, x: dict) -> Float[Array, " n"]:
        """Plain-vector coordinates of a state (rotation vectors for SO(3) blocks)."""
        return jnp.concatenate([b.to_vector(x[b.name]) for b in self.blocks])

    def from_vector(self, vec: Float[Array, " n"]) -> dict:
        parts = self._split(vec)
        return {b.name: b.from_vector(parts[b.name]) for b in self.blocks}


def arm_space(
    flexion_limits: tuple | None = (0.0, math.radians(149.75)),
    heading_bias: bool = False,
    extra_blocks: tuple[AbstractBlock, ...] = (),
    forearm_deviation: bool = False,
    free_shoulder: bool = False,
) -> StateSpace:
    """The 4-DOF arm's state (see the module docstring), flexion limits (rad) as a constraint;
    ``forearm_deviation`` adds the forearm's out-of-plane angle (a fifth degree of freedom that
    lets the wrist leave the sensor's flexion plane), held within ``DEVIATION_LIMIT``;
    ``free_shoulder`` adds the shoulder joint's position, velocity and acceleration in S (m, m/s,
    m/s²; ``models.arm.shoulder_of`` puts the arm on it); ``extra_blocks`` are appended (e.g.
    ``VectorBlock("shoulder_position", 3)``)."""
    blocks = [
        SO3Block(ORIENTATION),
        VectorBlock(FLEXION),
        VectorBlock(ANGULAR_VELOCITY, 3),
        VectorBlock(FLEXION_RATE),
    ]
    if heading_bias:
        blocks.append(VectorBlock(HEADING_BIAS))
    if forearm_deviation:
        blocks.append(VectorBlock(FOREARM_DEVIATION))
    if free_shoulder:
        blocks += [
            VectorBlock(SHOULDER_POSITION, 3),
            VectorBlock(SHOULDER_VELOCITY, 3),
            VectorBlock(SHOULDER_ACCELERATION, 3),
        ]
    constraints = () if flexion_limits is None else (BoxLimits(*flexion_limits),)
    if forearm_deviation:
        constraints += (
            BoxLimits(-DEVIATION_LIMIT, DEVIATION_LIMIT, block=FOREARM_DEVIATION, rate_block=None),
        )
    return StateSpace(tuple(blocks) + tuple(extra_blocks), constraints)
