"""Process-wide XLA settings for applications: :func:`configure_xla` (``estimator.configure``).

Importing the library changes no process-wide state. The ``armtrack`` command calls
:func:`configure_xla` in its entry point; a program that uses the library should call it once,
first, before its first JAX computation (XLA reads its flags once, when the backend starts; set
later, they have no effect and nothing can tell).

Two XLA:CPU defaults are turned off (each only if ``XLA_FLAGS`` does not set it already):

- ``--xla_cpu_multi_thread_eigen=false``. XLA:CPU's multi-threaded Eigen pool can wedge: a
  computation that never completes, with no CPU use, the process parked in ``block_until_ready``.
  It was seen here on the batch mode's solve inside longer processes (the test suite, the demo), and
  the same symptom, cured by the same flag, is reported for other JAX projects with large vmapped
  graphs. armtrack computes with small matrices, where that pool brings nothing measurable.
- ``--xla_cpu_experimental_ynn_fusion_type=`` (empty: no YNNPACK fusions; jaxlib >= 0.10). jaxlib
  0.10.2 hands small dots and reductions to YNNPACK, which (a) computes a vmapped 3x3 matrix-vector
  product followed by a sum wrongly under ``jit`` (a public report; reproduced here, and
  ``tests/estimator/app/test_runtime.py`` checks it stays right), and (b) runs the filters'
  batched 3x3 and 9x9 products slower than XLA's own kernels (measured in docs/guide/startup.md).

``ARMTRACK_KEEP_XLA_FLAGS=1`` leaves ``XLA_FLAGS`` alone.

**Persistent compilation cache.** A process compiles every filter, smoother and solver it runs
(seconds to tens of seconds); :func:`enable_compilation_cache` keeps the compiled programs on disk
(JAX's persistent compilation cache) so that the next process with the same shapes, the same
jax/jaxlib and the same XLA flags loads them instead. The command line turns it on (``armtrack
--no-cache`` or ``ARMTRACK_CACHE_DIR=off`` turns it off); library users opt in. The folder is
``$ARMTRACK_CACHE_DIR``, else ``$XDG_CACHE_HOME/armtrack/jax``, else ``~/.cache/armtrack/jax``;
it holds at most ``ARMTRACK_CACHE_MAX_MB`` (default 2048) MB, least recently used entries going
first; ``armtrack cache`` shows it and ``armtrack cache --clear`` empties it. Sessions of different
lengths share programs because the filters pad their event sequences to a few bucket lengths
(``estimator.modes.filters.bucket_length``).

**Stored programs.** JAX's cache is keyed on the lowered program, so a process still traces and
lowers every program before it can look it up. With the cache on, the fusion programs (the
filters, the smoother, the batch solver, the geometric pass and the joints' positions) are also
stored in its ``programs`` subfolder under a key of armtrack's own, computed from the arguments
before anything is traced, and loaded without tracing (:mod:`estimator.core.stored`);
``--no-cache`` turns them off with the cache, ``ARMTRACK_STORED_PROGRAMS=0`` on their own.

**Compiled programs and memory maps.** Each program XLA:CPU compiles keeps memory mappings for
as long as JAX caches it, and a replay compiles many. Linux allows a process ``vm.max_map_count``
maps (65,530 by default), and past it XLA fails inside a compilation ("LLVM compilation error:
Cannot allocate memory", then SIGSEGV or SIGABRT), whatever memory is free: a process that replays
many sessions of different lengths with several modes reaches it.
:func:`relieve_memory_maps` drops JAX's compiled programs when the process holds more than half
of its allowance (a later replay of the same shape compiles again, which costs seconds, not a
crash). It is the application's choice: :func:`configure_xla` (``estimator.configure()``, which
the command line and programs call first) has each replay relieve the maps before it starts;
without that call no library function touches JAX's caches, and a program calls it itself
between replays (the test suite does). ``estimator.many.replay_many`` follows the same policy.
"""

from __future__ import annotations

import os
import sys
from importlib import metadata
from pathlib import Path

