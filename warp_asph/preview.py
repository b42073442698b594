"""Previews: PNG stills, and ``warp-asph preview DIR`` (every frame of a run to PNG and MP4).

The particles are rendered in Warp by render.py (sphere splats, nearest hit per
pixel): 2-D runs as filled discs of each particle's radius seen from +z, 3-D
runs as Lambert-shaded spheres through a perspective camera looking at the
domain box from the front right, with a checkered floor and the domain and
obstacle boxes outlined.

Colour is by particle radius through render.COLORMAP (viridis-like: dark
purple = the smallest radius of the whole run, yellow = the largest, linear in
between; a run of one size is drawn in the middle colour, teal).  Each frame
carries a legend with the two radii and the frame number and time.

Frames are read through ``pxr.Usd.Stage`` at integer time codes from the
stage's start to end time code, so a single time-sampled layer and a
value-clip layout read the same.  The MP4 is encoded by an ``ffmpeg`` binary
on PATH, else by the one of the ``imageio-ffmpeg`` package (the optional extra
``video``); without either, the PNGs are written and one line says how to get
the MP4.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import struct
import subprocess
import time
import zlib
from pathlib import Path

import numpy as np

__all__ = [
    "BACKGROUND",
    "PreviewError",
    "colormap",
    "find_ffmpeg",
    "preview_run",
    "render_preview",
    "write_png",
    "write_preview_png",
]

PAD = 6  # pixels around the domain box in 2-D and front views
LEGEND_BAND = 28  # pixels reserved above the domain for the legend in `warp-asph preview` frames
DEFAULT_WIDTH = 1280
DEFAULT_HEIGHT_3D = 720
FRAME_NAME = "frame.{:04d}.png"


def __getattr__(name):  # BACKGROUND / colormap live in render.py, which imports Warp: load it lazily
    if name in ("BACKGROUND", "colormap", "COLORMAP"):
        from . import render

        return getattr(render, name)
    raise AttributeError(name)


class PreviewError(ValueError):
    """Bad preview input: ``key`` (an option or the run folder) and ``problem``, printed as one line."""

    def __init__(self, key: str, problem: str):
        super().__init__(f"{key}: {problem}")
        self.key = key
        self.problem = problem


# --------------------------------------------------------------------------- PNG


def write_png(path, rgb) -> None:
    """Write an (H, W, 3) uint8 (or (H, W) grey) array as an 8-bit PNG."""
    a = np.asarray(rgb)
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4):
        raise ValueError(f"expected (H, W, 3|4) array, got shape {a.shape}")
    a = np.ascontiguousarray(np.clip(a, 0, 255).astype(np.uint8) if a.dtype != np.uint8 else a)
    h, w, c = a.shape
    colour_type = 2 if c == 3 else 6
    raw = np.zeros((h, 1 + w * c), dtype=np.uint8)  # filter byte 0 per row
    raw[:, 1:] = a.reshape(h, w * c)

    def chunk(tag: bytes, data: bytes) -> bytes:
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, colour_type, 0, 0, 0)
    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
           + chunk(b"IDAT", zlib.compress(raw.tobytes(), 6)) + chunk(b"IEND", b""))
    d = os.path.dirname(os.path.abspath(os.fspath(path)))
    os.makedirs(d, exist_ok=True)
    with open(path, "wb") as f:
        f.write(png)


# --------------------------------------------------------------------------- legend text (3 x 5 pixel font)

_GLYPHS = {
    "0": "111101101101111", "1": "010110010010111", "2": "111001111100111", "3": "111001111001111",
    "4": "101101111001001", "5": "111100111001111", "6": "111100111101111", "7": "111001001001001",
    "8": "111101111101111", "9": "111101111001111", ".": "000000000000010", "-": "000000111000000",
    "+": "000010111010000", "E": "111100111100111", "F": "111100111100100", "R": "110101110101101",
    "A": "010101111101101", "M": "101111111101101", "T": "111010010010010", "S": "011100010001110",
    "=": "000111000111000", ":": "000010000010000", " ": "000000000000000",
}


def draw_text(img: np.ndarray, x: int, y: int, text: str, colour=(220, 220, 230), scale: int = 2) -> int:
    """Draw ``text`` (digits, . - + = : and the letters E F R A M T S) with its top-left at (x, y); returns the end x."""
    h, w = img.shape[:2]
    for ch in text.upper():
        g = _GLYPHS.get(ch)
        if g is None:
            continue
        mask = np.array([c == "1" for c in g]).reshape(5, 3)
        mask = np.kron(mask, np.ones((scale, scale), bool))
        y1, x1 = min(y + mask.shape[0], h), min(x + mask.shape[1], w)
        if y1 > y and x1 > x and x >= 0 and y >= 0:
            region = img[y:y1, x:x1]
            region[mask[: y1 - y, : x1 - x]] = colour
        x += 4 * scale
    return x


def draw_legend(img: np.ndarray, radius_range, label: str = "") -> None:
    """Colour bar from the smallest to the largest radius, with both values in metres, and ``label``
    (frame and time) at the right, in the top 28 pixels."""
    from .render import colormap

    r_lo, r_hi = float(radius_range[0]), float(radius_range[1])
    x = 8
    x = draw_text(img, x, 9, "R ") + 2
    uniform = not (r_hi - r_lo > 1e-6 * max(abs(r_hi), 1e-30))
    x = draw_text(img, x, 9, f"{r_lo:.3g}") + 6
    bar_w = 120 if not uniform else 12
    bar = colormap(np.linspace(0.0, 1.0, bar_w) if not uniform else np.full(bar_w, 0.5))
    y0, y1 = 8, 20
    if x + bar_w < img.shape[1] and y1 < img.shape[0]:
        img[y0:y1, x:x + bar_w] = (bar[None, :, :] * 255.0 + 0.5).astype(np.uint8)
        x += bar_w + 6
    if not uniform:
        x = draw_text(img, x, 9, f"{r_hi:.3g}") + 4
    draw_text(img, x, 9, "M")
    if label:
        lx = img.shape[1] - 8 - 8 * len(label)
        if lx > x + 24:
            draw_text(img, lx, 9, label)


# --------------------------------------------------------------------------- scene decor


def _nice(step: float) -> float:
    """The 1-2-5 value nearest below ``step``."""
    e = 10.0 ** math.floor(math.log10(step))
    return max(m * e for m in (1.0, 2.0, 5.0) if m * e <= step * 1.0001)


def _decor(dimension, dmin, dmax, obstacles, cam, *, floor=True):
    from .render import DOMAIN_EDGE, OBSTACLE_EDGE, Decor, box_edges

    dmin = np.asarray(dmin, np.float64)
    dmax = np.asarray(dmax, np.float64)
    if dimension == 2:
        # the outline sits half a pixel outside the domain, the obstacles (solid, flat) behind the z = 0 plane
        off = 0.5 / cam.scale
        diag = float(np.linalg.norm(dmax[:2] - dmin[:2]))
        edges = [(a, b, DOMAIN_EDGE) for a, b in box_edges(dmin[:2] - off, dmax[:2] + off)]
        boxes = []
        for lo, hi in obstacles:
            boxes.append(((lo[0], lo[1], -diag), (hi[0], hi[1], -0.5 * diag)))
            edges += [(a, b, OBSTACLE_EDGE) for a, b in box_edges(lo[:2], hi[:2])]
        return Decor(boxes=boxes, edges=edges)
    edges = [(a, b, DOMAIN_EDGE) for a, b in box_edges(dmin, dmax)]
    boxes = [(tuple(lo), tuple(hi)) for lo, hi in obstacles]
    for lo, hi in obstacles:
        edges += [(a, b, OBSTACLE_EDGE) for a, b in box_edges(lo, hi)]
    eye = np.array([cam.eye[k] for k in range(3)])
    fwd = np.array([cam.fwd[k] for k in range(3)])
    corners = np.array([[x, y, z] for x in (dmin[0], dmax[0]) for y in (dmin[1], dmax[1]) for z in (dmin[2], dmax[2])])
    depth = (corners - eye) @ fwd
    fl = None
    if floor:
        fl = (dmin[1], dmin, dmax, _nice(max(dmax[0] - dmin[0], dmax[2] - dmin[2]) / 12.0))
    return Decor(boxes=boxes, edges=edges, floor=fl, depth_range=(float(depth.min()), float(depth.max())))


# --------------------------------------------------------------------------- one still


def render_preview(particles: dict, *, dimension: int, domain_min, domain_max, width: int = 800,
                   obstacles=(), radius_range=None, device=None) -> np.ndarray:
    """Render one frame to an (H, W, 3) uint8 image (the still the runner writes as preview.png).

    2-D: discs of the particles' radii, the domain outlined, ``PAD`` pixels around it.
    3-D: a front view (orthographic, looking down -z; x right, y up) of shaded spheres,
    nearer particles (larger z) in front and brighter (depth cue).
    """
    from .render import SplatRenderer, camera_2d, camera_front

    if dimension not in (2, 3):
        raise ValueError(f"dimension must be 2 or 3, got {dimension!r}")
    dmin = np.asarray(domain_min, dtype=np.float64).reshape(-1)
    dmax = np.asarray(domain_max, dtype=np.float64).reshape(-1)
    if dmin.size < dimension or dmax.size < dimension or np.any(dmax[:dimension] <= dmin[:dimension]):
        raise ValueError("domain_max must exceed domain_min in every axis")
    width = int(width)
    if width <= 2 * PAD + 1:
        raise ValueError(f"width too small: {width}")
    pos = np.asarray(particles["position"], np.float32)
    rad = np.asarray(particles["radius"], np.float32).reshape(-1)
    if pos.ndim != 2 or pos.shape[0] != rad.shape[0]:
        raise ValueError("position and radius lengths differ")
    if dimension == 2:
        diag = float(np.linalg.norm(dmax[:2] - dmin[:2]))
        cam = camera_2d(dmin, dmax, width=width, pad=PAD, z_eye=diag + (float(rad.max()) if rad.size else 0.0))
        decor = _decor(2, dmin, dmax, obstacles, cam)
    else:
        cam = camera_front(dmin, dmax, width=width, pad=PAD)
        decor = _decor(3, dmin, dmax, obstacles, cam, floor=False)
        ez = cam.eye[2]
        decor.depth_range = (ez - dmax[2], ez - dmin[2])
    r = SplatRenderer(cam.width, cam.height, device)
    return r.render(pos[:, :3] if dimension == 3 else pos[:, :2], rad, cam, radius_range=radius_range,
                    flat=dimension == 2, decor=decor)


def write_preview_png(path, particles: dict, *, dimension: int, domain_min, domain_max,
                      width: int = 800, **kwargs) -> np.ndarray:
    """Render one frame (see :func:`render_preview`) and write it as a PNG; returns the image."""
    img = render_preview(particles, dimension=dimension, domain_min=domain_min, domain_max=domain_max,
                         width=width, **kwargs)
    write_png(path, img)
    return img


# --------------------------------------------------------------------------- a run folder


class RunFrames:
    """The frames of a run folder's USD stage, read at integer time codes."""

    def __init__(self, run_dir: Path):
        self.dir = run_dir
        if not run_dir.exists():
            raise PreviewError(str(run_dir), "no such run folder")
        if not run_dir.is_dir():
            raise PreviewError(str(run_dir), "is not a folder (give the run folder that `warp-asph run` wrote)")
        self.scene = self._find_scene()
        usd = self._find_usd()
        from pxr import Usd, UsdGeom

        try:
            stage = Usd.Stage.Open(str(usd))  # the stage, not the layer alone: value clips resolve through it
        except Exception as e:  # pxr raises Tf errors of its own type
            lines = str(e).strip().splitlines()
            raise PreviewError(str(usd), f"unreadable USD ({lines[-1].strip() if lines else type(e).__name__})") from None
        if stage is None:
            raise PreviewError(str(usd), "unreadable USD")
        layer = stage.GetRootLayer()
        self.usd = usd
        self.stage = stage
        prim = stage.GetPrimAtPath("/fluid/points")
        if prim and prim.IsA(UsdGeom.Points):
            pts = UsdGeom.Points(prim)
            self._pos, self._width, self._scale = pts.GetPointsAttr(), pts.GetWidthsAttr(), None
        else:
            prim = stage.GetPrimAtPath("/fluid/instancer")
            if not (prim and prim.IsA(UsdGeom.PointInstancer)):
                raise PreviewError(str(usd), "holds neither /fluid/points nor /fluid/instancer (not a warp-asph run)")
            inst = UsdGeom.PointInstancer(prim)
            self._pos, self._width, self._scale = inst.GetPositionsAttr(), None, inst.GetScalesAttr()
        self._radius = UsdGeom.PrimvarsAPI(prim).GetPrimvar("radius")
        start, end = stage.GetStartTimeCode(), stage.GetEndTimeCode()
        if not (math.isfinite(start) and math.isfinite(end)) or end < start or not self._pos.HasAuthoredValue():
            raise PreviewError(str(usd), "holds no frames")
        self.frames = list(range(int(math.ceil(start)), int(math.floor(end)) + 1))
        if not self.frames:
            raise PreviewError(str(usd), "holds no frames")
        self.fps = float(stage.GetFramesPerSecond() or stage.GetTimeCodesPerSecond() or 24.0)
        self.times = self._times()
        self.dimension = self._dimension(layer)

    def _find_scene(self):
        from .scene import SceneError, load_scene

        candidates = [self.dir / "scene.toml"] + sorted(p for p in self.dir.glob("*.toml") if p.name != "scene.toml")
        summary = self.dir / "summary.json"
        if summary.is_file():
            try:
                s = json.loads(summary.read_text()).get("scene")
                if s:  # as given to `warp-asph run` (maybe relative to another folder), or beside the run
                    candidates += [Path(s), self.dir.parent / Path(s).name]
            except (ValueError, OSError, AttributeError):
                pass
        for c in candidates:
            if c.is_file():
                try:
                    return load_scene(c)
                except SceneError:
                    continue
        return None

    def _find_usd(self) -> Path:
        names = []
        if self.scene is not None and self.scene.output.usd:
            names.append(self.scene.output.usd)
        names.append("fluid.usdc")
        for n in names:
            if (self.dir / n).is_file():
                return self.dir / n
        found = sorted(p for ext in ("usdc", "usda", "usd") for p in self.dir.glob(f"*.{ext}"))
        if len(found) == 1:
            return found[0]
        raise PreviewError(str(self.dir), "no fluid.usdc here (give the run folder that `warp-asph run` wrote)")

    def _times(self) -> dict:
        """Simulated time of every frame: metrics.jsonl if present, else frame / fps."""
        times = {f: f / self.fps for f in self.frames}
        m = self.dir / "metrics.jsonl"
        if m.is_file():
            try:
                for line in m.read_text().splitlines():
                    row = json.loads(line)
                    if int(row["frame"]) in times:
                        times[int(row["frame"])] = float(row["time"])
            except (ValueError, KeyError, TypeError, OSError):
                pass
        return times

    def _dimension(self, layer) -> int:
        try:
            d = int(layer.customLayerData.get("warp_asph", {}).get("dimension", 0))
        except (TypeError, ValueError, AttributeError):
            d = 0
        if d in (2, 3):
            return d
        if self.scene is not None:
            return self.scene.dimension
        p, _ = self.read(self.frames[0])
        return 2 if p.size == 0 or np.all(p[:, 2] == 0.0) else 3

    def read(self, frame: int) -> tuple[np.ndarray, np.ndarray]:
        """(positions (n, 3) float32, radii (n,) float32) of one frame."""
        t = float(frame)
        p = self._pos.Get(t)
        if p is None:
            raise PreviewError(f"{self.usd} frame {frame}", "has no particle positions")
        pos = np.asarray(p, dtype=np.float32).reshape(-1, 3)
        r = self._radius.Get(t) if self._radius else None
        if r is not None:
            rad = np.asarray(r, np.float32).reshape(-1)
        elif self._width is not None and self._width.Get(t) is not None:
            rad = 0.5 * np.asarray(self._width.Get(t), np.float32).reshape(-1)
        elif self._scale is not None and self._scale.Get(t) is not None:
            rad = np.asarray(self._scale.Get(t), np.float32).reshape(-1, 3)[:, 0]
        else:
            raise PreviewError(f"{self.usd} frame {frame}", "has no particle radii (primvars:radius, widths or scales)")
        if rad.shape[0] != pos.shape[0]:
            raise PreviewError(f"{self.usd} frame {frame}", f"{pos.shape[0]} positions but {rad.shape[0]} radii")
        return pos, rad

    def radius(self, frame: int) -> np.ndarray:
        return self.read(frame)[1]

    def domain(self):
        """(domain_min, domain_max, obstacles): the scene's if known, else the particles' extent over every frame."""
        d = self.dimension
        if self.scene is not None and self.scene.dimension == d:
            sim = self.scene.simulation
            return (np.array(sim.domain_min), np.array(sim.domain_max),
                    [(np.array(o.min), np.array(o.max)) for o in self.scene.obstacles])
        lo = np.full(3, np.inf)
        hi = np.full(3, -np.inf)
        for f in self.frames:
            p, r = self.read(f)
            ok = np.all(np.isfinite(p), axis=1) & np.isfinite(r)
            if ok.any():
                lo = np.minimum(lo, (p[ok] - r[ok, None]).min(axis=0))
                hi = np.maximum(hi, (p[ok] + r[ok, None]).max(axis=0))
        if not np.all(np.isfinite(lo)):
            lo, hi = np.zeros(3), np.ones(3)
        span = np.maximum(hi - lo, 1e-6 * max(float(np.max(hi - lo)), 1e-9))
        return lo[:d], (lo + span)[:d], []


