"""Sliced CSR neighbour lists (neighbors.py) against brute force, for mixed sizes (SPEC 1: h_ij = (h_i + h_j) / 2)."""

from conftest import DEVICE
import numpy as np
import pytest
import warp as wp

from test_pressure_forces import _random_state
from warp_asph.neighbors import LIST_SLICE, NeighbourLists
from warp_asph.solver import LEVELS_FROM

#: slice widths of the layout tests: the plain CSR layout and a warp's width (the default)
WIDTHS = sorted({1, 32, int(LIST_SLICE)})


def _lists(model, solver, st, width, levels=None):
    """The solver's lists if ``width`` is its slice width, else lists of that width built on the
    solver's grids (the consumer kernels step by LIST_SLICE, so only the layout is tested there).
    ``levels``: None as the solver chooses, False the one grid (rebuilt, also for the solver's)."""
    nl = solver.nl if width == solver.nl.slice else NeighbourLists(DEVICE, st.capacity, solver.nl.pairs_per_particle, solver.nl.pair_mode, slice_width=width)
    h_min, h_max = model.h_min, model.params.h_max
    lv = solver.levels if levels is None and 0.0 < h_min * LEVELS_FROM < h_max else None
    if nl is not solver.nl or levels is not None:
        nl.build(solver.one_grid, st.x, st.h, st.n, h_max, True, levels=lv)
    return nl


def _layout(nl, n, cap=None):
    """start, end, the lists (positions in ``index``, in order) and counts, asserting the slice layout:
    lane l of slice s starts at the block base + l and steps by W; end - start is W x the count.
    ``cap``: lists cut at that capacity, where a start past it is clamped to it."""
    W = nl.slice
    start, end = nl.start.numpy()[:n].astype(np.int64), nl.end.numpy()[:n].astype(np.int64)
    assert np.all(start <= end) and np.all((end - start) % W == 0)
    counts = (end - start) // W
    for s0 in range(0, n, W):
        lanes = np.arange(s0, min(s0 + W, n))
        expect = start[s0] + (lanes - s0)
        assert np.all(start[lanes] == (expect if cap is None else np.minimum(expect, cap))), f"slice {s0 // W}"
    positions = [np.arange(start[i], end[i], W) for i in range(n)]
    return start, end, positions, counts


def _blocks_tile(nl, n, start, counts, limit, cap=None):
    """The slices' blocks (W x the slice's longest list, from its base) tile [0, limit) without overlap.
    ``cap``: lists cut at that capacity, where only the blocks from below it are seen (the others'
    bases are clamped to it): those tile [0, past cap)."""
    W = nl.slice
    base = start[0:n:W]
    size = np.array([W * counts[s0 : s0 + W].max() for s0 in range(0, n, W)])
    if cap is not None:
        assert np.all(base <= cap)
        seen = base < cap
        base, size = base[seen], size[seen]
    order = np.lexsort((size, base))
    assert base[order[0]] == 0 and np.all(base[order[1:]] == base[order[:-1]] + size[order[:-1]])
    if cap is None:
        assert base[order[-1]] + size[order[-1]] == limit
    else:
        assert cap <= base[order[-1]] + size[order[-1]] <= limit


