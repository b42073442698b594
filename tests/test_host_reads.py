"""The host step's reads (session 16): what an adaptive step reads back from the device, and the
batched eager pressure solve, against the loops they replace.

An adaptive step read 5.4 values per step on the 2-D adaptive example before (the step length, the
pair count of two list builds, the children asked for, the stage's summary, the solve's
statistics); now the stage's summary carries the statistics and the step length, the stage's first
list build runs unchecked within its headroom, and the splits need no read before them.  On CUDA
the eager pressure loop reads its flag once per SOLVE_BATCH sweeps instead of before every sweep.
None of it may change a result: the trajectories must be the same to the bit.
"""

from pathlib import Path

import numpy as np
import warp as wp

from conftest import DEVICE
from conftest import fingerprint as _fingerprint
from warp_asph import Simulation, load_scene
from warp_asph.scene import parse_scene

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def _geyser(ratio: float = 100.0) -> dict:
    """The stability map's geyser at spacing 0.02 m (benchmarks/stability_map.py): splits from the depth and merges."""
    return {
        "simulation": {"dimension": 2, "domain_min": [0.0, 0.0], "domain_max": [1.0, 1.2], "gravity": [0.0, -9.81]},
        "fluid": {"spacing": 0.02, "viscosity": 0.01,
                  "block": [{"min": [0.4, 0.0], "max": [0.6, 0.4], "velocity": [0.0, 3.0]}, {"min": [0.0, 0.0], "max": [1.0, 0.4]}]},
        "solver": {"tolerance": 0.001, "max_iterations": 100, "cfl": 0.4, "dt_max": 0.1, "velocity_floor": 1.98},
        "adaptivity": {"enabled": True, "ratio": ratio},
    }  # fmt: skip


def test_adaptive_step_reads_the_device_at_most_twice(monkeypatch):
    """At most one summary read and one list-size read per adaptive step (the second only in steps
    whose operations changed the particles)."""
    sim = Simulation(load_scene(EXAMPLES / "dam_break_2d_adaptive.toml"), device=DEVICE)
    sim.advance(0.02)
    reads = [0]
    numpy = wp.array.numpy

    def counted(self):
        reads[0] += 1
        return numpy(self)

    monkeypatch.setattr(wp.array, "numpy", counted)
    changed = 0
    solve_reads = 0  # CUDA: the eager solve's flag, once per batch of sweeps
    steps = 20
    batch = sim.solver.solve_batch
    for _ in range(steps):
        st = sim.step()
        changed += bool(st.splits or st.merges or st.redistributions)
        if batch > 1 and not sim.solver.solve_graph:
            # the eager loop on CUDA; the replayed graph (the default there) reads nothing
            solve_reads += -(-st.iterations // batch)
    monkeypatch.setattr(wp.array, "numpy", numpy)
    print(f"{reads[0] / steps:.2f} reads per step, {changed} of {steps} steps with operations, {solve_reads} solve flag reads")
    assert reads[0] <= steps + changed + solve_reads


def test_batched_eager_solve_gives_the_same_trajectory():
    """Sweeps in batches of 4 with one flag read after each (the CUDA host step's loop, run here on
    the CPU), against wp.capture_while's read before every sweep: the idle sweeps after the solve
    has ended change nothing, so the adaptive geyser (splits, merges, redistributions) comes out
    the same to the bit, step count and iterations included."""
    runs = []
    for batch in (1, 4):
        sim = Simulation(parse_scene(_geyser()), device=DEVICE)
        sim.solver.solve_batch = batch
        sim.solver.host_solve_graph = False  # the eager loop (CUDA's default is the replayed graph)
        if wp.get_device(DEVICE).is_cuda:
            # on the GPU the error sums are float atomics in no fixed order, so runs differ in
            # the last bits from the first step: a few steps, compared within a tolerance
            its = [sim.step().iterations for _ in range(8)]
            runs.append((sim.particles()["position"], its, sim.particle_count))
            continue
        its = [st.iterations for st in sim.advance(0.25)]
        runs.append((_fingerprint(sim), its, sim.particle_count))
    if wp.get_device(DEVICE).is_cuda:
        assert runs[0][2] == runs[1][2]
        assert max(abs(a - b) for a, b in zip(runs[0][1], runs[1][1])) <= 1, (runs[0][1], runs[1][1])
        # the splits' children take slots and ids in atomic order: compare the particles as sets,
        # each one's nearest counterpart in the other run (H200, session 16: indices differed by
        # 0.23 m after a split, the same particles in other slots)
        a, b = runs[0][0].astype(np.float64), runs[1][0].astype(np.float64)
        d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
        assert d.min(axis=1).max() < 1e-4 and d.min(axis=0).max() < 1e-4
        return
    assert runs[0][1] == runs[1][1]
    assert runs[0] == runs[1]


def test_solve_over_the_capacity_gives_the_same_trajectory():
    """The replayed solve graph's launches (Solver.solve_graph: every sweep kernel over the capacity,
    stopping at the device-side count; the loop as wp.capture_while) against the eager solve, on
    the adaptive geyser, whose particle count changes between steps while the capacity holds free
    slots.  CPU: the launches without the capture, the same to the bit.  CUDA: the graph itself,
    captured once per change of its arrays and replayed, within the GPU's summation-order tolerance."""
    cuda = wp.get_device(DEVICE).is_cuda
    runs = []
    for over in (False, True):
        sim = Simulation(parse_scene(_geyser()), device=DEVICE)
        if cuda:
            sim.solver.host_solve_graph = over
        else:
            sim.solver.solve_over_capacity = over
        counts, its = [], []
        for _ in range(8 if cuda else 40):
            its.append(sim.step().iterations)
            counts.append((sim.state.n, sim.state.capacity))
        runs.append((sim.particles()["position"] if cuda else _fingerprint(sim), its, counts, sim.solver.solve_graph_captures))
    (a, its_a, counts_a, _), (b, its_b, counts_b, captures) = runs
    # the count changed between steps, with free slots past it the whole time
    assert len({n for n, _ in counts_b}) > 1 and all(c > n for n, c in counts_b), counts_b
    if cuda:
        assert 1 <= captures < len(its_b) // 2, captures
        assert counts_a[-1][0] == counts_b[-1][0]
        assert max(abs(x - y) for x, y in zip(its_a, its_b)) <= 1, (its_a, its_b)
        a, b = a.astype(np.float64), b.astype(np.float64)
        d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1))
        assert d.min(axis=1).max() < 1e-4 and d.min(axis=0).max() < 1e-4
        return
    assert captures == 0
    assert (a, its_a, counts_a) == (b, its_b, counts_b)