# --------------------------------------------------------------------------- options


def parse_frames(spec: str, available: list[int]) -> list[int]:
    """``all``, ``N`` or ``N..M`` (inclusive; either end may be left out) -> the frame indices."""
    first, last = available[0], available[-1]
    s = str(spec).strip()
    if s in ("", "all"):
        return list(available)
    try:
        if ".." in s:
            a, b = s.split("..", 1)
            lo = int(a) if a.strip() else first
            hi = int(b) if b.strip() else last
        else:
            lo = hi = int(s)
    except ValueError:
        raise PreviewError("--frames", f"must be all, N or N..M (frame numbers), got {spec!r}") from None
    if lo > hi:
        raise PreviewError("--frames", f"{spec!r}: the first frame must not exceed the last")
    if lo < first or hi > last:
        raise PreviewError("--frames", f"{spec!r} is outside the run's frames {first}..{last}")
    return [f for f in available if lo <= f <= hi]


def parse_size(spec: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in str(spec).lower().split("x"))
    except ValueError:
        raise PreviewError("--size", f"must be WIDTHxHEIGHT in pixels (e.g. 1280x720), got {spec!r}") from None
    if not (16 <= w <= 16384 and 16 <= h <= 16384):
        raise PreviewError("--size", f"width and height must be 16 to 16384 pixels, got {spec!r}")
    return w, h


