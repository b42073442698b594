"""Measurements of the solver's state that no step needs (benchmarks, not physics).

``neighbour_statistics`` reports the candidates the solver's neighbour-list build
(neighbors.py: one grid of cell h_max, or one grid per size level) tested against
the neighbours it found (inside the pair support h_ij = (h_i + h_j) / 2, the
particle itself included: the density has a self term).  The build queries the
hash grid twice per step (count, fill); every later neighbour loop of the step
(5 + 2 x pressure iterations of them) reads exactly its neighbours, so per step
the ratio is (2 candidates + loops x neighbours) / (loops x neighbours).
"""

from __future__ import annotations

import resource

import warp as wp


def neighbour_statistics(solver, state, iterations: float | None = None) -> dict:
    """Candidates tested per neighbour found by the solver's neighbour search (module docstring).

    Rebuilds the solver's neighbour structure on the current positions (what the next
    step does first), so call it between steps.  ``iterations``: pressure iterations per
    step, for the per-step ratio of the list-based search.
    """
    n = state.n
    solver.neighbours(state)
    cand, nbr = solver.nl.totals(n)
    out = {
        "neighbour_search": "csr_lists",
        "candidates_total": cand,
        "neighbours_total": nbr,
        "candidates_per_neighbour_build": cand / nbr if nbr else float("nan"),
        "neighbours_mean": nbr / n if n else 0.0,
        "candidates_mean": cand / n if n else 0.0,
        # the sliced layout's width and its padding (allocated entries per neighbour)
        "list_slice": solver.nl.slice,
        "list_padding": solver.nl.padding(n),
    }
    if iterations is not None:
        loops = 5.0 + 2.0 * float(iterations)
        out["neighbour_loops_per_step"] = loops
        # the grid is queried twice per build, or once where the count pass kept the list
        # (all but lists longer than NeighbourLists.stride, which are queried again: not counted)
        passes = 1.0 if solver.nl.stride > 0 else 2.0
        out["candidates_per_neighbour"] = (passes * cand + loops * nbr) / (loops * nbr) if nbr else float("nan")
    else:
        out["candidates_per_neighbour"] = out["candidates_per_neighbour_build"]
    return out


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
