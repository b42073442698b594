"""Tests for warp_asph.usd (frame writers) and warp_asph.preview (PNG previews).

Synthetic particle dicts only; no simulation.
"""

import os
import shutil
import struct
import zlib

import numpy as np
import pytest

from warp_asph.preview import BACKGROUND, write_png, write_preview_png
from warp_asph.usd import NullWriter, UsdWriter, make_writer, read_usd_summary

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom  # noqa: E402

COUNTS = [10, 12, 9, 15, 15]
FPS = 24.0


def make_frame(n, frame, dimension=3, seed=0):
    rng = np.random.default_rng(seed + 1000 * frame)
    pos = rng.random((n, 3), dtype=np.float32)
    if dimension == 2:
        pos[:, 2] = 0.0
    # ids: persistent but with births/deaths between frames
    ids = (np.arange(n, dtype=np.int64) * 3 + frame).astype(np.int64)
    return {
        "position": pos,
        "velocity": rng.standard_normal((n, 3)).astype(np.float32),
        "mass": rng.uniform(0.5, 2.0, n),
        "radius": rng.uniform(0.01, 0.05, n).astype(np.float32),
        "density": rng.uniform(900.0, 1100.0, n),
        "pressure": rng.uniform(0.0, 10.0, n),
        "id": ids,
    }


def write_run(path, schema, ext_copy_dir=None):
    """Write COUNTS frames; optionally copy + reopen the file after every frame."""
    frames = []
    w = UsdWriter(path, fps=FPS, dimension=3, schema=schema)
    try:
        for k, n in enumerate(COUNTS):
            f = make_frame(n, k)
            frames.append(f)
            w.write_frame(k, k / FPS, f)
            if ext_copy_dir is not None:
                copy = os.path.join(ext_copy_dir, f"copy_{k}{os.path.splitext(path)[1]}")
                shutil.copyfile(path, copy)
                st = Usd.Stage.Open(copy)
                assert st is not None
                prim = st.GetPrimAtPath("/fluid/points" if schema != "instancer"
                                        else "/fluid/instancer")
                assert prim.IsValid()
                attr = (UsdGeom.Points(prim).GetPointsAttr() if schema != "instancer"
                        else UsdGeom.PointInstancer(prim).GetPositionsAttr())
                assert list(attr.GetTimeSamples()) == [float(i) for i in range(k + 1)]
                assert len(attr.Get(k)) == n
                assert st.GetEndTimeCode() == k
    finally:
        w.close()
    return frames


def open_fresh(path):
    return Usd.Stage.Open(Sdf.Layer.OpenAsAnonymous(str(path)))


