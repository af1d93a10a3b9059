"""Stored programs: compiled fusion programs kept on disk under a key of armtrack's own, and loaded by
later processes without tracing or lowering.

JAX's persistent compilation cache (``estimator.app.runtime.enable_compilation_cache``) is keyed on
the *lowered* program, so every process still traces and lowers each program before it can look
it up: measured on the 2-core machine, that was 3 of the 5 s of a warm ``replay --mode ekf`` of a
30 s session. A function decorated with :func:`stored_jit` is, when a folder is set
(:func:`use_folder`; the command line sets ``CACHE/programs`` with the compilation cache), looked up
by a key computed from its arguments before anything is traced:

- the function's module and name, and a digest of the source of the packages ``estimator``,
  ``models`` and ``sensors`` (a change anywhere in them starts a new set of programs);
- the versions of jax, jaxlib, equinox, lineax, optimistix and numpy, the backend's platform,
  its version and the device kind, ``XLA_FLAGS`` and the JAX settings that change programs
  (``jax.config``, less the cache, logging and debugging ones);
- the arguments' tree structure with every static value in it (the settings of the models, the
  filters and the mode, which equinox keeps in the tree's node data, by their exact ``repr``), and
  each array argument's shape, dtype, weak type and placement (a JAX array's sharding).

A static value whose ``repr`` cannot identify it (an object printed with its address, such as a
function or a closure, or an abbreviated array) makes the call unstorable: it runs through ordinary
``jit`` and nothing is stored, so a program can be stale only if its key's ``repr`` of a setting
hides a difference. Calls made while tracing (under ``vmap`` or inside another ``jit``) also run
through ``jit``. A stored program is the executable XLA compiled
(``jax.experimental.serialize_executable``), written atomically; one that cannot be read is
compiled again and replaced. The folder keeps at most ``max_bytes`` (the command line passes
``ARMTRACK_CACHE_MAX_MB``, default 2048 MB), the least recently used programs going first.

``tests/estimator/core/test_stored.py`` changes each kind of key material in turn and checks that
the key changes, checks every setting of the filter modes for a changed key or changed array
inputs, and checks that loaded programs give the estimates of a fresh compile.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import re
import sys
from pathlib import Path

__all__ = [
    "stored_jit",
    "is_traced",
    "use_folder",
    "folder",
    "program_key",
    "usage",
    "clear",
    "forget",
    "STATS",
]

_STATE: dict = {"folder": None, "max_bytes": 2048 * 2**20}
STATS = {"loaded": 0, "compiled": 0, "unstorable": 0, "traced": 0}  # calls of this process
_SUFFIX = ".program"
_UNSTABLE = re.compile(r" at 0x[0-9a-fA-F]+|\.\.\.")  # an address, or an abbreviation
_PACKAGES = ("estimator", "models", "sensors")
_LOADED: list = []  # every stored function's programs held by this process (forget)
_CONFIG_SKIP = ("cache", "log", "traceback", "debug", "profil", "explain", "dir", "timer", "raise")


def is_traced(tree) -> bool:
    """Whether any leaf of ``tree`` is a tracer (the caller is being traced by ``jit``, ``vmap``,
    ...): host-side shortcuts such as padding on the host, or a stored program, do not apply then."""
    import jax

    return any(isinstance(a, jax.core.Tracer) for a in jax.tree_util.tree_leaves(tree))


def use_folder(path: str | os.PathLike | None, max_bytes: int = 2048 * 2**20) -> Path | None:
    """Store programs in ``path``, keeping at most ``max_bytes`` there (None: no stored programs,
    every call runs through ``jit``)."""
    _STATE["folder"] = None if path is None else Path(path).expanduser()
    _STATE["max_bytes"] = int(max_bytes)
    return _STATE["folder"]


def folder() -> Path | None:
    return _STATE["folder"]


def forget() -> None:
    """Drop the programs this process has loaded or compiled (as ``jax.clear_caches`` does for
    JAX's: they hold memory maps); later calls load them again."""
    for programs in _LOADED:
        programs.clear()


def _files(path: Path | None) -> list[Path]:
    if path is None or not path.is_dir():
        return []
    return [f for f in path.iterdir() if f.is_file() and f.name.endswith(_SUFFIX)]


def usage(path: str | os.PathLike | None = None) -> tuple[int, int]:
    """``(programs, bytes)`` stored in ``path`` (default: the folder in use)."""
    files = _files(Path(path) if path is not None else folder())
    return len(files), sum(f.stat().st_size for f in files)


def clear(path: str | os.PathLike | None = None) -> int:
    """Delete the stored programs (only those); returns the bytes freed."""
    freed = 0
    for f in _files(Path(path) if path is not None else folder()):
        freed += f.stat().st_size
        f.unlink(missing_ok=True)
    return freed


@functools.cache
def _source_digest() -> str:
    """A digest of every ``.py`` file of the packages the programs are built from."""
    h = hashlib.sha256()
    for name in _PACKAGES:
        module = sys.modules.get(name) or __import__(name)
        root = Path(module.__file__).parent
        for f in sorted(root.rglob("*.py")):
            h.update(str(f.relative_to(root.parent)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def _version(name: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "-"


@functools.cache
def _fixed_environment() -> str:
    """The part of the key that cannot change within a process: versions and the device."""
    import jax

    device = jax.devices()[0]
    parts = [f"{n}={_version(n)}" for n in ("jax", "jaxlib", "equinox", "lineax", "optimistix", "numpy")]
    parts += [device.platform, device.client.platform_version, device.device_kind]
    return "|".join(parts)


def _environment() -> str:
    """Versions, device, ``XLA_FLAGS`` and the JAX settings that change programs."""
    import jax

    config = {k: v for k, v in jax.config.values.items() if not any(s in k.lower() for s in _CONFIG_SKIP)}
    return "|".join(
        [
            _source_digest(),
            _fixed_environment(),
            os.environ.get("XLA_FLAGS", ""),
            repr(sorted(config.items())),
        ]
    )


def _describe(treedef) -> str:
    """A tree structure written out with each node's type (module and qualified name) and its
    static data's ``repr``."""
    data = treedef.node_data()
    if data is None:  # a leaf
        return "*"
    kind, aux = data
    children = ",".join(_describe(c) for c in treedef.children())
    return f"{kind.__module__}.{kind.__qualname__}[{aux!r}]({children})"


def _is_dynamic(semantics: str):
    import equinox as eqx
    import numpy as np

    if semantics == "filter":  # equinox's filter_jit: arrays are traced, everything else is static
        return eqx.is_array
    scalar = (bool, int, float, complex, np.generic)  # jax.jit: Python scalars are traced too
    return lambda x: eqx.is_array(x) or isinstance(x, scalar)


def _spec(x) -> str:
    import numpy as np

    # jax.jit traces Python scalars as weakly typed (NumPy's float64 is a float, but not weak)
    if isinstance(x, (bool, int, float, complex)) and not isinstance(x, np.generic):
        return f"py-{type(x).__name__}"
    weak = bool(getattr(x, "weak_type", False))
    # a JAX array's placement where it is not the default device's (a NumPy array goes there): a
    # program is compiled for its inputs' devices
    sharding = getattr(x, "sharding", None)
    place = "" if sharding is None or sharding.device_set == {_default_device()} else str(sharding)
    return f"{tuple(np.shape(x))}:{np.dtype(x.dtype)}:{weak}:{place}"


@functools.cache
def _default_device():
    import jax

    return jax.devices()[0]


def program_key(name: str, leaves, treedef, dynamic: list[bool]) -> str | None:
    """The stored program's key for a call (None: the call cannot be stored, see the module's
    notes)."""
    import numpy as np

    # numpy prints floats to 8 digits and abbreviates long arrays; written out exactly here (a
    # static array or number in a setting's repr: two settings 1e-10 apart are two programs)
    with np.printoptions(threshold=sys.maxsize, floatmode="unique"):
        statics = [repr(x) for x, d in zip(leaves, dynamic, strict=True) if not d]
        tree = _describe(treedef)
    if any(_UNSTABLE.search(s) for s in [tree, *statics]):
        return None
    specs = [_spec(x) for x, d in zip(leaves, dynamic, strict=True) if d]
    text = "\n".join([name, _environment(), tree, repr(statics), repr(specs)])
    return hashlib.sha256(text.encode()).hexdigest()


@functools.cache
def _prepare_backend() -> None:
    """Load the LAPACK kernels a stored program calls. JAX registers them with XLA:CPU when it
    first lowers a linear-algebra operation (a Cholesky factor, an LU solve); a process that only
    loads stored programs lowers none, and a program calling an unregistered kernel crashes the
    process (measured: the UKF's filter, whose sigma points take a Cholesky factor). So one
    Cholesky factor is lowered (not compiled), which registers them all. Only for programs that
    call one: it imports scipy.linalg (0.13 s)."""
    import jax
    import jax.numpy as jnp

    if jax.devices()[0].platform == "cpu":
        jax.jit(jnp.linalg.cholesky).lower(jax.ShapeDtypeStruct((2, 2), jnp.float32))  # nothing runs


class _Stored:
    def __init__(self, fn, semantics: str):
        import equinox as eqx
        import jax

        self._fn = fn
        self._semantics = semantics
        self._jit = eqx.filter_jit(fn) if semantics == "filter" else jax.jit(fn)
        self._name = f"{fn.__module__}.{fn.__qualname__}"
        self._programs: dict[str, tuple] = {}  # key -> (compiled, static outputs)
        _LOADED.append(self._programs)
        functools.update_wrapper(self, fn)

    def __call__(self, *args, **kwargs):
        import jax

        path = folder()
        if path is None:
            return self._jit(*args, **kwargs)
        leaves, treedef = jax.tree_util.tree_flatten((args, kwargs))
        if is_traced(leaves):
            STATS["traced"] += 1
            return self._jit(*args, **kwargs)
        is_dynamic = _is_dynamic(self._semantics)
        dynamic = [bool(is_dynamic(x)) for x in leaves]
        key = program_key(self._name, leaves, treedef, dynamic)
        if key is None:
            STATS["unstorable"] += 1
            return self._jit(*args, **kwargs)
        arrays = [x for x, d in zip(leaves, dynamic, strict=True) if d]
        program = self._programs.get(key) or self._load(path, key)
        if program is None:
            program = self._compile(path, key, leaves, treedef, dynamic, arrays)
        compiled, static_out = program
        out = compiled(*arrays)
        if self._semantics == "jit":  # every output is an array
            return out
        import equinox as eqx

        return eqx.combine(out, static_out)

    def _file(self, path: Path, key: str) -> Path:
        return path / f"{self._fn.__qualname__.replace('.', '-')}-{key[:40]}{_SUFFIX}"

    def _load(self, path: Path, key: str):
        import jax
        from jax.experimental.serialize_executable import deserialize_and_load

        file = self._file(path, key)
        try:
            with open(file, "rb") as handle:
                stored_key, payload, in_tree, template, static_out, lapack = pickle.load(handle)
            if stored_key != key:
                return None
            if lapack:
                _prepare_backend()
            compiled = deserialize_and_load(payload, in_tree, jax.tree_util.tree_structure(template))
        except FileNotFoundError:
            return None
        except Exception:  # unreadable (a torn write, another jaxlib's format): compile again
            return None
        os.utime(file)  # the least recently used go first
        STATS["loaded"] += 1
        self._programs[key] = (compiled, static_out)
        return self._programs[key]

    def _compile(self, path: Path, key: str, leaves, treedef, dynamic, arrays):
        import equinox as eqx
        import jax
        import numpy as np
        from jax.experimental.serialize_executable import serialize

        held = {}

        def flat(*values):
            it = iter(values)
            full = [next(it) if d else x for x, d in zip(leaves, dynamic, strict=True)]
            args, kwargs = jax.tree_util.tree_unflatten(treedef, full)
            out = self._fn(*args, **kwargs)
            if self._semantics == "filter":
                out, held["static"] = eqx.partition(out, eqx.is_array)
            else:
                held["static"] = None
            return out

        flat.__name__, flat.__qualname__ = self._fn.__name__, self._fn.__qualname__  # JAX's logs
        compiled, fresh = _compile_fresh(jax.jit(flat).lower(*arrays))
        static_out = held["static"]
        STATS["compiled"] += 1
        self._programs[key] = (compiled, static_out)
        if not fresh:
            return self._programs[key]
        try:
            payload, in_tree, out_tree = serialize(compiled)
            # The output's structure is stored as a pytree of placeholders: a pickled tree structure
            # loses equinox's sentinels (its node data compares by identity), a pickled module
            # does not.
            template = out_tree.unflatten([np.int8(0)] * out_tree.num_leaves)
            lapack = "lapack" in compiled.as_text()  # calls a LAPACK kernel (_prepare_backend)
            blob = pickle.dumps((key, payload, in_tree, template, static_out, lapack))
        except Exception:  # e.g. a program with closed-over constants: used, not stored
            return self._programs[key]
        _write(self._file(path, key), blob)
        return self._programs[key]


_HITS = {"n": 0, "listening": False}


def _count_hits(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _HITS["n"] += 1


def _compile_fresh(lowered):
    """Compile ``lowered`` with XLA, not from JAX's persistent cache; returns ``(compiled, fresh)``.

    An executable XLA:CPU loaded from JAX's cache serializes without part of its code (measured
    with jax 0.10.2: a stored geometric pass compiled from a cache hit failed in the next process
    with "Function multiply_bitcast_fusion not found"), so only fresh compilations are stored.
    The cache is turned off for this compilation (``jax_enable_compilation_cache``, with the
    cache's state reset around it by ``jax.experimental.compilation_cache``'s ``reset_cache``:
    JAX decides once per process whether it uses the cache); ``fresh`` is False where a cache hit
    happened anyway (another thread compiling meanwhile), and then the program is used but not
    stored. ``tests/estimator/app/test_startup.py`` runs a process whose JAX cache holds the
    programs already, and a third that loads what it stored."""
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    if not _HITS["listening"]:
        jax.monitoring.register_event_listener(_count_hits)
        _HITS["listening"] = True
    before = _HITS["n"]
    if jax.config.jax_compilation_cache_dir is None or not jax.config.jax_enable_compilation_cache:
        return lowered.compile(), _HITS["n"] == before
    compilation_cache.reset_cache()
    jax.config.update("jax_enable_compilation_cache", False)
    try:
        compiled = lowered.compile()
    finally:
        jax.config.update("jax_enable_compilation_cache", True)
        compilation_cache.reset_cache()  # the next compilation opens the cache again
    return compiled, _HITS["n"] == before


def _write(file: Path, blob: bytes) -> None:
    """Write ``blob`` atomically (a reader sees the old file or the whole new one), then keep the
    folder within its size limit."""
    file.parent.mkdir(parents=True, exist_ok=True)
    tmp = file.with_name(f".{file.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(blob)
        os.replace(tmp, file)
    except OSError:  # a full or read-only disk: the program is used, not stored
        tmp.unlink(missing_ok=True)
        return
    _evict(file.parent)


def _evict(path: Path) -> None:
    files = sorted(_files(path), key=lambda f: f.stat().st_mtime)
    total = sum(f.stat().st_size for f in files)
    limit = _STATE["max_bytes"]
    while files and total > limit:
        f = files.pop(0)
        total -= f.stat().st_size
        f.unlink(missing_ok=True)


def stored_jit(fn=None, *, semantics: str = "filter"):
    """``jit`` whose compiled programs are stored under a key of armtrack's own (the module's
    notes). ``semantics="filter"``: like ``equinox.filter_jit`` (arrays traced, every other leaf
    static); ``"jit"``: like ``jax.jit`` (arrays and Python scalars traced)."""
    if semantics not in ("filter", "jit"):
        raise ValueError(f"semantics: 'filter' or 'jit', not {semantics!r}")
    if fn is None:
        return functools.partial(stored_jit, semantics=semantics)
    return _Stored(fn, semantics)
