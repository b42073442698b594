"""Model (what the scene is, on the device) and Solver (the only thing that advances time).

Step order (SPEC 7): neighbour search -> density, Omega -> non-pressure
accelerations (gravity, XSPH) -> IISPH pressure solve -> integrate velocity and
position -> walls.  The adaptivity stages (surface distance, classification,
split / merge / redistribute, compaction) hook in after integration.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from . import iisph
from .boundary import enforce_walls, make_tables
from .mesh_boundary import MeshObstacles, enforce_mesh_walls
from .particles import ParticleArrays
from .scene import Scene
from .kernels import ETA

#: wall clearance as a fraction of a particle's spacing (a safety net; the wall pressure keeps them further off)
WALL_MARGIN = 0.2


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
        self.params = fp

    def set_h_max(self, h_max: float) -> None:
        self.params.h_max = float(h_max)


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
        self.dt = wp.zeros(1, dtype=float, device=dev)
        self.err_sum = wp.zeros(2, dtype=wp.float64, device=dev)
        self.err_max = wp.zeros(1, dtype=float, device=dev)
        dims = (256, 256, 1) if model.dim == 2 else (128, 128, 128)
        self.grid = wp.HashGrid(*dims, device=dev)
        #: the adaptivity stage (adaptivity/controller.py), or None for uniform particles
        self.adaptivity = None
        #: the hash grid matches the current positions (the adaptivity stage leaves it so)
        self.grid_valid = False

    # ------------------------------------------------------------------
    def compute_dt(self, state: ParticleArrays, dt_limit: float = float("inf")) -> float:
        """CFL time step (SPEC 5) on the device, then fitted to dt_limit (the frame boundary); returns it.

        Near a frame boundary the remaining time is split rather than clipped: a
        sliver of a step is dangerous in IISPH, whose pressure corrects the remaining
        density error within one step (velocity ~ error / dt).
        """
        cfg = self.model.scene.solver
        n = state.n
        self.dt.fill_(1.0e30)
        wp.launch(iisph.cfl_kernel, dim=n, inputs=[state.v, state.h, cfg.cfl, cfg.velocity_floor], outputs=[self.dt], device=self.model.device)
        wp.launch(iisph.clamp_dt_kernel, dim=1, inputs=[cfg.dt_min, cfg.dt_max], outputs=[self.dt], device=self.model.device)
        dt = float(self.dt.numpy()[0])
        if dt_limit <= dt * 1.0001:
            dt_new = dt_limit
        elif dt_limit < 2.0 * dt:
            dt_new = 0.5 * dt_limit
        else:
            return dt
        self.dt.fill_(dt_new)
        return dt_new

    def neighbours(self, state: ParticleArrays) -> None:
        self.grid.build(state.x[: state.n], self.model.params.h_max)

    def density(self, state: ParticleArrays) -> None:
        m = self.model
        wp.launch(
            iisph.density_kernel,
            dim=state.n,
            inputs=[self.grid.id, state.x, state.m, state.h, state.cls, state.beta, state.rho_o, m.params, m.obstacles_lo, m.obstacles_hi, m.tables, m.mesh_obstacles.params],
            outputs=[state.rho, state.omega, state.gw, state.lam],
            device=m.device,
        )

    def step(self, state: ParticleArrays, dt_limit: float = float("inf")) -> StepStats:
        """Advance ``state`` (in place) by one CFL time step of at most dt_limit seconds."""
        m = self.model
        cfg = m.scene.solver
        dev = m.device
        n = state.n
        fp = m.params
        dt_host = self.compute_dt(state, dt_limit)
        if not self.grid_valid:
            self.neighbours(state)
        self.grid_valid = False
        gid = self.grid.id
        self.density(state)
        wp.launch(iisph.advect_kernel, dim=n, inputs=[gid, state.x, state.v, state.m, state.h, state.rho, state.lam, fp, self.dt], outputs=[state.v_adv], device=dev)
        wp.launch(
            iisph.iisph_setup,
            dim=n,
            inputs=[gid, state.x, state.v_adv, state.m, state.h, state.rho, state.omega, state.gw, fp, self.dt, cfg.warm_start],
            outputs=[state.rho_adv, state.a_ii, state.p],
            device=dev,
        )
        it = 0
        avg = mx = 0.0
        while it < cfg.max_iterations:
            wp.launch(
                iisph.pressure_accel,
                dim=n,
                inputs=[gid, state.x, state.m, state.h, state.rho, state.omega, state.p, state.gw, fp],
                outputs=[state.a_p],
                device=dev,
            )
            self.err_sum.zero_()
            self.err_max.zero_()
            wp.launch(
                iisph.pressure_update,
                dim=n,
                inputs=[gid, state.x, state.m, state.h, state.omega, state.gw, state.a_p, state.rho_adv, state.a_ii, fp, self.dt, cfg.relaxation],
                outputs=[state.p, self.err_sum, self.err_max],
                device=dev,
            )
            it += 1
            # host read of the convergence measure (CUDA: to become wp.capture_while, issue 4)
            es = self.err_sum.numpy()
            avg = float(es[0] / es[1]) if es[1] > 0 else 0.0
            mx = float(self.err_max.numpy()[0])
            if it >= cfg.min_iterations and avg <= cfg.tolerance:
                break
        wp.launch(
            iisph.pressure_accel,
            dim=n,
            inputs=[gid, state.x, state.m, state.h, state.rho, state.omega, state.p, state.gw, fp],
            outputs=[state.a_p],
            device=dev,
        )
        wp.launch(iisph.integrate_kernel, dim=n, inputs=[state.v_adv, state.a_p, self.dt, state.v_o], outputs=[state.beta, state.x, state.v, state.x_old], device=dev)
        wp.launch(
            enforce_walls,
            dim=n,
            inputs=[state.x_old, state.m, fp.rest_density, WALL_MARGIN, m.dim, fp.domain_lo, fp.domain_hi, m.obstacles_lo, m.obstacles_hi],
            outputs=[state.x, state.v],
            device=dev,
        )
        if m.mesh_obstacles.active:
            wp.launch(
                enforce_mesh_walls,
                dim=n,
                inputs=[state.x_old, state.m, state.h, fp.rest_density, WALL_MARGIN, m.dim, fp.domain_lo, fp.domain_hi, m.mesh_obstacles.params],
                outputs=[state.x, state.v],
                device=dev,
            )
        stats = StepStats(dt_host, it, avg, mx)
        if self.adaptivity is not None:
            c = self.adaptivity.apply(self, state)
            self.grid_valid = True
            stats.splits, stats.merges, stats.redistributions = c.splits, c.merges, c.redistributions
        return stats
