"""Start-up of tall columns and the step control (iisph.dt_control_kernel): [solver] dt_start (a
small first step), growth by at most [solver] dt_growth per step, half the step after a
solve that ended at max_iterations, and 0.8 x the step after one that needed at least half of them.

SPEC 5's CFL step bounds the motion by the velocity at the start of a step.  A column released
from rest has none, so the first steps run at dt_max (5 ms).  Started from zero pressure, a
column 320 particles tall (2.5 mm spacing) compressed its floor layers by 6.5 % in the first
step, which the pressure solve, stopping on the average error of all 25,600 particles after 2
iterations, left in place, and the second step exploded (65 m/s at t = 0.02 s;
docs/validation.md, session 7).  The same column at 10 mm spacing (80 particles tall) held with
5 ms steps.  Two cures: the hydrostatic initial pressure ([fluid] initial_pressure, the default
since session 8; hydrostatic.py), or a small first step from zero pressure."""

import numpy as np
import pytest

from conftest import DEVICE
from warp_asph import Simulation
from warp_asph.kernels import ETA
from warp_asph.scene import parse_scene

G = 9.81
H = 0.8  # column height [m]


def _column(dx, width, solver=None, initial_pressure="hydrostatic"):
    return parse_scene(
        {
            "simulation": {"dimension": 2, "domain_min": [0.0, 0.0], "domain_max": [0.4, 1.0], "gravity": [0.0, -G]},
            "fluid": {"spacing": dx, "initial_pressure": initial_pressure, "block": [{"min": [0.0, 0.0], "max": [width, H]}]},
            "solver": solver or {},
        }
    )


def _max_speed(sim):
    return float(np.linalg.norm(sim.particles()["velocity"], axis=1).max())


def _start(dx):
    """0.01 sqrt(h / g), scene.SolverConfig.dt_start for tall columns (2-D: support radius h = 2.5 spacings)."""
    return 0.01 * np.sqrt(ETA[2] * dx / G)


def _holds(sim):
    """No particle may be faster than a fall from the top of the column, sqrt(2 g H)."""
    steps = []
    for _ in range(4):
        steps += sim.advance(0.01)
        assert _max_speed(sim) < np.sqrt(2 * G * H), f"t = {sim.time:.2f} s"
    # the pressure solve still meets its tolerance on average
    assert np.mean([s.avg_density_error for s in steps]) <= sim.scene.solver.tolerance * 1.05
    return steps


def test_tall_column_released_from_rest_holds():
    """The default: hydrostatic initial pressure, first step at dt_max."""
    sim = Simulation(_column(0.0025, 0.2), device=DEVICE)
    assert sim.particle_count == 25_600
    steps = _holds(sim)
    assert steps[0].dt == pytest.approx(sim.scene.solver.dt_max, rel=1e-5)


def test_tall_column_from_zero_pressure_holds_with_a_small_first_step():
    sim = Simulation(_column(0.0025, 0.2, {"dt_start": _start(0.0025)}, initial_pressure="zero"), device=DEVICE)
    assert sim.solver.dt_start == pytest.approx(0.01 * np.sqrt(sim.model.params.h_max / G), rel=1e-3)
    steps = _holds(sim)
    assert steps[0].dt == pytest.approx(sim.solver.dt_start, rel=1e-5)


def test_tall_column_explodes_from_zero_pressure_with_the_default_first_step():
    """Zero initial pressure and the first step at dt_max: the check above catches it."""
    sim = Simulation(_column(0.0025, 0.2, initial_pressure="zero"), device=DEVICE)
    sim.advance(0.02)
    assert _max_speed(sim) > 5 * np.sqrt(2 * G * H)


def test_step_starts_small_and_grows_by_at_most_dt_growth():
    sim = Simulation(_column(0.02, 0.2, {"dt_growth": 1.2, "dt_start": _start(0.02)}), device=DEVICE)
    dts = [sim.step().dt for _ in range(30)]  # host steps: no frame end to fit
    assert dts[0] == pytest.approx(_start(0.02), rel=1e-5)
    ratio = np.array(dts[1:]) / np.array(dts[:-1])
    assert np.all(ratio <= 1.2 * (1 + 1e-5))
    assert ratio.max() == pytest.approx(1.2, rel=1e-5)  # it does grow while the solves converge
    assert max(dts) == pytest.approx(sim.scene.solver.dt_max, rel=1e-5)  # up to dt_max (CFL: v_floor)


