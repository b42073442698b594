"""Measured USD write time per frame (benchmark script, not a test).

    python benchmarks/usd_write_time.py [--particles 1000000] [--frames 8] [--out DIR]
    python benchmarks/usd_write_time.py --particles 100000 --frames 50 --no-background

The second form shows how the single layer's cost per frame grows (its every save
rewrites all frames so far, atomically) while the clips layout's does not: compare
``frame1_ms`` with ``last_ms`` and ``last_over_frame1``.

Host I/O only (no simulation, no GPU): frames of N particles in 3-D with
every field (position, velocity, radius, mass, density, id), schema "both"
(PointInstancer and Points), written

Before each run the page cache is synced (``os.sync``), so no run pays for
flushing the previous one's data.

- ``single``: :class:`warp_asph.usd.UsdWriter`, all frames in one layer,
  written whole to a temporary file and renamed over the file after every frame;
- ``clips``: :class:`warp_asph.usd_clips.UsdClipsWriter`, one layer per frame
  plus the top-level rewritten after every frame;
- ``background``: the clips writer behind
  :class:`warp_asph.async_writer.BackgroundWriter`; what is timed is the
  caller's (the simulation's) time inside ``write_frame`` while a stand-in
  simulation step (sleep of ``--sim-seconds``, default 1.5 x the measured
  clips write time) runs between frames, and, with no step between frames
  (a simulation faster than the disk), the caller's wait per frame; and
  with a pure-Python busy loop as the step (holds the GIL throughout), the
  fraction of its work rate that is left while the worker writes.

Per layout: the median and the first/last of the per-frame wall times of
``write_frame`` (the first frame is left out of the median: it pays for
one-off imports and allocations), bytes on disk per frame, and the process's
resident memory growth over the run.  Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from warp_asph.async_writer import BackgroundWriter  # noqa: E402
from warp_asph.usd import make_writer  # noqa: E402


def make_frames(n: int, count: int) -> list[dict]:
    rng = np.random.default_rng(0)
    frames = []
    for k in range(count):
        m = n - 7 * k  # the count changes from frame to frame, as with adaptivity
        frames.append({
            "position": rng.random((m, 3), dtype=np.float32),
            "velocity": rng.standard_normal((m, 3)).astype(np.float32),
            "radius": rng.uniform(0.002, 0.01, m).astype(np.float32),
            "mass": rng.uniform(0.5, 2.0, m).astype(np.float32),
            "density": rng.uniform(950.0, 1050.0, m).astype(np.float32),
            "pressure": rng.uniform(0.0, 1e3, m).astype(np.float32),
            "id": np.arange(m, dtype=np.int64) + k,
        })
    return frames


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def dir_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.rglob("*") if p.is_file())


def stats(ts: list[float], cpu: list[float] | None = None) -> dict:
    rest = ts[1:] if len(ts) > 1 else ts
    out = {
        "median_ms": round(1000 * float(np.median(rest)), 1),
        "first_ms": round(1000 * ts[0], 1),
        "frame1_ms": round(1000 * ts[min(1, len(ts) - 1)], 1),  # the first frame without one-off costs
        "last_ms": round(1000 * ts[-1], 1),
        "last_over_frame1": round(ts[-1] / ts[min(1, len(ts) - 1)], 2),
        "all_ms": [round(1000 * t, 1) for t in ts],
    }
    if cpu is not None:  # CPU time of the writing thread; the rest of the wall time is waiting on the disk
        out["median_cpu_ms"] = round(1000 * float(np.median(cpu[1:] if len(cpu) > 1 else cpu)), 1)
    return out


def run_layout(layout: str, frames: list[dict], out: Path) -> dict:
    d = out / layout
    shutil.rmtree(d, ignore_errors=True)
    os.sync()  # start with no dirty pages of the previous run being flushed
    rss0 = rss_mib()
    w = make_writer(d / "fluid.usdc", layout=layout, fps=60, dimension=3, schema="both")
    ts, cpu = [], []
    for k, f in enumerate(frames):
        t0, c0 = time.perf_counter(), time.thread_time()
        w.write_frame(k, k / 60, f)
        ts.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    w.close()
    res = stats(ts, cpu)
    res["bytes_per_frame"] = dir_bytes(d) // len(frames)
    res["rss_growth_mib"] = round(rss_mib() - rss0, 1)
    del w
    return res


def busy(seconds: float) -> int:
    """Pure-Python work for ``seconds`` of wall time; returns the iterations done.

    A stand-in simulation step that needs the GIL all the time (the worst
    case: Warp launches release it while a CPU kernel runs)."""
    k, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        k += 1
    return k


def run_background(frames: list[dict], out: Path, sim_seconds: float) -> dict:
    res = {}
    alone = busy(sim_seconds) / sim_seconds
    for label, step in (("sim_slower_than_disk", sim_seconds), ("sim_faster_than_disk", 0.0),
                        ("sim_python_busy", sim_seconds)):
        d = out / f"background_{label}"
        shutil.rmtree(d, ignore_errors=True)
        os.sync()
        w = BackgroundWriter(make_writer(d / "fluid.usdc", layout="clips", fps=60, dimension=3,
                                         schema="both"), max_queued=2)
        ts, iters = [], 0
        t_run = time.perf_counter()
        for k, f in enumerate(frames):
            if step and label == "sim_python_busy":
                iters += busy(step)  # the simulation computing the next frame, holding the GIL
            elif step:
                time.sleep(step)  # the simulation computing the next frame (GIL released)
            t0 = time.perf_counter()
            w.write_frame(k, k / 60, f)
            ts.append(time.perf_counter() - t0)
        t_close = time.perf_counter()
        w.close()
        done = time.perf_counter()
        r = stats(ts)
        r["step_seconds"] = round(step, 3)
        r["close_drain_ms"] = round(1000 * (done - t_close), 1)
        r["total_s"] = round(done - t_run, 2)
        if label == "sim_python_busy":
            # fraction of the step's work done while the worker writes (1 = no slowdown)
            r["sim_throughput_vs_alone"] = round(iters / (step * len(frames)) / alone, 3)
        res[label] = r
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--particles", type=int, default=1_000_000)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--out", default=None, help="folder to write into (default: a temporary one, removed)")
    ap.add_argument("--sim-seconds", type=float, default=None)
    ap.add_argument("--layouts", default="single,clips", help="order of the foreground runs")
    ap.add_argument("--no-background", action="store_true", help="skip the background-writer runs")
    args = ap.parse_args()

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="usd_write_time_"))
    out.mkdir(parents=True, exist_ok=True)
    frames = make_frames(args.particles, args.frames)
    try:
        result = {
            "particles": args.particles,
            "frames": args.frames,
            "schema": "both",
            "dimension": 3,
            "host": {"machine": platform.machine(), "cpus": os.cpu_count(),
                     "python": platform.python_version()},
            "out": str(out),
        }
        from pxr import Usd

        result["usd_version"] = ".".join(map(str, Usd.GetVersion()))
        for layout in args.layouts.split(","):
            result[layout] = run_layout(layout, frames, out)
        if not args.no_background:
            sim = args.sim_seconds if args.sim_seconds is not None else 1.5 * result["clips"]["median_ms"] / 1000
            result["background_clips"] = run_background(frames, out, sim)
    finally:
        if not args.out:
            shutil.rmtree(out, ignore_errors=True)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
