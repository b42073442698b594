"""Hydrostatic initial pressure: the first pressure solve's starting guess (setup only, host).

IISPH builds pressure by Jacobi sweeps, each of which carries information about one
neighbour shell (SPEC 5).  A column released from rest with p = 0 must build its whole
hydrostatic pressure within its first steps; a column 320 particles tall (2.5 mm spacing)
took its first 5 ms steps with the floor layers compressed by 6.5 % after the solve had
stopped on the average error, and exploded in the next frame (docs/validation.md, "Step
control").  Fluid that rests on a wall or an obstacle was at hydrostatic pressure before the
scene's t = 0 (whatever held it), so the first solve starts from p = rho_0 |g| d, d the
depth below the free surface straight above, and iterates to the tolerance from there.  Fluid
that is not supported (a drop in the air, the upper part of a column over an air gap) starts
at p = 0, the pressure of free fall.  WCSPH codes seed the same state (DualSPHysics: the
still-water level of the hydrostatic initial density).

The scene's particles are binned into vertical columns (along -g) one coarsest spacing wide;
within a column, particles closer than two spacings along g form one contiguous run of
fluid.  A run is supported where a point 1.5 spacings below its lowest particle is solid:
outside the domain box, inside an obstacle box, or inside a mesh obstacle.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


def hydrostatic_pressure(
    x: np.ndarray,
    spacing: np.ndarray,
    gravity,
    rest_density: float,
    domain_min,
    domain_max,
    obstacles=(),
    inside_mesh: Callable[[np.ndarray], np.ndarray] | None = None,
) -> np.ndarray:
    """Pressure [Pa] per particle: rho_0 |g| (depth below the run's top), 0 for unsupported runs.

    x: (n, d) positions [m]; spacing: (n,) particle spacing [m]; gravity: (d,) [m/s^2];
    obstacles: boxes with .min / .max (scene.Box); inside_mesh(points) -> bool mask.
    """
    x = np.asarray(x, dtype=np.float64)
    n, dim = x.shape
    out = np.zeros(n)
    g = np.asarray(gravity, dtype=np.float64)[:dim]
    g_norm = float(np.linalg.norm(g))
    if n == 0 or g_norm == 0.0:
        return out
    s = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (n,))
    up = -g / g_norm
    height = x @ up
    # horizontal coordinates: an orthonormal basis of the plane normal to g
    basis = np.linalg.svd(np.eye(dim) - np.outer(up, up))[0][:, : dim - 1]
    width = float(s.max())
    cols = np.floor((x @ basis) / width).astype(np.int64)
    cols -= cols.min(axis=0)
    col = cols[:, 0]
    if dim == 3:
        col = col * (int(cols[:, 1].max()) + 1) + cols[:, 1]
    order = np.lexsort((height, col))
    hs, ss, cs = height[order], s[order], col[order]
    new_run = np.ones(n, dtype=bool)
    new_run[1:] = (cs[1:] != cs[:-1]) | (hs[1:] - hs[:-1] > 2.0 * np.maximum(ss[1:], ss[:-1]))
    first = np.nonzero(new_run)[0]
    run = np.cumsum(new_run) - 1
    top = np.maximum.reduceat(hs + 0.5 * ss, first)
    # the point 1.5 spacings below each run's lowest particle: solid?
    probe = x[order[first]] - 1.5 * ss[first, None] * up
    lo = np.asarray(domain_min, dtype=np.float64)[:dim]
    hi = np.asarray(domain_max, dtype=np.float64)[:dim]
    solid = ~np.all((probe > lo) & (probe < hi), axis=1)
    for o in obstacles:
        solid |= np.all((probe > np.asarray(o.min)[:dim]) & (probe < np.asarray(o.max)[:dim]), axis=1)
    if inside_mesh is not None and not np.all(solid):
        rest = ~solid
        solid[rest] = inside_mesh(probe[rest])
    depth = np.where(solid[run], top[run] - hs, 0.0)
    out[order] = rest_density * g_norm * np.maximum(depth, 0.0)
    return out
