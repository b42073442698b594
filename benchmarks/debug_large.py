"""Find the failing launch of a large 3-D dam break (debugging aid, not a test).

    python benchmarks/debug_large.py --device cuda:0 --particles 500000 --mode eager|graph|host [--verify]

eager: the device loop without the CUDA graph (wp.capture_while run eagerly);
graph: the default path; host: the host-stepped loop.  --verify: wp.config.verify_cuda
(synchronise and check after every launch; names the failing kernel).
--debug: Warp's debug mode (bounds-checked array accesses).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--device", default="cuda:0")
ap.add_argument("--particles", type=int, default=500_000)
ap.add_argument("--mode", default="eager", choices=["eager", "graph", "host"])
ap.add_argument("--verify", action="store_true")
ap.add_argument("--debug", action="store_true")
ap.add_argument("--no-reorder", action="store_true")
ap.add_argument("--frames", type=int, default=3)
ap.add_argument("--frame", type=float, default=0.01)
args = ap.parse_args()
if args.verify:
    wp.config.verify_cuda = True
if args.debug:
    wp.config.mode = "debug"
    wp.config.verify_fp = False

from step_time import dam_break_3d  # noqa: E402
from warp_asph import Simulation  # noqa: E402

t0 = time.perf_counter()
sim = Simulation(dam_break_3d(args.particles), device=args.device)
print(f"seeded {sim.particle_count} particles in {time.perf_counter() - t0:.1f} s; capacity {sim.state.capacity}, "
      f"pairs {sim.solver.nl.pair_capacity}", flush=True)
sim.device_loop = args.mode != "host"
sim.solver.use_graph = args.mode == "graph"
sim.solver.reorder = not args.no_reorder
for f in range(args.frames):
    t0 = time.perf_counter()
    st = sim.advance(args.frame)
    wp.synchronize_device(sim.device)
    xs = sim.state.numpy("x")[: sim.particle_count]
    print(f"  nan {int(np.isnan(xs).any(axis=1).sum())}, x range {np.nanmin(xs, axis=0)} {np.nanmax(xs, axis=0)}", flush=True)
    print(f"frame {f}: {len(st)} steps, its {[s.iterations for s in st]}, err {max(s.avg_density_error for s in st):.5f}, "
          f"{time.perf_counter() - t0:.2f} s, pairs {sim.solver.nl.pair_capacity}, total {int(sim.solver.nl.total.numpy()[0])}", flush=True)
print("ok")
