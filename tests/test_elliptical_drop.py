"""Monaghan's (1994) elliptical drop (VALIDATION.md): a free-surface flow without gravity or walls
whose semi-axes follow an exact ODE for an incompressible inviscid fluid
(validation.elliptical_drop_axes).  The shipped example (R = 0.1 m, A0 = 10 1/s, spacing R/40,
jitter 0.15) to A0 t = 0.8, where the drop is 4:1; uniform and adaptive."""

from pathlib import Path

from conftest import DEVICE
import numpy as np
import pytest

from warp_asph import Simulation, load_scene
from warp_asph.scene import Sphere, shape_velocity
from warp_asph.validation import ellipse_semi_axes, elliptical_drop_axes

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "elliptical_drop_2d.toml"
FRAMES = 8


def _scene(spacing=None, jitter=None, ratio=None):
    scene = load_scene(EXAMPLE)
    if spacing is not None:
        scene.fluid.spacing = spacing
    if jitter is not None:
        scene.fluid.jitter = jitter
    if ratio is not None:
        scene.adaptivity.enabled = True
        scene.adaptivity.ratio = float(ratio)
    return scene


def _run(scene):
    """Relative errors of the semi-axes against the exact ones and a b / R^2, per frame of A0 t = 0.1;
    and the masses at the start and the end."""
    sp = scene.fluid.spheres[0]
    a0, radius = -sp.velocity_gradient[0][0], sp.radius
    sim = Simulation(scene, device=DEVICE)
    m0 = sim.particles()["mass"].astype(np.float64).sum()
    rows = []
    for _ in range(FRAMES):
        sim.advance(scene.simulation.end_time / FRAMES)
        p = sim.particles()
        a, b = ellipse_semi_axes(p["position"][:, :2], p["mass"])
        ae, be = elliptical_drop_axes(a0, radius, sim.time)
        rows.append((sim.time, a / ae - 1.0, b / be - 1.0, a * b / radius**2))
        print(f"t {sim.time:.3f} s: a {a:.5f} (exact {ae:.5f}, {100 * (a / ae - 1):+.2f} %), b {b:.5f} (exact {be:.5f}, "
              f"{100 * (b / be - 1):+.2f} %), a b / R^2 {a * b / radius**2:.4f}, {sim.particle_count} particles")
    return np.array(rows), m0, sim.particles()["mass"].astype(np.float64).sum()


@pytest.fixture(scope="module")
def example_run():
    return _run(_scene())


def test_exact_solution_keeps_the_area_and_matches_a_closed_form_start():
    # a b = R^2 by construction; the start: da/dt = -A0 R, and A'(0) = 0, so a = R (1 - A0 t + (A0 t)^2 / 2 + O(t^3))
    a, b = elliptical_drop_axes(10.0, 0.1, 0.001)
    assert a * b == pytest.approx(0.01, rel=1e-12)
    assert a == pytest.approx(0.1 * (1 - 0.01 + 0.5 * 0.01**2), rel=2e-6)
    # the end of the shipped example, against the integrator at 4 x the steps
    assert elliptical_drop_axes(10.0, 0.1, 0.08) == pytest.approx(elliptical_drop_axes(10.0, 0.1, 0.08, steps_per_unit=16000), rel=1e-10)


def test_ellipse_axes_of_a_uniformly_filled_ellipse():
    # a fine lattice clipped to an ellipse of semi-axes 0.05 and 0.2, rotated by 30 degrees
    g = np.arange(-0.2, 0.2, 0.0005)
    x = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    x = x[(x[:, 0] / 0.05) ** 2 + (x[:, 1] / 0.2) ** 2 <= 1.0]
    c, s = np.cos(np.pi / 6), np.sin(np.pi / 6)
    a, b = ellipse_semi_axes(x @ np.array([[c, s], [-s, c]]) + 0.3, np.ones(len(x)))
    assert a == pytest.approx(0.05, rel=2e-3) and b == pytest.approx(0.2, rel=2e-3)


