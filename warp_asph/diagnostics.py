"""Measurements of the solver's state that no step needs (benchmarks, not physics).

``neighbour_statistics`` replays the neighbour query of the solver's kernels
(iisph.density_kernel and the others: a ``wp.HashGrid`` of cell size h_max,
queried with radius (h_i + h_max) / 2) and counts, per particle, the candidates
the query returns against those inside the pair support h_ij = (h_i + h_j) / 2,
the particle itself included (the density sum has a self term).  Their ratio is
the work a neighbour kernel wastes on candidates it rejects: about 27 cells x
(h_max / spacing)^3 candidates per actual neighbour in 3-D with uniform particles.

When the solver's neighbour structure changes (neighbour lists, a reordered
grid), this is the one function to adapt: it must return what the solver's
kernels actually scan.
"""

from __future__ import annotations

import resource

import numpy as np
import warp as wp

from .kernels import pair_support


@wp.kernel
def neighbour_count_kernel(
    grid: wp.uint64,
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    h_max: float,
    counts: wp.array(dtype=wp.int64),
):
    """counts[0] += candidates returned by the query; counts[1] += those with r < h_ij; counts[2] max neighbours."""
    i = wp.tid()
    xi = x[i]
    hi = h[i]
    cand = int(0)
    nbr = int(0)
    query = wp.hash_grid_query(grid, xi, 0.5 * (hi + h_max))
    j = int(0)
    while wp.hash_grid_query_next(query, j):
        cand += 1
        if wp.length(xi - x[j]) < pair_support(hi, h[j]):
            nbr += 1
    wp.atomic_add(counts, 0, wp.int64(cand))
    wp.atomic_add(counts, 1, wp.int64(nbr))
    wp.atomic_max(counts, 2, wp.int64(nbr))


def neighbour_statistics(solver, state) -> dict:
    """Candidates scanned per actual neighbour of the solver's neighbour query, reduced on the device.

    Rebuilds the solver's hash grid on the current positions (what the next step
    would do first), so call it between steps.  Returns totals and ratios.
    """
    model = solver.model
    n = state.n
    solver.neighbours(state)
    counts = wp.zeros(3, dtype=wp.int64, device=model.device)
    wp.launch(neighbour_count_kernel, dim=n, inputs=[solver.grid.id, state.x, state.h, model.params.h_max], outputs=[counts], device=model.device)
    cand, nbr, nbr_max = (int(c) for c in counts.numpy())
    return {
        "candidates_total": cand,
        "neighbours_total": nbr,
        "candidates_per_neighbour": cand / nbr if nbr else float("nan"),
        "neighbours_mean": nbr / n if n else 0.0,
        "neighbours_max": nbr_max,
        "candidates_mean": cand / n if n else 0.0,
    }


def device_memory(device) -> dict:
    """Memory in use on the device [bytes].

    CUDA: total - free of the whole card (everything this process holds, the
    context included) and Warp's memory-pool high-water mark.  CPU: the
    process's peak resident set (the closest equivalent; it includes Python).
    """
    dev = wp.get_device(device)
    if dev.is_cuda:
        out = {"device_used_bytes": int(dev.total_memory - dev.free_memory), "device_total_bytes": int(dev.total_memory)}
        if wp.is_mempool_enabled(dev):
            out["mempool_high_bytes"] = int(wp.get_mempool_used_mem_high(dev))
            out["mempool_current_bytes"] = int(wp.get_mempool_used_mem_current(dev))
        return out
    return {"host_peak_rss_bytes": int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024}


def sanity_fraction_outside(positions: np.ndarray, lo, hi, tol: float = 0.0) -> float:
    """Fraction of particles outside the box [lo - tol, hi + tol] (host side, after a run)."""
    p = np.asarray(positions)
    d = p.shape[1]
    lo = np.asarray(lo[:d]) - tol
    hi = np.asarray(hi[:d]) + tol
    out = np.any((p < lo) | (p > hi), axis=1)
    return float(np.mean(out)) if len(p) else 0.0