def test_unconverged_solve_halves_the_next_step():
    """A solve that ends at max_iterations (here: 2 iterations, an unreachable tolerance)."""
    sim = Simulation(_column(0.02, 0.2, {"dt_start": 0.004, "tolerance": 1e-9, "min_iterations": 2, "max_iterations": 2}), device=DEVICE)
    steps = [sim.step() for _ in range(4)]
    assert all(s.iterations == 2 for s in steps)
    assert [s.dt for s in steps] == pytest.approx([0.004, 0.002, 0.001, 0.0005], rel=1e-5)


@pytest.mark.parametrize(
    "iterations, expected",
    [
        (100, 0.5 * 0.010),  # at max_iterations: half this step
        (60, 0.8 * 0.010),  # a busy solve (>= half of max_iterations): 0.8 x this step
        (50, 0.8 * 0.010),
        (49, 1.1 * 0.012),  # otherwise the cap grows by dt_growth
        (2, 1.1 * 0.012),
    ],
)
def test_next_step_cap_follows_the_solve(iterations, expected):
    """dt_control_kernel's three cases, launched directly: this step 10 ms, its cap 12 ms, max_iterations 100.

    The busy case exists because at CFL 1.0 the geyser's solves climbed to 80-93 iterations
    before one diverged at max_iterations and broke the run (docs/performance.md, session 9)."""
    import warp as wp

    from warp_asph import iisph

    it = wp.array([iterations], dtype=wp.int32, device=DEVICE)
    dt = wp.array([0.010], dtype=float, device=DEVICE)
    cap = wp.array([0.012], dtype=float, device=DEVICE)
    warm = wp.array([1.0], dtype=float, device=DEVICE)
    wp.launch(iisph.dt_control_kernel, dim=1, inputs=[it, 100, 1.1, 0.5, dt], outputs=[cap, warm], device=DEVICE)
    assert cap.numpy()[0] == pytest.approx(expected, rel=1e-6)
    assert warm.numpy()[0] == pytest.approx(0.5)  # the warm start's share after the first solve


def test_cfl_step_is_the_minimum_over_every_particle():
    """cfl_kernel's 256 partial minima (iisph.slots_min): the step is cfl min_i h_i / max(|v_i|, v_floor)
    (SPEC 5) over every particle, the fastest one included wherever it sits in the arrays."""
    scene = _column(0.01, 0.2, solver={"dt_max": 1.0, "dt_start": 1.0, "dt_min": 1e-9})
    sim = Simulation(scene, device=DEVICE)
    n = sim.particle_count
    rng = np.random.default_rng(3)
    for k in (0, 7, n // 2 + 5, n - 1):  # the fastest particle in different slots
        v = rng.normal(0.0, 0.3, (n, 2)).astype(np.float32)
        v[k] = (5.0, -3.0)
        sim.set_velocity(v)
        sim.solver.dt_cap.fill_(1.0)
        dt = sim.solver.compute_dt(sim.state)
        cfg = scene.solver
        h = sim.state.numpy("h")[:n].astype(np.float64)
        speed = np.maximum(np.linalg.norm(v.astype(np.float64), axis=1), cfg.velocity_floor)
        expected = cfg.cfl * np.min(h / speed)
        assert dt == pytest.approx(expected, rel=1e-6), (k, dt, expected)


def test_device_loop_lists_grow_with_headroom():
    """Solver.advance_to grows the pair lists to LIST_GROWTH x the frame's count, not to the
    1.5 x headroom itself: growing to exactly 1.5 x reallocated them, and on CUDA re-captured the
    step's graph (tens of ms), in every frame whose pair count had risen (docs/performance.md,
    session 12).  A collapsing column, 20 frames from short lists: reallocated at most twice."""
    from warp_asph import solver as solver_mod

    sim = Simulation(_column(0.01, 0.2), device=DEVICE)
    nl = sim.solver.nl
    sim.advance(0.01)
    # start from lists too short for the next frame, as after a change of particle counts
    nl.pair_capacity = 0
    nl.reserve(nl.capacity, 1)
    caps = [nl.pair_capacity]
    for _ in range(20):
        sim.advance(0.01)
        caps.append(nl.pair_capacity)
        # the headroom the device loop needs is there at every frame start
        assert nl.pair_capacity >= min(solver_mod.LIST_HEADROOM * int(nl.total.numpy()[0]) * 0.99, nl.capped_pairs(2**31, sim.particle_count))
    grows = sum(1 for a, b in zip(caps, caps[1:]) if b != a)
    print("pair capacities:", sorted(set(caps)))
    assert grows <= 2, caps
