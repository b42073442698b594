"""Neighbour lists (CSR) built once per step from the hash grid, used by every IISPH kernel.

A step runs the neighbour loop 5 + 2 x (pressure iterations) times (density, advection,
setup, two kernels per Jacobi sweep, the final pressure acceleration).  Querying the
hash grid in each of them tests every candidate of 27 cells against the pair support
each time; with the lists the candidates are tested once per step and every later loop
reads exactly its neighbours (mixed sizes: pair support h_ij = (h_i + h_j) / 2, SPEC 1).

Layout: ``start[i] .. end[i]`` indexes ``index``; particle i's own index is in its
list (the density's self term), the other kernels skip it.  Built by count -> segment
allocation (atomic) -> fill on the device.  The pair capacity is sized on the host; in the host step it
is checked every step (one integer read), in the captured device loop a fill past the
capacity is cut and counted in ``overflow``, which the solver reads once per frame and
answers by growing the capacity (warning printed: a frame with cut lists).
"""

from __future__ import annotations

import warp as wp

from .kernels import pair_support

#: most size levels of the multi-level build (h from h_min to h_min 2^MAX_LEVELS)
MAX_LEVELS = 12


@wp.kernel
def count_neighbours_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    h_max: float,
    counts: wp.array(dtype=wp.int32),
    candidates: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    xi = x[i]
    hi = h[i]
    c = int(0)
    cand = int(0)
    query = wp.hash_grid_query(grid, xi, 0.5 * (hi + h_max))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        cand += 1
        if wp.length(xi - x[j]) < pair_support(hi, h[j]):
            c += 1
    counts[i] = c
    candidates[i] = cand


