"""The pair sums as a compiled kernel called through XLA's FFI, with their pure-JAX reference.

XLA's CPU backend runs the pair sums of :mod:`sphjax.equations` at a few per cent of a core's
arithmetic: each neighbour field is gathered into its own [M, K] array, one scalar load at a
time, before any arithmetic (``docs/benchmarks.md``). ``_pairs.cc`` computes the same sums in
one pass over the particles: each one's fluid neighbours (each pair once, added to both),
then the ghosts of each wall and corner whose band holds it, reading each neighbour's
fields as one interleaved record (docs/pair-kernel.md).
It is called from inside the jitted step by ``jax.ffi.ffi_call``.

Two paths, one interface (:func:`pair_forces`):

- ``"kernel"``: the compiled loop. Built on first use with the system's C++ compiler against
  the FFI headers that jaxlib ships, into ``$SPHJAX_KERNEL_CACHE`` (default
  ``$XDG_CACHE_HOME/sphjax/kernels``), keyed by the source, the compiler flags, jaxlib's
  version and the processor; written to a temporary name and renamed, so that a file found
  there is whole. Later processes load it in milliseconds.
- ``"xla"``: :func:`pair_forces_reference`, the gathers and
  :func:`sphjax.equations.pair_sums` (the equations' one readable home) over the fluid list
  and the ghost bands, in cache-sized blocks of targets. The kernel is tested against it.
  Its ghost bands have capacities (overflow is reported by the caller); the kernel's have
  none, so the two agree while no band overflows.

Derivatives: the kernel is a ``jax.custom_jvp`` whose tangent is a primitive of its own,
linear in the tangents of the fields, the image maps and the scalars
(:data:`_tangent_p`):

- reverse mode transposes it by the adjoint kernel (``pairs_vjp_impl`` in ``_pairs.cc``),
  which visits the forward pass's pairs and reverses each one's arithmetic by hand, so a
  gradient costs a few kernel evaluations, not the XLA path's scatters;
- forward mode evaluates it by the tangent kernel (``pairs_jvp_impl``: the same loops on
  dual numbers, each input paired with its tangent).

The tests hold the adjoint to ``jax.vjp`` of the reference on every term, in both
precisions, and whole-run gradients to the XLA path's.

Batches: under ``jax.vmap`` every input gets the batch's leading axes (``broadcast_all``) and
the loop runs over the members itself, so a batch is one call.

Which path: :data:`BACKEND` (``"auto"``, ``"kernel"`` or ``"xla"``; the environment's
``SPHJAX_PAIRS`` when set), read when a step is traced. ``"auto"`` takes the kernel on a CPU
when it builds, and the XLA path otherwise (other backends, or no compiler: one warning).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path
from typing import NamedTuple

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
from jax.interpreters import ad, batching, mlir

from .blocks import in_blocks
from .config import GhostPressure, Scene, Viscosity
from .equations import Fields, body_head, pair_sums
from .kernels import Kernel
from .neighbours import Neighbours, rebuild, rebuilt
from .walls import band_geometry, band_mask, image_map, images

__all__ = [
    "BACKEND",
    "THREADS",
    "FIELDS",
    "Coefficients",
    "bands",
    "families",
    "pair_forces",
    "pair_forces_reference",
    "reference_rows",
    "scalars",
    "use_kernel",
    "kernel_available",
    "build",
]

BACKEND = os.environ.get("SPHJAX_PAIRS", "auto")
# Shares of the rows the kernel may split over XLA's intra-op thread pool (1: the calling
# thread alone). Read when a step is traced.
# Threads of XLA's intra-op pool that one kernel call splits its rows over; 0 (the default):
# every core this process may use when it has one CPU device (a single run), else 1 (a batch
# split into a device per core already uses them). Measured on the oil case's sloshing
# state (2 cores): 10.2 ms a step on 1 thread, 7.5 ms on 2 (benchmarks/oil_runs.py threads).
THREADS = int(os.environ.get("SPHJAX_PAIR_THREADS", "0"))
FIELDS = ("x", "y", "u", "v", "pterm", "inv", "delta", "p")  # columns of the fields array
_SOURCE = Path(__file__).with_name("_pairs.cc")
# -fopenmp-simd: the `omp simd` loops only (vector reductions), no OpenMP runtime.
_FLAGS = ["-O3", "-march=native", "-fopenmp-simd", "-std=c++17", "-shared", "-fPIC",
          "-fno-math-errno"]  # fmt: skip
_VISCOSITY = {Viscosity.NONE: 0, Viscosity.CLEARY: 1, Viscosity.ARTIFICIAL: 2, Viscosity.MORRIS: 3}
_KERNEL = {Kernel.GAUSSIAN: 0, Kernel.WENDLAND_C2: 1}

_lock = threading.Lock()
_state: dict = {}  # "lib": the loaded library, or "error": why it is not there


class Coefficients(NamedTuple):
    """The traced coefficients of the sums, as :func:`pair_sums` reads them from ``Params``
    (ν in place of μ/ρ0: ``mu`` holds ν and ``rho0`` is 1)."""

    mu: object
    rho0: object
    alpha: object
    c_s: object
    eps: object
    diffusion: object


def scalars(scene: Scene, params, f_body, dtype):
    """The kernel's scalar row [15]: h, V0, ν, α, c_s, ε, δ, f_x, f_y, length, the bands'
    radius (the support), and the rolling tank's pivot p_x, p_y, θ'² and θ'' (0 when it
    does not roll). ``f_body`` is the body force's affine part as
    :func:`sphjax.equations.body_head` reads it. A coefficient of a term the scene lacks is 0,
    not read from ``params``, so that it is not traced."""
    viscous = scene.viscosity in (Viscosity.CLEARY, Viscosity.MORRIS)
    vals = [
        scene.h,
        scene.volume,
        params.mu / params.rho0 if viscous else 0.0,
        params.alpha if scene.viscosity is Viscosity.ARTIFICIAL else 0.0,
        params.c_s,
        params.eps if scene.viscosity is not Viscosity.NONE else 0.0,
        params.diffusion if scene.density_diffusion else 0.0,
        f_body[0],
        f_body[1],
        scene.length,
        scene.support,
        *(f_body[2:6] if scene.roll else (0.0,) * 4),
    ]
    return jnp.stack([jnp.asarray(v, dtype) for v in vals])


def families(scene: Scene, params, dtype):
    """The ghost families of ``scene`` [F, 11]: each one's image map (sx, ox, sy, oy, su, cu,
    sv, cv of :class:`sphjax.walls.ImageMap`) and its band (:func:`band_geometry`)."""
    rows = [
        jnp.stack([jnp.asarray(v, dtype) for v in (*image_map(scene, params, im),
                                                   *band_geometry(scene, im))])
        for im in images(scene)
    ]  # fmt: skip
    return jnp.stack(rows) if rows else jnp.zeros((0, 11), dtype)


def _cache_dir() -> Path:
    value = os.environ.get("SPHJAX_KERNEL_CACHE")
    if value:
        return Path(value).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "sphjax" / "kernels"


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("model name", "flags")):
                    return line
    except OSError:
        pass
    return platform.processor()


def _library_path() -> Path:
    import jaxlib

    key = hashlib.sha256()
    for part in (
        _SOURCE.read_bytes(),
        " ".join(_FLAGS).encode(),
        jaxlib.__version__.encode(),
        platform.machine().encode(),
        _cpu_model().encode(),
    ):
        key.update(part)
    return _cache_dir() / f"pairs-{key.hexdigest()[:16]}.so"


_PARTS = 4  # the handler families of _pairs.cc (SPHJAX_PART): values, adjoint, tangent, list


def _compile(cmds: list[list[str]]) -> None:
    """Run the compiler commands side by side; raise naming the first that failed."""
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for c in cmds]  # fmt: skip
    errors = [(c, p.communicate()[1], p.returncode) for c, p in zip(cmds, procs, strict=True)]
    for cmd, err, code in errors:
        if code != 0:  # the compiler's errors first: its warnings can run to pages
            lines = err.splitlines()
            first = [ln for ln in lines if "error" in ln][:10] or lines[-20:]
            raise RuntimeError(f"{' '.join(cmd)} failed:\n" + "\n".join(first)[-2000:])


def build() -> Path:
    """Compile ``_pairs.cc`` (when no build of this source is cached) and return its path:
    its four handler families compiled side by side, then linked. Raises ``RuntimeError``
    naming what is missing."""
    out = _library_path()
    if out.exists():
        return out
    cxx = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        raise RuntimeError("no C++ compiler found (install g++, or set CXX)")
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        objs = [os.path.join(tmp, f"part{k}.o") for k in range(_PARTS)]
        _compile([[cxx, *_FLAGS, "-c", f"-DSPHJAX_PART={k}", f"-I{jax.ffi.include_dir()}",
                   str(_SOURCE), "-o", o] for k, o in enumerate(objs)])  # fmt: skip
        lib = os.path.join(tmp, "pairs.so")
        _compile([[cxx, *_FLAGS, *objs, "-o", lib]])
        os.replace(lib, out)  # whole or absent
    return out


def _load():
    """The loaded library (registered with XLA), or None with the reason kept."""
    with _lock:
        if "lib" in _state or "error" in _state:
            return _state.get("lib")
        try:
            lib = ctypes.CDLL(str(build()))
            for name, sym in (
                ("sphjax_pairs_f32", "SphjaxPairsF32"),
                ("sphjax_pairs_f64", "SphjaxPairsF64"),
                ("sphjax_pairs_vjp_f32", "SphjaxPairsVjpF32"),
                ("sphjax_pairs_vjp_f64", "SphjaxPairsVjpF64"),
                ("sphjax_pairs_jvp_f32", "SphjaxPairsJvpF32"),
                ("sphjax_pairs_jvp_f64", "SphjaxPairsJvpF64"),
                ("sphjax_list_f32", "SphjaxListF32"),
                ("sphjax_list_f64", "SphjaxListF64"),
            ):
                jax.ffi.register_ffi_target(
                    name, jax.ffi.pycapsule(getattr(lib, sym)), platform="cpu"
                )
            _state["lib"] = lib
        except (RuntimeError, OSError) as err:
            _state["error"] = str(err)
        return _state.get("lib")


def kernel_available() -> bool:
    """Whether the compiled kernel builds and loads here (built on the first call)."""
    return _load() is not None


def use_kernel() -> bool:
    """Whether a step traced now takes the kernel (:data:`BACKEND`)."""
    if BACKEND == "xla":
        return False
    if BACKEND not in ("auto", "kernel"):
        raise ValueError(f"SPHJAX_PAIRS / pairs.BACKEND {BACKEND!r}: use auto, kernel or xla")
    if BACKEND == "auto" and jax.default_backend() != "cpu":
        return False
    if _load() is not None:
        return True
    if BACKEND == "kernel":
        raise RuntimeError(f"the pair kernel is not available: {_state['error']}")
    if not _state.get("warned"):
        _state["warned"] = True
        warnings.warn(
            f"sphjax: the compiled pair kernel is not available ({_state['error']}); "
            "running the XLA path (slower, same results)",
            RuntimeWarning,
            stacklevel=2,
        )
    return False


def _gathered(fields, ids) -> Fields:
    """Fields of the particles ``ids`` (any shape) from the [P, 8] array."""
    return Fields(*(fields[:, i][ids] for i in range(7)))


def bands(scene: Scene, x, capacity):
    """The ghost bands with their capacities: (rows [M], the particles of every band in
    turn, padded with n; family [M], each row's family; need [F], each band's members)."""
    n = x.shape[0]
    rows, fams, need = [], [], []
    for f, (im, cap) in enumerate(zip(images(scene), capacity, strict=True)):
        mask = band_mask(scene, im, x[:, 0], x[:, 1])
        need.append(jnp.sum(mask, dtype=jnp.int32))
        rows.append(jnp.nonzero(mask, size=cap, fill_value=n)[0])
        fams.append(jnp.full((cap,), f, jnp.int32))
    if not rows:
        return jnp.zeros((0,), jnp.int32), jnp.zeros((0,), jnp.int32), jnp.zeros((0,), jnp.int32)
    return jnp.concatenate(rows), jnp.concatenate(fams), jnp.stack(need)


def pair_forces_reference(scene: Scene, capacity, fields, idx, fams, scal, walls_only=False):
    """The sums of :func:`pair_forces` on the XLA path: gathers and :func:`pair_sums`, in
    blocks of targets (:func:`sphjax.blocks.in_blocks`), the ghost bands with ``capacity``."""
    n = idx.shape[0]
    one = lambda ghost: lambda tg, nr, mp: reference_rows(scene, ghost, fields, tg, nr, mp.T, scal)
    if walls_only:
        ax = ay = dd = jnp.zeros((n,), fields.dtype)
    else:
        ax, ay, dd = in_blocks(one(False), jnp.arange(n), idx, jnp.zeros((n, 1), fields.dtype))
    if fams.shape[0]:
        x = fields[:n, :2]
        band, fam, _ = bands(scene, x, capacity)
        idx_pad = jnp.concatenate([idx, jnp.full((1, idx.shape[1]), n, idx.dtype)], axis=0)
        gax, gay, gdd = in_blocks(one(True), band, idx_pad[band], fams[fam, :8])
        ax = ax.at[band].add(gax, mode="drop")
        ay = ay.at[band].add(gay, mode="drop")
        dd = dd.at[band].add(gdd, mode="drop")
    return ax, ay, dd


def reference_rows(scene: Scene, ghost: bool, fields, targets, nbrs, maps, scal):
    """Σ_b over the rows ``targets`` [M] (each with its list row ``nbrs`` [M, K]): of the
    fluid pairs, or (``ghost``) of the ghost pairs, the images under each row's map
    ``maps`` [8, M] of its neighbours and of itself."""
    coef = Coefficients(scal[2], 1.0, scal[3], scal[4], scal[5], scal[6])
    f_body = jnp.concatenate([scal[7:9], scal[11:15]]) if scene.roll else scal[7:9]
    a = Fields(*(f[:, None] for f in _gathered(fields, targets)))
    if not ghost:
        return pair_sums(scene, coef, a, _gathered(fields, nbrs), f_body)
    cand = jnp.concatenate([nbrs, targets[:, None]], axis=1)  # neighbours + self
    b = _gathered(fields, cand)
    sx, ox, sy, oy, su, cu, sv, cv = (m[:, None] for m in maps)
    gx, gy = ox + sx * b.x, oy + sy * b.y
    gu, gv = cu + su * b.u, cv + sv * b.v
    if scene.ghost_pressure is GhostPressure.HYDROSTATIC:
        # P_g = P_b + ρ_b f·(x_g − x_b): the wall's Neumann condition ∂P/∂n = ρ f·n.
        head = body_head(f_body, 0.5 * (gx + b.x), 0.5 * (gy + b.y), gx - b.x, gy - b.y)
        g_pterm = (fields[:, 7][cand] + (1.0 + b.delta) * head) * b.inv * b.inv
        # The ghost's density carries the same head (first order), so that density
        # diffusion sees the hydrostatic state across the wall.
        g_delta = b.delta + head / coef.c_s**2 if scene.density_diffusion else b.delta
    else:
        g_pterm, g_delta = b.pterm, b.delta
    return pair_sums(scene, coef, a, Fields(gx, gy, gu, gv, g_pterm, b.inv, g_delta), f_body)


def _threads() -> int:
    """The ``threads`` of a kernel call (:data:`THREADS`; the kernel also caps it at the pool's
    size and at one share per 256 rows)."""
    if THREADS >= 1:
        return THREADS
    if len(jax.local_devices(backend="cpu")) > 1:
        return 1
    return max(1, len(os.sched_getaffinity(0)))


def _attributes(scene: Scene, walls_only: bool) -> dict:
    """The kernel's attributes for ``scene`` (the forward and the adjoint take the same)."""
    return dict(
        kernel=np.int64(_KERNEL[scene.kernel]),
        viscosity=np.int64(_VISCOSITY[scene.viscosity]),
        hydrostatic=scene.ghost_pressure is GhostPressure.HYDROSTATIC,
        diffusion=bool(scene.density_diffusion),
        periodic=bool(scene.periodic_x),
        rolling=bool(scene.roll),
        walls_only=bool(walls_only),
        threads=np.int64(_threads()),
    )


