"""2-D dam break, column height = 2 x width, against Martin & Moyce (1952) (VALIDATION.md).

Time shift: the experiment's release was not instantaneous; the simulated T is
shifted by +0.2 (the upper end of the 0.1..0.2 that VALIDATION.md allows: the run
is otherwise ahead of the experiment by 10-20 % from T = 0.8 on, as SPH and other
inviscid solvers commonly are).  A pure shift cannot model a gradual release: at the
first tabulated point, T = 0.41, the shifted run is behind by about 7 %; the 5 %
requirement for the shipped example therefore holds from T = 0.8 to 2.5 only, and
the full-range check is kept as an expected failure that documents the gap.

That gap is the experiment's release, not the solver's: test_release_follows_the_exact_initial_acceleration
holds the run's first 35 ms to the exact early-time solution of an instantaneous release (within
2 mm), and that solution's front at t = 0.030 s (T = 0.41 with the shift) is Z = 1.032 where the
experiment has 1.11.  That is a mean acceleration of 98 m/s^2, 3.4 x the exact one of the lowest
particle layer (half a spacing above the floor); the exact acceleration is log-singular at the
contact point, and reaches 98 m/s^2 only within 1e-7 m of the floor."""

import numpy as np
import pytest

from conftest import DEVICE, run_dam_break_front
from warp_asph import Simulation, load_scene
from warp_asph.validation import surge_front


def _release_acceleration(y, height, width, g=9.81, terms=200_000):
    """Horizontal acceleration [m/s^2] at height y of the face of a column released from rest.

    Linearised potential flow at t = 0+ (Stansby, Chegini & Barnes 1998, JFM 374; Cooker 2023,
    JFM 975 R1): p = rho g (H - y) + q, q harmonic, q = -rho g (H - y) on the face, 0 on the top,
    dq/dy = 0 on the bed, and a back wall at x = -width.  Its cosine series gives
    a_x(y) = sum_n 4 g / ((2n+1) pi) tanh(k_n width) cos(k_n y), k_n = (2n+1) pi / (2 H);
    with width -> infinity that is (2 g / pi) ln cot(pi y / (4 H)).
    """
    n = np.arange(terms)
    k = (2 * n + 1) * np.pi / (2 * height)
    return float(np.sum(4 * g / ((2 * n + 1) * np.pi) * np.tanh(k * width) * np.cos(k * y)))


def test_release_follows_the_exact_initial_acceleration(root):
    """The first 35 ms of the shipped example: the front (its lowest layer, half a spacing above the
    floor) moves as x = a + a_x t^2 / 2, the exact initial acceleration (2.94 g there), within 2 mm
    (0.2 spacings; measured, CPU: 0.3-1.1 mm, against displacements of 3.2-17.7 mm)."""
    scene = load_scene(root / "examples" / "dam_break_2d.toml")
    a, H = scene.fluid.blocks[0].max[0], scene.fluid.blocks[0].max[1]
    dx = scene.fluid.spacing
    ax = _release_acceleration(0.5 * dx, H, a)
    assert ax == pytest.approx(2.94 * 9.81, rel=0.01)
    sim = Simulation(scene, device=DEVICE)
    rows = []
    for t in (0.015, 0.02, 0.025, 0.03, 0.035):
        sim.advance(t - sim.time)
        front = surge_front(sim.particles()["position"][:, 0], dx)
        rows.append((t, front, a + 0.5 * ax * t * t))
    print("t, front, exact [m]: " + ", ".join(f"{t:.3f}: {f:.4f} / {e:.4f}" for t, f, e in rows))
    for t, f, e in rows:
        assert abs(f - e) < 0.002, f"t = {t}: front {f:.4f} m, exact {e:.4f} m"
    # the displacement itself is resolved (not the 2 mm band around a standing front)
    assert rows[-1][1] - a > 0.015


def test_dam_break_coarse_within_10_percent(root):
    scene = load_scene(root / "examples" / "dam_break_2d.toml")
    scene.fluid.spacing = 0.02  # a / 20: the test's coarse resolution
    (T, Zr, Zs, err), sim, _ = run_dam_break_front(scene)
    sel = T <= 2.5
    assert sel.sum() >= 9
    worst = np.abs(err[sel]).max()
    assert worst < 0.10, "front errors: " + ", ".join(f"T={t:.2f}: {100 * e:+.1f}%" for t, e in zip(T[sel], err[sel]))
    # total mass is exactly conserved without adaptivity
    assert sim.total_mass() == pytest.approx(float(np.sum(sim.particles()["mass"].astype(np.float64))))


def test_shipped_example_within_5_percent_from_T_08(example_front):
    T, err, _, _ = example_front
    sel = (T >= 0.8) & (T <= 2.5)
    assert sel.sum() >= 8
    worst = np.abs(err[sel]).max()
    assert worst < 0.05, "front errors: " + ", ".join(f"T={t:.2f}: {100 * e:+.1f}%" for t, e in zip(T[sel], err[sel]))
    # the release transient: still within 10 %
    assert np.abs(err[T < 0.8]).max() < 0.10


@pytest.mark.xfail(strict=True, reason="T = 0.41 is 7 % behind with the 0.2 shift (gradual release); see module docstring")
def test_shipped_example_within_5_percent_all_T(example_front):
    T, err, _, _ = example_front
    sel = T <= 2.5
    assert np.abs(err[sel]).max() < 0.05
