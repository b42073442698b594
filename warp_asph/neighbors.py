"""Neighbour lists (CSR) built once per step from the hash grid, used by every IISPH kernel.

A step runs the neighbour loop 5 + 2 x (pressure iterations) times (density, advection,
setup, two kernels per Jacobi sweep, the final pressure acceleration).  Querying the
hash grid in each of them tests every candidate of 27 cells against the pair support
each time; with the lists the candidates are tested once per step and every later loop
reads exactly its neighbours (mixed sizes: pair support h_ij = (h_i + h_j) / 2, SPEC 1).

Layout ("sliced" CSR): particles are grouped in slices of W = ``LIST_SLICE`` consecutive
indices (slice s = i // W, lane i % W).  A slice owns one block of W x c_s entries of
``index``, c_s the longest list among its particles, interleaved by lane: entry q of
particle i is ``index[start[i] + W q]``, with ``start[i]`` = block base + lane and
``end[i] = start[i] + W count_i``, so every loop reads ``range(start[i], end[i], LIST_SLICE)``.
Why: on the GPU the 32 threads of a warp are 32 consecutive particles, and with
contiguous per-particle segments each loop iteration read 32 unrelated addresses (the
pressure sweeps ran 4-8x above the DRAM floor at 1 M particles, H200); interleaved, the
warp reads 32 consecutive entries of ``index`` and of the per-pair ``coef``.
The price is padding (lanes shorter than the slice's longest list), small when
neighbouring indices are neighbouring particles (Solver.reorder_particles);
``NeighbourLists.padding`` reports it (2-D dam breaks at 0.1 s: 1.06 uniform, reordered
by the device loop; 1.25 adaptive, stepped from the host without reordering).  W = 1 (``WARP_ASPH_LIST_SLICE=1``) is the plain
CSR layout of contiguous segments.

Where one grid serves every size, the candidates come from Warp's hash grid (27 cells of h_max,
``grid_pass_kernel``) or, with ``WARP_ASPH_DENSE_CELLS=1`` (an A/B knob, off until measured on a
GPU), from ``DenseCells``: a dense grid over the domain box whose rows of cells along x are
trimmed to the query sphere (``cells_pass_kernel``; 3.6 candidates per neighbour in 3-D at
cells of h_max / 2 against the hash grid's 8.9).  Where sizes vary by more than 2, ``LevelGrids``:
the particles sorted once by (size level, cell of that level's dense grid), each level queried
with cells of its own largest support (``level_cells_pass_kernel``; since session 21, in place of
a hash grid per level grouped by level, whose per-cell binary searches cost most of a 3-D 1:100
step's list build).

Particle i's own index is in its list (the density's self term), the other kernels skip
it.  Built by count -> block allocation (atomic, one per slice) -> fill on the device;
the count pass keeps each list of up to
``stride`` neighbours in a scratch row, which the fill copies (one grid query per particle
instead of two, except for long lists).  The pair capacity is sized on the host; in the host step it
is checked every step (one integer read), in the captured device loop a fill past the
capacity is cut and counted in ``overflow``, which the solver reads once per advance_to and
answers by growing the capacity (warning printed: a frame with cut lists).
"""

from __future__ import annotations

import math
import os

import warp as wp

from .launch import launch
from .gather import gather16, pack_vec3_float_kernel, xyz
from .kernels import pair_support

#: the size levels' factor in h (WARP_ASPH_LEVEL_FACTOR, default 1.414: level L holds h in
#: [h_min f^L, h_min f^(L+1))), and the level cells' cell as a share of each level's largest
#: support (WARP_ASPH_LEVEL_CELL, default 0.34).  Issue 4 asks for at most 3 candidates per
#: neighbour at 1:1000: the 3-D 1:1000 example's build tests 2.57 with these, 11.4 with one hash
#: grid of cell h_max (its h_max / h_min is 1.87, below the former factor 2), 6.4 with cells of a
#: whole support (docs/performance.md, sessions 23 and 26)
LEVEL_FACTOR = float(os.environ.get("WARP_ASPH_LEVEL_FACTOR", "1.414"))
LEVEL_CELL = float(os.environ.get("WARP_ASPH_LEVEL_CELL", "0.34"))
if not 1.05 <= LEVEL_FACTOR <= 4.0 or not 0.2 <= LEVEL_CELL <= 1.0:
    raise ValueError(f"WARP_ASPH_LEVEL_FACTOR must be in [1.05, 4] and WARP_ASPH_LEVEL_CELL in [0.2, 1], got {LEVEL_FACTOR}, {LEVEL_CELL}")

#: most size levels of the multi-level build (h from h_min to h_min 2^12 at the factor 2)
MAX_LEVELS = int(math.ceil(12.0 / math.log2(LEVEL_FACTOR)))

#: the size levels as one sort into a dense grid of cells per level (level_cells_pass_kernel) instead
#: of a grouped hash grid per level (WARP_ASPH_DENSE_LEVELS=0: the hash grids, levels_pass_kernel;
#: session 21 also measured those queried upwards only, with pushed reverse entries: slower, removed)
DENSE_LEVELS = os.environ.get("WARP_ASPH_DENSE_LEVELS", "1") != "0"

#: the pair capacity grows to at most this many times the particles' rest-state allowance
#: (NeighbourLists.capped_pairs; pairs_per_particle is already twice the rest count)
MAX_PAIR_FACTOR = 4

#: particles per slice of the list layout (module docstring): a warp's width, so a warp's
#: loads of one loop iteration are consecutive; a compile-time constant so that the
#: consumers' loop step costs nothing.  1 = contiguous segments (the plain CSR layout).
#: The build kernels take the width as an argument instead, so that the layout tests can
#: build both widths in one process (NeighbourLists ``slice_width``).
LIST_SLICE = wp.constant(int(os.environ.get("WARP_ASPH_LIST_SLICE", "32")))
if LIST_SLICE < 1:
    raise ValueError(f"WARP_ASPH_LIST_SLICE must be >= 1, got {LIST_SLICE}")