__all__ = [
    "cache_dir",
    "cache_usage",
    "clear_cache",
    "enable_compilation_cache",
    "disable_compilation_cache",
    "EIGEN_FLAG",
    "YNN_FLAG",
    "configure_xla",
    "wanted_flags",
    "fast_compile_flags",
    "parse_version",
    "memory_maps",
    "relieve_memory_maps",
    "replay_hook",
]

EIGEN_FLAG = "--xla_cpu_multi_thread_eigen=false"
YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type="


def parse_version(text: str) -> tuple[int, ...]:
    """``(major, minor, micro)`` of a version string; a piece's leading digits count
    (``0.10.2.dev20260101`` -> ``(0, 10, 2)``, ``0.10rc1`` -> ``(0, 10)``)."""
    parts = []
    for piece in text.split(".")[:3]:
        digits = ""
        for c in piece:
            if not c.isdigit():
                break
            digits += c
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts)


def _version(package: str) -> tuple[int, ...]:
    try:
        return parse_version(metadata.version(package))
    except metadata.PackageNotFoundError:
        return ()


def wanted_flags() -> list[str]:
    """The flags this jaxlib understands (XLA aborts on an unknown flag): YNN from jaxlib 0.10 on."""
    flags = [EIGEN_FLAG]
    if _version("jaxlib") >= (0, 10):
        flags.append(YNN_FLAG)
    return flags


FUSION_EMITTERS_FLAG = "--xla_cpu_use_fusion_emitters=false"


def fast_compile_flags() -> list[str]:
    """XLA flags that trade run time for compile time, for processes that compile many programs
    and run each briefly (the test suite sets them, ``tests/conftest.py``): XLA:CPU's elemental
    emitters instead of its fusion emitters. Measured on the 2-core machine (jaxlib 0.10.2): an
    ``ekf`` and an ``rts`` replay compiled in 4.3 s instead of 7.7 s (optimisations off) and 37.9 s
    instead of 48.2 s for ekf, rts and batch with them on; the filters run as fast, ``batch``'s
    solve 24 % slower. Only for a jaxlib known to have the flag (XLA aborts on an unknown one):
    0.10; none otherwise."""
    return [FUSION_EMITTERS_FLAG] if _version("jaxlib")[:2] == (0, 10) else []


def configure_xla(relieve_maps: bool = True, extra_flags: list[str] | tuple = ()) -> bool:
    """Add the :func:`wanted_flags` (and ``extra_flags``, e.g. :func:`fast_compile_flags`) missing
    from ``XLA_FLAGS`` (unless ``ARMTRACK_KEEP_XLA_FLAGS=1``).
    True if all of them are set, here or before, with these values. Call it before the first JAX
    computation of the process. ``relieve_maps``: the application's choice that each replay first
    relieves the memory maps (:func:`relieve_memory_maps`, through :func:`replay_hook`): a
    program that replays many sessions then cannot run out of them. Without this call no replay
    touches JAX's caches."""
    _POLICY["relieve_maps"] = bool(relieve_maps)
    flags = os.environ.get("XLA_FLAGS", "")
    given = flags.split()
    names = {f.split("=", 1)[0] for f in given}
    wanted = [*wanted_flags(), *extra_flags]
    missing = [f for f in wanted if f.split("=", 1)[0] not in names]
    in_effect = all(f in given for f in wanted if f not in missing)
    if not missing:
        return in_effect
    if os.environ.get("ARMTRACK_KEEP_XLA_FLAGS") == "1":
        return False
    os.environ["XLA_FLAGS"] = " ".join([*given, *missing])
    return in_effect


def memory_maps() -> tuple[int, int] | None:
    """``(maps held, vm.max_map_count)`` of this process, or None where ``/proc`` cannot tell."""
    try:
        with open("/proc/self/maps", "rb") as handle:
            held = sum(1 for _ in handle)
        with open("/proc/sys/vm/max_map_count") as handle:
            limit = int(handle.read())
    except (OSError, ValueError):
        return None
    return held, limit


_POLICY = {"relieve_maps": False}  # set by the application (configure_xla), never by the library


def replay_hook() -> None:
    """What :func:`estimator.replay.replay` does before a replay: what the application configured
    (:func:`configure_xla`'s ``relieve_maps``), nothing otherwise."""
    if _POLICY["relieve_maps"]:
        relieve_memory_maps()