def test_solve_graph_solves_as_the_eager_solve_from_one_state():
    """One pressure solve from the same state, twice: the eager solve, and the solve as the
    replayed graph launches it (CUDA: the graph, captured here; CPU: its launches over the
    capacity without the capture).  A state after splits and merges, with free slots past the
    count.  CPU: the same to the bit; CUDA: within the float atomics' summation order."""
    cuda = wp.get_device(DEVICE).is_cuda
    sim = Simulation(parse_scene(_geyser()), device=DEVICE)
    for _ in range(12):
        sim.step()
    solver, st = sim.solver, sim.state
    assert st.capacity > st.n
    solver._fit_dt_on_device(st, float("inf"))
    if not solver.grid_valid:
        solver.neighbours(st)
    solver._predict(st)
    names = ("p", "pw", "xp", "ap4", "p_prev", "p_best")
    start = {k: getattr(st, k).numpy().copy() for k in names}
    out = []
    for graph in (False, True):
        for k in names:
            getattr(st, k).assign(start[k])
        if cuda:
            solver.host_solve_graph = graph
        else:
            solver.solve_over_capacity = graph
        solver.pressure_solve(st)
        out.append((st.p.numpy()[: st.n].astype(np.float64), int(solver.it.numpy()[0]), float(solver.err_avg.numpy()[0])))
    solver.host_solve_graph = solver.solve_over_capacity = False
    (pa, ita, ea), (pb, itb, eb) = out
    print(f"eager: {ita} sweeps, error {ea:.3e}; graph: {itb} sweeps, error {eb:.3e}; p max {pa.max():.1f} Pa")
    assert pa.max() > 100.0
    if cuda:
        assert solver.solve_graph_captures == 1
        assert abs(ita - itb) <= 1 and abs(ea - eb) <= 0.05 * max(ea, eb)
        assert np.abs(pa - pb).max() <= 2e-3 * pa.max()
        return
    assert ita == itb and ea == eb and np.array_equal(pa, pb)


