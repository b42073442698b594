"""Step time of the 3-D dam break on one device (benchmark script, not a test).

    python benchmarks/step_time.py --device cuda:0 --particles 100000 1000000 --steps 30

Prints one JSON line per size: particles, median ms per step (after warm-up,
synchronised), mean pressure iterations, average density error, mass drift.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp

from warp_asph import Simulation
from warp_asph.scene import parse_scene


def dam_break_3d(n_target: int):
    lo, hi = [0.0, 0.0, 0.0], [0.4, 0.8, 0.6]
    vol = np.prod(np.subtract(hi, lo))
    dx = (vol / n_target) ** (1.0 / 3.0)
    return parse_scene(
        {
            "simulation": {"dimension": 3, "domain_min": [0, 0, 0], "domain_max": [1.6, 1.0, 0.6], "gravity": [0, -9.81, 0], "max_particles": 100_000_000},
            "fluid": {"spacing": float(dx), "viscosity": 0.01, "block": [{"min": lo, "max": hi}]},
            "solver": {"tolerance": 0.001},
        }
    )


def measure(scene, device, warmup: int, steps: int) -> dict:
    sim = Simulation(scene, device=device)
    m0 = sim.total_mass()
    for _ in range(warmup):
        sim.step()
    wp.synchronize_device(sim.device)
    times, its, errs = [], [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        st = sim.step()
        wp.synchronize_device(sim.device)
        times.append(time.perf_counter() - t0)
        its.append(st.iterations)
        errs.append(st.avg_density_error)
    return {
        "device": str(sim.device),
        "particles": sim.particle_count,
        "spacing": scene.fluid.spacing,
        "ms_per_step_median": 1000 * float(np.median(times)),
        "ms_per_step_p90": 1000 * float(np.percentile(times, 90)),
        "ms_per_iteration": 1000 * float(np.median(np.array(times) / np.maximum(its, 1))),
        "iterations_mean": float(np.mean(its)),
        "avg_density_error": float(np.mean(errs)),
        "mass_drift": (sim.total_mass() - m0) / m0,
        "sim_time": sim.time,
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default=None)
    ap.add_argument("--particles", type=int, nargs="+", default=[100_000])
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--steps", type=int, default=30)
    args = ap.parse_args()
    wp.config.log_level = 30  # warnings only: no banner, no per-module load lines
    wp.init()
    for n in args.particles:
        print(json.dumps(measure(dam_break_3d(n), args.device, args.warmup, args.steps)), flush=True)


if __name__ == "__main__":
    main()
