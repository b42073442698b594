#!/usr/bin/env python
"""Measure what a SIGKILL costs: frames lost, and whether ``warp-asph resume`` gives the uninterrupted result.

Runs a scene once uninterrupted, then ``--trials`` times: start ``warp-asph run`` in a
subprocess, SIGKILL it at a random moment of the run, then count

- done: frames with a metrics.jsonl line (every line must be whole JSON);
- usd: frames the USD file holds (it must open); lost = done - usd (frames reported
  complete but not on disk; the frame in progress is not counted, it was not done);
- ckpt: the frame of checkpoint.npz (frames to simulate again on resume: done - ckpt);

then ``warp-asph resume DIR`` and compare the final state, every USD frame and the
metrics with the uninterrupted run (bit-identical on the CPU).

    python benchmarks/kill_resume.py [--scene S.toml] [--trials 10] [--device cpu] [--layout single|clips]
    python benchmarks/kill_resume.py --spacing 0.004 --end-time 0.5 --layout clips

Without --scene: a 2-D dam break (spacing 0.01: 800 particles; --spacing 0.004: 5,000),
--end-time 1.0 s at 50 fps, checkpoint_every = 5; --layout sets its [output] layout.
"""

from __future__ import annotations

import argparse
import json
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

SCENE = """
[simulation]
dimension = 2
domain_min = [0.0, 0.0]
domain_max = [0.8, 0.5]
end_time = {end_time}
fps = 50
[fluid]
spacing = {spacing}
[[fluid.block]]
min = [0.0, 0.0]
max = [0.2, 0.4]
[output]
layout = "{layout}"
checkpoint_every = 5
preview = false
"""


def cmd(*args):
    return [sys.executable, "-m", "warp_asph.cli", *map(str, args)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", help="scene file (default: a small 2-D dam break)")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--layout", choices=("single", "clips"), default="single", help="[output] layout of the built-in scene")
    ap.add_argument("--spacing", type=float, default=0.01, help="particle spacing of the built-in scene [m]")
    ap.add_argument("--end-time", type=float, default=1.0, help="end time of the built-in scene [s]")
    args = ap.parse_args()
    from _rundir import assert_same_run, metrics, usd_frames
    from warp_asph.checkpoint import read_checkpoint

    rng = random.Random(args.seed)
    work = Path(tempfile.mkdtemp(prefix="kill_resume_"))
    scene = Path(args.scene) if args.scene else work / "scene.toml"
    if not args.scene:
        scene.write_text(SCENE.format(spacing=args.spacing, end_time=args.end_time, layout=args.layout))
    t0 = time.perf_counter()
    subprocess.run(cmd("run", scene, "--out", work / "full", "--device", args.device, "--quiet"), check=True, cwd=ROOT)
    full_wall = time.perf_counter() - t0
    full = json.loads((work / "full" / "summary.json").read_text())
    n_frames = full["frames"]
    print(f"uninterrupted: {full['particles']} particles, {n_frames} frames in {full_wall:.1f} s (with start-up); "
          f"kills at uniform random times in it")
    print("trial  kill_s  done  usd  lost  ckpt  resimulated  resume  identical")
    lost_max, identical_all, broken = 0, True, 0
    for k in range(args.trials):
        out = work / f"kill{k}"
        proc = subprocess.Popen(cmd("run", scene, "--out", out, "--device", args.device, "--quiet"), cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        # wait for the first frame (start-up done), then a random part of the remaining run
        while not (out / "metrics.jsonl").is_file():
            time.sleep(0.005)
        delay = rng.uniform(0.0, 0.9 * full_wall)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        rows = metrics(out)
        done = rows[-1]["frame"] if rows else -1
        try:
            usd = max(usd_frames(out / "fluid.usdc"), default=-1)
        except Exception as e:  # a USD file that no longer opens: every frame lost
            print(f"    USD output does not open: {str(e).strip().splitlines()[-1][:120]}")
            usd, broken = -1, broken + 1
        ckpt = read_checkpoint(out).frame
        lost = max(done - usd, 0)
        r = subprocess.run(cmd("resume", out, "--quiet"), cwd=ROOT, capture_output=True, text=True)
        try:
            assert_same_run(work / "full", out)
            same = True
        except AssertionError as e:
            same = False
            print("   ", e)
        lost_max = max(lost_max, lost)
        identical_all &= same and r.returncode == 0
        print(f"{k:5d}  {delay:6.2f}  {done:4d}  {usd:3d}  {lost:4d}  {ckpt:4d}  {done - ckpt:11d}  rc={r.returncode:<3d}  {same}")
    print(f"USD output unreadable after the kill: {broken} of {args.trials}")
    print(f"frames lost (reported complete, not on disk): at most {lost_max}; resume bit-identical in every trial: {identical_all}")
    print(f"(run folders in {work})")
    return 0 if identical_all and lost_max == 0 and broken == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
