"""The adaptivity stage of a step (SPEC 7): surface distance -> classification ->
split / merge / redistribute -> compaction.

Host reads per step: one summary after the compaction (counters, the particle count for the
next launches, the mass range for the hash-grid cell, the children asked for, the solve's
statistics), and the pair count of the list build after the operations (to size the lists:
none when no operation changed anything).  The splits run without a read before them: one whose
children do not fit the capacity is refused and retried in a later step after the host has grown
the capacity (operations.split_kernel), never dropped.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..launch import launch
from ..kernels import ETA, support_radius
from ..particles import ParticleArrays
from . import operations as ops
from .. import iisph
from ..solver import reorder_interval

#: largest growth of the particle spacing per unit depth at the surface, d s / d phi
#: (sets the default phi_max: see base_masses)
SPACING_GRADIENT = 0.1

#: free particle slots the adaptivity stage keeps, as a share of the particle count: with fewer, the
#: children asked for are read from the device and the capacity grown before the splits
SPLIT_HEADROOM = 0.25

#: WARP_ASPH_STAGE_GRAPH=0: the operations' launches (Adaptivity._operations) eagerly on CUDA too,
#: not as the replayed graph (the A/B knob; the launches and results are the same either way)
STAGE_GRAPH = os.environ.get("WARP_ASPH_STAGE_GRAPH", "1") != "0"

#: largest magnitude of the operations' density offset (Adaptivity._bias), as a share of rest
#: density (its decay per step is [adaptivity] density_offset)
BIAS_MAX = 0.3


def _short_of_slots(state: ParticleArrays) -> bool:
    """Fewer than SPLIT_HEADROOM x n free slots: the splits' children are read and the capacity
    grown before them (Adaptivity.classify_and_split), so the stage runs eagerly."""
    n = state.n
    return n + max(1, int(SPLIT_HEADROOM * n)) > state.capacity


def _grow_for(state: ParticleArrays, n: int, children: int) -> None:
    """Grow the capacity, to at least 1.5 x (n + children) and 2 x itself, if n + children do not fit."""
    if n + children > state.capacity:
        state.grow(max(int(1.5 * (n + children)), state.capacity * 2))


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
        #: the finest particle's support radius [m]: the lattice of the anchored size levels
        #: (Solver.size_range)
        self.h_fine = float(support_radius(m_fine, scene.fluid.rest_density, dim))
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
        #: steps with splits so far (the split rotation's seed; saved in checkpoints as step_index)
        self.split_steps = wp.zeros(1, dtype=wp.int32, device=self.device)
        #: split_kernel's end of the granted children (the particle count after the splits)
        self.split_end = wp.zeros(1, dtype=wp.int32, device=self.device)
        #: the particle count before the splits (split_prepare_kernel): the merges' launch bound
        self.listed = wp.zeros(1, dtype=wp.int32, device=self.device)
        #: the operations as one CUDA graph (_replay_operations), the key it was captured for, and
        #: its captures so far (one per change of an array it points at or a constant it holds)
        self._ops_graph = None
        self._ops_graph_key = None
        self.ops_graph_captures = 0
        #: the operations launched over the capacity (False: over n, as before session 21; the
        #: test of the graph's launches, tests/test_host_reads.py)
        self.ops_over_capacity = True
        #: splits refused for capacity so far (each retried in a later step)
        self.refused_splits = 0
        #: the solve's statistics of the last step, read with the stage's summary (Solver.step)
        self.last_step_stats = None
        #: splits, merges, redistributions, and splits refused for capacity (retried in a later step)
        self.counters = wp.zeros(4, dtype=wp.int32, device=self.device)
        #: mass_extrema_kernel's partial (min m, max m, max h), one row per slot
        self.extrema = wp.zeros((256, 3), dtype=float, device=self.device)
        self._extrema_start = wp.array(np.tile(np.array([1e30, 0.0, 0.0], dtype=np.float32), (256, 1)), dtype=float, device=self.device)
        #: stage_summary_kernel's output: counters, particle count, mass range (one host read per stage)
        self.summary = wp.zeros(14, dtype=wp.float64, device=self.device)
        self._no_overflow = wp.zeros(1, dtype=wp.int32, device=self.device)  # (setup summaries)
        self._no_stats = wp.zeros(4, dtype=wp.float64, device=self.device)
        self.surface = SurfaceDistance(self.device, 1)
        self.seed = seed
        #: adaptivity stages run (the reordering's interval, solver.reorder_interval)
        self.stages = 0
        #: the operations' density offset (_bias): share kept per step ([adaptivity] density_offset;
        #: None: off), and its clamp as a share of rest density
        d = float(scene.adaptivity.density_offset)
        self.bias_decay = d if d > 0.0 else None
        self.bias_max = BIAS_MAX

    # ------------------------------------------------------------------
    @property
    def step_index(self) -> int:
        """Steps with splits so far (host read: checkpoints only)."""
        return int(self.split_steps.numpy()[0])

    @step_index.setter
    def step_index(self, value: int) -> None:
        self.split_steps.fill_(int(value))

    def update_h_max(self, state: ParticleArrays) -> tuple[float, float, float]:
        """Largest support radius (hash grid cell) and the mass range, from the device."""
        self._queue_summary(state, state.n, use_keep=0, solver=None)
        summary = self.summary.numpy()
        self._set_h_max(summary)
        return float(summary[5]), float(summary[6]), float(summary[7])

    def _queue_summary(self, state: ParticleArrays, n: int, use_keep: int, solver) -> None:
        """Mass range of the first n particles (use_keep = 1: those keep_flags_kernel kept), with
        the counters, state.count, the children asked for, the first list build's cut entries
        and the solve's statistics, into self.summary (ops.stage_summary_kernel); the host reads it."""
        wp.copy(self.extrema, self._extrema_start)
        launch(ops.mass_extrema_kernel, dim=n, inputs=[state.m, state.h, state.keep, use_keep], outputs=[self.extrema], device=self.device)
        overflow = solver.nl.overflow if solver is not None else self._no_overflow
        stats = solver.step_stats if solver is not None else self._no_stats
        launch(
            ops.stage_summary_kernel,
            dim=1,
            inputs=[self.counters, state.count, self.extrema, self.children_total, overflow, stats],
            outputs=[self.summary],
            device=self.device,
        )

    def _set_h_max(self, summary) -> None:
        """Hash-grid cell (largest support) and the finest support, from a read summary."""
        h_max = float(summary[7])
        self.model.set_h_max(h_max, float(support_radius(float(summary[5]), self.model.rest_density, self.model.dim)))
        self.params.h_max = h_max

    def surface_distance(self, solver, state: ParticleArrays, initial: bool = False) -> None:
        m = self.model
        self.surface.update(
            solver.nl, solver._span(state), state.x, state.m, state.h, m.rest_density, m.dim,
            m.params.domain_lo, m.params.domain_hi, m.obstacles_lo, m.obstacles_hi, m.tables,
            self.phi_max, state.phi, sweeps=4, initial=initial, count=state.count,
        )  # fmt: skip

    def relax_initial_masses(self, solver, state: ParticleArrays, sweeps: int = 8) -> None:
        """Scale the sampled interior masses to rest density (operations.initial_mass_correction_kernel).

        Setup only (before the first step): the total mass is then whatever the corrected
        sample holds, and it is conserved from there on.
        """
        for _ in range(sweeps):
            solver.neighbours(state)
            solver.density(state)
            launch(ops.initial_mass_correction_kernel, dim=state.n, inputs=[state.rho, state.phi, self.params, 0.05], outputs=[state.m, state.h], device=self.device)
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
        launch(
            iisph.seed_offset_kernel,
            dim=state.n,
            inputs=[self.model.params.rest_density, self.bias_max * self.model.params.rest_density],
            outputs=[state.rho, state.rho_bias],
            device=self.device,
        )

    def apply(self, solver, state: ParticleArrays) -> AdaptivityCounters:
        """One adaptivity stage on the state after integration; leaves a valid hash grid.

        First, every solver.reorder_interval(n)-th stage (every stage from 100,000 particles,
        every 8th below, where the sort's host time costs more than the order saves), the
        spatial reordering (Solver.reorder_particles): splits append their children
        at the end of the arrays and compaction closes the merges' gaps, so without it the
        index order of a host-stepped adaptive run decays from the seed's, and every neighbour
        loop gathers from scattered memory (H200, 389 k particles at 1:10, never reordered: a
        list build took 2.4 x the time per candidate of the reordered uniform 1 M run, a
        pressure sweep 6.7 x the time per particle; list padding 1.21 against 1.10;
        docs/performance.md, session 13).  This stage builds
        the lists right after it, so the sort costs no extra build.
        """
        if solver.reorder and state.n > 1 and self.stages % reorder_interval(state.n) == 0:
            solver.reorder_particles(state)
        self.stages += 1
        # unchecked: the lists hold LIST_HEADROOM x the pairs of the last checked build (the one
        # after the operations, Solver.neighbours(headroom=...)); entries past the capacity are cut
        # and counted, and the summary's read shows them (distribute)
        unchecked = solver.lists_sized
        if unchecked:
            solver.nl.overflow.zero_()
        solver.neighbours(state, check=not unchecked)
        self.surface_distance(solver, state)
        return self.distribute(solver, state, lists_unchecked=unchecked)

    def distribute(self, solver, state: ParticleArrays, lists_unchecked: bool = False) -> AdaptivityCounters:
        """Classification, split, merge, redistribution and compaction for the current phi.

        Expects neighbour lists of the current positions (the merge partners come from them);
        leaves lists and hash grid of the new particles.  One host read (the summary) before the
        lists are rebuilt; the particle count after the splits lives on the device until then, so
        the compaction's kernels are launched over the capacity.  ``lists_unchecked``: the lists
        came from an unchecked build (apply) whose cut entries, if any, the summary shows.

        Capacity: with less than SPLIT_HEADROOM x n free slots the children asked for are read
        and the capacity grown before the splits (one read more, as before session 16).  The stage
        grows the capacity after itself to keep that much free, so in a run this read does not
        happen; a step that asks for more children than there are free slots has the excess
        refused, counted and done in a later step instead.
        """
        n = state.n
        if self.bias_decay is not None:
            self._bias(solver, state)
        if _short_of_slots(state) or not self.ops_over_capacity:
            # too few free slots: the children asked for are read and the capacity grown before
            # the splits (a host read inside, so eager; the stage's growth below keeps this rare)
            self._operations(solver, state, dim=n)
        elif self._graph_ok():
            self._replay_operations(solver, state)
        else:
            self._operations(solver, state, dim=state.capacity)
        return self.after_read(solver, state, n, lists_unchecked)

    def after_read(self, solver, state: ParticleArrays, n_listed: int, lists_unchecked: bool) -> AdaptivityCounters:
        """The stage after its operations: the one summary read, the compaction, the capacity
        kept ahead of the splits and the lists of the new particles.  ``n_listed``: the particles
        the stage's lists hold (a split appends after them).  In an over-capacity step
        (Solver.step_graph) the compaction and the new lists' records, count pass and allocation
        are one captured graph (Solver.run_graph), the fill pass after the lists' total is read."""
        nl = solver.nl
        # the counters, the survivors' count (compaction index), their mass range, the children
        # asked for, the first list build's cut entries and the solve's statistics, read at once
        # (each read drains the GPU's queue while the host waits)
        summary = self.summary.numpy()
        self.last_step_stats = summary[10:14]
        c = summary[:4].astype(np.int64)
        n_after = int(summary[4])
        asked = int(summary[8])
        cut = int(summary[9]) if lists_unchecked else 0
        over = solver.over_capacity
        if over:
            state.n = n_after  # the compaction (if any) comes with the lists' graph below
        elif c[1] > 0:
            state.permute(state.perm, n_after)
        else:
            state.n = n_after  # the children appended by the splits (no gaps to close)
        # refused splits are retried in a later step (SPEC 8: never dropped); grow now so that a
        # request like this step's fits the next one without a read (a refusal means n_listed +
        # asked did not fit, so it always grows)
        self.refused_splits += int(c[3])
        _grow_for(state, max(n_listed, n_after), max(asked, int(SPLIT_HEADROOM * n_after)))
        if cut:
            # the stage's unchecked build cut entries (a compression beyond the headroom): its
            # surface distance and merge partners saw cut lists this step; the lists are grown and
            # rebuilt, checked, below, so no pressure solve uses them
            nl.overflow.zero_()
            solver.lists_overflowed += cut
            nl.last_total = None  # sized again by the checked build below
            import warnings

            warnings.warn(f"neighbour lists overflowed by {cut} pairs in an adaptivity stage; rebuilt with a checked size", RuntimeWarning)
        if c[0] or c[1] or c[2] or cut:
            self._set_h_max(summary)
            if over:
                merged = bool(c[1] > 0)

                def rebuild():
                    if merged:
                        state.permute_over_capacity(state.perm)
                    solver.neighbours(state, part="count")

                solver.prepare_levels(state)  # the new size range's arrays, outside the capture
                solver.run_graph(f"rebuild{int(merged)}", solver.graph_key(state, "rebuild", merged), rebuild)
                solver.finish_neighbours(state, headroom=True)
            else:
                solver.neighbours(state, check=True, headroom=True)
            if self.bias_decay is not None and (c[0] or c[1] or c[2]):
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

    def _operations(self, solver, state: ParticleArrays, dim: int) -> None:
        """The stage's operations up to its one read: classification and splits
        (classify_and_split), merges and redistributions, the compaction index and the summary.
        Launched over ``dim`` (the capacity, or n where the capacity is short) and bounded by
        the device counts, so that no launch depends on the host's n: on CUDA these about 24
        launches are one replayed graph (_replay_operations)."""
        self.classify_and_split(state, dim=dim)
        state.deleted.zero_()
        # donors and partners are listed particles (the children have no lists): self.listed
        ops.merge_redistribute(state, solver.nl, self.listed, self.params, self.counters, self.device, dim=dim)
        ops.compaction_index(state, state.capacity)
        self._queue_summary(state, state.capacity, use_keep=1, solver=solver)

    def _graph_ok(self) -> bool:
        return STAGE_GRAPH and wp.get_device(self.device).is_cuda

    def _ops_key(self, solver, state: ParticleArrays) -> tuple:
        """What the captured operations hold: the arrays' addresses, the launch size and the
        scalar and struct arguments' values (AdaptParams by value, but for h_max, which no kernel
        of the operations reads: it changes with nearly every stage)."""
        from ..particles import FIELDS

        nl = solver.nl
        arrays = [getattr(state, f.name) for f in FIELDS] + [state.count, state.next_id, nl.start, nl.end, nl.index, nl.overflow, solver.step_stats]
        arrays += [self.counters, self.children_total, self.split_steps, self.split_end, self.listed, self.extrema, self._extrema_start, self.summary, self.pat_offsets, self.pat_start]
        arrays += [self.model.obstacles_lo, self.model.obstacles_hi]
        ap = self.params
        values = tuple(tuple(v) if hasattr(v, "__len__") else v for v in (getattr(ap, k) for k in ap._cls.vars if k != "h_max"))
        return (state.capacity, tuple(a.ptr for a in arrays), values, self.seed)

    def _replay_operations(self, solver, state: ParticleArrays) -> None:
        """_operations over the capacity as one CUDA graph, captured once and replayed every stage
        (at 2-D sizes the stage's time is the host's cost of its launches: +0.4 ms per step for the
        merges' 12 launches, H100, docs/performance.md session 21).  Captured again when _ops_key
        changes (a growth, the lists' reallocation)."""
        key = self._ops_key(solver, state)
        if self._ops_graph is None or self._ops_graph_key != key:
            with wp.ScopedCapture(device=self.device) as cap:
                self._operations(solver, state, dim=state.capacity)
            self._ops_graph, self._ops_graph_key = cap.graph, key
            self.ops_graph_captures += 1
        wp.capture_launch(self._ops_graph)

    def classify_and_split(self, state: ParticleArrays, dim: int | None = None) -> None:
        """The stage's first half (distribute): zero the counters, classify (SPEC 2-3), and split
        the L particles into children appended after state.n, their slots and ids in particle
        order (the exclusive scan of the children asked for).  The count after the splits stays
        on the device (state.count); state.n is unchanged.  ``dim``: the launch size (default
        state.n; the capacity in the stage's graph), the kernels bounded by the device count."""
        dev = self.device
        ap = self.params
        n = state.n
        dim = n if dim is None else int(dim)
        self.counters.zero_()
        self.children_total.zero_()
        launch(
            ops.classify_kernel,
            dim=dim,
            inputs=[state.m, state.phi, state.beta, ap, state.count],
            outputs=[state.m_opt, state.cls, state.split_wait, state.n_split, state.claim, state.keep, self.children_total],
            device=dev,
        )
        # the children's slots in particle order (split_kernel): keep and scan are the
        # compaction's scratch, free until ops.compaction_index after the merges
        wp.utils.array_scan(state.keep[:dim], state.scan[:dim], inclusive=False)
        if _short_of_slots(state):
            _grow_for(state, n, int(self.children_total.numpy()[0]))
        launch(ops.split_prepare_kernel, dim=1, inputs=[self.children_total, state.count, self.split_steps], outputs=[self.split_end, self.listed], device=dev)
        launch(
            ops.split_kernel,
            dim=dim,
            inputs=[state.n_split, state.scan, self.pat_offsets, self.pat_start, ap, self.model.obstacles_lo, self.model.obstacles_hi, self.seed * 7919, self.split_steps, state.capacity],
            outputs=[
                state.x, state.v, state.m, state.h, state.rho, state.p, state.omega, state.id, state.beta, state.cls,
                state.phi, state.rho_o, state.v_o, state.split_wait, state.claim, state.count, state.next_id, self.counters, self.split_end,
            ],
            device=dev,
        )  # fmt: skip
        launch(ops.split_finish_kernel, dim=1, inputs=[self.split_end], outputs=[state.count, state.next_id], device=dev)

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
        n = solver._span(state)
        nl = solver.nl
        solver.walls(state)
        head = [nl.start, nl.end, nl.index, state.x, state.m, state.h, state.lam]
        launch(iisph.adaptivity_bias_pre_kernel, dim=n, inputs=head + [solver._params(), self.bias_decay, state.count], outputs=[state.rho_bias, state.rho], device=self.device)