def _target(base: str, dtype) -> str:
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype("float32"), np.dtype("float64")):
        raise TypeError(f"the pair kernel takes float32 or float64, not {dtype}")
    if _load() is None:
        raise RuntimeError(f"the pair kernel is not available: {_state['error']}")
    return f"{base}_f{dtype.itemsize * 8}"


def _sums_call(base: str, scene: Scene, walls_only: bool, fields, idx, *rest):
    """The kernel ``base`` (values or tangent) on (fields, idx, *rest): its [..., 3, n]
    output as (dv_x/dt, dv_y/dt, dδ/dt) or their tangents."""
    n = idx.shape[-2]
    call = jax.ffi.ffi_call(
        _target(base, fields.dtype),
        jax.ShapeDtypeStruct((*fields.shape[:-2], 3, n), fields.dtype),
        vmap_method="broadcast_all",
    )
    out = call(fields, idx.astype(jnp.int32), *rest, **_attributes(scene, walls_only))
    return out[..., 0, :], out[..., 1, :], out[..., 2, :]


def _kernel_call(scene: Scene, fields, idx, fams, scal, walls_only=False):
    return _sums_call("sphjax_pairs", scene, walls_only, fields, idx, fams, scal)


def _kernel_vjp_call(scene: Scene, fields, idx, fams, scal, ct, walls_only=False):
    """The adjoint kernel: the cotangents of (fields, fams, scal) from those of the sums, ct
    [..., 3, n]. The scene's constants among the scalars (h, V0, the length, the bands'
    radius) and the bands' geometry get none."""
    shapes = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in (fields, fams, scal)]
    call = jax.ffi.ffi_call(
        _target("sphjax_pairs_vjp", fields.dtype), shapes, vmap_method="broadcast_all"
    )
    return call(fields, idx.astype(jnp.int32), fams, scal, ct, **_attributes(scene, walls_only))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0, 1, 6))
