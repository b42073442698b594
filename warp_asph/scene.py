"""Scene files: TOML into a validated, typed ``Scene``.

Every problem is a ``SceneError`` naming the key (``fluid.block[0].min``) and
the problem in one line; the command line turns it into exit code 2.  Unknown
keys are errors (a typo must not silently fall back to a default).
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


#: more output frames than this (end_time x fps) is taken for a typo, not a run
MAX_FRAMES = 1_000_000
#: largest [fluid] jitter, a share of the particle spacing
MAX_JITTER = 0.25


class SceneError(ValueError):
    """Bad scene input: ``key`` and ``problem``, printed as one line."""

    def __init__(self, key: str, problem: str):
        super().__init__(f"{key}: {problem}")
        self.key = key
        self.problem = problem


@dataclass
class Box:
    min: tuple[float, ...]
    """lower corner [m]"""
    max: tuple[float, ...]
    """upper corner [m]"""
    velocity: tuple[float, ...] | None = None
    """initial velocity [m/s] (fluid shapes only)"""
    velocity_gradient: tuple[tuple[float, ...], ...] | None = None
    """initial velocity gradient G [1/s], rows d v_k / d x (fluid shapes only): the velocity at x is
    velocity + G (x - c), c the box's centre (None: uniform velocity)"""


@dataclass
class Sphere:
    center: tuple[float, ...]
    """centre [m]"""
    radius: float
    """radius [m]"""
    velocity: tuple[float, ...] | None = None
    """initial velocity [m/s]"""
    velocity_gradient: tuple[tuple[float, ...], ...] | None = None
    """initial velocity gradient G [1/s], rows d v_k / d x: the velocity at x is velocity + G (x - center)
    (None: uniform velocity; Monaghan's elliptical drop is G = diag(-A0, A0))"""


def shape_velocity(shape: Box | Sphere, x):
    """Initial velocity of a fluid shape at the points x (n, d) [m/s]: velocity + G (x - c), with c the
    sphere's centre or the box's centre and G the shape's velocity_gradient (absent: uniform)."""
    x = np.asarray(x, dtype=np.float64)
    v = np.broadcast_to(np.asarray(shape.velocity, dtype=np.float64), x.shape).copy()
    if shape.velocity_gradient is not None:
        c = np.asarray(shape.center if isinstance(shape, Sphere) else 0.5 * (np.asarray(shape.min) + np.asarray(shape.max)), dtype=np.float64)
        v += (x - c) @ np.asarray(shape.velocity_gradient, dtype=np.float64).T
    return v


@dataclass
class MeshObstacle:
    """A static obstacle from a triangle mesh (mesh_boundary.py)."""

    mesh: str
    """path of the OBJ or USD file (relative to the scene file in TOML; stored resolved)"""
    scale: tuple[float, ...]
    """per-axis scale applied to the file's coordinates (before translate)"""
    translate: tuple[float, ...]
    """offset added after scaling [m]"""
    prim: str | None = None
    """USD only: the prim under which every UsdGeom.Mesh is taken (default: the whole stage)"""


@dataclass
class Emitter:
    """An inflow (emitters.py): layers of particles on a lattice enter through a box face or a disc."""

    shape: str
    """"box" (min, max; velocity along one axis: the box's upstream face emits) or "disc" (center, radius, normal)"""
    velocity: tuple[float, ...]
    """velocity of the emitted fluid [m/s]; the inflow is area * (velocity . normal) per second"""
    min: tuple[float, ...] | None = None
    """box: lower corner [m]"""
    max: tuple[float, ...] | None = None
    """box: upper corner [m]"""
    center: tuple[float, ...] | None = None
    """disc: centre [m]"""
    radius: float | None = None
    """disc: radius [m] (2-D: half the length of the emitting segment)"""
    normal: tuple[float, ...] | None = None
    """disc: direction of the disc's normal (default: along velocity)"""
    start: float = 0.0
    """time the emission starts [s]"""
    end: float | None = None
    """time the emission stops [s] (default: never)"""


@dataclass
class SimulationConfig:
    dimension: int
    """2 or 3"""
    domain_min: tuple[float, ...]
    """lower corner of the closed box of walls [m]"""
    domain_max: tuple[float, ...]
    """upper corner of the closed box of walls [m]"""
    gravity: tuple[float, ...]
    """gravitational acceleration [m/s^2]"""
    end_time: float = 1.0
    """simulated duration [s]"""
    fps: float = 50.0
    """output frames per second [1/s]"""
    max_particles: int = 50_000_000
    """refuse scenes that would seed more particles than this"""


@dataclass
class FluidConfig:
    spacing: float
    """particle spacing [m]; with adaptivity, of the finest particles"""
    rest_density: float = 1000.0
    """rho_0 [kg/m^3]"""
    viscosity: float = 0.01
    """XSPH viscosity coefficient (dimensionless, 0 = inviscid); see iisph.py"""
    initial_pressure: str = "hydrostatic"
    """pressure the first solve starts from: "hydrostatic" (rho_0 |g| depth for fluid resting on a
    wall or obstacle, 0 elsewhere; hydrostatic.py) or "zero".  With "zero" a column more than
    about 100 particles tall released from rest explodes in its first frames (docs/validation.md,
    "Step control"), unless [solver] dt_start is small"""
    jitter: float = 0.0
    """random displacement of every seeded particle, uniform within +-jitter of its own spacing on each
    axis (0 <= jitter <= 0.25; a fixed seed, so a scene always seeds the same particles).  A square
    lattice resists strong anisotropic strain: Monaghan's elliptical drop seeded on one ends 5 % too
    wide at R/40, and with jitter 0.15 within 0.7 % (docs/validation.md, "Elliptical drop")"""
    blocks: list[Box] = field(default_factory=list)
    spheres: list[Sphere] = field(default_factory=list)


