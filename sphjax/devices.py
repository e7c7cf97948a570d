"""CPU devices for batches: one per core, asked for before JAX starts.

XLA's CPU backend is one device that runs one program at a time; its own threads gain little
on the small arrays of a step. A batch (a sweep's members, a calibration ensemble's runs)
sharded over one CPU device per core runs its shares side by side: two host devices ran a
batch of 8 1.7-1.8× faster than one on 2 cores (docs/sweeps.md).
"""

from __future__ import annotations

import os

import jax
import numpy as np

__all__ = ["cpu_devices", "split_cpu", "device_mesh", "xla_flags_problem", "RENDEZVOUS_FLAGS"]


def xla_flags_problem(flags: str | None = None) -> str | None:
    """What is wrong with an XLA_FLAGS (``flags``, default the environment's) of which XLA
    would read less than it says, with the order that works; None when nothing is.

    XLA reads the words up to the first one that does not start with "--" and ignores the
    rest without a word: after the common ``--xla_cpu_multi_thread_eigen=false
    intra_op_parallelism_threads=1`` (the second word is no XLA flag, harmless last), a
    ``--xla_force_host_platform_device_count=2`` leaves one CPU device. A first word
    without "--" is read as the name of a file of flags (fatal when there is none)."""
    flags = os.environ.get("XLA_FLAGS", "") if flags is None else flags
    words = flags.split()
    if not words or (len(words) == 1 and os.path.isfile(words[0])):
        return None  # none, or a file of flags
    bare = [w for w in words if not w.startswith("--")]
    dashed = [w for w in words if w.startswith("--")]
    fixed = " ".join(dashed + bare)
    if not words[0].startswith("--"):
        return (
            f"XLA_FLAGS={flags!r}: XLA reads a first word without '--' ({words[0]!r}) as the "
            f'name of a file of flags; put the flags first: XLA_FLAGS="{fixed}"'
        )
    first = next((i for i, w in enumerate(words) if not w.startswith("--")), len(words))
    ignored = [w for w in words[first:] if w.startswith("--")]
    if not ignored:
        return None
    return (
        f"XLA_FLAGS={flags!r}: XLA ignores every flag after {words[first]!r}, a word without "
        f"'--', here {' '.join(ignored)}; put the flags first: XLA_FLAGS=\"{fixed}\""
    )


def cpu_devices(runs: int, devices: int | None) -> int:
    """How many CPU devices a command asks JAX for: ``devices`` when given, else one per core
    this process may run on, at most one per run of the batch."""
    if devices is not None:
        return devices
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, runs))


# XLA's CPU devices meet at every collective. A device whose members cost less waits there
# for the others: by XLA's defaults it prints "may be stuck" after 20 s and ends the process
# after 40 s more. The chunks of a run are 20-60 s of a core, and members of unequal cost or
# a loaded machine make such waits normal, so the devices sphjax splits warn after 10
# minutes, and end a truly stuck run after 2 hours (a flag the user sets is kept).
RENDEZVOUS_FLAGS = {
    "xla_cpu_collective_call_warn_stuck_timeout_seconds": 600,
    "xla_cpu_collective_call_terminate_timeout_seconds": 7200,
}


def split_cpu(n: int) -> None:
    """Make the CPU backend ``n`` devices, unless the user chose (XLA_FLAGS'
    xla_force_host_platform_device_count, JAX_NUM_CPU_DEVICES) or JAX has started already
    (a command called from Python, where the devices are the caller's); with the rendezvous
    timeouts of :data:`RENDEZVOUS_FLAGS` added to XLA_FLAGS (XLA reads them when its CPU
    backend starts)."""
    if n <= 1 or "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", ""):
        return
    if jax.config.jax_num_cpu_devices != -1:
        return
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:  # backends already initialised: keep their devices
        return
    flags = os.environ.get("XLA_FLAGS", "")
    extra = [f"--{k}={v}" for k, v in RENDEZVOUS_FLAGS.items() if k not in flags]
    os.environ["XLA_FLAGS"] = " ".join([flags, *extra]).strip()


def device_mesh(devices=None) -> jax.sharding.Mesh:
    """A one-axis mesh ``("member",)`` over ``devices`` (default: all, on every host)."""
    devices = jax.devices() if devices is None else list(devices)
    return jax.sharding.Mesh(np.asarray(devices), ("member",))