@wp.func
def record_neighbour(
    j: int,
    fill: int,
    k: int,
    capacity: int,
    index: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    row: int,
    stride: int,
    scratch: wp.array(dtype=wp.int32),
    width: int,
) -> int:
    """Neighbour j found: the count pass keeps the first ``stride`` neighbours in ``scratch``
    (row ``row``; k counts them), the fill pass stores it at k (``index`` position; the next
    entry of the same particle is ``width`` further).  Returns the next k."""
    if fill == 1:
        if k < capacity:
            index[k] = j
        else:
            wp.atomic_add(overflow, 0, 1)
        return k + width
    if k < stride:
        scratch[row + k] = j
    return k + 1


@wp.func
def visit_candidate(
    j: int,
    xi: wp.vec3,
    hi: float,
    xh: wp.array(dtype=wp.vec4),
    fill: int,
    k: int,
    capacity: int,
    index: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    row: int,
    stride: int,
    scratch: wp.array(dtype=wp.int32),
    width: int,
) -> int:
    """One hash-grid candidate: if inside the pair support, record it (record_neighbour).
    ``xh``: the (x, h) records (NeighbourLists.xh), one 128-bit load per candidate."""
    rj = gather16(xh, j)
    if wp.length(xi - xyz(rj)) < pair_support(hi, rj[3]):
        return record_neighbour(j, fill, k, capacity, index, overflow, row, stride, scratch, width)
    return k


@wp.func
def pass_start(
    i: int,
    fill: int,
    start: wp.array(dtype=wp.int32),
    counts: wp.array(dtype=wp.int32),
    capacity: int,
    stride: int,
    scratch: wp.array(dtype=wp.int32),
    index: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    width: int,
) -> int:
    """The start of every list pass (grid_pass_kernel, cells_pass_kernel, levels_pass_kernel):
    the first slot visit_candidate writes, 0 in the count pass and start[i] in the fill pass; or
    -1 when the fill pass has nothing to query: a list the count pass kept whole (at most
    ``stride`` entries) is copied from its scratch row into its slice lanes (the same order as a
    query) here."""
    if fill == 0:
        return 0
    k0 = start[i]
    c = counts[i]
    if c > stride:
        return k0
    row = i * stride
    for q in range(c):
        k = k0 + width * q
        if k < capacity:
            index[k] = scratch[row + q]
        else:
            wp.atomic_add(overflow, 0, 1)
    return -1


@wp.func
def pass_end(i: int, fill: int, k: int, cand: int, counts: wp.array(dtype=wp.int32), candidates: wp.array(dtype=wp.int32)):
    """The end of every list pass: the count pass records the list's length and its candidates."""
    if fill == 0:
        counts[i] = k
        candidates[i] = cand


@wp.kernel
def grid_pass_kernel(
    grid: wp.uint64,
    xh: wp.array(dtype=wp.vec4),
    h_max: float,
    fill: int,
    start: wp.array(dtype=wp.int32),
    capacity: int,
    counts: wp.array(dtype=wp.int32),
    candidates: wp.array(dtype=wp.int32),
    index: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    stride: int,
    scratch: wp.array(dtype=wp.int32),
    width: int,
    count: wp.array(dtype=wp.int32),
):
    """One grid of cell h_max, query radius (h_i + h_max) / 2.  fill = 0: count (keeping lists of
    up to ``stride`` neighbours in ``scratch``); 1: store (copying the kept ones)."""
    i = wp.tid()
    if i >= count[0]:
        return  # a slot past the device-side count (a launch over the capacity)
    ri = xh[i]
    xi = xyz(ri)
    hi = ri[3]
    k = pass_start(i, fill, start, counts, capacity, stride, scratch, index, overflow, width)
    if k < 0:
        return
    row = i * stride
    cand = int(0)
    query = wp.hash_grid_query(grid, xi, 0.5 * (hi + h_max))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        cand += 1
        k = visit_candidate(j, xi, hi, xh, fill, k, capacity, index, overflow, row, stride, scratch, width)
    pass_end(i, fill, k, cand, counts, candidates)


@wp.func
def cell_of(v: float, lo: float, inv_cell: float, cells: int) -> int:
    """Cell coordinate of v along one axis of the dense grid (clamped to the box)."""
    return wp.clamp(int(wp.floor((v - lo) * inv_cell)), 0, cells - 1)


@wp.func
def distance_to_cell(v: float, lo: float, cell: float, c: int, cells: int) -> float:
    """Distance from v to cell c's interval along one axis.  The edge cells reach to infinity:
    they hold the particles clamped into them from beyond the box (cell_of), so a query must not
    skip them on their nominal interval (and an axis of one cell, 2-D's z, is never skipped)."""
    a = lo + float(c) * cell
    b = a + cell
    d = float(0.0)
    if c > 0 and v < a:
        d = a - v
    if c < cells - 1 and v > b:
        d = v - b
    return d


@wp.kernel
def dense_key_kernel(x: wp.array(dtype=wp.vec3), lo: wp.vec3, inv_cell: float, nx: int, ny: int, nz: int, count: wp.array(dtype=wp.int32),
                     keys: wp.array(dtype=wp.int32), values: wp.array(dtype=wp.int32)):  # fmt: skip
    """Linear cell index (x fastest) of each particle: the dense grid's sort (DenseCells) and the
    spatial reordering's (Solver.reorder_particles).  (Session 17 measured Morton order of the same
    cells for the reordering on the H200: the same time per sweep at 1 M, so it was taken out
    again; docs/performance.md.)  Slots from count[0] on (a launch over the capacity) get the key
    nx ny nz, one past the last cell, so that they sort after every particle (CELL_PAST)."""
    i = wp.tid()
    values[i] = i
    if i >= count[0]:
        keys[i] = nx * ny * nz
        return
    xi = x[i]
    cx = cell_of(xi[0], lo[0], inv_cell, nx)
    cy = cell_of(xi[1], lo[1], inv_cell, ny)
    cz = cell_of(xi[2], lo[2], inv_cell, nz)
    keys[i] = (cz * ny + cy) * nx + cx


#: cells per entry of the coarse table of cell_first_coarse_kernel: first[c] for every 256th cell
CELL_FIRST_STRIDE = wp.constant(256)


@wp.func
def lower_bound(keys: wp.array(dtype=wp.int32), a: int, b: int, c: int) -> int:
    """The first position in a .. b - 1 of the sorted keys whose key is >= c (b if none)."""
    while a < b:
        mid = (a + b) // 2
        if keys[mid] < c:
            a = mid + 1
        else:
            b = mid
    return a


