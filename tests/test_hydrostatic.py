"""Hydrostatic tank (VALIDATION.md): at rest p = rho_0 g depth, density error within the
solver tolerance, speeds decaying to about zero."""

from conftest import DEVICE, equivalent_depth
import numpy as np
import pytest

from warp_asph import Simulation
from warp_asph.scene import parse_scene

G = 9.81


def _tank(dim):
    if dim == 2:
        return {
            "simulation": {"dimension": 2, "domain_min": [0, 0], "domain_max": [0.4, 0.45], "gravity": [0, -G]},
            # XSPH 0.3 damps the lattice's relaxation: the square start lattice is not the SPH rest state,
            # it reorganises within the first second
            "fluid": {"spacing": 0.02, "viscosity": 0.3, "block": [{"min": [0, 0], "max": [0.4, 0.3]}]},
        }, 0.3, 3.0
    return {
        # 12 x 8 x 12 particles: narrower tanks put most particles beside a wall
        "simulation": {"dimension": 3, "domain_min": [0, 0, 0], "domain_max": [0.24, 0.24, 0.24], "gravity": [0, -G, 0]},
        "fluid": {"spacing": 0.02, "viscosity": 0.25, "block": [{"min": [0, 0, 0], "max": [0.24, 0.16, 0.24]}]},
    }, 0.16, 3.0


@pytest.fixture(scope="module", params=[2, 3], ids=["2d", "3d"])
def settled(request):
    """The tank after settling, then 0.5 s in frames of 0.02 s (25 snapshots).

    Pressure is checked on its average over the snapshots: the IISPH pressure of one
    step carries tolerance-level error in its long-wavelength modes, and the settled
    tank still breathes (measured, 3-D: layer pressures swing +-3 % with a period of
    about 0.3 s), so one snapshot samples a phase, not the state.
    """
    dim = request.param
    doc, H, t_settle = _tank(dim)
    scene = parse_scene(doc)
    sim = Simulation(scene, device=DEVICE)
    sim.advance(t_settle)
    steps, snaps = [], []
    for _ in range(25):
        steps += sim.advance(0.02)
        snaps.append(sim.particles())
    return dim, scene, sim, H, steps, snaps


def _layer_ratios(scene, sim, H, snaps):
    """(depth, mean over snapshots of p / (rho_0 g d), min, max) per layer of one spacing.

    Depth is the volume-equivalent depth, the mass above the particle over rho_0 and the
    tank's cross-section (d = M_above / (rho_0 A)): at rest p = g M_above / A exactly,
    whatever the packing (the start lattice settles by a quarter spacing in 3-D, which a
    fixed fill height would miss).
    """
    dx = scene.fluid.spacing
    lo, hi = np.array(scene.simulation.domain_min), np.array(scene.simulation.domain_max)
    area = np.prod(np.delete(hi - lo, 1))
    per = []
    for sn in snaps:
        xs, ps, m = sn["position"], sn["pressure"], sn["mass"].astype(np.float64)
        depth = equivalent_depth(xs, m, 1000.0, area)
        out = {}
        for d in np.arange(0.5 * dx, H, dx):
            layer = np.abs(depth - d) < 0.5 * dx
            if layer.sum() >= 3:
                out[round(d, 6)] = ps[layer].mean() / (1000.0 * G * depth[layer].mean())
        per.append(out)
    rows = []
    for d in sorted(per[-1]):
        rs = [r[d] for r in per if d in r]
        rows.append((d, float(np.mean(rs)), min(rs), max(rs)))
        print(f"depth {d:.3f}: p / (rho g d) = {rows[-1][1]:.3f} (mean of {len(rs)} snapshots, {min(rs):.3f}-{max(rs):.3f})")
    return rows


def test_hydrostatic_tank(settled):
    dim, scene, sim, H, steps, snaps = settled
    p = snaps[-1]
    x, v = p["position"], p["velocity"]
    tol = scene.solver.tolerance
    # density error of the pressure solve within the tolerance every step
    errs = np.array([s.avg_density_error for s in steps])
    assert errs.max() <= tol * 1.0001, errs.max()
    # speeds near zero, against the tank's wave speed sqrt(g H)
    speed = np.linalg.norm(v, axis=1)
    c = np.sqrt(G * H)
    print(f"speed mean {speed.mean():.4f} p99 {np.percentile(speed, 99):.4f} max {speed.max():.4f} m/s, c = {c:.3f} m/s")
    # the bulk is at rest (1 % of the wave speed); single free-surface particles still jiggle a little
    assert np.percentile(speed, 99) < 0.01 * c, f"99th percentile speed {np.percentile(speed, 99):.4f} m/s"
    assert speed.mean() < 0.003 * c, f"mean speed {speed.mean():.4f} m/s"
    assert speed.max() < 0.1 * c, f"max speed {speed.max():.4f} m/s"
    # pressure within 5 % of rho_0 g depth for every layer deeper than two support radii;
    # the layers between h and 2 h are test_hydrostatic_near_surface_layers (expected to fail)
    h = sim.state.numpy("h").max()
    rows = _layer_ratios(scene, sim, H, snaps)
    bad = [(d, r) for d, r, _, _ in rows if d > 2 * h and abs(r - 1.0) >= 0.05]
    assert sum(1 for d, *_ in rows if d > 2 * h) >= 3
    assert not bad, "layers off hydrostatic by 5 % or more: " + ", ".join(f"depth {d:.3f}: {r:.3f}" for d, r in bad)
    # no particle left the domain
    lo, hi = np.array(scene.simulation.domain_min), np.array(scene.simulation.domain_max)
    for sn in snaps:
        assert np.all((sn["position"] >= lo) & (sn["position"] <= hi))


