"""Host cost of one wp.launch on this machine (benchmark script, not a test): a trivial kernel,
a generic one, and the same with 10 arguments, on the given device, synchronised at the end.

    python benchmarks/launch_cost.py --device cuda:0

The adaptive host step issues about 75 launches (docs/performance.md, session 16), so its wall
time at small sizes is set by this figure; it depends on the machine's CPU, so runs on
different machines compare only through it.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp

wp.config.quiet = True


@wp.kernel
def _one(a: wp.array(dtype=float)):
    i = wp.tid()
    a[i] = a[i] + 1.0


@wp.kernel
def _ten(a: wp.array(dtype=float), b: wp.array(dtype=float), c: wp.array(dtype=float), d: wp.array(dtype=float), e: wp.array(dtype=wp.vec3),
         f: wp.array(dtype=wp.vec3), g: wp.array(dtype=wp.int32), s: float, k: int, out: wp.array(dtype=float)):  # fmt: skip
    i = wp.tid()
    out[i] = a[i] + b[i] + c[i] + d[i] + e[i][0] + f[i][0] + float(g[i]) + s + float(k)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--launches", type=int, default=2000)
    args = ap.parse_args()
    dev = args.device
    from warp_asph import particles as P  # the grouped gather (_GATHER4[wp.vec3])
    from warp_asph.launch import launch

    n = 1024
    a = [wp.zeros(n, dtype=float, device=dev) for _ in range(5)]
    v = [wp.zeros(n, dtype=wp.vec3, device=dev) for _ in range(8)]
    g = wp.zeros(n, dtype=wp.int32, device=dev)
    perm = wp.array(np.arange(n, dtype=np.int32), device=dev)
    count = wp.full(1, n, dtype=wp.int32, device=dev)
    cases = {
        "1 argument": lambda: wp.launch(_one, dim=n, inputs=[a[0]], device=dev),
        "10 arguments": lambda: wp.launch(_ten, dim=n, inputs=[a[0], a[1], a[2], a[3], v[0], v[1], g, 1.0, 2], outputs=[a[4]], device=dev),
        "the grouped gather (11 arguments)": lambda: wp.launch(P._GATHER4[wp.vec3], dim=n, inputs=[perm, 4, count] + v[:4], outputs=v[4:], device=dev),
        "10 arguments through warp_asph.launch (replayed)": lambda: launch(_ten, dim=n, inputs=[a[0], a[1], a[2], a[3], v[0], v[1], g, 1.0, 2], outputs=[a[4]], device=dev),
    }
    out = {"device": str(wp.get_device(dev))}
    for name, fn in cases.items():
        for _ in range(50):
            fn()
        wp.synchronize_device(dev)
        t0 = time.perf_counter()
        for _ in range(args.launches):
            fn()
        wp.synchronize_device(dev)
        out[name] = round((time.perf_counter() - t0) / args.launches * 1e6, 2)
    print(json.dumps({"us_per_launch": out}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
