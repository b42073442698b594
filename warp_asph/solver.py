"""Model (what the scene is, on the device) and Solver (the only thing that advances time).

Step order (SPEC 7): neighbour search -> density, Omega -> non-pressure
accelerations (gravity, XSPH) -> IISPH pressure solve -> integrate velocity and
position -> walls.  The adaptivity stages (surface distance, classification,
split / merge / redistribute, compaction) hook in after integration.
"""

from __future__ import annotations

import math
import os

from dataclasses import dataclass

import numpy as np
import warp as wp

from . import launch as launch_cache
from .launch import launch
from . import iisph
from .boundary import enforce_walls, make_tables
from .gather import pack_vec3_float_kernel
from .neighbors import LEVEL_FACTOR, DenseCells, LevelGrids, NeighbourLists, dense_key_kernel, sort_by_cell
from .mesh_boundary import MeshObstacles, density_mesh_walls_kernel, enforce_mesh_walls
from .particles import ParticleArrays
from .scene import Scene
from .kernels import ETA

#: wall clearance as a fraction of a particle's spacing (a safety net; the wall pressure keeps them further off)
WALL_MARGIN = 0.2

#: steps recorded per advance_to call (the loop returns to the host when full and is relaunched)
RECORD_CAPACITY = 4096
#: a run whose pressure solve stopped at max_iterations in this many consecutive steps, each at
#: dt_min, has stalled: the step control cannot shorten the step further (it halves it after such
#: a solve, iisph.dt_control_kernel), so the loop stops there (iisph.end_step_kernel) instead of
#: crawling on.  Measured (session 25): the 2-D test tank at tolerance 0.001 % reached dt_min
#: within 30 steps and would then have taken 20,000 steps of 2,000 sweeps per 0.02 s frame.
STALL_STEPS = 10


#: advance_to sizes the neighbour lists for the frame: at least LIST_HEADROOM x the pairs at its
#: start (the device loop cannot grow them), and when they must grow, to LIST_GROWTH x
LIST_HEADROOM = 1.5
LIST_GROWTH = float(os.environ.get("WARP_ASPH_LIST_GROWTH", "2.0"))  # 1.5: session 11 (the A/B of docs/performance.md)
#: sweeps per host read of the loop flag in an eager solve on CUDA (Solver.pressure_solve; 1: a read
#: before every sweep, as wp.capture_while)
SOLVE_BATCH = int(os.environ.get("WARP_ASPH_SOLVE_BATCH", "4"))
#: the list build uses the size levels' grids (neighbors.LevelGrids) where h_max / h_min exceeds this
#: (WARP_ASPH_LEVELS_FROM; below it the one grid of cell h_max): by default the levels' own factor
#: (neighbors.LEVEL_FACTOR, 2), where the sizes first span more than one level
LEVELS_FROM = float(os.environ.get("WARP_ASPH_LEVELS_FROM", str(LEVEL_FACTOR)))
#: adaptivity stages per spatial reordering (reorder_interval; WARP_ASPH_REORDER_INTERVAL=N: every N-th
#: stage at every size, the A/B knob).  A reordering is a radix sort and 10 gather / copy launches:
#: at small sizes its host time is what it costs, at large ones the order it keeps saves more GPU
#: time than the sort takes.  Measured ABAB (H200, session 21), every 8th stage against every stage:
#: 2-D adaptive 6.8 k particles 2.12 -> 1.72 ms per step, 18 k 2.63 -> 2.42; 3-D 1:10 at 352 k
#: 5.95 -> 6.16 (docs/performance.md)
_REORDER_ENV = os.environ.get("WARP_ASPH_REORDER_INTERVAL")
REORDER_INTERVAL = int(_REORDER_ENV) if _REORDER_ENV else None
if REORDER_INTERVAL is not None and REORDER_INTERVAL < 1:
    raise ValueError(f"WARP_ASPH_REORDER_INTERVAL must be at least 1, got {REORDER_INTERVAL}")
#: below this many particles the stage reorders every REORDER_INTERVAL_SMALL-th stage, from it on every stage
REORDER_EVERY_STAGE_FROM = 100_000
REORDER_INTERVAL_SMALL = 8


def stall_dt(dt_min: float) -> float:
    """The step length at or below which a step counts as at dt_min (float32 steps, STALL_STEPS)."""
    return dt_min * (1.0 + 1.0e-4)


def reorder_interval(n: int) -> int:
    """Adaptivity stages per spatial reordering at n particles (REORDER_INTERVAL when set)."""
    if REORDER_INTERVAL is not None:
        return REORDER_INTERVAL
    return 1 if n >= REORDER_EVERY_STAGE_FROM else REORDER_INTERVAL_SMALL

#: the hash grid's cell as a share of h_max (WARP_ASPH_GRID_CELL; an A/B knob of the list build):
#: 1 = cells of the largest support, 27 cells per query covering 27 h^3; 0.5 = 125 cells per
#: query covering 15.6 h^3 (42 % fewer candidates, 4.6 x the cells).  The lists are the same sets.
GRID_CELL = float(os.environ.get("WARP_ASPH_GRID_CELL", "1.0"))
if not 0.2 <= GRID_CELL <= 1.0:
    raise ValueError(f"WARP_ASPH_GRID_CELL must be in [0.2, 1], got {GRID_CELL}")


#: the list build's dense grid of cells (neighbors.DenseCells, WARP_ASPH_DENSE_CELLS=1) instead of
#: Warp's hash grid where one grid serves every size (an A/B knob until measured on a GPU,
#: docs/performance.md session 18), and its cell as a share of h_max (WARP_ASPH_DENSE_CELL)
DENSE_CELLS = os.environ.get("WARP_ASPH_DENSE_CELLS", "0") == "1"
DENSE_CELL = float(os.environ.get("WARP_ASPH_DENSE_CELL", "0.5"))
if not 0.2 <= DENSE_CELL <= 1.0:
    raise ValueError(f"WARP_ASPH_DENSE_CELL must be in [0.2, 1], got {DENSE_CELL}")

#: the adaptive step as graphs around its one summary read (Solver.step_graph): its launches run over
#: the capacity with the device-side count, its level cells are anchored (Solver.size_range), and it
#: is captured as CUDA graphs or on the CPU as Warp's CPU graphs.  WARP_ASPH_STEP_GRAPH: "1" (the
#: default) on every device, "cpu" on the CPU only, "0" off.  Measured (docs/performance.md, session
#: 28): H200, 2-D adaptive dam breaks of 6.8-17.9 k particles -16 to -25 % per step, 3-D 1:10 (353 k)
#: 6.31 -> 5.29 ms; this CPU, the 2-D adaptive example -18 %
STEP_GRAPH = os.environ.get("WARP_ASPH_STEP_GRAPH", "1")
if STEP_GRAPH not in ("0", "1", "cpu"):
    raise ValueError(f"WARP_ASPH_STEP_GRAPH must be 0, 1 or cpu, got {STEP_GRAPH!r}")
#: the list build's size levels on the lattice h_fine f^k in any adaptive run (Solver.size_range;
#: always so with the step graphs)
ANCHOR_LEVELS = os.environ.get("WARP_ASPH_ANCHOR_LEVELS", "0") == "1"


def step_graph_default(device) -> bool:
    """Whether adaptive steps on ``device`` run as graphs (STEP_GRAPH)."""
    return STEP_GRAPH == "1" or (STEP_GRAPH == "cpu" and wp.get_device(device).is_cpu)


def struct_key(s, skip: str) -> bytes:
    """A Warp struct's field values as its bytes, but for the float32 field ``skip``: what a captured
    graph holds of a struct passed by value (a key's comparison, not a hash)."""
    b = bytes(s._ctype)
    off = getattr(type(s._ctype), skip).offset
    return b[:off] + b[off + 4:]


def vec3(v, dim: int) -> wp.vec3:
    v = list(v) + [0.0] * (3 - dim)
    return wp.vec3(*[float(c) for c in v[:3]])


