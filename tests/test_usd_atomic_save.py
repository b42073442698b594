"""The single-layer USD file survives SIGKILL in the middle of its save, and its in-memory layer
keeps working after every atomic replace (issue 2: "the file is valid after every frame: a crash
loses at most the frame in progress").

The writer child loads warp_asph/usd.py on its own (numpy + pxr, no Warp: 0.8 s instead of 2 s of
start-up) and writes frames of POINTS particles back to back, so nearly all of its time is spent
inside ``write_frame`` (authoring + export of the whole layer) and a kill at a random moment lands
inside a save.
"""

import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from _rundir import ROOT

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom  # noqa: E402

from warp_asph.usd import UsdWriter, open_stage_fresh  # noqa: E402

# 5 MB a frame with schema "both".  At this size the former in-place Sdf.Layer.Save left a file
# that no longer opens in 2 of 10 such kills (measured with warp_asph/usd.py of commit ec91bd4).
POINTS = 100_000
TRIALS = 10

# Frame k: positions k + (i / n) on x, i on y; ids permuted by k (so nothing is stored once for all).
_FRAME = """
def frame(k, n):
    i = np.arange(n)
    pos = np.stack([k + i / n, i.astype(np.float64), np.full(n, -k)], axis=1).astype(np.float32)
    ids = np.roll(i, k).astype(np.int64)
    return {"position": pos, "velocity": pos * 0.5, "radius": np.full(n, 0.01 + 0.001 * k, np.float32),
            "mass": np.full(n, 1.0 + k, np.float32), "density": np.full(n, 1000.0 + k, np.float32), "id": ids}
"""
exec("import numpy as np\n" + _FRAME)  # the parent's copy of frame()

_CHILD = (
    """
import importlib.util, sys, time
import numpy as np
usd_py, path, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
spec = importlib.util.spec_from_file_location("usd_alone", usd_py)
usd = importlib.util.module_from_spec(spec)
spec.loader.exec_module(usd)
"""
    + _FRAME
    + """
w = usd.UsdWriter(path, fps=50, dimension=3, schema="both")
for k in range(10_000):
    data = frame(k, n)
    print("begin", k, flush=True)
    w.write_frame(k, k / 50, data)
    print("end", k, flush=True)
"""
)


def _kill_during_writes(usd_py, path, delay):
    """Start the writer child, SIGKILL it ``delay`` s after frame 0 is written; its output lines."""
    proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(usd_py), str(path), str(POINTS)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)  # fmt: skip
    lines = []
    while True:
        line = proc.stdout.readline()
        assert line, proc.communicate()[1]
        lines.append(line.split())
        if lines[-1] == ["end", "0"]:
            break
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    out, _ = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    return lines + [line.split() for line in out.splitlines()]


def _check_frames(path, completed):
    """``path`` opens (fresh from disk) and holds frames 0..m, m = completed or completed + 1 (a save
    that finished its rename just before the kill), each one whole and right."""
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    assert layer is not None, f"{path} does not open"
    stage = Usd.Stage.Open(layer)
    pts = UsdGeom.Points(stage.GetPrimAtPath("/fluid/points"))
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/fluid/instancer"))
    frames = [int(t) for t in pts.GetPointsAttr().GetTimeSamples()]
    assert frames == list(range(len(frames))) and completed <= frames[-1] <= completed + 1, (completed, frames)
    assert stage.GetEndTimeCode() == frames[-1]
    for k in frames:
        want = frame(k, POINTS)
        assert np.array_equal(np.asarray(pts.GetPointsAttr().Get(k)), want["position"]), k
        assert np.array_equal(np.asarray(inst.GetPositionsAttr().Get(k)), want["position"]), k
        assert np.array_equal(np.asarray(inst.GetIdsAttr().Get(k)), want["id"]), k
        assert np.array_equal(np.asarray(UsdGeom.PrimvarsAPI(pts).GetPrimvar("density").Get(k)), want["density"]), k
    return frames[-1]


