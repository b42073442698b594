"""CSR neighbour lists (neighbors.py) against brute force, for mixed sizes (SPEC 1: h_ij = (h_i + h_j) / 2)."""

from conftest import DEVICE
import numpy as np
import pytest

from test_pressure_forces import _random_state


@pytest.mark.parametrize("dim", [2, 3])
def test_lists_equal_brute_force_and_are_symmetric(dim):
    model, solver, st, rng = _random_state(dim, 700, seed=20 + dim)
    n = st.n
    x = st.numpy("x").astype(np.float64)
    h = st.numpy("h").astype(np.float64)
    start = solver.nl.start.numpy()[: n + 1]
    index = solver.nl.index.numpy()
    lists = [set(index[start[i] : start[i + 1]].tolist()) for i in range(n)]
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
        assert len(lists[i]) == start[i + 1] - start[i]  # no duplicates
    for i in range(n):
        for j in lists[i]:
            assert i in lists[j] or j in set(np.nonzero(~sure[i])[0].tolist())
    assert int(solver.nl.overflow.numpy()[0]) == 0
    # mixed sizes: the list lengths spread widely (masses over 1:100)
    lengths = np.diff(start)
    assert lengths.max() > 3 * lengths.min()