@pytest.mark.parametrize("schema", ["both", "points", "instancer"])
@pytest.mark.parametrize("ext", [".usdc", ".usda"])
def test_roundtrip(tmp_path, schema, ext):
    path = str(tmp_path / f"run{ext}")
    frames = write_run(path, schema, ext_copy_dir=str(tmp_path))
    assert not os.path.exists(path + ".json")  # no sidecar
    assert sorted(os.listdir(tmp_path)) == sorted(
        [f"run{ext}"] + [f"copy_{k}{ext}" for k in range(len(COUNTS))])

    s = read_usd_summary(path)
    times = [float(k) for k in range(len(COUNTS))]
    assert s["frames"] == times
    assert s["fps"] == FPS
    assert [s["counts"][t] for t in times] == COUNTS
    for k, t in enumerate(times):
        ids = s["ids"][t]
        assert len(np.unique(ids)) == len(ids) == COUNTS[k]
        np.testing.assert_array_equal(ids, frames[k]["id"])
        np.testing.assert_array_equal(s["radius"][t], frames[k]["radius"])

    st = open_fresh(path)
    assert st.GetTimeCodesPerSecond() == FPS
    assert st.GetFramesPerSecond() == FPS
    assert st.GetStartTimeCode() == 0 and st.GetEndTimeCode() == len(COUNTS) - 1
    assert UsdGeom.GetStageUpAxis(st) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(st) == 1.0
    assert st.GetDefaultPrim().GetPath() == Sdf.Path("/fluid")
    assert st.GetDefaultPrim().IsA(UsdGeom.Xform)

    pts_prim = st.GetPrimAtPath("/fluid/points")
    inst_prim = st.GetPrimAtPath("/fluid/instancer")
    assert bool(pts_prim) == (schema in ("points", "both"))
    assert bool(inst_prim) == (schema in ("instancer", "both"))

    if pts_prim:
        pts = UsdGeom.Points(pts_prim)
        # widths is the Points schema attribute, not a primvar
        assert "widths" in UsdGeom.Points.GetSchemaAttributeNames(True)
        assert pts.GetWidthsAttr().GetName() == "widths"
        assert not pts_prim.HasAttribute("primvars:widths")
        assert pts.GetWidthsInterpolation() == UsdGeom.Tokens.vertex
        pv = UsdGeom.PrimvarsAPI(pts_prim)
        for name in ("radius", "mass", "density"):
            assert pv.GetPrimvar(name).GetInterpolation() == UsdGeom.Tokens.vertex
        for k, t in enumerate(times):
            f = frames[k]
            n = COUNTS[k]
            r = np.asarray(pv.GetPrimvar("radius").Get(t))
            np.testing.assert_array_equal(np.asarray(pts.GetWidthsAttr().Get(t)), 2 * r)
            np.testing.assert_allclose(r, f["radius"])
            np.testing.assert_allclose(np.asarray(pts.GetPointsAttr().Get(t)), f["position"])
            np.testing.assert_allclose(np.asarray(pts.GetVelocitiesAttr().Get(t)), f["velocity"])
            assert len(pts.GetIdsAttr().Get(t)) == n
            np.testing.assert_allclose(np.asarray(pv.GetPrimvar("mass").Get(t)), f["mass"],
                                       rtol=1e-6)
            np.testing.assert_allclose(np.asarray(pv.GetPrimvar("density").Get(t)),
                                       f["density"], rtol=1e-6)
            ext_ = np.asarray(pts.GetExtentAttr().Get(t))
            assert ext_.shape == (2, 3)
            rmax = f["radius"].max()
            np.testing.assert_allclose(ext_[0], f["position"].min(0) - rmax, rtol=1e-6)
            np.testing.assert_allclose(ext_[1], f["position"].max(0) + rmax, rtol=1e-6)
        assert len(pts.GetExtentAttr().GetTimeSamples()) == len(times)

    if inst_prim:
        inst = UsdGeom.PointInstancer(inst_prim)
        targets = inst.GetPrototypesRel().GetTargets()
        assert targets == [Sdf.Path("/fluid/instancer/prototypes/sphere")]
        sphere = st.GetPrimAtPath(targets[0])
        assert sphere.IsA(UsdGeom.Sphere)
        assert UsdGeom.Sphere(sphere).GetRadiusAttr().Get() == 1.0
        # prototype container is an "over": not part of the default traversal
        assert st.GetPrimAtPath("/fluid/instancer/prototypes").GetSpecifier() == Sdf.SpecifierOver
        assert sphere.GetPath() not in [p.GetPath() for p in st.Traverse()]
        pv = UsdGeom.PrimvarsAPI(inst_prim)
        for k, t in enumerate(times):
            f = frames[k]
            n = COUNTS[k]
            arrays = {
                "positions": inst.GetPositionsAttr().Get(t),
                "protoIndices": inst.GetProtoIndicesAttr().Get(t),
                "ids": inst.GetIdsAttr().Get(t),
                "scales": inst.GetScalesAttr().Get(t),
                "velocities": inst.GetVelocitiesAttr().Get(t),
                "radius": pv.GetPrimvar("radius").Get(t),
                "mass": pv.GetPrimvar("mass").Get(t),
                "density": pv.GetPrimvar("density").Get(t),
            }
            assert {key: len(v) for key, v in arrays.items()} == {key: n for key in arrays}
            assert np.all(np.asarray(arrays["protoIndices"]) == 0)
            sc = np.asarray(arrays["scales"])
            np.testing.assert_array_equal(sc, np.repeat(f["radius"][:, None], 3, axis=1))
            np.testing.assert_array_equal(np.asarray(arrays["ids"]), f["id"])
            ext_ = np.asarray(inst.GetExtentAttr().Get(t))
            assert ext_.shape == (2, 3)
            lo = (f["position"] - f["radius"][:, None]).min(0)
            hi = (f["position"] + f["radius"][:, None]).max(0)
            np.testing.assert_allclose(ext_, [lo, hi], rtol=1e-6)
            # agrees with USD's own computation
            np.testing.assert_allclose(np.asarray(inst.ComputeExtentAtTime(t, t)), ext_,
                                       rtol=1e-5, atol=1e-6)
        for attr in (inst.GetIdsAttr(), inst.GetProtoIndicesAttr(), inst.GetExtentAttr()):
            assert len(attr.GetTimeSamples()) == len(times)


