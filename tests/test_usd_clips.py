"""The value-clip layout: one layer per frame stitched into a top-level stage.

Synthetic frames with changing particle counts; every check reads the files
back from disk with pxr.
"""

import os

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom  # noqa: E402

from warp_asph.usd import UsdWriter, make_writer, open_stage_fresh, read_usd_summary  # noqa: E402
from warp_asph.usd_clips import FRAMES_DIR, UsdClipsWriter  # noqa: E402

COUNTS = [10, 14, 7, 7, 12]  # births and deaths between frames
FPS = 25.0


def make_frame(n, frame, with_velocity=True):
    rng = np.random.default_rng(7 + frame)
    f = {
        "position": rng.random((n, 3), dtype=np.float32),
        "radius": rng.uniform(0.01, 0.05, n).astype(np.float32),
        "mass": rng.uniform(0.5, 2.0, n),
        "density": rng.uniform(900.0, 1100.0, n),
        "id": (np.arange(n, dtype=np.int64) * 5 + frame),
    }
    if with_velocity:
        f["velocity"] = rng.standard_normal((n, 3)).astype(np.float32)
    return f


def frames_data():
    # frame 3 has no velocity: written as a value block, not a stale array
    return [make_frame(n, k, with_velocity=(k != 3)) for k, n in enumerate(COUNTS)]


def check_frame(stage, t, f):
    """The composed stage at time code t shows exactly frame f."""
    n = len(f["position"])
    pts = UsdGeom.Points(stage.GetPrimAtPath("/fluid/points"))
    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/fluid/instancer"))
    np.testing.assert_array_equal(np.asarray(pts.GetPointsAttr().Get(t)), f["position"])
    np.testing.assert_array_equal(np.asarray(inst.GetPositionsAttr().Get(t)), f["position"])
    np.testing.assert_array_equal(np.asarray(pts.GetWidthsAttr().Get(t)), 2 * f["radius"])
    for prim in (pts.GetPrim(), inst.GetPrim()):
        pv = UsdGeom.PrimvarsAPI(prim)
        np.testing.assert_array_equal(np.asarray(pv.GetPrimvar("radius").Get(t)), f["radius"])
        np.testing.assert_allclose(np.asarray(pv.GetPrimvar("mass").Get(t)), f["mass"], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(inst.GetScalesAttr().Get(t))[:, 1], f["radius"])
    np.testing.assert_array_equal(np.asarray(inst.GetIdsAttr().Get(t)), f["id"])
    assert len(inst.GetProtoIndicesAttr().Get(t)) == n
    vel = pts.GetVelocitiesAttr().Get(t)
    if "velocity" in f:
        np.testing.assert_array_equal(np.asarray(vel), f["velocity"])
    else:
        assert vel is None  # blocked in this frame's clip