def _kernel_forces(scene, capacity, fields, idx, fams, scal, walls_only=False):
    return _kernel_call(scene, fields, idx, fams, scal, walls_only)


def _kernel_jvp_call(scene: Scene, fields, idx, fams, scal, d_f, d_m, d_s, walls_only=False):
    """The tangent kernel: the sums' directional derivative along the tangents of (fields,
    fams, scal), by the kernel's loops on dual numbers."""
    return _sums_call("sphjax_pairs_jvp", scene, walls_only, fields, idx, fams, scal, d_f, d_m,
                      d_s)  # fmt: skip


# The sums' tangent as a primitive of its own, linear in the tangents (fields, fams, scal):
# evaluated (forward mode) by the tangent kernel, transposed (reverse mode) by the adjoint
# kernel. Its residuals (the primals and the list) come first; the kernels take any leading
# batch axes, which its batching rule adds.
_tangent_p = jex.core.Primitive("sphjax_pair_tangent")
_tangent_p.multiple_results = True


def _tangent_impl(*args, scene, walls_only):
    return list(_kernel_jvp_call(scene, *args, walls_only=walls_only))


def _tangent_abstract(fields, idx, *_, scene, walls_only):
    out = jax.core.ShapedArray((*fields.shape[:-2], idx.shape[-2]), fields.dtype)
    return [out, out, out]


