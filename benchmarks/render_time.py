"""Render time of one preview frame (render.py) on one device (benchmark script, not a test).

    python benchmarks/render_time.py --device cuda:0 --particles 100000 1000000 --size 1280x720

Particles fill the 3-D dam break column (0.4 x 0.8 x 0.6 m in a 1.6 x 1.0 x 0.6 m box) at the
spacing that gives the requested count, radii spread over 1:4 (as an adaptive run), and the 2-D
column likewise.  Prints one JSON line per dimension and size: median ms per frame (splat + shade +
read-back to the host, synchronised, after a warm-up), the host-to-device upload excluded.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp

from warp_asph import preview as pv
from warp_asph import render as R


def column(n: int, dim: int, rng):
    ext = np.array([0.4, 0.8, 0.6])[:dim]
    dx = (np.prod(ext) / n) ** (1.0 / dim)
    pos = rng.random((n, dim)) * ext
    rad = 0.5 * dx * rng.uniform(0.5, 2.0, n)
    if dim == 2:
        pos = np.c_[pos, np.zeros(n)]
    return pos.astype(np.float32), rad.astype(np.float32)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default=None)
    ap.add_argument("--particles", type=int, nargs="+", default=[100_000, 1_000_000])
    ap.add_argument("--size", default="1280x720")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    wp.config.log_level = 30
    wp.init()
    dev = wp.get_device(args.device)
    w, h = pv.parse_size(args.size)
    rng = np.random.default_rng(0)
    for dim in (2, 3):
        dmin, dmax = np.zeros(dim), np.array([1.6, 1.0, 0.6])[:dim]
        if dim == 2:
            cam = R.camera_2d(dmin, dmax, width=w, height=h, pad=10, top=pv.LEGEND_BAND, z_eye=2.0)
        else:
            cam = R.camera_perspective(dmin, dmax, width=w, height=h)
        decor = pv._decor(dim, dmin, dmax, [], cam)
        rend = R.SplatRenderer(w, h, dev)
        for n in args.particles:
            pos, rad = column(n, dim, rng)
            pos_d = wp.array(pos, dtype=wp.vec3, device=dev)
            rad_d = wp.array(rad, dtype=float, device=dev)
            rend.render(pos_d, rad_d, cam, flat=dim == 2, decor=decor)  # warm-up (compile)
            times = []
            for _ in range(args.repeats):
                wp.synchronize_device(dev)
                t0 = time.perf_counter()
                img = rend.render(pos_d, rad_d, cam, flat=dim == 2, decor=decor)
                times.append(time.perf_counter() - t0)
            print(json.dumps({"device": str(dev), "dimension": dim, "particles": n, "size": f"{w}x{h}",
                              "ms_per_frame": round(1000 * float(np.median(times)), 2),
                              "covered": round(float(np.any(img != R.BACKGROUND, axis=2).mean()), 3)}), flush=True)


if __name__ == "__main__":
    main()
