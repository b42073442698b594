"""Quick PNG previews of one particle frame (numpy + zlib only).

2-D: every particle is a filled disc of its true radius (at least one pixel),
coloured by radius, on a dark background with the domain box outlined.
3-D: orthographic view looking down -z (x right, y up); particles are shaded
sphere splats, z-buffered so nearer particles (larger z) win, coloured by
radius and darkened with depth.

Everything is vectorised: the only Python loops run over radius buckets and
chunks of particles, never over single particles.
"""

from __future__ import annotations

import os
import struct
import zlib

import numpy as np

__all__ = ["write_png", "render_preview", "write_preview_png", "colormap"]

BACKGROUND = (16, 17, 24)
BOX_COLOUR = (140, 140, 155)
PAD = 6  # pixels around the domain box

# viridis-like 5-stop gradient (0, .25, .5, .75, 1)
_STOPS = np.array(
    [[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]],
    dtype=np.float32,
) / 255.0

_MAX_WRITES = 1 << 21  # pixel writes per vectorised chunk (memory bound)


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


def colormap(t) -> np.ndarray:
    """Map values in [0, 1] to RGB floats in [0, 1] (viridis-like)."""
    t = np.clip(np.asarray(t, dtype=np.float32), 0.0, 1.0) * (len(_STOPS) - 1)
    i = np.minimum(t.astype(np.int64), len(_STOPS) - 2)
    f = (t - i)[..., None]
    return _STOPS[i] * (1.0 - f) + _STOPS[i + 1] * f


def _normalise(v: np.ndarray) -> np.ndarray:
    if v.size == 0:
        return v.astype(np.float32)
    lo, hi = float(v.min()), float(v.max())
    if hi - lo <= 1e-12 * max(abs(hi), 1e-30):
        return np.full(v.shape, 0.5, np.float32)
    return ((v - lo) / (hi - lo)).astype(np.float32)