def test_hydrostatic_near_surface_layers(settled):
    """The issue asks for 5 % below the first layer; checked here for the layers between h and 2 h.

    3-D: the layer at 1.1 h was 4.7-5.7 % under rho g d with the warm start 0.5 (0.90-0.97 over
    the snapshots), on the 5 % line itself, and expected to fail; with the 3-D default warm
    start 0.7 (scene.WARM_START_DEFAULT, session 24) it is 2.6 % under (0.974; docs/validation.md).
    2-D holds (its low layers, 8 % and 4 % under, lie above h: reported by test_hydrostatic_tank).
    """
    dim, scene, sim, H, steps, snaps = settled
    h = sim.state.numpy("h").max()
    rows = _layer_ratios(scene, sim, H, snaps)
    near = [(d, r) for d, r, _, _ in rows if h < d <= 2 * h]
    assert near
    assert all(abs(r - 1.0) < 0.05 for _, r in near), near


def _deep_tank(**solver):
    """2-D tank 1.2 x 0.6 m at 0.03 m: 20 particles deep."""
    return parse_scene({
        "simulation": {"dimension": 2, "domain_min": [0, 0], "domain_max": [1.2, 0.9], "gravity": [0, -G]},
        "fluid": {"spacing": 0.03, "viscosity": 0.3, "block": [{"min": [0, 0], "max": [1.2, 0.6]}]},
        "solver": solver,
    })


def _settle_deep_tank(scene):
    """Run the deep tank 0.8 s, then watch 10 frames of 0.02 s.  Returns the worst p99, mean
    and largest speed over those frames [m/s], the wave speed sqrt(g H) and the watched steps."""
    sim = Simulation(scene, device=DEVICE)
    sim.advance(0.8)
    steps = []
    worst = []
    for _ in range(10):
        steps += sim.advance(0.02)
        v = np.linalg.norm(sim.particles()["velocity"], axis=1)
        worst.append((np.percentile(v, 99), v.mean(), v.max()))
    p99, mean, vmax = (max(w[k] for w in worst) for k in range(3))
    return p99, mean, vmax, np.sqrt(G * 0.6), steps


def test_deep_coarse_tank_at_rest():
    """A 2-D tank 20 particles deep (1.2 x 0.6 m at 0.03 m) settles at the default tolerance.

    With the original one-step density correction (solver.density_relaxation = 1, the
    default) this tank never comes to rest: its floor layer jitters at 0.4-0.8 m/s after
    0.6 s (docs/validation.md).  The relaxed source term (iisph.py) at the setting the
    solver documents for settling scenes is what this checks.
    """
    scene = _deep_tank(density_relaxation=0.3)
    p99, mean, vmax, c, steps = _settle_deep_tank(scene)
    print(f"over the last 0.2 s: p99 {p99:.4f} mean {mean:.4f} max {vmax:.4f} m/s (c = {c:.3f} m/s)")
    assert p99 < 0.01 * c and mean < 0.003 * c and vmax < 0.1 * c
    assert max(s.avg_density_error for s in steps) <= scene.solver.tolerance * 1.0001


@pytest.mark.xfail(strict=True, reason="the default one-step density correction keeps a deep tank jittering; docs/validation.md (wall_density_relaxation = 0.5 settles it)")
def test_deep_coarse_tank_at_rest_with_default_solver():
    """The same tank with the default density_relaxation = 1: the floor layer jitters (p99 0.36-0.49 m/s at 1 s in two runs).
    With the adjoint wall pair (WARP_ASPH_WALL_RATE=2, or 1.5) it is at rest, p99 0.012-0.014 m/s
    (session 25, docs/validation.md "The walls' two factors"; not the default)."""
    scene = _deep_tank()
    sim = Simulation(scene, device=DEVICE)
    sim.advance(1.0)
    v = np.linalg.norm(sim.particles()["velocity"], axis=1)
    print(f"default solver at 1 s: p99 {np.percentile(v, 99):.4f} m/s")
    assert np.percentile(v, 99) < 0.01 * np.sqrt(G * 0.6)