def test_velocity_gradient_seeds_the_linear_field():
    sp = Sphere((0.2, -0.1), 0.1, (1.0, 0.0), ((-10.0, 0.0), (0.0, 10.0)))
    v = shape_velocity(sp, np.array([[0.2, -0.1], [0.3, 0.0]]))
    assert np.allclose(v, [[1.0, 0.0], [0.0, 1.0]])
    # without jitter (a jittered particle keeps its lattice point's velocity: jitter_positions)
    sim = Simulation(_scene(spacing=0.01, jitter=0.0), device=DEVICE)
    p = sim.particles()
    assert np.allclose(p["velocity"][:, 0], -10.0 * p["position"][:, 0], atol=2e-6)
    assert np.allclose(p["velocity"][:, 1], 10.0 * p["position"][:, 1], atol=2e-6)


def test_elliptical_drop_follows_the_exact_semi_axes(example_run):
    """Uniform, R/40, jitter 0.15 (the example): both semi-axes within 1.5 % of the exact ones at every
    frame up to A0 t = 0.8 (measured: at most 0.7 %, the minor axis at the end; seeded on the plain
    square lattice it ends 5.0 % too wide, docs/validation.md), and the area a b within 1.5 %."""
    rows, m0, m1 = example_run
    assert np.abs(rows[:, 1:3]).max() < 0.015, rows
    assert np.abs(rows[:, 3] - 1.0).max() < 0.015, rows
    assert m1 == pytest.approx(m0, rel=1e-12)


def test_elliptical_drop_converges_with_resolution(example_run):
    """Halving the spacing (R/20 -> R/40) cuts the worst semi-axis error at least by half
    (measured: 4.0 % -> 0.7 %)."""
    coarse, _, _ = _run(_scene(spacing=0.005))
    fine = example_run[0]
    worst = lambda r: np.abs(r[:, 1:3]).max()
    assert worst(fine) < 0.5 * worst(coarse), (worst(coarse), worst(fine))


@pytest.mark.parametrize("ratio", [10, 100])
def test_adaptive_elliptical_drop(ratio):
    """Adaptive at the example's finest spacing (R/40) and jitter: both semi-axes within 2.5 % at
    every frame (measured: at most 1.4 % at 1:10 and 1.6 % at 1:100 with 1,941-1,960 and
    1,840-1,855 particles, against 5,024 uniform), and the mass kept to rounding through the
    splits, merges and redistributions."""
    rows, m0, m1 = _run(_scene(ratio=ratio))
    assert np.abs(rows[:, 1:3]).max() < 0.025, rows
    assert m1 == pytest.approx(m0, rel=1e-6)


def test_adaptive_drop_at_rest_stays_at_rest():
    """The example's drop without its velocity field, adaptive 1:10, for 0.2 s: nothing should move
    (no gravity, no walls).  The adaptive sample's excess density where sizes meet (up to 3.5 %)
    is the operations' offset from the start (Adaptivity.offset_seed_compression): measured mean
    speed 2.2 mm/s, largest 8 mm/s, area +0.7 %.  Left to the first pressure solve, the excess
    was removed by an expansion: 28 mm/s on the mean and +14 % of area after 0.2 s."""
    scene = _scene(ratio=10, jitter=0.0)
    scene.fluid.spheres[0].velocity_gradient = None
    sim = Simulation(scene, device=DEVICE)
    p = sim.particles()
    a0, b0 = ellipse_semi_axes(p["position"][:, :2], p["mass"])
    sim.advance(0.2)
    p = sim.particles()
    a, b = ellipse_semi_axes(p["position"][:, :2], p["mass"])
    speed = np.linalg.norm(p["velocity"], axis=1)
    print(f"mean speed {speed.mean():.4f} m/s, max {speed.max():.4f} m/s, area {a * b / (a0 * b0):.4f} of the start")
    assert speed.mean() < 0.005 and speed.max() < 0.02
    assert a * b / (a0 * b0) == pytest.approx(1.0, abs=0.015)


