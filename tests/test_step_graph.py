"""The adaptive step over the capacity (Solver.step_graph, WARP_ASPH_STEP_GRAPH=1): every
per-particle launch of the step over the capacity and bounded by the device-side count, so that on
CUDA the step up to the stage's summary read is one captured graph and the rebuild after it a
second (Solver._graph_step, Adaptivity.after_read).

Such launches must not change a result: on the CPU the graphs are captured and replayed as Warp's
CPU graphs, and the trajectory must be the same to the bit as the step launched over n; on CUDA the
graphs themselves, within the GPU's summation-order tolerance.  Either way each graph is captured
once per change of what it holds (Solver.graph_key) and replayed in the other steps.  The list
build's pieces are checked on their own: slots past the count hold stale particles that no list may
find, and the anchored size levels (Solver.size_range) find the same neighbours as the levels of
the actual size range.
"""


import numpy as np
import pytest
import warp as wp

from conftest import DEVICE
from conftest import fingerprint as _fingerprint
from warp_asph import Simulation
from warp_asph.neighbors import LEVEL_FACTOR, LevelGrids, NeighbourLists
from warp_asph.scene import parse_scene


def _geyser(dim: int = 2, ratio: float = 100.0) -> dict:
    """A jet out of a pool (the stability map's geyser): splits from the depth, merges, and a
    particle count that changes in most steps while the capacity keeps free slots."""
    if dim == 2:
        sim = {"dimension": 2, "domain_min": [0.0, 0.0], "domain_max": [1.0, 1.2], "gravity": [0.0, -9.81]}
        blocks = [{"min": [0.4, 0.0], "max": [0.6, 0.4], "velocity": [0.0, 3.0]}, {"min": [0.0, 0.0], "max": [1.0, 0.4]}]
        spacing = 0.02
    else:
        sim = {"dimension": 3, "domain_min": [0.0, 0.0, 0.0], "domain_max": [0.5, 0.6, 0.3], "gravity": [0.0, -9.81, 0.0]}
        blocks = [{"min": [0.2, 0.0, 0.1], "max": [0.3, 0.2, 0.2], "velocity": [0.0, 2.5, 0.0]}, {"min": [0.0, 0.0, 0.0], "max": [0.5, 0.2, 0.3]}]
        spacing = 0.025
    return {
        "simulation": sim,
        "fluid": {"spacing": spacing, "viscosity": 0.01, "block": blocks},
        "solver": {"tolerance": 0.001, "max_iterations": 100, "cfl": 0.4, "dt_max": 0.1, "velocity_floor": 1.98},
        "adaptivity": {"enabled": True, "ratio": ratio},
    }


def _run(scene: dict, over: bool, steps: int):
    sim = Simulation(parse_scene(scene), device=DEVICE)
    sv = sim.solver
    sv.anchor_levels = True  # both runs: the graphs' levels (the order of the lists' candidates)
    # on the CPU the graphs are Warp's CPU graphs: a graph key that missed what changed, or host
    # state that only its capture set, would show as another trajectory
    sv.step_graph = over
    used = 0
    counts, its, ops = [], [], [0, 0, 0]
    for _ in range(steps):
        used += int(sv.step_graph_ok(sim.state))
        st = sim.step()
        its.append(st.iterations)
        ops = [ops[0] + st.splits, ops[1] + st.merges, ops[2] + st.redistributions]
        counts.append((sim.state.n, sim.state.capacity))
    return sim, used, counts, its, ops


@pytest.mark.parametrize("dim", [2, 3])
def test_step_over_the_capacity_gives_the_same_trajectory(dim):
    """The geyser stepped over the capacity against the step over n: splits, merges and
    redistributions in the run, the count changing under free slots, and (CPU) the same particles
    to the bit, every step after the first (which builds its lists on the host) over the capacity."""
    cuda = wp.get_device(DEVICE).is_cuda
    # on the GPU the error sums are float atomics in no fixed order and the splits' children take
    # slots in atomic order: a few steps, compared as sets within a tolerance (test_host_reads.py)
    steps = 8 if cuda else (12 if dim == 3 else 30)
    (sim_a, used_a, counts_a, its_a, ops_a), (sim_b, used_b, counts_b, its_b, ops_b) = (_run(_geyser(dim), over, steps) for over in (False, True))
    assert used_a == 0 and used_b >= steps - 2, (used_a, used_b)
    assert sim_b.solver.step_graph  # no capture failed (Solver.run_graph turns the graphs off then)
    assert len({n for n, _ in counts_b}) > 1 and all(c > n for n, c in counts_b), counts_b
    assert ops_b[0] > 0 and ops_b[1] + ops_b[2] > 0, ops_b
    if cuda:
        captures = sim_b.solver.step_graph_captures
        # captured once per variant and change of what it holds (step_graph_captures), replayed
        # in the other steps
        assert 1 <= captures <= used_b, (captures, used_b)
        assert counts_a[-1][0] == counts_b[-1][0]
        assert max(abs(x - y) for x, y in zip(its_a, its_b)) <= 1, (its_a, its_b)
        a, b = sim_a.particles()["position"].astype(np.float64), sim_b.particles()["position"].astype(np.float64)
        d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
        assert d.min(axis=1).max() < 1e-4 and d.min(axis=0).max() < 1e-4
        return
    captures = sim_b.solver.step_graph_captures
    assert 1 <= captures <= used_b // 2, (captures, used_b)
    assert (counts_a, its_a, ops_a) == (counts_b, its_b, ops_b)
    assert _fingerprint(sim_a) == _fingerprint(sim_b)