@wp.kernel
def cell_first_coarse_kernel(keys: wp.array(dtype=wp.int32), n: int, coarse: wp.array(dtype=wp.int32)):
    """coarse[t] = first[CELL_FIRST_STRIDE t] (cell_first_kernel): a binary search of all n sorted keys
    for every 256th cell only."""
    t = wp.tid()
    coarse[t] = lower_bound(keys, 0, n, t * CELL_FIRST_STRIDE)


@wp.kernel
def cell_first_kernel(keys: wp.array(dtype=wp.int32), coarse: wp.array(dtype=wp.int32), first: wp.array(dtype=wp.int32)):
    """first[c]: the first sorted position whose cell is >= c, for c = 0 .. cells (every cell's
    particles are then first[c] .. first[c + 1] - 1, and a row of consecutive cells c0 .. c1 is
    first[c0] .. first[c1 + 1] - 1, empty cells included).  first is monotone, so first[c] lies
    between the coarse table's entries on either side of c: the binary search covers the particles
    of 256 cells, not all n (it took 0.20 ms per 3-D 1:1000 step over every cell, H200, session 26)."""
    c = wp.tid()
    t = c // CELL_FIRST_STRIDE
    first[c] = lower_bound(keys, coarse[t], coarse[t + 1], c)


@wp.func
def visit_rows(
    first: wp.array(dtype=wp.int32),
    ids: wp.array(dtype=wp.int32),
    lo: wp.vec3,
    cell: float,
    nx: int,
    ny: int,
    nz: int,
    base0: int,
    r: float,
    i: int,
    xi: wp.vec3,
    hi: float,
    xs: wp.array(dtype=wp.vec4),
    fill: int,
    k: int,
    capacity: int,
    index: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    stride: int,
    scratch: wp.array(dtype=wp.int32),
    width: int,
) -> wp.vec2i:
    """The candidates of a dense grid (cells ``cell``, shape nx x ny x nz, its first cell at key
    base0) within r of xi: the rows of cells along x whose (y, z) square comes within r, each
    trimmed to the chord it needs, x +- sqrt(r^2 - d_yz^2), and read as one run of the sorted
    particles (first[c0] .. first[c1 + 1]).  ``xs``: the (x, h) records in the sorted order
    (xs[q] = xh[ids[q]], pack_sorted_records_kernel), so a run is read as consecutive records and a
    candidate's particle index ids[q] only where it is a neighbour, instead of ids[q] and then
    xh[ids[q]] per candidate, two dependent loads.  The same candidates, tests and lists as
    through xh (docs/performance.md, session 23).  Returns (k, the candidates visited)."""
    row = i * stride
    cand = int(0)
    inv = 1.0 / cell
    r2 = r * r
    y0 = cell_of(xi[1] - r, lo[1], inv, ny)
    y1 = cell_of(xi[1] + r, lo[1], inv, ny)
    z0 = cell_of(xi[2] - r, lo[2], inv, nz)
    z1 = cell_of(xi[2] + r, lo[2], inv, nz)
    for iz in range(z0, z1 + 1):
        dz = distance_to_cell(xi[2], lo[2], cell, iz, nz)
        for iy in range(y0, y1 + 1):
            dy = distance_to_cell(xi[1], lo[1], cell, iy, ny)
            d2 = dy * dy + dz * dz
            if d2 <= r2:
                w = wp.sqrt(r2 - d2)
                base = base0 + (iz * ny + iy) * nx
                q0 = first[base + cell_of(xi[0] - w, lo[0], inv, nx)]
                q1 = first[base + cell_of(xi[0] + w, lo[0], inv, nx) + 1]
                cand += q1 - q0
                for q in range(q0, q1):
                    rj = gather16(xs, q)
                    if wp.length(xi - xyz(rj)) < pair_support(hi, rj[3]):
                        k = record_neighbour(ids[q], fill, k, capacity, index, overflow, row, stride, scratch, width)
    return wp.vec2i(k, cand)


@wp.kernel
def cells_pass_kernel(
    first: wp.array(dtype=wp.int32),
    ids: wp.array(dtype=wp.int32),
    lo: wp.vec3,
    cell: float,
    nx: int,
    ny: int,
    nz: int,
    xh: wp.array(dtype=wp.vec4),
    xs: wp.array(dtype=wp.vec4),
    h_max: float,
    fill: int,
    start: wp.array(dtype=wp.int32),
    capacity: int,
    counts: wp.array(dtype=wp.int32),
    candidates: wp.array(dtype=wp.int32),
    index: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    stride: int,
    scratch: wp.array(dtype=wp.int32),
    width: int,
    count: wp.array(dtype=wp.int32),
):
    """As grid_pass_kernel, from the dense grid (DenseCells): the query sphere of radius
    r = (h_i + h_max) / 2 visits the rows of cells along x whose (y, z) square comes within r,
    each trimmed to the chord it needs, x +- sqrt(r^2 - d_yz^2), and read as one run of the
    sorted particles (first[c0] .. first[c1 + 1]).  The same neighbours as the hash grid's
    27 cells (exactly: only candidates farther than r are left out), in fewer candidates."""
    i = wp.tid()
    if i >= count[0]:
        return  # a slot past the device-side count (a launch over the capacity)
    ri = xh[i]
    xi = xyz(ri)
    hi = ri[3]
    k = pass_start(i, fill, start, counts, capacity, stride, scratch, index, overflow, width)
    if k < 0:
        return
    # padded by 1e-5 r: a float32 rounding of the chord must not drop a pair at the support's edge
    kc = visit_rows(first, ids, lo, cell, nx, ny, nz, 0, 0.5 * (hi + h_max) * 1.00001, i, xi, hi, xs, fill, k, capacity, index, overflow, stride, scratch, width)
    pass_end(i, fill, kc[0], kc[1], counts, candidates)