@dataclass
class SolverConfig:
    tolerance: float = 0.001
    """IISPH stop criterion: average density error, as a fraction of rho_0"""
    max_iterations: int = 100
    """upper bound on pressure iterations per step"""
    dt_growth: float = 1.1
    """largest ratio of a step to the one before (>= 1); a solve that ends at max_iterations halves
    the next step instead, and one that needed at least half of max_iterations caps it at 0.8 x
    (iisph.dt_control_kernel, BUSY_SOLVE_SHARE / BUSY_SOLVE_SHRINK)"""
    dt_start: float = 0.0
    """largest first step [s] (0: dt_max).  Columns more than about 100 particles tall started from
    zero pressure ([fluid] initial_pressure = "zero") want 0.01 sqrt(h_min / |g|) (0.24 ms at
    spacing 2.5 mm): their first steps at dt_max compress the floor layers beyond what the solve,
    stopping on the average error, removes, and the run explodes (docs/validation.md, "Step
    control").  The default hydrostatic start needs none.  Not the default: an adaptive tank
    started with it sloshed at 2 m/s (p99) for its first 0.3 s (its sampled density error, removed
    within the first steps, moves particles at error x h / dt)."""
    min_iterations: int = 2
    """lower bound on pressure iterations per step"""
    relaxation: float = 0.5
    """Jacobi relaxation omega (Ihmsen et al.'s 0.5).  Larger values can make the sweep
    diverge: on a 2-D tank 20 particles deep 0.6 and 0.7 held, 0.8 diverged in the third
    step (the run then stops, runner.DIVERGED_ERROR); the 2-D dam break example (CFL 0.2)
    blew up with 0.6 (front 112 % ahead at T = 1.63) and 0.7 (T = 1.19), session 6"""
    chebyshev: float = 0.0
    """rho_s, the estimated spectral radius of the relaxed Jacobi sweep, for Chebyshev semi-iterative
    acceleration of the pressure solve (iisph.chebyshev_weight; Golub & Varga 1961, Wang 2015);
    0 = off, the plain sweeps of SPEC 5.  The same stop criterion in fewer sweeps (docs/performance.md,
    session 19)"""
    chebyshev_start: int = 2
    """plain sweeps before the Chebyshev weights start (iisph.chebyshev_weight), at least 1.  2, so
    that a step that converges in the minimum two sweeps (most adaptive steps) ends on a plain
    one: with 1 every such step ended on a sweep extrapolated by 2 / (2 - rho_s^2), and the 2-D
    adaptive dam break at 1:100 split 100 x as often (6,191 against 62) and its front ran 14 %
    ahead, 49 % at the finest spacing (H200 suite, docs/performance.md, session 20)"""
    warm_start: float = 0.5
    """initial pressure of a step as a fraction of the previous step's (SPEC 5, Ihmsen et al.).
    Default 0.5 in 2-D (the SPEC's 1/2) and 0.7 in 3-D (WARM_START_DEFAULT; this dataclass field
    is the 2-D value).  Measured (CPU, docs/validation.md "Warm start in 3-D", session 24): in
    3-D 0.7 takes 22 % fewer sweeps on the 20 k dam break (6.19 -> 4.83 per step, the front within
    0.3 %) and 30-36 % fewer in tanks 8-30 particles deep, which settle as with 0.5; 0.8 leaves
    the 3-D test tank moving (p99 0.14 sqrt(g H)).  In 2-D already 0.6 leaves the test tank
    moving (p99 0.015 sqrt(g H) against 0.002).  1.0 takes 31 % fewer iterations on the 2-D dam
    break but the hydrostatic tanks no longer come to rest (docs/performance.md)"""
    density_relaxation: float = 1.0
    """kappa: share of the current density error the pressure removes within one step
    (source term rho_i - (1 - kappa) clamp(rho_i - rho_0, +-5 tolerances) + dt div v, after
    Asai et al. 2012; iisph.py).
    1.0 is the original IISPH source term, the fastest for moving fluid.  Scenes that must
    settle (pools, tanks) want 0.3: with 1.0 a 2-D tank 20 particles deep keeps jittering
    (floor layer at 0.4-0.8 m/s), with 0.3 it is at rest, at about 2.5 x the iterations;
    on the 2-D dam break 0.3 costs 2.2 x the wall time at the same front error and ends
    most steps above the tolerance (docs/validation.md)"""
    wall_density_relaxation: float = 1.0
    """kappa within one support radius of a wall, where smaller than density_relaxation
    (iisph.particle_kappa; 1 = off, SPEC 5's source term there too).  The one-step correction
    is unstable in the wall layer of a deep resting pool: the mirrored wall pressure (SPEC 6)
    moves a floor particle by its own pressure, which hardly changes its own density, and an
    odd-even mode along the floor grows (a 2-D tank 20 particles deep: floor layer at
    0.2-0.5 m/s after 1 s).  0.5 brings that tank to rest at 24 sweeps per step where
    density_relaxation = 0.3 takes 43; on the 2-D dam break it costs 17 % more sweeps (0.6
    does not settle the tank).  With it the average error a step ends on may exceed the
    tolerance by about 1 % (the exit test of iisph.pressure_convergence_kernel).  Off by
    default: with it the same tank started from zero pressure at Jacobi relaxation 0.8, which
    holds without it, no longer converges (docs/validation.md, "Deep tanks")"""
    cfl: float = 0.2
    """CFL factor lambda: dt = lambda min_i h_i / |v_i| (SPEC 5; h_i the support radius, about
    2.2 spacings in 3-D and 2.5 in 2-D, so 0.2 moves the fastest particle about 0.45 spacings per
    step).  0.4 (0.9-1 spacing per step) held at coarse spacings, where dt_max limited the step,
    but a 3-D column 110 particles tall (spacing 7.2 mm, dt at dt_max = 5 ms: 0.7 spacings
    per step) clumped at its floor and exploded at t = 0.04 s, as the 500 k and 1 M runs of
    the GPU suite crashed; 0.2 held there (finer columns also need gravity_cfl), and on the
    2-D dam break example it took 25 % less wall time (fewer iterations per step) at the same
    front error (docs/validation.md)"""
    gravity_cfl: float = 0.0
    """C of a second step limit, dt <= C sqrt(h_min / |g|) (h_min: the finest support radius;
    0 = off, the default; solver.Solver.dt_max).  The CFL condition bounds the motion by the
    velocity at the start of a step, about zero in a fluid at rest or just released, while
    within the step gravity compresses it by g dt^2.  Measured on a 3-D column (0.4 x 0.8 m,
    CPU): at spacing 4.6 mm it exploded at t = 0.02 s with dt = 5 ms (C = 0.16) and held with
    C = 0.07; at 12.4 mm, dt = 5 ms (C = 0.09) held (docs/validation.md).  Fine 3-D scenes
    (spacing under about 8 mm, 500 k particles and more in a 0.8 m column) want 0.07.  It is
    not the default yet: with it, settled tanks whose step it shortens rest at a
    step-dependent pressure (a 2-D tank on a mesh floor at 0.70 of rho_0 g d with 2.5 ms steps
    against 0.99 with 5 ms, 0.97-1.04 at 2.5 ms with tolerance 0.01 %): the density stop
    criterion admits a pressure error ~ tolerance / dt^2; gravity_tolerance caps it"""
    gravity_tolerance: float = 0.0
    """alpha of a cap on the stop criterion: the tolerance becomes min(tolerance, alpha |g| dt^2 /
    h_min) (0 = off, the default).  A pressure whose acceleration is off by da leaves a density
    error of about da dt^2 / h, so the density tolerance alone admits an acceleration error of
    about tolerance h / dt^2, which at short steps is of the order of g: a settled 2-D tank on a
    mesh floor with 2.5 ms steps swung between 0.62 and 1.69 of rho_0 g d from one snapshot to
    the next (3.4 iterations per step), with alpha = 0.2 between 0.93 and 1.10 (11.8 iterations,
    as with 5 ms steps), and with density_relaxation 0.3 as well 0.96-1.05.  Off by default: on
    the 2-D dam break example (steps of 1-2 ms, CFL-limited) it cost 2.5 x the wall time for
    the same front.  Settling scenes with short steps (gravity_cfl, a small dt_max) want it
    (docs/validation.md; tests/test_stop_criterion.py)"""
    dt_min: float = 1.0e-6
    """smallest time step [s]"""
    dt_max: float = 0.005
    """largest time step [s]"""
    velocity_floor: float = 0.1
    """speed [m/s] below which the CFL condition no longer grows dt"""
    grad_h: bool = False
    """use Omega of SPEC (7); false (default) sets Omega = 1.  With h from the mass alone
    (SPEC 1 with rho_0) dh/drho = 0, and the measured hydrostatic pressure is closer to
    rho_0 g d without it (docs/validation.md: 2-D 0.95-0.98 with, 0.99-1.02 without)."""