def test_step_graphs_after_eager_steps_give_the_same_trajectory():
    """Eager steps between the graphs' steps (a step whose stage must grow the capacity first, or
    whose lists came from a cut build, runs eagerly): the graphs replayed after them must not take
    what the eager steps left on the host (the list build's launch size) for their own.  CPU: the
    geyser with steps 12-13 and 20 eager, against every step eager, to the bit."""
    if wp.get_device(DEVICE).is_cuda:
        pytest.skip("the CPU graphs' bitwise check (CUDA: test_step_over_the_capacity_gives_the_same_trajectory)")
    runs = []
    for mixed in (False, True):
        sim = Simulation(parse_scene(_geyser(2)), device=DEVICE)
        sv = sim.solver
        sv.anchor_levels = True
        counts = []
        for k in range(30):
            sv.step_graph = mixed and k not in (12, 13, 20)
            sim.step()
            counts.append(sim.state.n)
        assert sv.step_graph == mixed  # no capture failed (k = 29 is a graph step)
        runs.append((counts, _fingerprint(sim), sv.step_graph_captures))
    (counts_a, fp_a, _), (counts_b, fp_b, captures) = runs
    assert len(set(counts_b[12:22])) > 1, counts_b  # the count changed around the eager steps
    assert captures >= 1
    assert (counts_a, fp_a) == (counts_b, fp_b)


def _random_particles(n: int, cap: int, dim: int, rng):
    """n particles of sizes over a factor 8 in h in the unit box, and cap - n stale slots past them
    (positions among the particles, sizes of the coarsest): a list that found one would be wrong."""
    x = np.zeros((cap, 3), dtype=np.float32)
    x[:, :dim] = rng.random((cap, dim))
    h = np.exp(rng.uniform(np.log(0.02), np.log(0.16), cap)).astype(np.float32)
    h[n:] = 0.16
    return x, h


def _lists(nl, n: int) -> list:
    start, end, index = nl.start.numpy(), nl.end.numpy(), nl.index.numpy()
    return [sorted(index[start[i]:end[i]:nl.slice].tolist()) for i in range(n)]


@pytest.mark.parametrize("dim", [2, 3])
def test_level_cells_over_the_capacity_find_only_the_counted_particles(dim):
    """The level cells and the lists built over the capacity with the count on the device (slots
    past it sort after every cell, level_key_kernel; every kernel stops at the count) give the lists
    of the build over n, with stale particles in the slots past the count."""
    rng = np.random.default_rng(7 + dim)
    n, cap = 700, 1000
    x, h = _random_particles(n, cap, dim, rng)
    xs, hs = wp.array(x, dtype=wp.vec3, device=DEVICE), wp.array(h, dtype=float, device=DEVICE)
    lo, hi = [0.0] * 3, [1.0] * dim + [0.0] * (3 - dim)
    count = wp.array([n], dtype=wp.int32, device=DEVICE)
    out = []
    for span, cnt in ((n, None), (cap, count)):
        lv = LevelGrids(DEVICE, (32, 32, 32 if dim == 3 else 1), lo, hi, dim)
        nl = NeighbourLists(DEVICE, cap, 64)
        lv.build(xs, hs, span, float(h[:n].min()), float(h[:n].max()), count=cnt)
        assert lv.use_dense
        nl.build(None, xs, hs, span, float(h[:n].max()), True, levels=lv, count=cnt)
        out.append(_lists(nl, n))
    assert out[0] == out[1]
    # and they are the pairs within h_ij = (h_i + h_j) / 2 among the n particles
    d = np.linalg.norm(x[:n, None, :dim] - x[None, :n, :dim], axis=-1)
    brute = [sorted(np.nonzero(d[i] < 0.5 * (h[i] + h[:n]))[0].tolist()) for i in range(n)]
    mismatch = sum(a != b for a, b in zip(out[1], brute))
    assert mismatch <= 2, mismatch  # a pair at the support's float32 edge at most


def test_anchored_size_levels_find_the_same_neighbours():
    """The anchored size range (Solver.size_range: h_fine f^k below the finest support and above the
    coarsest) builds other levels than the actual range, and the same lists, as sets."""
    rng = np.random.default_rng(3)
    dim, n = 3, 900
    x, h = _random_particles(n, n, dim, rng)
    xs, hs = wp.array(x, dtype=wp.vec3, device=DEVICE), wp.array(h, dtype=float, device=DEVICE)
    f = LEVEL_FACTOR
    h_ref = 0.013  # the lattice's base, off every level boundary of the actual range
    lo_k = np.floor(np.log(h.min() / h_ref) / np.log(f))
    hi_k = np.ceil(np.log(h.max() / h_ref) / np.log(f))
    ranges = [(float(h.min()), float(h.max())), (h_ref * f**lo_k, h_ref * f**hi_k)]
    assert ranges[1][0] < ranges[0][0] and ranges[1][1] > ranges[0][1]
    out, levels = [], []
    for h_min, h_max in ranges:
        lv = LevelGrids(DEVICE, (32, 32, 32), [0.0] * 3, [1.0] * 3, dim)
        nl = NeighbourLists(DEVICE, n, 64)
        lv.build(xs, hs, n, h_min, h_max)
        nl.build(None, xs, hs, n, h_max, True, levels=lv)
        out.append(_lists(nl, n))
        levels.append(lv._cells_key)
    assert levels[0] != levels[1]
    assert out[0] == out[1]