def parse_fps(spec) -> float:
    try:
        fps = float(spec)
    except (TypeError, ValueError):
        raise PreviewError("--fps", f"must be a number of frames per second, got {spec!r}") from None
    if not (math.isfinite(fps) and 0.0 < fps <= 1000.0):
        raise PreviewError("--fps", f"must be between 0 and 1000 frames per second, got {spec!r}")
    return fps


def resolve_device(name):
    """The Warp device for ``--device`` (None: Warp's preferred one), or PreviewError."""
    import warp as wp

    wp.config.log_level = 30  # warnings only
    wp.init()
    if name is None:
        return wp.get_device()
    names = [str(d) for d in wp.get_devices()] + ["cuda"] * wp.is_cuda_available()
    if name not in names:
        raise PreviewError("--device", f"{name!r} is not available here (available: {', '.join(str(d) for d in wp.get_devices())})")
    return wp.get_device(name)


# --------------------------------------------------------------------------- video


def find_ffmpeg() -> str | None:
    """An ffmpeg binary: on PATH, else the one the imageio-ffmpeg package ships, else None."""
    exe = shutil.which("ffmpeg")
    if exe:
        return exe
    try:
        import imageio_ffmpeg

        exe = imageio_ffmpeg.get_ffmpeg_exe()
    except Exception:  # not installed, or its binary missing for this platform
        return None
    return exe if exe and os.path.isfile(exe) else None


