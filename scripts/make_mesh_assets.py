"""Write the mesh assets of the mesh / emitter examples (small, regenerable):

- assets/ramp.obj      a wedge (triangular prism) whose top face slopes down along +x (3-D)
- assets/rock.usda     an icosphere (320 triangles) under /World/Rock, placed by a USD transform
- assets/ramp_2d.obj   the wedge's cross-section as a closed ``l`` polygon (2-D scenes)

    python scripts/make_mesh_assets.py
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def wedge(x0: float, x1: float, y_hi: float, y_lo: float, z0: float, z1: float) -> tuple[np.ndarray, list[list[int]]]:
    """Prism over the triangle (x0, 0) (x1, 0) (x0, y_hi) cut at y_lo above x1: a quad cross-section
    (x0, 0) (x1, 0) (x1, y_lo) (x0, y_hi), extruded from z0 to z1.  Faces wound outward."""
    sec = [(x0, 0.0), (x1, 0.0), (x1, y_lo), (x0, y_hi)]
    v = [(x, y, z0) for x, y in sec] + [(x, y, z1) for x, y in sec]
    f = [[1, 4, 3, 2], [5, 6, 7, 8]]  # z0 cap (normal -z), z1 cap (normal +z)
    for k in range(4):
        a, b = k + 1, (k + 1) % 4 + 1
        f.append([a, b, b + 4, a + 4])
    return np.array(v), f


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    t = (1.0 + 5**0.5) / 2.0
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
         (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]  # fmt: skip
    f = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6),
         (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10),
         (8, 6, 7), (9, 8, 1)]  # fmt: skip
    verts = [np.array(p, float) / np.linalg.norm(p) for p in v]
    for _ in range(subdivisions):
        cache = {}

        def mid(a, b):
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]

        nf = []
        for a, b, c in f:
            ab, bc, ca = mid(a, b), mid(b, c), mid(c, a)
            nf += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        f = nf
    return np.array(verts), np.array(f)


def write_obj(path: Path, v, faces, header: str) -> None:
    with open(path, "w") as fh:
        fh.write(f"# {header}\n")
        for p in v:
            fh.write("v " + " ".join(f"{c:.6g}" for c in p) + "\n")
        for q in faces:
            fh.write("f " + " ".join(str(i) for i in q) + "\n")


def main() -> None:
    out = ROOT / "assets"
    out.mkdir(exist_ok=True)
    # the ramp spans the 0.4 m deep example domain and a little beyond (no gap at the side walls)
    v, f = wedge(0.0, 0.6, 0.45, 0.1, -0.05, 0.45)
    write_obj(out / "ramp.obj", v, f, "ramp: wedge x 0..0.6, top from y 0.45 (x 0) to 0.1 (x 0.6), z -0.05..0.45 (scripts/make_mesh_assets.py)")
    with open(out / "ramp_2d.obj", "w") as fh:
        fh.write("# ramp cross-section as a closed polygon for 2-D scenes (scripts/make_mesh_assets.py)\n")
        for x, y in [(0.0, 0.0), (0.6, 0.0), (0.6, 0.1), (0.0, 0.45)]:
            fh.write(f"v {x:g} {y:g} 0\n")
        fh.write("l 1 2 3 4 1\n")
    from pxr import Usd, UsdGeom, Gf

    pv, pf = icosphere(2)
    stage = Usd.Stage.CreateNew(str(out / "rock.usda"))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    world = UsdGeom.Xform.Define(stage, "/World")
    stage.SetDefaultPrim(world.GetPrim())
    rock = UsdGeom.Mesh.Define(stage, "/World/Rock")
    rock.CreatePointsAttr([Gf.Vec3f(*map(float, p)) for p in pv])
    rock.CreateFaceVertexCountsAttr([3] * len(pf))
    rock.CreateFaceVertexIndicesAttr([int(i) for i in pf.ravel()])
    x = UsdGeom.Xformable(rock)
    x.AddTranslateOp().Set(Gf.Vec3d(0.0, 0.0, 0.0))
    x.AddScaleOp().Set(Gf.Vec3f(1.0, 0.6, 1.0))  # a flattened unit sphere; the scene scales and places it
    stage.GetRootLayer().Save()
    for p in ("ramp.obj", "ramp_2d.obj", "rock.usda"):
        print(out / p, (out / p).stat().st_size, "bytes")


if __name__ == "__main__":
    main()
