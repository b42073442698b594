"""Adaptive initial sampling (warp_asph/adaptivity/sampling.py): numpy only, no Warp launches.

Measured (this file's scenes; r = m / m_opt(phi) with the analytic phi, band = share of
particles with 0.7 <= r <= 1.4; mass error against rho_0 V / S with the analytic volume V;
min dist = min over pairs of |x_i - x_j| / min(s_i, s_j), s = (m S / rho_0)^(1/d); hole =
max over probe points of min_j |p - x_j| / s_j, a perfect lattice gives 0.707 (2-D) /
0.866 (3-D)):

    scene                                   n     uniform  band   mass err  min dist  hole
    2-D dam break, ratio 100, phi_max 0.1   44    3200     1.00   0         0.71      0.74
    2-D dam break, ratio 100, phi_max 0.4   156   3200     0.99   0         0.82      0.74
    3-D block, ratio 1000, phi_max 0.2      50    27000    1.00   0         0.63      0.84
    3-D block, ratio 1000, phi_max 0.6      185   27000    0.99   0         0.63      0.84
    2-D sphere, ratio 100, phi_max 0.1      280   11304    0.94   -0.7 %    0.71      0.74 (*)
    3-D sphere, ratio 100, phi_max 0.15     440   14328    0.93   -2.6 %    0.73      0.79 (*)

(*) probes at least one target spacing inside the sphere's surface; closer to a curved surface
the sub-lattice cells it cuts leave crescent-shaped holes: 0.83 (2-D) / 1.28 (3-D) over all
probes.  Uniform seeding's own mass error for these spheres: -0.05 % / +1.4 %.

The bounds below sit a little outside these numbers: a regression guard.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from warp_asph.adaptivity.sampling import FluidGeometry, adaptive_masses, optimal_mass, seed_adaptive, target_spacing
from warp_asph.kernels import ETA
from warp_asph.scene import parse_scene
from warp_asph.simulation import lattice_density_factor, seed_fluid

KEYS = ("x", "v", "m", "h", "rho", "p", "omega", "id", "beta", "cls", "phi")


def make_scene(dim, dmin, dmax, dx, ratio, blocks=(), spheres=(), obstacles=()):
    return parse_scene(
        {
            "simulation": {"dimension": dim, "domain_min": list(dmin), "domain_max": list(dmax)},
            "fluid": {
                "spacing": dx,
                "block": [{"min": list(a), "max": list(b), **({"velocity": list(v[0])} if v else {})} for a, b, *v in blocks],
                "sphere": [{"center": list(c), "radius": r} for c, r in spheres],
            },
            "obstacle": [{"min": list(a), "max": list(b)} for a, b in obstacles],
            "adaptivity": {"enabled": True, "ratio": ratio},
        }
    )


def dam_break(ratio=100.0):
    return make_scene(2, (0, 0), (1.6, 1.0), 0.01, ratio, blocks=[((0, 0), (0.4, 0.8))])


# ---------------------------------------------------------------------------
# vectorised neighbour checks (sort into a grid, no KD tree)
# ---------------------------------------------------------------------------


def grid_pairs(xa, xb, cell):
    """All (i, j) with xa[i], xb[j] in the same or neighbouring cells of a grid of edge ``cell``."""
    d = xa.shape[1]
    lo = np.minimum(xa.min(0), xb.min(0))
    ka = np.floor((xa - lo) / cell).astype(np.int64)
    kb = np.floor((xb - lo) / cell).astype(np.int64)
    dims = np.maximum(ka.max(0), kb.max(0)) + 3

    def key(k):
        out = np.zeros(len(k), dtype=np.int64)
        for a in range(d):
            out = out * dims[a] + (k[:, a] + 1)
        return out

    kbk = key(kb)
    order = np.argsort(kbk, kind="stable")
    sk = kbk[order]
    I, J = [], []
    for off in itertools.product((-1, 0, 1), repeat=d):
        q = key(ka + np.array(off))
        s, e = np.searchsorted(sk, q, "left"), np.searchsorted(sk, q, "right")
        cnt = e - s
        ii = np.repeat(np.arange(len(xa)), cnt)
        loc = np.arange(len(ii)) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        I.append(ii)
        J.append(order[np.repeat(s, cnt) + loc])
    return np.concatenate(I), np.concatenate(J)


def spacing_of(data, scene):
    d = scene.simulation.dimension
    return (data["m"] * lattice_density_factor(d, ETA[d]) / scene.fluid.rest_density) ** (1.0 / d)


def min_distance_ratio(x, s):
    I, J = grid_pairs(x, x, s.max())
    keep = I < J
    I, J = I[keep], J[keep]
    return float(np.min(np.linalg.norm(x[I] - x[J], axis=1) / np.minimum(s[I], s[J])))


def hole_ratio(probes, x, s):
    """max over probes of min_j |p - x_j| / s_j (particles farther than s_max count as inf)."""
    I, J = grid_pairs(probes, x, s.max())
    r = np.linalg.norm(probes[I] - x[J], axis=1) / s[J]
    out = np.full(len(probes), np.inf)
    np.minimum.at(out, I, r)
    return float(out.max())


def probes_inside(scene, h):
    g = FluidGeometry(scene)
    lo, hi = g.bounding_box()
    axes = [np.arange(lo[k] + h / 2, hi[k], h) for k in range(scene.simulation.dimension)]
    P = np.stack([q.ravel() for q in np.meshgrid(*axes, indexing="ij")], axis=1)
    return P[g.inside(P)]


def mass_ratio(data, scene, phi_max):
    _, m_base, alpha = adaptive_masses(scene)
    return data["m"] / optimal_mass(data["phi"], m_base, alpha, phi_max)


def analytic_mass(scene, volume):
    d = scene.simulation.dimension
    return scene.fluid.rest_density * volume / lattice_density_factor(d, ETA[d])


def check_layout(data, scene):
    n = len(data["m"])
    assert set(data) == set(KEYS)
    assert data["x"].shape == (n, 3) and data["v"].shape == (n, 3)
    d = scene.simulation.dimension
    if d == 2:
        assert np.all(data["x"][:, 2] == 0) and np.all(data["v"][:, 2] == 0)
    np.testing.assert_array_equal(data["id"], np.arange(n))
    assert np.all(data["cls"] == 2) and np.all(data["beta"] == 0) and np.all(data["p"] == 0)
    assert np.all(data["omega"] == 1) and np.all(data["rho"] == scene.fluid.rest_density)
    np.testing.assert_allclose(data["h"], ETA[d] * (data["m"] / scene.fluid.rest_density) ** (1 / d), rtol=1e-12)
    assert np.all(data["phi"] >= 0) and np.all(np.isfinite(data["phi"]))


# ---------------------------------------------------------------------------


def test_dam_break_2d():
    scene, phi_max = dam_break(), 0.1
    data = seed_adaptive(scene, phi_max)
    check_layout(data, scene)
    x = data["x"][:, :2]
    n, n_uniform = len(x), len(seed_fluid(scene)["m"])
    assert n_uniform == 3200
    assert n < n_uniform / 40  # 44 particles: 73x fewer

    # analytic phi: walls (x = 0, y = 0) are no free surface
    np.testing.assert_allclose(data["phi"], np.minimum(0.4 - x[:, 0], 0.8 - x[:, 1]), atol=1e-12)

    r = mass_ratio(data, scene, phi_max)
    assert np.mean((r >= 0.7) & (r <= 1.4)) >= 0.9
    assert 0.5 < np.median(r) < 2.0 and r.min() > 0.5 and r.max() < 2.0  # SPEC 3 class "o"-ish, nothing to split or merge

    assert abs(data["m"].sum() / analytic_mass(scene, 0.4 * 0.8) - 1) < 0.02
    s = spacing_of(data, scene)
    assert min_distance_ratio(x, s) > 0.4
    assert hole_ratio(probes_inside(scene, 0.005), x, s) < 0.8  # gaps < 1.6 local spacings

    # finest particles at the free surface (top, right face), base mass at the walls, growing with depth
    _, m_base, _ = adaptive_masses(scene)
    light = data["m"] <= data["m"].min() * (1 + 1e-9)
    assert np.all((x[light, 1] > 0.7) | (x[light, 0] > 0.3))
    deep = data["phi"] >= phi_max
    assert deep.sum() > 0 and np.allclose(data["m"][deep], m_base)
    left_wall = (x[:, 0] < 0.1) & (x[:, 1] < 0.6)
    floor = (x[:, 1] < 0.1) & (x[:, 0] < 0.25)
    assert left_wall.any() and floor.any()
    assert np.allclose(data["m"][left_wall | floor], m_base)
    assert data["m"][~deep].max() < m_base
    order = np.argsort(data["phi"])
    assert np.corrcoef(data["phi"], data["m"])[0, 1] > 0.5
    assert np.all(np.diff(np.maximum.accumulate(data["m"][order])) >= 0)


def test_dam_break_2d_gentler_gradient():
    """phi_max = 0.4 (4 base spacings): a graded transition, still in the band."""
    scene, phi_max = dam_break(), 0.4
    data = seed_adaptive(scene, phi_max)
    r = mass_ratio(data, scene, phi_max)
    assert len(r) < 3200 / 10
    assert np.mean((r >= 0.7) & (r <= 1.4)) >= 0.95
    assert len(np.unique(np.round(data["m"], 12))) >= 5  # several sizes between fine and base
    x = data["x"][:, :2]
    s = spacing_of(data, scene)
    assert min_distance_ratio(x, s) > 0.4
    assert hole_ratio(probes_inside(scene, 0.005), x, s) < 0.8
    # mean mass per depth band grows with depth
    bins = np.digitize(data["phi"], [0.05, 0.1, 0.2, 0.3, 0.4])
    means = [data["m"][bins == b].mean() for b in np.unique(bins)]
    assert np.all(np.diff(means) > 0)


@pytest.mark.parametrize("phi_max, max_count, min_band", [(0.2, 100, 0.95), (0.6, 300, 0.95)])
def test_block_3d_ratio_1000(phi_max, max_count, min_band):
    scene = make_scene(3, (0, 0, 0), (1, 1, 1), 0.02, 1000, blocks=[((0, 0, 0), (0.6, 0.6, 0.6), (0.5, 0, 0))])
    data = seed_adaptive(scene, phi_max)
    check_layout(data, scene)
    assert len(seed_fluid(scene)["m"]) == 27000
    assert len(data["m"]) < max_count  # 50 / 185 particles
    r = mass_ratio(data, scene, phi_max)
    assert np.mean((r >= 0.7) & (r <= 1.4)) >= min_band
    assert abs(data["m"].sum() / analytic_mass(scene, 0.6**3) - 1) < 0.02
    x = data["x"]
    np.testing.assert_allclose(data["phi"], np.min(0.6 - x, axis=1), atol=1e-12)
    np.testing.assert_array_equal(data["v"], np.tile([0.5, 0, 0], (len(x), 1)))
    s = spacing_of(data, scene)
    assert min_distance_ratio(x, s) > 0.4
    assert hole_ratio(probes_inside(scene, 0.02), x, s) < 0.95  # cubic lattice: 0.866
    # the lightest particles sit at the free faces (x, y or z = 0.6), none at the walls
    light = data["m"] <= data["m"].min() * (1 + 1e-9)
    assert np.all(np.max(x[light], axis=1) > 0.4)
    assert np.corrcoef(data["phi"], data["m"])[0, 1] > 0.5


@pytest.mark.parametrize(
    "dim, dx, phi_max, min_band, mass_tol, hole_max",
    [(2, 0.005, 0.1, 0.92, 0.02, 0.8), (3, 0.02, 0.15, 0.9, 0.04, 0.95)],
)
def test_sphere(dim, dx, phi_max, min_band, mass_tol, hole_max):
    c, rad = (0.5,) * dim, 0.3
    scene = make_scene(dim, (0,) * dim, (1,) * dim, dx, 100, spheres=[(c, rad)])
    data = seed_adaptive(scene, phi_max)
    check_layout(data, scene)
    x = data["x"][:, :dim]
    dist = np.linalg.norm(x - np.array(c), axis=1)
    assert np.all(dist <= rad * (1 + 1e-9))
    np.testing.assert_allclose(data["phi"], rad - dist, atol=1e-12)
    assert len(data["m"]) < len(seed_fluid(scene)["m"]) / 20
    r = mass_ratio(data, scene, phi_max)
    assert np.mean((r >= 0.7) & (r <= 1.4)) >= min_band
    volume = math.pi * rad**2 if dim == 2 else 4 / 3 * math.pi * rad**3
    assert abs(data["m"].sum() / analytic_mass(scene, volume) - 1) < mass_tol
    s = spacing_of(data, scene)
    assert min_distance_ratio(x, s) > 0.4
    P = probes_inside(scene, dx / 2 if dim == 2 else dx)
    s_target = target_spacing(rad - np.linalg.norm(P - np.array(c), axis=1), dx, 100.0, phi_max, dim)
    P = P[rad - np.linalg.norm(P - np.array(c), axis=1) >= s_target]
    assert hole_ratio(P, x, s) < hole_max
    assert np.corrcoef(data["phi"], data["m"])[0, 1] > 0.5


def test_ratio_one_equals_seed_fluid():
    scene = make_scene(
        3, (0, 0, 0), (1, 1, 1), 0.05, 1.0,
        blocks=[((0, 0, 0), (0.4, 0.6, 0.5), (1, 0, 0))],
        spheres=[((0.6, 0.6, 0.6), 0.25)],
        obstacles=[((0.4, 0, 0), (0.6, 0.2, 0.2))],
    )
    ref, data = seed_fluid(scene), seed_adaptive(scene, 0.2)
    for k in KEYS:
        if k != "phi":
            np.testing.assert_array_equal(data[k], ref[k], err_msg=k)
    assert np.all(data["phi"] >= 0)
    # the general refinement path gives the same particle set
    gen = seed_adaptive(scene, 0.2, force_refinement=True)
    key = lambda x: np.unique(np.round(x / 1e-6).astype(np.int64), axis=0)
    np.testing.assert_array_equal(key(gen["x"]), key(ref["x"]))
    np.testing.assert_allclose(gen["m"], ref["m"][0], rtol=1e-12)


def test_deterministic():
    scene = make_scene(2, (0, 0), (1, 1), 0.01, 100, blocks=[((0, 0), (0.5, 0.3))], spheres=[((0.6, 0.6), 0.2)])
    a, b = seed_adaptive(scene, 0.2), seed_adaptive(scene, 0.2)
    for k in KEYS:
        np.testing.assert_array_equal(a[k], b[k])


def test_phi_excludes_walls_obstacles_and_shared_faces():
    scene = make_scene(
        2, (0, 0), (2, 1), 0.01, 100,
        blocks=[((0, 0), (0.4, 0.8)), ((0.4, 0), (0.6, 0.2))],  # second block abuts the first one's right face
        obstacles=[((0.6, 0), (0.8, 0.1))],  # covers the lower half of the second block's right face
    )
    g = FluidGeometry(scene)
    p = np.array(
        [
            [0.39, 0.1],  # next to the shared face x = 0.4 (y < 0.2): not a free surface
            [0.39, 0.5],  # next to the free part of x = 0.4
            [0.59, 0.05],  # next to the obstacle-covered part of x = 0.6
            [0.59, 0.15],  # next to the free part of x = 0.6
            [0.05, 0.05],  # corner of two walls
        ]
    )
    phi = g.phi(p)
    np.testing.assert_allclose(phi[1], 0.01, atol=1e-12)
    assert phi[0] > 0.1  # distance to the free part (y = 0.2 corner region), not 0.01
    np.testing.assert_allclose(phi[2], math.hypot(0.01, 0.05), atol=1e-12)  # to (0.6, 0.1)
    np.testing.assert_allclose(phi[3], 0.01, atol=1e-12)
    np.testing.assert_allclose(phi[4], math.hypot(0.35, 0.15), atol=1e-12)  # to (0.4, 0.2): x = 0.4 is shared below
    data = seed_adaptive(scene, 0.2)
    check_layout(data, scene)
    r = mass_ratio(data, scene, 0.2)
    assert np.mean((r >= 0.7) & (r <= 1.4)) >= 0.9
    assert abs(data["m"].sum() / analytic_mass(scene, 0.4 * 0.8 + 0.2 * 0.2) - 1) < 0.02
    x = data["x"][:, :2]
    assert not np.any((x[:, 0] > 0.6) & (x[:, 0] < 0.8) & (x[:, 1] < 0.1))  # nothing in the obstacle
    assert min_distance_ratio(x, spacing_of(data, scene)) > 0.4


def test_unaligned_block_and_velocity():
    """Block faces off the base grid, domain size not a multiple of the base spacing, two shapes' velocities."""
    scene = make_scene(
        2, (0, 0), (1.63, 1.0), 0.01, 100,
        blocks=[((0.03, 0), (0.57, 0.77), (1.0, 0.0))],
        spheres=[((1.1, 0.5), 0.2)],
        obstacles=[((0.57, 0), (0.7, 0.3))],
    )
    data = seed_adaptive(scene, 0.2)
    check_layout(data, scene)
    x = data["x"][:, :2]
    in_block = (x[:, 0] >= 0.03) & (x[:, 0] <= 0.57) & (x[:, 1] <= 0.77)
    assert np.all(in_block | (np.linalg.norm(x - [1.1, 0.5], axis=1) <= 0.2 + 1e-9))
    np.testing.assert_array_equal(data["v"][in_block, 0], 1.0)
    np.testing.assert_array_equal(data["v"][~in_block, 0], 0.0)
    r = mass_ratio(data, scene, 0.2)
    assert np.mean((r >= 0.7) & (r <= 1.4)) >= 0.8  # 0.855: the small sphere (r = 2 base spacings) is coarse
    assert np.mean((r >= 0.6) & (r <= 1.6)) >= 0.9  # 0.944; worst 0.53 and 2.04 (block corners, sphere bottom)
    volume = 0.54 * 0.77 + math.pi * 0.2**2
    assert abs(data["m"].sum() / analytic_mass(scene, volume) - 1) < 0.03
    assert min_distance_ratio(x, spacing_of(data, scene)) > 0.4


def test_bad_phi_max():
    with pytest.raises(ValueError):
        seed_adaptive(dam_break(), 0.0)