def render_preview(particles: dict, *, dimension: int, domain_min, domain_max,
                   width: int = 800) -> np.ndarray:
    """Render one frame to an (H, W, 3) uint8 image (see module docstring)."""
    if dimension not in (2, 3):
        raise ValueError(f"dimension must be 2 or 3, got {dimension!r}")
    dmin = np.asarray(domain_min, dtype=np.float64).reshape(-1)
    dmax = np.asarray(domain_max, dtype=np.float64).reshape(-1)
    if dmin.size < 2 or dmax.size < 2 or np.any(dmax[:2] <= dmin[:2]):
        raise ValueError("domain_max must exceed domain_min in x and y")
    width = int(width)
    if width <= 2 * PAD + 1:
        raise ValueError(f"width too small: {width}")

    inner_w = width - 2 * PAD
    scale = inner_w / (dmax[0] - dmin[0])  # pixels per unit
    inner_h = max(1, int(round((dmax[1] - dmin[1]) * scale)))
    height = inner_h + 2 * PAD

    img = np.empty((height * width, 3), dtype=np.uint8)
    img[:] = BACKGROUND

    # domain box outline
    img2 = img.reshape(height, width, 3)
    x0, x1 = PAD - 1, PAD + inner_w
    y0, y1 = PAD - 1, PAD + inner_h
    img2[y0, x0:x1 + 1] = BOX_COLOUR
    img2[y1, x0:x1 + 1] = BOX_COLOUR
    img2[y0:y1 + 1, x0] = BOX_COLOUR
    img2[y0:y1 + 1, x1] = BOX_COLOUR

    pos = np.asarray(particles["position"], dtype=np.float64)
    n = pos.shape[0] if pos.ndim == 2 else 0
    if n == 0:
        return img2
    rad = np.asarray(particles["radius"], dtype=np.float64).reshape(-1)
    if rad.shape[0] != n:
        raise ValueError("position and radius lengths differ")

    base = colormap(_normalise(rad))  # (n, 3) float
    cx = (pos[:, 0] - dmin[0]) * scale + PAD  # continuous pixel coords
    cy = (dmax[1] - pos[:, 1]) * scale + PAD  # image y grows downwards
    rpx = np.maximum(rad * scale, 0.5)  # >= 0.5 px: always covers its own pixel

    if dimension == 3 and pos.shape[1] >= 3:
        z = pos[:, 2]
        if dmin.size >= 3 and dmax.size >= 3 and dmax[2] > dmin[2]:
            zlo, zhi = dmin[2], dmax[2]
        else:
            zlo, zhi = float(z.min()), float(z.max())
        zspan = max(zhi - zlo, 1e-12)
        depth_shade = 0.35 + 0.65 * np.clip((z - zlo) / zspan, 0.0, 1.0)
        zkey = z * scale  # depth in pixel units, so sphere bulge adds in
    else:
        depth_shade = np.ones(n)
        zkey = -rpx  # 2-D: smaller particles on top of larger ones
    base = (base * depth_shade[:, None]).astype(np.float32)

    light = np.array([-0.35, 0.45, 0.82])
    light /= np.linalg.norm(light)
    zbuf = np.full(height * width, -np.inf, dtype=np.float64)

    rbucket = np.ceil(rpx).astype(np.int64)
    order = np.argsort(rbucket, kind="stable")
    uniq, starts = np.unique(rbucket[order], return_index=True)
    ends = np.append(starts[1:], n)
    for R, s0, s1 in zip(uniq, starts, ends):
        R = int(R)
        oy, ox = np.mgrid[-R:R + 1, -R:R + 1]
        ox = ox.reshape(-1).astype(np.float64)
        oy = oy.reshape(-1).astype(np.float64)
        k = ox.size
        members = order[s0:s1]
        step = max(1, _MAX_WRITES // k)
        for c0 in range(0, members.size, step):
            p = members[c0:c0 + step]
            ix = np.floor(cx[p]).astype(np.int64)
            iy = np.floor(cy[p]).astype(np.int64)
            # offset of each stencil pixel centre from the particle centre
            dx = (ix + 0.5 - cx[p])[:, None] + ox[None, :]
            dy = (iy + 0.5 - cy[p])[:, None] + oy[None, :]
            rr = rpx[p][:, None]
            d2 = dx * dx + dy * dy
            px = ix[:, None] + ox.astype(np.int64)[None, :]
            py = iy[:, None] + oy.astype(np.int64)[None, :]
            m = (d2 <= rr * rr) & (px >= 0) & (px < width) & (py >= 0) & (py < height)
            if not m.any():
                continue
            pid = np.broadcast_to(p[:, None], m.shape)[m]
            pix = (py * width + px)[m]
            d2m = d2[m]
            rm = np.broadcast_to(rr, m.shape)[m]
            if dimension == 3:
                nz = np.sqrt(np.maximum(0.0, 1.0 - d2m / (rm * rm)))
                nx = dx[m] / rm
                ny = -dy[m] / rm
                lam = np.maximum(nx * light[0] + ny * light[1] + nz * light[2], 0.0)
                shade = 0.3 + 0.7 * lam
                depth = zkey[pid] + nz * rm
            else:
                # flat disc with a slightly darker rim to separate neighbours
                rim = (rm >= 2.0) & (np.sqrt(d2m) > rm - 1.0)
                shade = np.where(rim, 0.7, 1.0)
                depth = zkey[pid]
            # z-buffer: keep the nearest write per pixel (deterministic)
            np.maximum.at(zbuf, pix, depth)
            win = depth >= zbuf[pix]
            col = base[pid[win]] * shade[win, None].astype(np.float32)
            img[pix[win]] = np.clip(col * 255.0 + 0.5, 0, 255).astype(np.uint8)
    return img2


def write_preview_png(path, particles: dict, *, dimension: int, domain_min, domain_max,
                      width: int = 800) -> np.ndarray:
    """Render one frame (see :func:`render_preview`) and write it as a PNG.

    Returns the (H, W, 3) uint8 image that was written.
    """
    img = render_preview(particles, dimension=dimension, domain_min=domain_min,
                         domain_max=domain_max, width=width)
    write_png(path, img)
    return img