def lattice_spacing_over_h(dim: int) -> float:
    """dx / h of a particle on its rest lattice: h = eta (m / rho_0)^(1/d) with m = rho_0 dx^d / S."""
    from .simulation import lattice_density_factor

    return lattice_density_factor(dim, ETA[dim]) ** (1.0 / dim) / ETA[dim]


class Model:
    """Static description of a scene on one device: constants, walls, tables."""

    def __init__(self, scene: Scene, device):
        self.scene = scene
        self.device = device
        sim, fluid = scene.simulation, scene.fluid
        self.dim = dim = sim.dimension
        self.rest_density = fluid.rest_density
        self.tables = make_tables(dim, device, lattice_spacing_over_h(dim))
        lo = [o.min for o in scene.obstacles]
        hi = [o.max for o in scene.obstacles]
        self.obstacles_lo = wp.array([vec3(v, dim) for v in lo], dtype=wp.vec3, device=device)
        self.obstacles_hi = wp.array([vec3(v, dim) for v in hi], dtype=wp.vec3, device=device)
        #: mesh obstacles (mesh_boundary.py); .params is the MeshWalls struct the kernels take
        self.mesh_obstacles = MeshObstacles(scene, device, self.tables.em)
        fp = iisph.FluidParams()
        fp.dim = dim
        fp.rest_density = fluid.rest_density
        fp.gravity = vec3(sim.gravity, dim)
        fp.xsph = fluid.viscosity
        fp.h_max = 0.0
        fp.domain_lo = vec3(sim.domain_min, dim)
        fp.domain_hi = vec3(sim.domain_max, dim)
        fp.grad_h = 1 if scene.solver.grad_h else 0
        fp.omega_min = 0.5
        fp.omega_max = 2.0
        fp.size_dm_dphi = 0.0
        fp.size_phi_max = 0.0
        self.params = fp
        #: smallest support radius of any particle (0: unknown, one grid level)
        self.h_min = 0.0
        #: |g| [m/s^2]
        self.gravity_norm = float(np.linalg.norm(np.array(sim.gravity, dtype=np.float64)))

    def set_h_max(self, h_max: float, h_min: float | None = None) -> None:
        """Largest support radius (hash-grid cell) and the smallest (size levels of the list build)."""
        self.params.h_max = float(h_max)
        if h_min is not None:
            self.h_min = float(h_min)


@dataclass
class StepStats:
    dt: float
    iterations: int
    avg_density_error: float
    max_density_error: float
    splits: int = 0
    merges: int = 0
    redistributions: int = 0
    #: emitters / outflow (emitters.py, applied by Simulation.step); masses in float64
    emitted: int = 0
    removed: int = 0
    emitted_mass: float = 0.0
    removed_mass: float = 0.0


