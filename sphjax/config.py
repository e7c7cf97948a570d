"""Static scenes and traced parameters.

Two kinds of configuration, never mixed:

- :class:`Scene` is static (hashable, a compile-time constant): geometry, resolution, kernel,
  wall condition and which terms exist. Changing it recompiles.
- :class:`Params` is a pytree of arrays that is traced: the physical parameters one sweeps over
  with ``jax.vmap`` and differentiates. New values never recompile.

Both are validated once, at construction; nothing derived is ever written back (derived
quantities such as h or the particle volume are properties).
"""

from __future__ import annotations

import dataclasses
import enum
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .kernels import Kernel, support_factor

__all__ = [
    "Wall",
    "WallCondition",
    "Viscosity",
    "GhostPressure",
    "Start",
    "Block",
    "Scene",
    "Params",
    "ConfigError",
]

# The largest liquid-to-structure mass ratio μ: the structure feels the liquid's force of the
# step before (an explicit coupling), whose error is amplified by up to μ each step (the
# liquid's added mass, at most its whole mass, over the structure's), so μ < 1 is needed
# for stability; half of that keeps a margin. Dampers use 1-5 %.
MASS_RATIO_MAX = 0.5


class ConfigError(ValueError):
    """Raised before any compute when a scene or a parameter set is invalid."""


class Wall(enum.IntEnum):
    """The walls of the rectangular domain [0, length] × [0, height]."""

    LEFT = 0  # x = 0
    RIGHT = 1  # x = length
    BOTTOM = 2  # y = 0
    TOP = 3  # y = height


class WallCondition(enum.Enum):
    """Tangential velocity of the ghost particles (the normal one is always mirrored)."""

    FREE_SLIP = "free-slip"  # ghost tangential velocity equals the fluid's
    NO_SLIP = "no-slip"  # ghost tangential velocity zero (the wall's): the paper's choice
    NO_SLIP_TAKEDA = "no-slip-takeda"  # opposite of the fluid's (Takeda et al. 1994)


class Viscosity(enum.Enum):
    """Which viscous term exists in the momentum equation."""

    NONE = "none"
    CLEARY = "cleary"  # physical μ through Cleary's term (eq. 2)
    ARTIFICIAL = "artificial"  # Monaghan's artificial viscosity with factor α (ν ≈ α h c_s / 8)
    MORRIS = "morris"  # physical μ through Morris, Fox & Zhu (1997)'s term (no bulk part)


class GhostPressure(enum.Enum):
    """Pressure given to ghost particles.

    ``HYDROSTATIC`` (default) adds the body-force head between a fluid particle and its image,
    P_g = P_b + ρ_b f·(x_g − x_b), which imposes the wall's Neumann condition ∂P/∂n = ρ f·n
    (Colagrossi & Landrini 2003; Marrone et al. 2011). ``MIRROR`` copies P_b unchanged.
    """

    HYDROSTATIC = "hydrostatic"
    MIRROR = "mirror"


class Start(enum.Enum):
    """How a swaying-tank run starts (the paper does not say; a run records it).

    The liquid always starts on the lattice with a flat surface and hydrostatic density.
    """

    TANK_REST = "tank-rest"  # at rest relative to the tank; the tank moves as x_T = A sin(ωt)
    LAB_REST = "lab-rest"  # at rest in the laboratory: uniform −x_T'(0) = −Aω in the tank frame
    RAMP = "ramp"  # at rest; x_T = A r(t) sin(ωt), r rising smoothly 0 → 1 over ramp_periods


@dataclasses.dataclass(frozen=True)
class Block:
    """A rectangle of fluid [x0, x1] × [y0, y1] filled on a lattice of spacing dx [m]."""

    x0: float
    y0: float
    x1: float
    y1: float


def _as_enum(enum_type, value, field):
    if isinstance(value, enum_type):
        return value
    try:
        return enum_type(value)
    except ValueError:
        choices = ", ".join(repr(m.value) for m in enum_type)
        raise ConfigError(f"{field}={value!r} is not one of {choices}") from None