def test_top_level_valid_after_every_frame(tmp_path):
    path = tmp_path / "fluid.usdc"
    data = frames_data()
    w = UsdClipsWriter(path, fps=FPS, dimension=3, schema="both")
    # before any frame: a valid, empty stage
    st = open_stage_fresh(path)
    assert st.GetDefaultPrim().GetPath() == Sdf.Path("/fluid")
    assert not UsdGeom.Points(st.GetPrimAtPath("/fluid/points")).GetPointsAttr().GetTimeSamples()
    for k, f in enumerate(data):
        w.write_frame(k, k / FPS, f)
        st = open_stage_fresh(path)  # what a reader sees now, from disk
        assert (st.GetStartTimeCode(), st.GetEndTimeCode()) == (0, k)
        pts = UsdGeom.Points(st.GetPrimAtPath("/fluid/points"))
        assert list(pts.GetPointsAttr().GetTimeSamples()) == [float(i) for i in range(k + 1)]
        for i in range(k + 1):
            check_frame(st, float(i), data[i])
        # no temporary file is left behind beside the outputs
        assert not [n for n in os.listdir(tmp_path) if n.startswith(".")]
        assert not [n for n in os.listdir(tmp_path / FRAMES_DIR) if n.startswith(".")]
    w.close()

    st = Usd.Stage.Open(str(path))
    assert (st.GetStartTimeCode(), st.GetEndTimeCode()) == (0, len(COUNTS) - 1)
    assert st.GetTimeCodesPerSecond() == FPS and st.GetFramesPerSecond() == FPS
    assert UsdGeom.GetStageUpAxis(st) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(st) == 1.0
    # several time codes, including changed counts; between two frames of
    # different counts the earlier frame is held (USD blends only arrays of
    # equal length)
    for t, k in ((0.0, 0), (0.5, 0), (1.0, 1), (1.5, 1), (2.0, 2), (3.0, 3), (3.5, 3), (4.0, 4), (4.75, 4)):
        check_frame(st, t, data[k])
        assert len(UsdGeom.Points(st.GetPrimAtPath("/fluid/points")).GetPointsAttr().Get(t)) == COUNTS[k]
    # frames 2 and 3 have equal counts: between them USD interpolates linearly
    # across the clip boundary, as it does between samples of one layer
    mid = np.asarray(UsdGeom.Points(st.GetPrimAtPath("/fluid/points")).GetPointsAttr().Get(2.5))
    np.testing.assert_allclose(mid, 0.5 * (data[2]["position"] + data[3]["position"]), rtol=1e-6)

    clips = Usd.ClipsAPI(st.GetPrimAtPath("/fluid"))
    assert [a.path for a in clips.GetClipAssetPaths()] == [
        f"./{FRAMES_DIR}/fluid.{k:04d}.usdc" for k in range(len(COUNTS))]
    assert clips.GetClipPrimPath() == "/fluid"
    assert clips.GetClipManifestAssetPath().path == f"./{FRAMES_DIR}/fluid.manifest.usda"
    assert [tuple(a) for a in clips.GetClipActive()] == [(k, k) for k in range(len(COUNTS))]
    assert [tuple(a) for a in clips.GetClipTimes()] == [(k, k) for k in range(len(COUNTS))]
    # the top-level itself carries no samples: the frames live in the clips
    top = Sdf.Layer.OpenAsAnonymous(str(path))
    assert top.GetAttributeAtPath("/fluid/points.points").GetInfo("timeSamples") == {}

    s = read_usd_summary(path)
    assert s["frames"] == [float(k) for k in range(len(COUNTS))]
    assert [s["counts"][float(k)] for k in range(len(COUNTS))] == COUNTS


def test_each_frame_layer_is_a_stage_of_its_own(tmp_path):
    path = tmp_path / "fluid.usdc"
    data = frames_data()[:3]
    with UsdClipsWriter(path, fps=FPS, dimension=3, schema="points", up_axis="Z",
                        meters_per_unit=0.01) as w:
        for k, f in enumerate(data):
            w.write_frame(k, k / FPS, f)
    assert sorted(os.listdir(tmp_path / FRAMES_DIR)) == [
        "fluid.0000.usdc", "fluid.0001.usdc", "fluid.0002.usdc", "fluid.manifest.usda"]
    for k, f in enumerate(data):
        st = Usd.Stage.Open(str(tmp_path / FRAMES_DIR / f"fluid.{k:04d}.usdc"))
        assert st.GetDefaultPrim().GetPath() == Sdf.Path("/fluid")
        assert UsdGeom.GetStageUpAxis(st) == UsdGeom.Tokens.z
        assert UsdGeom.GetStageMetersPerUnit(st) == pytest.approx(0.01)
        pts = UsdGeom.Points(st.GetPrimAtPath("/fluid/points"))
        assert list(pts.GetPointsAttr().GetTimeSamples()) == [float(k)]  # only its own frame
        np.testing.assert_array_equal(np.asarray(pts.GetPointsAttr().Get(k)), f["position"])
    assert not Usd.Stage.Open(str(path)).GetPrimAtPath("/fluid/instancer")