#: [solver] warm_start when the scene leaves it out, per dimension: the field's own default in 2-D,
#: 0.7 in 3-D (SolverConfig.warm_start); WARP_ASPH_WARM_3D overrides the 3-D value for A/B runs
WARM_START_DEFAULT = {2: SolverConfig.warm_start, 3: float(os.environ.get("WARP_ASPH_WARM_3D", "0.7"))}


@dataclass
class AdaptivityConfig:
    enabled: bool = False
    """continuous adaptivity on/off"""
    ratio: float = 100.0
    """m_base / m_fine (1/alpha of SPEC 2)"""
    phi_max: float | None = None
    """depth [m] from which particles have the base mass; default: a multiple of the base spacing"""
    blending: bool = True
    """SPEC 4-5 blending after a split or merge (density and velocity towards the
    pre-operation values); false leaves beta = 0, for comparisons only (benchmarks/stability_map.py)"""
    split_patterns: str = "optimised"
    """"optimised" (the table of Winchenbach & Kolb 2021, SPEC 3.1) | "naive": children on a
    ring / child lattice (adaptivity/patterns.naive_pattern), for comparisons only"""
    density_offset: float = 0.95
    """share per step that is kept of the density offset the split / merge / redistribution
    operations make without moving matter (adaptivity/controller.Adaptivity._bias); 0 = off
    (the pressure then removes those density jumps within a step), for comparisons"""


@dataclass
class OutputConfig:
    usd: str = "fluid.usdc"
    """USD file name inside the output folder ("" = no USD)"""
    schema: str = "both"
    """"instancer" | "points" | "both\""""
    preview: bool = True
    """write preview.png of the last frame"""
    checkpoint_every: int = 10
    """write the whole state to checkpoint.npz every this many frames (and at frame 0, at the
    last frame and on Ctrl-C) so that ``warp-asph resume DIR`` can continue; 0 = off"""
    layout: str = "single"
    """"single" (one time-sampled layer) | "clips" (one layer per frame in frames/, stitched with value clips)"""
    write_in_background: bool = True
    """write frames on a worker thread (at most 2 frames queued) so the simulation does not wait on the disk"""


@dataclass
class Scene:
    simulation: SimulationConfig
    fluid: FluidConfig
    solver: SolverConfig
    adaptivity: AdaptivityConfig
    output: OutputConfig
    obstacles: list[Box]
    path: Path | None = None
    mesh_obstacles: list[MeshObstacle] = field(default_factory=list)
    emitters: list[Emitter] = field(default_factory=list)
    outflows: list[Box] = field(default_factory=list)
    """[[outflow]] boxes: particles inside are removed"""

    @property
    def dimension(self) -> int:
        return self.simulation.dimension

    @property
    def name(self) -> str:
        return self.path.stem if self.path else "scene"


# ---------------------------------------------------------------------------
# parsing helpers
# ---------------------------------------------------------------------------


def _show(v) -> str:
    """repr of a value for a message, cut to a readable length (a 400-digit integer, a 1000-entry list)."""
    r = repr(v)
    return r if len(r) <= 60 else r[:57] + "..."


def _finite(v) -> bool:
    """True for a number that is finite as a float (an integer beyond float range is not)."""
    try:
        return math.isfinite(float(v))
    except OverflowError:
        return False


