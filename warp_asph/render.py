"""Particle renders in Warp: sphere splats with a per-pixel nearest hit (2-D and 3-D, one code path).

Every particle is a sphere of its own radius.  A frame is three launches:

1. ``splat_kernel`` (one thread per particle, resolve = 0): for every pixel of
   the particle's screen bounding box, intersect the pixel's ray with the
   sphere and ``atomic_min`` the hit distance into a depth buffer;
2. the same kernel with resolve = 1: where a particle's hit equals the stored
   minimum, ``atomic_max`` its index into a winner buffer (ties go to the
   larger index, so the image is deterministic);
3. ``shade_kernel`` (one thread per pixel): background, floor, obstacle boxes,
   the winning particle and the domain edges, nearest first.

A 2-D run is the same scene seen through an orthographic camera looking down
-z at the z = 0 plane, with flat shading: a particle is then exactly the
filled disc of its radius (a pixel is covered when its centre is inside the
disc; a particle smaller than a pixel still covers the pixel holding its
centre).  3-D uses a perspective camera, Lambert shading and depth cueing.

Colour is by radius through ``COLORMAP`` (a 5-stop viridis-like ramp, dark
purple = ``radius_range[0]`` to yellow = ``radius_range[1]``, linear in the
radius; a uniform run is drawn in the middle colour).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

__all__ = [
    "BACKGROUND",
    "COLORMAP",
    "Camera",
    "Decor",
    "SplatRenderer",
    "colormap",
    "camera_2d",
    "camera_front",
    "camera_perspective",
    "box_edges",
    "look_at",
]

BACKGROUND = (16, 17, 24)
DOMAIN_EDGE = (140, 140, 155)
OBSTACLE_EDGE = (230, 150, 70)
OBSTACLE_FILL = (96, 90, 104)

#: viridis-like 5-stop ramp at 0, .25, .5, .75, 1 (RGB in [0, 1])
COLORMAP = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], dtype=np.float32
) / 255.0

LUT_SIZE = 256
_FAR = 1.0e30


def colormap(t) -> np.ndarray:
    """Map values in [0, 1] to RGB floats in [0, 1] (COLORMAP, linear between stops)."""
    t = np.clip(np.asarray(t, dtype=np.float32), 0.0, 1.0) * (len(COLORMAP) - 1)
    i = np.minimum(t.astype(np.int64), len(COLORMAP) - 2)
    f = (t - i)[..., None]
    return COLORMAP[i] * (1.0 - f) + COLORMAP[i + 1] * f


@wp.struct
class Camera:
    """Pinhole (ortho = 0) or orthographic (ortho = 1) camera; image y grows downwards."""

    eye: wp.vec3
    right: wp.vec3
    up: wp.vec3
    fwd: wp.vec3
    focal: float  # perspective: focal length [px]
    scale: float  # orthographic: pixels per metre
    cx: float  # principal point [px]
    cy: float
    ortho: int
    width: int
    height: int


# --------------------------------------------------------------------------- device functions


@wp.func
def ray_origin(cam: Camera, fx: float, fy: float):
    if cam.ortho == 1:
        return cam.eye + cam.right * ((fx - cam.cx) / cam.scale) + cam.up * ((cam.cy - fy) / cam.scale)
    return cam.eye


@wp.func
def ray_dir(cam: Camera, fx: float, fy: float):
    if cam.ortho == 1:
        return cam.fwd
    return wp.normalize(cam.fwd * cam.focal + cam.right * (fx - cam.cx) + cam.up * (cam.cy - fy))


@wp.func
def pixel_footprint(cam: Camera, t: float):
    """Width of one pixel [m] at ray distance t."""
    if cam.ortho == 1:
        return 1.0 / cam.scale
    return t / cam.focal


@wp.func
def finite3(p: wp.vec3):
    return wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])


@wp.func
def sphere_hit(o: wp.vec3, d: wp.vec3, c: wp.vec3, r: float):
    """Ray distance to the sphere, or -1 on a miss.

    The discriminant is r^2 - |q|^2 with q the centre's offset from the ray
    (not b^2 - c): stable in float32 for small spheres seen from far away.
    """
    rel = c - o
    b = wp.dot(rel, d)
    q = rel - d * b
    disc = r * r - wp.dot(q, q)
    if disc < 0.0:
        return -1.0
    return b - wp.sqrt(disc)


@wp.kernel
def splat_kernel(
    pos: wp.array(dtype=wp.vec3),
    rad: wp.array(dtype=float),
    cam: Camera,
    resolve: int,
    depth: wp.array(dtype=float),
    winner: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    p = pos[i]
    r = rad[i]
    if not (finite3(p) and wp.isfinite(r)) or r <= 0.0:
        return
    rel = p - cam.eye
    xc = wp.dot(rel, cam.right)
    yc = wp.dot(rel, cam.up)
    zc = wp.dot(rel, cam.fwd)
    sx = float(0.0)
    sy = float(0.0)
    rb = float(0.0)  # half size of the screen bounding box [px]
    if cam.ortho == 1:
        if zc + r <= 0.0:
            return
        sx = cam.cx + xc * cam.scale
        sy = cam.cy - yc * cam.scale
        rb = r * cam.scale + 1.0
    else:
        if zc - r <= 1.0e-6:
            return  # touches or lies behind the eye plane
        sx = cam.cx + cam.focal * xc / zc
        sy = cam.cy - cam.focal * yc / zc
        # the silhouette spans angles theta -/+ alpha from the axis; its widest screen
        # extent from the projected centre is f (tan(theta + alpha) - tan(theta))
        alpha = wp.asin(wp.min(r / wp.length(rel), 1.0))
        theta = wp.atan(wp.sqrt(xc * xc + yc * yc) / zc)
        if theta + alpha >= 1.5:
            rb = float(cam.width + cam.height)
        else:
            rb = cam.focal * (wp.tan(theta + alpha) - wp.tan(theta)) + 1.0
    fw = float(cam.width)
    fh = float(cam.height)
    x0 = wp.max(int(wp.floor(wp.clamp(sx - rb, -1.0, fw))), 0)
    x1 = wp.min(int(wp.floor(wp.clamp(sx + rb, -1.0, fw))), cam.width - 1)
    y0 = wp.max(int(wp.floor(wp.clamp(sy - rb, -1.0, fh))), 0)
    y1 = wp.min(int(wp.floor(wp.clamp(sy + rb, -1.0, fh))), cam.height - 1)
    ic = int(wp.floor(wp.clamp(sx, -1.0, fw)))
    jc = int(wp.floor(wp.clamp(sy, -1.0, fh)))
    for py in range(y0, y1 + 1):
        for px in range(x0, x1 + 1):
            fx = float(px) + 0.5
            fy = float(py) + 0.5
            o = ray_origin(cam, fx, fy)
            d = ray_dir(cam, fx, fy)
            t = sphere_hit(o, d, p, r)
            if t < 0.0 and px == ic and py == jc:
                # smaller than a pixel: keep it visible in the pixel that holds its centre
                t = wp.dot(p - o, d) - r
            if t > 0.0:
                k = py * cam.width + px
                if resolve == 0:
                    wp.atomic_min(depth, k, t)
                elif depth[k] == t:
                    wp.atomic_max(winner, k, i)


@wp.func
def box_hit(o: wp.vec3, d: wp.vec3, lo: wp.vec3, hi: wp.vec3):
    """Slab test: (entry distance or -1, axis of the entry face)."""
    t0 = float(-_FAR)
    t1 = float(_FAR)
    axis = int(0)
    for k in range(3):
        if wp.abs(d[k]) < 1.0e-12:
            if o[k] < lo[k] or o[k] > hi[k]:
                return -1.0, 0
        else:
            ta = (lo[k] - o[k]) / d[k]
            tb = (hi[k] - o[k]) / d[k]
            tn = wp.min(ta, tb)
            tf = wp.max(ta, tb)
            if tn > t0:
                t0 = tn
                axis = k
            t1 = wp.min(t1, tf)
    if t0 > t1 or t0 <= 0.0:
        return -1.0, 0
    return t0, axis


@wp.func
def ray_segment(o: wp.vec3, d: wp.vec3, a: wp.vec3, b: wp.vec3):
    """(ray distance, distance between the ray and the segment a-b) at their closest approach."""
    v = b - a
    w0 = o - a
    bb = wp.dot(d, v)
    cc = wp.dot(v, v)
    dd = wp.dot(d, w0)
    ee = wp.dot(v, w0)
    den = cc - bb * bb
    s = float(0.0)
    if den > 1.0e-12 * cc:
        s = wp.clamp((ee - dd * bb) / den, 0.0, 1.0)
    t = s * bb - dd
    gap = wp.length(w0 + d * t - v * s)
    return t, gap


@wp.func
def to_byte(c: float):
    return wp.uint8(wp.clamp(int(c * 255.0 + 0.5), 0, 255))


@wp.kernel
def shade_kernel(
    cam: Camera,
    winner: wp.array(dtype=wp.int32),
    pos: wp.array(dtype=wp.vec3),
    rad: wp.array(dtype=float),
    lut: wp.array(dtype=wp.vec3),
    r_lo: float,
    r_inv: float,
    flat: int,
    light: wp.vec3,
    t_near: float,
    t_far: float,
    depth_cue: float,
    floor_on: int,
    floor_y: float,
    floor_lo: wp.vec3,
    floor_hi: wp.vec3,
    checker: float,
    box_lo: wp.array(dtype=wp.vec3),
    box_hi: wp.array(dtype=wp.vec3),
    edge_a: wp.array(dtype=wp.vec3),
    edge_b: wp.array(dtype=wp.vec3),
    edge_rgb: wp.array(dtype=wp.vec3),
    background: wp.vec3,
    obstacle_rgb: wp.vec3,
    out: wp.array(dtype=wp.uint8, ndim=3),
):
    py, px = wp.tid()
    fx = float(px) + 0.5
    fy = float(py) + 0.5
    o = ray_origin(cam, fx, fy)
    d = ray_dir(cam, fx, fy)
    col = background
    t_hit = float(_FAR)

    for k in range(box_lo.shape[0]):
        tb, axis = box_hit(o, d, box_lo[k], box_hi[k])
        if tb > 0.0 and tb < t_hit:
            t_hit = tb
            if flat == 1:
                col = obstacle_rgb
            else:
                n = wp.vec3(0.0)
                n[axis] = -wp.sign(d[axis])
                col = obstacle_rgb * (0.35 + 0.65 * wp.max(wp.dot(n, light), 0.0))

    if floor_on == 1 and wp.abs(d[1]) > 1.0e-9:
        tf = (floor_y - o[1]) / d[1]
        if tf > 0.0 and tf < t_hit:
            h = o + d * tf
            if h[0] >= floor_lo[0] and h[0] <= floor_hi[0] and h[2] >= floor_lo[2] and h[2] <= floor_hi[2]:
                t_hit = tf
                parity = (int(wp.floor((h[0] - floor_lo[0]) / checker)) + int(wp.floor((h[2] - floor_lo[2]) / checker))) % 2
                g = 0.17 + 0.04 * float(parity)
                col = wp.vec3(g, g, g * 1.1)

    w = winner[py * cam.width + px]
    if w >= 0:
        p = pos[w]
        r = rad[w]
        th = sphere_hit(o, d, p, r)
        n = -d
        if th < 0.0:
            th = wp.dot(p - o, d) - r  # sub-pixel particle (splat_kernel's centre pixel)
        else:
            n = wp.normalize(o + d * th - p)
        if th < t_hit:
            t_hit = th
            u = wp.clamp((r - r_lo) * r_inv, 0.0, 1.0)
            if r_inv == 0.0:
                u = 0.5
            base = lut[int(u * float(lut.shape[0] - 1) + 0.5)]
            if flat == 1:
                # flat disc with a darker one-pixel rim where the disc is large enough to show it
                rel = p - o
                q = rel - d * wp.dot(rel, d)
                r_px = r / pixel_footprint(cam, th)
                if r_px >= 3.0 and wp.length(q) / pixel_footprint(cam, th) > r_px - 1.0:
                    col = base * 0.72
                else:
                    col = base
            else:
                col = base * (0.25 + 0.75 * wp.max(wp.dot(n, light), 0.0))

    if flat == 0 and t_hit < _FAR:
        fog = wp.clamp((t_hit - t_near) / wp.max(t_far - t_near, 1.0e-12), 0.0, 1.0)
        col = col * (1.0 - depth_cue * fog)

    for k in range(edge_a.shape[0]):
        te, gap = ray_segment(o, d, edge_a[k], edge_b[k])
        if te > 0.0:
            fp = pixel_footprint(cam, te)
            if gap <= 0.75 * fp and te <= t_hit + 2.0 * fp:
                col = edge_rgb[k]

    out[py, px, 0] = to_byte(col[0])
    out[py, px, 1] = to_byte(col[1])
    out[py, px, 2] = to_byte(col[2])


# --------------------------------------------------------------------------- host side


def _vec3(v) -> wp.vec3:
    v = [float(c) for c in v]
    return wp.vec3(*(v + [0.0] * (3 - len(v))))


def _rgb(c) -> wp.vec3:
    return wp.vec3(*(float(x) / 255.0 for x in c))


def _make_camera(eye, right, up, fwd, width, height, *, focal=0.0, scale=0.0, ortho=0, cx=None, cy=None) -> Camera:
    cam = Camera()
    cam.eye, cam.right, cam.up, cam.fwd = _vec3(eye), _vec3(right), _vec3(up), _vec3(fwd)
    cam.focal = float(focal)
    cam.scale = float(scale)
    cam.ortho = int(ortho)
    cam.width = int(width)
    cam.height = int(height)
    cam.cx = 0.5 * width if cx is None else float(cx)
    cam.cy = 0.5 * height if cy is None else float(cy)
    return cam


def _xy_view(dmin, dmax, width, height, pad, top, z_eye) -> Camera:
    """Orthographic camera looking down -z that fits [dmin, dmax] (x, y) into the image with ``pad`` pixels
    on each side and ``top`` extra pixels above, centred."""
    dmin = np.asarray(dmin, np.float64)
    dmax = np.asarray(dmax, np.float64)
    sx, sy = dmax[0] - dmin[0], dmax[1] - dmin[1]
    scale = min((width - 2 * pad) / sx, (height - 2 * pad - top) / sy)
    # principal point = pixel of the domain centre
    cx = 0.5 * width
    cy = top + 0.5 * (height - top)
    eye = (0.5 * (dmin[0] + dmax[0]), 0.5 * (dmin[1] + dmax[1]), z_eye)
    return _make_camera(eye, (1, 0, 0), (0, 1, 0), (0, 0, -1), width, height, scale=scale, ortho=1, cx=cx, cy=cy)


def camera_2d(domain_min, domain_max, *, width=1280, height=None, pad=6, top=0, z_eye=1.0) -> Camera:
    """The 2-D view: orthographic down -z, x right, y up, the domain fitted into the image.

    ``height=None`` sizes the image to the domain's aspect (even height, for video).
    ``z_eye`` must exceed the largest particle radius.
    """
    dmin = np.asarray(domain_min, np.float64)[:2]
    dmax = np.asarray(domain_max, np.float64)[:2]
    if height is None:
        inner_w = width - 2 * pad
        height = int(round(inner_w * (dmax[1] - dmin[1]) / (dmax[0] - dmin[0]))) + 2 * pad + top
        height += height % 2
    return _xy_view(dmin, dmax, int(width), int(height), pad, top, z_eye)


def camera_front(domain_min, domain_max, *, width=800, pad=6) -> Camera:
    """3-D front view for a quick still: orthographic, looking down -z from in front of the domain's +z face."""
    dmin = np.asarray(domain_min, np.float64)
    dmax = np.asarray(domain_max, np.float64)
    inner_w = width - 2 * pad
    height = max(1, int(round(inner_w * (dmax[1] - dmin[1]) / (dmax[0] - dmin[0])))) + 2 * pad
    zspan = max(dmax[2] - dmin[2], 1e-6)
    return _xy_view(dmin[:2], dmax[:2], int(width), int(height), pad, 0, dmax[2] + zspan)


