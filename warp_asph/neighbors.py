"""Neighbour lists (CSR) built once per step from the hash grid, used by every IISPH kernel.

A step runs the neighbour loop 5 + 2 x (pressure iterations) times (density, advection,
setup, two kernels per Jacobi sweep, the final pressure acceleration).  Querying the
hash grid in each of them tests every candidate of 27 cells against the pair support
each time; with the lists the candidates are tested once per step and every later loop
reads exactly its neighbours (mixed sizes: pair support h_ij = (h_i + h_j) / 2, SPEC 1).

Layout: ``start[i] .. start[i + 1]`` indexes ``index``; particle i's own index is in its
list (the density's self term), the other kernels skip it.  Built by count -> exclusive
scan -> fill on the device.  The pair capacity is sized on the host; in the host step it
is checked every step (one integer read), in the captured device loop a fill past the
capacity is cut and counted in ``overflow``, which the solver reads once per frame and
answers by growing the capacity (warning printed: a frame with cut lists).
"""

from __future__ import annotations

import warp as wp

from .kernels import pair_support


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
def terminate_counts_kernel(n: int, counts: wp.array(dtype=wp.int32)):
    counts[n] = 0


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


class NeighbourLists:
    """CSR neighbour lists of one particle set (see the module docstring)."""

    def __init__(self, device, capacity: int, pairs_per_particle: int):
        self.device = device
        self.capacity = 0
        self.pair_capacity = 0
        self.pairs_per_particle = int(pairs_per_particle)
        self.overflow = wp.zeros(1, dtype=wp.int32, device=device)
        self.reserve(capacity, capacity * self.pairs_per_particle)

    def reserve(self, capacity: int, pair_capacity: int) -> None:
        if capacity > self.capacity:
            self.capacity = int(capacity)
            self.counts = wp.zeros(self.capacity + 1, dtype=wp.int32, device=self.device)
            self.start = wp.zeros(self.capacity + 1, dtype=wp.int32, device=self.device)
            self.candidates = wp.zeros(self.capacity, dtype=wp.int32, device=self.device)
        if pair_capacity > self.pair_capacity:
            self.pair_capacity = int(pair_capacity)
            self.index = wp.zeros(self.pair_capacity, dtype=wp.int32, device=self.device)

    def build(self, grid: wp.HashGrid, x, h, n: int, h_max: float, check: bool) -> None:
        """Count, scan, fill.  ``check``: read the total on the host and grow first (host step)."""
        dev = self.device
        if n > self.capacity:
            self.reserve(max(n, 2 * self.capacity), max(self.pair_capacity, n * self.pairs_per_particle))
        wp.launch(count_neighbours_kernel, dim=n, inputs=[grid.id, x, h, float(h_max)], outputs=[self.counts, self.candidates], device=dev)
        wp.launch(terminate_counts_kernel, dim=1, inputs=[n], outputs=[self.counts], device=dev)
        wp.utils.array_scan(self.counts[: n + 1], self.start[: n + 1], inclusive=False)
        if check:
            total = int(self.start[n : n + 1].numpy()[0])
            if total > self.pair_capacity:
                self.reserve(self.capacity, int(1.25 * total) + 1)
        wp.launch(
            fill_neighbours_kernel,
            dim=n,
            inputs=[grid.id, x, h, float(h_max), self.start, self.pair_capacity],
            outputs=[self.index, self.overflow],
            device=dev,
        )
