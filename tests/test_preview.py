"""Renders (render.py) and `warp-asph preview DIR` (preview.py): geometry of the splats, shading, the CLI."""

import math
import shutil
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest

from warp_asph import preview as pv
from warp_asph import render as R
from warp_asph.cli import main

BG = np.array(R.BACKGROUND, np.uint8)


def decode_png(path):
    """(width, height, (H, W, 3) array) of a PNG as write_png writes it (8-bit RGB, filter 0)."""
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, []
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        chunks.append((data[pos + 4:pos + 8], data[pos + 8:pos + 8 + length]))
        pos += 12 + length
    w, h = struct.unpack(">II", chunks[0][1][:8])
    raw = zlib.decompress(b"".join(b for t, b in chunks if t == b"IDAT"))
    return w, h, np.frombuffer(raw, np.uint8).reshape(h, 1 + 3 * w)[:, 1:].reshape(h, w, 3)


def covered(img, cx, cy, half):
    """Non-background pixels in the square window of half size `half` around pixel (cx, cy)."""
    win = img[max(cy - half, 0):cy + half + 1, max(cx - half, 0):cx + half + 1]
    return np.any(win != BG, axis=2)


# --------------------------------------------------------------------------- 2-D discs


def test_2d_discs_have_their_area_and_colour_by_radius():
    cam = R.camera_2d((0.0, 0.0), (2.0, 1.0), width=812, pad=6)  # 400 px per metre
    assert cam.scale == pytest.approx(400.0)
    # two particles, away from each other and the walls, centres off the pixel grid
    pos = np.array([[0.5013, 0.4987], [1.4031, 0.5122]], np.float32)
    rad = np.array([0.04, 0.1], np.float32)  # 16 px and 40 px
    img = R.SplatRenderer(cam.width, cam.height, "cpu").render(pos, rad, cam, flat=True, radius_range=(0.04, 0.1))
    assert img.shape == (cam.height, cam.width, 3) and cam.height == 412
    centres = []
    for (x, y, _), r in zip(np.c_[pos, np.zeros(2)], rad):
        cx = int(cam.cx + (x - 1.0) * cam.scale)
        cy = int(cam.cy - (y - 0.5) * cam.scale)
        r_px = r * cam.scale
        half = int(r_px) + 4
        mask = covered(img, cx, cy, half)
        area = mask.sum()
        # exactly the pixels whose centres lie in the disc (float32 may flip a pixel on the rim) ...
        fx, fy = cam.cx + (x - 1.0) * cam.scale, cam.cy - (y - 0.5) * cam.scale
        jj, ii = np.mgrid[cy - half:cy + half + 1, cx - half:cx + half + 1]
        exact = np.sum((ii + 0.5 - fx) ** 2 + (jj + 0.5 - fy) ** 2 <= r_px**2)
        assert abs(area - exact) <= 2, (area, exact)
        # ... which is pi r^2 up to the pixel lattice
        assert abs(area - math.pi * r_px**2) < 0.03 * math.pi * r_px**2, (r_px, area)
        assert not mask[0].any() and not mask[-1].any()  # the disc ends inside its window
        centres.append(img[cy, cx].astype(int))
    # colour by radius: the ends of the colormap (fixed range = the two radii)
    np.testing.assert_allclose(centres[0], R.colormap(0.0) * 255, atol=1.0)
    np.testing.assert_allclose(centres[1], R.colormap(1.0) * 255, atol=1.0)
    assert np.abs(centres[0] - centres[1]).sum() > 200


def test_2d_subpixel_particle_covers_its_pixel():
    cam = R.camera_2d((0.0, 0.0), (1.0, 1.0), width=112, pad=6)  # 100 px per metre
    img = R.SplatRenderer(cam.width, cam.height, "cpu").render(np.array([[0.503, 0.497]]), np.array([0.0005]), cam, flat=True)
    mask = np.any(img != BG, axis=2)
    mask[:, :7] = mask[:, -7:] = False  # the domain is not outlined here, but keep the test local
    assert mask.sum() == 1
    py, px = np.argwhere(mask)[0]
    assert (px, py) == (int(cam.cx + 0.003 * 100), int(cam.cy + 0.003 * 100))


