"""Step time of the 3-D dam break on one device (benchmark script, not a test).

    python benchmarks/step_time.py --device cuda:0 --particles 100000 1000000 --steps 30

Prints one JSON line per size: particles, median ms per step (after warm-up,
synchronised), mean pressure iterations, average density error, mass drift.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

from warp_asph import Simulation
from warp_asph.scene import parse_scene

sys.path.insert(0, str(Path(__file__).resolve().parent))
from dam_break_scenes import scene_dict, spacing_for  # noqa: E402


def dam_break_3d(n_target: int, density_relaxation: float | None = None):
    """The suite's 3-D dam break (benchmarks/dam_break_scenes.py) at about n_target particles."""
    doc = scene_dict(3, spacing_for(n_target))
    if density_relaxation is not None:
        doc["solver"]["density_relaxation"] = density_relaxation
    return parse_scene(doc)


def measure(scene, device, warmup: int, steps: int, host_loop: bool = False, frame: float = 0.01) -> dict:
    """Median ms per step over advance() calls of ``frame`` simulated seconds each.

    The device loop (default) runs a whole advance() as one CUDA graph, so single steps
    cannot be timed on their own: each call's wall time (synchronised) over its step
    count is one sample.  ``host_loop``: the step-by-step host path instead.
    """
    sim = Simulation(scene, device=device)
    sim.device_loop = not host_loop
    m0 = sim.total_mass()
    done = 0
    while done < warmup:
        done += len(sim.advance(frame))
    wp.synchronize_device(sim.device)
    per_step, per_it, its, errs = [], [], [], []
    done = 0
    while done < steps:
        t0 = time.perf_counter()
        st = sim.advance(frame)
        wp.synchronize_device(sim.device)
        wall = time.perf_counter() - t0
        k = max(len(st), 1)
        n_it = sum(s.iterations for s in st)
        per_step.append(wall / k)
        per_it.append(wall / max(n_it, 1))
        its.extend(s.iterations for s in st)
        errs.extend(s.avg_density_error for s in st)
        done += len(st)
    dev = wp.get_device(sim.device)
    mem = (dev.total_memory - dev.free_memory) if dev.is_cuda else None
    return {
        "device": str(sim.device),
        "loop": "host" if host_loop else "device",
        "particles": sim.particle_count,
        "spacing": scene.fluid.spacing,
        "density_relaxation": scene.solver.density_relaxation,
        "steps": len(its),
        "ms_per_step_median": 1000 * float(np.median(per_step)),
        "ms_per_iteration": 1000 * float(np.median(per_it)),
        "iterations_mean": float(np.mean(its)),
        "avg_density_error": float(np.mean(errs)),
        "mass_drift": (sim.total_mass() - m0) / m0,
        "gpu_memory_bytes": mem,
        "sim_time": sim.time,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default=None)
    ap.add_argument("--particles", type=int, nargs="+", default=[100_000])
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--host-loop", action="store_true", help="also time the step-by-step host path")
    ap.add_argument("--density-relaxation", type=float, nargs="+", default=[None], help="[solver] density_relaxation values (default: the scene default)")
    args = ap.parse_args()
    wp.config.log_level = 30  # warnings only: no banner, no per-module load lines
    wp.init()
    for n in args.particles:
        for k in args.density_relaxation:
            print(json.dumps(measure(dam_break_3d(n, k), args.device, args.warmup, args.steps)), flush=True)
            if args.host_loop:
                print(json.dumps(measure(dam_break_3d(n, k), args.device, args.warmup, args.steps, host_loop=True)), flush=True)


if __name__ == "__main__":
    main()
