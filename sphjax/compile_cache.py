"""JAX's persistent compilation cache, so that a program is compiled once per machine.

A short run spends most of its time compiling: ``sphjax run --periods 0.05`` (1350
particles, 906 steps) compiles its scan, its first neighbour list and the force evaluation
that primes the start, ≈ 30 CPU-seconds against ≈ 2 of stepping. XLA can keep what it
compiled on disk, and a later process that asks for the same program loads it instead
(≈ 0.1 s). The ``sphjax`` command turns this on (:func:`enable`); a library user can call
``sphjax.enable_compilation_cache()`` once before the first run.

Why it is sound: JAX keys an entry by a hash of the program itself (the lowered module,
after tracing, so any change to the code, to a static argument or to an array's shape or
dtype is a different program), the compile options, the jax and jaxlib versions, the
backend and its version, and ``XLA_FLAGS``. An entry that cannot be read is reported as a
warning by JAX and the program is compiled again. Entries are executables for this
machine's processor: do not share the directory between machines of different kinds.

Where: ``$SPHJAX_COMPILE_CACHE`` if set (a directory, or ``off`` to disable), else
``$XDG_CACHE_HOME/sphjax/xla`` (``~/.cache/sphjax/xla``). The directory may be deleted at
any time; it grows by ≈ 10-100 kB a program and nothing evicts old entries.
"""

from __future__ import annotations

import os
from pathlib import Path

import jax
from jax.experimental.compilation_cache import compilation_cache as _jax_cache

__all__ = ["cache_dir", "enable", "disable", "ENV"]

ENV = "SPHJAX_COMPILE_CACHE"
OFF = ("off", "0", "false", "no", "")


def cache_dir() -> Path | None:
    """The cache directory the environment asks for, or None when it says ``off``."""
    value = os.environ.get(ENV)
    if value is not None:
        return None if value.strip().lower() in OFF else Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sphjax" / "xla"


def enable(path: str | os.PathLike | None = None) -> Path | None:
    """Keep compiled programs in ``path`` (default :func:`cache_dir`) and load them from it.

    Every program is kept, however quickly it compiled: a run's few dozen small programs
    (host-side scalars, the first list's sizing) add up to seconds. Returns the directory,
    or None when the environment disables the cache. Safe to call more than once, and after
    programs were compiled (JAX decides whether to use the cache at the first compilation,
    so the decision is reset here)."""
    where = Path(path).expanduser() if path is not None else cache_dir()
    if where is None:
        return None
    where.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)  # every entry
    jax.config.update("jax_enable_compilation_cache", True)
    _jax_cache.reset_cache()
    return where


def disable() -> None:
    """Stop reading and writing the persistent cache (in-memory caches are unchanged)."""
    jax.config.update("jax_enable_compilation_cache", False)
    _jax_cache.reset_cache()
