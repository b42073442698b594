"""Where the wall time of a device-loop frame goes (diagnostic, CUDA; not a test).

    python benchmarks/step_overhead.py --particles 1000000 --frames 10 [--frame 0.01]

Runs the 3-D dam break to --start (mid-collapse), then times --frames calls of
Simulation.advance(--frame): per frame the wall time, the steps, the host-timed (synchronised)
reorder and checked list build at the frame's start, the GPU time of the step graphs (CUDA
events around each replay) and the graph captures.  The wall time per step minus the graphs'
GPU time per step is what the host adds (launch latency, the per-step flag read, frame work).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numpy as np  # noqa: E402
import warp as wp  # noqa: E402

from step_time import dam_break_3d  # noqa: E402
from warp_asph import Simulation  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--particles", type=int, default=1_000_000)
    ap.add_argument("--start", type=float, default=0.12, help="simulated seconds run before the timed frames")
    ap.add_argument("--frames", type=int, default=10)
    ap.add_argument("--frame", type=float, default=0.02)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    sim = Simulation(dam_break_3d(args.particles), device=args.device)
    sim.advance(args.start)
    sim.advance(args.frame)  # warm: graph captured, lists sized
    sv = sim.solver
    dev = sim.device
    acc = defaultdict(float)
    events = []

    def timed(name, fn):
        def run(*a, **k):
            wp.synchronize_device(dev)
            t0 = time.perf_counter()
            r = fn(*a, **k)
            wp.synchronize_device(dev)
            acc[name] += time.perf_counter() - t0
            return r
        return run

    sv.reorder_particles = timed("reorder_s", sv.reorder_particles)
    orig_nb = sv.neighbours
    sv.neighbours = lambda state, check=True: (timed("checked_lists_s", orig_nb)(state, check) if check else orig_nb(state, check))
    orig_launch = wp.capture_launch

    def launch(graph, *a, **k):
        e0, e1 = wp.Event(dev, enable_timing=True), wp.Event(dev, enable_timing=True)
        wp.record_event(e0)
        orig_launch(graph, *a, **k)
        wp.record_event(e1)
        events.append((e0, e1))

    wp.capture_launch = launch
    rows = []
    for _ in range(args.frames):
        acc.clear()
        events.clear()
        caps = sv.graph_captures
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        out = sim.advance(args.frame)
        wp.synchronize_device(dev)
        wall = time.perf_counter() - t0
        gpu = sum(wp.get_event_elapsed_time(a, b) for a, b in events)  # ms
        rows.append({
            "wall_ms": 1000 * wall, "steps": len(out), "graph_launches": len(events), "graph_gpu_ms": gpu,
            "reorder_ms": 1000 * acc["reorder_s"], "checked_lists_ms": 1000 * acc["checked_lists_s"],
            "captures": sv.graph_captures - caps, "iterations": sum(s.iterations for s in out),
        })
        r = rows[-1]
        print(f"frame: {r['wall_ms']:.1f} ms wall, {r['steps']} steps, graphs {r['graph_gpu_ms']:.1f} ms GPU "
              f"({r['graph_gpu_ms'] / max(r['steps'], 1):.2f} per step), reorder {r['reorder_ms']:.2f}, checked lists {r['checked_lists_ms']:.2f}, "
              f"captures {r['captures']}, iterations {r['iterations'] / max(r['steps'], 1):.1f} per step", flush=True)
    wall = sum(r["wall_ms"] for r in rows)
    steps = sum(r["steps"] for r in rows)
    gpu = sum(r["graph_gpu_ms"] for r in rows)
    summary = {"particles": sim.particle_count, "device": wp.get_device(args.device).name, "wall_ms_per_step": wall / steps,
               "graph_gpu_ms_per_step": gpu / steps, "host_ms_per_step": (wall - gpu) / steps,
               "frame_work_ms_per_step": sum(r["reorder_ms"] + r["checked_lists_ms"] for r in rows) / steps, "frames": rows}
    print(json.dumps({k: v for k, v in summary.items() if k != "frames"}, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