@pytest.mark.parametrize("width", WIDTHS, ids=lambda w: f"W{w}")
@pytest.mark.parametrize("levels", [False, True, "hash"], ids=["one-grid", "level-cells", "level-hash-grids"])
@pytest.mark.parametrize("dim", [2, 3])
def test_lists_equal_brute_force_and_are_symmetric(dim, levels, width):
    """Every pair within its support listed, both ways, from the one grid, the level cells (the
    default) and the level hash grids (WARP_ASPH_DENSE_LEVELS=0, kept for A/B runs).  The level
    cells' domain box is 3 m a side around the 1 m of particles: in _random_state's 20 m box the
    3-D level grids would need coarser cells than the supports, and the build takes the hash
    grids there (test_large_box_takes_the_level_hash_grids)."""
    model, solver, st, rng = _random_state(dim, 700, seed=20 + dim, box=1.5 if levels is True else 10.0)
    n = st.n
    h_all = st.numpy("h")
    solver.levels.dense = levels is True
    if levels:  # sizes over 1:100 in mass: several factor-2 levels of h
        model.set_h_max(float(h_all.max()), float(h_all.min()))
        solver.neighbours(st)
        assert solver.levels.n_levels >= 3
        assert solver.levels.use_dense == (levels is True)
    nl = _lists(model, solver, st, width)
    assert nl.slice == width
    cpn = nl.candidates_per_neighbour(n)
    print(f"{dim}-D, {'level grids' if levels else 'one grid'}, W = {width}: {cpn:.2f} candidates per neighbour, padding {nl.padding(n):.3f}")
    if levels is True:
        # sizes over 1:100 in mass (h ratio 9.9 in 2-D, 4.6 in 3-D): at most 3 candidates per
        # neighbour from the level cells (issue 4; measured 1.61 / 1.74, against 3.38 / 3.90 with
        # levels of factor 2 and cells of a whole support)
        assert cpn <= 3.0
    x = st.numpy("x").astype(np.float64)
    h = st.numpy("h").astype(np.float64)
    start, end, positions, counts = _layout(nl, n)
    index = nl.index.numpy()
    lists = [set(index[p].tolist()) for p in positions]
    assert np.array_equal(index[start[5] : end[5] : width], index[positions[5]])  # how consumers slice it
    r = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    hij = 0.5 * (h[:, None] + h[None, :])
    inside = r < hij
    # pairs on the float32 support boundary may go either way: ignore |r - h_ij| < 1e-5 h_ij
    sure = np.abs(r - hij) > 1e-5 * hij
    for i in range(n):
        expect = set(np.nonzero(inside[i] & sure[i])[0].tolist())
        unsure = set(np.nonzero(~sure[i])[0].tolist())
        assert expect <= lists[i] <= expect | unsure, f"particle {i}"
        assert i in lists[i]  # the density's self term
        assert len(lists[i]) == counts[i]  # no duplicates
    for i in range(n):
        for j in lists[i]:
            assert i in lists[j] or j in set(np.nonzero(~sure[i])[0].tolist())
    assert int(solver.nl.overflow.numpy()[0]) == 0
    # nothing cut: the lists are the counts the count pass found, the diagnostics count them
    assert np.array_equal(counts, nl.counts.numpy()[:n])
    assert nl.totals(n)[1] == int(counts.sum())
    # mixed sizes: the list lengths spread widely (masses over 1:100)
    lengths = counts
    # the slices' blocks tile [0, total) without overlap (W = 1: the segments tile it), and the
    # lanes' entries are disjoint inside them
    total = int(nl.total.numpy()[0])
    _blocks_tile(nl, n, start, counts, total)
    every = np.concatenate(positions)
    assert every.size == np.unique(every).size and every.min() == 0 and every.max() < total
    assert nl.padding(n) == pytest.approx(total / counts.sum()) and (width > 1 or total == counts.sum())
    assert lengths.max() > 3 * lengths.min()


