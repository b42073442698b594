"""Helpers of test_checkpoint.py and test_run_safety.py: tiny scenes and readers of a run folder."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: 2-D, 200 particles, 30 frames: a block thrown at the right wall (about 1 s on one CPU core)
UNIFORM = """
[simulation]
dimension = 2
domain_min = [0.0, 0.0]
domain_max = [0.8, 0.5]
end_time = 0.6
fps = 50
[fluid]
spacing = 0.02
[[fluid.block]]
min = [0.0, 0.0]
max = [0.2, 0.4]
velocity = [2.0, 0.0]
[output]
checkpoint_every = 5
preview = false
"""

#: 2-D adaptive (ratio 16), 374 particles growing to about 445 by splits within 10 frames
ADAPTIVE = """
[simulation]
dimension = 2
domain_min = [0.0, 0.0]
domain_max = [0.8, 0.5]
end_time = 0.2
fps = 50
[fluid]
spacing = 0.01
[[fluid.block]]
min = [0.0, 0.0]
max = [0.2, 0.4]
velocity = [2.0, 0.0]
[adaptivity]
enabled = true
ratio = 16
[output]
checkpoint_every = 3
preview = false
"""


def metrics(run_dir) -> list[dict]:
    """metrics.jsonl rows; every line must be whole JSON."""
    return [json.loads(line) for line in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]


def usd_frames(path) -> dict[int, dict[str, np.ndarray]]:
    """Every frame of a run's USD file (either layout), read fresh from disk: frame -> arrays of
    /fluid/points."""
    from pxr import UsdGeom

    from warp_asph.usd import open_stage_fresh

    stage = open_stage_fresh(path)  # not the layer registry's (possibly open) copy; clips resolve
    pts = UsdGeom.Points(stage.GetPrimAtPath("/fluid/points"))
    pv = UsdGeom.PrimvarsAPI(pts)
    attrs = {
        "position": pts.GetPointsAttr(),
        "velocity": pts.GetVelocitiesAttr(),
        "id": pts.GetIdsAttr(),
        "mass": pv.GetPrimvar("mass"),
        "radius": pv.GetPrimvar("radius"),
        "density": pv.GetPrimvar("density"),
    }
    sim_time = stage.GetPrimAtPath("/fluid").GetAttribute("warp_asph:simTime")
    out = {}
    for t in attrs["position"].GetTimeSamples():
        frame = {k: np.array(a.Get(t)) for k, a in attrs.items()}
        frame["time"] = np.array(sim_time.Get(t))
        out[int(t)] = frame
    return out


def with_layout(scene_text: str, layout: str) -> str:
    """A scene of this file with ``[output] layout = LAYOUT`` (its [output] table is the last one)."""
    assert scene_text.rstrip().splitlines()[-1] != "[output]" and "[output]" in scene_text
    return scene_text.replace("[output]\n", f'[output]\nlayout = "{layout}"\n')


def clip_frame_files(run_dir, stem="fluid", temps_allowed=0) -> list[int]:
    """The frames of the clips layout's frame files in RUN_DIR/frames; asserts that nothing else is
    there but the manifest and at most ``temps_allowed`` temporary files (of a save cut by a kill)."""
    names = sorted(p.name for p in (Path(run_dir) / "frames").iterdir())
    assert f"{stem}.manifest.usda" in names, names
    names.remove(f"{stem}.manifest.usda")
    temps = [n for n in names if n.startswith(f".{stem}.") and ".tmp" in n]
    assert len(temps) <= temps_allowed, names
    names = [n for n in names if n not in temps]
    assert all(n.startswith(f"{stem}.") and n.endswith(".usdc") for n in names), names
    return [int(n.split(".")[1]) for n in names]


def checkpoint_state(run_dir) -> dict[str, np.ndarray]:
    from warp_asph.checkpoint import read_checkpoint

    return read_checkpoint(run_dir).state


def assert_same_run(a, b, usd="fluid.usdc"):
    """Two run folders hold bit-identical results: final state, every USD frame, metrics (but wall times)."""
    sa, sb = checkpoint_state(a), checkpoint_state(b)
    assert sorted(sa) == sorted(sb)
    for k in sa:
        assert sa[k].shape == sb[k].shape and np.array_equal(sa[k], sb[k]), f"final state differs in {k}"
    fa, fb = usd_frames(Path(a) / usd), usd_frames(Path(b) / usd)
    assert sorted(fa) == sorted(fb)
    for t in fa:
        for k in fa[t]:
            assert np.array_equal(fa[t][k], fb[t][k]), f"USD frame {t} differs in {k}"
    ma, mb = metrics(a), metrics(b)
    assert [r["frame"] for r in mb] == [r["frame"] for r in ma]
    for ra, rb in zip(ma, mb):
        ra, rb = dict(ra), dict(rb)
        ra.pop("wall_seconds"), rb.pop("wall_seconds")
        assert ra == rb


def cli(*args, **kw) -> list[str]:
    """The command line of ``python -m warp_asph.cli ARGS`` (what the warp-asph script calls)."""
    return [sys.executable, "-m", "warp_asph.cli", *map(str, args)]


def run_cli(*args, timeout=300) -> subprocess.CompletedProcess:
    return subprocess.run(cli(*args), capture_output=True, text=True, timeout=timeout, cwd=ROOT)
