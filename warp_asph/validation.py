"""Reference data of ../shared/VALIDATION.md and the measurements compared against it."""

from __future__ import annotations

import numpy as np

#: Martin & Moyce (1952), n^2 = 2: surge front Z = x_front / a against T = t sqrt(2 g / a)
MARTIN_MOYCE_FRONT_T = np.array([0.41, 0.84, 1.19, 1.43, 1.63, 1.83, 1.98, 2.20, 2.32, 2.51, 2.65, 2.83, 2.98, 3.11, 3.33])
MARTIN_MOYCE_FRONT_Z = np.array([1.11, 1.22, 1.44, 1.67, 1.89, 2.11, 2.33, 2.56, 2.78, 3.00, 3.22, 3.44, 3.67, 3.89, 4.11])
#: residual column height H = eta / (n^2 a) against tau = t sqrt(g / a)
MARTIN_MOYCE_HEIGHT_TAU = np.array([0.56, 0.77, 0.93, 1.08, 1.28, 1.46, 1.66, 1.84, 2.00, 2.21, 2.45, 2.70, 3.06, 3.44, 4.20, 5.25, 7.40])
MARTIN_MOYCE_HEIGHT_H = np.array([0.94, 0.89, 0.83, 0.78, 0.72, 0.67, 0.61, 0.56, 0.50, 0.44, 0.39, 0.33, 0.28, 0.22, 0.17, 0.11, 0.06])


def surge_front(x: np.ndarray, spacing: np.ndarray | float, x_wall: float = 0.0) -> float:
    """Front of the contiguous fluid along x (VALIDATION.md: robust to stray particles).

    Sort the particles' x; the front is where the first gap wider than two local
    spacings opens beyond the bulk, plus half a spacing (the particle's extent).
    """
    x = np.asarray(x, dtype=np.float64) - x_wall
    sp = np.broadcast_to(np.asarray(spacing, dtype=np.float64), x.shape)
    order = np.argsort(x)
    xs, ss = x[order], sp[order]
    gaps = np.diff(xs)
    big = np.nonzero(gaps > 2.0 * ss[1:])[0]
    # ignore gaps in the left half of the fluid (there are none in a collapsing column)
    big = big[xs[big] > np.median(xs)]
    k = big[0] if len(big) else len(xs) - 1
    return float(xs[k] + 0.5 * ss[k])


def front_errors(times, fronts, a: float, g: float = 9.81, shift: float = 0.0):
    """Relative errors of the front against Martin & Moyce at the tabulated T (interpolating the run).

    times [s], fronts [m] (distance from the wall the column stood against), a the column width [m].
    shift: the experiment's release delay added to the run's T (VALIDATION.md).
    Returns (T, Z_ref, Z_sim, rel_err) for the reference points inside the run.
    """
    T = np.asarray(times) * np.sqrt(2.0 * g / a) + shift
    Z = np.asarray(fronts) / a
    inside = (MARTIN_MOYCE_FRONT_T >= T.min()) & (MARTIN_MOYCE_FRONT_T <= T.max())
    Tr = MARTIN_MOYCE_FRONT_T[inside]
    Zr = MARTIN_MOYCE_FRONT_Z[inside]
    Zs = np.interp(Tr, T, Z)
    return Tr, Zr, Zs, (Zs - Zr) / Zr


def run_dam_break_front(scene, device=None, t_end_T: float = 2.6, shift: float = 0.2, frame: float = 0.01, sim=None):
    """Run a 2-D dam break scene, measuring the surge front every ``frame`` seconds.

    The column is the scene's first fluid block, standing against the wall x = 0.
    Runs until T = t_end_T (Martin & Moyce's T = t sqrt(2 g / a), before the shift)
    or until the solver reports a non-finite density error.  ``sim``: a fresh
    Simulation of ``scene`` to run instead of making one (to time the run apart from the seeding).
    Returns (front_errors(...), sim, mean particle count over the frames).
    """
    from .simulation import Simulation

    a = scene.fluid.blocks[0].max[0] - scene.fluid.blocks[0].min[0]
    g = -scene.simulation.gravity[1]
    if sim is None:
        sim = Simulation(scene, device=device)
    p = sim.particles()
    ts, fs, ns = [0.0], [surge_front(p["position"][:, 0], 2 * p["radius"])], []
    t_end = t_end_T / np.sqrt(2 * g / a)
    while sim.time < t_end - 1e-9:
        steps = sim.advance(frame)
        p = sim.particles()
        if (steps and not np.isfinite(steps[-1].avg_density_error)) or not np.all(np.isfinite(p["position"])) or sim.solver.stalled:
            break
        ts.append(sim.time)
        fs.append(surge_front(p["position"][:, 0], 2 * p["radius"]))
        ns.append(sim.particle_count)
    return front_errors(ts, fs, a, g=g, shift=shift), sim, float(np.mean(ns)) if ns else float(sim.particle_count)


def elliptical_drop_axes(a0_rate: float, radius: float, t: float, steps_per_unit: int = 4000) -> tuple[float, float]:
    """Semi-axes (a, b) at time t [s] of Monaghan's (1994) elliptical drop (VALIDATION.md): a disc of
    radius R with u = -A0 x, v = A0 y, no gravity.  Incompressible and inviscid:
    a b = R^2, da/dt = -A a, dA/dt = A^2 (a^2 - b^2) / (a^2 + b^2), a(0) = b(0) = R, A(0) = A0;
    integrated with classical Runge-Kutta, steps_per_unit steps per unit of A0 t (the error is
    below 1e-9 relative at A0 t = 1)."""
    n = max(1, int(np.ceil(steps_per_unit * abs(a0_rate) * t)))
    dt = t / n
    r2 = radius * radius

    def rate(a, big_a):
        b = r2 / a
        return -big_a * a, big_a * big_a * (a * a - b * b) / (a * a + b * b)

    a, big_a = float(radius), float(a0_rate)
    for _ in range(n):
        k1 = rate(a, big_a)
        k2 = rate(a + 0.5 * dt * k1[0], big_a + 0.5 * dt * k1[1])
        k3 = rate(a + 0.5 * dt * k2[0], big_a + 0.5 * dt * k2[1])
        k4 = rate(a + dt * k3[0], big_a + dt * k3[1])
        a += dt / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
        big_a += dt / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
    return a, r2 / a


def ellipse_semi_axes(x, m) -> tuple[float, float]:
    """Semi-axes (smaller, larger) of the uniform ellipse with the same mass-weighted second moments
    as the particles x (n, 2) of masses m: a uniform ellipse of semi-axes a, b has principal
    variances a^2 / 4 and b^2 / 4.  Robust against single particles off the surface, and exact for
    a uniform density however the particles are arranged inside."""
    x = np.asarray(x, dtype=np.float64)
    w = np.asarray(m, dtype=np.float64)
    c = (w[:, None] * x).sum(0) / w.sum()
    d = x - c
    cov = (w[:, None, None] * d[:, :, None] * d[:, None, :]).sum(0) / w.sum()
    lo, hi = np.linalg.eigvalsh(cov)
    return 2.0 * float(np.sqrt(lo)), 2.0 * float(np.sqrt(hi))