def relieve_memory_maps(fraction: float = 0.5) -> bool:
    """Drop JAX's compiled programs (``jax.clear_caches``) when this process holds more than
    ``fraction`` of its memory-map allowance; True when it did."""
    counts = memory_maps()
    if counts is None or counts[0] <= fraction * counts[1]:
        return False
    import jax

    from estimator.core import stored

    jax.clear_caches()
    stored.forget()  # the stored programs loaded into this process hold maps too
    return True


_OFF = ("", "0", "off", "no", "none", "false")
PROGRAMS = "programs"  # the stored programs' subfolder of the cache (estimator.core.stored)


def cache_dir() -> Path | None:
    """The persistent compilation cache's folder (see the module's notes); None when
    ``ARMTRACK_CACHE_DIR`` turns it off (``off``, ``0``, ``none`` or empty)."""
    given = os.environ.get("ARMTRACK_CACHE_DIR")
    if given is not None:
        return None if given.strip().lower() in _OFF else Path(given).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "armtrack" / "jax"


def _max_bytes() -> int:
    text = os.environ.get("ARMTRACK_CACHE_MAX_MB", "2048")
    try:
        return int(float(text) * 2**20)
    except ValueError:
        raise ValueError(f"ARMTRACK_CACHE_MAX_MB: expected a number of megabytes, got {text!r}") from None


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Keep compiled programs in ``path`` (default :func:`cache_dir`) for later processes; returns
    the folder, or None when the cache is turned off. Every program is kept, however fast it
    compiled (a replay runs about a hundred small ones besides the filter).

    Before JAX is imported this sets JAX's own environment variables (so that importing JAX stays
    lazy); afterwards it updates ``jax.config``, which works until the first compilation of the
    process (JAX opens its cache once)."""
    from estimator.core import stored

    folder = Path(path).expanduser() if path is not None else cache_dir()
    keep = folder is not None and os.environ.get("ARMTRACK_STORED_PROGRAMS", "1").strip().lower() not in _OFF
    stored.use_folder(folder / PROGRAMS if keep else None, _max_bytes())
    if folder is None:
        return None
    settings = {
        "jax_compilation_cache_dir": str(folder),
        "jax_persistent_cache_min_compile_time_secs": 0.0,
        "jax_persistent_cache_min_entry_size_bytes": 0,
        "jax_compilation_cache_max_size": _max_bytes(),
    }
    if "jax" in sys.modules:
        import jax

        for key, value in settings.items():
            jax.config.update(key, value)
    else:
        for key, value in settings.items():
            os.environ[key.upper()] = str(value)
    return folder


def disable_compilation_cache() -> None:
    """Compile every program afresh in this process: no persistent compilation cache, not even one
    that JAX's own ``JAX_COMPILATION_CACHE_DIR`` names (``armtrack --no-cache``). Like
    :func:`enable_compilation_cache`, it acts before the process's first compilation."""
    from estimator.core import stored

    stored.use_folder(None)
    if "jax" in sys.modules:
        import jax

        jax.config.update("jax_enable_compilation_cache", False)
    else:
        os.environ["JAX_ENABLE_COMPILATION_CACHE"] = "false"


def _entries(folder: Path | None) -> list[Path]:
    """The cache entries in ``folder``: JAX's ``NAME-KEY-cache`` files and their ``-atime``
    companions (nothing else in the folder is counted or deleted)."""
    if folder is None or not folder.is_dir():
        return []
    return [f for f in folder.iterdir() if f.is_file() and f.name.endswith(("-cache", "-atime"))]


def cache_usage(path: str | os.PathLike | None = None) -> tuple[int, int]:
    """``(programs, bytes)`` held by the compilation cache (0, 0 when there is none)."""
    entries = _entries(Path(path) if path is not None else cache_dir())
    return sum(f.name.endswith("-cache") for f in entries), sum(f.stat().st_size for f in entries)


def clear_cache(path: str | os.PathLike | None = None) -> int:
    """Delete the compilation cache's entries (only those: a folder given by mistake keeps its other
    files); returns the bytes freed."""
    freed = 0
    for f in _entries(Path(path) if path is not None else cache_dir()):
        size = f.stat().st_size
        f.unlink(missing_ok=True)
        freed += size
    return freed
