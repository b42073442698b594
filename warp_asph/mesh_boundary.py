"""Static obstacles from triangle meshes (SPEC 6): OBJ / USD loading, wall density, non-penetration.

Geometry
--------
Every mesh obstacle of a scene (``[[obstacle]] mesh = ...``) is loaded, scaled,
translated and oriented outward (a mesh with negative signed volume is flipped),
and all of them are joined into one ``wp.Mesh`` built with
``support_winding_number=True``: inside / outside comes from the generalized
winding number (robust for meshes that are not quite watertight; winding numbers of
disjoint closed meshes add, so one query serves them all).

2-D scenes (x, y; z = 0): the OBJ's ``l`` polylines (closed loops) or the outline of
its faces (edges used by one face only; USD meshes likewise), projected onto z = 0,
are extruded along z into vertical walls from z = -Z to z = +Z, Z = 4 x the polygon's
size.  Closest points of a particle at z = 0 then lie at z = 0 (the 2-D distance to
the polygon exactly); the open ends of the prism change the winding number at z = 0
by less than 1 % (inside is winding number > 1/2).

Wall density (SPEC 6)
---------------------
A mesh contributes lambda_m = L(s / h), s the signed distance to the closest point
(> 0 outside), L the kernel integrated over a half-space at distance s (the 1-D
function of SPEC 6: boundary.py's orthant table at a_2 = a_3 = -1, with the same
lattice correction term as the box walls, so a flat mesh face and a flat box face of
the same position give the same lambda).  grad lambda_m = L'(s / h) / h n, n the
outward normal at the closest point; d lambda_m / dh = -L'(s / h) s / h^2.

The approximation is that the wall is planar within the kernel support:
- at a convex edge or corner of the mesh (fluid outside a box's edge) the half-space
  over-counts the solid (a quarter-space at an edge): 0.2 h above a box's edge lambda
  is 0.22 where the exact integral is 0.11 (+11 % of rho_0 there; measured, both 2-D
  and 3-D), and the fluid is pushed off such edges a little;
- in a concave corner of the mesh (fluid inside a bowl's corner) only the nearest
  face is counted: lambda too small there;
- a mesh thinner than the support (a plate) counts as a half-space.
On a box's faces, farther than the support from its edges, lambda, grad lambda and
d lambda / dh equal the exact box integral to 5e-4 of their peak values
(tests/test_mesh_boundary.py).  The exact alternative for any polyhedron is the
divergence theorem (a sum of face integrals over the triangles within the support);
it is not implemented.

Mesh walls are combined with the analytic box walls (domain, box obstacles) as a
union of independent solids, lambda = 1 - (1 - lambda_box)(1 - lambda_mesh): equal to
the sum where only one wall is in reach, bounded by 1, and for two perpendicular
walls exactly the orthant integral of a separable kernel (the cubic spline is nearly
separable).  A plain sum (clamped to 1) counts the quarter-space behind both walls
twice: in the corners between a mesh floor and the domain walls of a 3-D tank the
first particles' density is then 5.9 % of rho_0 too high; with the union 0.45 %
(measured against the same floor as an exact box obstacle).

Non-penetration
---------------
``enforce_mesh_walls`` runs right after ``boundary.enforce_walls``: the displacement
x_old -> x of the step is cast as a ray against the mesh (mesh_query_ray, up to its
length plus the margin); at a hit on a front face the target is projected onto the
face's plane, the margin in front of it, and the normal velocity into the face is
removed (the particle slides along the wall; at most 3 faces per step, then it stops
at the last entry point).  A closest-point check then keeps every particle at least
the margin outside the mesh (pushing out along the closest-point normal, which also
rescues a particle that somehow ended inside).  No particle of any size or speed
passes a mesh face.

Limits: meshes should be closed (an open sheet has winding number ~1/2 near it, so its
inside is undefined); the adaptivity stage's surface detection (adaptivity/surface.py)
does not see mesh walls, so particles touching a mesh count as free-surface particles
there (they stay fine), and split children placed inside a mesh are pushed out by the
next step's enforcement.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import warp as wp

from .launch import launch
from .boundary import BoundaryTables, clamp_into_domain, orthant_tables, wall_density, wall_density_dh


class MeshError(ValueError):
    """A mesh file that cannot be used (the scene turns it into a SceneError naming the key)."""


MESH_SUFFIXES = (".obj", ".usd", ".usda", ".usdc", ".usdz")


# ---------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------


@dataclass
class MeshData:
    """Triangles (and, from OBJ ``l`` lines, polylines) in the file's coordinates, float64."""

    points: np.ndarray  # (n, 3)
    triangles: np.ndarray  # (m, 3) int64
    #: polylines of OBJ ``l`` elements (index arrays); a 2-D scene uses them as polygon outlines
    lines: list

    @property
    def triangle_count(self) -> int:
        return int(len(self.triangles))


