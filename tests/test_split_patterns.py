"""Optimised split patterns (assets/split_patterns.json, scripts/make_split_patterns.py).

Error measure (warp_asph/adaptivity/patterns.py): RMS *relative* density error of the
parent's lattice neighbours (E_neighbour) and of the children (E_child) right after a
split, parent of volume 1 at the origin of a unit lattice; 0.01 = 1 %.

Bounds.  What the generator reaches (seed 0, 12 restarts, 1000 Adam steps), max over
n = 2..32:

    d = 2: neighbour 1.35 % (n = 32), child 4.96 % (n = 6)
    d = 3: neighbour 0.71 % (n = 2),  child 3.74 % (n = 2)

The bounds below sit ~15-20 % above those maxima: they are a regression guard on the
shipped table, not a physics target.  For scale: the IISPH solve stops at 0.1 % average
density error and a resting liquid typically carries ~1 % density noise.  The neighbour
error (what the rest of the liquid feels) is at or below that noise level -- 0.2-1.4 %,
1.1-2.6x below the naive ring/shell/lattice (for n = 3 the neighbour term alone is a bit
worse than the naive triangle, the total E is better).  The child error is larger (2.6-5 %
in 2-D, 0.4-3.7 % in 3-D) and has a floor: a child sums its small siblings with h_s but
its big neighbours with h_sj = (h_s + h_o)/2, and that mixed sum is not a partition of
unity, so no placement makes it exact; the optimiser brings it down from 3-27 % (naive)
and the pressure solve must absorb the rest in the first steps after a split.
"""

from __future__ import annotations

import numpy as np
import pytest

from warp_asph.adaptivity.patterns import (
    ETA,
    EnergyModel,
    load_split_patterns,
    naive_pattern,
    pattern_energy,
    total_from_rms,
)

NMAX = 32
NEIGHBOUR_BOUND = {2: 0.016, 3: 0.0085}  # RMS relative density error of the neighbours
CHILD_BOUND = {2: 0.058, 3: 0.044}  # RMS relative density error of the children
MIN_SEP = 0.45  # min child-child distance, in child spacings (V_o/n)^(1/d); the generator enforces 0.5


@pytest.fixture(scope="module")
def tables():
    return load_split_patterns()


def test_table_layout(tables):
    assert set(tables) == {2, 3}
    for d, t in tables.items():
        assert t.nmax == NMAX
        assert t.offsets.dtype == np.float32 and t.offsets.ndim == 2 and t.offsets.shape[1] == 3
        assert t.start.dtype == np.int32 and t.start.shape == (NMAX + 2,)
        assert t.offsets.shape[0] == t.start[NMAX + 1] == sum(range(2, NMAX + 1))
        for n in range(2, NMAX + 1):
            assert t.start[n + 1] - t.start[n] == n
            assert t.pattern(n).shape == (n, 3)
        if d == 2:
            assert np.all(t.offsets[:, 2] == 0.0)


@pytest.mark.parametrize("d", [2, 3])
def test_patterns_beat_naive_and_bounds(tables, d):
    t = tables[d]
    for n in range(2, NMAX + 1):
        p = t.pattern(n)
        nb, ch = pattern_energy(d, p)
        nnb, nch = pattern_energy(d, naive_pattern(d, n))
        e, e_naive = total_from_rms(d, n, nb, ch), total_from_rms(d, n, nnb, nch)
        assert e < e_naive, (d, n, e, e_naive)
        assert nb < NEIGHBOUR_BOUND[d], (d, n, nb)
        assert ch < CHILD_BOUND[d], (d, n, ch)
        # the errors recorded in the file are those of the stored pattern
        rec = t.errors[str(n)]
        assert nb == pytest.approx(rec["neighbour_rms"], rel=1e-3, abs=1e-6)
        assert ch == pytest.approx(rec["child_rms"], rel=1e-3, abs=1e-6)


@pytest.mark.parametrize("d", [2, 3])
def test_centre_of_mass_and_distinct(tables, d):
    t = tables[d]
    for n in range(2, NMAX + 1):
        p = t.pattern(n).astype(np.float64)
        assert np.abs(p.mean(axis=0)).max() < 1e-5, (d, n)
        dist = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1) + np.eye(n) * 1e9
        child_spacing = n ** (-1.0 / d) / ETA[d]  # in units of h_o
        assert dist.min() > MIN_SEP * child_spacing, (d, n, dist.min() / child_spacing)


@pytest.mark.parametrize("d", [2, 3])
def test_energy_definition(d):
    # an "unsplit" parent (one child at the origin) reproduces every density exactly
    nb, ch = pattern_energy(d, np.zeros((1, 3)))
    assert nb < 1e-12 and ch < 1e-12
    # the analytic gradient used by the generator matches finite differences
    rng = np.random.default_rng(1)
    n = 5
    m = EnergyModel(d, n, 2.0 * ETA[d])
    X = rng.uniform(-0.4, 0.4, size=(1, n, d))
    _, _, g = m(X)
    eps = 1e-6
    num = np.zeros_like(X)
    for idx in np.ndindex(X.shape):
        xp, xm = X.copy(), X.copy()
        xp[idx] += eps
        xm[idx] -= eps
        num[idx] = (sum(m(xp, grad=False)) - sum(m(xm, grad=False)))[0] / (2 * eps)
    assert np.allclose(g, num, rtol=1e-5, atol=1e-7 * np.abs(g).max())


def test_packaged_copy_matches_assets():
    """assets/ holds the table the script writes; warp_asph/data/ the copy a wheel installs."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    assert (root / "assets" / "split_patterns.json").read_bytes() == (root / "warp_asph" / "data" / "split_patterns.json").read_bytes()
