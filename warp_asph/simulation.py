"""The public Python API: ``Simulation(scene, device)``.

It seeds the fluid, builds the Model / ParticleArrays (the state) / Solver and
advances time; it knows nothing of files (runner.py and usd.py do that).
"""

from __future__ import annotations

import functools
import math
import warnings

import numpy as np
import warp as wp

from .kernels import ETA, w_np
from .particles import ParticleArrays
from .scene import Scene, shape_velocity
from .emitters import Sources
from .hydrostatic import hydrostatic_pressure
from .mesh_boundary import inside_mesh, remove_inside
from .solver import Model, Solver, StepStats, lattice_spacing_over_h

#: initial particle capacity of an adaptive scene, as a multiple of its seeded particles
ADAPTIVE_CAPACITY = 2


class StallWarning(RuntimeWarning):
    """Simulation.advance stopped before its end: the pressure solve stalled at dt_min (solver.STALL_STEPS)."""


@functools.lru_cache(maxsize=None)
def lattice_density_factor(dim: int, eta: float) -> float:
    """S such that a particle on a regular lattice of spacing dx and mass rho_0 dx^d / S has density rho_0.

    The lattice sum sum_j V W(r_j, h) of the cubic spline is not exactly 1; the
    mass is corrected instead, and h follows from the corrected mass by SPEC (1)
    (a fixed point, converged in a few iterations).
    """
    k = np.arange(-4, 5)
    grids = np.meshgrid(*([k] * dim), indexing="ij")
    r = np.sqrt(sum(g.astype(np.float64) ** 2 for g in grids)).ravel()
    s = 1.0
    for _ in range(20):
        h = eta * (1.0 / s) ** (1.0 / dim)  # in units of dx, V = 1
        s_new = float(np.sum(w_np(r, h, dim) / s))  # sum_j m_j W with m_j = 1/s (rho_0 = 1)
        s = s * s_new
    return s


def lattice_spacing(scene: Scene) -> np.ndarray:
    """Per-axis spacing of the initial lattice: L_k / round(L_k / dx) over the domain's extent L_k.

    The lattice fits the domain, so its first and last layers sit half a spacing
    from both walls, where boundary.py's wall integrals give rest density.  One
    anchored at domain_min alone left the layer at the opposite wall anywhere
    between 0 and 1 spacing from it (0.36 dx with dx = 0.028 m in a 1.2 m tank),
    denser than rest there and kicked at the start.  The spacing differs from
    [fluid] spacing by at most dx / (2 L_k / dx) (0.5 % with 100 spacings).
    """
    sim = scene.simulation
    ext = np.array(sim.domain_max, dtype=np.float64) - np.array(sim.domain_min, dtype=np.float64)
    cells = np.maximum(1.0, np.round(ext / scene.fluid.spacing))
    return ext / cells