@pytest.mark.parametrize("width", WIDTHS, ids=lambda w: f"W{w}")
def test_overflowing_lists_are_cut_in_bounds_and_counted(width):
    """The captured device loop cannot grow the pair capacity mid-step: a fill past it is cut and counted
    (the solver reads the count once per advance and grows).  The cut lists must stay inside the array:
    unclamped segments sent every later loop past its end (a diverged run crashed on the CPU).  Sliced,
    every entry a loop visits (start + W q) must be below the capacity."""
    model, solver, st, rng = _random_state(3, 700, seed=5)
    n = st.n
    solver.neighbours(st)
    nl = _lists(model, solver, st, width, levels=False)
    full = int(nl.total.numpy()[0])
    found = nl.counts.numpy()[:n].astype(np.int64)
    start0, end0, pos0, lengths = _layout(nl, n)
    index0 = nl.index.numpy().copy()
    nl.reserve(nl.capacity, 1)  # no growth: reserve only enlarges
    cap = full // 2
    nl.pair_capacity = cap  # pretend the array holds half the pairs (its real size is larger)
    nl.overflow.zero_()
    nl.build(solver.one_grid, st.x, st.h, n, model.params.h_max, check=False)
    start, end, positions, kept = _layout(nl, n, cap)
    assert np.all((0 <= start) & (start <= cap) & (kept <= lengths))
    assert all(p.size == 0 or p[-1] < cap for p in positions)
    # cut exactly at the capacity: every entry start + W q < cap kept, none beyond
    assert np.array_equal(kept, np.minimum(found, np.maximum(cap - start + width - 1, 0) // width))
    assert np.array_equal(nl.counts.numpy()[:n], found) and int(nl.total.numpy()[0]) == full
    assert int(nl.overflow.numpy()[0]) == int(found.sum()) - int(kept.sum()) > 0
    # what is kept is each list's beginning (same order as the uncut build)
    index = nl.index.numpy()
    for i in range(n):
        assert np.array_equal(index[positions[i]], index0[pos0[i]][: kept[i]]), f"particle {i}"
    # the allocation is not cut, only the lists: the blocks from below the capacity still tile it
    _blocks_tile(nl, n, start, lengths, full, cap)
    if width == 1:  # contiguous segments: the kept entries fill the capacity exactly
        assert np.sum(kept) == cap


@pytest.mark.parametrize("width", WIDTHS, ids=lambda w: f"W{w}")
def test_allocation_beyond_int32_stays_in_bounds(width):
    """A diverged state can need more list entries than an int32 holds (the 4 M dam break's explosion
    piled 396,000 particles into the box's corners with up to 142,000 neighbours each; the int32
    total wrapped negative and the fill wrote below the array, CUDA error 700).  The slice
    allocation counts in 64 bits: the total is exact, every start and end stays in [0, capacity],
    and the capacity the solver would grow to stays below 2^31."""
    n = max(4 * width + 3, 64)
    nl = NeighbourLists(DEVICE, n, 92, slice_width=width)
    counts = np.full(n, 50_000_000, dtype=np.int32)  # 50 M neighbours each: 2^31 passed after 43 particles
    counts[::7] = 3
    nl.counts.assign(counts)
    nl._allocate(n)
    wp.synchronize_device(DEVICE)
    expect = sum(width * int(counts[s:s + width].max()) for s in range(0, n, width))
    assert expect > 2**31
    assert int(nl.total.numpy()[0]) == expect
    start, end = nl.start.numpy()[:n].astype(np.int64), nl.end.numpy()[:n].astype(np.int64)
    cap = nl.pair_capacity
    assert np.all((0 <= start) & (start <= end) & (end <= cap + width)) and np.all(start <= cap)
    assert np.all((end - start) % width == 0)
    # every entry a consumer loop visits (start + W q < end) is inside the array
    assert np.all((end == start) | (end - width < cap))
    assert nl.capped_pairs(int(1.25 * expect), n) < 2**31



@pytest.mark.parametrize("cell", [1.0, 0.5, 0.34])
@pytest.mark.parametrize("box", ["wide", "tight"])
@pytest.mark.parametrize("dim", [2, 3])
def test_dense_cells_find_every_neighbour(dim, box, cell):
    """The dense grid's rows (neighbors.DenseCells, cells_pass_kernel) find the brute-force lists, for
    mixed sizes and cells of 1, 1/2 and 1/3 h_max: in a box 20 m wide around a 1 m block (too many
    cells: DenseCells coarsens them) and in a box that fits the block, with particles on and a
    little outside its walls (clamped into the edge cells).  And in fewer candidates than the
    hash grid's 27 cells once the cells are finer than h_max."""
    from warp_asph.neighbors import DenseCells

    model, solver, st, rng = _random_state(dim, 700, seed=40 + dim)
    n = st.n
    x = st.numpy("x").astype(np.float64)
    if box == "tight":
        lo, hi = np.zeros(3), np.where(np.arange(3) < dim, 1.0, 0.0)
        # a few particles on the walls and up to 1 mm outside (the walls' clamp allows a margin)
        k = rng.choice(n, 40, replace=False)
        axis = rng.integers(0, dim, size=40)
        x[k, axis] = np.where(rng.random(40) < 0.5, -1e-3 * rng.random(40), 1.0 + 1e-3 * rng.random(40))
        xa = st.x.numpy()
        xa[:n] = x
        st.x.assign(xa)
    else:
        lo, hi = np.full(3, -10.0), np.where(np.arange(3) < dim, 10.0, 0.0)
    h_max = float(model.params.h_max)
    solver.grid.build(st.x[:n], h_max)  # Warp's hash grid, cells of h_max: the reference
    solver.nl.build(solver.grid, st.x, st.h, n, h_max, True)
    hash_cpn = solver.nl.candidates_per_neighbour(n)
    dense = DenseCells(DEVICE, lo, hi, dim)
    dense.build(st.x, n, st.capacity, cell * h_max)
    if box == "wide" and dim == 3:
        assert dense.cell > cell * h_max  # coarsened (the 2-D box's cells fit)
    nl = solver.nl
    nl.build(dense, st.x, st.h, n, h_max, True)
    cpn = nl.candidates_per_neighbour(n)
    print(f"{dim}-D {box} box, cell {dense.cell / h_max:.2f} h_max: {cpn:.2f} candidates per neighbour (hash grid {hash_cpn:.2f})")
    start, end, positions, counts = _layout(nl, n)
    index = nl.index.numpy()
    lists = [set(index[p].tolist()) for p in positions]
    h = st.numpy("h").astype(np.float64)
    r = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    hij = 0.5 * (h[:, None] + h[None, :])
    sure = np.abs(r - hij) > 1e-5 * hij
    for i in range(n):
        expect = set(np.nonzero((r[i] < hij[i]) & sure[i])[0].tolist())
        assert expect <= lists[i] <= expect | set(np.nonzero(~sure[i])[0].tolist()), f"particle {i}"
        assert len(lists[i]) == counts[i]
    if box == "tight" and cell < 1.0:
        assert cpn < 0.8 * hash_cpn


@pytest.mark.parametrize("cells,n,spread", [(1000, 300, "uniform"), (70_000, 5_000, "clustered"), (255, 1, "uniform"), (256, 0, "uniform"), (513, 40, "ends")])
def test_cell_first_is_the_lower_bound_of_every_cell(cells, n, spread):
    """DenseCells.sort's first[c] (the coarse table of every 256th cell, then a search within it)
    equals numpy's searchsorted(keys, c, "left") for every c = 0 .. cells, and the values follow
    their keys, for cell counts below, at and off multiples of the table's stride, with keys
    clustered in a few runs with long empty gaps between, only at the first and last cells, one
    particle and none."""
    from warp_asph.neighbors import DenseCells

    rng = np.random.default_rng(cells + n)
    if spread == "uniform":
        keys = rng.integers(0, cells, size=n)
    elif spread == "clustered":
        centres = rng.integers(0, cells, size=6)
        keys = np.clip(rng.choice(centres, size=n) + rng.integers(-40, 40, size=n), 0, cells - 1)
    else:
        keys = rng.choice([0, cells - 1], size=n)
    dense = DenseCells(DEVICE, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0], 3)
    dense.reserve_arrays(max(n, 1), cells)
    k2 = np.zeros(dense.keys.shape[0], dtype=np.int32)
    k2[:n] = keys
    dense.keys.assign(k2)
    dense.values.assign(np.arange(dense.values.shape[0], dtype=np.int32))
    dense.sort(n, cells)
    got_keys = dense.keys.numpy()[:n]
    got_values = dense.values.numpy()[:n]
    assert np.array_equal(got_keys, np.sort(keys, kind="stable"))
    assert np.array_equal(keys[got_values], got_keys)
    expect = np.searchsorted(got_keys, np.arange(cells + 1), side="left")
    assert np.array_equal(dense.first.numpy()[: cells + 1], expect)


def test_large_box_takes_the_level_hash_grids():
    """A 3-D domain box 20 m a side around 1 m of fluid: the level cells of the finest supports would
    exceed DenseCells' limit, so the build takes the level hash grids (whose cost follows the
    particles, not the box) and lists the same pairs."""
    model, solver, st, rng = _random_state(3, 700, seed=23)
    h_all = st.numpy("h")
    model.set_h_max(float(h_all.max()), float(h_all.min()))
    solver.neighbours(st)
    assert solver.levels.n_levels >= 3 and solver.levels.dense and not solver.levels.use_dense
    def pairs(nl, n):
        index = nl.index.numpy()
        return [set(index[p].tolist()) for p in _layout(nl, n)[2]]

    lists = pairs(_lists(model, solver, st, 1), st.n)
    small, s2, st2, _ = _random_state(3, 700, seed=23, box=1.5)
    small.set_h_max(float(h_all.max()), float(h_all.min()))
    s2.neighbours(st2)
    assert s2.levels.use_dense
    assert lists == pairs(_lists(small, s2, st2, 1), st2.n)


def test_adaptive_1to1000_build_tests_at_most_3_candidates_per_neighbour(root):
    """Issue 4: at ratio 1:1000 fine particles beside coarse ones scan at most 3 candidates per
    neighbour found.  The 3-D example at 1:1000 (h_max / h_min 1.83 at its start) builds from the
    size levels' cells (factor 1.414, cells 0.34 of each level's support): 2.70 measured on the
    CPU, against 11.5 from one hash grid of cell h_max and 3.9 from levels of factor 2 with cells
    of a whole support.  The count is the build's own (neighbors.NeighbourLists.totals), the same
    on any device."""
    from warp_asph import Simulation, load_scene

    sim = Simulation(load_scene(root / "examples" / "dam_break_3d_adaptive.toml"), device=DEVICE)
    solver, st = sim.solver, sim.state
    solver.neighbours(st)
    assert solver.levels.n_levels >= 2 and solver.levels.use_dense
    cpn = solver.nl.candidates_per_neighbour(st.n)
    print(f"3-D 1:1000 example: {st.n} particles, {solver.levels.n_levels} levels, {cpn:.2f} candidates per neighbour")
    assert cpn <= 3.0