def test_deep_coarse_tank_at_rest_with_wall_relaxation():
    """The same tank with only the wall layer relaxed ([solver] wall_density_relaxation = 0.5,
    iisph.particle_kappa), the cheaper setting for pools: at rest as with density_relaxation 0.3
    (measured, CPU: p99 0.010-0.021 m/s over 0.1-1.0 s at 23.9 sweeps per step, against 42.5 with
    density_relaxation 0.3 and 0.2-0.5 m/s with neither)."""
    scene = _deep_tank(wall_density_relaxation=0.5)
    p99, mean, vmax, c, steps = _settle_deep_tank(scene)
    errs = [s.avg_density_error for s in steps]
    print(f"over the last 0.2 s: p99 {p99:.4f} mean {mean:.4f} max {vmax:.4f} m/s (c = {c:.3f} m/s); "
          f"average error {100 * max(errs):.4f} % at most, {np.mean([s.iterations for s in steps]):.1f} sweeps per step")
    assert p99 < 0.01 * c and mean < 0.003 * c and vmax < 0.1 * c
    # the exit test admits the relaxed layer's fixed-point error: about 1 % over the tolerance at most
    assert max(errs) <= scene.solver.tolerance * 1.02


@pytest.fixture(scope="module")
def low_viscosity_3d():
    """The 3-D test tank at the scene default viscosity (XSPH 0.01) instead of 0.25, run once for the
    two tests below: (KE at 0.25 s, KE at 2 s, PE at 2 s against t = 0, speeds at 2 s, H)."""
    doc, H, _ = _tank(3)
    doc["fluid"]["viscosity"] = 0.01
    sim = Simulation(parse_scene(doc), device=DEVICE)

    def energy():
        p = sim.particles()
        m = p["mass"].astype(np.float64)
        return float((0.5 * m * (p["velocity"].astype(np.float64) ** 2).sum(1)).sum()), float((m * G * p["position"][:, 1]).sum())

    _, pe0 = energy()
    sim.advance(0.25)
    ke1, _ = energy()
    sim.advance(1.75)
    ke2, pe2 = energy()
    v = np.linalg.norm(sim.particles()["velocity"], axis=1)
    return ke1, ke2, pe2 - pe0, v, H


@pytest.mark.xfail(strict=True, reason="the wall force and the wall's density rate are not adjoint (docs/validation.md, \"The walls' two factors\"): at XSPH 0.01 and 5 ms steps the 3-D test tank gains energy")
def test_low_viscosity_3d_tank_loses_energy(low_viscosity_3d):
    """The defect itself: the 3-D test tank at XSPH 0.01 must lose energy once its start lattice has
    begun to settle, as with 1 ms steps.  Measured by this test (CPU, session 25), kinetic energy at
    0.25 s and 2 s: 0.040 -> 0.324 J, PE +0.095 J, at 5 ms steps (the default: fails); 0.023 ->
    0.013 J, PE -0.092 J, with the adjoint wall pair (WARP_ASPH_WALL_RATE=2: passes).  With
    dt_max 1 ms (a driver, not this test) 0.110 -> 0.015 J."""
    ke1, ke2, dpe, _, _ = low_viscosity_3d
    print(f"XSPH 0.01: KE {ke1:.4f} J at 0.25 s, {ke2:.4f} J at 2 s; PE {dpe:+.4f} J against t = 0")
    assert ke2 < ke1 and dpe < 0.0


@pytest.mark.xfail(strict=True, reason="at the default XSPH 0.01 and 5 ms steps the 3-D test tank gains energy instead of settling (docs/validation.md, session 24); XSPH 0.05 or dt_max 1 ms settles it")
def test_low_viscosity_3d_tank_at_rest(low_viscosity_3d):
    """The 3-D test tank at the scene default viscosity (XSPH 0.01) instead of 0.25.

    Measured (CPU, session 24): its kinetic energy grows from 0.04 J at 0.25 s to 0.34 J at 2 s
    while its potential energy rises too (energy is put in, not released by the start lattice
    settling): p99 speed 0.5 sqrt(g H), the fastest particles on the floor.  With dt_max = 1 ms
    it settles (0.014 J at 2 s), with 2.5 ms it stays at 0.14 J; with XSPH 0.05 it settles
    (0.008 J), with tolerance 0.01 %, density_relaxation 0.3 or wall_density_relaxation 0.5 it
    does not.  The cause (session 25, docs/validation.md "The walls' two factors"): the wall force
    -2 P_i gw_i is not the adjoint of the wall's density rate v_i . gw_i, so the pressure step
    can add energy; with the adjoint pair (WARP_ASPH_WALL_RATE=2) the energy falls (0.023 ->
    0.014 J over 0.25-2 s) but p99 is still 0.10 sqrt(g H) at 2 s."""
    _, _, _, v, H = low_viscosity_3d
    c = np.sqrt(G * H)
    print(f"XSPH 0.01 at 2 s: p99 {np.percentile(v, 99):.4f} m/s, mean {v.mean():.4f} m/s (c = {c:.3f} m/s)")
    assert np.percentile(v, 99) < 0.01 * c and v.mean() < 0.003 * c