def camera_perspective(domain_min, domain_max, *, width=1280, height=720, fov_deg=35.0, azimuth_deg=-35.0,
                       elevation_deg=22.0, fill=0.92) -> Camera:
    """Pinhole camera looking at the domain centre from the front-right (+z, azimuth about y) and above,
    far enough back that the whole domain box fits ``fill`` of the image (y up)."""
    dmin = np.asarray(domain_min, np.float64)
    dmax = np.asarray(domain_max, np.float64)
    centre = 0.5 * (dmin + dmax)
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    back = np.array([math.sin(-az) * math.cos(el), math.sin(el), math.cos(az) * math.cos(el)])  # eye direction from centre
    fwd = -back / np.linalg.norm(back)
    right = np.cross(fwd, [0.0, 1.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    focal = 0.5 * height / math.tan(0.5 * math.radians(fov_deg))
    corners = np.array([[x, y, z] for x in (dmin[0], dmax[0]) for y in (dmin[1], dmax[1]) for z in (dmin[2], dmax[2])])
    # smallest distance at which every corner projects inside fill * the half image
    dist = 0.0
    for c in corners - centre:
        xc, yc, zc = c @ right, c @ up, c @ fwd
        for half, v in ((0.5 * width * fill, abs(xc)), (0.5 * height * fill, abs(yc))):
            dist = max(dist, focal * v / half - zc)  # focal * v / (zc + dist) <= half
    dist = max(dist, 1.01 * float(np.max(np.linalg.norm(corners - centre, axis=1))))  # eye outside the box
    eye = centre - fwd * dist
    # then zoom and shift the principal point so the projected box is centred and fills `fill` of the image
    rel = corners - eye
    u = (rel @ right) / (rel @ fwd)
    v = (rel @ up) / (rel @ fwd)
    focal = min(fill * width / (u.max() - u.min()), fill * height / (v.max() - v.min()))
    cx = 0.5 * width - focal * 0.5 * (u.max() + u.min())
    cy = 0.5 * height + focal * 0.5 * (v.max() + v.min())
    return _make_camera(eye, right, up, fwd, int(width), int(height), focal=focal, ortho=0, cx=cx, cy=cy)


def look_at(eye, target, *, width, height, fov_deg=35.0, up=(0.0, 1.0, 0.0)) -> Camera:
    """Pinhole camera at ``eye`` looking at ``target``; ``fov_deg`` is the vertical field of view."""
    eye = np.asarray(eye, np.float64)
    fwd = np.asarray(target, np.float64) - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    cam_up = np.cross(right, fwd)
    focal = 0.5 * height / math.tan(0.5 * math.radians(fov_deg))
    return _make_camera(eye, right, cam_up, fwd, int(width), int(height), focal=focal, ortho=0)


def box_edges(lo, hi) -> list[tuple[tuple, tuple]]:
    """The 12 edges of an axis-aligned box (4 for a 2-D rectangle), as (a, b) corner pairs."""
    lo = [float(c) for c in lo]
    hi = [float(c) for c in hi]
    if len(lo) == 2:
        a, b, c, d = (lo[0], lo[1], 0.0), (hi[0], lo[1], 0.0), (hi[0], hi[1], 0.0), (lo[0], hi[1], 0.0)
        return [(a, b), (b, c), (c, d), (d, a)]
    edges = []
    for k in range(3):
        i, j = [m for m in range(3) if m != k]
        for u in (lo[i], hi[i]):
            for v in (lo[j], hi[j]):
                a = [0.0] * 3
                a[i], a[j], a[k] = u, v, lo[k]
                b = list(a)
                b[k] = hi[k]
                edges.append((tuple(a), tuple(b)))
    return edges


@dataclass
class Decor:
    """What is drawn besides the particles."""

    boxes: list = field(default_factory=list)
    """solid obstacle boxes, (lo, hi) 3-vectors"""
    edges: list = field(default_factory=list)
    """line segments, (a, b, rgb 0-255)"""
    floor: tuple | None = None
    """(y, lo, hi, checker size): a checkered floor at height y over [lo, hi] in x and z"""
    depth_range: tuple = (0.0, 1.0)
    """ray distances mapped to no / full depth cue (3-D)"""


class SplatRenderer:
    """Renders frames of ``width`` x ``height`` on one Warp device, reusing its buffers."""

    def __init__(self, width: int, height: int, device=None):
        self.width, self.height = int(width), int(height)
        self.device = wp.get_device(device)
        n_px = self.width * self.height
        self.depth = wp.zeros(n_px, dtype=float, device=self.device)
        self.winner = wp.zeros(n_px, dtype=wp.int32, device=self.device)
        self.image = wp.zeros((self.height, self.width, 3), dtype=wp.uint8, device=self.device)
        self.lut = wp.array(colormap(np.linspace(0.0, 1.0, LUT_SIZE)), dtype=wp.vec3, device=self.device)

    def _arr(self, rows, dtype=wp.vec3):
        a = np.asarray(rows, np.float32).reshape(-1, 3)
        return wp.array(a, dtype=dtype, device=self.device)

    def render(self, positions, radii, camera: Camera, *, radius_range=None, flat=False, decor: Decor | None = None,
               light=(-0.45, 0.7, 0.55), depth_cue=0.45) -> np.ndarray:
        """One frame as an (height, width, 3) uint8 array.

        ``positions`` (n, 2 or 3) and ``radii`` (n,) are numpy or Warp arrays [m];
        ``radius_range`` (lo, hi) fixes the colour scale (default: these radii's min / max);
        ``flat``: 2-D flat discs instead of shaded spheres; ``light``: direction towards the light
        in camera coordinates (right, up, towards the viewer).
        """
        if camera.width != self.width or camera.height != self.height:
            raise ValueError(f"camera is {camera.width}x{camera.height}, renderer {self.width}x{self.height}")
        dev = self.device
        decor = decor or Decor()
        pos, rad = self._particles(positions, radii)
        n = pos.shape[0]
        if radius_range is None:
            rr = rad.numpy() if n else np.zeros(1, np.float32)
            fin = rr[np.isfinite(rr)]
            radius_range = (float(fin.min()), float(fin.max())) if fin.size else (0.0, 0.0)
        r_lo, r_hi = float(radius_range[0]), float(radius_range[1])
        r_inv = 1.0 / (r_hi - r_lo) if r_hi - r_lo > 1e-6 * max(abs(r_hi), 1e-30) else 0.0

        self.depth.fill_(_FAR)
        self.winner.fill_(-1)
        if n:
            for resolve in (0, 1):
                wp.launch(splat_kernel, dim=n, inputs=[pos, rad, camera, resolve], outputs=[self.depth, self.winner], device=dev)

        cam_l = np.asarray(light, np.float64)
        cam_l /= np.linalg.norm(cam_l)
        r_, u_, f_ = (np.array([camera.right[k] for k in range(3)]), np.array([camera.up[k] for k in range(3)]),
                      np.array([camera.fwd[k] for k in range(3)]))
        world_light = _vec3(cam_l[0] * r_ + cam_l[1] * u_ - cam_l[2] * f_)
        boxes = decor.boxes
        box_lo = self._arr([b[0] for b in boxes]) if boxes else wp.zeros(0, dtype=wp.vec3, device=dev)
        box_hi = self._arr([b[1] for b in boxes]) if boxes else wp.zeros(0, dtype=wp.vec3, device=dev)
        edges = decor.edges
        edge_a = self._arr([e[0] for e in edges]) if edges else wp.zeros(0, dtype=wp.vec3, device=dev)
        edge_b = self._arr([e[1] for e in edges]) if edges else wp.zeros(0, dtype=wp.vec3, device=dev)
        edge_c = self._arr([np.asarray(e[2], np.float32) / 255.0 for e in edges]) if edges else wp.zeros(0, dtype=wp.vec3, device=dev)
        if decor.floor is not None:
            fy, flo, fhi, chk = decor.floor
            floor = (1, float(fy), _vec3(flo), _vec3(fhi), float(chk))
        else:
            floor = (0, 0.0, wp.vec3(0.0), wp.vec3(0.0), 1.0)
        wp.launch(
            shade_kernel,
            dim=(self.height, self.width),
            inputs=[camera, self.winner, pos, rad, self.lut, r_lo, r_inv, int(bool(flat)), world_light,
                    float(decor.depth_range[0]), float(decor.depth_range[1]), float(depth_cue), *floor,
                    box_lo, box_hi, edge_a, edge_b, edge_c, _rgb(BACKGROUND), _rgb(OBSTACLE_FILL)],
            outputs=[self.image],
            device=dev,
        )
        return self.image.numpy()

    def _particles(self, positions, radii):
        dev = self.device
        if isinstance(positions, wp.array) and positions.dtype == wp.vec3:
            pos = positions if positions.device == dev else positions.to(dev)
        else:
            p = np.asarray(positions, np.float32)
            if p.size == 0:
                p = p.reshape(0, 3)
            if p.ndim != 2 or p.shape[1] not in (2, 3):
                raise ValueError(f"positions must have shape (n, 2) or (n, 3), got {p.shape}")
            if p.shape[1] == 2:
                p = np.concatenate([p, np.zeros((p.shape[0], 1), np.float32)], axis=1)
            pos = wp.array(np.ascontiguousarray(p), dtype=wp.vec3, device=dev)
        if isinstance(radii, wp.array) and radii.dtype == wp.float32:
            rad = radii if radii.device == dev else radii.to(dev)
        else:
            rad = wp.array(np.ascontiguousarray(np.asarray(radii, np.float32).reshape(-1)), dtype=float, device=dev)
        if rad.shape[0] != pos.shape[0]:
            raise ValueError(f"{pos.shape[0]} positions but {rad.shape[0]} radii")
        return pos, rad
