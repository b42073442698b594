"""Hydrostatic initial pressure (warp_asph/hydrostatic.py; [fluid] initial_pressure).

Fluid resting on a solid starts at p = rho_0 |g| d (VALIDATION.md, hydrostatic tank:
p = rho_0 g depth, 9,810 Pa per metre of water), fluid in free fall at p = 0."""

import numpy as np
import pytest

from conftest import DEVICE
from warp_asph import Simulation
from warp_asph.hydrostatic import hydrostatic_pressure
from warp_asph.scene import Box, parse_scene

G = 9.81
RHO = 1000.0


def _lattice(lo, hi, dx):
    axes = [np.arange(a + 0.5 * dx, b, dx) for a, b in zip(lo, hi)]
    return np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)


def test_block_on_the_floor_is_hydrostatic_2d():
    dx = 0.01
    x = _lattice([0.0, 0.0], [0.4, 0.8], dx)
    p = hydrostatic_pressure(x, dx, [0.0, -G], RHO, [0.0, 0.0], [1.6, 1.0])
    # depth below the block's top (0.8 m: the top layer's centre plus half a spacing)
    np.testing.assert_allclose(p, RHO * G * (0.8 - x[:, 1]), rtol=1e-9, atol=1e-6)
    assert p.max() == pytest.approx(RHO * G * (0.8 - 0.5 * dx))  # 7,799 Pa at the floor layer


def test_block_in_the_air_and_the_upper_of_two_blocks_start_at_zero():
    dx = 0.02
    floor = _lattice([0.0, 0.0], [0.4, 0.2], dx)
    above = _lattice([0.0, 0.5], [0.4, 0.7], dx)  # over an air gap of 0.3 m
    drop = _lattice([1.0, 0.3], [1.2, 0.5], dx)  # in the air, nothing below it
    x = np.concatenate([floor, above, drop])
    p = hydrostatic_pressure(x, dx, [0.0, -G], RHO, [0.0, 0.0], [1.6, 1.0])
    n0, n1 = len(floor), len(floor) + len(above)
    np.testing.assert_allclose(p[:n0], RHO * G * (0.2 - floor[:, 1]), rtol=1e-9)
    assert np.all(p[n0:] == 0.0)


def test_block_on_an_obstacle_and_sideways_gravity():
    dx = 0.02
    x = _lattice([0.6, 0.3], [0.9, 0.6], dx)  # resting on the obstacle's top face y = 0.3
    p = hydrostatic_pressure(x, dx, [0.0, -G], RHO, [0.0, 0.0], [1.6, 1.0], [Box((0.5, 0.0), (1.0, 0.3))])
    np.testing.assert_allclose(p, RHO * G * (0.6 - x[:, 1]), rtol=1e-9)
    # gravity along -x: the wall x = 0 carries a block lying against it
    x = _lattice([0.0, 0.0], [0.3, 0.5], dx)
    p = hydrostatic_pressure(x, dx, [-G, 0.0], RHO, [0.0, 0.0], [1.6, 1.0])
    np.testing.assert_allclose(p, RHO * G * (0.3 - x[:, 0]), rtol=1e-9)


def test_3d_block_and_mixed_sizes():
    dx = 0.02
    x = _lattice([0.0, 0.0, 0.0], [0.2, 0.3, 0.1], dx)
    p = hydrostatic_pressure(x, dx, [0.0, -G, 0.0], RHO, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    np.testing.assert_allclose(p, RHO * G * (0.3 - x[:, 1]), rtol=1e-9)
    # coarse particles below fine ones (adaptive): one run, depth from the fine top
    coarse = _lattice([0.0, 0.0], [0.4, 0.2], 0.04)
    fine = _lattice([0.0, 0.2], [0.4, 0.3], 0.01)
    x = np.concatenate([coarse, fine])
    s = np.concatenate([np.full(len(coarse), 0.04), np.full(len(fine), 0.01)])
    p = hydrostatic_pressure(x, s, [0.0, -G], RHO, [0.0, 0.0], [1.6, 1.0])
    np.testing.assert_allclose(p, RHO * G * (0.3 - x[:, 1]), rtol=1e-9)


def test_no_gravity_no_pressure():
    x = _lattice([0.0, 0.0], [0.2, 0.2], 0.02)
    assert np.all(hydrostatic_pressure(x, 0.02, [0.0, 0.0], RHO, [0.0, 0.0], [1.0, 1.0]) == 0.0)


def _tank(initial_pressure=None):
    fluid = {"spacing": 0.02, "viscosity": 0.3, "block": [{"min": [0, 0], "max": [0.4, 0.3]}]}
    if initial_pressure:
        fluid["initial_pressure"] = initial_pressure
    return parse_scene({"simulation": {"dimension": 2, "domain_min": [0, 0], "domain_max": [0.4, 0.5], "gravity": [0, -G]}, "fluid": fluid})


def test_tank_starts_at_rest_pressure():
    """The settled tank's pressure (test_hydrostatic: within 5 % of rho_0 g d below 2 h) from t = 0,
    and the first solve starts from it: it meets the tolerance in a few sweeps, where from zero
    the pressure of a tank 15 particles deep takes tens (the start lattice is not the SPH rest
    packing, so neither start is exactly at rest)."""
    sim = Simulation(_tank(), device=DEVICE)
    p0 = sim.particles()
    np.testing.assert_allclose(p0["pressure"], RHO * G * (0.3 - p0["position"][:, 1]), rtol=1e-5)
    s = sim.step()
    v = np.linalg.norm(sim.particles()["velocity"], axis=1)
    zero = Simulation(_tank("zero"), device=DEVICE)
    s0 = zero.step()
    v0 = np.linalg.norm(zero.particles()["velocity"], axis=1)
    print(f"first step: hydrostatic start {s.iterations} iterations, vmax {v.max():.4f} m/s; zero start {s0.iterations}, {v0.max():.4f} m/s")
    assert s.iterations <= s0.iterations / 4
    assert v.max() < v0.max()
    assert s.avg_density_error <= sim.scene.solver.tolerance
    # afterwards the warm start is the configured share again
    assert float(sim.solver.warm.numpy()[0]) == pytest.approx(sim.scene.solver.warm_start)