def encode_mp4(ffmpeg: str, png_dir: Path, first: int, count: int, fps: float, out: Path) -> None:
    """Encode frame.NNNN.png, NNNN = first .. first + count - 1, to H.264 (MPEG-4 part 2 if this ffmpeg lacks it)."""
    tmp = out.with_name(out.name + ".part.mp4")
    base = [ffmpeg, "-y", "-loglevel", "error", "-framerate", f"{fps:g}", "-start_number", str(first),
            "-i", str(png_dir / "frame.%04d.png"), "-frames:v", str(count),
            "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2"]
    last_err = ""
    for codec in (["-c:v", "libx264", "-pix_fmt", "yuv420p", "-crf", "20"], ["-c:v", "mpeg4", "-q:v", "3", "-pix_fmt", "yuv420p"]):
        r = subprocess.run(base + codec + ["-movflags", "+faststart", str(tmp)], capture_output=True, text=True)
        if r.returncode == 0 and tmp.is_file() and tmp.stat().st_size > 0:
            os.replace(tmp, out)
            return
        last_err = (r.stderr.strip().splitlines() or [f"exit code {r.returncode}"])[-1]
    if tmp.exists():
        tmp.unlink()
    raise RuntimeError(f"ffmpeg could not encode the MP4: {last_err}")