@wp.kernel
def allocate_segments_kernel(
    counts: wp.array(dtype=wp.int32),
    start: wp.array(dtype=wp.int32),
    end: wp.array(dtype=wp.int32),
    total: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    c = counts[i]
    s = wp.atomic_add(total, 0, c)
    start[i] = s
    end[i] = s + c


@wp.kernel
def fill_neighbours_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    h_max: float,
    start: wp.array(dtype=wp.int32),
    capacity: int,
    index: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    xi = x[i]
    hi = h[i]
    k = start[i]
    query = wp.hash_grid_query(grid, xi, 0.5 * (hi + h_max))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        if wp.length(xi - x[j]) < pair_support(hi, h[j]):
            if k < capacity:
                index[k] = j
            else:
                wp.atomic_add(overflow, 0, 1)
            k += 1


@wp.kernel
def level_kernel(h: wp.array(dtype=float), inv_h_min: float, n_levels: int, level: wp.array(dtype=wp.int32)):
    """Size level of a particle: floor(log2(h / h_min)), clamped to the levels in use."""
    i = wp.tid()
    q = wp.log2(wp.max(h[i] * inv_h_min, 1.0))
    level[i] = wp.clamp(int(wp.floor(q)), 0, n_levels - 1)


@wp.kernel
def count_neighbours_levels_kernel(
    grids: wp.array(dtype=wp.uint64),
    cell: wp.array(dtype=float),
    n_levels: int,
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    counts: wp.array(dtype=wp.int32),
    candidates: wp.array(dtype=wp.int32),
):
    """As count_neighbours_kernel, level by level: level L holds the particles with
    h in [h_min 2^L, h_min 2^(L+1)) in a grid of that cell size, queried (group L) with
    the largest pair support against it, (h_i + cell_L) / 2."""
    i = wp.tid()
    xi = x[i]
    hi = h[i]
    c = int(0)
    cand = int(0)
    for L in range(n_levels):
        query = wp.hash_grid_query(grids[L], xi, 0.5 * (hi + cell[L]), L)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            cand += 1
            if wp.length(xi - x[j]) < pair_support(hi, h[j]):
                c += 1
    counts[i] = c
    candidates[i] = cand


@wp.kernel
def fill_neighbours_levels_kernel(
    grids: wp.array(dtype=wp.uint64),
    cell: wp.array(dtype=float),
    n_levels: int,
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    start: wp.array(dtype=wp.int32),
    capacity: int,
    index: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    xi = x[i]
    hi = h[i]
    k = start[i]
    for L in range(n_levels):
        query = wp.hash_grid_query(grids[L], xi, 0.5 * (hi + cell[L]), L)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if wp.length(xi - x[j]) < pair_support(hi, h[j]):
                if k < capacity:
                    index[k] = j
                else:
                    wp.atomic_add(overflow, 0, 1)
                k += 1


class LevelGrids:
    """One hash grid per size level (factor 2 in h), each bucketing only its level's particles.

    With one grid of cell h_max a fine particle scans cells sized for the coarsest
    particle: at 1:1000 in 3-D (h ratio 10) about 10^3 times its neighbour count.  Level
    grids give every query cells of the size of the particles it can find there.
    """

    def __init__(self, device, dims):
        self.device = device
        self.dims = dims
        self.grids: list[wp.HashGrid] = []
        self.level = None
        self.n_levels = 0

    def build(self, x, h, n: int, h_min: float, h_max: float) -> None:
        dev = self.device
        nl = 1
        while nl < MAX_LEVELS and h_min * 2.0**nl < h_max * (1.0 - 1e-6):
            nl += 1
        while len(self.grids) < nl:
            self.grids.append(wp.HashGrid(*self.dims, device=dev))
        if self.level is None or self.level.shape[0] < x.shape[0]:
            self.level = wp.zeros(x.shape[0], dtype=wp.int32, device=dev)
        self.n_levels = nl
        wp.launch(level_kernel, dim=n, inputs=[h, 1.0 / h_min, nl], outputs=[self.level], device=dev)
        cells = [min(h_min * 2.0 ** (L + 1), h_max) for L in range(nl)]
        for L in range(nl):
            self.grids[L].build(x[:n], cells[L], groups=self.level[:n])
        key = (tuple(g.id for g in self.grids[:nl]), tuple(cells))
        if getattr(self, "_key", None) != key:  # tiny arrays, rebuilt only when the levels change
            self.ids = wp.array([g.id for g in self.grids[:nl]], dtype=wp.uint64, device=dev)
            self.cells = wp.array(cells, dtype=float, device=dev)
            self._key = key


class NeighbourLists:
    """CSR neighbour lists of one particle set (see the module docstring)."""

    def __init__(self, device, capacity: int, pairs_per_particle: int):
        self.device = device
        self.capacity = 0
        self.pair_capacity = 0
        self.pairs_per_particle = int(pairs_per_particle)
        self.overflow = wp.zeros(1, dtype=wp.int32, device=device)
        self.total = wp.zeros(1, dtype=wp.int32, device=device)
        self.reserve(capacity, capacity * self.pairs_per_particle)

    def reserve(self, capacity: int, pair_capacity: int) -> None:
        if capacity > self.capacity:
            self.capacity = int(capacity)
            self.counts = wp.zeros(self.capacity + 1, dtype=wp.int32, device=self.device)
            self.start = wp.zeros(self.capacity + 1, dtype=wp.int32, device=self.device)
            self.end = wp.zeros(self.capacity + 1, dtype=wp.int32, device=self.device)
            self.candidates = wp.zeros(self.capacity, dtype=wp.int32, device=self.device)
        if pair_capacity > self.pair_capacity:
            self.pair_capacity = int(pair_capacity)
            self.index = wp.zeros(self.pair_capacity, dtype=wp.int32, device=self.device)

    def build(self, grid: wp.HashGrid, x, h, n: int, h_max: float, check: bool, levels: LevelGrids | None = None) -> None:
        """Count, scan, fill.  ``check``: read the total on the host and grow first (host step).

        ``levels``: query the level grids instead of the one grid of cell h_max.
        """
        dev = self.device
        if n > self.capacity:
            self.reserve(max(n, 2 * self.capacity), max(self.pair_capacity, n * self.pairs_per_particle))
        if levels is not None:
            wp.launch(
                count_neighbours_levels_kernel,
                dim=n,
                inputs=[levels.ids, levels.cells, levels.n_levels, x, h],
                outputs=[self.counts, self.candidates],
                device=dev,
            )
        else:
            wp.launch(count_neighbours_kernel, dim=n, inputs=[grid.id, x, h, float(h_max)], outputs=[self.counts, self.candidates], device=dev)
        # segments by atomic allocation, not a prefix scan: the scan's scratch memory is not
        # graph-safe (an illegal access on replay at 1 M particles, H100); the segments'
        # order then varies on the GPU, each particle's own list does not
        self.total.zero_()
        wp.launch(allocate_segments_kernel, dim=n, inputs=[self.counts], outputs=[self.start, self.end, self.total], device=dev)
        if check:
            total = int(self.total.numpy()[0])
            if total > self.pair_capacity:
                self.reserve(self.capacity, int(1.25 * total) + 1)
        if levels is not None:
            wp.launch(
                fill_neighbours_levels_kernel,
                dim=n,
                inputs=[levels.ids, levels.cells, levels.n_levels, x, h, self.start, self.pair_capacity],
                outputs=[self.index, self.overflow],
                device=dev,
            )
            return
        wp.launch(
            fill_neighbours_kernel,
            dim=n,
            inputs=[grid.id, x, h, float(h_max), self.start, self.pair_capacity],
            outputs=[self.index, self.overflow],
            device=dev,
        )

    def candidates_per_neighbour(self, n: int) -> float:
        """Candidates the last build tested per neighbour found (diagnostic; reads two sums)."""
        c = self.candidates.numpy()[:n].astype("int64").sum()
        k = int(self.total.numpy()[0])
        return float(c) / max(k, 1)
