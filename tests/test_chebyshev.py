"""Chebyshev-accelerated pressure sweeps ([solver] chebyshev, iisph.chebyshev_weight).

The accelerated iteration stops on the same criterion as the plain one (SPEC 5: the average
density error at most the tolerance), so on a moving scene it must give the same physics in
fewer sweeps.  Where it must not be used is recorded too: a deep pool settling under gravity
keeps jittering with it (docs/validation.md, sessions 19-20)."""

import numpy as np
import pytest
import warp as wp

from conftest import DEVICE
from warp_asph import Simulation, load_scene
from warp_asph import iisph
from warp_asph.validation import run_dam_break_front


@wp.kernel
def _weights_kernel(rho_s: float, start: int, out: wp.array(dtype=float)):
    w = float(1.0)
    for s in range(1, out.shape[0] + 1):
        w = iisph.chebyshev_weight(s, rho_s, start, w)
        out[s - 1] = w


def _weights(rho_s, start, n=40):
    out = wp.zeros(n, dtype=float, device=DEVICE)
    wp.launch(_weights_kernel, dim=1, inputs=[rho_s, start], outputs=[out], device=DEVICE)
    return out.numpy().astype(np.float64)


@pytest.mark.parametrize("rho_s,start", [(0.95, 1), (0.9, 3), (0.99, 2)])
def test_chebyshev_weights_follow_the_recurrence(rho_s, start):
    """w = 1 for the first ``start`` sweeps, 2 / (2 - rho^2), then 4 / (4 - rho^2 w), tending to
    the optimal SOR factor 2 / (1 + sqrt(1 - rho^2)) (Golub & Varga 1961)."""
    w = _weights(rho_s, start)
    assert np.all(w[:start] == 1.0)
    ref = [2.0 / (2.0 - rho_s**2)]
    while len(ref) < len(w) - start:
        ref.append(4.0 / (4.0 - rho_s**2 * ref[-1]))
    assert w[start:] == pytest.approx(ref, rel=1e-6)
    limit = 2.0 / (1.0 + np.sqrt(1.0 - rho_s**2))
    assert np.all(np.diff(w[start + 1 :]) <= 1e-7)  # falls monotonically after the second weight
    assert w[-1] == pytest.approx(limit, rel=0.02 if rho_s < 0.99 else 0.1)


def test_chebyshev_off_is_the_plain_sweep():
    assert np.all(_weights(0.0, 1) == 1.0)


def _front_run(scene):
    """run_dam_break_front on DEVICE, keeping every step's record: (T, front errors, steps, sim)."""
    sim = Simulation(scene, device=DEVICE)
    steps = []
    advance = sim.advance

    def counted(seconds):
        st = advance(seconds)
        steps.extend(st)
        return st

    sim.advance = counted
    (T, Zr, Zs, err), sim, _ = run_dam_break_front(scene, DEVICE, sim=sim)
    return T, err, steps, sim


def _dam_break(root, chebyshev: float):
    scene = load_scene(root / "examples" / "dam_break_2d.toml")
    scene.fluid.spacing = 0.02  # a / 20, the coarse test's resolution
    scene.solver.chebyshev = chebyshev
    return _front_run(scene)


def test_chebyshev_dam_break_same_front_in_fewer_sweeps(root):
    """The coarse 2-D dam break with rho_s = 0.95 against the plain sweeps, the same run otherwise:
    the front within 10 % of Martin & Moyce for T <= 2.5 and within 2 points of the plain run's,
    every step's average density error at most the tolerance, and at most 0.75 x the plain run's
    sweeps per simulated second (measured, CPU: see docs/performance.md, session 19)."""
    T0, e0, s0, _ = _dam_break(root, 0.0)
    T1, e1, s1, sim = _dam_break(root, 0.95)
    sel = T1 <= 2.5
    assert sel.sum() >= 9 and np.array_equal(T0, T1)
    print("fronts plain / chebyshev: " + ", ".join(f"T={t:.2f}: {100 * a:+.1f} / {100 * b:+.1f}%" for t, a, b in zip(T1[sel], e0[sel], e1[sel])))
    assert np.abs(e1[sel]).max() < 0.10
    assert np.abs(e1[sel] - e0[sel]).max() < 0.02
    tol = sim.scene.solver.tolerance
    assert max(s.avg_density_error for s in s1) <= tol * 1.0001
    sweeps0, sweeps1 = sum(s.iterations for s in s0), sum(s.iterations for s in s1)
    print(f"sweeps: plain {sweeps0} in {len(s0)} steps, chebyshev {sweeps1} in {len(s1)} steps")
    assert sweeps1 <= 0.75 * sweeps0