def test_sigkill_inside_saves_never_damages_the_single_layer_file(tmp_path):
    """TRIALS kills at random moments of a writer's saves: every time the file opens with every frame
    completed before the kill; the temporary file a kill leaves is removed by the next writer, which
    resumes the file."""
    rng = random.Random(1234)
    inside = 0
    for trial in range(TRIALS):
        path = tmp_path / f"t{trial}" / "fluid.usdc"
        lines = _kill_during_writes(ROOT / "warp_asph" / "usd.py", path, rng.uniform(0.1, 0.6))
        ended = [int(k) for word, k in lines if word == "end"]
        inside += lines[-1][0] == "begin"  # killed inside write_frame
        last = _check_frames(path, ended[-1])
        temps = [p.name for p in path.parent.iterdir() if p.name != "fluid.usdc"]
        assert len(temps) <= 1 and all(t.startswith(".fluid.tmp") for t in temps), temps
        if trial == 0:
            w = UsdWriter(path, fps=50, dimension=3, schema="both", resume_from_frame=last)
            w.write_frame(last + 1, 0.0, frame(last + 1, POINTS))
            w.close()
            assert [p.name for p in path.parent.iterdir()] == ["fluid.usdc"]
            assert _check_frames(path, last + 1) == last + 1
    # the kills did land inside saves (nearly all of the child's time is spent there)
    assert inside >= TRIALS // 2, inside


def test_layer_keeps_working_after_each_atomic_replace(tmp_path):
    """Each save replaces the file (a new inode; no temporary file stays); the writer's in-memory
    layer stays the registered layer of the path and keeps authoring; readers in this process see
    every saved frame, a reader holding the previous version keeps reading it, and a second writer
    on the same path (a rerun in the same process) starts clean."""
    path = tmp_path / "fluid.usdc"
    w = UsdWriter(path, fps=50, dimension=3, schema="points")
    w.write_frame(0, 0.0, frame(0, 100))
    held = Sdf.Layer.OpenAsAnonymous(str(path))  # a reader of version "frame 0" (file-backed crate data)
    registered = Usd.Stage.Open(str(path))  # through the registry: the writer's layer itself
    assert registered.GetRootLayer() is Sdf.Layer.Find(str(path))
    for k in range(1, 4):
        previous = os.open(path, os.O_RDONLY)  # held open: its inode cannot be reused
        try:
            w.write_frame(k, k / 50, frame(k, 100 + k))
            assert os.fstat(previous).st_nlink == 0  # replaced by a new file, not rewritten in place
            assert os.fstat(previous).st_ino != os.stat(path).st_ino
        finally:
            os.close(previous)
        assert sorted(os.listdir(tmp_path)) == ["fluid.usdc"]
        on_disk = open_stage_fresh(path)
        pts = UsdGeom.Points(on_disk.GetPrimAtPath("/fluid/points"))
        assert list(pts.GetPointsAttr().GetTimeSamples()) == [float(i) for i in range(k + 1)]
        assert len(pts.GetPointsAttr().Get(k)) == 100 + k
        live = UsdGeom.Points(registered.GetPrimAtPath("/fluid/points"))
        assert len(live.GetPointsAttr().GetTimeSamples()) == k + 1
    old = Usd.Stage.Open(held)
    assert list(UsdGeom.Points(old.GetPrimAtPath("/fluid/points")).GetPointsAttr().GetTimeSamples()) == [0.0]
    assert np.array_equal(np.asarray(UsdGeom.Points(old.GetPrimAtPath("/fluid/points")).GetPointsAttr().Get(0)),
                          frame(0, 100)["position"])  # fmt: skip
    w.close()
    # a rerun in this process while a reader still holds the registered layer
    w2 = UsdWriter(path, fps=25, dimension=2, schema="points")
    w2.write_frame(0, 0.0, frame(7, 10))
    w2.close()
    fresh = open_stage_fresh(path)
    pts = UsdGeom.Points(fresh.GetPrimAtPath("/fluid/points"))
    assert list(pts.GetPointsAttr().GetTimeSamples()) == [0.0] and len(pts.GetPointsAttr().Get(0)) == 10
    assert fresh.GetTimeCodesPerSecond() == 25
    del registered, fresh, on_disk
    assert len(UsdGeom.Points(Usd.Stage.Open(str(path)).GetPrimAtPath("/fluid/points")).GetPointsAttr().Get(0)) == 10


