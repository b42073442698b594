"""Measurements of the solver's state that no step needs (benchmarks, not physics).

``neighbour_statistics`` counts the candidates the solver's neighbour search
tests against the neighbours it finds (inside the pair support
h_ij = (h_i + h_j) / 2, the particle itself included: the density has a self
term), reduced on the device.

- With CSR neighbour lists (``solver.nl``, neighbors.py) the hash grid is
  queried twice per step (count, fill) and every later neighbour loop of the
  step (5 + 2 x pressure iterations of them) reads exactly its neighbours:
  the build's candidates per neighbour, and per step
  (2 candidates + loops x neighbours) / (loops x neighbours).
- Without lists (every kernel queries the hash grid of cell h_max with radius
  (h_i + h_max) / 2) the query is replayed here: about 27 h^3 / (4/3 pi h^3)
  = 6.4 candidates per neighbour in 3-D with uniform particles, 9 / pi = 2.9 in 2-D,
  in every loop.

When the solver's neighbour structure changes, this is the one function to
adapt: it must count what the solver's kernels actually scan.
"""

from __future__ import annotations

import resource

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


@wp.kernel
def sum_int32_kernel(values: wp.array(dtype=wp.int32), total: wp.array(dtype=wp.int64)):
    wp.atomic_add(total, 0, wp.int64(values[wp.tid()]))


def neighbour_statistics(solver, state, iterations: float | None = None) -> dict:
    """Candidates tested per neighbour found by the solver's neighbour search (module docstring).

    Rebuilds the solver's neighbour structure on the current positions (what the next
    step does first), so call it between steps.  ``iterations``: pressure iterations per
    step, for the per-step ratio of the list-based search.
    """
    model = solver.model
    dev = model.device
    n = state.n
    solver.neighbours(state)
    nl = getattr(solver, "nl", None)
    if nl is not None and hasattr(nl, "candidates") and hasattr(nl, "start"):
        total = wp.zeros(1, dtype=wp.int64, device=dev)
        wp.launch(sum_int32_kernel, dim=n, inputs=[nl.candidates[:n]], outputs=[total], device=dev)
        cand = int(total.numpy()[0])
        nbr = int(nl.start[n : n + 1].numpy()[0])
        out = {
            "neighbour_search": "csr_lists",
            "candidates_total": cand,
            "neighbours_total": nbr,
            "candidates_per_neighbour_build": cand / nbr if nbr else float("nan"),
            "neighbours_mean": nbr / n if n else 0.0,
            "candidates_mean": cand / n if n else 0.0,
        }
        if iterations is not None:
            loops = 5.0 + 2.0 * float(iterations)
            out["neighbour_loops_per_step"] = loops
            out["candidates_per_neighbour"] = (2.0 * cand + loops * nbr) / (loops * nbr) if nbr else float("nan")
        else:
            out["candidates_per_neighbour"] = out["candidates_per_neighbour_build"]
        return out
    counts = wp.zeros(3, dtype=wp.int64, device=dev)
    wp.launch(neighbour_count_kernel, dim=n, inputs=[solver.grid.id, state.x, state.h, model.params.h_max], outputs=[counts], device=dev)
    cand, nbr, nbr_max = (int(c) for c in counts.numpy())
    return {
        "neighbour_search": "hash_grid_query",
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