def seed_fluid(scene: Scene) -> dict[str, np.ndarray]:
    """Regular lattice (fitted to the domain walls, lattice_spacing) over every fluid shape.

    The lattice is global, so overlapping shapes do not double particles
    (the first shape listed gives the initial velocity).
    """
    sim, fluid = scene.simulation, scene.fluid
    dim = sim.dimension
    dx = lattice_spacing(scene)
    origin = np.array(sim.domain_min, dtype=np.float64) + 0.5 * dx
    keys, shapes = [], []
    for b in fluid.blocks:
        lo = np.ceil((np.array(b.min) - origin) / dx - 1e-9).astype(np.int64)
        hi = np.floor((np.array(b.max) - origin) / dx + 1e-9).astype(np.int64)
        axes = [np.arange(lo[k], hi[k] + 1) for k in range(dim)]
        idx = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
        keys.append(idx)
        shapes.append(np.full(len(idx), len(shapes)))
    for sp in fluid.spheres:
        c = np.array(sp.center)
        lo = np.ceil((c - sp.radius - origin) / dx - 1e-9).astype(np.int64)
        hi = np.floor((c + sp.radius - origin) / dx + 1e-9).astype(np.int64)
        axes = [np.arange(lo[k], hi[k] + 1) for k in range(dim)]
        idx = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
        pos = origin + idx * dx
        inside = np.sum((pos - c) ** 2, axis=1) <= sp.radius**2 * (1 + 1e-9)
        idx = idx[inside]
        keys.append(idx)
        shapes.append(np.full(len(idx), len(shapes)))
    if not keys:  # emitters only: no initial fluid
        keys, shapes = [np.zeros((0, dim), np.int64)], [np.zeros(0, np.int64)]
    idx = np.concatenate(keys)
    owner = np.concatenate(shapes)
    _, first = np.unique(idx, axis=0, return_index=True)
    first.sort()
    idx, owner = idx[first], owner[first]
    pos = origin + idx * dx
    vel = np.zeros_like(pos)
    for k, shape in enumerate(list(fluid.blocks) + list(fluid.spheres)):
        mine = owner == k
        vel[mine] = shape_velocity(shape, pos[mine])
    # keep only points strictly inside the domain (shapes touching a wall) and outside obstacles
    keep = np.all((pos > np.array(sim.domain_min)) & (pos < np.array(sim.domain_max)), axis=1)
    for o in scene.obstacles:
        keep &= ~np.all((pos > np.array(o.min)) & (pos < np.array(o.max)), axis=1)
    pos, vel = pos[keep], vel[keep]
    n = len(pos)
    s = lattice_density_factor(dim, ETA[dim])
    mass = fluid.rest_density * float(np.prod(dx)) / s
    h = ETA[dim] * (mass / fluid.rest_density) ** (1.0 / dim)
    x3 = np.zeros((n, 3))
    x3[:, :dim] = pos
    v3 = np.zeros((n, 3))
    v3[:, :dim] = vel
    return {
        "x": x3,
        "v": v3,
        "m": np.full(n, mass),
        "h": np.full(n, h),
        "rho": np.full(n, fluid.rest_density),
        "p": np.zeros(n),
        "omega": np.ones(n),
        "id": np.arange(n),
        "beta": np.zeros(n),
        "cls": np.full(n, 2),
        "phi": np.zeros(n),
    }


def seed_particles(scene: Scene) -> dict[str, np.ndarray]:
    """The scene's initial particles before [fluid] jitter: the lattice (seed_fluid), or with
    adaptivity the adaptive sample (adaptivity/sampling.seed_adaptive at the default or given phi_max)."""
    if not scene.adaptivity.enabled:
        return seed_fluid(scene)
    from .adaptivity.controller import base_masses
    from .adaptivity.sampling import seed_adaptive

    dim = scene.simulation.dimension
    _, _, phi_max = base_masses(scene, lattice_density_factor(dim, ETA[dim]))
    return seed_adaptive(scene, phi_max)


#: seed of [fluid] jitter's displacements (fixed: a scene always seeds the same particles)
JITTER_SEED = 20170730