def test_a_start_does_not_touch_the_previous_file_before_the_first_save(tmp_path, monkeypatch):
    """The writer's first save (at construction) replaces an earlier run's file whole; a failure
    before it leaves that file as it was (Sdf.Layer.CreateNew would have truncated it at once)."""
    path = tmp_path / "fluid.usdc"
    with UsdWriter(path, fps=50, dimension=3) as w:
        w.write_frame(0, 0.0, frame(0, 50))
    before = path.read_bytes()
    import warp_asph.usd as usd_mod

    def fails(layer, p):
        raise OSError("disk full")

    monkeypatch.setattr(usd_mod, "_replace_by_export", fails)
    with pytest.raises(OSError, match="disk full"):
        UsdWriter(path, fps=50, dimension=3)
    assert path.read_bytes() == before


@pytest.mark.parametrize("schema", ["points", "instancer", "both"])
def test_size_estimate_of_the_single_layer(tmp_path, schema):
    """estimated_single_layer_bytes matches what a frame of an adaptive run (every array different
    from frame to frame) adds to the file, within 5 %."""
    from warp_asph.usd import estimated_single_layer_bytes

    rng = np.random.default_rng(0)
    n, path = 5000, tmp_path / "f.usdc"
    sizes = []
    with UsdWriter(path, fps=50, dimension=3, schema=schema) as w:
        for k in range(3):
            w.write_frame(k, k / 50, {"position": rng.random((n, 3), dtype=np.float32),
                                      "velocity": rng.standard_normal((n, 3)).astype(np.float32),
                                      "radius": rng.uniform(0.01, 0.02, n).astype(np.float32),
                                      "mass": rng.random(n).astype(np.float32),
                                      "density": rng.uniform(990.0, 1010.0, n).astype(np.float32),
                                      "id": rng.permutation(n)})  # fmt: skip
            sizes.append(os.path.getsize(path))
    per_frame = np.diff(sizes).mean()
    assert per_frame == pytest.approx(estimated_single_layer_bytes(n, 1, schema), rel=0.05)


def test_large_single_layer_run_recommends_clips(tmp_path, capsys, monkeypatch):
    from _rundir import UNIFORM, with_layout

    from warp_asph.runner import large_single_layer_note, run_scene
    from warp_asph.scene import load_scene

    (tmp_path / "s.toml").write_text(UNIFORM)
    (tmp_path / "c.toml").write_text(with_layout(UNIFORM, "clips"))
    single, clips = load_scene(tmp_path / "s.toml"), load_scene(tmp_path / "c.toml")
    assert large_single_layer_note(single, 200, 30) is None
    note = large_single_layer_note(single, 1_000_000, 100)  # 101 frames x 54 B: 5.1 GB
    assert note.startswith("note: fluid.usdc will be about 5.1 GB") and 'layout = "clips"' in note
    assert len(note.splitlines()) == 1
    assert large_single_layer_note(single, 300_000, 100) is None  # 1.5 GB
    assert large_single_layer_note(clips, 1_000_000, 100) is None
    # the run prints it once, at the start
    monkeypatch.setattr("warp_asph.runner.LARGE_SINGLE_LAYER_BYTES", 1000)
    text = UNIFORM.replace("end_time = 0.6", "end_time = 0.04")
    (tmp_path / "short.toml").write_text(text)
    run_scene(load_scene(tmp_path / "short.toml"), tmp_path / "o", device="cpu", log=None)
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("note:")]
    assert len(err) == 1 and 'layout = "clips"' in err[0], err