def test_refused_splits_are_retried_after_the_capacity_grows():
    """SPEC 8: running out of capacity must never drop a split.  With no free slot at all the stage
    reads the children asked for and grows first (nothing is refused); with fewer free slots than a
    step asks for, but more than SPLIT_HEADROOM, the excess splits are refused and counted, the
    capacity grows after the stage, and the same particles split in the next stage."""
    from warp_asph.adaptivity import controller
    from warp_asph.adaptivity import operations as ops

    sim = Simulation(parse_scene(_geyser()), device=DEVICE)
    ad = sim.solver.adaptivity
    st = sim.state
    n0 = st.n
    # every particle 3 x its optimal mass: each asks for 3 children (2 new particles), 2 n in all
    m_opt = ad.m_base * (ad.params.alpha + (1.0 - ad.params.alpha) * np.minimum(st.numpy("phi"), ad.phi_max) / ad.phi_max)
    m = st.m.numpy()
    m[:n0] = 3.0 * m_opt
    st.m.assign(m)
    st.split_wait.assign(np.full(st.capacity, 10, dtype=np.int32))
    st.cls.assign(np.full(st.capacity, ops.CLASS_L, dtype=np.int32))  # the age carries over
    st.beta.zero_()
    assert st.capacity >= n0 * (1 + controller.SPLIT_HEADROOM)
    sim.solver.neighbours(st)
    c1 = ad.distribute(sim.solver, st)
    mass1 = float(np.sum(st.numpy("m").astype(np.float64)))
    assert ad.refused_splits > 0, "the capacity held every child: the test does not refuse any"
    assert c1.splits > 0 and c1.splits + ad.refused_splits == n0
    assert st.n == n0 + 2 * c1.splits
    assert st.capacity >= st.n + 2 * ad.refused_splits  # grown for the refused ones
    refused = ad.refused_splits
    st.split_wait.assign(np.full(st.capacity, 10, dtype=np.int32))
    c2 = ad.distribute(sim.solver, st)
    assert ad.refused_splits == refused  # none refused the second time
    assert c2.splits >= refused
    assert abs(float(np.sum(st.numpy("m").astype(np.float64))) - mass1) <= 1e-6 * mass1
    assert len(np.unique(st.numpy("id"))) == st.n


def test_operations_over_the_capacity_give_the_same_trajectory(monkeypatch):
    """The adaptivity stage's operations (Adaptivity._operations: classify, split, the merges'
    rounds, the compaction index, the summary) launched over the capacity and bounded by the
    device counts, against launches over n, on the adaptive geyser (splits, merges and
    redistributions, the count changing between steps, free slots past it).  CPU: the launches
    without the capture.  CUDA: the replayed graph (Adaptivity._replay_operations), captured once
    per change of its arrays and replayed, against the eager launches over n; the adaptive runs
    are reproducible on the GPU (session 20), so both compare to the bit."""
    from warp_asph.adaptivity import controller

    cuda = wp.get_device(DEVICE).is_cuda
    runs = []
    for over in (False, True):
        monkeypatch.setattr(controller, "STAGE_GRAPH", over)
        sim = Simulation(parse_scene(_geyser()), device=DEVICE)
        ad = sim.solver.adaptivity
        ad.ops_over_capacity = over
        counts, ops = [], 0
        for _ in range(40):
            st = sim.step()
            ops += st.splits + st.merges + st.redistributions
            counts.append((sim.state.n, sim.state.capacity))
        runs.append((_fingerprint(sim), counts, ops, ad.ops_graph_captures))
    (a, counts_a, ops_a, captures_a), (b, counts_b, ops_b, captures_b) = runs
    assert len({n for n, _ in counts_b}) > 1 and all(c > n for n, c in counts_b), counts_b
    assert ops_b > 20
    assert captures_a == 0
    # CUDA: one capture per capacity (and list reallocation), not one per step
    assert (1 <= captures_b <= 6) if cuda else captures_b == 0, captures_b
    assert (a, counts_a, ops_a) == (b, counts_b, ops_b)