def _tangent_batch(args, dims, *, scene, walls_only):
    size = next(a.shape[d] for a, d in zip(args, dims, strict=True) if d is not None)
    moved = [
        jnp.broadcast_to(a, (size, *a.shape)) if d is None else jnp.moveaxis(a, d, 0)
        for a, d in zip(args, dims, strict=True)
    ]
    return _tangent_p.bind(*moved, scene=scene, walls_only=walls_only), [0, 0, 0]


def _tangent_transpose(cts, fields, idx, fams, scal, d_f, d_m, d_s, *, scene, walls_only):
    n = idx.shape[-2]
    zero = jnp.zeros((*fields.shape[:-2], n), fields.dtype)
    ct = jnp.stack([zero if type(c) is ad.Zero else c for c in cts], axis=-2)
    bars = _kernel_vjp_call(scene, fields, idx, fams, scal, ct, walls_only)
    linear = (d_f, d_m, d_s)
    return [None] * 4 + [b if ad.is_undefined_primal(x) else None for b, x in zip(bars, linear)]


_tangent_p.def_impl(_tangent_impl)
_tangent_p.def_abstract_eval(_tangent_abstract)
mlir.register_lowering(_tangent_p, mlir.lower_fun(_tangent_impl, multiple_results=True))
batching.primitive_batchers[_tangent_p] = _tangent_batch
ad.primitive_transposes[_tangent_p] = _tangent_transpose