@wp.kernel
def pack_sorted_records_kernel(ids: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3), h: wp.array(dtype=float), count: wp.array(dtype=wp.int32),
                               xh: wp.array(dtype=wp.vec4), xs: wp.array(dtype=wp.vec4)):  # fmt: skip
    """The (x, h) records of a dense grid's build in one pass: xh[j] = (x_j, h_j) as
    pack_vec3_float_kernel packs them, and the same record at its sorted position, xs[q] for
    j = ids[q] (visit_rows).  ids is the sort's permutation of the n particles, so every xh[j] is
    written once.  Positions from count[0] on hold the slots past the count (sorted last): nothing."""
    q = wp.tid()
    if q >= count[0]:
        return
    j = ids[q]
    xj = x[j]
    r = wp.vec4(xj[0], xj[1], xj[2], h[j])
    xh[j] = r
    xs[q] = r


@wp.kernel
def allocate_slices_kernel(
    counts: wp.array(dtype=wp.int32),
    n: int,
    count: wp.array(dtype=wp.int32),
    width: int,
    capacity: int,
    start: wp.array(dtype=wp.int32),
    end: wp.array(dtype=wp.int32),
    total: wp.array(dtype=wp.int64),
):
    """Block of slice s (particles s W .. s W + W - 1) in ``index``: W x its longest list, lanes
    interleaved (module docstring).  Each list is clamped to the pair capacity: a list cut by an
    overflow (counted by the fill) must still be read in bounds by every later loop (unclamped, a
    diverged state with every particle on a wall read past the array and crashed the CPU run), so
    only the entries start + W q < capacity are kept and start <= capacity.

    ``total`` is 64-bit: a diverged state can need more than 2^31 entries (the 4 M dam break's
    explosion left 396,000 particles clamped into the box's corners with 8,000-142,000
    neighbours each, and the int32 total wrapped negative: the fill then wrote below the
    array, CUDA error 700, docs/performance.md session 11).  Every start and end stays
    <= capacity, and the solver stops such a run on its divergence checks instead.

    The particles are the first min(n, count[0]): launched over the capacity (a captured
    adaptive step), the slices past the device-side count allocate nothing."""
    s = wp.tid()
    i0 = s * width
    i1 = wp.min(i0 + width, wp.min(n, count[0]))
    if i1 <= i0:
        return
    c_max = int(0)
    for i in range(i0, i1):
        c_max = wp.max(c_max, counts[i])
    base = wp.atomic_add(total, 0, wp.int64(width) * wp.int64(c_max))
    cap64 = wp.int64(capacity)
    for i in range(i0, i1):
        b64 = base + wp.int64(i - i0)
        c = counts[i]
        b = capacity
        if b64 >= cap64:
            c = 0
        else:
            b = int(b64)
            c = wp.min(c, (capacity - b + width - 1) // width)
        start[i] = b
        end[i] = b + width * c


@wp.func
def size_level(h: float, inv_h_min: float, inv_log2_factor: float, n_levels: int) -> int:
    """Size level of a particle: floor(log_f(h / h_min)) for the level factor f (LEVEL_FACTOR),
    clamped to the levels in use.  (A particle put one level too low by rounding has h above that
    level's largest support by a float32 rounding at most: the queries' 1e-5 padding covers it.)"""
    q = wp.log2(wp.max(h * inv_h_min, 1.0)) * inv_log2_factor
    return wp.clamp(int(wp.floor(q)), 0, n_levels - 1)


@wp.kernel
def level_kernel(h: wp.array(dtype=float), inv_h_min: float, inv_log2_factor: float, n_levels: int, level: wp.array(dtype=wp.int32)):
    """Every particle's size level (size_level), the hash grids' groups (LevelGrids without the level cells)."""
    i = wp.tid()
    level[i] = size_level(h[i], inv_h_min, inv_log2_factor, n_levels)


@wp.kernel
def levels_pass_kernel(
    grids: wp.array(dtype=wp.uint64),
    cell: wp.array(dtype=float),
    n_levels: int,
    xh: wp.array(dtype=wp.vec4),
    fill: int,
    start: wp.array(dtype=wp.int32),
    capacity: int,
    counts: wp.array(dtype=wp.int32),
    candidates: wp.array(dtype=wp.int32),
    index: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    stride: int,
    scratch: wp.array(dtype=wp.int32),
    width: int,
    count: wp.array(dtype=wp.int32),
):
    """As grid_pass_kernel, level by level: level L holds the particles with
    h in [h_min 2^L, h_min 2^(L+1)) in a grid of that cell size, queried (group L) with
    the largest pair support against it, (h_i + cell_L) / 2."""
    i = wp.tid()
    if i >= count[0]:
        return  # a slot past the device-side count (a launch over the capacity)
    ri = xh[i]
    xi = xyz(ri)
    hi = ri[3]
    k = pass_start(i, fill, start, counts, capacity, stride, scratch, index, overflow, width)
    if k < 0:
        return
    row = i * stride
    cand = int(0)
    for L in range(n_levels):
        query = wp.hash_grid_query(grids[L], xi, 0.5 * (hi + cell[L]), L)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            cand += 1
            k = visit_candidate(j, xi, hi, xh, fill, k, capacity, index, overflow, row, stride, scratch, width)
    pass_end(i, fill, k, cand, counts, candidates)


@wp.kernel
def level_key_kernel(x: wp.array(dtype=wp.vec3), h: wp.array(dtype=float), inv_h_min: float, inv_log2_factor: float, n_levels: int, lo: wp.vec3,
                     cell: wp.array(dtype=float), shape: wp.array(dtype=wp.int32), cells: int, count: wp.array(dtype=wp.int32),
                     keys: wp.array(dtype=wp.int32), values: wp.array(dtype=wp.int32)):  # fmt: skip
    """Sort key of each particle in the level cells (LevelGrids, dense): its level's (size_level)
    first cell (shape[4 L + 3]) plus its linear cell index in that level's grid (x fastest).  The
    cell's inverse is the same float32 expression as visit_rows', so a particle is keyed into the
    cell that the queries compute for its position.  Slots from count[0] on (a launch over the
    capacity) get the key ``cells``, one past every level's cells: they sort last."""
    i = wp.tid()
    values[i] = i
    if i >= count[0]:
        keys[i] = cells
        return
    L = size_level(h[i], inv_h_min, inv_log2_factor, n_levels)
    nx = shape[4 * L]
    ny = shape[4 * L + 1]
    nz = shape[4 * L + 2]
    inv = 1.0 / cell[L]
    xi = x[i]
    cx = cell_of(xi[0], lo[0], inv, nx)
    cy = cell_of(xi[1], lo[1], inv, ny)
    cz = cell_of(xi[2], lo[2], inv, nz)
    keys[i] = shape[4 * L + 3] + (cz * ny + cy) * nx + cx


@wp.kernel
def level_cells_pass_kernel(
    first: wp.array(dtype=wp.int32),
    ids: wp.array(dtype=wp.int32),
    lo: wp.vec3,
    cell: wp.array(dtype=float),
    h_top: wp.array(dtype=float),
    shape: wp.array(dtype=wp.int32),
    n_levels: int,
    xh: wp.array(dtype=wp.vec4),
    xs: wp.array(dtype=wp.vec4),
    fill: int,
    start: wp.array(dtype=wp.int32),
    capacity: int,
    counts: wp.array(dtype=wp.int32),
    candidates: wp.array(dtype=wp.int32),
    index: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
    stride: int,
    scratch: wp.array(dtype=wp.int32),
    width: int,
    count: wp.array(dtype=wp.int32),
):
    """As levels_pass_kernel, from the level cells (LevelGrids, dense): level L's particles sorted
    by a dense grid of its own over the domain box, queried as cells_pass_kernel queries the one
    dense grid (rows along x trimmed to the sphere's chord, each one run of the sorted particles),
    radius (h_i + h_top[L]) / 2 with h_top[L] the largest support of level L.  Where the hash
    grids of levels_pass_kernel are one grid per level over every particle, grouped by level,
    each cell's group found by two binary searches of 64-bit keys (4.8 of 8.4 ms of device time per
    3-D 1:100 step on the H100, session 21), here a level's cells hold only its particles."""
    i = wp.tid()
    if i >= count[0]:
        return  # a slot past the device-side count (a launch over the capacity)
    ri = xh[i]
    xi = xyz(ri)
    hi = ri[3]
    k = pass_start(i, fill, start, counts, capacity, stride, scratch, index, overflow, width)
    if k < 0:
        return
    cand = int(0)
    for L in range(n_levels):
        # padded by 1e-5 r, as cells_pass_kernel
        kc = visit_rows(first, ids, lo, cell[L], shape[4 * L], shape[4 * L + 1], shape[4 * L + 2], shape[4 * L + 3], 0.5 * (hi + h_top[L]) * 1.00001,
                        i, xi, hi, xs, fill, k, capacity, index, overflow, stride, scratch, width)  # fmt: skip
        k = kc[0]
        cand += kc[1]
    pass_end(i, fill, k, cand, counts, candidates)


_UNBOUNDED: dict = {}


def unbounded(device) -> wp.array:
    """A device-side count no launch reaches (2^31 - 1): the bound of the count-bounded kernels
    where the caller has no particle count of its own (a launch over n then covers exactly n)."""
    key = str(wp.get_device(device))
    a = _UNBOUNDED.get(key)
    if a is None:
        a = _UNBOUNDED[key] = wp.full(1, 2**31 - 1, dtype=wp.int32, device=device)
    return a


class LevelGrids:
    """The size levels (factor LEVEL_FACTOR in h) of the list build: one dense grid of cells per level over the
    domain box, every particle sorted once into its level's cells (DENSE_LEVELS, the default), or
    one hash grid per level over every particle, grouped by level (WARP_ASPH_DENSE_LEVELS=0).

    With one grid of cell h_max a fine particle scans cells sized for the coarsest
    particle: at 1:1000 in 3-D (h ratio 10) about 10^3 times its neighbour count.  Level
    grids give every query cells of the size of the particles it can find there.
    """

    def __init__(self, device, dims, lo=None, hi=None, dim: int = 3):
        self.device = device
        self.dims = dims
        self.grids: list[wp.HashGrid] = []
        self.level = None
        self.n_levels = 0
        #: the level cells (DENSE_LEVELS: one sort, a dense grid per level over the domain box
        #: ``lo``..``hi``; ``box`` lays them out and holds the sort) instead of a grouped hash grid
        #: per level
        self.dense = DENSE_LEVELS and lo is not None
        self.box = DenseCells(device, lo, hi, dim) if lo is not None else None
        #: what the tiny per-level arrays were made for: the levels' supports (cells), the hash
        #: grids' ids (ids), the level cells' layout (cell_sizes, shape)
        self._cells_key = self._ids_key = self._dense_key = None
        #: whether the last build made the level cells (dense, and no level's cells had to be
        #: coarser than its largest support: a large box around little fluid, where a level's
        #: grid would hold too many cells, builds the hash grids instead)
        self.use_dense = False
        self._fits_key = None
        self._fits = False

    def build(self, x, h, n: int, h_min: float, h_max: float, count=None) -> None:
        """The levels of the first n particles; ``count``: their device-side count where n is the
        capacity (a captured adaptive step; the level cells only: the hash grids take n)."""
        dev = self.device
        self.use_dense = self.prepare(x.shape[0], h_min, h_max)
        nl, cells = self.n_levels, self._cells_key
        # the levels' arguments of size_level (level_key_kernel computes a particle's level itself)
        level_args = [h, 1.0 / h_min, 1.0 / math.log2(LEVEL_FACTOR), nl]
        if self.use_dense:
            box = self.box
            count = unbounded(dev) if count is None else count
            launch(level_key_kernel, dim=n, inputs=[x] + level_args + [box.lo, self.cell_sizes, self.shape, self._cells_total, count], outputs=[box.keys, box.values], device=dev)
            box.sort(n, self._cells_total)
            return
        if self.level is None or self.level.shape[0] < x.shape[0]:
            self.level = wp.zeros(x.shape[0], dtype=wp.int32, device=dev)
        launch(level_kernel, dim=n, inputs=level_args, outputs=[self.level], device=dev)
        while len(self.grids) < nl:
            self.grids.append(wp.HashGrid(*self.dims, device=dev))
        for L in range(nl):
            self.grids[L].build(x[:n], cells[L], groups=self.level[:n])
        ids = tuple(g.id for g in self.grids[:nl])
        if self._ids_key != ids:
            self.ids = wp.array(ids, dtype=wp.uint64, device=dev)
            self._ids_key = ids

    @staticmethod
    def level_tops(h_min: float, h_max: float) -> list:
        """Each level's largest support (its hash grid's cell, its level cells' query radius):
        h_min f^(L + 1), the last one h_max, for as many levels as reach h_max (at most MAX_LEVELS)."""
        nl = 1
        f = LEVEL_FACTOR
        while nl < MAX_LEVELS and h_min * f**nl < h_max * (1.0 - 1e-6):
            nl += 1
        return [min(h_min * f ** (L + 1), h_max) for L in range(nl)]

    def _dense_layout(self, cap: int, tops: list):
        """The level cells' layout: level L's grid of cells LEVEL_CELL x tops[L] over the domain
        box, every level's cells in one range of keys: (cell sizes, shapes with each level's first
        key, all cells), or None where a level's grid would need cells coarser than its largest
        support (DenseCells.layout's limit, a large box around little fluid): there its queries
        would scan more candidates than the hash grids'."""
        sizes, shape, base = [], [], 0
        for top in tops:
            c, (nx, ny, nz) = self.box.layout(LEVEL_CELL * top, max(cap // len(tops), 1))
            if c > top * (1.0 + 1e-6):
                return None
            sizes.append(c)
            shape += [nx, ny, nz, base]
            base += nx * ny * nz
        return sizes, shape, base

    def fits_dense(self, cap: int, h_min: float, h_max: float) -> bool:
        """Whether a build of this size range for ``cap`` slots takes the level cells (host only;
        the last answer kept: the layout's search costs tens of us, the captured step asks per step)."""
        key = (cap, h_min, h_max)
        if self._fits_key != key:
            self._fits = bool(self.dense and self._dense_layout(cap, self.level_tops(h_min, h_max)) is not None)
            self._fits_key = key
        return self._fits

    def prepare(self, cap: int, h_min: float, h_max: float) -> bool:
        """The levels of a size range and their tiny arrays (the tops, and for the level cells the
        cell sizes and shapes, rebuilt only when the levels change) and the level cells' sort arrays
        for ``cap`` slots; True where the level cells are used.  Outside a graph capture (it
        allocates where the levels change), so that a captured build finds them made."""
        dev = self.device
        cells = self.level_tops(h_min, h_max)
        self.n_levels = len(cells)
        if self._cells_key != tuple(cells):  # tiny array, rebuilt only when the levels change
            self.cells = wp.array(cells, dtype=float, device=dev)
            self._cells_key = tuple(cells)
        lay = self._dense_layout(cap, cells) if self.dense else None
        if lay is None:
            return False
        sizes, shape, base = lay
        self.box.reserve_arrays(cap, base)
        key = (tuple(sizes), tuple(shape))
        if self._dense_key != key:  # tiny arrays, rebuilt only when the levels change
            self.cell_sizes = wp.array(sizes, dtype=float, device=dev)
            self.shape = wp.array(shape, dtype=wp.int32, device=dev)
            self._dense_key = key
        self._cells_total = base
        return True


def sort_by_cell(keys, values, n: int, cells: int) -> None:
    """Sort n (cell index, particle) pairs by cell, in place (radix_sort_pairs; keys and values hold
    2 n).  The keys are 0 .. cells - 1, so only their low bits are sorted: 3 of the sort's 8-bit
    passes instead of 4 for up to 2^24 cells.  DenseCells, the level cells and the reordering."""
    if n > 1:
        wp.utils.radix_sort_pairs(keys, values, n, 0, max(int(cells).bit_length(), 1))


class DenseCells:
    """A dense grid of cells over the domain box for the list build (cells_pass_kernel): the
    particles sorted by linear cell index (x fastest) and, per cell, the first sorted position at
    or after it.  Where Warp's hash grid visits 27 cells of h_max, each cell a lookup, this visits
    the rows of cells along x that the query sphere needs, each trimmed to its chord, so that with
    cells of h_max / 2 a query tests about 2.5 candidates per neighbour in at most 25 row lookups
    (27 cells of h_max: 6.5 candidates per neighbour; a model from session 18's A/B of half-size
    hash cells: docs/performance.md).  Needs the domain box (every scene has one) and
    cells + 1 int32; a box of too many cells gets coarser cells (correct for any cell size)."""

    #: most cells: this many per slot of the particle capacity, plus a fixed allowance
    CELLS_PER_PARTICLE = 8
    CELLS_FIXED = 1 << 20

    def __init__(self, device, lo, hi, dim: int):
        self.device = device
        self.lo = wp.vec3(*[float(v) for v in lo])
        self.extent = [float(b) - float(a) for a, b in zip(lo, hi)]
        self.dim = int(dim)
        self.keys = None
        self.values = None
        self.first = None
        #: cell_first_coarse_kernel's table (first[] at every CELL_FIRST_STRIDE-th cell)
        self.coarse = None
        self.shape = (1, 1, 1)
        self.cell = 0.0

    def layout(self, cell: float, capacity: int) -> tuple[float, tuple[int, int, int]]:
        """The cell size (``cell``, or the smallest larger one, in 2 % steps, at which the box holds
        at most the limit's cells) and the grid's shape."""
        limit = self.CELLS_PER_PARTICLE * max(int(capacity), 1) + self.CELLS_FIXED
        volume = math.prod(max(self.extent[a], 1e-12) for a in range(self.dim))
        # a cell below (volume / limit)^(1/d) gives more than the limit's cells whatever the
        # rounding, so the search starts there and grows in 2 % steps (doubling overshot: a level
        # cell of 0.34 supports became 1.36, over the level's support, and the build fell back to
        # the hash grids)
        cell = max(float(cell), 1e-12, (volume / limit) ** (1.0 / self.dim))
        while True:
            shape = [max(1, int(math.ceil(e / cell))) if (a < self.dim) else 1 for a, e in enumerate(self.extent)]
            if shape[0] * shape[1] * shape[2] <= limit:
                return cell, (shape[0], shape[1], shape[2])
            cell *= 1.02

    def reserve(self, capacity: int, cell: float) -> tuple[float, tuple[int, int, int]]:
        """Arrays for ``capacity`` particles and the grid of ``cell`` (outside any graph capture);
        returns the layout (the cell size used and the grid's shape)."""
        cell, shape = self.layout(cell, capacity)
        self.reserve_arrays(capacity, shape[0] * shape[1] * shape[2])
        return cell, shape

    def reserve_arrays(self, capacity: int, cells: int) -> None:
        """The sort's keys and values for ``capacity`` particles (twice that: radix_sort_pairs
        sorts in place with the second half as its scratch) and first[] for ``cells`` cells."""
        if self.keys is None or self.keys.shape[0] < 2 * capacity:
            self.keys = wp.empty(2 * max(int(capacity), 1), dtype=wp.int32, device=self.device)
            self.values = wp.empty(2 * max(int(capacity), 1), dtype=wp.int32, device=self.device)
        if self.first is None or self.first.shape[0] < cells + 1:
            self.first = wp.empty(cells + 1, dtype=wp.int32, device=self.device)
        if self.coarse is None or self.coarse.shape[0] < self._coarse_size(cells):
            self.coarse = wp.empty(self._coarse_size(cells), dtype=wp.int32, device=self.device)

    @staticmethod
    def _coarse_size(cells: int) -> int:
        """Entries of the coarse table for first[0 .. cells]: one per CELL_FIRST_STRIDE cells, and the
        one after the last cell's (cell_first_kernel reads coarse[t + 1])."""
        return cells // int(CELL_FIRST_STRIDE) + 2

    def sort(self, n: int, cells: int) -> None:
        """With the keys (cell index) and values (particle) of n particles written: sort them and
        set first[c] for c = 0 .. cells (cell_first_coarse_kernel, then cell_first_kernel).  Keys
        of slots past a device-side count are ``cells`` (dense_key_kernel, level_key_kernel): they
        sort last, and first[cells] is that count."""
        sort_by_cell(self.keys, self.values, n, cells)
        launch(cell_first_coarse_kernel, dim=self._coarse_size(cells), inputs=[self.keys, n], outputs=[self.coarse], device=self.device)
        launch(cell_first_kernel, dim=cells + 1, inputs=[self.keys, self.coarse], outputs=[self.first], device=self.device)

    def build(self, x, n: int, capacity: int, cell: float, count=None) -> None:
        self.cell, self.shape = self.reserve(capacity, cell)
        nx, ny, nz = self.shape
        count = unbounded(self.device) if count is None else count
        launch(dense_key_kernel, dim=n, inputs=[x, self.lo, 1.0 / self.cell, nx, ny, nz, count], outputs=[self.keys, self.values], device=self.device)
        self.sort(n, nx * ny * nz)


class NeighbourLists:
    """Sliced CSR neighbour lists of one particle set (see the module docstring).

    ``slice_width``: W of the layout.  Every consumer loop steps by the compile-time
    ``LIST_SLICE``, so the solver's lists must use the default; another width is for tests
    of the layout itself (W = 1 and 32 in one process, without reloading the modules).
    """

    def __init__(self, device, capacity: int, pairs_per_particle: int, pair_mode: int = 2, slice_width: int | None = None):
        self.device = device
        self.slice = int(LIST_SLICE if slice_width is None else slice_width)
        if self.slice < 1:
            raise ValueError(f"slice_width must be >= 1, got {self.slice}")
        self.capacity = 0
        self.pair_capacity = 0
        #: what the pressure sweeps keep per pair (solver.Solver.pair_mode): 2 the scalar ``coef``,
        #: 0 nothing (the unused array is a one-element placeholder)
        self.pair_mode = int(pair_mode)
        self.pairs_per_particle = int(pairs_per_particle)
        self.overflow = wp.zeros(1, dtype=wp.int32, device=device)
        #: entries of ``index`` allocated by the last build, the slices' padding included (what
        #: the pair capacity must hold; the neighbours found are ``counts``' sum, see ``totals``)
        self.total = wp.zeros(1, dtype=wp.int64, device=device)
        #: the pair total the last checked build read (None: none since the lists may have changed)
        self.last_total: int | None = None
        self.reserve(capacity, capacity * self.pairs_per_particle)

    def reserve(self, capacity: int, pair_capacity: int) -> None:
        if capacity > self.capacity:
            self.capacity = int(capacity)
            self.counts = wp.zeros(self.capacity, dtype=wp.int32, device=self.device)
            self.start = wp.zeros(self.capacity, dtype=wp.int32, device=self.device)
            self.end = wp.zeros(self.capacity, dtype=wp.int32, device=self.device)
            self.candidates = wp.zeros(self.capacity, dtype=wp.int32, device=self.device)
            #: the count pass keeps lists of up to ``stride`` neighbours here (row i: i x stride ..),
            #: so the fill pass copies them instead of querying the grid a second time; longer
            #: lists (coarse particles among fine ones) are queried again.  Rows are int32
            #: offsets: beyond 2^31 entries nothing is kept.  WARP_ASPH_KEEP_LISTS=0 keeps nothing
            #: (every list queried twice: the benchmark A/B, docs/performance.md session 7).
            keep = os.environ.get("WARP_ASPH_KEEP_LISTS", "1") != "0"
            self.stride = self.pairs_per_particle if keep and self.capacity * self.pairs_per_particle < 2**31 else 0
            self.scratch = wp.zeros(max(self.capacity * self.stride, 1), dtype=wp.int32, device=self.device)
            #: (x, h) of every particle as one 16-byte record (gather.py), packed by each build
            self.xh = wp.zeros(self.capacity, dtype=wp.vec4, device=self.device)
            #: the same records in a dense grid's sorted order (pack_sorted_records_kernel, visit_rows)
            self.xs = wp.zeros(self.capacity, dtype=wp.vec4, device=self.device)
        if pair_capacity > self.pair_capacity:
            self.pair_capacity = int(pair_capacity)
            self.index = wp.zeros(self.pair_capacity, dtype=wp.int32, device=self.device)
            #: m_j (dW/dr) / r (pair_mode 2) of each listed pair, written by iisph.iisph_setup and
            #: read by every pressure sweep (positions, masses and radii do not change within the solve)
            self.coef = wp.zeros(self.pair_capacity if self.pair_mode == 2 else 1, dtype=float, device=self.device)

    def build(self, grid, x, h, n: int, h_max: float, check: bool, levels: LevelGrids | None = None,
              headroom: float = 1.0, growth: float = 1.25, count=None) -> None:
        """Count, allocate slice blocks, fill.  ``check``: read the total on the host and grow first (host step).

        ``levels``: query the level grids instead of the one grid of cell h_max.
        ``headroom``, ``growth``: a checked build grows the pair capacity to ``growth`` x the
        total when ``headroom`` x the total exceeds it (headroom > 1: room for unchecked builds
        after it, Adaptivity.apply); ``last_total`` keeps the total it read.
        ``count``: the particles' device-side count where n is the capacity (a captured adaptive
        step: every kernel stops at it; the grids must have been built so too).

        In three parts, so that a captured step can read the total between them: count_pass
        (records, count pass, allocation), check_total (the read), fill_pass.
        """
        count = unbounded(self.device) if count is None else count
        self.count_pass(grid, x, h, n, h_max, levels, count)
        if check:
            self.check_total(n, count, headroom, growth)
        self.fill_pass(n, count)

    def count_pass(self, grid, x, h, n: int, h_max: float, levels: LevelGrids | None = None, count=None) -> None:
        """build's first part: the (x, h) records, the count pass and the slices' allocation
        (no host read: a captured adaptive step holds it)."""
        dev = self.device
        count = unbounded(dev) if count is None else count
        if n > self.capacity:
            self.reserve(max(n, 2 * self.capacity), max(self.pair_capacity, n * self.pairs_per_particle))
        # sorted: the dense grids' sort permutation (their records are packed in both orders)
        sorted_ids = None
        if levels is not None and levels.use_dense:
            sorted_ids = levels.box.values
            kernel, head = level_cells_pass_kernel, [levels.box.first, sorted_ids, levels.box.lo, levels.cell_sizes, levels.cells, levels.shape, levels.n_levels, self.xh, self.xs]
        elif levels is not None:
            kernel, head = levels_pass_kernel, [levels.ids, levels.cells, levels.n_levels, self.xh]
        elif isinstance(grid, DenseCells):
            sorted_ids = grid.values
            nx, ny, nz = grid.shape
            kernel, head = cells_pass_kernel, [grid.first, sorted_ids, grid.lo, grid.cell, nx, ny, nz, self.xh, self.xs, float(h_max)]
        else:
            kernel, head = grid_pass_kernel, [grid.id, self.xh, float(h_max)]
        if sorted_ids is None:
            launch(pack_vec3_float_kernel, dim=n, inputs=[x, h, count], outputs=[self.xh], device=dev)
        else:
            launch(pack_sorted_records_kernel, dim=n, inputs=[sorted_ids, x, h, count], outputs=[self.xh, self.xs], device=dev)
        tail = [self.counts, self.candidates, self.index, self.overflow, self.stride, self.scratch, self.slice, count]
        launch(kernel, dim=n, inputs=head + [0, self.start, self.pair_capacity] + tail, device=dev)
        # blocks by atomic allocation, not a prefix scan: the scan's scratch memory is not
        # graph-safe (an illegal access on replay at 1 M particles, H100); the blocks'
        # order then varies on the GPU, each particle's own list does not
        self._allocate(n, count)
        #: the pass kernel and its grid arguments, for fill_pass (the same while a replayed graph
        #: that made the count pass holds: its key covers the grids' arrays and layout)
        self._pass = (kernel, head)

    def check_total(self, n: int, count, headroom: float = 1.0, growth: float = 1.25) -> None:
        """build's host read between the passes: the total allocated; the pair capacity grown
        to ``growth`` x it (and the slices allocated again over ``n`` slots, bounded by
        ``count``) where ``headroom`` x it does not fit."""
        total = int(self.total.numpy()[0])
        self.last_total = total
        if headroom * total > self.pair_capacity:
            self.reserve(self.capacity, self.capped_pairs(int(growth * total) + 1, n))
            self._allocate(n, count)  # again, clamped to the grown capacity

    def fill_pass(self, n: int, count) -> None:
        """build's last part: the fill pass into the slices count_pass allocated, over ``n`` slots
        bounded by ``count`` (those of the count pass)."""
        kernel, head = self._pass
        tail = [self.counts, self.candidates, self.index, self.overflow, self.stride, self.scratch, self.slice, count]
        launch(kernel, dim=n, inputs=head + [1, self.start, self.pair_capacity] + tail, device=self.device)

    def capped_pairs(self, want: int, n: int) -> int:
        """A pair capacity of ``want`` entries, at most MAX_PAIR_FACTOR x n x pairs_per_particle and
        below 2^31 (the lists are int32-indexed).  Only a diverged state (particles piled
        into the box's corners) needs more: its lists are then cut (``overflow`` counts the
        cut entries) and the solver's divergence checks stop the run."""
        return int(min(want, MAX_PAIR_FACTOR * max(n, 1) * self.pairs_per_particle, 2**31 - 1))

    def _allocate(self, n: int, count=None) -> None:
        self.total.zero_()
        slices = (n + self.slice - 1) // self.slice
        count = unbounded(self.device) if count is None else count
        launch(allocate_slices_kernel, dim=slices, inputs=[self.counts, n, count, self.slice, self.pair_capacity], outputs=[self.start, self.end, self.total], device=self.device)

    def totals(self, n: int) -> tuple[int, int]:
        """(candidates tested, neighbours found) by the last build (diagnostic; host reads).

        Neighbours are the real list entries (the counts), not the allocated ones (``total``,
        padding included), so the ratios stay comparable across slice widths."""
        return int(self.candidates.numpy()[:n].astype("int64").sum()), int(self.counts.numpy()[:n].astype("int64").sum())

    def candidates_per_neighbour(self, n: int) -> float:
        """Candidates the last build tested per neighbour found (diagnostic; reads two sums)."""
        c, k = self.totals(n)
        return float(c) / max(k, 1)

    def padding(self, n: int) -> float:
        """Entries allocated by the last build per neighbour found (1 = no padding; benchmark
        diagnostic, host reads): the extra memory and traffic the sliced layout costs."""
        return int(self.total.numpy()[0]) / max(self.totals(n)[1], 1)
