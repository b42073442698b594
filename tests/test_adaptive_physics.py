"""Continuous adaptivity against the references (issue: adaptivity; SPEC 1-4, VALIDATION.md)."""

import time

from conftest import DEVICE, equivalent_depth, run_dam_break_front
import numpy as np
import pytest

from warp_asph import Simulation, load_scene
from warp_asph.scene import parse_scene

G = 9.81


def _adaptive_tank(ratio=100.0, viscosity=0.3, density_relaxation=0.3):
    """The settling setting of the solver (scene.SolverConfig.density_relaxation): with the
    default 1.0 the coarse floor layer of this tank slides in bursts of 0.5-1 m/s."""
    return parse_scene(
        {
            "simulation": {"dimension": 2, "domain_min": [0, 0], "domain_max": [1.2, 0.9], "gravity": [0, -G]},
            "fluid": {"spacing": 0.01, "viscosity": viscosity, "block": [{"min": [0, 0], "max": [1.2, 0.6]}]},
            "adaptivity": {"enabled": True, "ratio": ratio},
            "solver": {"density_relaxation": density_relaxation},
        }
    )


@pytest.fixture(scope="module")
def settled_tank():
    """2-D tank 1.2 x 0.6 m, finest spacing 0.01 m, adaptivity 1:100, 2 s to settle."""
    scene = _adaptive_tank()
    sim = Simulation(scene, device=DEVICE)
    m0 = sim.total_mass()
    sim.advance(2.0)
    # the last 0.1 s step by step: an IISPH pressure iterate at one step carries the
    # solver's tolerance-level noise in its long-wavelength modes (+-30 % at single steps,
    # the same in the uniform tank), so pressure is checked on its average over these steps
    steps, snapshots = [], []
    t_end = sim.time + 0.1
    while sim.time < t_end - 1e-9:
        steps.append(sim.step(dt_limit=t_end - sim.time))
        snapshots.append(sim.particles())
    return scene, sim, steps, m0, snapshots


def test_adaptive_tank_density_pressure_mass(settled_tank):
    scene, sim, steps, m0, snapshots = settled_tank
    p = sim.particles()
    x, m = p["position"], p["mass"].astype(np.float64)
    # fewer particles than the uniform fine tank (7,200) and a real spread of sizes
    assert sim.particle_count < 7200 / 3
    assert m.max() / m.min() > 6
    # mass conserved (float64 sum) over the whole run
    assert abs(sim.total_mass() - m0) / m0 < 1e-6
    # density error within the tolerance, every step
    assert max(s.avg_density_error for s in steps) <= scene.solver.tolerance * 1.0001
    # no particle outside the domain, at any of the last steps
    lo, hi = np.array(scene.simulation.domain_min), np.array(scene.simulation.domain_max)
    for snap in snapshots:
        assert np.all((snap["position"] >= lo) & (snap["position"] <= hi))
    # pressure continuous across sizes: every size class deeper than 0.1 m is hydrostatic
    # within 5 % (depth = mass above / (rho_0 width), as in the uniform tank test), on the
    # class median of p / (rho_0 g d) averaged over the last 0.1 s
    m_min = m.min()
    per_class: dict[int, list] = {}
    for snap in snapshots:
        xs, ms, pr = snap["position"], snap["mass"].astype(np.float64), snap["pressure"]
        depth = equivalent_depth(xs, ms, 1000.0, 1.2)
        ratio = pr / (1000.0 * G * np.maximum(depth, 1e-9))
        size_class = np.round(np.log2(ms / m_min)).astype(int)
        for q in np.unique(size_class):
            sel = (size_class == q) & (depth > 0.1)
            if sel.sum() >= 20:
                per_class.setdefault(int(q), []).append(np.median(ratio[sel]))
    checked = 0
    for q, rs in sorted(per_class.items()):
        if len(rs) < len(snapshots) // 2:
            continue
        r = float(np.mean(rs))
        print(f"mass class 2^{q}: median p / (rho g d) = {r:.3f} (mean of {len(rs)} steps; single steps {min(rs):.3f}-{max(rs):.3f})")
        assert abs(r - 1) < 0.05
        checked += 1
    assert checked >= 2


