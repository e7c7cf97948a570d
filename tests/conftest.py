"""Shared helpers for the sphjax tests (kept minimal: most set-up lives beside its test)."""

from __future__ import annotations

import os
import pathlib

import jax
import numpy as np
import pytest

from sphjax import compile_cache

if os.environ.get("PYTEST_XDIST_WORKER") and "XLA_FLAGS" not in os.environ:
    # One XLA thread per pytest-xdist worker (set before JAX starts its backend): two workers
    # each with XLA's own pool oversubscribe two cores, and on this machine a second XLA
    # thread bought nothing on the 16.5k dam break (benchmarks/bench_engine.py: 34.8 s one
    # thread against 34-49 s with two, at twice the CPU time).
    os.environ["XLA_FLAGS"] = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"

# Compiled programs are shared through JAX's persistent cache, in the checkout's
# .compile-cache/ unless $SPHJAX_COMPILE_CACHE says otherwise (a directory, or "off"): the
# pytest-xdist workers and the tests that compile the same program in closures of their own
# load it instead of compiling it again, and a second run of the suite starts warm. Set in
# the environment, so that the commands the tests run in-process (sphjax.cli.main) use it too.
os.environ.setdefault(
    compile_cache.ENV, str(pathlib.Path(__file__).resolve().parents[1] / ".compile-cache")
)
compile_cache.enable()

# Broadcasting between arrays of different ranks (say [n] against [n, 2]) is an error in the
# tests: the library writes its broadcasts out ([:, None]), so that a shape mistake cannot
# pass silently. Scalars still broadcast.
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def jittered():
    """A function (scene, amplitude, seed) -> lattice positions [n, 2] (float64 numpy), each
    moved by a seeded uniform offset in [−amplitude, amplitude]·dx per axis."""

    def _jittered(scene, amplitude, seed):
        rng = np.random.default_rng(seed)
        x = scene.lattice()
        return x + rng.uniform(-amplitude, amplitude, size=x.shape) * scene.dx

    return _jittered


@pytest.fixture
def channel():
    """A function (columns, rows, dx=0.01, **scene options) -> Scene: a liquid-filled channel
    periodic in x with walls at y = 0 and y = rows·dx, no viscosity unless asked."""
    from sphjax import Block, Scene, Viscosity, Wall

    def _channel(columns, rows, dx=0.01, **kw):
        kw.setdefault("viscosity", Viscosity.NONE)
        return Scene(
            length=columns * dx,
            height=rows * dx,
            fluid=(Block(0.0, 0.0, columns * dx, rows * dx),),
            dx=dx,
            walls=frozenset({Wall.BOTTOM, Wall.TOP}),
            periodic_x=True,
            **kw,
        )

    return _channel