def test_clips_compose_to_the_single_layer_stage(tmp_path):
    """Same frames through both layouts: every attribute agrees at every frame and between frames."""
    data = frames_data()
    for layout in ("single", "clips"):
        with make_writer(tmp_path / layout / "fluid.usdc", layout=layout, fps=FPS,
                         dimension=3, schema="both") as w:
            for k, f in enumerate(data):
                w.write_frame(k, k / FPS, f)
    single = Usd.Stage.Open(str(tmp_path / "single" / "fluid.usdc"))
    clips = Usd.Stage.Open(str(tmp_path / "clips" / "fluid.usdc"))
    assert [p.GetPath() for p in single.TraverseAll()] == [p.GetPath() for p in clips.TraverseAll()]
    compared = 0
    for prim in single.TraverseAll():
        other = clips.GetPrimAtPath(prim.GetPath())
        assert other.GetTypeName() == prim.GetTypeName()
        for attr in prim.GetAttributes():
            o = other.GetAttribute(attr.GetName())
            assert o, attr.GetPath()
            for k in np.arange(0.0, len(COUNTS), 0.5):
                a, b = attr.Get(k), o.Get(k)
                if a is None or isinstance(a, (float, int, str)):
                    assert a == b, (attr.GetPath(), k)
                else:
                    np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=str(attr.GetPath()))
                compared += 1
    assert compared > 40 * len(COUNTS)


def test_new_run_replaces_old_frames(tmp_path):
    path = tmp_path / "fluid.usdc"
    with UsdClipsWriter(path, fps=FPS, dimension=3) as w:
        for k in range(4):
            w.write_frame(k, k / FPS, make_frame(5, k))
    other = tmp_path / FRAMES_DIR / "fluid.v2.0000.usdc"  # another output's file: kept
    other.write_bytes(b"")
    with UsdClipsWriter(path, fps=FPS, dimension=3) as w:
        for k in range(2):
            w.write_frame(k, k / FPS, make_frame(6, k))
    assert sorted(os.listdir(tmp_path / FRAMES_DIR)) == [
        "fluid.0000.usdc", "fluid.0001.usdc", "fluid.manifest.usda", "fluid.v2.0000.usdc"]
    s = read_usd_summary(path)
    assert s["frames"] == [0.0, 1.0] and s["counts"] == {0.0: 6, 1.0: 6}


def test_bad_layout():
    with pytest.raises(ValueError, match="layout"):
        make_writer("x.usdc", layout="frames", fps=30, dimension=3)
    assert not os.path.exists("x.usdc")


def test_single_writer_unchanged_by_factory(tmp_path):
    w = make_writer(tmp_path / "a.usdc", fps=30, dimension=3)
    assert isinstance(w, UsdWriter)
    w.close()


SCENE_OUTPUT = """
[simulation]
dimension = 2
domain_min = [0.0, 0.0]
domain_max = [0.4, 0.3]
[fluid]
spacing = 0.025
[[fluid.block]]
min = [0.0, 0.0]
max = [0.15, 0.2]
[output]
"""


@pytest.mark.parametrize("line, key, word", [
    ('layout = "frames"', "output.layout", "'single', 'clips'"),
    ("layout = 1", "output.layout", "string"),
    ('write_in_background = "yes"', "output.write_in_background", "true or false"),
])
def test_bad_output_keys_exit_2(tmp_path, capsys, line, key, word):
    from warp_asph.cli import main

    (tmp_path / "s.toml").write_text(SCENE_OUTPUT + line + "\n")
    with pytest.raises(SystemExit) as e:
        main(["run", str(tmp_path / "s.toml"), "--device", "cpu", "--quiet"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and key in err[0] and word in err[0], err
    assert not (tmp_path / "s").exists()  # nothing written


def test_output_key_defaults():
    import tomllib

    from warp_asph.scene import parse_scene

    out = parse_scene(tomllib.loads(SCENE_OUTPUT)).output
    assert (out.layout, out.write_in_background) == ("single", True)
    out = parse_scene(tomllib.loads(SCENE_OUTPUT + 'layout = "clips"\nwrite_in_background = false\n')).output
    assert (out.layout, out.write_in_background) == ("clips", False)