@dataclasses.dataclass(frozen=True)
class Scene:
    """A static case: the domain, the fluid, the resolution and the model terms.

    The domain is the rectangle [0, length] × [0, height] [m]. Walls listed in ``walls`` get
    ghost particles; with ``periodic_x`` the domain is periodic in x (no side walls).

    ``start`` says how a swaying tank starts (:class:`Start`); it is static because
    ``Start.RAMP`` adds terms to the body force (a scene without the ramp traces none) and
    ``Start.LAB_REST`` sets the initial velocity. ``ramp_periods`` (N > 0, in periods 2π/ω)
    is used only with ``Start.RAMP``.
    """

    length: float
    height: float
    fluid: tuple[Block, ...]
    dx: float
    walls: frozenset = frozenset(Wall)
    periodic_x: bool = False
    kernel: Kernel = Kernel.GAUSSIAN
    h_factor: float = 1.33
    wall_condition: WallCondition = WallCondition.NO_SLIP
    viscosity: Viscosity = Viscosity.CLEARY
    ghost_pressure: GhostPressure = GhostPressure.HYDROSTATIC
    sway: bool = False  # the tank sways: x_p = A sin(ωt + φ_x) (sphjax.motion)
    heave: bool = False  # the tank heaves: y_p = A_y sin(ωt + φ_y)
    roll: bool = False  # the tank rolls about params.pivot: θ = Θ sin(ωt + φ_θ)
    motion_samples: int = 0  # > 0: the motion is a time series of this many samples
    structure: bool = False  # the tank rides a 1-DOF structure (sphjax.structure); sway: the ground
    skin: float = 0.5  # neighbour-list skin, in units of dx (chosen by benchmarks/bench_engine.py)
    start: Start = Start.TANK_REST  # how a swaying run starts (needs ``sway`` unless TANK_REST)
    ramp_periods: float = 2.0  # with Start.RAMP: ramp duration in excitation periods 2π/ω
    density_diffusion: bool = False  # δ-SPH term in the continuity equation (params.diffusion)
    shifting: bool = False  # particle shifting after each step (params.shift)
    rezone_every: int = 0  # steps between rezonings onto the lattice (sphjax.rezone); 0: never

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)
        set_("kernel", _as_enum(Kernel, self.kernel, "kernel"))
        set_("wall_condition", _as_enum(WallCondition, self.wall_condition, "wall_condition"))
        set_("viscosity", _as_enum(Viscosity, self.viscosity, "viscosity"))
        set_("ghost_pressure", _as_enum(GhostPressure, self.ghost_pressure, "ghost_pressure"))
        set_("start", _as_enum(Start, self.start, "start"))
        set_("walls", frozenset(Wall(w) for w in self.walls))
        set_("fluid", tuple(b if isinstance(b, Block) else Block(*b) for b in self.fluid))
        for name in ("length", "height", "dx", "h_factor"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name}={v!r} must be a finite number > 0 [m]")
        if not (isinstance(self.rezone_every, int) and self.rezone_every >= 0):
            raise ConfigError(
                f"rezone_every={self.rezone_every!r} must be a whole number of steps ≥ 0 (0: never)"
            )
        if self.skin < 0:
            raise ConfigError(f"skin={self.skin!r} must be ≥ 0 (in units of dx)")
        if self.start is not Start.TANK_REST and not self.moving:
            raise ConfigError(
                f"start={self.start.value!r} describes a moving tank: it needs sway, heave or "
                "roll (without motion the tank and laboratory frames coincide)"
            )
        if self.roll and self.periodic_x:
            raise ConfigError("a domain periodic in x cannot roll: use walls on all sides")
        if self.structure and (self.heave or self.roll):
            raise ConfigError(
                "a tank on a structure moves with it horizontally: drop heave and roll, or the "
                "structure"
            )
        if self.structure and not {Wall.LEFT, Wall.RIGHT} <= self.walls:
            raise ConfigError("a tank on a structure needs its LEFT and RIGHT walls")
        if not (isinstance(self.motion_samples, int) and self.motion_samples >= 0):
            raise ConfigError(f"motion_samples={self.motion_samples!r} must be a whole number ≥ 0")
        if self.motion_samples == 1:
            raise ConfigError("motion_samples=1: a motion series needs at least 2 samples")
        rp = self.ramp_periods
        if not (isinstance(rp, int | float) and math.isfinite(rp) and rp > 0):
            raise ConfigError(f"ramp_periods={rp!r} must be a finite number > 0 (periods)")
        if self.periodic_x and (self.walls & {Wall.LEFT, Wall.RIGHT}):
            raise ConfigError("a domain periodic in x cannot have LEFT or RIGHT walls")
        if self.periodic_x and self.length < 2 * self.cutoff:
            raise ConfigError(
                f"periodic length {self.length} m is shorter than two neighbour cutoffs "
                f"({2 * self.cutoff:.4g} m): use a longer domain or a smaller dx"
            )
        if not self.fluid:
            raise ConfigError("a scene needs at least one fluid block")
        for b in self.fluid:
            if not (0 <= b.x0 < b.x1 <= self.length and 0 <= b.y0 < b.y1 <= self.height):
                raise ConfigError(
                    f"fluid block {b} lies outside the domain [0, {self.length}] × "
                    f"[0, {self.height}] m"
                )
            for lo, hi, axis in ((b.x0, b.x1, "x"), (b.y0, b.y1, "y")):
                n = (hi - lo) / self.dx
                if abs(n - round(n)) > 1e-6 * max(1.0, n) or round(n) < 1:
                    raise ConfigError(
                        f"fluid block extent {hi - lo:.6g} m in {axis} is not a whole number "
                        f"of dx = {self.dx} m ({n:.4f} cells): the lattice would change the "
                        f"volume; choose dx = {(hi - lo) / max(1, round(n)):.6g} m"
                    )

    # ---- derived, never stored -------------------------------------------------------
    @property
    def moving(self) -> bool:
        """Whether the tank moves at all (sway, heave, roll, or on a structure)."""
        return self.sway or self.heave or self.roll or self.structure

    @property
    def h(self) -> float:
        """Smoothing length h = h_factor · dx [m]."""
        return self.h_factor * self.dx

    @property
    def support(self) -> float:
        """Kernel support radius [m] (3h for the Gaussian, 2h for Wendland C2)."""
        return support_factor(self.kernel) * self.h

    @property
    def cutoff(self) -> float:
        """Neighbour-list radius [m]: support plus skin."""
        return self.support + self.skin * self.dx

    @property
    def volume(self) -> float:
        """Particle volume V0 = dx² [m²] (2D: per metre of span); mass is ρ0 V0."""
        return self.dx * self.dx

    @property
    def n_particles(self) -> int:
        return sum(self.block_shape(b)[0] * self.block_shape(b)[1] for b in self.fluid)

    def block_shape(self, b: Block) -> tuple[int, int]:
        return round((b.x1 - b.x0) / self.dx), round((b.y1 - b.y0) / self.dx)

    def lattice(self) -> np.ndarray:
        """Initial positions [n_particles, 2] at cell centres of each block (float64 numpy)."""
        pts = []
        for b in self.fluid:
            nx, ny = self.block_shape(b)
            xs = b.x0 + (np.arange(nx) + 0.5) * self.dx
            ys = b.y0 + (np.arange(ny) + 0.5) * self.dx
            gx, gy = np.meshgrid(xs, ys, indexing="xy")
            pts.append(np.stack([gx.ravel(), gy.ravel()], axis=1))
        return np.concatenate(pts, axis=0)

    def replace(self, **changes) -> Scene:
        return dataclasses.replace(self, **changes)


