"""The adaptivity stage of a step (SPEC 7): surface distance -> classification ->
split / merge / redistribute -> compaction.

Host reads per step: the number of children asked for (to grow the capacity
before any split: a split is never dropped) and the particle count after the
topology change (kernel launch sizes).  Both are single integers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..kernels import ETA, support_radius
from ..particles import ParticleArrays
from . import operations as ops
from .. import iisph

#: largest growth of the particle spacing per unit depth at the surface, d s / d phi
#: (sets the default phi_max: see base_masses)
SPACING_GRADIENT = 0.1

#: largest magnitude of the operations' density offset (Adaptivity._bias), as a share of rest
#: density (its decay per step is [adaptivity] density_offset)
BIAS_MAX = 0.3


@dataclass
class AdaptivityCounters:
    splits: int = 0
    merges: int = 0
    redistributions: int = 0

    def add(self, other: "AdaptivityCounters") -> None:
        self.splits += other.splits
        self.merges += other.merges
        self.redistributions += other.redistributions


def base_masses(scene, lattice_factor: float) -> tuple[float, float, float]:
    """(m_fine, m_base, phi_max) of a scene: spacing is the finest spacing, ratio = m_base / m_fine.

    Default phi_max: with SPEC (2) the mass grows linearly with depth, so the spacing
    s = s_fine (1 + phi / (alpha phi_max))^(1/d) grows fastest at the surface, at
    ds/dphi = s_fine / (d alpha phi_max).  Neighbours of very different size make the
    symmetric-h density estimate inconsistent, so the default keeps that growth at
    SPACING_GRADIENT: phi_max = ratio * s_fine / (d * SPACING_GRADIENT), i.e.
    ratio^(1 - 1/d) / (d SPACING_GRADIENT) base spacings (2-D, 1:100: 50 base spacings;
    three base spacings, a first guess, made the spacing grow by 1.7 spacings per spacing
    of depth and the tank boiled; 0.3 still left a 1:100 tank's coarse particles at 2-3 x
    hydrostatic pressure before the mass-weighted stop criterion, docs/validation.md).
    """
    dim = scene.dimension
    dx = scene.fluid.spacing
    m_fine = scene.fluid.rest_density * dx**dim / lattice_factor
    ratio = scene.adaptivity.ratio
    m_base = m_fine * ratio
    phi_default = ratio * dx / (dim * SPACING_GRADIENT)
    phi_max = scene.adaptivity.phi_max if scene.adaptivity.phi_max is not None else phi_default
    return m_fine, m_base, phi_max


class Adaptivity:
    """Holds the adaptivity parameters and runs the adaptivity stage on a state."""

    def __init__(self, model, lattice_factor: float, seed: int = 1):
        from .surface import SurfaceDistance

        scene = model.scene
        self.model = model
        self.device = model.device
        dim = scene.dimension
        m_fine, m_base, phi_max = base_masses(scene, lattice_factor)
        self.m_fine, self.m_base, self.phi_max = m_fine, m_base, phi_max
        ap = ops.AdaptParams()
        ap.dim = dim
        ap.rest_density = scene.fluid.rest_density
        ap.m_base = m_base
        ap.alpha = 1.0 / scene.adaptivity.ratio
        ap.phi_max = phi_max
        ap.eta = ETA[dim]
        ap.max_children = 16
        ap.split_delay = 3
        ap.partner_radius = 0.5
        ap.max_partners = 8
        ap.h_max = 0.0
        ap.domain_lo = model.params.domain_lo
        ap.domain_hi = model.params.domain_hi
        ap.wall_margin = 0.5
        blend = scene.adaptivity.blending
        ap.beta_split = ops.BETA_SPLIT if blend else 0.0
        ap.beta_merge = ops.BETA_MERGE if blend else 0.0
        self.params = ap
        # the optimal-size field for the wall's size-gradient term (iisph.density_pairs_kernel, density_size_term_kernel)
        model.params.size_dm_dphi = m_base * (1.0 - ap.alpha) / phi_max
        model.params.size_phi_max = phi_max
        self.pat_offsets, self.pat_start, nmax = ops.pattern_arrays(dim, self.device, scene.adaptivity.split_patterns)
        self.children_total = wp.zeros(1, dtype=wp.int32, device=self.device)
        #: splits, merges, redistributions, refused (must stay 0)
        self.counters = wp.zeros(4, dtype=wp.int32, device=self.device)
        #: mass_extrema_kernel's partial (min m, max m, max h), one row per slot
        self.extrema = wp.zeros((256, 3), dtype=float, device=self.device)
        self._extrema_start = wp.array(np.tile(np.array([1e30, 0.0, 0.0], dtype=np.float32), (256, 1)), dtype=float, device=self.device)
        #: stage_summary_kernel's output: counters, particle count, mass range (one host read per stage)
        self.summary = wp.zeros(8, dtype=wp.float64, device=self.device)
        self.surface = SurfaceDistance(self.device, 1)
        self.seed = seed
        self.step_index = 0
        #: the operations' density offset (_bias): share kept per step ([adaptivity] density_offset;
        #: None: off), and its clamp as a share of rest density
        d = float(scene.adaptivity.density_offset)
        self.bias_decay = d if d > 0.0 else None
        self.bias_max = BIAS_MAX

    # ------------------------------------------------------------------
    def update_h_max(self, state: ParticleArrays) -> tuple[float, float, float]:
        """Largest support radius (hash grid cell) and the mass range, from the device."""
        self._queue_summary(state, skip_deleted=0)
        summary = self.summary.numpy()
        self._set_h_max(summary)
        return float(summary[5]), float(summary[6]), float(summary[7])

    def _queue_summary(self, state: ParticleArrays, skip_deleted: int) -> None:
        """Mass range of the particles (skip_deleted = 1: those no merge removed), with the
        counters and state.count, into self.summary (ops.stage_summary_kernel); the host reads it."""
        wp.copy(self.extrema, self._extrema_start)
        wp.launch(ops.mass_extrema_kernel, dim=state.n, inputs=[state.m, state.h, state.deleted, skip_deleted], outputs=[self.extrema], device=self.device)
        wp.launch(ops.stage_summary_kernel, dim=1, inputs=[self.counters, state.count, self.extrema], outputs=[self.summary], device=self.device)

    def _set_h_max(self, summary) -> None:
        """Hash-grid cell (largest support) and the finest support, from a read summary."""
        h_max = float(summary[7])
        self.model.set_h_max(h_max, float(support_radius(float(summary[5]), self.model.rest_density, self.model.dim)))
        self.params.h_max = h_max

    def surface_distance(self, solver, state: ParticleArrays, initial: bool = False) -> None:
        m = self.model
        self.surface.update(
            solver.nl, state.n, state.x, state.m, state.h, m.rest_density, m.dim,
            m.params.domain_lo, m.params.domain_hi, m.obstacles_lo, m.obstacles_hi, m.tables,
            self.phi_max, state.phi, sweeps=4, initial=initial,
        )  # fmt: skip

    def relax_initial_masses(self, solver, state: ParticleArrays, sweeps: int = 8) -> None:
        """Scale the sampled interior masses to rest density (operations.initial_mass_correction_kernel).

        Setup only (before the first step): the total mass is then whatever the corrected
        sample holds, and it is conserved from there on.
        """
        for _ in range(sweeps):
            solver.neighbours(state)
            solver.density(state)
            wp.launch(ops.initial_mass_correction_kernel, dim=state.n, inputs=[state.rho, state.phi, self.params, 0.05], outputs=[state.m, state.h], device=self.device)
            self.update_h_max(state)
        solver.neighbours(state)
        solver.density(state)

    def offset_seed_compression(self, state: ParticleArrays) -> None:
        """Setup only, after relax_initial_masses: the sample's remaining excess density becomes the
        operations' offset (iisph.seed_offset_kernel), which then fades by [adaptivity]
        density_offset per step like an operation's.

        The adaptive sample sits up to 3.5 % above rest density where sizes meet (the mixed-size
        kernel sum is biased, as after a split), not compressed matter.  Left to the first pressure
        solve, the excess was removed by an expansion at once: a 2-D drop at rest without gravity
        (R = 0.1 m, 1:10) then coasted apart at 0.03 m/s on the mean and grew by 14 % in area in
        0.2 s, against 0.002 m/s and 0.7 % with the offset (docs/validation.md, "Elliptical drop").
        Rarefied particles keep their density (the solve's clamp p >= 0 does not act on them)."""
        if self.bias_decay is None or state.n == 0:
            return
        wp.launch(
            iisph.seed_offset_kernel,
            dim=state.n,
            inputs=[self.model.params.rest_density, self.bias_max * self.model.params.rest_density],
            outputs=[state.rho, state.rho_bias],
            device=self.device,
        )

    def apply(self, solver, state: ParticleArrays) -> AdaptivityCounters:
        """One adaptivity stage on the state after integration; leaves a valid hash grid.

        First the spatial reordering (Solver.reorder_particles): splits append their children
        at the end of the arrays and compaction closes the merges' gaps, so without it the
        index order of a host-stepped adaptive run decays from the seed's, and every neighbour
        loop gathers from scattered memory (H200, 389 k particles at 1:10, never reordered: a
        list build took 2.4 x the time per candidate of the reordered uniform 1 M run, a
        pressure sweep 6.7 x the time per particle; list padding 1.21 against 1.10;
        docs/performance.md, session 13).  This stage builds
        the lists right after it, so the sort costs no extra build.
        """
        if solver.reorder and state.n > 1:
            solver.reorder_particles(state)
        solver.neighbours(state)
        self.surface_distance(solver, state)
        return self.distribute(solver, state)

    def distribute(self, solver, state: ParticleArrays) -> AdaptivityCounters:
        """Classification, split, merge, redistribution and compaction for the current phi.

        Expects neighbour lists of the current positions (the merge partners come from them);
        leaves lists and hash grid of the new particles.
        """
        dev = self.device
        ap = self.params
        self.counters.zero_()
        self.children_total.zero_()
        n = state.n
        if self.bias_decay is not None:
            self._bias(solver, state)
        wp.launch(
            ops.classify_kernel,
            dim=n,
            inputs=[state.m, state.phi, state.beta, ap],
            outputs=[state.m_opt, state.cls, state.split_wait, state.n_split, state.claim, self.children_total],
            device=dev,
        )
        need = int(self.children_total.numpy()[0])
        if n + need > state.capacity:
            state.grow(max(int(1.5 * (n + need)), state.capacity * 2))
        if need > 0:
            self.step_index += 1
            wp.launch(
                ops.split_kernel,
                dim=n,
                inputs=[state.n_split, self.pat_offsets, self.pat_start, ap, self.model.obstacles_lo, self.model.obstacles_hi, self.seed * 7919 + self.step_index, state.capacity],
                outputs=[
                    state.x, state.v, state.m, state.h, state.rho, state.p, state.omega, state.id, state.beta, state.cls,
                    state.phi, state.rho_o, state.v_o, state.split_wait, state.claim, state.count, state.next_id, self.counters,
                ],
                device=dev,
            )  # fmt: skip
            # every requested child was placed (the capacity was grown for them above; a
            # refusal is counted and raised below): the count is n + need without a read
            state.n = n + need
        n_listed = n  # the particles the stage's neighbour lists hold (a split appends after them)
        n = state.n
        state.deleted.zero_()
        nl = solver.nl
        for mode in (0, 1):
            wp.launch(
                ops.merge_redistribute_kernel,
                dim=n,
                inputs=[nl.start, nl.end, nl.index, n_listed, ap, mode, state.m_opt, state.cls, state.split_wait, state.beta, state.rho],
                outputs=[state.x, state.v, state.m, state.h, state.rho_o, state.v_o, state.claim, state.deleted, self.counters],
                device=dev,
            )
        # the counters, the survivors' count (compaction index) and their mass range, read at once
        # (three host reads before: each drains the GPU's queue while the host waits)
        ops.compaction_index(state)
        self._queue_summary(state, skip_deleted=1)
        summary = self.summary.numpy()
        c = summary[:4].astype(np.int64)
        if c[3] != 0:
            raise RuntimeError(f"{c[3]} splits found no capacity (capacity {state.capacity}, n {n})")
        if c[1] > 0:
            state.permute(state.perm, int(summary[4]))
        if c[0] or c[1] or c[2]:
            self._set_h_max(summary)
            solver.neighbours(state)
            if self.bias_decay is not None:
                # after the operations the offset is kernel sum - rho (rho holds every particle's
                # density before them): the next step's density pass sets it (density_pairs_kernel,
                # bias_set), the same kernel sum on the same positions and lists, so no pair loop
                # of its own (a raw-density pass and the walls per step: about 0.6 ms at 389 k
                # particles on the H200, session 12 profile)
                solver.bias_pending = True
        # else no particle moved, appeared or changed mass: the grid and lists built on the
        # current positions stand (a list build is 2.6 ms at 390 k particles of mixed sizes
        # on the H200, two per adaptive step; docs/performance.md, session 12)
        return AdaptivityCounters(int(c[0]), int(c[1]), int(c[2]))

    def _bias(self, solver, state: ParticleArrays) -> None:
        """The operations' density offset rho_bias (iisph.density_pairs_kernel subtracts it).

        A split, merge or redistribution changes the kernel sum of the particles it touches and
        of their neighbours without moving matter: children of a split into 2 sit about 4 %
        above their parent's density in a coarse neighbourhood (the mixed-size estimate is
        biased), redistribution receivers move towards their donor.  Left to the pressure solve,
        each such jump is removed by an expansion against the pressure, work that went into
        kinetic energy (2-D dam break 5 mm 1:100: +63 J from splits, +35 J from
        redistributions by t = 0.39 s, benchmarks/adaptive_energy/opsdens.py).  Before the operations
        (here): offset *= decay, rho = kernel sum - offset; after them (the next density pass,
        Solver.bias_pending): offset = kernel sum - rho, so that every particle's density is
        unchanged by the operations; the offset then fades by the decay per step.  Density
        only: mass and momentum are untouched.
        """
        m = self.model
        n = state.n
        nl = solver.nl
        solver.walls(state)
        head = [nl.start, nl.end, nl.index, state.x, state.m, state.h, state.lam]
        wp.launch(iisph.adaptivity_bias_pre_kernel, dim=n, inputs=head + [m.params, self.bias_decay], outputs=[state.rho_bias, state.rho], device=self.device)