def _obj_index(tok: str, nverts: int, lineno: int) -> int:
    s = tok.split("/")[0]
    try:
        k = int(s)
    except ValueError:
        raise MeshError(f"line {lineno}: bad vertex index {tok!r}") from None
    if k == 0:
        raise MeshError(f"line {lineno}: vertex index 0 (OBJ indices start at 1)")
    k = k - 1 if k > 0 else nverts + k
    if not 0 <= k < nverts:
        raise MeshError(f"line {lineno}: vertex index {tok!r} out of range ({nverts} vertices so far)")
    return k


def load_obj(path) -> MeshData:
    """Wavefront OBJ: ``v`` vertices, ``f`` faces (polygons fan-triangulated; ``v/vt/vn``
    and negative indices accepted; normals and uv ignored), ``l`` polylines; other lines skipped.

    Fan triangulation is exact for convex polygons (what exporters write); a concave
    polygon face should be triangulated by the exporter.
    """
    pts, tris, lines = [], [], []
    try:
        fh = open(path, encoding="utf-8", errors="replace")
    except OSError as e:
        raise MeshError(f"unreadable: {e}") from None
    with fh:
        for lineno, raw in enumerate(fh, 1):
            tok = raw.split("#", 1)[0].split()
            if not tok:
                continue
            if tok[0] == "v":
                if len(tok) < 4:
                    raise MeshError(f"line {lineno}: a vertex needs 3 coordinates")
                try:
                    pts.append([float(c) for c in tok[1:4]])
                except ValueError:
                    raise MeshError(f"line {lineno}: bad vertex {' '.join(tok[1:4])!r}") from None
            elif tok[0] == "f":
                idx = [_obj_index(t, len(pts), lineno) for t in tok[1:]]
                if len(idx) < 3:
                    raise MeshError(f"line {lineno}: a face needs 3 or more vertices")
                for k in range(1, len(idx) - 1):
                    tris.append([idx[0], idx[k], idx[k + 1]])
            elif tok[0] == "l":
                idx = [_obj_index(t, len(pts), lineno) for t in tok[1:]]
                if len(idx) < 2:
                    raise MeshError(f"line {lineno}: a line needs 2 or more vertices")
                lines.append(np.array(idx, dtype=np.int64))
    p = np.array(pts, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(p)):
        raise MeshError("non-finite vertex coordinates")
    return MeshData(p, np.array(tris, dtype=np.int64).reshape(-1, 3), lines)