def test_chebyshev_090_resting_tank_is_hydrostatic():
    """The 2-D tank of test_hydrostatic with rho_s = 0.90, the value the GPU measured fastest
    (docs/performance.md, session 20), and the default start (2 plain sweeps): every layer deeper
    than 2 h within 5 % of rho_0 g d over 25 snapshots after settling.  Measured (CPU): 1.002-1.040
    at 9.2 sweeps per step (0.984-1.022 at 8.6 with start 1), against 0.991-1.028 at 19.4 with
    the plain sweeps.  With rho_s = 0.95 the deep layers came out 5-12 %
    high on the CPU (1.047-1.118 in three runs) and within 5 % on an H100 (session 20's CUDA
    tests): rho_s = 0.95 overshoots this tank's slow modes, so it is no longer what the
    documentation suggests."""
    from test_hydrostatic import _layer_ratios, _tank
    from warp_asph.scene import parse_scene

    doc, H, t_settle = _tank(2)
    doc["solver"] = {"chebyshev": 0.9}
    scene = parse_scene(doc)
    sim = Simulation(scene, device=DEVICE)
    sim.advance(t_settle)
    snaps = []
    for _ in range(25):
        sim.advance(0.02)
        snaps.append(sim.particles())
    h = sim.state.numpy("h").max()
    rows = _layer_ratios(scene, sim, H, snaps)
    assert sum(1 for d, *_ in rows if d > 2 * h) >= 3
    assert all(abs(r - 1.0) < 0.05 for d, r, _, _ in rows if d > 2 * h), rows


def _adaptive_dam_break(root, chebyshev: float):
    scene = load_scene(root / "examples" / "dam_break_2d_adaptive.toml")
    scene.fluid.spacing = 0.005  # finer than the example, at 1:100: splits from the start on
    scene.adaptivity.ratio = 100.0
    scene.solver.chebyshev = chebyshev
    T, err, steps, sim = _front_run(scene)
    return T, err, sum(s.splits for s in steps), sim.state.n


def test_chebyshev_adaptive_dam_break_splits_as_the_plain_sweeps(root):
    """The 2-D adaptive dam break at 1:100 (finest spacing 5 mm) with rho_s = 0.90 and the default
    start against the plain sweeps: as many splits (at most 2 x + 4), the particle count within
    0.5 %, the front within 10 % of Martin & Moyce for T <= 2.5.  Measured (CPU): 7 splits and
    2,679 particles against 8 and 2,680.  With chebyshev_start = 1, most steps (the minimum two
    sweeps) ended on an extrapolated sweep: 36 splits and 2,709 particles here; on the GPU at
    2.5 mm 6,191 splits against 62 and the worst front 14.2 % against 6.7 %, at 1.25 mm 49 %
    (docs/performance.md, session 20)."""
    T0, e0, s0, n0 = _adaptive_dam_break(root, 0.0)
    T1, e1, s1, n1 = _adaptive_dam_break(root, 0.9)
    print(f"splits plain {s0}, chebyshev {s1}; particles {n0}, {n1}")
    sel = T1 <= 2.5
    assert sel.sum() >= 9
    assert s1 <= 2 * s0 + 4
    assert abs(n1 - n0) <= 0.005 * n0
    assert np.abs(e1[sel]).max() < 0.10


@pytest.mark.xfail(strict=True, reason="a deep settling pool: the accelerated sweeps keep it jittering (docs/validation.md, session 20); chebyshev is off by default")
def test_chebyshev_deep_tank_with_wall_relaxation_comes_to_rest():
    """test_hydrostatic's deep coarse tank (20 particles deep, wall_density_relaxation = 0.5),
    which comes to rest with the plain sweeps, with rho_s = 0.90: the same limits (p99 under
    0.01 sqrt(g H), mean under 0.003 sqrt(g H), largest under 0.1 sqrt(g H)).  Measured (CPU):
    it keeps moving, the p99 speed 0.075 m/s against the 0.024 m/s limit; with one or two plain
    sweeps after each accelerated convergence 0.069 and 0.130 m/s; on an H100 (session 20's CUDA
    tests) p99 0.088 m/s."""
    from test_hydrostatic import _deep_tank, _settle_deep_tank

    scene = _deep_tank(wall_density_relaxation=0.5, chebyshev=0.9)
    p99, mean, vmax, c, steps = _settle_deep_tank(scene)
    print(f"p99 {p99:.4f} mean {mean:.4f} max {vmax:.4f} m/s (c = {c:.3f} m/s)")
    assert p99 < 0.01 * c and mean < 0.003 * c and vmax < 0.1 * c
