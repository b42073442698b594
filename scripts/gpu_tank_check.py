"""Adaptive 1:100 tank on a device: speeds over time, with and without adaptivity operations.

    python scripts/gpu_tank_check.py --device cuda:0

Diagnostic script (not a test): localises a device-only difference (the CPU run is at
rest, tests/test_adaptive_physics.py) between the adaptivity stage and the solver.
"""

from __future__ import annotations

import argparse

import numpy as np
import warp as wp

from warp_asph import Simulation
from warp_asph.scene import parse_scene


def tank(ratio, density_relaxation):
    return parse_scene({
        "solver": {"density_relaxation": density_relaxation},
        "simulation": {"dimension": 2, "domain_min": [0, 0], "domain_max": [1.2, 0.9], "gravity": [0, -9.81]},
        "fluid": {"spacing": 0.01, "viscosity": 0.3, "block": [{"min": [0, 0], "max": [1.2, 0.6]}]},
        "adaptivity": {"enabled": True, "ratio": ratio},
    })


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--time", type=float, default=2.0)
    ap.add_argument("--density-relaxation", type=float, default=0.3, help="the settling setting of tests/test_adaptive_physics.py (1.0: the solver default)")
    args = ap.parse_args()
    wp.config.log_level = 30
    for label, freeze in (("operations on", False), ("operations frozen", True)):
        sim = Simulation(tank(100.0, args.density_relaxation), device=args.device)
        if freeze:
            sim.solver.adaptivity = None
        line = []
        while sim.time < args.time - 1e-9:
            st = sim.advance(0.5)
            v = np.linalg.norm(sim.particles()["velocity"], axis=1)
            ops = sum(s.splits + s.merges + s.redistributions for s in st)
            line.append(f"t={sim.time:.1f}: mean {100 * v.mean():.2f} p99 {100 * np.percentile(v, 99):.2f} cm/s ops {ops} its {np.mean([s.iterations for s in st]):.1f}")
        print(label, "|", " | ".join(line), flush=True)


if __name__ == "__main__":
    main()