def load_usd(path, prim_path: str | None = None) -> MeshData:
    """Every UsdGeom.Mesh prim under ``prim_path`` (default: the whole stage), world transforms
    applied (points at the default time), faces fan-triangulated."""
    from pxr import Usd, UsdGeom

    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as e:  # pxr raises Tf.ErrorException
        raise MeshError(f"unreadable USD: {str(e).strip().splitlines()[-1][:200]}") from None
    if stage is None:
        raise MeshError("unreadable USD")
    if prim_path:
        root = stage.GetPrimAtPath(prim_path)
        if not root or not root.IsValid():
            raise MeshError(f"no prim {prim_path!r} in the stage")
    else:
        root = stage.GetPseudoRoot()
    t = Usd.TimeCode.Default()
    cache = UsdGeom.XformCache(t)
    all_pts, all_tris = [], []
    offset = 0
    for prim in Usd.PrimRange(root):
        if not prim.IsA(UsdGeom.Mesh):
            continue
        mesh = UsdGeom.Mesh(prim)
        pts = mesh.GetPointsAttr().Get(t)
        counts = mesh.GetFaceVertexCountsAttr().Get(t)
        indices = mesh.GetFaceVertexIndicesAttr().Get(t)
        if pts is None or counts is None or indices is None or len(pts) == 0:
            continue
        p = np.array(pts, dtype=np.float64).reshape(-1, 3)
        M = np.array(cache.GetLocalToWorldTransform(prim), dtype=np.float64)  # row-vector convention: p' = p M
        p = p @ M[:3, :3] + M[3, :3]
        counts = np.asarray(counts, dtype=np.int64)
        indices = np.asarray(indices, dtype=np.int64)
        if np.sum(counts) != len(indices) or np.any(counts < 3) or np.any(indices < 0) or np.any(indices >= len(p)):
            raise MeshError(f"{prim.GetPath()}: inconsistent faceVertexCounts / faceVertexIndices")
        # fan triangulation, vectorised over faces with the same vertex count
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        for c in np.unique(counts):
            s = starts[counts == c]
            for k in range(1, c - 1):
                all_tris.append(np.stack([indices[s], indices[s + k], indices[s + k + 1]], axis=1) + offset)
        all_pts.append(p)
        offset += len(p)
    if not all_pts:
        raise MeshError(f"no UsdGeom.Mesh under {prim_path or 'the stage root'}")
    return MeshData(np.concatenate(all_pts), np.concatenate(all_tris) if all_tris else np.zeros((0, 3), np.int64), [])


def _file_key(path) -> tuple:
    st = os.stat(path)
    return (str(Path(path).resolve()), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=32)
def _load_cached(key: tuple, prim_path: str | None) -> MeshData:
    path = key[0]
    if path.lower().endswith(".obj"):
        return load_obj(path)
    return load_usd(path, prim_path)


def load_mesh(path, prim_path: str | None = None) -> MeshData:
    """OBJ or USD by suffix (cached on path, modification time and size: scenes are parsed more than once)."""
    suffix = Path(path).suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise MeshError(f"unknown mesh format {suffix!r} (use {', '.join(MESH_SUFFIXES)})")
    if prim_path is not None and suffix == ".obj":
        raise MeshError("prim applies to USD files only")
    return _load_cached(_file_key(path), prim_path)


# ---------------------------------------------------------------------------
# world geometry of a scene
# ---------------------------------------------------------------------------


def _signed_volume(p: np.ndarray, t: np.ndarray) -> float:
    a, b, c = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    return float(np.sum(np.einsum("ij,ij->i", a, np.cross(b, c)))) / 6.0


def transformed(data: MeshData, scale, translate, dim: int) -> MeshData:
    """x' = scale * x + translate (per axis; z untouched in 2-D), faces oriented outward (3-D)."""
    s = np.ones(3)
    t = np.zeros(3)
    s[:dim] = scale
    t[:dim] = translate
    p = data.points * s + t
    tris = data.triangles
    if np.prod(s) < 0:
        tris = tris[:, ::-1]
    if dim == 3 and len(tris) and _signed_volume(p, tris) < 0.0:
        tris = tris[:, ::-1]  # inward-wound (or mirrored): flip so that face normals point out
    return MeshData(p, tris, data.lines)