def test_bad_schema_raises(tmp_path):
    with pytest.raises(ValueError):
        UsdWriter(str(tmp_path / "x.usdc"), fps=30, dimension=2, schema="spheres")
    assert not os.path.exists(tmp_path / "x.usdc")


def test_metadata_options_and_2d(tmp_path):
    path = str(tmp_path / "z.usda")
    with UsdWriter(path, fps=50, dimension=2, schema="points", up_axis="Z",
                   meters_per_unit=0.01, start_frame=3) as w:
        for k in (3, 4, 5):
            w.write_frame(k, k * 0.02, make_frame(7 + k, k, dimension=2))
    st = open_fresh(path)
    assert UsdGeom.GetStageUpAxis(st) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(st) == pytest.approx(0.01)
    assert st.GetTimeCodesPerSecond() == 50 and st.GetFramesPerSecond() == 50
    assert (st.GetStartTimeCode(), st.GetEndTimeCode()) == (3, 5)
    s = read_usd_summary(path)
    assert s["frames"] == [3.0, 4.0, 5.0]
    assert s["counts"] == {3.0: 10, 4.0: 11, 5.0: 12}
    pts = np.asarray(UsdGeom.Points(st.GetPrimAtPath("/fluid/points")).GetPointsAttr().Get(4))
    assert np.all(pts[:, 2] == 0)


def test_null_and_factory(tmp_path):
    w = NullWriter()
    w.write_frame(0, 0.0, make_frame(3, 0))
    w.close()
    assert isinstance(make_writer(None), NullWriter)
    w = make_writer(str(tmp_path / "f.usdc"), fps=30, dimension=3)
    assert isinstance(w, UsdWriter)
    w.close()


# ---------------------------------------------------------------- preview PNG

def decode_png(path):
    """Minimal decoder for the PNGs write_png produces (8-bit RGB, filter 0)."""
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        tag = data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        assert crc == zlib.crc32(tag + body) & 0xFFFFFFFF
        chunks.append((tag, body))
        pos += 12 + length
    assert chunks[0][0] == b"IHDR" and chunks[-1][0] == b"IEND"
    w, h, depth, ctype = struct.unpack(">IIBB", chunks[0][1][:10])
    assert (depth, ctype) == (8, 2)
    raw = zlib.decompress(b"".join(b for t, b in chunks if t == b"IDAT"))
    rows = np.frombuffer(raw, np.uint8).reshape(h, 1 + 3 * w)
    assert np.all(rows[:, 0] == 0)
    return w, h, rows[:, 1:].reshape(h, w, 3)