def jitter_positions(scene: Scene, data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """[fluid] jitter: move every seeded particle by a uniform random share (within +-jitter) of its
    own lattice spacing ((m S / rho_0)^(1/d), S = lattice_density_factor) on each axis.

    A particle that would leave the domain or enter a box obstacle keeps its lattice position (the
    mesh obstacles' test, remove_inside, runs after this).  Velocities stay those of the lattice
    point: a linear field moves by at most jitter spacings x |G|.
    """
    jit = scene.fluid.jitter
    n = len(data["x"])
    if jit <= 0.0 or n == 0:
        return data
    dim = scene.simulation.dimension
    s = lattice_density_factor(dim, ETA[dim])
    spacing = (np.asarray(data["m"], dtype=np.float64) * s / scene.fluid.rest_density) ** (1.0 / dim)
    rng = np.random.default_rng(JITTER_SEED)
    x = np.array(data["x"], dtype=np.float64)
    moved = x.copy()
    moved[:, :dim] += rng.uniform(-jit, jit, (n, dim)) * spacing[:, None]
    sim = scene.simulation
    ok = np.all((moved[:, :dim] > np.array(sim.domain_min)) & (moved[:, :dim] < np.array(sim.domain_max)), axis=1)
    for o in scene.obstacles:
        ok &= ~np.all((moved[:, :dim] >= np.array(o.min)) & (moved[:, :dim] <= np.array(o.max)), axis=1)
    x[ok] = moved[ok]
    return {**data, "x": x}


def _saved_particles(saved: dict) -> dict[str, np.ndarray]:
    """The particle fields of a ``Simulation.state_dict()``; every persistent field must be there."""
    from .particles import FIELDS

    saved = dict(saved)
    if "particle.rho_bias" not in saved and "particle.x" in saved:
        # added after format 1 was fixed: a state saved before it had no operations' offset (0)
        saved["particle.rho_bias"] = np.zeros(len(saved["particle.x"]), dtype=np.float32)
    missing = [f.name for f in FIELDS if f.persistent and f"particle.{f.name}" not in saved]
    if missing:
        raise ValueError(f"saved state lacks the particle fields {', '.join(missing)}")
    return {f.name: np.asarray(saved[f"particle.{f.name}"]) for f in FIELDS if f.persistent}


class Simulation:
    """An incompressible SPH simulation of one scene on one Warp device.

    >>> sim = Simulation(load_scene("examples/dam_break_2d.toml"), device="cpu")
    >>> sim.advance(0.1); sim.particles()["position"].shape
    """

    def __init__(self, scene: Scene, device=None, *, saved: dict | None = None):
        """``saved``: a ``state_dict()`` to continue from (checkpoint.py) instead of seeding the fluid."""
        wp.init()
        self.scene = scene
        self.device = wp.get_device(device)
        self.dim = scene.simulation.dimension
        self.model = Model(scene, self.device)
        self.adaptive = bool(scene.adaptivity.enabled)
        data = _saved_particles(saved) if saved is not None else seed_particles(scene)
        if saved is None:
            data = jitter_positions(scene, data)
            data = remove_inside(data, self.model.mesh_obstacles)
        #: emitters and outflow regions (emitters.py), or None
        self.sources = Sources(scene, self.device, lattice_density_factor(self.dim, ETA[self.dim])) if scene.emitters or scene.outflows else None
        # adaptive: room for the splits from the start (operations.split_kernel refuses a split
        # that does not fit and the stage grows the capacity after it, without a host read
        # before the split; the old read grew it to 2 x at the first split)
        self.state = ParticleArrays(max(len(data["x"]), 1) * (ADAPTIVE_CAPACITY if scene.adaptivity.enabled else 1), self.device)
        self.state.set_from_numpy(data)
        h_max = float(np.max(data["h"])) if len(data["h"]) else 0.0
        self.model.set_h_max(max(h_max, self.sources.max_support if self.sources else 0.0))
        self.solver = Solver(self.model)
        if self.adaptive:
            from .adaptivity.controller import Adaptivity

            self.solver.adaptivity = Adaptivity(self.model, lattice_density_factor(self.dim, ETA[self.dim]))
            self.solver.adaptivity.update_h_max(self.state)
        self.time = 0.0
        self.step_count = 0
        #: advance() through the solver's device loop when it can (False: step by step from the host)
        self.device_loop = True
        self.history: list[StepStats] = []
        if saved is not None:
            self._restore_solver_state(saved)
            return
        # density and Omega of the initial state, so that particles() is meaningful before the first step
        self.solver.neighbours(self.state)
        self.solver.density(self.state)
        if self.adaptive:
            self.solver.adaptivity.surface_distance(self.solver, self.state, initial=True)
            self.solver.adaptivity.relax_initial_masses(self.solver, self.state)
            self.solver.adaptivity.offset_seed_compression(self.state)
        if scene.fluid.initial_pressure == "hydrostatic":
            self._seed_hydrostatic_pressure()

    def _seed_hydrostatic_pressure(self) -> None:
        """p = rho_0 |g| depth for fluid resting on a solid (hydrostatic.py); the first solve starts
        from all of it (Solver.warm)."""
        st, dim, sim = self.state, self.dim, self.scene.simulation
        if st.n == 0:
            return
        x = st.x.numpy()[: st.n, :dim]
        # each particle's lattice spacing, from its support radius (SPEC 1)
        dx = st.h.numpy()[: st.n].astype(np.float64) * lattice_spacing_over_h(dim)
        mo = self.model.mesh_obstacles
        inside = (lambda q: inside_mesh(mo, np.pad(q, ((0, 0), (0, 3 - dim))))) if mo.active else None
        p = hydrostatic_pressure(x, dx, sim.gravity, self.scene.fluid.rest_density, sim.domain_min, sim.domain_max, self.scene.obstacles, inside)
        st.p.assign(np.concatenate([p, np.zeros(st.capacity - st.n)]).astype(np.float32))

    # ------------------------------------------------------------------
    # save / restore (checkpoint.py writes these dicts to disk)
    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything the next step depends on, as host arrays (capacity-independent).

        Every persistent field of the ``particles.FIELDS`` registry (n rows each),
        the id counter, time and step count, the hash-grid cell size h_max, whether
        the hash grid is current (the adaptivity stage leaves it so), whether the
        next density pass sets the operations' density offset, the step
        control's cap on the next step, and the adaptivity controller's counters (the split rotations are seeded from
        ``seed`` and ``step_index``; ``stages`` says which stages reorder).  ``Simulation(scene, device, saved=d)``
        continues from it as if never interrupted.
        """
        out = {f"particle.{k}": v.copy() for k, v in self.state.state_dict().items()}
        out["next_id"] = np.array(int(self.state.next_id.numpy()[0]), dtype=np.int64)
        out["time"] = np.array(self.time, dtype=np.float64)
        out["step_count"] = np.array(self.step_count, dtype=np.int64)
        out["model.h_max"] = np.array(self.model.params.h_max, dtype=np.float32)
        out["model.h_min"] = np.array(self.model.h_min, dtype=np.float64)
        out["solver.grid_valid"] = np.array(bool(self.solver.grid_valid))
        out["solver.dt_cap"] = self.solver.dt_cap.numpy().copy()  # the step control's next cap
        out["solver.warm"] = self.solver.warm.numpy().copy()  # the warm start's share (1 before the first step)
        # the operations' density offset is set by the next density pass (Solver.bias_pending)
        out["solver.bias_pending"] = np.array(bool(self.solver.bias_pending))
        out["dimension"] = np.array(self.dim, dtype=np.int64)
        out["adaptive"] = np.array(self.adaptive)
        ad = self.solver.adaptivity
        if ad is not None:
            out["adaptivity.seed"] = np.array(ad.seed, dtype=np.int64)
            out["adaptivity.step_index"] = np.array(ad.step_index, dtype=np.int64)
            out["adaptivity.h_max"] = np.array(ad.params.h_max, dtype=np.float32)
            # the stages so far: which of the next stages reorder (solver.reorder_interval)
            out["adaptivity.stages"] = np.array(ad.stages, dtype=np.int64)
        if self.sources is not None:
            out["emitters.next_layer"] = self.sources.next_layer.copy()
        return out

    def _restore_solver_state(self, saved: dict) -> None:
        if int(saved["dimension"]) != self.dim or bool(saved["adaptive"]) != self.adaptive:
            raise ValueError(
                f"saved state is {int(saved['dimension'])}-D, adaptive={bool(saved['adaptive'])}; "
                f"the scene is {self.dim}-D, adaptive={self.adaptive}"
            )
        self.state.next_id.assign(np.array([int(saved["next_id"])], dtype=np.int32))
        self.time = float(saved["time"])
        self.step_count = int(saved["step_count"])
        self.model.set_h_max(float(saved["model.h_max"]), float(saved["model.h_min"]) if "model.h_min" in saved else None)
        ad = self.solver.adaptivity
        if ad is not None:
            ad.seed = int(saved["adaptivity.seed"])
            ad.step_index = int(saved["adaptivity.step_index"])
            ad.params.h_max = float(saved["adaptivity.h_max"])
            # (checkpoints from before session 21 reordered every stage: the count does not matter there)
            ad.stages = int(saved["adaptivity.stages"]) if "adaptivity.stages" in saved else 0
        if self.sources is not None and "emitters.next_layer" in saved:
            self.sources.next_layer[:] = np.asarray(saved["emitters.next_layer"], dtype=np.int64)
        if "solver.dt_cap" in saved:  # (checkpoints from before the step control: it starts again)
            self.solver.dt_cap.assign(np.asarray(saved["solver.dt_cap"], dtype=np.float32))
        # the warm start's share: 1 only before the first step (checkpoints without it were past it)
        warm = saved["solver.warm"] if "solver.warm" in saved else [self.scene.solver.warm_start]
        self.solver.warm.assign(np.asarray(warm, dtype=np.float32))
        # checkpoints from before session 13 set the offset at the end of the adaptivity stage
        self.solver.bias_pending = bool(saved["solver.bias_pending"]) if "solver.bias_pending" in saved else False
        if bool(saved["solver.grid_valid"]):
            # the same build on the same positions and cell size as at the end of the saved step
            self.solver.neighbours(self.state)
            self.solver.grid_valid = True

    # ------------------------------------------------------------------
    @property
    def particle_count(self) -> int:
        return self.state.n

    def step(self, dt_limit: float = float("inf")) -> StepStats:
        stats = self.solver.step(self.state, dt_limit)
        self.time += stats.dt
        if self.sources is not None:
            src = self.sources.apply(self.state, self.time)
            stats.emitted, stats.removed = src.emitted, src.removed
            stats.emitted_mass, stats.removed_mass = src.emitted_mass, src.removed_mass
            if src.emitted or src.removed:
                self.solver.grid_valid = False  # new or moved particle indices
            if src.emitted and self.model.params.h_max < self.sources.support:
                self.model.set_h_max(self.sources.support)  # the first particles of an emitter-only scene
                if self.solver.adaptivity is not None:
                    self.solver.adaptivity.params.h_max = self.sources.support
        self.step_count += 1
        self.history.append(stats)
        return stats

    def advance(self, seconds: float) -> list[StepStats]:
        """Advance by ``seconds`` of simulated time, landing exactly on the end; it stops before the
        end on a non-finite density error or a stall at dt_min (solver.STALL_STEPS), which
        runner.check_state reports.

        Without host-side stages (no adaptivity, emitters or outflows) the steps run as one device loop
        (Solver.advance_to: a CUDA graph on the GPU, no host synchronisation per step).
        """
        t_end = self.time + float(seconds)
        eps = 1e-9 * max(1.0, abs(t_end))
        if self.solver.supports_device_loop and self.device_loop and self.sources is None:
            t, out = self.solver.advance_to(self.state, self.time, t_end)
            self.time = t_end if abs(t - t_end) < eps else t
            self.step_count += len(out)
            self.history.extend(out)
            self._warn_if_stalled(t_end)
            return out
        out = []
        while self.time < t_end - eps:
            st = self.step(dt_limit=t_end - self.time)
            out.append(st)
            if not math.isfinite(st.avg_density_error) or self.solver.stalled:
                break  # runner.check_state names it
        if abs(self.time - t_end) < eps:
            self.time = t_end
        self._warn_if_stalled(t_end)
        return out

    def _warn_if_stalled(self, t_end: float) -> None:
        """A StallWarning for API callers when advance stopped early on a stall (the CLI fails the run)."""
        if self.time < t_end and self.solver.stalled:
            cfg = self.scene.solver
            warnings.warn(StallWarning(
                f"advance stopped at t = {self.time:.6g} s of {t_end:.6g} s: the pressure solve stalled "
                f"(the last steps at dt_min {cfg.dt_min:g} s, each at max_iterations {cfg.max_iterations})"),
                stacklevel=3,
            )

    # ------------------------------------------------------------------
    def particles(self) -> dict[str, np.ndarray]:
        """Host copies: position (n, d), velocity (n, d), mass, radius, density, pressure, id."""
        s, d = self.state, self.dim
        m = s.numpy("m").astype(np.float64)
        return {
            "position": s.numpy("x")[:, :d].copy(),
            "velocity": s.numpy("v")[:, :d].copy(),
            "mass": m.astype(np.float32),
            "radius": (0.5 * (m / self.scene.fluid.rest_density) ** (1.0 / d)).astype(np.float32),
            "density": s.numpy("rho").copy(),
            "pressure": s.numpy("p").copy(),
            "id": s.numpy("id").copy(),
        }

    def set_velocity(self, velocity) -> None:
        """Set every particle's velocity from an (n, d) or (n, 3) array [m/s]."""
        v = np.asarray(velocity, dtype=np.float32)
        n = self.state.n
        if v.ndim != 2 or v.shape[0] != n or v.shape[1] not in (self.dim, 3):
            raise ValueError(f"velocity must have shape ({n}, {self.dim}), got {v.shape}")
        full = np.zeros((self.state.capacity, 3), dtype=np.float32)
        full[:n, : v.shape[1]] = v
        if self.dim == 2:
            full[:, 2] = 0.0
        self.state.v.assign(full)

    def total_mass(self) -> float:
        """Total mass, summed in float64."""
        return float(np.sum(self.state.numpy("m").astype(np.float64)))
