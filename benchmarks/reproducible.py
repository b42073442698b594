"""Run one adaptive scene twice on a device from the same start and compare the particles by id.

Since session 20 the adaptivity's topology (split slots and ids, merge partners) does not depend
on the order in which GPU threads run; what is left is the summation order of the float atomics
(the pressure solve's error sums, in float64).  This prints, per run pair, whether the particle
counts, ids and sweeps agree and the largest position difference of one id.

    python benchmarks/reproducible.py --device cuda:0 --steps 60
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from stability_map import scene_doc  # noqa: E402  (the geyser: splits from the depth and merges)


def run(doc: dict, device: str, steps: int):
    from warp_asph import Simulation
    from warp_asph.scene import parse_scene

    sim = Simulation(parse_scene(doc), device=device)
    its = [sim.step().iterations for _ in range(steps)]
    p = sim.particles()
    order = np.argsort(p["id"])
    return {k: v[order] for k, v in p.items()}, its


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--ratios", type=float, nargs="+", default=[10.0, 100.0])
    ap.add_argument("--spacing", type=float, default=0.01)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    rows = []
    for ratio in args.ratios:
        (a, ia), (b, ib) = (run(scene_doc(args.spacing, 0.4, ratio, "default"), args.device, args.steps) for _ in range(2))
        same_ids = len(a["id"]) == len(b["id"]) and bool(np.array_equal(a["id"], b["id"]))
        dx = float(np.abs(a["position"].astype(np.float64) - b["position"]).max()) if same_ids else None
        row = {"ratio": ratio, "steps": args.steps, "particles": [len(a["id"]), len(b["id"])], "same_ids": same_ids,
               "same_sweeps": ia == ib, "sweeps": [sum(ia), sum(ib)], "max_position_difference_m": dx,
               "bitwise": same_ids and all(np.array_equal(a[k], b[k]) for k in a)}
        rows.append(row)
        print(json.dumps(row))
    if args.out:
        Path(args.out).write_text(json.dumps({"device": args.device, "runs": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
