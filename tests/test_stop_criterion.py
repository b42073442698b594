"""[solver] gravity_tolerance: the density stop criterion capped at alpha |g| dt^2 / h_min.

A density tolerance admits a pressure whose acceleration is off by about tolerance h / dt^2;
at short steps that is of the order of g and the rest pressure of a settled tank is no longer
pinned: with 2.5 ms steps (half the default dt_max) the layers of a 2-D tank 10 particles deep
swing between 0.62 and 1.69 of rho_0 g d from one snapshot to the next (their 0.5 s mean
stays within 6 %), against 0.93-1.06 with 5 ms steps.  With the cap (alpha = 0.2) and the
settling setting density_relaxation = 0.3 they stay within 0.96-1.05 (CPU, session 6)."""

import numpy as np

from conftest import DEVICE, equivalent_depth
from warp_asph import Simulation
from warp_asph.scene import parse_scene

G = 9.81


def test_gravity_tolerance_pins_the_rest_pressure_at_short_steps(tmp_path):
    W, F, H, dx = 0.2, 0.04, 0.2, 0.02
    alpha, dt = 0.2, 0.0025
    (tmp_path / "floor.obj").write_text(f"v -0.1 -0.1 0\nv {W + 0.1} -0.1 0\nv {W + 0.1} {F} 0\nv -0.1 {F} 0\nl 1 2 3 4 1\n")
    scene = parse_scene(
        {
            "simulation": {"dimension": 2, "domain_min": [0, 0], "domain_max": [W, F + H + 0.1], "gravity": [0, -G]},
            "fluid": {"spacing": dx, "viscosity": 0.3, "block": [{"min": [0, F], "max": [W, F + H]}]},
            "obstacle": [{"mesh": "floor.obj"}],
            "solver": {"dt_max": dt, "gravity_tolerance": alpha, "density_relaxation": 0.3},
        },
        tmp_path / "tank.toml",
    )
    sim = Simulation(scene, device=DEVICE)
    sim.advance(3.0)
    h_min = float(sim.state.numpy("h").min())
    cap = alpha * G * dt * dt / h_min
    assert cap < 0.5 * scene.solver.tolerance  # the cap, not the tolerance, is the criterion here
    steps, ratios = [], []
    for _ in range(25):
        steps += sim.advance(0.02)
        p = sim.particles()
        x, pr = p["position"], p["pressure"]
        depth = equivalent_depth(x, p["mass"].astype(np.float64), 1000.0, W)
        row = []
        for d in np.arange(0.5 * dx, H, dx):
            layer = np.abs(depth - d) < 0.5 * dx
            if layer.sum() >= 3 and d > h_min:
                row.append(pr[layer].mean() / (1000.0 * G * depth[layer].mean()))
        ratios.append(row[:6])
    assert all(abs(s.dt - dt) < 1e-9 for s in steps)
    # the solves stop on the capped tolerance: on the real error, or (kappa < 1) on the relaxed
    # residual at kappa x cap, whose real error may end a little above the cap
    errs = np.array([s.avg_density_error for s in steps])
    print(f"density error: mean {errs.mean():.3e}, max {errs.max():.3e}, cap {cap:.3e}")
    assert errs.mean() <= cap and errs.max() <= 1.1 * cap
    r = np.array(ratios)
    print("snapshot range", r.min().round(3), r.max().round(3), "means", r.mean(0).round(3))
    assert np.all(np.abs(r.mean(0) - 1.0) < 0.05), r.mean(0)
    # pinned: no snapshot more than 10 % off (without the cap: 0.62-1.69)
    assert np.abs(r - 1.0).max() < 0.10, (r.min(), r.max())
    v = np.linalg.norm(sim.particles()["velocity"], axis=1)
    assert np.percentile(v, 99) < 0.01 * np.sqrt(G * H)