def test_2d_outline_and_obstacle():
    dmin, dmax = (0.0, 0.0), (1.0, 0.5)
    img = pv.render_preview({"position": np.zeros((0, 2)), "radius": np.zeros(0)}, dimension=2, domain_min=dmin,
                            domain_max=dmax, width=212, obstacles=[((0.4, 0.0), (0.6, 0.2))])
    # 200 px per metre; the outline is the pixel row / column just outside the domain
    assert np.array_equal(img[5, 50], R.DOMAIN_EDGE) and np.array_equal(img[6 + 100, 50], R.DOMAIN_EDGE)
    assert np.array_equal(img[50, 5], R.DOMAIN_EDGE) and np.array_equal(img[50, 6 + 200], R.DOMAIN_EDGE)
    assert np.array_equal(img[50, 100], BG)
    assert np.array_equal(img[6 + 100 - 20, 6 + 100], R.OBSTACLE_FILL)  # inside the obstacle
    assert np.array_equal(img[6 + 100 - 40, 6 + 100], R.OBSTACLE_EDGE)  # its top edge (y = 0.2)


# --------------------------------------------------------------------------- 3-D spheres


def brightness(img):
    return img.astype(np.float64).sum(axis=2)


def test_3d_sphere_is_a_disc_of_the_projected_radius_lit_from_the_light():
    w = h = 241
    dist, r = 3.0, 0.25
    cam = R.look_at((0.0, 0.0, dist), (0.0, 0.0, 0.0), width=w, height=h, fov_deg=30.0)
    img = R.SplatRenderer(w, h, "cpu").render(np.zeros((1, 3)), np.array([r]), cam, depth_cue=0.0)
    mask = np.any(img != BG, axis=2)
    r_px = cam.focal * r / math.sqrt(dist**2 - r**2)  # silhouette of a sphere on the axis
    assert 30 < r_px < 50
    assert abs(mask.sum() - math.pi * r_px**2) < 0.02 * math.pi * r_px**2
    ys, xs = np.nonzero(mask)
    assert abs(xs.mean() + 0.5 - w / 2) < 0.5 and abs(ys.mean() + 0.5 - h / 2) < 0.5
    # Lambert: the brightest pixel lies where the normal points at the light, (l_x, l_y) r_px from the centre
    light = np.array([-0.45, 0.7, 0.55])
    light /= np.linalg.norm(light)
    b = np.where(mask, brightness(img), -1)
    top_y, top_x = np.nonzero(b >= b.max() - 1)  # the 8-bit plateau around the maximum, centred on it
    py, px = int(round(top_y.mean())), int(round(top_x.mean()))
    off = np.array([top_x.mean() + 0.5 - w / 2, h / 2 - (top_y.mean() + 0.5)])
    assert np.linalg.norm(off - light[:2] * r_px) < 0.1 * r_px, (off, light[:2] * r_px)
    # and the lit half is brighter than the far half
    yy, xx = np.mgrid[0:h, 0:w]
    side = ((xx + 0.5 - w / 2) * light[0] + (h / 2 - yy - 0.5) * light[1]) > 0
    assert b[mask & side].mean() > 1.5 * b[mask & ~side].mean()
    # the colour is the colormap's middle for a single size, scaled by the shading only
    c = img[py, px].astype(float)
    ref = R.colormap(0.5) * 255
    np.testing.assert_allclose(c / c.max(), ref / ref.max(), atol=0.03)