def polygon_edges(data: MeshData) -> np.ndarray:
    """2-D outline: (k, 2, 2) directed edges (a, b) in x, y with the solid on their left (counter-clockwise).

    From ``l`` polylines (each must be closed: last vertex = first, or closed implicitly),
    else from the faces: edges used by exactly one face, each face oriented counter-clockwise.
    """
    xy = data.points[:, :2]
    edges = []
    if data.lines:
        for ln in data.lines:
            loop = ln[:-1] if ln[0] == ln[-1] and len(ln) > 2 else ln
            if len(loop) < 3:
                raise MeshError("a 2-D polygon (l line) needs 3 or more vertices")
            q = xy[loop]
            area = 0.5 * np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1])
            if area < 0:
                q = q[::-1]
            edges.append(np.stack([q, np.roll(q, -1, axis=0)], axis=1))
        return np.concatenate(edges)
    t = data.triangles
    if not len(t):
        raise MeshError("no faces and no l lines: nothing to make a 2-D polygon from")
    a, b, c = xy[t[:, 0]], xy[t[:, 1]], xy[t[:, 2]]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
    t = np.where((area < 0)[:, None], t[:, ::-1], t)
    t = t[np.abs(area) > 1e-14 * max(1.0, float(np.ptp(xy))) ** 2]
    if not len(t):
        raise MeshError("every face is degenerate in the x-y plane (a 2-D scene uses the mesh's x-y outline)")
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    key = np.sort(e, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    boundary = e[cnt[inv.ravel()] == 1]
    return np.stack([xy[boundary[:, 0]], xy[boundary[:, 1]]], axis=1)


def extrude_edges(edges: np.ndarray, half_depth: float) -> tuple[np.ndarray, np.ndarray]:
    """Vertical walls z in [-Z, Z] over 2-D edges (solid on the left): outward face normals (dy, -dx, 0)."""
    k = len(edges)
    a, b = edges[:, 0], edges[:, 1]
    p = np.zeros((k, 4, 3))
    p[:, 0, :2], p[:, 0, 2] = a, -half_depth
    p[:, 1, :2], p[:, 1, 2] = b, -half_depth
    p[:, 2, :2], p[:, 2, 2] = b, half_depth
    p[:, 3, :2], p[:, 3, 2] = a, half_depth
    base = 4 * np.arange(k)[:, None]
    t = np.concatenate([base + np.array([0, 1, 2]), base + np.array([0, 2, 3])])
    return p.reshape(-1, 3), t


def triangles_of(mesh_obstacles, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Mesh obstacles (scene.MeshObstacle) as one triangle soup in world coordinates.

    2-D: the polygons' walls extruded to z in [-Z, Z], Z = 4 x the polygon's size (the
    open ends then change the winding number at z = 0 by < 1 %; closest points of a
    particle at z = 0 lie at z = 0 whatever Z).  Warp skips sliver triangles
    (area / edge^2 < 1e-6), i.e. polygon edges shorter than 1.6e-5 x the polygon's size.
    """
    pts, tris = [], []
    off = 0
    for o in mesh_obstacles:
        d = world_mesh(o, dim)
        if dim == 2:
            edges = polygon_edges(d)
            p, t = extrude_edges(edges, 4.0 * float(np.ptp(edges.reshape(-1, 2), axis=0).max()))
        else:
            p, t = d.points, d.triangles
        pts.append(p)
        tris.append(t + off)
        off += len(p)
    if not pts:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return np.concatenate(pts), np.concatenate(tris)


def scene_triangles(scene) -> tuple[np.ndarray, np.ndarray]:
    """All mesh obstacles of a scene as one triangle soup in world coordinates (2-D: extruded walls)."""
    return triangles_of(scene.mesh_obstacles, scene.dimension)


def world_mesh(o, dim: int) -> MeshData:
    """A scene's MeshObstacle (scene.py) loaded and placed in the world."""
    return transformed(load_mesh(o.mesh, o.prim), o.scale, o.translate, dim)


# ---------------------------------------------------------------------------
# host-side inside test (scene validation, seeding): generalized winding number
# ---------------------------------------------------------------------------


def winding_numbers(points: np.ndarray, p: np.ndarray, t: np.ndarray, chunk: int = 2_000_000) -> np.ndarray:
    """Generalized winding number of the triangle soup (p, t) at each query point (numpy, float64).

    Van Oosterom & Strackee's solid angle of each triangle, summed / 4 pi: 1 inside a
    closed outward mesh, 0 outside.  O(points x triangles): setup and validation only.
    """
    q = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    out = np.zeros(len(q))
    if not len(t) or not len(q):
        return out
    A, B, C = p[t[:, 0]], p[t[:, 1]], p[t[:, 2]]
    step = max(1, chunk // len(t))
    for s in range(0, len(q), step):
        x = q[s : s + step, None, :]
        a, b, c = A[None] - x, B[None] - x, C[None] - x
        la, lb, lc = (np.linalg.norm(v, axis=2) for v in (a, b, c))
        num = np.einsum("ijk,ijk->ij", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ijk,ijk->ij", a, b) * lc + np.einsum("ijk,ijk->ij", b, c) * la + np.einsum("ijk,ijk->ij", c, a) * lb
        out[s : s + step] = np.sum(2.0 * np.arctan2(num, den), axis=1) / (4.0 * math.pi)
    return out


def inside_mask_of(mesh_obstacles, dim: int, points: np.ndarray) -> np.ndarray:
    """True where a point (n, d) lies inside one of the mesh obstacles (winding number > 1/2)."""
    p, t = triangles_of(mesh_obstacles, dim)
    q = np.zeros((len(points), 3))
    q[:, :dim] = np.asarray(points, dtype=np.float64).reshape(len(points), -1)[:, :dim]
    out = np.zeros(len(q), dtype=bool)
    if not len(t) or not len(q):
        return out
    lo, hi = p.min(axis=0), p.max(axis=0)
    near = np.all((q >= lo) & (q <= hi), axis=1)
    if np.any(near):
        out[near] = winding_numbers(q[near], p, t) > 0.5
    return out


# ---------------------------------------------------------------------------
# device: tables, struct, wall density
# ---------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def half_space_table(dim: int, lattice_weight: float) -> np.ndarray:
    """L on the nodes a_k = -1 + 2 k / n: the kernel integrated over {y_1 > a} (SPEC 6's 1-D function).

    L is boundary.box_value of a half-space: the orthant table at a_2 (, a_3) = -1 plus
    the same lattice correction lattice_weight * sum_k dG/da_k; so a flat mesh face and a
    box face at the same place give the same lambda.
    """
    F, _, H = orthant_tables(dim)
    if dim == 2:
        L = F[:, 0] + lattice_weight * (H[:, 0] + H[0, :])
    else:
        L = F[:, 0, 0] + lattice_weight * (H[:, 0, 0] + 2.0 * H[0, :, 0])
    return L


@wp.struct
class MeshWalls:
    """The scene's mesh obstacles on the device (``active`` = 0: none; the mesh id is then unused)."""

    mesh: wp.uint64
    active: int
    #: L(a) on the nodes a_k = -1 + 2 k / n (half_space_table)
    lam: wp.array(dtype=float)
    n: int
    #: 1 = union 1 - (1 - lambda_box)(1 - lambda_mesh) (default); 0 = sum clamped to 1 (measurement only)
    combine_union: int


class MeshObstacles:
    """Owner of the wp.Mesh of a scene's mesh obstacles and of its ``MeshWalls`` struct (``params``)."""

    def __init__(self, scene, device, lattice_weight: float):
        self.device = device
        self.dim = scene.dimension
        p, t = scene_triangles(scene)
        self.points, self.triangles = p, t
        L = half_space_table(self.dim, float(lattice_weight))
        mw = MeshWalls()
        mw.lam = wp.array(L.astype(np.float32), dtype=float, device=device)
        mw.n = len(L) - 1
        mw.combine_union = 1
        self.mesh = None
        if len(t):
            self.mesh = wp.Mesh(
                points=wp.array(p.astype(np.float32), dtype=wp.vec3, device=device),
                indices=wp.array(t.astype(np.int32).ravel(), dtype=wp.int32, device=device),
                support_winding_number=True,
            )
            mw.mesh = self.mesh.id
            mw.active = 1
        else:
            mw.mesh = wp.uint64(0)
            mw.active = 0
        self.params = mw

    @property
    def active(self) -> bool:
        return self.mesh is not None


@wp.func
def _table(t: wp.array(dtype=float), a: float, n: int) -> float:
    u = wp.clamp((a + 1.0) * 0.5 * float(n), 0.0, float(n))
    i = wp.min(int(u), n - 1)
    f = u - float(i)
    return (1.0 - f) * t[i] + f * t[i + 1]


@wp.func
def mesh_closest(x: wp.vec3, max_dist: float, dim: int, mw: MeshWalls) -> wp.vec4:
    """(signed distance s, outward unit normal n) of the closest mesh point within max_dist, or (1e30, 0)."""
    q = wp.mesh_query_point_sign_winding_number(mw.mesh, x, max_dist)
    if not q.result:
        return wp.vec4(1.0e30, 0.0, 0.0, 0.0)
    cp = wp.mesh_eval_position(mw.mesh, q.face, q.u, q.v)
    dv = x - cp
    if dim == 2:
        dv = wp.vec3(dv[0], dv[1], 0.0)
    r = wp.length(dv)
    nrm = wp.mesh_eval_face_normal(mw.mesh, q.face)
    # on the surface (float32 noise of the closest point is ~1e-7 of the coordinates) the face normal
    if r > 1.0e-3 * max_dist:
        nrm = dv / r
        if q.sign < 0.0:
            nrm = -nrm
    s = r
    if q.sign < 0.0:
        s = -r
    return wp.vec4(s, nrm[0], nrm[1], nrm[2])


@wp.func
def _table_slope(t: wp.array(dtype=float), a: float, n: int) -> float:
    """dL/da of the piecewise-linear table by the central difference boundary.box_fraction uses (step 1e-3)."""
    return (_table(t, a + 1.0e-3, n) - _table(t, a - 1.0e-3, n)) * 500.0


@wp.func
def _half_space(c: wp.vec4, h: float, mw: MeshWalls) -> wp.vec4:
    """(lambda_m, grad lambda_m) from the closest-point result c = (s, n): L(s / h), L'(s / h) / h n."""
    if c[0] > 1.0e29:
        return wp.vec4(0.0)
    a = c[0] / h
    g = _table_slope(mw.lam, a, mw.n) / h
    return wp.vec4(_table(mw.lam, a, mw.n), g * c[1], g * c[2], g * c[3])


@wp.func
def _half_space_dh(c: wp.vec4, h: float, mw: MeshWalls) -> float:
    """d lambda_m / dh from the closest-point result c: -L'(s / h) s / h^2 (0 beyond the support)."""
    if c[0] > 1.0e29:
        return 0.0
    a = c[0] / h
    return -_table_slope(mw.lam, a, mw.n) * a / h


@wp.func
def combine_walls(b: wp.vec4, m: wp.vec4, union: int) -> wp.vec4:
    """(lambda, grad lambda) of the boxes b and of the mesh walls m together: their sum capped at 1,
    or with combine_union the union of independent solids, 1 - (1 - lb)(1 - lm) (product rule)."""
    if union == 0:
        s = b + m
        if s[0] > 1.0:
            s[0] = 1.0
        return s
    lb = b[0]
    lm = m[0]
    gb = wp.vec3(b[1], b[2], b[3])
    gm = wp.vec3(m[1], m[2], m[3])
    g = (1.0 - lm) * gb + (1.0 - lb) * gm
    return wp.vec4(lb + lm - lb * lm, g[0], g[1], g[2])


@wp.func
def combine_walls_dh(db: float, dm: float, lb: float, lm: float, union: int) -> float:
    """d lambda / dh of combine_walls from the boxes' (db, lambda lb) and the mesh's (dm, lm)."""
    if union == 0:
        return db + dm
    return (1.0 - lm) * db + (1.0 - lb) * dm


@wp.func
def walls_density(
    x: wp.vec3,
    h: float,
    dim: int,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
    tab: BoundaryTables,
    mw: MeshWalls,
) -> wp.vec4:
    """lambda and grad lambda of every wall: boundary.wall_density (boxes, exact) combined with the mesh walls."""
    b = wall_density(x, h, dim, domain_lo, domain_hi, obstacles_lo, obstacles_hi, tab)
    if mw.active == 0:
        return b
    c = mesh_closest(x, h, dim, mw)
    if c[0] > 1.0e29:
        return b  # no mesh face within the support
    return combine_walls(b, _half_space(c, h, mw), mw.combine_union)


@wp.func
def walls_density_dh(
    x: wp.vec3,
    h: float,
    dim: int,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
    tab: BoundaryTables,
    mw: MeshWalls,
) -> float:
    """d lambda / dh of every wall (for Omega, SPEC 7, and the size-gradient wall term)."""
    db = wall_density_dh(x, h, dim, domain_lo, domain_hi, obstacles_lo, obstacles_hi, tab)
    if mw.active == 0:
        return db
    c = mesh_closest(x, h, dim, mw)
    if c[0] > 1.0e29:
        return db
    lb = float(0.0)
    if mw.combine_union != 0:
        lb = wall_density(x, h, dim, domain_lo, domain_hi, obstacles_lo, obstacles_hi, tab)[0]
    return combine_walls_dh(db, _half_space_dh(c, h, mw), lb, _table(mw.lam, c[0] / h, mw.n), mw.combine_union)


@wp.kernel
def density_mesh_walls_kernel(
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    want_dh: wp.array(dtype=wp.int32),
    dim: int,
    mw: MeshWalls,
    count: wp.array(dtype=wp.int32),
    lam: wp.array(dtype=float),
    grad_lam: wp.array(dtype=wp.vec3),
    wall_dh: wp.array(dtype=float),
):
    """The mesh walls' share of lambda_i, grad lambda_i and d lambda_i / dh, combined in place with
    the boxes' that iisph.density_walls_kernel wrote (the same combination as walls_density and
    walls_density_dh).  Launched only when the scene has mesh obstacles: inlined into the box
    kernel, the closest-point query raised it from 72 to 120 registers (docs/performance.md,
    session 12).  want_dh[i] = 1 where the box kernel computed d lambda / dh."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    xi = x[i]
    hi = h[i]
    c = mesh_closest(xi, hi, dim, mw)
    if c[0] > 1.0e29:
        return  # no mesh face within the support: the boxes' values stand
    gb = grad_lam[i]
    lb = lam[i]
    m = _half_space(c, hi, mw)
    s = combine_walls(wp.vec4(lb, gb[0], gb[1], gb[2]), m, mw.combine_union)
    lam[i] = s[0]
    grad_lam[i] = wp.vec3(s[1], s[2], s[3])
    if want_dh[i] == 1:
        wall_dh[i] = combine_walls_dh(wall_dh[i], _half_space_dh(c, hi, mw), lb, m[0], mw.combine_union)


# ---------------------------------------------------------------------------
# non-penetration
# ---------------------------------------------------------------------------


@wp.kernel
def enforce_mesh_walls(
    x_old: wp.array(dtype=wp.vec3),
    m: wp.array(dtype=float),
    h: wp.array(dtype=float),
    rest_density: float,
    margin_fraction: float,
    dim: int,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    mw: MeshWalls,
    count: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """Keep particles out of the mesh (module docstring); launched right after boundary.enforce_walls.

    The margin is enforce_walls' (margin_fraction of the particle's spacing).
    """
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    x0 = x_old[i]
    xt = x[i]
    vi = v[i]
    e = margin_fraction * wp.pow(m[i] / rest_density, 1.0 / float(dim))
    stopped = int(0)
    # sweep the displacement: slide along at most 3 faces, then stop
    for k in range(3):
        if stopped == 0:
            d = xt - x0
            ln = wp.length(d)
            if ln > 1.0e-12:
                dir = d / ln
                hit = wp.mesh_query_ray(mw.mesh, x0, dir, ln + e)
                if hit.result and wp.dot(hit.normal, dir) < 0.0:
                    nrm = hit.normal
                    p_hit = x0 + hit.t * dir
                    # project the target onto the face's plane, the margin in front of it
                    depth = e - wp.dot(xt - p_hit, nrm)
                    if depth > 0.0:
                        xt = xt + depth * nrm
                    vn = wp.dot(vi, nrm)
                    if vn < 0.0:
                        vi = vi - vn * nrm
                    if k == 2:
                        xt = p_hit + e * nrm  # still hitting faces: stop at the last entry point
                    else:
                        # next sweep from just in front of the face (inside the margin, so the
                        # projected target does not point back into this face)
                        x0 = p_hit + 0.5 * e * nrm
                else:
                    stopped = 1
            else:
                stopped = 1
    if dim == 2:
        xt = wp.vec3(xt[0], xt[1], 0.0)
    # closest-point check: at least the margin outside (also rescues one that ended inside)
    for k in range(2):
        c = mesh_closest(xt, wp.length(xt - x_old[i]) + h[i] + e, dim, mw)
        if c[0] < e:
            nrm = wp.vec3(c[1], c[2], c[3])
            xt = xt + (e - c[0]) * nrm
            vn = wp.dot(vi, nrm)
            if vn < 0.0:
                vi = vi - vn * nrm
    # the domain box stays the outermost wall
    xt, vi = clamp_into_domain(xt, vi, e, dim, domain_lo, domain_hi)
    if dim == 2:
        xt = wp.vec3(xt[0], xt[1], 0.0)
        vi = wp.vec3(vi[0], vi[1], 0.0)
    x[i] = xt
    v[i] = vi


@wp.kernel
def inside_mesh_kernel(mw: MeshWalls, x: wp.array(dtype=wp.vec3), inside: wp.array(dtype=wp.int32)):
    """1 where x lies inside the mesh (winding number), for seeding."""
    i = wp.tid()
    q = wp.mesh_query_point_sign_winding_number(mw.mesh, x[i], 1.0e6)
    inside[i] = 0
    if q.result and q.sign < 0.0:
        inside[i] = 1


def inside_mesh(obstacles: MeshObstacles, points: np.ndarray) -> np.ndarray:
    """True where a point (n, 3; setup only, host arrays) lies inside a mesh obstacle (inside_mesh_kernel)."""
    if not obstacles.active or not len(points):
        return np.zeros(len(points), dtype=bool)
    dev = obstacles.device
    xs = wp.array(np.asarray(points, dtype=np.float32), dtype=wp.vec3, device=dev)
    flag = wp.zeros(len(points), dtype=wp.int32, device=dev)
    launch(inside_mesh_kernel, dim=len(points), inputs=[obstacles.params, xs], outputs=[flag], device=dev)
    return flag.numpy() != 0


def remove_inside(data: dict, obstacles: MeshObstacles) -> dict:
    """Drop seeded particles (host dicts of simulation.seed_fluid) that lie inside a mesh obstacle."""
    if not obstacles.active or not len(data["x"]):
        return data
    keep = ~inside_mesh(obstacles, data["x"])
    if np.all(keep):
        return data
    n = len(keep)
    out = {k: (np.asarray(v)[keep] if np.ndim(v) and len(v) == n else v) for k, v in data.items()}
    out["id"] = np.arange(int(np.sum(keep)))
    return out
