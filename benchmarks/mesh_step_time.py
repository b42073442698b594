"""Cost of mesh obstacles: step time of a 3-D dam break against a box obstacle given
analytically ([[obstacle]] min/max) and the same box as a triangle mesh (benchmark, not a test).

    python benchmarks/mesh_step_time.py --device cuda:0 --particles 100000 1000000 --steps 30

Prints one JSON line per size and obstacle kind: particles, median ms per step (after
warm-up, synchronised), mean pressure iterations.  The mesh adds closest-point
(winding-number) queries for particles within their support of the mesh in the density
kernel and a ray + closest-point query per particle after integration.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import warp as wp

from warp_asph import Simulation
from warp_asph.scene import parse_scene

OBSTACLE = ([0.9, 0.0, 0.2], [1.1, 0.3, 0.4])


def write_box_obj(path: Path, lo, hi) -> None:
    v = [[x, y, z] for z in (lo[2], hi[2]) for y in (lo[1], hi[1]) for x in (lo[0], hi[0])]
    f = ["1 3 4 2", "5 6 8 7", "1 2 6 5", "3 7 8 4", "1 5 7 3", "2 4 8 6"]
    path.write_text("".join("v %g %g %g\n" % tuple(p) for p in v) + "".join(f"f {q}\n" for q in f))


def scene(n_target: int, mesh: Path | None):
    lo, hi = [0.0, 0.0, 0.0], [0.4, 0.8, 0.6]
    dx = (float(np.prod(np.subtract(hi, lo))) / n_target) ** (1.0 / 3.0)
    obstacle = {"mesh": str(mesh)} if mesh else {"min": OBSTACLE[0], "max": OBSTACLE[1]}
    return parse_scene(
        {
            "simulation": {"dimension": 3, "domain_min": [0, 0, 0], "domain_max": [1.6, 1.0, 0.6], "gravity": [0, -9.81, 0], "max_particles": 100_000_000},
            "fluid": {"spacing": dx, "viscosity": 0.01, "block": [{"min": lo, "max": hi}]},
            "obstacle": [obstacle],
        }
    )


def measure(sc, device, warmup: int, steps: int, advance: float) -> dict:
    sim = Simulation(sc, device=device)
    sim.advance(advance)  # let the front reach the obstacle
    for _ in range(warmup):
        sim.step()
    wp.synchronize_device(sim.device)
    times, its = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        st = sim.step()
        wp.synchronize_device(sim.device)
        times.append(time.perf_counter() - t0)
        its.append(st.iterations)
    # the kernels the mesh changes, on the same state: density (+ wall terms) and the wall enforcement
    from warp_asph.boundary import enforce_walls
    from warp_asph.mesh_boundary import enforce_mesh_walls
    from warp_asph.solver import WALL_MARGIN

    m, s, fp = sim.model, sim.state, sim.model.params
    wp.copy(s.x_old, s.x)

    def density():
        sim.solver.density(s)

    def enforce():
        wp.launch(enforce_walls, dim=s.n, inputs=[s.x_old, s.m, fp.rest_density, WALL_MARGIN, m.dim, fp.domain_lo, fp.domain_hi, m.obstacles_lo, m.obstacles_hi, s.count], outputs=[s.x, s.v], device=m.device)
        if m.mesh_obstacles.active:
            wp.launch(enforce_mesh_walls, dim=s.n, inputs=[s.x_old, s.m, s.h, fp.rest_density, WALL_MARGIN, m.dim, fp.domain_lo, fp.domain_hi, m.mesh_obstacles.params, s.count], outputs=[s.x, s.v], device=m.device)

    def timed(fn, k=10):
        fn()
        wp.synchronize_device(sim.device)
        t0 = time.perf_counter()
        for _ in range(k):
            fn()
        wp.synchronize_device(sim.device)
        return 1000.0 * (time.perf_counter() - t0) / k

    return {
        "particles": sim.particle_count,
        "ms_per_step": 1000.0 * float(np.median(times)),
        "iterations": float(np.mean(its)),
        "density_ms": timed(density),
        "enforce_ms": timed(enforce),
    }


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default=None)
    ap.add_argument("--particles", type=int, nargs="+", default=[20000])
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--advance", type=float, default=0.35, help="simulated seconds before timing")
    args = ap.parse_args()
    wp.config.log_level = 30
    wp.init()
    with tempfile.TemporaryDirectory() as tmp:
        mesh = Path(tmp) / "box.obj"
        write_box_obj(mesh, *OBSTACLE)
        for n in args.particles:
            for kind, m in (("box", None), ("mesh", mesh)):
                r = measure(scene(n, m), args.device, args.warmup, args.steps, args.advance)
                print(json.dumps({"obstacle": kind, **r, "device": str(wp.get_device(args.device))}), flush=True)


if __name__ == "__main__":
    main()