def _fmt(arr) -> str:
    """A parameter value as a user typed it (float32 printed to 6 significant digits)."""
    arr = np.asarray(arr)
    if arr.ndim == 0:
        return f"{float(arr):.6g}"
    return np.array2string(arr, precision=6)


def _is_concrete(x) -> bool:
    return not isinstance(x, jax.core.Tracer)


class Params(eqx.Module):
    """Traced physical parameters (SI units). Build with :meth:`Params.make`.

    Fields (all arrays; scalars unless noted):
      rho0: reference density ρ0 [kg/m³]
      mu: dynamic viscosity μ [Pa s] (used by ``Viscosity.CLEARY``)
      alpha: Monaghan artificial-viscosity factor α [-] (used by ``Viscosity.ARTIFICIAL``)
      c_s: numerical sound speed [m/s]
      gravity: constant body force [2] [m/s²], e.g. (0, −9.81)
      amplitude, omega: sway x_p = A sin(ωt + φ_x) [m], [rad/s]; ω is also the frequency of
        heave and roll (used when ``scene.moving``)
      heave: heave amplitude A_y [m] of y_p = A_y sin(ωt + φ_y) (used when ``scene.heave``)
      roll: roll amplitude Θ [rad] of θ = Θ sin(ωt + φ_θ), counter-clockwise positive (used
        when ``scene.roll``)
      phase: (φ_x, φ_y, φ_θ) [3] [rad], the phases of sway, heave and roll
      pivot: the point the tank rolls about [2] [m], in tank coordinates (used when
        ``scene.roll``); sway and heave move it
      series, series_t0, series_dt: a motion given as a time series (``scene.motion_samples``
        > 0, :mod:`sphjax.series`): the cubic B-spline coefficients [3, S + 2] of
        (x_p [m], y_p [m], θ [rad]) on samples from t0 [s] every dt [s]
      structure_omega, structure_damping, mass_ratio, structure_force: the structure the tank
        rides (``scene.structure``, :mod:`sphjax.structure`): its natural frequency ω_s =
        √(k/M) [rad/s], damping ratio ζ_s = c / (2 M ω_s) [-], the liquid's mass over the
        structure's μ = m_l / M [-], and the amplitude F0/M [m/s²] of a harmonic force
        F0 sin(ωt + φ_x) on it (ramped as the sway)
      structure_state: the structure's (X, X', X'') [3] [m, m/s, m/s²] relative to the ground
        at the time a function is evaluated at: not an input, but written by the integrator
        from :attr:`sphjax.state.State.structure` (:func:`sphjax.structure.bind`)
      wall_velocity: tangential velocity of each wall [4] [m/s] (LEFT, RIGHT, BOTTOM, TOP)
      eps: the ε of eq. 2 that keeps 1/(r² + ε h²) finite [-]
      diffusion: the δ of δ-SPH density diffusion [-] (used when ``scene.density_diffusion``)
      shift: the A of particle shifting, D = A h |v| Δt [-] (used when ``scene.shifting``)
    """

    rho0: jax.Array
    mu: jax.Array
    alpha: jax.Array
    c_s: jax.Array
    gravity: jax.Array
    amplitude: jax.Array
    omega: jax.Array
    heave: jax.Array
    roll: jax.Array
    phase: jax.Array
    pivot: jax.Array
    series: jax.Array
    series_t0: jax.Array
    series_dt: jax.Array
    structure_omega: jax.Array
    structure_damping: jax.Array
    mass_ratio: jax.Array
    structure_force: jax.Array
    structure_state: jax.Array
    wall_velocity: jax.Array
    eps: jax.Array
    diffusion: jax.Array
    shift: jax.Array

    @classmethod
    def make(
        cls,
        *,
        rho0=1000.0,
        mu=0.0,
        alpha=0.0,
        c_s=15.0,
        gravity=(0.0, -9.81),
        amplitude=0.0,
        omega=0.0,
        heave=0.0,
        roll=0.0,
        phase=(0.0, 0.0, 0.0),
        pivot=(0.0, 0.0),
        series=((0.0, 0.0),) * 3,
        series_t0=0.0,
        series_dt=1.0,
        structure_omega=1.0,
        structure_damping=0.0,
        mass_ratio=0.0,
        structure_force=0.0,
        structure_state=(0.0, 0.0, 0.0),
        wall_velocity=(0.0, 0.0, 0.0, 0.0),
        eps=0.01,
        diffusion=0.1,
        shift=2.0,
        dtype=None,
    ) -> Params:
        """Parameters as arrays of ``dtype`` (default: JAX's default float, float32 unless
        the user has enabled x64)."""
        dtype = jnp.dtype(dtype) if dtype is not None else jnp.result_type(float)
        a = lambda v: jnp.asarray(v, dtype=dtype)
        return cls(
            rho0=a(rho0),
            mu=a(mu),
            alpha=a(alpha),
            c_s=a(c_s),
            gravity=a(gravity),
            amplitude=a(amplitude),
            omega=a(omega),
            heave=a(heave),
            roll=a(roll),
            phase=a(phase),
            pivot=a(pivot),
            series=a(series),
            series_t0=a(series_t0),
            series_dt=a(series_dt),
            structure_omega=a(structure_omega),
            structure_damping=a(structure_damping),
            mass_ratio=a(mass_ratio),
            structure_force=a(structure_force),
            structure_state=a(structure_state),
            wall_velocity=a(wall_velocity),
            eps=a(eps),
            diffusion=a(diffusion),
            shift=a(shift),
        )

    def __check_init__(self):
        checks = (
            ("rho0", lambda v: v > 0, "> 0 [kg/m³]"),
            ("c_s", lambda v: v > 0, "> 0 [m/s]"),
            ("mu", lambda v: v >= 0, "≥ 0 [Pa s]"),
            ("alpha", lambda v: v >= 0, "≥ 0"),
            ("eps", lambda v: v > 0, "> 0"),
            ("amplitude", lambda v: v >= 0, "≥ 0 [m]"),
            ("omega", lambda v: v >= 0, "≥ 0 [rad/s]"),
            ("heave", lambda v: v >= 0, "≥ 0 [m]"),
            ("roll", lambda v: (v >= 0) & (v < math.pi / 2), "in [0, π/2) [rad]"),
            ("phase", lambda v: v == v, "[rad]"),
            ("pivot", lambda v: v == v, "[m]"),
            ("series", lambda v: v == v, ""),
            ("series_dt", lambda v: v > 0, "> 0 [s]"),
            ("structure_omega", lambda v: v > 0, "> 0 [rad/s]"),
            ("structure_damping", lambda v: v >= 0, "≥ 0"),
            (
                "mass_ratio",
                lambda v: (v >= 0) & (v < MASS_RATIO_MAX),
                f"in [0, {MASS_RATIO_MAX:g}) (the explicit coupling's bound: sphjax.structure)",
            ),
            ("structure_force", lambda v: v == v, "[m/s²]"),
            ("structure_state", lambda v: v == v, ""),
            ("diffusion", lambda v: v >= 0, "≥ 0"),
            ("shift", lambda v: v >= 0, "≥ 0"),
        )
        for name, ok, what in checks:
            v = getattr(self, name)
            if _is_concrete(v):
                arr = np.asarray(v)
                if not np.all(np.isfinite(arr)) or not np.all(ok(arr)):
                    raise ConfigError(f"{name}={_fmt(arr)} must be finite and {what}")
        for name, shape in (("gravity", (2,)), ("wall_velocity", (4,)), ("phase", (3,)),
                            ("pivot", (2,)), ("structure_state", (3,))):  # fmt: skip
            v = getattr(self, name)
            if _is_concrete(v) and np.shape(v)[-1:] != shape:
                raise ConfigError(f"{name} must have trailing shape {shape}, got {np.shape(v)}")

    @property
    def dtype(self):
        return self.rho0.dtype

    def replace(self, **changes) -> Params:
        """A copy with some fields changed (values converted to this set's dtype)."""
        new = {k: jnp.asarray(v, dtype=self.dtype) for k, v in changes.items()}
        return dataclasses.replace(self, **new)  # re-runs the validation


def batch_size(params: Params) -> int | None:
    """Leading batch size of a stacked parameter set, or None for a single one."""
    return params.rho0.shape[0] if params.rho0.ndim == 1 else None
