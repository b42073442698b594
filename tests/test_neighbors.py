"""CSR neighbour lists (neighbors.py) against brute force, for mixed sizes (SPEC 1: h_ij = (h_i + h_j) / 2)."""

from conftest import DEVICE
import numpy as np
import pytest

from test_pressure_forces import _random_state


@pytest.mark.parametrize("levels", [False, True], ids=["one-grid", "level-grids"])
@pytest.mark.parametrize("dim", [2, 3])
def test_lists_equal_brute_force_and_are_symmetric(dim, levels):
    model, solver, st, rng = _random_state(dim, 700, seed=20 + dim)
    n = st.n
    h_all = st.numpy("h")
    if levels:  # sizes over 1:100 in mass: several factor-2 levels of h
        model.set_h_max(float(h_all.max()), float(h_all.min()))
        solver.neighbours(st)
        assert solver.levels.n_levels >= 3
    cpn = solver.nl.candidates_per_neighbour(n)
    print(f"{dim}-D, {'level grids' if levels else 'one grid'}: {cpn:.2f} candidates per neighbour")
    x = st.numpy("x").astype(np.float64)
    h = st.numpy("h").astype(np.float64)
    start = solver.nl.start.numpy()[:n]
    end = solver.nl.end.numpy()[:n]
    index = solver.nl.index.numpy()
    lists = [set(index[start[i] : end[i]].tolist()) for i in range(n)]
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
        assert len(lists[i]) == end[i] - start[i]  # no duplicates
    for i in range(n):
        for j in lists[i]:
            assert i in lists[j] or j in set(np.nonzero(~sure[i])[0].tolist())
    assert int(solver.nl.overflow.numpy()[0]) == 0
    # mixed sizes: the list lengths spread widely (masses over 1:100)
    lengths = end - start
    # segments tile [0, total) without overlap
    order = np.argsort(start)
    assert start[order[0]] == 0 and np.all(start[order[1:]] == end[order[:-1]])
    assert lengths.max() > 3 * lengths.min()


def test_overflowing_lists_are_cut_in_bounds_and_counted():
    """The captured device loop cannot grow the pair capacity mid-step: a fill past it is cut and counted
    (the solver reads the count once per advance and grows).  The cut lists must stay inside the array:
    unclamped segments sent every later loop past its end (a diverged run crashed on the CPU)."""
    model, solver, st, rng = _random_state(3, 700, seed=5)
    n = st.n
    solver.neighbours(st)
    full = int(solver.nl.total.numpy()[0])
    lengths = solver.nl.end.numpy()[:n] - solver.nl.start.numpy()[:n]
    solver.nl.reserve(solver.nl.capacity, 1)  # no growth: reserve only enlarges
    cap = full // 2
    solver.nl.pair_capacity = cap  # pretend the array holds half the pairs (its real size is larger)
    solver.nl.overflow.zero_()
    solver.nl.build(solver.grid, st.x, st.h, n, model.params.h_max, check=False)
    start, end = solver.nl.start.numpy()[:n], solver.nl.end.numpy()[:n]
    assert np.all((0 <= start) & (start <= end) & (end <= cap))
    assert int(solver.nl.overflow.numpy()[0]) == full - int(np.sum(end - start)) > 0
    assert np.sum(end - start) == cap and np.all(end - start <= lengths)
