"""Frame-by-frame trace of a dam break, to compare devices and loop modes (debugging aid, not a test).

    python benchmarks/frame_trace.py --dim 2 --spacing 0.0025 --end 0.15 --device cuda:0 --mode graph --out g.jsonl

One JSON line per frame of ``--frame`` seconds (Simulation.advance): time, particles, steps,
the step lengths, pressure iterations (mean, max), the largest average and maximum density
errors of the frame's steps, the fastest particle, the surge front, the position range and the
count of non-finite positions.  ``--mode``: graph (the default path), eager (the device loop
without the CUDA graph), host (the host-stepped loop, a host read per step).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--dim", type=int, default=2)
ap.add_argument("--spacing", type=float, default=0.0025)
ap.add_argument("--ratio", type=float, default=1.0)
ap.add_argument("--particles", type=int, default=0, help="3-D: seed the step_time column with about this many particles instead")
ap.add_argument("--device", default="cuda:0")
ap.add_argument("--mode", default="graph", choices=["graph", "eager", "host"])
ap.add_argument("--end", type=float, default=0.15)
ap.add_argument("--frame", type=float, default=0.01)
ap.add_argument("--verify", action="store_true", help="wp.config.verify_cuda: check every launch")
ap.add_argument("--debug-module", action="append", default=[], help="compile this warp_asph module in Warp's debug mode (bounds-checked arrays), e.g. neighbors")
ap.add_argument("--dump-at", type=float, action="append", default=[], help="after the frame ending at this time, save Simulation.state_dict() to DUMP_DIR/state_<t>.npz")
ap.add_argument("--dump-dir", default=".")
ap.add_argument("--load", default=None, help="start from a state saved by --dump-at (the same scene arguments)")
ap.add_argument("--out", default=None)
args = ap.parse_args()
if args.verify:
    wp.config.verify_cuda = True
for name in args.debug_module:
    import importlib

    wp.set_module_options({"mode": "debug"}, module=importlib.import_module(f"warp_asph.{name}"))

from dam_break_scenes import scene_dict  # noqa: E402
from warp_asph import Simulation  # noqa: E402
from warp_asph.scene import parse_scene  # noqa: E402
from warp_asph.validation import surge_front  # noqa: E402

if args.particles:
    from step_time import dam_break_3d  # noqa: E402

    scene = dam_break_3d(args.particles)
else:
    scene = parse_scene(scene_dict(args.dim, args.spacing, args.ratio))
saved = dict(np.load(args.load)) if args.load else None
sim = Simulation(scene, device=args.device, saved=saved)
sim.device_loop = args.mode != "host"
sim.solver.use_graph = args.mode == "graph"
out = open(args.out, "w") if args.out else None
print(f"{sim.particle_count} particles on {sim.device}, mode {args.mode}", flush=True)
t_wall = time.perf_counter()
while sim.time < args.end - 1e-9:
    t0 = time.perf_counter()
    st = sim.advance(args.frame)
    p = sim.particles()
    x, v = p["position"], p["velocity"]
    bad = int((~np.isfinite(x)).any(axis=1).sum())
    speed = np.linalg.norm(v, axis=1)
    rec = {
        "t": round(sim.time, 6),
        "n": int(sim.particle_count),
        "steps": len(st),
        "dt_min": min((s.dt for s in st), default=0.0),
        "dt_max": max((s.dt for s in st), default=0.0),
        "its_mean": float(np.mean([s.iterations for s in st])) if st else 0.0,
        "its_max": max((s.iterations for s in st), default=0),
        "avg_err_max": max((s.avg_density_error for s in st), default=0.0),
        "max_err_max": max((s.max_density_error for s in st), default=0.0),
        "vmax": float(np.nanmax(speed)) if len(speed) else 0.0,
        "front": float(surge_front(x[:, 0], 2 * p["radius"])) if bad == 0 else float("nan"),
        "x_min": np.nanmin(x, axis=0).round(4).tolist(),
        "x_max": np.nanmax(x, axis=0).round(4).tolist(),
        "nonfinite": bad,
        # the neighbour lists after the frame: what the device loop sized them for, what the
        # last build needed, the longest list, the cut entries counted so far
        "pair_capacity": int(sim.solver.nl.pair_capacity),
        "pairs_total": int(sim.solver.nl.total.numpy()[0]),
        "count_max": int(sim.solver.nl.counts.numpy()[: sim.particle_count].max()),
        "lists_cut": int(sim.solver.lists_overflowed),
        "radius_range": [float(p["radius"].min()), float(p["radius"].max())],
        "wall_s": round(time.perf_counter() - t0, 3),
    }
    line = json.dumps(rec)
    print(line, flush=True)
    if out:
        out.write(line + "\n")
        out.flush()
    for ta in args.dump_at:
        if abs(sim.time - ta) < 1e-7:
            Path(args.dump_dir).mkdir(parents=True, exist_ok=True)
            np.savez_compressed(Path(args.dump_dir) / f"state_{ta:g}.npz", **sim.state_dict())
    if bad:
        break
print(f"done in {time.perf_counter() - t_wall:.1f} s", flush=True)