def test_write_png_roundtrip(tmp_path):
    img = np.random.default_rng(0).integers(0, 256, (5, 7, 3), dtype=np.uint8)
    write_png(tmp_path / "r.png", img)
    w, h, back = decode_png(tmp_path / "r.png")
    assert (w, h) == (7, 5)
    np.testing.assert_array_equal(back, img)


@pytest.mark.parametrize("dimension", [2, 3])
def test_preview_png(tmp_path, dimension):
    dmin, dmax = (0.0, 0.0, 0.0)[:dimension], (2.0, 1.0, 1.0)[:dimension]
    pos = np.array([[0.5, 0.5, 0.2], [1.5, 0.25, 0.8], [1.0, 0.75, 0.5]], np.float32)
    if dimension == 2:
        pos[:, 2] = 0
    rad = np.array([0.05, 0.1, 0.001], np.float32)  # last one is sub-pixel
    path = tmp_path / f"p{dimension}.png"
    img = write_preview_png(path, {"position": pos, "radius": rad}, dimension=dimension,
                            domain_min=dmin, domain_max=dmax, width=400)
    w, h, back = decode_png(path)
    assert w == 400 and img.shape == (h, w, 3)
    assert 190 <= h <= 220  # aspect 2:1 plus padding
    np.testing.assert_array_equal(back, img)
    bg = np.array(BACKGROUND, np.uint8)
    pad = (w - 2 * 6) / 2.0  # pixels per unit with the 6 px pad
    for (x, y, _), r in zip(pos, rad):
        px = int(6 + x * pad)
        py = int(6 + (1.0 - y) * pad)
        assert not np.array_equal(back[py, px], bg), (x, y)
    # far from all particles and the box: background
    assert np.array_equal(back[h // 2, 6 + int(0.05 * pad)], bg)
    # larger particle covers roughly its disc area (r = 0.1 -> ~19 px radius)
    r_px = 0.1 * pad
    cx, cy = int(6 + 1.5 * pad), int(6 + 0.75 * pad)
    patch = back[cy - int(r_px) - 3: cy + int(r_px) + 4, cx - int(r_px) - 3: cx + int(r_px) + 4]
    covered = np.any(patch != bg, axis=2).sum()
    assert abs(covered - np.pi * r_px ** 2) < 0.15 * np.pi * r_px ** 2
    # colour by radius: the two large particles differ in colour
    c0 = back[int(6 + 0.5 * pad), int(6 + 0.5 * pad)]
    assert not np.array_equal(c0, back[cy, cx])


def test_preview_3d_depth_order(tmp_path):
    # two overlapping particles of equal size: the nearer (larger z) must win
    pos = np.array([[0.5, 0.5, 0.9], [0.5, 0.5, 0.1]], np.float32)
    rad = np.array([0.2, 0.2], np.float32)
    near = write_preview_png(tmp_path / "a.png", {"position": pos, "radius": rad},
                             dimension=3, domain_min=(0, 0, 0), domain_max=(1, 1, 1),
                             width=100)
    far = write_preview_png(tmp_path / "b.png", {"position": pos[1:], "radius": rad[1:]},
                            dimension=3, domain_min=(0, 0, 0), domain_max=(1, 1, 1),
                            width=100)
    # near one is brighter (depth shading) and is what we see in the centre
    assert near[50, 50].astype(int).sum() > far[50, 50].astype(int).sum()


def test_preview_many_particles_fast(tmp_path):
    import time

    n = 100_000
    rng = np.random.default_rng(1)
    pos = rng.random((n, 3)).astype(np.float32)
    rad = rng.uniform(0.001, 0.004, n).astype(np.float32)
    t0 = time.perf_counter()
    write_preview_png(tmp_path / "big.png", {"position": pos, "radius": rad}, dimension=3,
                      domain_min=(0, 0, 0), domain_max=(1, 1, 1), width=400)
    assert time.perf_counter() - t0 < 10.0