# --------------------------------------------------------------------------- the command


def preview_run(run_dir, *, frames="all", size=None, fps=None, device=None, video=True, log=print) -> dict:
    """Render a run folder's frames to run_dir/preview/frame.NNNN.png and run_dir/preview.mp4.

    Every option is checked before anything is written (PreviewError).
    Returns {"frames", "width", "height", "seconds", "mp4" (path or None), "png_dir"}.
    """
    from .render import SplatRenderer, camera_2d, camera_perspective

    run_dir = Path(run_dir)
    size_wh = parse_size(size) if size is not None else None
    video_fps = parse_fps(fps) if fps is not None else None
    run = RunFrames(run_dir)
    selected = parse_frames(frames, run.frames)
    dev = resolve_device(device)
    video_fps = video_fps or run.fps

    # colour scale: the smallest and largest radius of the whole run, fixed for every frame
    r_lo, r_hi = np.inf, -np.inf
    for f in run.frames:
        r = run.radius(f)
        r = r[np.isfinite(r)]
        if r.size:
            r_lo, r_hi = min(r_lo, float(r.min())), max(r_hi, float(r.max()))
    if not np.isfinite(r_lo):
        r_lo = r_hi = 0.0
    dmin, dmax, obstacles = run.domain()
    dim = run.dimension

    # images too small for the legend band get none (and a one-pixel pad)
    small = size_wh is not None and min(size_wh) < 4 * LEGEND_BAND
    band, pad = (0, 1) if small else (LEGEND_BAND, PAD + 4)
    if dim == 2:
        w = size_wh[0] if size_wh else DEFAULT_WIDTH
        h = size_wh[1] if size_wh else None
        diag = float(np.linalg.norm(dmax[:2] - dmin[:2]))
        cam = camera_2d(dmin, dmax, width=w, height=h, pad=pad, top=band, z_eye=diag + max(r_hi, 0.0))
        decor = _decor(2, dmin, dmax, obstacles, cam)
    else:
        w, h = size_wh if size_wh else (DEFAULT_WIDTH, DEFAULT_HEIGHT_3D)
        cam = camera_perspective(dmin, dmax, width=w, height=h - band)
        cam.height = h
        cam.cy += band
        decor = _decor(3, dmin, dmax, obstacles, cam)
    renderer = SplatRenderer(cam.width, cam.height, dev)

    png_dir = run_dir / "preview"
    if png_dir.exists() and not png_dir.is_dir():
        raise PreviewError(str(png_dir), "exists and is not a folder")
    png_dir.mkdir(exist_ok=True)
    t0 = time.perf_counter()
    t_render = 0.0
    for f in selected:
        pos, rad = run.read(f)
        t1 = time.perf_counter()
        img = renderer.render(pos, rad, cam, radius_range=(r_lo, r_hi), flat=dim == 2, decor=decor)
        t_render += time.perf_counter() - t1
        if band:
            draw_legend(img, (r_lo, r_hi), f"FRAME {f}  T={run.times.get(f, f / run.fps):.3f} S")
        write_png(png_dir / FRAME_NAME.format(f), img)
    wall = time.perf_counter() - t0
    out = {"frames": len(selected), "width": cam.width, "height": cam.height, "seconds": wall,
           "render_seconds": t_render, "png_dir": str(png_dir), "mp4": None, "device": str(dev)}
    span = f"{FRAME_NAME.format(selected[0])}" + (f" .. {FRAME_NAME.format(selected[-1])}" if len(selected) > 1 else "")
    msg = (f"preview: {len(selected)} frame{'s' * (len(selected) != 1)} {cam.width}x{cam.height} on {dev} in {wall:.1f} s "
           f"({1000 * t_render / len(selected):.0f} ms/frame rendering) -> {png_dir}/{span}")
    if video:
        contiguous = selected == list(range(selected[0], selected[-1] + 1))
        exe = find_ffmpeg()
        if exe is None:
            msg += "; no MP4: no ffmpeg found (install ffmpeg, or pip install imageio-ffmpeg, the extra warp-asph[video])"
        elif not contiguous:
            msg += "; no MP4: the frames are not contiguous"
        else:
            mp4 = run_dir / "preview.mp4"
            encode_mp4(exe, png_dir, selected[0], len(selected), video_fps, mp4)
            out["mp4"] = str(mp4)
            msg += f", {mp4} ({video_fps:g} fps)"
    if log:
        log(msg)
    return out