@pytest.mark.parametrize("adaptive", [False, True], ids=["uniform", "adaptive"])
def test_jitter_is_bounded_seeded_and_stays_out_of_walls(adaptive):
    """[fluid] jitter: every particle within +-jitter of its own spacing of its lattice point on each
    axis, the same particles every time, none outside the domain or inside an obstacle, and the
    mass unchanged.  A block against two walls and an obstacle beside it, whose face lies 0.1 spacings
    from the nearest lattice points (so that jitter would carry some of them in)."""
    from warp_asph.scene import parse_scene
    from warp_asph.simulation import jitter_positions, lattice_density_factor, seed_particles
    from warp_asph.kernels import ETA

    doc = {
        "simulation": {"dimension": 2, "domain_min": [0.0, 0.0], "domain_max": [0.5, 0.4]},
        "fluid": {"spacing": 0.02, "jitter": 0.25, "block": [{"min": [0.0, 0.0], "max": [0.292, 0.3]}]},
        "obstacle": [{"min": [0.292, 0.0], "max": [0.34, 0.1]}],
    }
    if adaptive:
        doc["adaptivity"] = {"enabled": True, "ratio": 10.0}
    scene = parse_scene(doc)
    data = seed_particles(scene)
    moved = jitter_positions(scene, data)
    again = jitter_positions(scene, data)
    assert np.array_equal(moved["x"], again["x"])
    spacing = (data["m"] * lattice_density_factor(2, ETA[2]) / 1000.0) ** 0.5
    d = np.abs(moved["x"][:, :2] - data["x"][:, :2])
    assert np.all(d <= 0.25 * spacing[:, None] * (1 + 1e-9))
    assert np.mean(d.max(axis=1) > 0.05 * spacing) > 0.5  # most particles did move
    x = moved["x"][:, :2]
    assert np.all((x > 0.0) & (x < [0.5, 0.4]))
    assert not np.any((x[:, 0] >= 0.292) & (x[:, 0] <= 0.34) & (x[:, 1] <= 0.1))
    if not adaptive:  # the lattice column 0.1 spacings from the face: some kept their lattice point
        near = (data["x"][:, 0] > 0.285) & (data["x"][:, 1] < 0.1)
        assert near.any() and np.any(moved["x"][near, 0] == data["x"][near, 0])
    assert np.array_equal(moved["m"], data["m"]) and moved["x"].shape == data["x"].shape


@pytest.mark.parametrize("adaptive", [False, True], ids=["uniform", "adaptive"])
def test_velocity_gradient_in_3d_blocks(adaptive):
    """3-D, a block with a rotation about z around its centre (v = omega x (x - c)) next to a block at
    rest: every seeded particle gets the field of the first shape it lies in, in both seeders."""
    from warp_asph.scene import parse_scene
    from warp_asph.simulation import seed_particles

    w = 4.0
    doc = {
        "simulation": {"dimension": 3, "domain_min": [0.0, 0.0, 0.0], "domain_max": [0.8, 0.4, 0.4]},
        "fluid": {"spacing": 0.04, "block": [
            {"min": [0.0, 0.0, 0.0], "max": [0.4, 0.4, 0.4], "velocity": [0.0, 0.0, 0.5], "velocity_gradient": [[0.0, -w, 0.0], [w, 0.0, 0.0], [0.0, 0.0, 0.0]]},
            {"min": [0.4, 0.0, 0.0], "max": [0.8, 0.4, 0.4]},
        ]},
    }
    if adaptive:
        doc["adaptivity"] = {"enabled": True, "ratio": 8.0}
    scene = parse_scene(doc)
    data = seed_particles(scene)
    x, v = data["x"], data["v"]
    first = x[:, 0] <= 0.4
    d = x[first] - [0.2, 0.2, 0.2]
    want = np.stack([-w * d[:, 1], w * d[:, 0], np.full(len(d), 0.5)], axis=1)
    assert first.sum() > 100 and (~first).sum() > 100
    assert np.allclose(v[first], want, atol=1e-9)
    assert np.allclose(v[~first], 0.0)