class Solver:
    """IISPH solver with variable mass and support radius (iisph.py)."""

    def __init__(self, model: Model):
        self.model = model
        dev = model.device
        # the replayed launches (launch.py) keep the arrays they were last given alive: a new
        # solver lets the previous one's go
        launch_cache.clear()
        self.dt = wp.zeros(1, dtype=float, device=dev)
        #: cfl_kernel's partial minima (iisph.ERROR_SLOTS of them)
        self.dt_slots = wp.zeros(int(iisph.ERROR_SLOTS), dtype=float, device=dev)
        self.err_sum = wp.zeros(3 * int(iisph.ERROR_SLOTS), dtype=wp.float64, device=dev)
        self.err_max = wp.zeros(int(iisph.ERROR_SLOTS), dtype=float, device=dev)
        # device-side loop control (capture_while): pressure iteration count and flag,
        # the last sweep's errors, time, frame end, per-step records of the device loop
        self.it = wp.zeros(1, dtype=wp.int32, device=dev)
        self.loop_flag = wp.zeros(1, dtype=wp.int32, device=dev)
        self.err_avg = wp.zeros(1, dtype=float, device=dev)
        self.err_last_max = wp.zeros(1, dtype=float, device=dev)
        #: the pressure solve's best iterate: its average and maximum error, and the flags
        #: (this sweep's iterate is the best; restore the best at the end), iisph.pressure_convergence_kernel
        self.best_err = wp.zeros(2, dtype=float, device=dev)
        self.best_flags = wp.zeros(2, dtype=wp.int32, device=dev)
        #: the Chebyshev weight of the next sweep (iisph.chebyshev_weight; 1 = the plain sweep),
        #: set by the convergence check of the sweep before
        self.cheb_w = wp.ones(1, dtype=float, device=dev)
        self.t = wp.zeros(1, dtype=wp.float64, device=dev)
        self.t_end = wp.zeros(1, dtype=wp.float64, device=dev)
        self.dt_last = wp.zeros(1, dtype=wp.int32, device=dev)
        #: the step control's cap on the next step [s] (iisph.dt_control_kernel), from dt_start
        self.dt_cap = wp.array([self.dt_start], dtype=float, device=dev)
        #: the warm start's share of the previous step's pressure (iisph_setup): 1 in the first step,
        #: which starts from the state's initial pressure (hydrostatic.py, or 0), then [solver]
        #: warm_start (iisph.dt_control_kernel sets it after each solve)
        self.warm = wp.array([1.0], dtype=float, device=dev)
        self.step_flag = wp.zeros(1, dtype=wp.int32, device=dev)
        #: consecutive steps at dt_min whose solve stopped at max_iterations (STALL_STEPS): the
        #: device loop's count (iisph.end_step_kernel) and its host copy, kept over every step of
        #: either loop (Solver.stalled), so a stall that straddles frames or calls is seen whole
        self.stall_count = wp.zeros(1, dtype=wp.int32, device=dev)
        self.stall_run = 0
        self.rec_count = wp.zeros(1, dtype=wp.int32, device=dev)
        self.rec_dt = wp.zeros(RECORD_CAPACITY, dtype=float, device=dev)
        self.rec_it = wp.zeros(RECORD_CAPACITY, dtype=wp.int32, device=dev)
        self.rec_avg = wp.zeros(RECORD_CAPACITY, dtype=float, device=dev)
        self.rec_max = wp.zeros(RECORD_CAPACITY, dtype=float, device=dev)
        #: CUDA graph of advance_to's step loop, and what it was captured for
        self._graph = None
        self._graph_key = None
        #: capture the device loop in a CUDA graph (False: run it eagerly, e.g. for debugging;
        #: WARP_ASPH_GRAPH=0 in the environment sets False)
        self.use_graph = os.environ.get("WARP_ASPH_GRAPH", "1") != "0"
        #: host step on CUDA (adaptive, emitters): the pressure solve as one graph, captured once
        #: and replayed (solve_graph), instead of the eager loop's batches of recorded sweeps with
        #: a read of the loop flag after each (WARP_ASPH_HOST_SOLVE_GRAPH=0 for the eager loop;
        #: H100: 2-D adaptive 1:10 3.59 / 3.56 -> 2.97 / 2.98 ms per step, 3-D 1:10 7.68 -> 6.66 /
        #: 6.71 ms, docs/performance.md session 18.  Session 13's version captured a graph per step)
        self.host_solve_graph = os.environ.get("WARP_ASPH_HOST_SOLVE_GRAPH", "1") == "1"
        #: sort the particles by grid cell at the start of every advance_to (memory locality
        #: of neighbour reads; the fluid mixes, the seed order decays)
        self.reorder = True
        self._sort_keys = None
        self._sort_values = None
        dims = (256, 256, 1) if model.dim == 2 else (128, 128, 128)
        self.grid = wp.HashGrid(*dims, device=dev)
        #: the dense grid of cells over the domain box for the one-grid list build (DENSE_CELLS), or None
        fp = model.params
        self.dense = DenseCells(dev, [fp.domain_lo[k] for k in range(3)], [fp.domain_hi[k] for k in range(3)], model.dim) if DENSE_CELLS else None
        #: sliced CSR neighbour lists of the current positions (neighbors.py), rebuilt with the grid;
        #: pair capacity from the rest-state neighbour count (SPEC 1: (pi eta^2) 2-D,
        #: (4/3 pi eta^3) 3-D, plus the particle itself) with 2x headroom
        eta = ETA[model.dim]
        per = (np.pi * eta**2 if model.dim == 2 else 4.0 / 3.0 * np.pi * eta**3) + 1.0
        #: what the pressure sweeps keep per pair from iisph_setup: 2 = the scalar m_j (dW/dr) / r
        #: (iisph.pressure_accel_packed and its family, the default), 0 = nothing, the kernel gradient evaluated
        #: again in every sweep (pressure_accel: the reference of tests/test_pair_gradients.py);
        #: WARP_ASPH_PAIR_GRAD=0/2.  Mode 1 (the vec3 m_j grad W_ij) was removed in session 8:
        #: 28 % slower per step than 2 at 1 M on the H200 (docs/performance.md, session 7)
        pair_mode = int(os.environ.get("WARP_ASPH_PAIR_GRAD", "2"))
        if pair_mode not in (0, 2):
            raise ValueError(f"WARP_ASPH_PAIR_GRAD must be 0 or 2, got {pair_mode}")
        self.nl = NeighbourLists(dev, 1, int(2 * per) + 1, pair_mode)
        #: per-size-level grids for the list build when sizes vary by more than 2 (neighbors.py)
        self.levels = LevelGrids(dev, dims, [fp.domain_lo[k] for k in range(3)], [fp.domain_hi[k] for k in range(3)], model.dim)
        #: neighbour lists cut in the device loop since the last read (must stay 0)
        self.lists_overflowed = 0
        #: CUDA graphs captured by advance_to (one per change of the arrays it points at)
        self.graph_captures = 0
        #: the adaptivity operations ran since the last density: the next density sets their
        #: offset rho_bias (iisph.density_pairs_kernel bias_set; controller.Adaptivity._bias)
        self.bias_pending = False
        #: the host step's captured pressure solve (solve_graph) and what it was captured for
        self._host_solve_graph = None
        self._host_solve_graph_key = None
        #: captures of that graph so far (one per change of its arrays or constants)
        self.solve_graph_captures = 0
        #: run the solve's launches as the graph does (over the capacity, the loop as
        #: wp.capture_while) without capturing them: the CPU test of the graph's launches
        self.solve_over_capacity = False
        #: the host step's statistics, read once at its end: iterations, average and largest error
        #: (iisph.step_stats_kernel) and the step in float64 (iisph.fit_dt_limit_kernel)
        self.step_stats = wp.zeros(4, dtype=wp.float64, device=dev)
        #: an "always on" flag for the pressure kernels' ``active`` input outside the sweeps
        self._one = wp.ones(1, dtype=wp.int32, device=dev)
        #: sweeps per flag read of an eager solve (pressure_solve): SOLVE_BATCH on CUDA, 1 (wp.capture_while) on the CPU
        self.solve_batch = SOLVE_BATCH if wp.get_device(dev).is_cuda else 1
        #: the adaptivity stage (adaptivity/controller.py), or None for uniform particles
        self.adaptivity = None
        #: the hash grid matches the current positions (the adaptivity stage leaves it so)
        self.grid_valid = False
        #: every per-particle kernel of the step launched over the capacity, stopping at the
        #: device-side count (the captured adaptive step, step_graph; on the CPU its test);
        #: set for the span of one step's launches only
        self.over_capacity = False
        #: the adaptive step as graphs around its summary read (STEP_GRAPH): CUDA graphs, or on the
        #: CPU Warp's CPU graphs (there the test of the graphs, tests/test_step_graph.py)
        self.step_graph = step_graph_default(dev)
        #: the adaptive step's captured graphs (run_graph: name -> (key, graph)) and their captures
        self._step_graphs: dict = {}
        self._array_names: dict = {}
        self.step_graph_captures = 0
        #: the time left to the frame end [s], written before each host step (fit_dt_limit_kernel)
        self._dt_limit = wp.zeros(1, dtype=wp.float64, device=dev)
        #: the list build's size range on the lattice h_ref f^k (size_range; the captured adaptive
        #: step's; WARP_ASPH_ANCHOR_LEVELS=1 for any adaptive run, the A/B of its cells)
        self.anchor_levels = ANCHOR_LEVELS or self.step_graph

    # ------------------------------------------------------------------
    def _span(self, state: ParticleArrays) -> int:
        """The launch size of a per-particle kernel of the step: n, or the capacity while
        over_capacity (the kernels stop at state.count, the device-side count)."""
        return state.capacity if self.over_capacity else state.n

    def _params(self):
        """The FluidParams the step's kernels get: the model's, or in an over-capacity step the
        copy without h_max (_sweep_params: no kernel reads it, and a captured step must not hold a
        value that changes with every stage)."""
        return self._sweep_params() if self.over_capacity else self.model.params

    @property
    def packed_gathers(self) -> bool:
        """The sweeps gather x_j, P_j and a_j as 16-byte records, one 128-bit load each
        (pair mode 2: iisph.pressure_accel_packed / pressure_update_packed, 7.6 % faster per step
        than vec3 / float gathers at 1 M on the H200, docs/performance.md session 17)."""
        return self.pair_mode == 2

    @property
    def pair_mode(self) -> int:
        """What the pressure sweeps keep per pair (the neighbour lists allocate for it; see __init__)."""
        return self.nl.pair_mode

    def _gravity_and_h_min(self) -> tuple[float, float]:
        """|g| [m/s^2] and the finest support radius [m] (h_max while the finest is unknown):
        the scales of gravity_cfl and gravity_tolerance."""
        g = self.model.gravity_norm
        h = self.model.h_min if self.model.h_min > 0.0 else float(self.model.params.h_max)
        return g, h

    @property
    def dt_start(self) -> float:
        """Largest first step [s]: [solver] dt_start, at most dt_max; 0 (the default): dt_max, the
        first step is the CFL step.  Later steps grow by at most [solver] dt_growth each
        (iisph.dt_control_kernel)."""
        cfg = self.model.scene.solver
        if cfg.dt_start > 0.0:
            return min(cfg.dt_start, self.dt_max)
        return self.dt_max

    @property
    def dt_max(self) -> float:
        """Largest step [s]: [solver] dt_max, and gravity_cfl sqrt(h / |g|) for the finest support
        radius h (SPEC 5's CFL bounds the displacement by the velocity at the start of a step;
        this bounds the compression gravity adds within one, g dt^2 / h, at about 0.005; off
        by default, scene.SolverConfig.gravity_cfl)."""
        cfg = self.model.scene.solver
        g, h = self._gravity_and_h_min()
        if cfg.gravity_cfl <= 0.0 or g <= 0.0 or h <= 0.0:
            return cfg.dt_max
        limit = cfg.gravity_cfl * float(np.sqrt(h / g))
        if limit >= cfg.dt_max:
            return cfg.dt_max
        # a whole fraction of dt_max: frames that are whole multiples of dt_max stay whole
        # multiples of the step (Solver.compute_dt splits a remainder into two half steps, and
        # IISPH's pressure after such a step differs: p ~ density error / dt^2)
        return cfg.dt_max / float(np.ceil(cfg.dt_max / limit))

    @property
    def accel_tolerance(self) -> float:
        """gravity_tolerance |g| / h_min [1/s^2] (0: off): the stop criterion's tolerance is at most
        this times dt^2 (iisph.pressure_convergence_kernel; scene.SolverConfig.gravity_tolerance)."""
        cfg = self.model.scene.solver
        g, h = self._gravity_and_h_min()
        if cfg.gravity_tolerance <= 0.0 or g <= 0.0 or h <= 0.0:
            return 0.0
        return cfg.gravity_tolerance * g / h

    def _cfl_minima(self, state: ParticleArrays) -> None:
        """SPEC 5's CFL bound of every particle into dt_slots (iisph.cfl_kernel), reduced by the
        one-thread kernel after it (clamp_dt_kernel, fit_dt_kernel)."""
        cfg = self.model.scene.solver
        dev = self.model.device
        launch(iisph.dt_slots_start_kernel, dim=self.dt_slots.shape[0], outputs=[self.dt_slots], device=dev)
        launch(iisph.cfl_kernel, dim=self._span(state), inputs=[state.v, state.h, cfg.cfl, cfg.velocity_floor, state.count], outputs=[self.dt_slots], device=dev)

    def compute_dt(self, state: ParticleArrays, dt_limit: float = float("inf")) -> float:
        """CFL time step (SPEC 5) on the device, then fitted to dt_limit (the frame boundary); returns it
        (one host read; the host step fits without it, _fit_dt_on_device).

        Near a frame boundary the remaining time is split rather than clipped: a
        sliver of a step is dangerous in IISPH, whose pressure corrects the remaining
        density error within one step (velocity ~ error / dt).
        """
        self._fit_dt_on_device(state, dt_limit)
        return float(self.step_stats.numpy()[3])

    def _fit_dt_on_device(self, state: ParticleArrays, dt_limit: float) -> None:
        """The CFL step fitted to dt_limit on the device (iisph.fit_dt_limit_kernel); the step in
        float64 goes to step_stats[3], read with the step's statistics at its end."""
        self._dt_limit.fill_(float(dt_limit))
        self._fit_dt(state)

    def _fit_dt(self, state: ParticleArrays) -> None:
        """_fit_dt_on_device's launches, the time left in _dt_limit (a captured step's too)."""
        cfg = self.model.scene.solver
        dev = self.model.device
        self._cfl_minima(state)
        launch(iisph.clamp_dt_kernel, dim=1, inputs=[self.dt_slots, cfg.dt_min, self.dt_max], outputs=[self.dt, self.dt_cap], device=dev)
        launch(iisph.fit_dt_limit_kernel, dim=1, inputs=[self._dt_limit, wp.float64(1.0001), self.dt], outputs=[self.step_stats], device=dev)

    @property
    def lists_sized(self) -> bool:
        """The pair lists hold LIST_HEADROOM x the total of the last checked build: an unchecked
        build may follow (Adaptivity.apply; its overflow counter is read with the stage's summary)."""
        t = self.nl.last_total
        return t is not None and self.nl.pair_capacity >= LIST_HEADROOM * t

    def neighbours(self, state: ParticleArrays, check: bool = True, headroom: bool = False, part: str = "all") -> None:
        """The CSR neighbour lists of the current positions, from one hash grid (cell h_max) or,
        where sizes vary by more than LEVELS_FROM (2), the size-level grids (neighbors.LevelGrids; the one
        grid is then not built: nothing else reads it).

        ``check``: size the pair capacity from the count on the host (one integer read);
        the captured device loop passes False and relies on the overflow counter.
        ``headroom``: a checked build leaves room for LIST_HEADROOM x its pairs (growing to
        LIST_GROWTH x), so that the next adaptivity stage's first build can go unchecked.
        ``part``: "count", the grids and the lists' count pass and allocation only (no host read:
        the captured adaptive step's rebuild), finish_neighbours then reads and fills.
        """
        if state.capacity > self.nl.capacity:
            self.nl.reserve(state.capacity, state.capacity * self.nl.pairs_per_particle)
        h_min, h_max = self.size_range()
        lv = None
        grid = self.grid
        n = self._span(state)
        if self._use_levels(h_min, h_max):
            if self.over_capacity and not self.levels.fits_dense(state.capacity, h_min, h_max):
                raise RuntimeError("an over-capacity step needs the level cells (the level hash grids take the host's n; Solver.step_graph_ok)")
            self.levels.build(state.x, state.h, n, h_min, h_max, count=state.count)
            lv = self.levels
        elif self.dense is not None:
            self.dense.build(state.x, n, state.capacity, DENSE_CELL * h_max, count=state.count)
            grid = self.dense
        else:
            if self.over_capacity:
                raise RuntimeError("an over-capacity step needs the level cells or the dense cells (Solver.step_graph_ok)")
            self.grid.build(state.x[: state.n], GRID_CELL * h_max)
        if part == "count":
            self.nl.count_pass(grid, state.x, state.h, n, h_max, levels=lv, count=state.count)
            return
        sizing = {"headroom": LIST_HEADROOM, "growth": LIST_GROWTH} if headroom else {}
        self.nl.build(grid, state.x, state.h, n, h_max, check, levels=lv, count=state.count, **sizing)

    def finish_neighbours(self, state: ParticleArrays, headroom: bool = False) -> None:
        """After neighbours(part="count") over the capacity (a captured rebuild, Adaptivity.after_read):
        the checked build's read of the total and its fill pass, over the capacity and bounded by
        the count.  The pass kernel and its grid arguments are those count_pass kept on the host:
        the same while the graph's key holds (an eager build in between kept the same ones), but not
        its launch size, which an eager build in between set to its n."""
        n = state.capacity
        if headroom:
            self.nl.check_total(n, state.count, LIST_HEADROOM, LIST_GROWTH)
        else:
            self.nl.check_total(n, state.count)
        self.nl.fill_pass(n, state.count)

    def _use_levels(self, h_min: float, h_max: float) -> bool:
        """Whether the list build takes the size levels: where sizes vary by more than LEVELS_FROM,
        and with anchor_levels in any adaptive run (one level's cells where sizes vary less: the
        hash grid takes the host's n, the captured step cannot hold it)."""
        if h_min <= 0.0:
            return False
        return h_min * LEVELS_FROM < h_max or (self.anchor_levels and self.adaptivity is not None and self.dense is None)

    def size_range(self) -> tuple[float, float]:
        """(h_min, h_max) of the list build's grids and size levels: the model's, or with
        anchor_levels the lattice values h_ref f^k around them (f = LEVEL_FACTOR, h_ref the
        finest support of the scene), floor below and ceiling above.  Anchored, the level cells
        change only where the finest or coarsest support crosses a power of f, not with every
        stage, so that a captured adaptive step holds them (step_graph).  Correct for any range
        that contains every particle's h: each level is queried with its largest support."""
        h_min, h_max = self.model.h_min, float(self.model.params.h_max)
        if not self.anchor_levels or self.adaptivity is None or h_min <= 0.0 or h_max <= 0.0:
            return h_min, h_max
        f = LEVEL_FACTOR
        h_ref = self.adaptivity.h_fine
        lo = math.floor(math.log(h_min / h_ref) / math.log(f) + 1e-6)
        hi = math.ceil(math.log(h_max / h_ref) / math.log(f) - 1e-6)
        return h_ref * f**lo, h_ref * f ** max(hi, lo)

    @property
    def one_grid(self):
        """The grid the one-grid list build uses (neighbours): the dense cells (DENSE_CELLS) or the hash grid."""
        return self.dense if self.dense is not None else self.grid

    def walls(self, state: ParticleArrays) -> None:
        """lambda_i, grad lambda_i and d lambda_i / dh of every wall (SPEC 6): the boxes, then the
        mesh obstacles where the scene has any."""
        m = self.model
        n = self._span(state)
        launch(
            iisph.density_walls_kernel,
            dim=n,
            inputs=[state.x, state.h, state.cls, self._params(), m.obstacles_lo, m.obstacles_hi, m.tables, state.count],
            outputs=[state.lam, state.grad_lam, state.wall_dh, state.want_dh],
            device=m.device,
        )
        if m.mesh_obstacles.active:
            launch(
                density_mesh_walls_kernel, dim=n, inputs=[state.x, state.h, state.want_dh, m.dim, m.mesh_obstacles.params, state.count], outputs=[state.lam, state.grad_lam, state.wall_dh], device=m.device
            )

    def density(self, state: ParticleArrays) -> None:
        """rho, Omega, lambda, gw = rho_0 grad lambda and pw of the current pressure, for every
        particle (iisph: three kernels, the walls, the pair sums, the walls' size-gradient term)."""
        m = self.model
        nl = self.nl
        n = self._span(state)
        walls = [self._params(), m.obstacles_lo, m.obstacles_hi, m.tables, m.mesh_obstacles.params, state.count]
        self.walls(state)
        # the operations' offset is clamped at +-BIAS_MAX rho_0 (controller.Adaptivity.bias_max)
        max_bias = self.adaptivity.bias_max * m.rest_density if self.bias_pending else 0.0
        launch(
            iisph.density_pairs_kernel,
            dim=n,
            inputs=[nl.start, nl.end, nl.index, nl.xh, state.m, state.cls, state.beta, state.rho_o, state.rho_bias, state.phi, state.lam, state.wall_dh, state.p, self._params(),
                    1 if self.bias_pending else 0, max_bias, state.count],
            outputs=[state.rho, state.omega, state.size_grad, state.pw],
            device=m.device,
        )  # fmt: skip
        self.bias_pending = False
        launch(
            iisph.density_size_term_kernel,
            dim=n,
            inputs=[state.x, state.h, state.grad_lam, state.size_grad] + walls,
            outputs=[state.gw],
            device=m.device,
        )

    def advect(self, state: ParticleArrays, dt: wp.array | None = None) -> None:
        """v_adv and its (v_adv, m) record (iisph.advect_kernel), from the pw the density left;
        ``dt``: a one-element step length [s] (default the solver's; the momentum tests pass their own).
        The pair loops gather 16-byte records (gather.py): (x, h) of the lists' build, and (v, m)
        packed here."""
        m = self.model
        nl = self.nl
        dt = self.dt if dt is None else dt
        n = self._span(state)
        launch(pack_vec3_float_kernel, dim=n, inputs=[state.v, state.m, state.count], outputs=[state.vm], device=m.device)
        launch(iisph.advect_kernel, dim=n, inputs=[nl.start, nl.end, nl.index, nl.xh, state.vm, state.rho, state.pw, state.lam, self._params(), dt, state.count], outputs=[state.v_adv, state.vm_adv],
               device=m.device)  # fmt: skip

    def _predict(self, state: ParticleArrays) -> None:
        """Density, advection (gravity, walls' share, XSPH) and the pressure system's source
        and diagonal: everything of a step before the pressure solve (host and device loop)."""
        m = self.model
        cfg = m.scene.solver
        fp = m.params
        nl = self.nl
        self.density(state)
        self.advect(state)
        launch(
            iisph.iisph_setup,
            dim=self._span(state),
            inputs=[nl.start, nl.end, nl.index, nl.xh, state.vm_adv, state.rho, state.omega, state.gw, self._params(), self.dt, self.warm, cfg.density_relaxation, cfg.wall_density_relaxation,
                    self.relaxation_band, self.pair_mode, state.count],
            outputs=[state.rho_adv, state.a_ii, state.p, state.pw, nl.coef, state.xp],
            device=m.device,
        )

    @property
    def relaxation_band(self) -> float:
        """Density error [kg/m^3] up to which density_relaxation applies (iisph.RELAXATION_BAND tolerances)."""
        return iisph.RELAXATION_BAND * self.model.scene.solver.tolerance * self.model.params.rest_density

    def step(self, state: ParticleArrays, dt_limit: float = float("inf")) -> StepStats:
        """Advance ``state`` (in place) by one CFL time step of at most dt_limit seconds.

        Host reads: the statistics at the end (one array, with the step length); with adaptivity
        they come with the stage's summary, and the stage reads the pair count of its second list
        build (controller.Adaptivity.distribute).  Session 16: 5.4 reads per adaptive step before
        (the step length, two list sizes, the children asked for, the summary, the statistics)."""
        if self.step_graph_ok(state):
            c = self._graph_step(state, dt_limit)
            s = self.adaptivity.last_step_stats
            stats = StepStats(float(s[3]), int(s[0]), float(s[1]), float(s[2]), c.splits, c.merges, c.redistributions)
            self._count_stalls((stats,))
            return stats
        self._fit_dt_on_device(state, dt_limit)
        if not self.grid_valid:
            # with adaptivity: room for the stage's unchecked first build (Adaptivity.apply)
            self.neighbours(state, headroom=self.adaptivity is not None)
        self.grid_valid = False
        self._predict(state)
        # with solve_graph on CUDA: one replayed graph (pressure_solve)
        self.pressure_solve(state)
        self._finish_step(state)
        launch(iisph.step_stats_kernel, dim=1, inputs=[self.it, self.err_avg, self.err_last_max], outputs=[self.step_stats], device=self.model.device)
        c = None
        if self.adaptivity is not None:
            # queued behind the solve: the host launches the stage while the GPU still solves;
            # its one summary read carries the solve's statistics too
            c = self.adaptivity.apply(self, state)
            self.grid_valid = True
            s = self.adaptivity.last_step_stats
        else:
            # the solve's statistics, one read at the end of the step
            s = self.step_stats.numpy()
        stats = StepStats(float(s[3]), int(s[0]), float(s[1]), float(s[2]))
        self._count_stalls((stats,))
        if c is not None:
            stats.splits, stats.merges, stats.redistributions = c.splits, c.merges, c.redistributions
        return stats

    # ------------------------------------------------------------------
    # the adaptive step as CUDA graphs around its summary read (STEP_GRAPH)
    def step_graph_ok(self, state: ParticleArrays) -> bool:
        """Whether this adaptive step can run as the graphs (step_graph): the last stage left lists of the current particles
        with room for an unchecked build, there are free slots for the splits (else the stage
        reads and grows first), and the build takes the level cells or the dense cells (the hash
        grids take the host's n)."""
        ad = self.adaptivity
        if ad is None or not self.step_graph:
            return False
        if not (self.grid_valid and self.lists_sized and self.packed_gathers and ad.ops_over_capacity) or state.n == 0:
            return False
        from .adaptivity.controller import _short_of_slots

        if _short_of_slots(state):
            return False
        h_min, h_max = self.size_range()
        if self._use_levels(h_min, h_max):
            return self.levels.fits_dense(state.capacity, h_min, h_max)
        return self.dense is not None

    def graph_key(self, state: ParticleArrays, *extra) -> tuple:
        """What a captured part of the step holds: the address of every array of the objects it
        launches on (the particles, the lists, the grids, the surface distance's scratch, the
        stage's and the solver's own arrays; a growth or reallocation changes it), the values of
        every scalar and struct it was given (FluidParams and AdaptParams but for h_max, which no
        kernel reads; the solver's configuration; the anchored size range), and ``extra``."""
        ad = self.adaptivity
        objs = [state._scratch] + [vars(o) for o in (state, self.nl, self.levels, self.levels.box, self.dense, ad, ad.surface, self) if o is not None]
        ptrs = []
        for d in objs:
            # the names of the attributes that hold an array or None (a lazily made array), kept per
            # dict while its length holds: walking every attribute took 45 of graph_key's 100 us
            names = self._array_names.get(id(d))
            if names is None or names[0] != len(d):
                names = self._array_names[id(d)] = (len(d), [k for k, v in d.items() if v is None or type(v) is wp.array])
            ptrs.extend(v.ptr if type(v) is wp.array else (None if v is None else id(v)) for v in map(d.get, names[1]))
        cfg = self.model.scene.solver
        cfg_values = tuple(getattr(cfg, k) for k in cfg.__dataclass_fields__)
        ap_values = struct_key(ad.params, "h_max")
        scalars = (state.capacity, self.nl.pair_capacity, self.nl.stride, self.size_range(), self._sweep_params_key(), ap_values, cfg_values, self.dt_max,
                   self.accel_tolerance, self.relaxation_band, self.bias_pending, ad.bias_decay, ad.bias_max, ad.phi_max, ad.seed, self.reorder)
        return (tuple(ptrs), scalars, extra)

    def run_graph(self, name: str, key: tuple, fn) -> None:
        """fn's launches as a graph (a CUDA graph, on the CPU one of Warp's CPU graphs): captured on
        the first call and again when ``key`` changes, replayed otherwise; after a failed capture
        (step_graph off) fn runs as it is."""
        dev = self.model.device
        cuda = wp.get_device(dev).is_cuda
        if not self.step_graph:
            fn()
            return
        entry = self._step_graphs.get(name)
        if entry is None or entry[0] != key:
            try:
                with wp.ScopedCapture(device=dev, force_module_load=cuda) as cap:
                    fn()
            except Exception as exc:  # noqa: BLE001 - any failure of the capture: the run goes on eagerly
                # (tests/test_step_graph.py checks that step_graph stays on); a capture executes nothing: the same launches, eagerly, do this step's work, and
                # the steps after it run as the ordinary step does
                import warnings

                warnings.warn(f"the adaptive step's graph '{name}' could not be captured ({exc}); the adaptive steps run without graphs from here on", RuntimeWarning)
                self.step_graph = False
                self._step_graphs.clear()
                fn()
                return
            entry = self._step_graphs[name] = (key, cap.graph)
            self.step_graph_captures += 1
        wp.capture_launch(entry[1])

    def _graph_step(self, state: ParticleArrays, dt_limit: float):
        """One adaptive step (SPEC 7 order, then the adaptivity stage) with every per-particle
        launch over the capacity and bounded by the device-side count, so that no launch depends
        on the host's n: on CUDA the step up to the stage's summary is one captured graph (the
        CFL step fitted to dt_limit, density, advection, the pressure solve as a conditional node,
        integration, the reordering where due, the stage's unchecked list build, the surface
        distance, the operations), then the one summary read, and where particles changed a
        second graph (the compaction and the new lists' count pass) and the lists' total read
        before their fill pass (Adaptivity.after_read).  The same launches as Solver.step in the
        same order, the same trajectory (tests/test_step_graph.py)."""
        ad = self.adaptivity
        self.over_capacity = True
        try:
            # the arrays a capture must not allocate: the reordering's sort keys, the gather's
            # scratch, the surface distance's buffers
            self._reserve_sort_keys(state)
            state.reserve_scratch()
            ad.surface.grow(state.capacity)
            self.prepare_levels(state)
            self._dt_limit.fill_(float(dt_limit))
            due = bool(self.reorder and state.n > 1 and ad.stages % reorder_interval(state.n) == 0)
            ad.stages += 1
            self.grid_valid = False
            # one graph per variant (the reordering due or not, the operations' offset to set or
            # not: the density pass's arguments), each captured again only when its key changes
            name = f"step{int(due)}{int(self.bias_pending)}"
            self.run_graph(name, self.graph_key(state, name), lambda: self._step_to_summary(state, due))
            # what density() sets on the host as it launches (a replay runs no host code)
            self.bias_pending = False
            c = ad.after_read(self, state, state.n, True)
            self.grid_valid = True
            return c
        finally:
            self.over_capacity = False

    def prepare_levels(self, state: ParticleArrays) -> None:
        """The level cells' tiny arrays and sort arrays for the current size range and capacity,
        before a capture (a capture may not allocate or copy from the host: made inside the
        rebuild's capture after a change of the size range, they gave other lists on replay, CPU
        graphs, session 28)."""
        h_min, h_max = self.size_range()
        if self._use_levels(h_min, h_max):
            self.levels.prepare(state.capacity, h_min, h_max)
        elif self.dense is not None:
            self.dense.reserve(state.capacity, DENSE_CELL * h_max)

    def _step_to_summary(self, state: ParticleArrays, reorder: bool) -> None:
        """_graph_step's launches up to the summary read (the captured graph)."""
        ad = self.adaptivity
        dev = self.model.device
        self._fit_dt(state)
        self._predict(state)
        self.pressure_solve(state)
        self._finish_step(state)
        launch(iisph.step_stats_kernel, dim=1, inputs=[self.it, self.err_avg, self.err_last_max], outputs=[self.step_stats], device=dev)
        if reorder:
            self.reorder_particles(state)
        self.nl.overflow.zero_()
        self.neighbours(state, check=False)
        ad.surface_distance(self, state)
        if ad.bias_decay is not None:
            ad._bias(self, state)
        ad._operations(self, state, dim=state.capacity)

    # ------------------------------------------------------------------
    def _pressure_accel(self, state: ParticleArrays, sweep: bool = False, dim: int | None = None) -> None:
        """a_p of SPEC (8) from the kept pressure terms (each sweep, and the final one after the solve).
        ``sweep``: a sweep's, which does nothing once the loop flag says the solve has ended, and
        with the packed records (pair mode 2) writes the (a_p, 0) records the update gathers.
        ``dim``: the launch size (default n; the capacity in the replayed solve graph, where the
        packed kernel stops at the device-side count)."""
        nl = self.nl
        active = self.loop_flag if sweep else self._one
        dev = self.model.device
        if self.packed_gathers:
            if sweep:
                launch(iisph.pressure_accel_packed, dim=state.n if dim is None else dim, inputs=[nl.start, nl.end, nl.index, nl.coef, state.xp, state.gw, active, state.count],
                       outputs=[state.ap4], device=dev)
            else:
                # the final a_p after the solve (xp's P is the final one)
                launch(iisph.pressure_accel_final_packed, dim=self._span(state), inputs=[nl.start, nl.end, nl.index, nl.coef, state.xp, state.gw, state.count], outputs=[state.a_p], device=dev)
            return
        launch(
            iisph.pressure_accel,
            dim=state.n,
            inputs=[nl.start, nl.end, nl.index, state.x, state.m, state.h, state.pw, state.gw, self.model.params, active],
            outputs=[state.a_p],
            device=dev,
        )

    def _pressure_sweep(self, state: ParticleArrays, over_capacity: bool = False) -> None:
        """One Jacobi sweep: a_p, the update, the convergence check, the best iterate kept.
        ``over_capacity``: launched over the capacity, each kernel stopping at the device-side
        count (the replayed solve graph; packed sweeps only)."""
        m = self.model
        cfg = m.scene.solver
        dev = m.device
        packed = self.packed_gathers
        n = state.capacity if over_capacity and packed else state.n
        fp = self._sweep_params()
        self._pressure_accel(state, sweep=True, dim=n)
        nl = self.nl
        sweep_args = [state.rho, state.omega, state.gw, state.ap4 if packed else state.a_p, state.rho_adv, state.a_ii, fp, self.dt, cfg.relaxation, cfg.density_relaxation, cfg.wall_density_relaxation,
                      self.relaxation_band, self.loop_flag, self.cheb_w]
        if packed:
            kernel, head = iisph.pressure_update_packed, [nl.start, nl.end, nl.index, nl.coef, state.xp, state.m]
            sweep_args.append(state.count)
        else:
            kernel, head = iisph.pressure_update, [nl.start, nl.end, nl.index, state.x, state.m, state.h]
        launch(kernel, dim=n, inputs=head + sweep_args, outputs=[state.p, state.pw, self.err_sum, self.err_max, state.p_prev], device=dev)
        # one block: sums the slots, decides, and clears the slots for the next sweep (on the CPU
        # one thread: the tile reductions are slow there)
        conv_in = [self.err_sum, self.err_max, cfg.min_iterations, cfg.max_iterations, cfg.tolerance, self.accel_tolerance, self.dt, cfg.chebyshev, cfg.chebyshev_start]
        conv_out = [self.it, self.err_avg, self.err_last_max, self.loop_flag, self.best_err, self.best_flags, self.cheb_w]
        if wp.get_device(dev).is_cpu:
            launch(iisph.pressure_convergence_serial_kernel, dim=1, inputs=conv_in, outputs=conv_out, device=dev)
        else:
            # wp.launch_tiled's launch (one block of ERROR_SLOTS lanes), through the replayed launches
            slots = int(iisph.ERROR_SLOTS)
            launch(iisph.pressure_convergence_kernel, dim=[1, slots], inputs=conv_in, outputs=conv_out, device=dev, block_dim=slots)
        launch(iisph.keep_best_kernel, dim=n, inputs=[self.best_flags, state.p_prev, state.count], outputs=[state.p_best], device=dev)

    def pressure_solve(self, state: ParticleArrays) -> None:
        """Relaxed Jacobi until converged (SPEC 5), as a device-controlled loop.

        wp.capture_while: on CUDA inside a captured graph a conditional node, no host
        read at all.  Run eagerly on CUDA (the host step) the sweeps go in batches of
        SOLVE_BATCH with one read of the loop flag after each batch (capture_while eagerly reads
        it before every sweep: 4-5 reads in an adaptive step's 3-4 sweeps); the sweeps of a
        batch launched after the solve ended do nothing (their kernels test the flag), and the
        iteration count and result are those of the one-read-per-sweep loop.  On the CPU reads
        cost nothing and idle sweeps would not be free: capture_while as it is.
        """
        dev = self.model.device
        if self.solve_graph and not wp.get_device(dev).is_capturing:
            self._replay_solve_graph(state)
            return
        self._pressure_solve_body(state, over_capacity=self.solve_over_capacity or self.over_capacity)

    def _pressure_solve_body(self, state: ParticleArrays, over_capacity: bool = False) -> None:
        """pressure_solve's launches (``over_capacity``: every per-particle kernel over the
        capacity, stopping at the device-side count; the loop as wp.capture_while)."""
        dev = self.model.device
        # the loop state and the error slots (the slots start at zero; each sweep's convergence
        # check clears them again)
        launch(iisph.pressure_loop_start_kernel, dim=int(iisph.ERROR_SLOTS), outputs=[self.it, self.loop_flag, self.best_err, self.best_flags, self.err_sum, self.err_max, self.cheb_w], device=dev)
        if over_capacity:
            wp.capture_while(self.loop_flag, self._pressure_sweep, state=state, over_capacity=True)
        elif self.solve_batch > 1 and not wp.get_device(dev).is_capturing:
            # (each launch replays its recorded wp.Launch, launch.py: the sweeps' 14-24 arguments
            # are not packed again, 0.1-0.15 ms of host time per sweep on the H200 machine,
            # docs/performance.md session 17)
            while True:
                for _ in range(self.solve_batch):
                    self._pressure_sweep(state)
                if not int(self.loop_flag.numpy()[0]):
                    break
        else:
            wp.capture_while(self.loop_flag, self._pressure_sweep, state=state)
        # an unconverged solve hands back its best iterate (iisph.pressure_convergence_kernel)
        n = state.capacity if over_capacity else state.n
        launch(iisph.restore_best_kernel, dim=n, inputs=[self.best_flags, state.p_best, state.rho, state.omega, state.count], outputs=[state.p, state.pw, state.xp], device=dev)

    @property
    def solve_graph(self) -> bool:
        """The host step's pressure solve as one CUDA graph, captured once and replayed every step
        (WARP_ASPH_HOST_SOLVE_GRAPH=1; CUDA, packed sweeps): its kernels run over the capacity and
        stop at the device-side count, so the particle count may change between replays, and the
        loop is a conditional node (no host read of the loop flag, no sweeps launched past
        convergence).  Recaptured when an array it points at or a constant it holds changes
        (_solve_graph_key)."""
        return self.host_solve_graph and self.packed_gathers and wp.get_device(self.model.device).is_cuda

    def _solve_graph_key(self, state: ParticleArrays) -> tuple:
        """What the captured solve holds: the arrays' addresses, the launch size, and the values of
        its scalar and struct arguments (FluidParams by value: the graph keeps the captured copy)."""
        nl = self.nl
        arrays = (nl.start, nl.end, nl.index, nl.coef, state.xp, state.ap4, state.m, state.rho, state.omega, state.gw, state.rho_adv, state.a_ii, state.p, state.pw, state.p_prev, state.p_best,
                  state.count, self.dt, self.cheb_w)
        cfg = self.model.scene.solver
        return (state.capacity, tuple(a.ptr for a in arrays), self._sweep_params_key(), self.accel_tolerance, self.relaxation_band,
                cfg.relaxation, cfg.density_relaxation, cfg.wall_density_relaxation, cfg.min_iterations, cfg.max_iterations, cfg.tolerance, cfg.chebyshev, cfg.chebyshev_start)

    def _sweep_params_key(self) -> bytes:
        """The FluidParams values the sweeps get (_sweep_params): every field but h_max (the
        struct's bytes, h_max's left out: 0.4 us, where reading the fields took 15 us)."""
        return struct_key(self.model.params, "h_max")

    def _sweep_params(self):
        """FluidParams for the sweeps: the model's, with h_max = 0.  h_max is the list build's
        cell, which no kernel of the solve reads, and it changes with nearly every adaptivity
        stage; a graph holds its structs by value, so the replayed solve graph would be
        captured again at each change.  Zeroed here (in the eager solve too), a sweep that ever
        read it would read 0 in every test, not a stale value in the graph alone."""
        key = self._sweep_params_key()
        if getattr(self, "_sweep_fp_key", None) != key:
            fp = self.model.params
            q = iisph.FluidParams()
            for k in fp._cls.vars:
                setattr(q, k, getattr(fp, k))
            q.h_max = 0.0
            self._sweep_fp, self._sweep_fp_key = q, key
        return self._sweep_fp

    def _replay_solve_graph(self, state: ParticleArrays) -> None:
        """pressure_solve as the replayed graph (solve_graph)."""
        key = self._solve_graph_key(state)
        if self._host_solve_graph is None or self._host_solve_graph_key != key:
            with wp.ScopedCapture(device=self.model.device) as cap:
                self._pressure_solve_body(state, over_capacity=True)
            self._host_solve_graph, self._host_solve_graph_key = cap.graph, key
            self.solve_graph_captures += 1
        wp.capture_launch(self._host_solve_graph)

    def _finish_step(self, state: ParticleArrays) -> None:
        """Final pressure acceleration, integration, walls."""
        m = self.model
        dev = m.device
        n = self._span(state)
        fp = m.params
        self._pressure_accel(state)
        launch(iisph.dt_control_kernel, dim=1, inputs=[self.it, m.scene.solver.max_iterations, m.scene.solver.dt_growth, m.scene.solver.warm_start, self.dt], outputs=[self.dt_cap, self.warm], device=dev)
        launch(iisph.integrate_kernel, dim=n, inputs=[state.v_adv, state.a_p, self.dt, state.v_o, state.count], outputs=[state.beta, state.x, state.v, state.x_old], device=dev)
        launch(
            enforce_walls,
            dim=n,
            inputs=[state.x_old, state.m, fp.rest_density, WALL_MARGIN, m.dim, fp.domain_lo, fp.domain_hi, m.obstacles_lo, m.obstacles_hi, state.count],
            outputs=[state.x, state.v],
            device=dev,
        )
        if m.mesh_obstacles.active:
            launch(
                enforce_mesh_walls,
                dim=n,
                inputs=[state.x_old, state.m, state.h, fp.rest_density, WALL_MARGIN, m.dim, fp.domain_lo, fp.domain_hi, m.mesh_obstacles.params, state.count],
                outputs=[state.x, state.v],
                device=dev,
            )

    # ------------------------------------------------------------------
    # the device loop: whole steps without host synchronisation
    @property
    def supports_device_loop(self) -> bool:
        """True while no stage needs the host between steps (no adaptivity: its capacity and counts are host-side)."""
        return self.adaptivity is None

    def _count_stalls(self, steps) -> None:
        """Carry stall_run over these steps, in order (the host form of iisph.end_step_kernel's count)."""
        cfg = self.model.scene.solver
        lim = stall_dt(cfg.dt_min)
        for st in steps:
            self.stall_run = self.stall_run + 1 if st.iterations >= cfg.max_iterations and st.dt <= lim else 0

    @property
    def stalled(self) -> bool:
        """True once STALL_STEPS consecutive steps at dt_min stopped at max_iterations: the step
        control cannot shorten the step further, so the run cannot go on (runner.check_state)."""
        return self.stall_run >= STALL_STEPS

    def _device_step(self, state: ParticleArrays) -> None:
        """One step with dt, time and statistics on the device (SPEC 7 order)."""
        m = self.model
        cfg = m.scene.solver
        dev = m.device
        self._cfl_minima(state)
        launch(iisph.fit_dt_kernel, dim=1, inputs=[self.dt_slots, self.t, self.t_end, cfg.dt_min, self.dt_max], outputs=[self.dt, self.dt_last, self.dt_cap], device=dev)
        self.neighbours(state, check=False)
        self._predict(state)
        self.pressure_solve(state)
        self._finish_step(state)
        launch(
            iisph.end_step_kernel,
            dim=1,
            inputs=[self.dt, self.dt_last, self.t_end, self._eps, self.it, self.err_avg, self.err_last_max, RECORD_CAPACITY,
                    cfg.max_iterations, stall_dt(cfg.dt_min), STALL_STEPS],
            outputs=[self.t, self.rec_count, self.rec_dt, self.rec_it, self.rec_avg, self.rec_max, self.stall_count, self.step_flag],
            device=dev,
        )

    def advance_to(self, state: ParticleArrays, time: float, t_end: float) -> tuple[float, list[StepStats]]:
        """Steps from ``time`` to ``t_end`` with the loop on the device; returns (new time, per-step stats).

        On CUDA one step (with its pressure iteration as a conditional node) is captured
        once as a graph and replayed, with one read of the continue flag per step (the
        grid sort's scratch memory may not live in a conditional body, so the step loop
        itself cannot be one); the records are read once per call.  Elsewhere the loop
        runs eagerly through the same code (wp.capture_while).
        """
        if not self.supports_device_loop:
            raise RuntimeError("advance_to needs a solver without host-side stages (adaptivity)")
        dev = self.model.device
        self._eps = wp.float64(1e-9 * max(1.0, abs(t_end)))
        if self.reorder and state.n > 1:
            self.reorder_particles(state)
        # size the neighbour lists on the current state (host-checked build), with
        # headroom for the frame: the loop below cannot grow them
        self.neighbours(state, check=True)
        need = int(self.nl.total.numpy()[0])
        if LIST_HEADROOM * need > self.nl.pair_capacity:
            # grow to LIST_GROWTH x need, not to the headroom itself: growing to exactly 1.5 x need
            # reallocated the lists (and so re-captured the step's graph, tens of ms) in every
            # frame whose pair count had risen at all (docs/performance.md, session 12)
            self.nl.reserve(self.nl.capacity, self.nl.capped_pairs(int(LIST_GROWTH * need) + 1, state.n))
        out: list[StepStats] = []
        self.grid_valid = False
        self.stall_count.assign(np.array([self.stall_run], dtype=np.int32))  # host steps may have counted
        while time < t_end - float(self._eps):
            self.t.assign(np.array([time], dtype=np.float64))
            self.t_end.assign(np.array([t_end], dtype=np.float64))
            self.rec_count.zero_()
            self.step_flag.fill_(1)
            if dev.is_cuda and self.use_graph:
                # dt_max is baked into the captured step (gravity_cfl makes it depend on h)
                key = (state.n, state.x.ptr, state.capacity, float(self.model.params.h_max), self.dt_max, self.accel_tolerance, float(self._eps),
                       self.nl.index.ptr, self.nl.coef.ptr, self.nl.pair_capacity, self.nl.start.ptr, self.nl.end.ptr)
                if self._graph is None or self._graph_key != key:
                    self.grid.reserve(state.capacity)
                    if self.dense is not None:
                        self.dense.reserve(state.capacity, DENSE_CELL * float(self.model.params.h_max))
                    # one step per graph: the hash-grid sort and the list scan allocate scratch
                    # memory, which a conditional body (capture_while) may not contain, so the
                    # step loop stays on the host (one flag read per step); the pressure
                    # iteration inside the step is a conditional node
                    with wp.ScopedCapture(device=dev, force_module_load=True) as cap:
                        self._device_step(state)
                    self._graph, self._graph_key = cap.graph, key
                    self.graph_captures += 1
                while True:
                    wp.capture_launch(self._graph)
                    if not int(self.step_flag.numpy()[0]):
                        break
            else:
                wp.capture_while(self.step_flag, self._device_step, state=state)
            k = min(int(self.rec_count.numpy()[0]), RECORD_CAPACITY)
            dts, its = self.rec_dt.numpy()[:k], self.rec_it.numpy()[:k]
            avgs, mxs = self.rec_avg.numpy()[:k], self.rec_max.numpy()[:k]
            out.extend(StepStats(float(a), int(b), float(c), float(d)) for a, b, c, d in zip(dts, its, avgs, mxs))
            time = float(self.t.numpy()[0])
            cut = int(self.nl.overflow.numpy()[0])
            if cut:
                # lists were cut in this loop (compression beyond the 1.5 x headroom): grow, count, warn
                self.lists_overflowed += cut
                self.nl.overflow.zero_()
                self.nl.reserve(self.nl.capacity, self.nl.capped_pairs(2 * self.nl.pair_capacity, state.n))
                import warnings

                warnings.warn(f"neighbour lists overflowed by {cut} pairs before t = {time:.6g} s; capacity doubled", RuntimeWarning)
            if k == 0 or (k and not np.isfinite(avgs[-1])):
                break
            self._count_stalls(out[len(out) - k:])
            if self.stalled:
                break  # end_step_kernel stopped the loop (STALL_STEPS): runner.check_state reports it
        return time, out

    def _reserve_sort_keys(self, state: ParticleArrays) -> None:
        """The reordering's sort keys and values for the capacity (twice it: the sort's scratch)."""
        if self._sort_keys is None or self._sort_keys.shape[0] < 2 * state.capacity:
            self._sort_keys = wp.empty(2 * state.capacity, dtype=wp.int32, device=self.model.device)
            self._sort_values = wp.empty(2 * state.capacity, dtype=wp.int32, device=self.model.device)

    def reorder_particles(self, state: ParticleArrays) -> None:
        """Spatial reordering of every particle array: sort by cell (size h_max) of the domain box."""
        dev = self.model.device
        n = self._span(state)
        self._reserve_sort_keys(state)
        fp = self.model.params
        lo = np.array(fp.domain_lo, dtype=np.float64)
        hi = np.array(fp.domain_hi, dtype=np.float64)
        cell = max(float(self.size_range()[1]), 1e-9)
        dims = np.maximum(np.ceil((hi - lo) / cell).astype(np.int64), 1)
        if self.model.dim == 2:
            dims[2] = 1
        while int(np.prod(dims)) >= 2**31 - 1:  # int32 keys: coarser sort cells
            cell *= 2.0
            dims = np.maximum(np.ceil((hi - lo) / cell).astype(np.int64), 1)
            if self.model.dim == 2:
                dims[2] = 1
        launch(
            dense_key_kernel,
            dim=n,
            inputs=[state.x, fp.domain_lo, 1.0 / cell, int(dims[0]), int(dims[1]), int(dims[2]), state.count],
            outputs=[self._sort_keys, self._sort_values],
            device=dev,
        )
        # over the capacity the slots past the count sort last (dense_key_kernel), where they are
        sort_by_cell(self._sort_keys, self._sort_values, n, int(np.prod(dims)))
        if self.over_capacity:
            state.permute_over_capacity(self._sort_values)
        else:
            state.permute(self._sort_values)
