"""Measured device-memory bandwidth (benchmark script, not a test).

    python benchmarks/bandwidth.py --device cuda:0

A large device-to-device copy (bytes read + bytes written over the median
time of many copies, after warm-up): the ceiling against which
docs/performance.md states the floor of a step.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import warp as wp


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--mib", type=int, default=2048)
    ap.add_argument("--repeat", type=int, default=30)
    args = ap.parse_args()
    wp.config.log_level = 30
    wp.init()
    n = args.mib * 1024 * 1024 // 4
    a = wp.array(np.random.default_rng(0).random(n, dtype=np.float32), device=args.device)
    b = wp.empty_like(a)
    for _ in range(3):
        wp.copy(b, a)
    wp.synchronize_device(args.device)
    ts = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        wp.copy(b, a)
        wp.synchronize_device(args.device)
        ts.append(time.perf_counter() - t0)
    t = float(np.median(ts))
    print(json.dumps({"device": args.device, "bytes": 2 * 4 * n, "ms": 1e3 * t, "GB_per_s": 2 * 4 * n / t / 1e9}))


if __name__ == "__main__":
    main()