def test_3d_nearest_sphere_wins_and_sub_pixel_spheres_show():
    w = h = 101
    cam = R.look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), width=w, height=h, fov_deg=40.0)
    rend = R.SplatRenderer(w, h, "cpu")
    # a small sphere in front of a big one, then the same two listed the other way round
    pos = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.5]])
    rad = np.array([0.6, 0.1])
    a = rend.render(pos, rad, cam, radius_range=(0.1, 0.6), depth_cue=0.0)
    b = rend.render(pos[::-1], rad[::-1], cam, radius_range=(0.1, 0.6), depth_cue=0.0)
    np.testing.assert_array_equal(a, b)
    centre = a[h // 2, w // 2].astype(float)
    small = R.colormap(0.0) * 255
    assert np.argmax(centre) == np.argmax(small) and abs(centre[0] / max(centre[2], 1) - small[0] / small[2]) < 0.1
    # a sphere far below a pixel's size still covers the pixel holding its centre
    c = rend.render(np.array([[0.0, 0.0, 0.0]]), np.array([1e-4]), cam)
    assert np.any(c != BG, axis=2).sum() == 1


def test_3d_orthographic_sphere_area():
    cam = R.camera_front((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), width=212, pad=6)  # 200 px per metre
    img = R.SplatRenderer(cam.width, cam.height, "cpu").render(np.array([[0.5, 0.5, 0.5]]), np.array([0.2]), cam)
    mask = np.any(img != BG, axis=2)
    assert abs(mask.sum() - math.pi * 40.0**2) < 0.02 * math.pi * 40.0**2


def test_perspective_camera_frames_the_domain():
    dmin, dmax = np.array([0.0, 0.0, 0.0]), np.array([1.6, 1.0, 0.6])
    cam = R.camera_perspective(dmin, dmax, width=640, height=360, fill=0.9)
    eye, rt, up, fw = (np.array([v[k] for k in range(3)]) for v in (cam.eye, cam.right, cam.up, cam.fwd))
    corners = np.array([[x, y, z] for x in (0, 1.6) for y in (0, 1) for z in (0, 0.6)]) - eye
    sx = cam.cx + cam.focal * (corners @ rt) / (corners @ fw)
    sy = cam.cy - cam.focal * (corners @ up) / (corners @ fw)
    assert np.all(corners @ fw > 0)
    # centred, and filling 90 % of the limiting axis
    assert abs(sx.min() + sx.max() - 640) < 1 and abs(sy.min() + sy.max() - 360) < 1
    assert max((sx.max() - sx.min()) / 640, (sy.max() - sy.min()) / 360) == pytest.approx(0.9, abs=1e-3)


# --------------------------------------------------------------------------- the preview command


SCENE_2D = """
[simulation]
dimension = 2
domain_min = [0.0, 0.0]
domain_max = [0.6, 0.4]
end_time = 0.06
fps = 50
[fluid]
spacing = 0.04
[[fluid.block]]
min = [0.0, 0.0]
max = [0.2, 0.24]
[[obstacle]]
min = [0.3, 0.0]
max = [0.35, 0.08]
[output]
preview = false
"""


@pytest.fixture(scope="module")
def run_2d(tmp_path_factory):
    d = tmp_path_factory.mktemp("prev")
    (d / "tank.toml").write_text(SCENE_2D)
    assert main(["run", str(d / "tank.toml"), "--device", "cpu", "--quiet"]) == 0
    return d / "tank"


def preview_copy(run_dir, tmp_path):
    """A private copy of the run folder, so every test starts without preview output."""
    dst = tmp_path / "run"
    shutil.copytree(run_dir, dst)
    return dst


def one_line(capsys):
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


def test_cli_preview_of_a_real_run(run_2d, tmp_path, capsys, monkeypatch):
    d = preview_copy(run_2d, tmp_path)
    monkeypatch.setattr(pv, "find_ffmpeg", lambda: None)  # the no-ffmpeg path: PNGs and one line, exit 0
    assert main(["preview", str(d), "--device", "cpu"]) == 0
    out = capsys.readouterr().out
    assert len(out.strip().splitlines()) == 1 and "pip install imageio-ffmpeg" in out
    pngs = sorted((d / "preview").glob("frame.*.png"))
    assert [p.name for p in pngs] == [f"frame.{k:04d}.png" for k in range(4)]  # frame 0 + 0.06 s at 50 fps
    assert not (d / "preview.mp4").exists()
    w, h, img0 = decode_png(pngs[0])
    # default: 1280 wide, height from the 3:2 domain plus the pad and the legend band, even
    assert w == 1280 and h == round((1280 - 20) * 0.4 / 0.6) + 20 + pv.LEGEND_BAND and h % 2 == 0
    _, _, img3 = decode_png(pngs[-1])
    assert not np.array_equal(img0, img3)  # the fluid moved
    # the particles are drawn in the colour of the run's single radius
    fluid = np.all(np.abs(img0.astype(int) - R.colormap(0.5) * 255) <= 1, axis=2)
    scale = (1280 - 20) / 0.6
    n = 5 * 6  # particles of the 0.2 x 0.24 block at spacing 0.04
    disc = math.pi * (0.02 * scale) ** 2
    assert 0.7 * n * disc < fluid.sum() < 1.02 * n * disc


def test_cli_preview_frames_size_and_no_video(run_2d, tmp_path, capsys):
    d = preview_copy(run_2d, tmp_path)
    assert main(["preview", str(d), "--frames", "1..2", "--size", "320x240", "--no-video", "--device", "cpu"]) == 0
    pngs = sorted((d / "preview").glob("frame.*.png"))
    assert [p.name for p in pngs] == ["frame.0001.png", "frame.0002.png"]
    assert decode_png(pngs[0])[:2] == (320, 240)
    assert not (d / "preview.mp4").exists()


def mp4_boxes(data, start=0, end=None, path=""):
    """{box path: payload} of an ISO base media file, descending into the containers on the way to stsz."""
    out, pos, end = {}, start, len(data) if end is None else end
    while pos + 8 <= end:
        size, kind = struct.unpack(">I4s", data[pos:pos + 8])
        kind = kind.decode("latin-1")
        head = 8
        if size == 1:
            size, head = struct.unpack(">Q", data[pos + 8:pos + 16])[0], 16
        elif size == 0:
            size = end - pos
        assert size >= head, "corrupt box"
        name = f"{path}/{kind}"
        out.setdefault(name, data[pos + head:pos + size])
        if kind in ("moov", "trak", "mdia", "minf", "stbl"):
            out.update(mp4_boxes(data, pos + head, pos + size, name))
        pos += size
    return out


@pytest.mark.skipif(pv.find_ffmpeg() is None, reason="no ffmpeg (install ffmpeg or the extra warp-asph[video])")
def test_cli_preview_writes_a_valid_mp4(run_2d, tmp_path, capsys):
    d = preview_copy(run_2d, tmp_path)
    assert main(["preview", str(d), "--size", "320x216", "--fps", "10", "--device", "cpu"]) == 0
    mp4 = d / "preview.mp4"
    data = mp4.read_bytes()
    assert len(data) > 2000
    boxes = mp4_boxes(data)
    assert data[4:8] == b"ftyp" and "/moov" in boxes and "/mdat" in boxes
    stsz = boxes["/moov/trak/mdia/minf/stbl/stsz"]
    sample_count = struct.unpack(">I", stsz[8:12])[0]
    assert sample_count == 4  # one video sample per PNG
    mvhd = boxes["/moov/mvhd"]
    timescale, duration = struct.unpack(">II", mvhd[12:20]) if mvhd[0] == 0 else struct.unpack(">IQ", mvhd[20:32])
    assert duration / timescale == pytest.approx(0.4, abs=0.05)  # 4 frames at --fps 10
    assert not list(d.glob("*.part.mp4"))
    if shutil.which("ffprobe"):
        r = subprocess.run(["ffprobe", "-v", "error", "-count_frames", "-select_streams", "v:0", "-show_entries",
                            "stream=nb_read_frames,width,height", "-of", "csv=p=0", str(mp4)], capture_output=True, text=True)
        assert r.stdout.strip().split(",") == ["320", "216", "4"]


def test_preview_reads_3d_runs_and_value_clips(tmp_path, capsys):
    """A 3-D run written as one USD layer per frame, stitched by value clips (no scene: domain from the extent)."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    from warp_asph.usd import UsdWriter

    d = tmp_path / "clips"
    rng = np.random.default_rng(3)
    radii = [np.full(200, 0.01), np.r_[np.full(100, 0.01), np.full(25, 0.02)]]
    assets = []
    for f, r in enumerate(radii):
        pos = rng.random((len(r), 3)) * [1.0, 0.5, 0.4]
        w = UsdWriter(d / "clips" / f"fluid.{f:04d}.usdc", fps=25, dimension=3, schema="points", start_frame=f)
        w.write_frame(f, f / 25, {"position": pos, "radius": r})
        w.close()
        assets.append(f"./clips/fluid.{f:04d}.usdc")
    stage = Usd.Stage.CreateNew(str(d / "fluid.usdc"))
    stage.SetStartTimeCode(0)
    stage.SetEndTimeCode(len(radii) - 1)
    stage.SetTimeCodesPerSecond(25)
    stage.SetFramesPerSecond(25)
    stage.GetRootLayer().customLayerData = {"warp_asph": {"dimension": 3}}
    UsdGeom.Xform.Define(stage, "/fluid")
    prim = UsdGeom.Points.Define(stage, "/fluid/points").GetPrim()
    clips = Usd.ClipsAPI(prim)
    clips.SetClipAssetPaths(Sdf.AssetPathArray(assets))
    clips.SetClipPrimPath("/fluid/points")
    clips.SetClipActive(Vt.Vec2dArray([(f, f) for f in range(len(radii))]))
    clips.SetClipTimes(Vt.Vec2dArray([(f, f) for f in range(len(radii))]))
    stage.GetRootLayer().Save()
    run = pv.RunFrames(d)
    assert run.frames == [0, 1] and run.dimension == 3
    assert [len(run.read(f)[1]) for f in run.frames] == [200, 125]
    assert main(["preview", str(d), "--size", "160x120", "--no-video", "--device", "cpu"]) == 0
    pngs = sorted((d / "preview").glob("frame.*.png"))
    assert len(pngs) == 2
    _, _, img = decode_png(pngs[1])
    # two radii in frame 1: both ends of the colormap appear (shaded), the colour range being the run's
    hues = img[pv.LEGEND_BAND + 2:].reshape(-1, 3).astype(float)
    lit = hues[hues.sum(axis=1) > 120]
    purple = R.colormap(0.0)
    yellow = R.colormap(1.0)
    assert np.any((lit[:, 2] > 1.2 * lit[:, 1]) & (lit[:, 0] > 0.8 * lit[:, 1]))  # purple-ish: blue and red over green
    assert np.any((lit[:, 0] > 1.5 * lit[:, 2]) & (lit[:, 1] > 1.5 * lit[:, 2]))  # yellow-ish
    assert purple[2] > purple[1] and yellow[0] > yellow[2]


def test_preview_of_an_instancer_only_stage_without_a_scene(tmp_path, capsys):
    """schema = "instancer": radii from primvars:radius; no scene: the domain is the particles' extent."""
    from warp_asph.usd import UsdWriter

    d = tmp_path / "inst"
    w = UsdWriter(d / "fluid.usdc", fps=30, dimension=2, schema="instancer", start_frame=5)
    for f in (5, 6, 7):
        w.write_frame(f, f / 30, {"position": [[0.1 * f, 0.2], [0.1 * f, 0.4]], "radius": [0.05, 0.1]})
    w.close()
    run = pv.RunFrames(d)
    assert run.frames == [5, 6, 7] and run.dimension == 2 and run.scene is None
    lo, hi, obstacles = run.domain()
    np.testing.assert_allclose(lo, [0.4, 0.15], atol=1e-6)  # x - r and y - r over all frames
    np.testing.assert_allclose(hi, [0.8, 0.5], atol=1e-6)
    assert main(["preview", str(d), "--frames", "6..", "--size", "200x160", "--no-video", "--device", "cpu"]) == 0
    assert sorted(p.name for p in (d / "preview").iterdir()) == ["frame.0006.png", "frame.0007.png"]
    assert "2 frames 200x160" in capsys.readouterr().out


@pytest.mark.parametrize(
    "args,key",
    [
        (["preview", "{tmp}/nope"], "nope"),
        (["preview", "{tmp}/file.txt"], "file.txt"),
        (["preview", "{tmp}/empty"], "empty"),
        (["preview", "{tmp}/corrupt"], "fluid.usdc"),
        (["preview", "{run}", "--frames", "7..9"], "--frames"),
        (["preview", "{run}", "--frames", "two"], "--frames"),
        (["preview", "{run}", "--frames", "3..1"], "--frames"),
        (["preview", "{run}", "--size", "big"], "--size"),
        (["preview", "{run}", "--size", "0x100"], "--size"),
        (["preview", "{run}", "--fps", "nan"], "--fps"),
        (["preview", "{run}", "--fps", "-5"], "--fps"),
        (["preview", "{run}", "--device", "tpu:3"], "--device"),
    ],
    ids=["missing", "file", "no_usd", "corrupt_usd", "frames_outside", "frames_word", "frames_reversed",
         "size_word", "size_zero", "fps_nan", "fps_negative", "device"],
)
def test_cli_preview_bad_input_exit_2(run_2d, tmp_path, capsys, args, key):
    d = preview_copy(run_2d, tmp_path)
    (tmp_path / "file.txt").write_text("x")
    (tmp_path / "empty").mkdir()
    (tmp_path / "corrupt").mkdir()
    (tmp_path / "corrupt" / "fluid.usdc").write_bytes(b"PXR-USDC" + b"\0" * 40)
    argv = [a.format(tmp=tmp_path, run=d) for a in args] + ["--device", "cpu"] * ("--device" not in args)
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = one_line(capsys)
    assert err.startswith("error: ") and key in err
    assert not (d / "preview").exists() and not (d / "preview.mp4").exists()


def test_cli_preview_bad_dir_in_a_subprocess(tmp_path):
    r = subprocess.run([sys.executable, "-m", "warp_asph.cli", "preview", str(tmp_path / "nope")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "no such run folder" in r.stderr


def test_render_timing_many_particles_cpu():
    """1e5 particles, 3-D, 640 x 360 on the CPU: well under a second a frame once compiled."""
    import time

    rng = np.random.default_rng(1)
    n = 100_000
    dmin, dmax = (0, 0, 0), (1.6, 1.0, 0.6)
    pos = rng.random((n, 3)) * [0.4, 0.8, 0.6]
    rad = rng.uniform(0.003, 0.008, n)
    cam = R.camera_perspective(dmin, dmax, width=640, height=360)
    rend = R.SplatRenderer(640, 360, "cpu")
    decor = pv._decor(3, dmin, dmax, [], cam)
    rend.render(pos[:10], rad[:10], cam, decor=decor)  # compile
    t0 = time.perf_counter()
    img = rend.render(pos, rad, cam, decor=decor)
    assert time.perf_counter() - t0 < 3.0
    assert np.any(img != BG, axis=2).mean() > 0.1
