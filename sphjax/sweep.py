"""Frequency sweeps of the swaying tank (paper Fig. 4): a batch of parameter sets advanced by
one compiled program, the members vmapped together and sharded over the visible devices.

- Every member runs its own ``periods`` excitation periods (``duration="own"``, the default)
  or all run the same time, ``periods`` periods of the slowest member (``duration="common"``),
  and each member's statistic uses its last ``periods`` own periods. Each member takes its
  own step count at its own stable Δt (``member_steps="own"``, the default: a member that is
  done is held, at no cost in blocks of one, and the members are dealt to the devices so
  that their step totals balance), or all take the longest member's count, each with its
  Δt shrunk to fit (``member_steps="common"``). New frequencies, amplitudes or viscosities
  never recompile.
- The neighbour capacity is shared by the batch; a chunk in which any member overflowed is
  re-run with larger lists (:func:`sphjax.run`), the chunks before it are kept.
- Devices: the member axis is sharded over a one-axis :class:`jax.sharding.Mesh` of all
  devices (``jax.shard_map``: each device advances its own members, with its own rebuild
  decision, no communication during a chunk). The batch is padded with copies of its last
  member to a multiple of the device count and the padding dropped afterwards. On a CPU host,
  ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (or ``jax_num_cpu_devices``) set
  before JAX starts makes two devices of the cores.
- ``member_block=m``: on each device the members are vmapped in blocks of m, the blocks one
  after another in the same program; m = 1 runs the unbatched step under ``lax.map`` (each
  member its own rebuilds, single-system gathers and working set). The default, ``"auto"``,
  is 1 on a CPU, where a vmapped step costs more per member than the members one after
  another (measured: 0.61-0.85× sequential vmapped, 0.93-1.05× in blocks of one, at 150 to
  15k particles; docs/sweeps.md), and the whole batch elsewhere.
- Several hosts: start every process with ``jax.distributed.initialize()`` (``sphjax sweep
  --distributed``); the mesh then spans every process's devices, every process gathers each
  chunk's outputs (:func:`sphjax.run` reads the same records and overflow flags on all of
  them) and the CLI's process 0 writes the results. Tested as two processes on one host
  (CPU collectives over gloo); not yet on several machines.
- Results: :func:`write_sweep` / :func:`read_sweep` (HDF5, atomic, format-versioned) and
  :func:`response_figure` (three panels: the mean per-period maximum with its standard
  deviation at each probe against ω/ω1).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time

import h5py
import jax
import jax.numpy as jnp
import numpy as np

from .checks import check_run
from .config import ConfigError, Params, Scene, Viscosity
from .devices import device_mesh
from .driver import batch_size, run, stack_params
from .energy import TERMS as ENERGY_KEYS
from .energy import budget_closure
from .figures import response_figure
from .io import FORMAT_VERSION, atomic_h5, read_group, read_header, scene_to_dict
from .probes import check_probes
from .progress import Progress
from .rezone import with_rezoning
from .scan import resolve_member_block
from .tank import (
    TankLoads,
    excitation_period,
    period_windows,
    plan_batch,
    plan_members,
    still_depth,
)
from .theory import omega1 as first_mode

__all__ = [
    "DEFAULT_RATIOS",
    "SweepResult",
    "sweep_params",
    "device_mesh",
    "pad_batch",
    "run_sweep",
    "summary",
    "write_sweep",
    "read_sweep",
    "response_figure",
    "ProgressBar",
]

# The quick default: 8 frequencies over the paper's range, denser around the first mode
# (the glycerine response peaks near ω/ω1 ≈ 1.1, paper §VI-E). 8 members split evenly over
# 1, 2, 4 or 8 devices.
DEFAULT_RATIOS = (0.5, 0.75, 0.9, 1.0, 1.1, 1.25, 1.5, 2.0)
SWEEP_KIND = "sweep"
DURATIONS = ("own", "common")
MEMBER_STEPS = ("own", "common")


@dataclasses.dataclass
class SweepResult:
    """What :func:`run_sweep` returns (numpy, leading member axis B; padding removed).

    params: the batch [B]; omega_ratio [B] (ω/ω1, ω1 from the still depth, eq. 1);
    period [B] excitation period [s]; probes [P] distances from the left wall [m];
    t [B, T] record times [s] (each member its own); eta [B, T, P] elevation above the still
    level [m]; maxima [B, k, P] per-period maxima over the last k periods (``steady_periods``,
    default all ``periods``) [m];
    mean, std [B, P] their mean and standard deviation [m]; steps (the longest member's);
    member_steps [B] (each member's; its records after them are NaN); dt [B] [s]; duration
    ("own" or "common"); n_devices; member_block; wall_time [s] (compile included); run_time
    [s] (after the first chunk, i.e. without compile); n_rebuilds; n_retries (chunks re-run
    after a neighbour overflow). loads: per member [B], over the same k periods, the mean
    per-period maximum of the liquid's base shear |F_x| [N/m] (``force_x``) and of its
    moment |M| [N m/m] (``moment``), and the mean energy the tank puts in per cycle, E_d
    [J/m] (``tank_work``, the energy the liquid dissipates once steady; :mod:`sphjax.energy`);
    on a structure also the mean per-period maximum of its |X| [m] (``structure_x``) and of
    the tank's absolute acceleration [m/s²] (``structure_acc``), and the damping ratio the
    liquid adds to it (``zeta_added``, :func:`_damping_added`). blown: {member: message} of
    the members that blew up (``on_blowup="hold"``): held where they blew up, their records
    NaN from there and their statistics and loads NaN.
    """

    params: Params
    omega_ratio: np.ndarray
    period: np.ndarray
    probes: np.ndarray
    t: np.ndarray
    eta: np.ndarray
    maxima: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    steps: int
    member_steps: np.ndarray
    dt: np.ndarray
    periods: float
    duration: str
    n_devices: int
    member_block: int | None
    wall_time: float
    run_time: float
    n_rebuilds: int
    n_retries: int
    loads: dict = dataclasses.field(default_factory=dict)
    blown: dict = dataclasses.field(default_factory=dict)


def _as_list(name, values, n, *, positive):
    """``values`` (None, a scalar or a sequence) as a list of n floats, refusing bad ones."""
    if values is None:
        return None
    vals = [float(v) for v in np.atleast_1d(np.asarray(values, dtype=np.float64))]
    if not vals:
        raise ConfigError(f"{name}: give at least one value")
    if len(vals) == 1:
        vals = vals * n
    if len(vals) != n:
        raise ConfigError(
            f"{name} has {len(vals)} values but there are {n} frequencies: give one value "
            f"(for all members) or {n}"
        )
    for v in vals:  # positive: > 0; False: ≥ 0; None: any finite value
        bad = {True: v <= 0, False: v < 0, None: False}[positive]
        if not math.isfinite(v) or bad:
            need = {True: " and > 0", False: " and ≥ 0", None: ""}[positive]
            raise ConfigError(f"{name}: {v} must be finite{need}")
    return vals


def sweep_params(
    scene: Scene,
    params: Params,
    omega_ratios,
    *,
    amplitudes=None,
    mus=None,
    alphas=None,
    rolls=None,
    heaves=None,
    pivot_heights=None,
    mass_ratios=None,
    tunings=None,
    omega1: float | None = None,
) -> Params:
    """The batch of a sweep: ``params`` with ω = ω/ω1 · ω1 for each of ``omega_ratios`` and,
    member by member, the sway amplitude A [m], viscosity μ [Pa s] or artificial-viscosity α
    from the lists given (one value for all members, or one per frequency); likewise the roll
    amplitude Θ [rad], the heave amplitude [m] and the pivot's height above the floor [m] of
    a scene that rolls or heaves (a frequency repeated sweeps one of these alone), and the
    mass ratio μ of a tank on a structure (0: the bare structure, the liquid's load left
    out: the structure with and without its damper in one batch) and its tuning ratio
    ω1/ω_s (ω1 the tank's first mode: ``structure_omega`` = ω1 / tuning).

    ω1 defaults to the first mode of the scene's tank (eq. 1, from its length and still
    depth). ``mus`` needs a scene with a physical viscosity, ``alphas`` one with artificial
    viscosity (``Viscosity.ARTIFICIAL``). Refuses bad lists before any compute."""
    if batch_size(params) is not None:
        raise ConfigError("sweep_params takes one parameter set (the batch is built here)")
    vals = np.atleast_1d(np.asarray(omega_ratios, dtype=np.float64))
    if vals.size == 0:
        raise ConfigError("omega ratios: give at least one ω/ω1")
    ratios = _as_list("omega ratios", vals, vals.size, positive=True)
    if scene.motion_samples and len(set(ratios)) > 1:
        raise ConfigError(
            "the motion is a time series (--motion-file or --harmonics), which does not move "
            "with ω: give one ω/ω1 (repeated, to sweep another list), or harmonic motion"
        )
    n = len(ratios)
    amps = _as_list("amplitudes", amplitudes, n, positive=True)
    mu_l = _as_list("mus", mus, n, positive=True)
    al_l = _as_list("alphas", alphas, n, positive=True)
    if mu_l is not None and scene.viscosity not in (Viscosity.CLEARY, Viscosity.MORRIS):
        raise ConfigError(
            f"mus: the scene's viscosity is {scene.viscosity.value}, which does not use μ "
            "(give alphas for artificial viscosity, or drop --alpha)"
        )
    if al_l is not None and scene.viscosity is not Viscosity.ARTIFICIAL:
        raise ConfigError(
            f"alphas: the scene's viscosity is {scene.viscosity.value}, which does not use α "
            "(use artificial viscosity: --alpha, or viscosity=Viscosity.ARTIFICIAL)"
        )
    motion = _motion_lists(scene, n, rolls, heaves, pivot_heights)
    motion += _structure_lists(scene, n, mass_ratios, tunings)
    w1 = first_mode(scene.length, still_depth(scene)) if omega1 is None else float(omega1)
    members = []
    for i, r in enumerate(ratios):
        ch = {"omega": r * w1}
        for name, vals in (("amplitude", amps), ("mu", mu_l), ("alpha", al_l), *motion):
            if vals is not None:
                ch[name] = vals[i]
        if "pivot" in ch:
            ch["pivot"] = (float(params.pivot[0]), ch["pivot"])
        members.append(params.replace(**ch))
    return stack_params(members)


def _structure_lists(scene: Scene, n: int, mass_ratios, tunings):
    """(field, values) of the structure's lists of :func:`sweep_params`: the mass ratios, and
    the tunings as the structure's ω_s = ω1 / tuning (ω1 the tank's first mode)."""
    mass = _as_list("mass ratios", mass_ratios, n, positive=False)
    tune = _as_list("tunings", tunings, n, positive=True)
    if (mass is not None or tune is not None) and not scene.structure:
        raise ConfigError("mass ratios, tunings: the tank is not on a structure (give "
                          "--mass-ratio)")  # fmt: skip
    w1 = first_mode(scene.length, still_depth(scene))
    return [("mass_ratio", mass),
            ("structure_omega", None if tune is None else [w1 / t for t in tune])]  # fmt: skip


def _motion_lists(scene: Scene, n: int, rolls, heaves, pivot_heights):
    """(field, values) of the motion lists of :func:`sweep_params`, checked against the
    scene (a list for a motion the scene lacks is refused)."""
    lists = (("roll", "rolls", rolls, scene.roll, True),
             ("heave", "heaves", heaves, scene.heave, True),
             ("pivot", "pivot heights", pivot_heights, scene.roll, None))  # fmt: skip
    out = []
    for field, name, values, present, positive in lists:
        vals = _as_list(name, values, n, positive=positive)
        if vals is not None and not present:
            what = "roll" if field != "heave" else "heave"
            raise ConfigError(
                f"{name}: the scene does not {what} (give it {what}=True, or --roll-deg / "
                "--heave-amplitude)"
            )
        out.append((field, vals))
    return out


def pad_batch(params: Params, multiple: int) -> tuple[Params, int]:
    """(params padded with copies of the last member to a multiple of ``multiple``, the
    original batch size)."""
    b = batch_size(params)
    pad = (-b) % multiple
    if pad:
        params = jax.tree.map(lambda a: jnp.concatenate([a, jnp.repeat(a[-1:], pad, 0)]), params)
    return params, b


def balanced_order(counts, n_dev: int) -> np.ndarray:
    """A permutation of the members [B] that deals them to ``n_dev`` devices of B/n_dev
    members each (the mesh takes them in consecutive runs) so that the devices' step
    totals balance: longest first, each to the device with the least so far that has
    room."""
    counts = np.asarray(counts)
    per = len(counts) // n_dev
    decks = [[] for _ in range(n_dev)]
    totals = np.zeros(n_dev)
    for i in np.argsort(-counts, kind="stable"):
        d = min((d for d in range(n_dev) if len(decks[d]) < per), key=lambda d: totals[d])
        decks[d].append(int(i))
        totals[d] += counts[i]
    return np.asarray([i for deck in decks for i in deck], dtype=np.int64)


def _run_time(calls, n_steps: int) -> float:
    """The run's time [s] at the rate of its chunks after the first (without compilation),
    from ``calls`` [(time, steps done)], NaN with fewer than two."""
    if len(calls) < 2 or calls[-1][1] <= calls[0][1]:
        return float("nan")
    return (calls[-1][0] - calls[0][0]) * n_steps / (calls[-1][1] - calls[0][1])


def _blown_members(blown: dict, order, b: int) -> dict:
    """{member: message} in the caller's order of the batch's blown runs ({run: message},
    the runs in ``order``; padding dropped), each message naming the caller's member."""
    out = {}
    for k, msg in blown.items():
        if order[k] < b:
            out[int(order[k])] = msg.replace(f"member {k},", f"member {int(order[k])},", 1)
    return out


def _period_maxima(t, eta, period, k, held: bool = False):
    """Maxima of eta [T, P] in each of the last k whole periods [k, P]
    (:func:`sphjax.tank.period_windows`); refuses a record of fewer than k periods. NaN for
    a member ``held`` after a blow-up."""
    if held:
        return np.full((k, np.shape(eta)[-1]), np.nan)
    windows = period_windows(t, period, k)
    if len(windows) < k:
        n = len(period_windows(t, period))
        raise ConfigError(f"the run covers {n} periods of {period:.4g} s, fewer than {k}")
    return np.stack([np.max(eta[m], axis=0) for m in windows])


class ProgressBar(Progress):
    """:class:`sphjax.progress.Progress` labelled for a batch of ``members`` (the older name,
    kept): a one-line display with rate and ETA on stderr (or ``stream``)."""

    def __init__(self, members: int, stream=None, width: int = 30, enabled: bool | None = None):
        super().__init__(f"sweep of {members}", stream=stream, width=width, enabled=enabled)
        self.members = members


def _check_sweep_options(duration, member_steps, periods, records_per_period, steady) -> None:
    """Refuse the options of :func:`run_sweep` that no sweep can take."""
    if steady is not None and not (isinstance(steady, int) and 1 <= steady <= periods):
        raise ConfigError(
            f"steady_periods={steady!r} must be a whole number of periods in [1, periods="
            f"{periods:g}] (the last periods the statistics take)"
        )
    if duration not in DURATIONS:
        raise ConfigError(f"duration={duration!r}: choose one of {DURATIONS}")
    if member_steps not in MEMBER_STEPS:
        raise ConfigError(f"member_steps={member_steps!r}: choose one of {MEMBER_STEPS}")
    if not (periods >= 1 and math.isfinite(periods)):
        raise ConfigError(f"periods={periods} must be ≥ 1 (the statistic is per period)")
    if records_per_period < 4:
        raise ConfigError(f"records_per_period={records_per_period} must be ≥ 4")


def _plan(scene, padded, b: int, n_dev: int, member_steps: str, plan):
    """(n_steps, dt, record_every, chunk, counts, order) of a padded batch of ``b`` members:
    each member's own step count (``counts``, the padding held) dealt to the devices so that
    their totals balance, or one count for all (``counts`` None); ``plan`` the periods,
    duration, records per period, dt factor and chunk count."""
    if member_steps == "own":
        n_steps, dt, record_every, chunk, counts = plan_members(scene, padded, *plan)
        counts[b:] = 0  # the padding is held from the start
        return n_steps, dt, record_every, chunk, counts, balanced_order(counts, n_dev)
    n_steps, dt, record_every, chunk = plan_batch(scene, padded, *plan)
    return n_steps, dt, record_every, chunk, None, np.arange(len(dt))


def run_sweep(
    scene: Scene,
    params: Params,
    probes=(0.01, 0.05, 0.5),
    *,
    periods: float = 10.0,
    duration: str = "own",
    records_per_period: int = 100,
    dt_factor: float = 1.0,
    mesh="auto",
    member_block: int | str | None = "auto",
    n_chunks: int = 40,
    progress=None,
    allow_unstable: bool = False,
    omega1: float | None = None,
    rezone_interval: float | None = None,
    member_steps: str = "own",
    steady_periods: int | None = None,
    probe_smoothing: float | None = None,
    on_blowup: str = "hold",
) -> SweepResult:
    """Run the batch ``params`` (from :func:`sweep_params` or :func:`sphjax.stack_params`) of
    the swaying tank ``scene``, recording the elevation at ``probes`` [m from the left wall]
    ``records_per_period`` times per period, and return per-period maxima, mean and std.

    ``mesh``: ``"auto"`` (all visible devices when there are several, else none), ``None``
    (one device, no sharding) or a one-axis :class:`jax.sharding.Mesh`. ``member_block``:
    members vmapped together on a device: ``"auto"`` (1 on a CPU, else all of a device's
    members), ``None`` (all of a device's members) or a number, see :func:`sphjax.run`.
    ``progress(done, total)``: called after each of the ``n_chunks`` chunks.
    ``rezone_interval`` [s]: rezone every member onto the lattice this often
    (:mod:`sphjax.rezone`). ``member_steps``: ``"own"`` (each member takes its own step
    count at its own stable Δt; a member done early is held at no cost in blocks of one,
    and the members are dealt to the devices so that their step totals balance) or
    ``"common"`` (all take the longest member's count, each with its Δt shrunk to fit its
    duration). ``steady_periods``: the statistics (maxima, loads) over the last so many whole
    periods (default: all ``periods``), leaving a start-up transient out. Bad input is refused
    before any compute (:class:`ConfigError`). ``probe_smoothing``: the probes' ℓ [m]
    (default h, :mod:`sphjax.probes`). ``on_blowup``: ``"hold"`` (default) holds a member
    that blows up and lets the others finish (:func:`sphjax.run`; the member is named in
    ``blown``, its statistics NaN); ``"raise"`` ends the sweep at the first blow-up."""
    t0 = time.perf_counter()
    b = batch_size(params)
    if b is None:
        raise ConfigError("run_sweep takes a batch of parameters (sweep_params, stack_params)")
    _check_sweep_options(duration, member_steps, periods, records_per_period, steady_periods)
    member_block = resolve_member_block(member_block)
    probes = tuple(float(p) for p in probes)
    if not probes:
        raise ConfigError("give at least one probe distance [m]")
    check_probes(scene, probes, probe_smoothing)
    check_run(scene, params, allow_unstable=allow_unstable)
    if mesh == "auto":
        mesh = device_mesh() if len(jax.devices()) > 1 else None
    n_dev = 1 if mesh is None else mesh.size
    padded, b = pad_batch(params, n_dev * (member_block or 1))
    plan = (periods, duration, records_per_period, dt_factor, n_chunks)
    n_steps, dt, record_every, chunk, counts, order = _plan(scene, padded, b, n_dev,
                                                            member_steps, plan)  # fmt: skip
    scene = with_rezoning(scene, rezone_interval, dt)
    ordered = jax.tree.map(lambda a: a[order], padded)
    calls = []

    def on_chunk(done, total):
        calls.append((time.perf_counter(), done))
        if progress is not None:
            progress(done, total)

    res = run(
        scene,
        ordered,
        n_steps=n_steps,
        dt=dt[order],
        observe=TankLoads(probes, (), probe_smoothing),
        record_every=record_every,
        chunk_steps=chunk,
        progress=on_chunk,
        allow_unstable=allow_unstable,
        mesh=mesh,
        member_block=member_block,
        member_steps=None if counts is None else counts[order],
        on_blowup=on_blowup,
    )
    back = np.argsort(order)[:b]  # the caller's order, padding dropped
    blown = _blown_members(res.blown, order, b)
    depth = still_depth(scene)
    t = np.asarray(res.records["t"])[back]
    eta = np.asarray(res.records["depth"])[back] - depth
    taken = np.full(b, n_steps) if counts is None else counts[:b]
    period = excitation_period(params)
    k = steady_periods or int(math.floor(periods + 1e-9))
    n_rec = taken // record_every
    maxima = np.stack([_period_maxima(t[i, : n_rec[i]], eta[i, : n_rec[i]], period[i], k,
                                      held=i in blown) for i in range(b)])  # fmt: skip
    loads = _member_loads({key: np.asarray(v)[back] for key, v in res.records.items()},
                          t, n_rec, period, k, scene, params, skip=blown)  # fmt: skip
    w1 = first_mode(scene.length, depth) if omega1 is None else float(omega1)
    return SweepResult(
        params=params,
        omega_ratio=np.asarray(jax.device_get(params.omega), dtype=np.float64) / w1,
        period=period,
        probes=np.asarray(probes),
        t=t,
        eta=eta,
        maxima=maxima,
        mean=maxima.mean(axis=1),
        std=maxima.std(axis=1),
        steps=res.n_steps,
        member_steps=taken,
        dt=np.asarray(dt)[:b],
        periods=float(periods),
        duration=duration,
        n_devices=n_dev,
        member_block=member_block,
        wall_time=time.perf_counter() - t0,
        run_time=_run_time(calls, n_steps),
        n_rebuilds=res.n_rebuilds,
        n_retries=res.n_retries,
        loads=loads,
        blown=blown,
    )


def _member_loads(records: dict, t, n_rec, period, k: int, scene: Scene, params,
                  skip=()) -> dict:  # fmt: skip
    """The loads' statistics of :class:`SweepResult` per member, over its last k periods
    (on a structure, with the damping the liquid adds: :func:`_damping_added`); NaN for the
    members in ``skip`` (those held after a blow-up)."""
    names = ("force_x", "moment", "tank_work")
    if "structure" in records:
        names += ("structure_x", "structure_acc")
    out = {name: np.zeros(len(n_rec)) for name in names}
    for i, n in enumerate(n_rec):
        if i in skip:
            for v in out.values():
                v[i] = np.nan
            continue
        ti = t[i, :n]
        if "structure" in records:  # |X| and the absolute acceleration's |x_g'' + X''|
            s = np.abs(np.asarray(records["structure"])[i, :n])
            out["structure_x"][i] = np.mean(_period_maxima(ti, s[:, :1], period[i], k))
            out["structure_acc"][i] = np.mean(_period_maxima(ti, s[:, 3:], period[i], k))
        fx = np.abs(np.asarray(records["force"])[i, :n, 0])
        out["force_x"][i] = np.mean(_period_maxima(ti, fx[:, None], period[i], k))
        mom = np.abs(np.asarray(records["moment"])[i, :n])
        out["moment"][i] = np.mean(_period_maxima(ti, mom[:, None], period[i], k))
        terms = {key: np.asarray(records[key])[i, :n] for key in ENERGY_KEYS if key in records}
        rows = budget_closure(ti, terms, float(period[i]))[-k:]
        out["tank_work"][i] = np.mean([r["tank_work"] for r in rows]) if rows else np.nan
    if scene.structure:
        out["zeta_added"] = _damping_added(scene, params, out)
    return out


def _damping_added(scene: Scene, params: Params, loads: dict) -> np.ndarray:
    """The damping ratio the liquid adds to the structure, per member [B]: the viscous
    dashpot that would dissipate the liquid's E_d per cycle (``tank_work``) at the tank's
    absolute amplitude X_a = |x_p''| / ω², ζ_a = E_d / (2π M ω_s ω X_a²), M = m_l / μ (NaN
    where μ = 0: the bare structure)."""
    p = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    m_l = p.rho0 * scene.volume * scene.n_particles
    w = p.omega
    x_a = loads["structure_acc"] / (w * w)
    with np.errstate(divide="ignore", invalid="ignore"):
        big_m = np.where(p.mass_ratio > 0, m_l / p.mass_ratio, np.nan)
        return loads["tank_work"] / (2 * np.pi * big_m * p.structure_omega * w * x_a * x_a)


def summary(sw: SweepResult) -> dict:
    """A JSON-ready summary: per member ω/ω1, the parameters swept, Δt, and per probe the
    mean and std of the per-period maxima [m]."""
    p = sw.params
    out = []
    for i in range(len(sw.omega_ratio)):
        m = {
            "omega_ratio": float(sw.omega_ratio[i]),
            "omega": float(np.asarray(p.omega)[i]),
            "amplitude": float(np.asarray(p.amplitude)[i]),
            "mu": float(np.asarray(p.mu)[i]),
            "alpha": float(np.asarray(p.alpha)[i]),
            "period": float(sw.period[i]),
            "dt": float(sw.dt[i]),
            "steps": int(sw.member_steps[i]),
            "roll": float(np.asarray(p.roll)[i]),
            "heave": float(np.asarray(p.heave)[i]),
            "mass_ratio": float(np.asarray(p.mass_ratio)[i]),
            "structure_omega": float(np.asarray(p.structure_omega)[i]),
            "pivot": [float(v) for v in np.asarray(p.pivot)[i]],
            "loads": {key: float(v[i]) for key, v in sw.loads.items()},
            "probes": {
                f"{xp:g}": {
                    "per_period_max": [float(v) for v in sw.maxima[i, :, j]],
                    "mean": float(sw.mean[i, j]),
                    "std": float(sw.std[i, j]),
                }
                for j, xp in enumerate(sw.probes)
            },
        }
        out.append(m)
    return {
        "members": out,
        "steps": sw.steps,
        "periods": sw.periods,
        "duration": sw.duration,
        "n_devices": sw.n_devices,
        "member_block": sw.member_block,
        "wall_time_s": sw.wall_time,
        "run_time_s": sw.run_time,
        "n_rebuilds": sw.n_rebuilds,
        "n_retries": sw.n_retries,
        "blown": {str(i): msg for i, msg in sorted(sw.blown.items())},
    }


def write_sweep(path, scene: Scene, sw: SweepResult, meta: dict | None = None) -> None:
    """Write a sweep (atomically, with the format and package versions): the scene (JSON),
    every parameter per member (``params/*`` [B, ...]), ω/ω1, period, Δt, steps, the probe series
    (``records/t`` [B, T], ``records/elevation`` [B, T, P], ``records/probe_x`` [P]) and the
    statistic (``stats/maxima`` [B, k, P], ``stats/mean``, ``stats/std`` [B, P])."""
    s = summary(sw)
    info = {k: v for k, v in s.items() if k != "members"}
    info.update(meta or {})
    with atomic_h5(path) as f:
        f.attrs["kind"] = SWEEP_KIND
        f.attrs["scene"] = json.dumps(scene_to_dict(scene))
        f.attrs["meta"] = json.dumps(info)
        g = f.create_group("params")
        for field in dataclasses.fields(sw.params):
            g.create_dataset(field.name, data=np.asarray(getattr(sw.params, field.name)))
        m = f.create_group("members")
        m.create_dataset("steps", data=np.asarray(sw.member_steps))
        for k in ("omega_ratio", "period", "dt"):
            m.create_dataset(k, data=np.asarray(getattr(sw, k)))
        r = f.create_group("records")
        r.create_dataset("t", data=sw.t, compression="gzip")
        r.create_dataset("elevation", data=sw.eta, compression="gzip")
        r.create_dataset("probe_x", data=sw.probes)
        st = f.create_group("stats")
        for k in ("maxima", "mean", "std"):
            st.create_dataset(k, data=np.asarray(getattr(sw, k)))
        for k, v in sw.loads.items():  # force_x, moment, tank_work [B]
            st.create_dataset(k, data=np.asarray(v))


def is_sweep_file(path) -> bool:
    with h5py.File(path, "r") as f:
        return f.attrs.get("kind") == SWEEP_KIND


def read_sweep(path) -> dict:
    """Read a file of :func:`write_sweep` (refuses other kinds and format versions): a dict
    with sphjax_version, scene, meta, params, members, records and stats (numpy)."""
    with h5py.File(path, "r") as f:
        ver, kind = f.attrs.get("format_version"), f.attrs.get("kind")
        if ver != FORMAT_VERSION or kind != SWEEP_KIND:
            raise ValueError(
                f"{path}: not a sphjax sweep of format version {FORMAT_VERSION} (found "
                f"kind={kind!r}, version {ver!r})"
            )
        out = read_header(f)
        for name in ("params", "members", "records", "stats"):
            out[name] = read_group(f, name)
        return out