def _number(tab: dict, key: str, where: str, default=None, *, positive=False, nonneg=False, integer=False):
    full = f"{where}.{key}"
    if key not in tab:
        if default is None:
            raise SceneError(full, "missing (required)")
        return default
    v = tab[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise SceneError(full, f"must be a number, got {type(v).__name__} {_show(v)}")
    if not _finite(v):
        raise SceneError(full, f"must be finite, got {_show(v)}")
    if integer and not (isinstance(v, int) or float(v).is_integer()):
        raise SceneError(full, f"must be an integer, got {_show(v)}")
    if positive and v <= 0:
        raise SceneError(full, f"must be > 0, got {_show(v)}")
    if nonneg and v < 0:
        raise SceneError(full, f"must be >= 0, got {_show(v)}")
    return int(v) if integer else float(v)


def _vector(tab: dict, key: str, where: str, dim: int, default=None) -> tuple[float, ...]:
    full = f"{where}.{key}"
    if key not in tab:
        if default is None:
            raise SceneError(full, "missing (required)")
        return tuple(default)
    return _row(tab[key], full, dim)


def _matrix(tab: dict, key: str, where: str, dim: int) -> tuple[tuple[float, ...], ...] | None:
    """A dim x dim matrix of finite numbers (a list of dim rows), or None where the key is absent."""
    full = f"{where}.{key}"
    if key not in tab:
        return None
    v = tab[key]
    if not isinstance(v, list) or len(v) != dim:
        raise SceneError(full, f"must be a list of {dim} rows of {dim} numbers (dimension = {dim}), got {_show(v)}")
    return tuple(_row(row, f"{full}[{k}]", dim) for k, row in enumerate(v))


def _row(v, full: str, dim: int) -> tuple[float, ...]:
    if not isinstance(v, list):
        raise SceneError(full, f"must be a list of {dim} numbers, got {_show(v)}")
    if len(v) != dim:
        raise SceneError(full, f"must have {dim} entries (dimension = {dim}), got {len(v)}")
    out = []
    for k, c in enumerate(v):
        if isinstance(c, bool) or not isinstance(c, (int, float)):
            raise SceneError(f"{full}[{k}]", f"must be a number, got {_show(c)}")
        if not _finite(c):
            raise SceneError(f"{full}[{k}]", f"must be finite, got {_show(c)}")
        out.append(float(c))
    return tuple(out)


def _bool(tab: dict, key: str, where: str, default: bool) -> bool:
    if key not in tab:
        return default
    v = tab[key]
    if not isinstance(v, bool):
        raise SceneError(f"{where}.{key}", f"must be true or false, got {_show(v)}")
    return v


def _string(tab: dict, key: str, where: str, default: str, choices=None) -> str:
    if key not in tab:
        return default
    v = tab[key]
    if not isinstance(v, str):
        raise SceneError(f"{where}.{key}", f"must be a string, got {_show(v)}")
    if any(ord(c) < 32 or ord(c) == 127 for c in v):
        raise SceneError(f"{where}.{key}", f"must not contain control characters, got {_show(v)}")
    if choices and v not in choices:
        raise SceneError(f"{where}.{key}", f"must be one of {', '.join(map(repr, choices))}, got {_show(v)}")
    return v


def _table(doc: dict, key: str, required=False) -> dict:
    if key not in doc:
        if required:
            raise SceneError(key, "missing table (required)")
        return {}
    v = doc[key]
    if not isinstance(v, dict):
        raise SceneError(key, "must be a table")
    return v


def _no_unknown(tab: dict, where: str, allowed: set[str]) -> None:
    for k in tab:
        if k not in allowed:
            raise SceneError(f"{where}.{k}" if where else k, f"unknown key (allowed: {', '.join(sorted(allowed))})")


def _box(tab, where: str, dim: int, fluid: bool) -> Box:
    if not isinstance(tab, dict):
        raise SceneError(where, "must be a table")
    _no_unknown(tab, where, {"min", "max", "velocity", "velocity_gradient"} if fluid else {"min", "max"})
    lo = _vector(tab, "min", where, dim)
    hi = _vector(tab, "max", where, dim)
    for k in range(dim):
        if hi[k] <= lo[k]:
            raise SceneError(f"{where}.max", f"must exceed min in every axis (axis {k}: max {hi[k]} <= min {lo[k]}): inverted or empty box")
    vel = _vector(tab, "velocity", where, dim, default=[0.0] * dim) if fluid else None
    grad = _matrix(tab, "velocity_gradient", where, dim) if fluid else None
    return Box(lo, hi, vel, grad)


def _overlap(a_lo, a_hi, b_lo, b_hi) -> bool:
    return all(a_lo[k] < b_hi[k] and b_lo[k] < a_hi[k] for k in range(len(a_lo)))


def _inside(lo, hi, d_lo, d_hi) -> bool:
    return all(lo[k] >= d_lo[k] and hi[k] <= d_hi[k] for k in range(len(lo)))


# ---------------------------------------------------------------------------


def parse_scene(doc: dict, path: Path | None = None) -> Scene:
    """Validate a parsed TOML document into a Scene (raises SceneError)."""
    _no_unknown(doc, "", {"simulation", "fluid", "obstacle", "emitter", "outflow", "solver", "adaptivity", "output"})
    s = _table(doc, "simulation", required=True)
    _no_unknown(s, "simulation", {"dimension", "domain_min", "domain_max", "gravity", "end_time", "fps", "max_particles"})
    if "dimension" not in s:
        raise SceneError("simulation.dimension", "missing (required)")
    dim = s["dimension"]
    if isinstance(dim, bool) or not isinstance(dim, int) or dim not in (2, 3):
        raise SceneError("simulation.dimension", f"must be 2 or 3, got {_show(dim)}")
    dlo = _vector(s, "domain_min", "simulation", dim)
    dhi = _vector(s, "domain_max", "simulation", dim)
    for k in range(dim):
        if dhi[k] <= dlo[k]:
            raise SceneError("simulation.domain_max", f"must exceed domain_min in every axis (axis {k}): inverted or empty domain")
        if not math.isfinite(dhi[k] - dlo[k]):
            raise SceneError("simulation.domain_max", f"the domain's extent overflows (axis {k}: {dhi[k]} - {dlo[k]})")
    grav_default = [0.0, -9.81] if dim == 2 else [0.0, -9.81, 0.0]
    sim = SimulationConfig(
        dimension=dim,
        domain_min=dlo,
        domain_max=dhi,
        gravity=_vector(s, "gravity", "simulation", dim, default=grav_default),
        end_time=_number(s, "end_time", "simulation", 1.0, positive=True),
        fps=_number(s, "fps", "simulation", 50.0, positive=True),
        max_particles=_number(s, "max_particles", "simulation", 50_000_000, positive=True, integer=True),
    )
    frames = sim.end_time * sim.fps
    if frames > MAX_FRAMES:
        raise SceneError(
            "simulation.end_time",
            f"{sim.end_time} s at fps = {sim.fps} would write {frames:.3g} frames, more than {MAX_FRAMES}",
        )

    f = _table(doc, "fluid", required=True)
    _no_unknown(f, "fluid", {"spacing", "rest_density", "viscosity", "initial_pressure", "jitter", "block", "sphere"})
    fluid = FluidConfig(
        spacing=_number(f, "spacing", "fluid", positive=True),
        rest_density=_number(f, "rest_density", "fluid", 1000.0, positive=True),
        viscosity=_number(f, "viscosity", "fluid", 0.01, nonneg=True),
        initial_pressure=_string(f, "initial_pressure", "fluid", "hydrostatic", choices=("hydrostatic", "zero")),
        jitter=_number(f, "jitter", "fluid", 0.0, nonneg=True),
    )
    if fluid.jitter > MAX_JITTER:
        raise SceneError("fluid.jitter", f"must be at most {MAX_JITTER} (a share of the spacing: more lets neighbours swap or overlap), got {_show(fluid.jitter)}")
    for key in ("block", "sphere"):
        if key in f and not isinstance(f[key], list):
            raise SceneError(f"fluid.{key}", "must be an array of tables ([[fluid." + key + "]])")
    for n, b in enumerate(f.get("block", [])):
        fluid.blocks.append(_box(b, f"fluid.block[{n}]", dim, fluid=True))
    for n, sp in enumerate(f.get("sphere", [])):
        where = f"fluid.sphere[{n}]"
        if not isinstance(sp, dict):
            raise SceneError(where, "must be a table")
        _no_unknown(sp, where, {"center", "radius", "velocity", "velocity_gradient"})
        fluid.spheres.append(
            Sphere(
                _vector(sp, "center", where, dim),
                _number(sp, "radius", where, positive=True),
                _vector(sp, "velocity", where, dim, default=[0.0] * dim),
                _matrix(sp, "velocity_gradient", where, dim),
            )
        )
    for key in ("emitter", "outflow"):
        if key in doc and not isinstance(doc[key], list):
            raise SceneError(key, f"must be an array of tables ([[{key}]])")
    if not fluid.blocks and not fluid.spheres and not doc.get("emitter"):
        raise SceneError("fluid", "no fluid: add at least one [[fluid.block]], [[fluid.sphere]] or [[emitter]]")

    base_dir = path.parent if path is not None else Path.cwd()
    obstacles = []
    meshes = []  # (index in [[obstacle]], MeshObstacle)
    obs = doc.get("obstacle", [])
    if not isinstance(obs, list):
        raise SceneError("obstacle", "must be an array of tables ([[obstacle]])")
    for n, o in enumerate(obs):
        where = f"obstacle[{n}]"
        if isinstance(o, dict) and "mesh" in o:
            meshes.append((n, _mesh_obstacle(o, where, dim, base_dir, dlo, dhi)))
            continue
        if isinstance(o, dict):
            for k in ("scale", "translate", "prim"):
                if k in o:
                    raise SceneError(f"{where}.{k}", "applies to mesh obstacles only (add mesh = \"file.obj\" or remove it)")
        b = _box(o, where, dim, fluid=False)
        if not _overlap(b.min, b.max, dlo, dhi):
            raise SceneError(where, "lies entirely outside the domain")
        obstacles.append(b)

    # fluid placement
    shapes = [(f"fluid.block[{n}]", b.min, b.max) for n, b in enumerate(fluid.blocks)]
    shapes += [
        (f"fluid.sphere[{n}]", tuple(c - sp.radius for c in sp.center), tuple(c + sp.radius for c in sp.center))
        for n, sp in enumerate(fluid.spheres)
    ]
    tol = 1e-9 * max(dhi[k] - dlo[k] for k in range(dim))
    for name, lo, hi in shapes:
        if not _inside(tuple(c + tol for c in lo), tuple(c - tol for c in hi), dlo, dhi):
            raise SceneError(name, f"fluid outside the domain [{list(dlo)}, {list(dhi)}]")
        for n, o in enumerate(obstacles):
            if _overlap(lo, hi, o.min, o.max):
                if name.startswith("fluid.sphere"):
                    # exact sphere-box test
                    sp = fluid.spheres[int(name.split("[")[1][:-1])]
                    d2 = sum(max(o.min[k] - sp.center[k], 0.0, sp.center[k] - o.max[k]) ** 2 for k in range(dim))
                    if d2 >= sp.radius**2:
                        continue
                raise SceneError(name, f"fluid inside obstacle[{n}]")
    dx = fluid.spacing
    for n, mo in meshes:
        for name, lo, hi in shapes:
            if _fluid_in_mesh(name, lo, hi, fluid, mo, dim, dlo, dx):
                raise SceneError(name, f"fluid inside obstacle[{n}] (mesh {Path(mo.mesh).name})")
    for name, lo, hi in shapes:
        if min(hi[k] - lo[k] for k in range(dim)) < dx:
            raise SceneError(name, f"smaller than one particle spacing ({dx})")
    sv = _table(doc, "solver")
    _no_unknown(sv, "solver", {"tolerance", "max_iterations", "min_iterations", "relaxation", "warm_start", "density_relaxation", "wall_density_relaxation", "cfl", "dt_min", "dt_max", "velocity_floor", "grad_h", "gravity_cfl", "gravity_tolerance", "dt_growth", "dt_start", "chebyshev", "chebyshev_start"})
    solver = SolverConfig(
        tolerance=_number(sv, "tolerance", "solver", 0.001, positive=True),
        max_iterations=_number(sv, "max_iterations", "solver", 100, positive=True, integer=True),
        min_iterations=_number(sv, "min_iterations", "solver", 2, positive=True, integer=True),
        relaxation=_number(sv, "relaxation", "solver", 0.5, positive=True),
        warm_start=_number(sv, "warm_start", "solver", WARM_START_DEFAULT[dim], nonneg=True),
        density_relaxation=_number(sv, "density_relaxation", "solver", SolverConfig.density_relaxation, positive=True),
        wall_density_relaxation=_number(sv, "wall_density_relaxation", "solver", SolverConfig.wall_density_relaxation, positive=True),
        cfl=_number(sv, "cfl", "solver", SolverConfig.cfl, positive=True),
        dt_min=_number(sv, "dt_min", "solver", 1.0e-6, positive=True),
        dt_max=_number(sv, "dt_max", "solver", 0.005, positive=True),
        velocity_floor=_number(sv, "velocity_floor", "solver", 0.1, positive=True),
        grad_h=_bool(sv, "grad_h", "solver", False),
        gravity_cfl=_number(sv, "gravity_cfl", "solver", SolverConfig.gravity_cfl, nonneg=True),
        gravity_tolerance=_number(sv, "gravity_tolerance", "solver", SolverConfig.gravity_tolerance, nonneg=True),
        dt_growth=_number(sv, "dt_growth", "solver", SolverConfig.dt_growth, positive=True),
        dt_start=_number(sv, "dt_start", "solver", SolverConfig.dt_start, nonneg=True),
        chebyshev=_number(sv, "chebyshev", "solver", SolverConfig.chebyshev, nonneg=True),
        chebyshev_start=_number(sv, "chebyshev_start", "solver", SolverConfig.chebyshev_start, positive=True, integer=True),
    )
    if solver.chebyshev >= 1.0:
        raise SceneError("solver.chebyshev", f"must be in [0, 1) (a spectral radius; 0 = off), got {solver.chebyshev}")
    if solver.dt_growth < 1.0:
        raise SceneError("solver.dt_growth", f"must be at least 1, got {solver.dt_growth}")
    if solver.min_iterations > solver.max_iterations:
        raise SceneError("solver.min_iterations", f"must not exceed max_iterations ({solver.max_iterations})")
    if solver.dt_min > solver.dt_max:
        raise SceneError("solver.dt_min", f"must not exceed dt_max ({solver.dt_max})")
    if solver.warm_start > 1.0:
        raise SceneError("solver.warm_start", f"must be in [0, 1], got {solver.warm_start}")
    if solver.relaxation > 1.0:
        raise SceneError("solver.relaxation", f"must be in (0, 1], got {solver.relaxation}")
    if solver.density_relaxation > 1.0:
        raise SceneError("solver.density_relaxation", f"must be in (0, 1], got {solver.density_relaxation}")
    if solver.wall_density_relaxation > 1.0:
        raise SceneError("solver.wall_density_relaxation", f"must be in (0, 1], got {solver.wall_density_relaxation}")

    ad = _table(doc, "adaptivity")
    _no_unknown(ad, "adaptivity", {"enabled", "ratio", "phi_max", "blending", "split_patterns", "density_offset"})
    adapt = AdaptivityConfig(
        enabled=_bool(ad, "enabled", "adaptivity", False),
        ratio=_number(ad, "ratio", "adaptivity", 100.0, positive=True),
        phi_max=_number(ad, "phi_max", "adaptivity", -1.0) if "phi_max" in ad else None,
        blending=_bool(ad, "blending", "adaptivity", True),
        split_patterns=_string(ad, "split_patterns", "adaptivity", "optimised", choices=("optimised", "naive")),
        density_offset=_number(ad, "density_offset", "adaptivity", 0.95, nonneg=True),
    )
    if adapt.density_offset >= 1.0:
        raise SceneError("adaptivity.density_offset", f"must be in [0, 1) (share kept per step), got {adapt.density_offset}")
    if adapt.ratio < 1.0:
        raise SceneError("adaptivity.ratio", f"must be >= 1 (m_base / m_fine), got {adapt.ratio}")
    if adapt.phi_max is not None and adapt.phi_max <= 0:
        raise SceneError("adaptivity.phi_max", f"must be > 0, got {adapt.phi_max}")
    if adapt.enabled and adapt.ratio > 1.0 and adapt.phi_max is not None:
        # A surface particle's centre lies half its own spacing below the free surface
        # (adaptivity/surface.py, sampling.py).  At phi_max <= half the base spacing a base
        # particle at the surface already sits at phi_max, where SPEC (2) asks for m_base: the
        # whole fluid is then seeded and kept at the base mass, and nothing is ever refined.
        half_base = 0.5 * fluid.spacing * adapt.ratio ** (1.0 / dim)
        if adapt.phi_max <= half_base:
            raise SceneError(
                "adaptivity.phi_max",
                f"{adapt.phi_max:g} m is at most half the base particle spacing ({half_base:.4g} m): a surface "
                f"particle's own depth then asks for the base mass and nothing is refined; use more than {half_base:.4g} m",
            )

    ou = _table(doc, "output")
    _no_unknown(ou, "output", {"usd", "schema", "preview", "checkpoint_every", "layout", "write_in_background"})
    output = OutputConfig(
        usd=_string(ou, "usd", "output", "fluid.usdc"),
        schema=_string(ou, "schema", "output", "both", choices=("instancer", "points", "both")),
        preview=_bool(ou, "preview", "output", True),
        checkpoint_every=_number(ou, "checkpoint_every", "output", 10, nonneg=True, integer=True),
        layout=_string(ou, "layout", "output", "single", choices=("single", "clips")),
        write_in_background=_bool(ou, "write_in_background", "output", True),
    )
    if output.usd and not output.usd.endswith((".usd", ".usdc", ".usda")):
        raise SceneError("output.usd", f"must end in .usd, .usdc or .usda, got {_show(output.usd)}")
    if output.usd and ("/" in output.usd or "\\" in output.usd):
        raise SceneError("output.usd", "must be a file name inside the output folder, not a path")
    outflows = []
    for n, o in enumerate(doc.get("outflow", [])):
        where = f"outflow[{n}]"
        b = _box(o, where, dim, fluid=False)
        if not _overlap(b.min, b.max, dlo, dhi):
            raise SceneError(where, "lies entirely outside the domain")
        outflows.append(b)
    emitters = [
        _emitter(e, f"emitter[{n}]", dim, dx, dlo, dhi, obstacles, meshes, outflows) for n, e in enumerate(doc.get("emitter", []))
    ]
    scene = Scene(sim, fluid, solver, adapt, output, obstacles, path, [mo for _, mo in meshes], emitters, outflows)
    estimate = estimate_particles(scene)
    if not estimate <= sim.max_particles:
        raise SceneError(
            "fluid.spacing",
            f"{dx} would seed about {_count(estimate)} particles, more than simulation.max_particles = {sim.max_particles}",
        )
    return scene


# ---------------------------------------------------------------------------
# mesh obstacles, emitters
# ---------------------------------------------------------------------------


def _mesh_obstacle(tab: dict, where: str, dim: int, base_dir: Path, dlo, dhi) -> MeshObstacle:
    from .mesh_boundary import MESH_SUFFIXES, MeshError, polygon_edges, world_mesh

    for k in ("min", "max"):
        if k in tab:
            raise SceneError(where, "either a box (min, max) or a mesh, not both")
    _no_unknown(tab, where, {"mesh", "scale", "translate", "prim"})
    v = tab["mesh"]
    if not isinstance(v, str) or not v:
        raise SceneError(f"{where}.mesh", f"must be a file name (string), got {v!r}")
    p = Path(v)
    p = (p if p.is_absolute() else base_dir / p).resolve()
    if p.suffix.lower() not in MESH_SUFFIXES:
        raise SceneError(f"{where}.mesh", f"unknown mesh format {p.suffix!r} (use {', '.join(MESH_SUFFIXES)})")
    if not p.is_file():
        raise SceneError(f"{where}.mesh", f"file not found: {p}")
    if "scale" in tab and isinstance(tab["scale"], (int, float)) and not isinstance(tab["scale"], bool):
        scale = (_number(tab, "scale", where, positive=True),) * dim
    else:
        scale = _vector(tab, "scale", where, dim, default=[1.0] * dim)
        for k, c in enumerate(scale):
            if c <= 0:
                raise SceneError(f"{where}.scale[{k}]", f"must be > 0, got {c!r}")
    translate = _vector(tab, "translate", where, dim, default=[0.0] * dim)
    prim = None
    if "prim" in tab:
        prim = tab["prim"]
        if not isinstance(prim, str) or not prim.startswith("/"):
            raise SceneError(f"{where}.prim", f"must be an absolute USD prim path such as \"/World/Rock\", got {prim!r}")
        if p.suffix.lower() == ".obj":
            raise SceneError(f"{where}.prim", "applies to USD files only")
    mo = MeshObstacle(str(p), tuple(scale), tuple(translate), prim)
    try:
        d = world_mesh(mo, dim)
        if dim == 2:
            n_el = len(polygon_edges(d))
        else:
            n_el = d.triangle_count
    except MeshError as e:
        raise SceneError(f"{where}.mesh", f"{p.name}: {e}") from None
    if n_el == 0:
        raise SceneError(f"{where}.mesh", f"{p.name}: no faces")
    lo, hi = d.points.min(axis=0)[:dim], d.points.max(axis=0)[:dim]
    if not _overlap(tuple(lo), tuple(hi), dlo, dhi):
        raise SceneError(where, f"lies entirely outside the domain (mesh bounds {lo.round(4).tolist()} to {hi.round(4).tolist()})")
    return mo


def _fluid_in_mesh(name, lo, hi, fluid, mo, dim, dlo, dx) -> bool:
    """Whether seed points of a fluid shape lie inside a mesh (every k-th lattice point, at most ~4000 per shape)."""
    import numpy as np

    from .mesh_boundary import inside_mask_of

    vol = math.prod(hi[k] - lo[k] for k in range(dim))
    stride = max(1, math.ceil((vol / 4000.0) ** (1.0 / dim) / dx))
    origin = np.array(dlo) + 0.5 * dx
    axes = []
    for k in range(dim):
        a = np.ceil((lo[k] - origin[k]) / dx - 1e-9)
        b = np.floor((hi[k] - origin[k]) / dx + 1e-9)
        axes.append(origin[k] + dx * np.arange(a, b + 1)[::stride])
    pts = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
    if name.startswith("fluid.sphere"):
        sp = fluid.spheres[int(name.split("[")[1][:-1])]
        pts = pts[np.sum((pts - np.array(sp.center)) ** 2, axis=1) <= sp.radius**2]
    return bool(np.any(inside_mask_of([mo], dim, pts)))


def _emitter(tab, where: str, dim: int, dx: float, dlo, dhi, obstacles, meshes, outflows) -> Emitter:
    import numpy as np

    if not isinstance(tab, dict):
        raise SceneError(where, "must be a table")
    shape = _string(tab, "shape", where, "", choices=("box", "disc"))
    if not shape:
        raise SceneError(f"{where}.shape", 'missing (required): "box" or "disc"')
    common = {"shape", "velocity", "start", "end"}
    _no_unknown(tab, where, common | ({"min", "max"} if shape == "box" else {"center", "radius", "normal"}))
    vel = _vector(tab, "velocity", where, dim)
    if not any(vel):
        raise SceneError(f"{where}.velocity", "must not be zero (the inflow is area * speed)")
    start = _number(tab, "start", where, 0.0, nonneg=True)
    end = _number(tab, "end", where, -1.0) if "end" in tab else None
    if end is not None and end <= start:
        raise SceneError(f"{where}.end", f"must exceed start ({start}), got {end}")
    if shape == "box":
        b = _box({k: tab[k] for k in ("min", "max") if k in tab}, where, dim, fluid=False)
        if sum(1 for c in vel if c != 0.0) != 1:
            raise SceneError(f"{where}.velocity", 'a box emitter\'s velocity must be along one axis (one nonzero component); use shape = "disc" for other directions')
        e = Emitter(shape, vel, min=b.min, max=b.max, start=start, end=end)
    else:
        center = _vector(tab, "center", where, dim)
        radius = _number(tab, "radius", where, positive=True)
        normal = _vector(tab, "normal", where, dim) if "normal" in tab else None
        if normal is not None and not any(normal):
            raise SceneError(f"{where}.normal", "must not be zero")
        e = Emitter(shape, vel, center=center, radius=radius, normal=normal, start=start, end=end)
    from .emitters import EmitterLayoutError, emitter_layout

    try:
        lay = emitter_layout(e, dim, dx)
    except EmitterLayoutError as err:
        raise SceneError(f"{where}.{err.key}" if err.key else where, str(err)) from None
    # the emitting points and the held region: in the domain, out of every obstacle and outflow
    pts = lay.sample_points()
    tol = 1e-9 * max(dhi[k] - dlo[k] for k in range(dim))
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    if not _inside(tuple(lo + tol), tuple(hi - tol), dlo, dhi):
        raise SceneError(where, f"emitter outside the domain [{list(dlo)}, {list(dhi)}] (it spans {lo.round(4).tolist()} to {hi.round(4).tolist()})")
    for n, o in enumerate(obstacles):
        if np.any(np.all((pts > np.array(o.min)) & (pts < np.array(o.max)), axis=1)):
            raise SceneError(where, f"emitter inside obstacle[{n}]")
    for n, o in enumerate(outflows):
        if np.any(np.all((pts >= np.array(o.min)) & (pts <= np.array(o.max)), axis=1)):
            raise SceneError(where, f"emitter inside outflow[{n}] (its particles would be removed at once)")
    from .mesh_boundary import inside_mask_of

    for n, mo in meshes:
        if np.any(inside_mask_of([mo], dim, pts)):
            raise SceneError(where, f"emitter inside obstacle[{n}] (mesh {Path(mo.mesh).name})")
    return e


def load_scene(path) -> Scene:
    """Read and validate a TOML scene file (raises SceneError)."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except FileNotFoundError:
        raise SceneError(str(path), "file not found") from None
    except IsADirectoryError:
        raise SceneError(str(path), "is a directory, not a scene file") from None
    except tomllib.TOMLDecodeError as e:
        raise SceneError(str(path), f"unreadable TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneError(str(path), f"unreadable: {e}") from None
    return parse_scene(doc, path)


# ---------------------------------------------------------------------------
# particle count and memory estimates (checked before anything is allocated)
# ---------------------------------------------------------------------------

#: Warp HashGrid: bytes per point (point ids and cell keys, doubled for the radix sort)
GRID_BYTES_PER_PARTICLE = 16
#: Warp HashGrid: bytes per cell (cell start and end)
GRID_BYTES_PER_CELL = 8
#: host memory of the seeding (float64 numpy arrays and their sort / sampling), measured on the CPU
#: as peak RSS per particle less the device arrays: about 200 B uniform, 350 B adaptive (docs in check_memory)
SEED_BYTES_PER_PARTICLE = {False: 256, True: 512}
#: adaptive runs grow their capacity as splits ask (controller: max(1.5 (n + need), 2 capacity))
ADAPTIVE_CAPACITY_HEADROOM = 2.0
#: allocator slack, transient copies (permute, grow) and Warp's own buffers
MEMORY_SLACK = 1.1
_DEPTH_SAMPLES = 256


def _shapes(scene) -> list[tuple[float, float]]:
    """(volume, surface area) of every fluid shape ([m^d], [m^(d-1)])."""
    d = scene.dimension
    out = []
    for b in scene.fluid.blocks:
        e = [b.max[k] - b.min[k] for k in range(d)]
        area = 2.0 * (e[0] + e[1]) if d == 2 else 2.0 * (e[0] * e[1] + e[1] * e[2] + e[2] * e[0])
        out.append((math.prod(e), area))
    for sp in scene.fluid.spheres:
        r = sp.radius
        out.append((math.pi * r * r, 2.0 * math.pi * r) if d == 2 else (4.0 / 3.0 * math.pi * r**3, 4.0 * math.pi * r * r))
    return out


def _per_cell(volume: float, dx: float, d: int) -> float:
    """volume / dx^d, inf where dx^d underflows (a spacing of 1e-300)."""
    try:
        cell = dx**d
    except OverflowError:
        return 0.0
    return volume / cell if cell > 0.0 else math.inf


def estimate_particles(scene) -> float:
    """Particles the scene will seed (fluid volume / spacing^d, overlaps counted twice).

    With adaptivity the mass grows linearly with the depth phi below the surface up to
    phi_max (SPEC 2), so a volume element at depth phi holds 1 / (1 + (ratio - 1) min(phi, phi_max) / phi_max)
    of the finest count.  Assumption: every face of every fluid shape is free surface (walls
    are not, so this is an upper bound), and the depth below the surface is distributed as in a
    ball or cube, volume fraction d (1 - s)^(d-1) ds at depth s R with R = d V / A.
    """
    d = scene.dimension
    dx = scene.fluid.spacing
    fine = [(_per_cell(v, dx, d), v, a) for v, a in _shapes(scene)]
    ad = scene.adaptivity
    if not ad.enabled or ad.ratio <= 1.0:
        return sum(n for n, _, _ in fine)
    phi_max = ad.phi_max
    if phi_max is None:
        from .adaptivity.controller import SPACING_GRADIENT

        phi_max = ad.ratio * dx / (d * SPACING_GRADIENT)
    total = 0.0
    for n, v, a in fine:
        depth = d * v / a
        acc = 0.0
        for k in range(_DEPTH_SAMPLES):
            s = (k + 0.5) / _DEPTH_SAMPLES
            acc += d * (1.0 - s) ** (d - 1) / (1.0 + (ad.ratio - 1.0) * min(s * depth, phi_max) / phi_max)
        total += n * acc / _DEPTH_SAMPLES
    return total


def estimate_memory(scene, device="cpu") -> tuple[float, float]:
    """(bytes, particles) the scene needs on ``device``: every per-particle field of particles.FIELDS
    at the initial capacity (doubled with adaptivity), the neighbour hash grid, and on the CPU the
    host memory of the seeding too (device and host are the same memory there)."""
    from .particles import FIELDS

    import warp as wp

    n = estimate_particles(scene)
    per_particle = sum(12 if f.dtype is wp.vec3 else 4 for f in FIELDS) + GRID_BYTES_PER_PARTICLE
    adaptive = bool(scene.adaptivity.enabled and scene.adaptivity.ratio > 1.0)
    capacity = n * (ADAPTIVE_CAPACITY_HEADROOM if adaptive else 1.0)
    cells = 256 * 256 if scene.dimension == 2 else 128**3  # solver.Solver's hash grid
    total = capacity * per_particle + cells * GRID_BYTES_PER_CELL
    if str(device).startswith("cpu"):
        total += n * SEED_BYTES_PER_PARTICLE[adaptive]
    return total * MEMORY_SLACK, n


def available_memory(device) -> tuple[float | None, str]:
    """(free bytes or None if unknown, device name): CUDA from Warp, the CPU from /proc/meminfo (MemAvailable)."""
    import warp as wp

    dev = wp.get_device(device)
    if dev.is_cuda:
        free = dev.free_memory or dev.total_memory
        return (float(free) if free else None), str(dev)
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024.0, str(dev)
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")), str(dev)
    except (ValueError, OSError, AttributeError):
        return None, str(dev)


def _bytes(b: float) -> str:
    for unit, size in (("TiB", 2.0**40), ("GiB", 2.0**30), ("MiB", 2.0**20)):
        if b >= size:
            return f"{b / size:.3g} {unit}"
    return f"{b / 1024.0:.3g} KiB"


def _count(n: float) -> str:
    return f"{n:.3g}" if math.isfinite(n) else "more than 1e308"


def check_memory(scene, device=None) -> None:
    """Refuse (SceneError on fluid.spacing) a scene that needs more memory than ``device`` has free."""
    need, n = estimate_memory(scene, device if device is not None else _default_device())
    free, name = available_memory(device)
    if free is None:
        return
    if not need <= free:
        raise SceneError(
            "fluid.spacing",
            f"the scene needs about {_bytes(need) if math.isfinite(need) else 'more than 1e308 bytes'} for "
            f"{_count(n)} particles, device {name} has {_bytes(free)} free",
        )


def _default_device():
    import warp as wp

    return str(wp.get_device())