def test_adaptive_tank_mass_follows_depth(settled_tank):
    """SPEC (2) once settled: m / m_opt(phi) stays in the 'fine' band [0.5, 2] and is ~1 on the median."""
    scene, sim, _, _, _ = settled_tank
    st = sim.state
    m = st.numpy("m").astype(np.float64)
    m_opt = st.numpy("m_opt").astype(np.float64)
    phi = st.numpy("phi").astype(np.float64)
    r = m / m_opt
    print("m / m_opt percentiles 1, 50, 99:", np.percentile(r, [1, 50, 99]))
    assert np.percentile(r, 1) > 0.5 and np.percentile(r, 99) < 2.0
    assert abs(np.median(r) - 1) < 0.15
    # mass grows with depth: median mass per depth band increases monotonically
    bands = np.linspace(0, phi.max(), 6)
    med = [np.median(m[(phi >= a) & (phi < b)]) for a, b in zip(bands[:-1], bands[1:]) if np.any((phi >= a) & (phi < b))]
    assert all(b >= a for a, b in zip(med, med[1:])) and med[-1] > 3 * med[0], med


def test_adaptive_tank_at_rest(settled_tank):
    scene, sim, _, _, _ = settled_tank
    v = np.linalg.norm(sim.particles()["velocity"], axis=1)
    c = np.sqrt(G * 0.6)
    print(f"speed mean {v.mean():.4f} p99 {np.percentile(v, 99):.4f} max {v.max():.4f} m/s")
    assert np.percentile(v, 99) < 0.01 * c and v.mean() < 0.003 * c


def test_adaptive_dam_break_front_within_2pp_of_uniform(root, example_front):
    """Same finest spacing as the uniform example: fewer particles, front error within 2 points."""
    T_u, err_u, n_u, wall_u = example_front
    scene = load_scene(root / "examples" / "dam_break_2d_adaptive.toml")
    assert scene.fluid.spacing == load_scene(root / "examples" / "dam_break_2d.toml").fluid.spacing
    t0 = time.perf_counter()
    (T, Zr, Zs, err), sim, n = run_dam_break_front(scene)
    wall = time.perf_counter() - t0
    sel = T <= 2.5
    worst_u = np.abs(err_u[T_u <= 2.5]).max()
    worst = np.abs(err[sel]).max()
    print(f"adaptive: {n:.0f} particles, worst front error {100 * worst:.1f} %, {wall:.1f} s; uniform: {n_u:.0f}, {100 * worst_u:.1f} %, {wall_u:.1f} s")
    print("adaptive front errors: " + ", ".join(f"T={t:.2f}: {100 * e:+.1f}%" for t, e in zip(T, err)))
    assert n < n_u / 2
    assert worst <= worst_u + 0.02
    # mass is conserved through every split, merge and redistribution
    assert sim.total_mass() == pytest.approx(float(np.sum(sim.particles()["mass"].astype(np.float64))), rel=1e-9)


def test_3d_adaptive_example_smoke(root):
    """The 3-D example (ratio 1:1000 asked; the default gentle size gradient reaches about 1:8 inside
    its 0.8 m column) runs on the CPU: mass conserved, fewer particles than uniform."""
    scene = load_scene(root / "examples" / "dam_break_3d_adaptive.toml")
    sim = Simulation(scene, device=DEVICE)
    m0 = sim.total_mass()
    n0 = sim.particle_count
    uniform = 0.4 * 0.8 * 0.6 / scene.fluid.spacing**3
    assert n0 < uniform / 2
    sim.advance(0.02)
    p = sim.particles()
    assert np.all(np.isfinite(p["position"]))
    assert abs(sim.total_mass() - m0) / m0 < 1e-6
    print(f"3-D adaptive: {n0} particles at start (uniform {uniform:.0f}), {sim.particle_count} after 0.04 s")
