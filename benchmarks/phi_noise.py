"""How much does a particle's surface distance phi jump from one step to the next? (session 10)

    python benchmarks/phi_noise.py 0.01 0.2 100      # SPACING CFL RATIO [--device cpu]

The stability map's geyser (benchmarks/stability_map.py, default variant) is stepped to t = 0.3 s
in the map's 0.02 s frames, then 30 more steps are followed particle by particle (matched by id):
|dphi| per step in finest spacings, |dphi| / |dx| (how much faster phi changes than the particle
moves), and the share of particles that change class (SPEC 3) per step.  A benchmark script, not
a test.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FRAME = 0.02  # the stability map's frame [s]
T_START = 0.3  # when the followed steps begin [s]
STEPS = 30


def snapshot(state) -> dict:
    return {k: state.numpy(k).copy() for k in ("id", "phi", "x", "cls")}


def step_changes(prev: dict, cur: dict, spacing: float):
    """|dphi| / spacing, |dphi| / |dx| and class changes of the particles present in both snapshots."""
    _, ip, ic = np.intersect1d(prev["id"], cur["id"], assume_unique=True, return_indices=True)
    dphi = np.abs(cur["phi"][ic].astype(np.float64) - prev["phi"][ip])
    dx = np.linalg.norm(cur["x"][ic].astype(np.float64) - prev["x"][ip], axis=1)
    return dphi / spacing, dphi / np.maximum(dx, 1e-3 * spacing), cur["cls"][ic] != prev["cls"][ip]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("spacing", type=float, help="finest particle spacing [m]")
    ap.add_argument("cfl", type=float)
    ap.add_argument("ratio", type=float, help="[adaptivity] ratio")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args(argv)

    import warp as wp

    wp.config.log_level = 30
    wp.init()
    import stability_map as sm
    from warp_asph import Simulation
    from warp_asph.scene import parse_scene

    sim = Simulation(parse_scene(sm.scene_doc(args.spacing, args.cfl, args.ratio, "default")), device=args.device)
    while sim.time < T_START:
        frame_end = (math.floor(sim.time / FRAME + 1e-6) + 1) * FRAME
        sim.step(dt_limit=frame_end - sim.time)
    prev = snapshot(sim.state)
    dphi, rate, flips, ops = [], [], [], 0
    for _ in range(STEPS):
        st = sim.step(dt_limit=FRAME)
        ops += st.splits + st.merges
        cur = snapshot(sim.state)
        d, r, f = step_changes(prev, cur, args.spacing)
        dphi.append(d)
        rate.append(r)
        flips.append(f)
        prev = cur
    d, r, f = np.concatenate(dphi), np.concatenate(rate), np.concatenate(flips)
    print(
        f"spacing {args.spacing} cfl {args.cfl} ratio {args.ratio}: {STEPS} steps from t = {T_START} s, {ops} splits + merges; "
        f"per step |dphi| / spacing p50 {np.percentile(d, 50):.3f} p99 {np.percentile(d, 99):.2f} max {d.max():.2f}; "
        f"|dphi| / |dx| p50 {np.percentile(r, 50):.2f} p99 {np.percentile(r, 99):.1f}; "
        f"class changes per particle and step {f.mean():.3f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
