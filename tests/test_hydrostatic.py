"""Hydrostatic tank (VALIDATION.md): at rest p = rho_0 g depth, density error within the
solver tolerance, speeds decaying to about zero."""

from conftest import DEVICE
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


@pytest.mark.parametrize("dim", [2, 3])
def test_hydrostatic_tank(dim):
    doc, H, t_settle = _tank(dim)
    scene = parse_scene(doc)
    sim = Simulation(scene, device=DEVICE)
    sim.advance(t_settle)
    # the last 0.1 s in frames of 0.01 s: pressure is checked on its average over these
    # snapshots (one IISPH iterate carries tolerance-level noise in its long-wavelength
    # modes: single snapshots of a layer scatter by a few %, and a GPU run's different
    # summation order lands on other samples of that noise)
    steps, snaps = [], []
    for _ in range(10):
        steps += sim.advance(0.01)
        snaps.append(sim.particles())
    p = snaps[-1]
    x, v, pr = p["position"], p["velocity"], p["pressure"]
    dx = scene.fluid.spacing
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
    # pressure: within 5 % of rho_0 g depth, layer-averaged.  Depth is the volume-equivalent
    # depth, the mass above the particle over rho_0 and the tank's cross-section
    # (d = M_above / (rho_0 A)): at rest p = g M_above / A exactly, whatever the packing (the
    # start lattice settles by a quarter spacing in 3-D, which a fixed fill height would miss).
    # Within one support radius of the surface the kernel is truncated and SPH's pressure there
    # is not hydrostatic (the top layers pack laterally denser): those layers are reported, not
    # asserted; every layer deeper than h is.
    h = sim.state.numpy("h").max()
    m = p["mass"].astype(np.float64)
    lo, hi = np.array(scene.simulation.domain_min), np.array(scene.simulation.domain_max)
    area = np.prod(np.delete(hi - lo, 1))
    def layer_ratios(snap):
        xs, ps = snap["position"], snap["pressure"]
        order = np.argsort(-xs[:, 1])
        above = np.empty(len(m))
        above[order] = np.cumsum(m[order]) - 0.5 * m[order]
        depth = above / (1000.0 * area)
        out = {}
        for d in np.arange(0.5 * dx, H, dx):
            layer = np.abs(depth - d) < 0.5 * dx
            if layer.sum() >= 3:
                out[round(d, 6)] = ps[layer].mean() / (1000.0 * G * depth[layer].mean())
        return out

    per_snap = [layer_ratios(sn) for sn in snaps]
    bad = []
    for d in sorted(per_snap[-1]):
        rs = [r[d] for r in per_snap if d in r]
        ratio = float(np.mean(rs))
        print(f"depth {d:.3f}: p / (rho g d) = {ratio:.3f} (mean of {len(rs)} snapshots, {min(rs):.3f}-{max(rs):.3f})")
        if d > h:
            bad.append((d, ratio)) if abs(ratio - 1.0) >= 0.05 else None
    top = np.percentile(x[:, 1], 99.5)
    print(f"top layer at {top:.4f} m, fill height {H} m")
    assert not bad, "layers off hydrostatic by 5 % or more: " + ", ".join(f"depth {d:.3f}: {r:.3f}" for d, r in bad)
    # no particle left the domain
    assert np.all((x >= lo) & (x <= hi))
