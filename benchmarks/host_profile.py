"""Where the host step's time goes: cProfile around the steps of a 2-D adaptive dam break.

On CUDA an adaptive step is issued by the host (controller.Adaptivity, Solver.step): at 2-D sizes
its wall time is the host's (docs/performance.md, sessions 17-21).  This runs the gpu_suite's
2-D adaptive dam break (dam_break_scenes.scene_dict), warms up, then profiles ``--steps`` steps
and prints the functions by own time and by cumulative time, with the wall ms per step.  The time
spent waiting for the GPU shows in the reads (``array.numpy``).

    python benchmarks/host_profile.py --device cuda:0 --spacing 0.0025 --ratio 100
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import pstats
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--spacing", type=float, default=0.0025, help="finest spacing [m] (the suite's 2d_adaptive runs)")
    ap.add_argument("--ratio", type=float, default=100.0)
    ap.add_argument("--warmup", type=int, default=100, help="steps before the profile")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--top", type=int, default=35)
    args = ap.parse_args(argv)
    import warp as wp

    wp.config.quiet = True
    from dam_break_scenes import scene_dict

    from warp_asph import Simulation
    from warp_asph.scene import parse_scene

    sim = Simulation(parse_scene(scene_dict(2, args.spacing, args.ratio)), device=args.device)
    for _ in range(args.warmup):
        sim.step()
    wp.synchronize_device(args.device)
    t0 = time.perf_counter()
    for _ in range(args.steps):
        sim.step()
    wp.synchronize_device(args.device)
    plain = (time.perf_counter() - t0) / args.steps * 1e3
    prof = cProfile.Profile()
    t0 = time.perf_counter()
    prof.enable()
    for _ in range(args.steps):
        sim.step()
    wp.synchronize_device(args.device)
    prof.disable()
    profiled = (time.perf_counter() - t0) / args.steps * 1e3
    print(f"{sim.particle_count} particles on {wp.get_device(args.device).name}: {plain:.3f} ms per step, {profiled:.3f} under the profiler")
    for key in ("tottime", "cumulative"):
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats(key).print_stats(args.top)
        print(f"== by {key} (seconds over {args.steps} steps)")
        print("\n".join(s.getvalue().splitlines()[4:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
