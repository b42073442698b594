"""End to end through the command line: USD read back with pxr, metrics.jsonl, preview."""

import json
import subprocess
import sys

import numpy as np
import pytest

from warp_asph.cli import main

SCENE = """
[simulation]
dimension = 2
domain_min = [0.0, 0.0]
domain_max = [0.6, 0.4]
end_time = 0.1
fps = 50
[fluid]
spacing = 0.025
[[fluid.block]]
min = [0.0, 0.0]
max = [0.2, 0.3]
[[fluid.sphere]]
center = [0.45, 0.25]
radius = 0.06
velocity = [0.0, -1.0]
[[obstacle]]
min = [0.3, 0.0]
max = [0.35, 0.08]
[output]
usd = "fluid.usdc"
schema = "both"
"""


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    scene = d / "tank.toml"
    scene.write_text(SCENE)
    rc = main(["run", str(scene), "--device", "cpu", "--quiet"])
    assert rc == 0
    return d / "tank"


def test_outputs_exist(run_dir):
    for name in ("fluid.usdc", "metrics.jsonl", "preview.png", "summary.json"):
        assert (run_dir / name).is_file(), name
    assert (run_dir / "preview.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_metrics(run_dir):
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["frame"] for r in rows] == list(range(6))  # frame 0 at t = 0, then 0.1 s at 50 fps
    assert rows[-1]["time"] == pytest.approx(0.1)
    for key in ("frame", "time", "particles", "total_mass", "avg_density_error", "max_density_error", "pressure_iterations", "steps", "wall_seconds"):
        assert key in rows[-1]
    for r in rows[1:]:
        assert r["steps"] >= 1
        assert r["pressure_iterations"] >= 2
        assert r["avg_density_error"] <= 0.001 * 1.0001
    m0 = rows[0]["total_mass"]
    assert all(abs(r["total_mass"] - m0) <= 1e-9 * m0 for r in rows)


def test_usd_read_back(run_dir):
    from pxr import Usd, UsdGeom

    stage = Usd.Stage.Open(str(run_dir / "fluid.usdc"))
    assert stage.GetTimeCodesPerSecond() == 50
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    pts = UsdGeom.Points(stage.GetPrimAtPath("/fluid/points"))
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/fluid/instancer"))
    assert pts and inst
    times = pts.GetPointsAttr().GetTimeSamples()
    assert times == [float(k) for k in range(6)]
    rows = [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    for t, row in zip(times, rows):
        p = np.array(pts.GetPointsAttr().Get(t))
        assert len(p) == row["particles"]
        ids = np.array(pts.GetIdsAttr().Get(t))
        assert len(np.unique(ids)) == len(ids) == len(p)
        radius = np.array(UsdGeom.PrimvarsAPI(pts).GetPrimvar("radius").Get(t))
        assert np.allclose(radius, 0.5 * 0.025, rtol=0.02)
        widths = np.array(pts.GetWidthsAttr().Get(t))
        assert np.allclose(widths, 2 * radius)
        ipos = np.array(inst.GetPositionsAttr().Get(t))
        assert len(ipos) == len(np.array(inst.GetProtoIndicesAttr().Get(t))) == len(np.array(inst.GetIdsAttr().Get(t))) == len(p)
        # positions are inside the domain and the 2-D points lie in z = 0
        assert np.all(p[:, 2] == 0)
        assert p[:, 0].min() >= 0 and p[:, 0].max() <= 0.6 and p[:, 1].min() >= 0 and p[:, 1].max() <= 0.4


def test_console_entry_point_runs(tmp_path):
    """`python -m warp_asph.cli` is what the `warp-asph` script calls."""
    scene = tmp_path / "s.toml"
    scene.write_text(SCENE.replace("end_time = 0.1", "end_time = 0.02"))
    r = subprocess.run([sys.executable, "-m", "warp_asph.cli", "run", str(scene), "--out", str(tmp_path / "o"), "--device", "cpu", "--quiet"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "done:" in r.stdout
    assert (tmp_path / "o" / "fluid.usdc").is_file()