@_kernel_forces.defjvp
def _kernel_forces_jvp(scene, capacity, walls_only, primals, tangents):
    """The kernel's value, and the tangent as :data:`_tangent_p`: the tangent kernel in
    forward mode, the adjoint kernel's transpose in reverse mode."""
    fields, idx, fams, scal = primals
    d_f, _, d_m, d_s = tangents
    out = _kernel_forces(scene, capacity, *primals, walls_only)
    d_out = _tangent_p.bind(fields, idx, fams, scal, d_f, d_m, d_s, scene=scene,
                            walls_only=walls_only)  # fmt: skip
    return out, tuple(d_out)


def pair_forces(scene: Scene, capacity, fields, idx, fams, scal, *, kernel=None,
                walls_only=False):  # fmt: skip
    """(dv_x/dt, dv_y/dt, dδ/dt) [n] from every pair: the fluid neighbours of each particle
    and the ghosts of the walls and corners whose bands hold it (the body force not added);
    with ``walls_only``, from the ghost pairs alone (what the walls do to the liquid).

    ``capacity``: the ghost bands' capacities (the XLA path's; static). ``fields``
    [n + 1, 8] (:data:`FIELDS`, the pad particle last), ``idx`` [n, K] padded with n,
    ``fams`` from :func:`families`, ``scal`` from :func:`scalars`. ``kernel``: True or
    False to choose the path, None for :func:`use_kernel`.
    """
    if kernel is None:
        kernel = use_kernel()
    if kernel:
        return _kernel_forces(scene, tuple(capacity), fields, idx, fams, scal, walls_only)
    return pair_forces_reference(scene, tuple(capacity), fields, idx, fams, scal, walls_only)


def rebuild_list(scene: Scene, x, nb: Neighbours) -> Neighbours:
    """:func:`sphjax.neighbours.rebuild` (the list rebuilt for ``x`` at its capacity,
    jittable, overflow recorded), by the compiled cell list where the pair kernel runs
    (:func:`use_kernel`), else by the XLA build. The compiled rows hold exactly the particles
    within the cutoff, in cell order; the XLA build's hold them and a few beyond, so a list
    is as long as either needs."""
    if not use_kernel():
        return rebuild(scene, x, nb)
    x = jax.lax.stop_gradient(x)
    lead = x.shape[:-2]
    call = jax.ffi.ffi_call(
        _target("sphjax_list", x.dtype),
        (jax.ShapeDtypeStruct(nb.idx.shape, jnp.int32), jax.ShapeDtypeStruct(lead, jnp.int32)),
        vmap_method="broadcast_all",
    )
    idx, longest = call(x, cutoff=float(scene.cutoff), length=float(scene.length),
                        height=float(scene.height), periodic=bool(scene.periodic_x))  # fmt: skip
    return rebuilt(nb, x, idx, longest)
