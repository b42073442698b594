"""Mesh obstacles (mesh_boundary.py): loading, wall density against the exact box integral,
no tunnelling, fluid at rest on a mesh floor."""

from conftest import DEVICE, equivalent_depth
import numpy as np
import pytest
import warp as wp

from warp_asph import Simulation, parse_scene
from warp_asph.boundary import BoundaryTables
from warp_asph.mesh_boundary import (
    MeshWalls,
    enforce_mesh_walls,
    load_mesh,
    load_obj,
    load_usd,
    polygon_edges,
    transformed,
    triangles_of,
    walls_density,
    walls_density_dh,
    winding_numbers,
)
from warp_asph.neighbors import unbounded
from warp_asph.scene import MeshObstacle
from warp_asph.solver import WALL_MARGIN, Model

G = 9.81


def box_obj(path, lo, hi, inward=False):
    """An axis-aligned box as 6 quads (outward winding unless inward)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    v = [[lo[0], lo[1], lo[2]], [hi[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]], [lo[0], hi[1], lo[2]],
         [lo[0], lo[1], hi[2]], [hi[0], lo[1], hi[2]], [hi[0], hi[1], hi[2]], [lo[0], hi[1], hi[2]]]  # fmt: skip
    f = [[1, 4, 3, 2], [5, 6, 7, 8], [1, 2, 6, 5], [3, 4, 8, 7], [1, 5, 8, 4], [2, 3, 7, 6]]
    if inward:
        f = [q[::-1] for q in f]
    with open(path, "w") as fh:
        for p in v:
            fh.write("v %.9g %.9g %.9g\n" % tuple(p))
        for q in f:
            fh.write("f " + " ".join(map(str, q)) + "\n")
    return str(path)


def signed_volume(d):
    p, t = d.points, d.triangles
    return float(np.sum(np.einsum("ij,ij->i", p[t[:, 0]], np.cross(p[t[:, 1]], p[t[:, 2]])))) / 6.0


# ---------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------


def test_obj_polygons_indices_and_transform(tmp_path):
    text = """# a unit cube written by hand: quads, a v/vt/vn face, negative indices, normals and uv ignored
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1
v 0 1 1
vt 0 0
vn 0 0 1
f 1 4 3 2
f 5/1/1 6/1/1 7/1/1 8/1/1
f -8 -7 -3 -4
f 3 4 8 7
f 1 5 8 4
f 2//1 3//1 7//1 6//1
o ignored
s off
"""
    p = tmp_path / "cube.obj"
    p.write_text(text)
    d = load_obj(p)
    assert d.points.shape == (8, 3) and d.triangle_count == 12
    assert signed_volume(d) == pytest.approx(1.0)
    # a hexagon fan-triangulates into 4 triangles
    hexa = tmp_path / "hex.obj"
    hexa.write_text("".join(f"v {np.cos(a):.6f} {np.sin(a):.6f} 0\n" for a in np.arange(6) * np.pi / 3) + "f 1 2 3 4 5 6\n")
    assert load_obj(hexa).triangle_count == 4
    # scale then translate, per axis; an inward-wound copy is flipped outward
    t = transformed(d, (2.0, 3.0, 0.5), (1.0, -1.0, 0.25), 3)
    assert np.allclose(t.points.min(axis=0), [1.0, -1.0, 0.25]) and np.allclose(t.points.max(axis=0), [3.0, 2.0, 0.75])
    assert signed_volume(t) == pytest.approx(3.0)
    inv = load_obj(box_obj(tmp_path / "inward.obj", [0, 0, 0], [1, 2, 3], inward=True))
    assert signed_volume(inv) == pytest.approx(-6.0)
    assert signed_volume(transformed(inv, (1, 1, 1), (0, 0, 0), 3)) == pytest.approx(6.0)


def test_usd_meshes_world_transforms_and_prim(tmp_path):
    from pxr import Gf, Usd, UsdGeom

    path = tmp_path / "scene.usda"
    stage = Usd.Stage.CreateNew(str(path))
    cube_pts = [Gf.Vec3f(x, y, z) for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)]
    quads = [0, 2, 3, 1, 4, 5, 7, 6, 0, 1, 5, 4, 2, 6, 7, 3, 0, 4, 6, 2, 1, 3, 7, 5]
    grp = UsdGeom.Xform.Define(stage, "/World/Group")
    grp.AddTranslateOp().Set(Gf.Vec3d(10.0, 0.0, 0.0))
    a = UsdGeom.Mesh.Define(stage, "/World/Group/A")
    a.CreatePointsAttr(cube_pts)
    a.CreateFaceVertexCountsAttr([4] * 6)
    a.CreateFaceVertexIndicesAttr(quads)
    xa = UsdGeom.Xformable(a)
    xa.AddTranslateOp().Set(Gf.Vec3d(1.0, 2.0, 3.0))
    xa.AddScaleOp().Set(Gf.Vec3f(2.0, 2.0, 2.0))
    b = UsdGeom.Mesh.Define(stage, "/World/B")  # one pentagon
    b.CreatePointsAttr([Gf.Vec3f(np.cos(t), np.sin(t), 0.0) for t in np.arange(5) * 2 * np.pi / 5])
    b.CreateFaceVertexCountsAttr([5])
    b.CreateFaceVertexIndicesAttr([0, 1, 2, 3, 4])
    stage.GetRootLayer().Save()

    whole = load_usd(path)
    assert whole.triangle_count == 12 + 3
    only_a = load_mesh(path, "/World/Group")
    assert only_a.triangle_count == 12
    # world transform: group translate (10, 0, 0) after the mesh's translate (1, 2, 3) and scale 2
    assert np.allclose(only_a.points.min(axis=0), [10.0, 1.0, 2.0]) and np.allclose(only_a.points.max(axis=0), [12.0, 3.0, 4.0])
    assert abs(signed_volume(only_a)) == pytest.approx(8.0, rel=1e-6)
    with pytest.raises(ValueError, match="no prim"):
        load_usd(path, "/World/Nothing")


def test_polygon_outline_2d(tmp_path):
    """2-D: 'l' loops and face outlines give the same counter-clockwise polygon; its extrusion is inside-out correct."""
    loop = tmp_path / "l.obj"
    loop.write_text("v 0 0 0\nv 0 1 0\nv 2 1 0\nv 2 0 0\nl 1 2 3 4 1\n")  # clockwise on purpose
    faces = tmp_path / "f.obj"
    faces.write_text("v 0 0 0\nv 2 0 0\nv 2 1 0\nv 0 1 0\nv 1 0.5 0\nf 1 2 5\nf 2 3 5\nf 3 4 5\nf 4 1 5\n")
    for p in (loop, faces):
        e = polygon_edges(load_obj(p))
        assert len(e) == 4
        area = 0.5 * np.sum(e[:, 0, 0] * e[:, 1, 1] - e[:, 1, 0] * e[:, 0, 1])
        assert area == pytest.approx(2.0)  # counter-clockwise: solid on the left
        mo = MeshObstacle(str(p), (1.0, 1.0), (0.0, 0.0))
        pts, tris = triangles_of([mo], 2)
        w = winding_numbers(np.array([[1.0, 0.5, 0.0], [1.9, 0.95, 0.0], [2.1, 0.5, 0.0], [-0.5, -0.5, 0.0]]), pts, tris)
        assert w[0] > 0.99 and w[1] > 0.97 and abs(w[2]) < 0.03 and abs(w[3]) < 0.03, w


# ---------------------------------------------------------------------------
# wall density against the exact box integral
# ---------------------------------------------------------------------------


@wp.kernel
def _walls_kernel(
    x: wp.array(dtype=wp.vec3), h: float, dim: int, dlo: wp.vec3, dhi: wp.vec3,
    olo: wp.array(dtype=wp.vec3), ohi: wp.array(dtype=wp.vec3), tab: BoundaryTables, mw: MeshWalls,
    out: wp.array(dtype=wp.vec4), out_dh: wp.array(dtype=float),
):  # fmt: skip
    i = wp.tid()
    out[i] = walls_density(x[i], h, dim, dlo, dhi, olo, ohi, tab, mw)
    out_dh[i] = walls_density_dh(x[i], h, dim, dlo, dhi, olo, ohi, tab, mw)


def wall_terms(doc, pts, h, union=1):
    scene = parse_scene(doc)
    m = Model(scene, DEVICE)
    m.mesh_obstacles.params.combine_union = union
    n = len(pts)
    out = wp.zeros(n, dtype=wp.vec4, device=DEVICE)
    dh = wp.zeros(n, dtype=float, device=DEVICE)
    p3 = np.zeros((n, 3), np.float32)
    p3[:, : scene.dimension] = pts[:, : scene.dimension]
    wp.launch(
        _walls_kernel, dim=n,
        inputs=[wp.array(p3, dtype=wp.vec3, device=DEVICE), h, scene.dimension, m.params.domain_lo, m.params.domain_hi,
                m.obstacles_lo, m.obstacles_hi, m.tables, m.mesh_obstacles.params],
        outputs=[out, dh], device=DEVICE,
    )  # fmt: skip
    return out.numpy(), dh.numpy()


@pytest.mark.parametrize("dim", [2, 3])
def test_mesh_lambda_matches_exact_box(tmp_path, dim):
    """A mesh box equal to a box obstacle: lambda, grad lambda and dlambda/dh on its faces, away from
    edges, equal the exact box integral; at a convex edge the half-space over-counts (reported)."""
    lo, hi = [0.3, 0.2, 0.3][:dim], [0.7, 0.5, 0.7][:dim]
    if dim == 3:
        mesh = box_obj(tmp_path / "b.obj", lo, hi)
    else:
        mesh = str(tmp_path / "b.obj")
        (tmp_path / "b.obj").write_text(f"v {lo[0]} {lo[1]} 0\nv {hi[0]} {lo[1]} 0\nv {hi[0]} {hi[1]} 0\nv {lo[0]} {hi[1]} 0\nl 1 2 3 4 1\n")
    base = {
        "simulation": {"dimension": dim, "domain_min": [0.0] * dim, "domain_max": [1.0] * dim},
        "fluid": {"spacing": 0.02, "block": [{"min": [0.0] * dim, "max": [0.2] + [1.0] * (dim - 1)}]},
    }
    h = 0.05
    s = np.linspace(-0.3, 1.1, 29) * h  # signed distance to the face, inside to beyond the support
    faces = []
    for axis, side in [(1, 1), (0, -1), (0, 1)] + ([(2, 1)] if dim == 3 else []):
        for off in (0.0, 0.06):  # centre of the face, and 0.09 = 1.8 h from its nearest edge
            c = np.array([0.5, 0.35, 0.5])
            c[axis] = (hi if side > 0 else lo)[axis]
            c[(axis + 1) % dim] += off
            pts = np.repeat(c[None], len(s), axis=0)
            pts[:, axis] += side * s
            faces.append(pts)
    pts = np.concatenate(faces)
    exact, exact_dh = wall_terms({**base, "obstacle": [{"min": lo, "max": hi}]}, pts, h)
    mesh_v, mesh_dh = wall_terms({**base, "obstacle": [{"mesh": mesh}]}, pts, h)
    err_l = np.abs(mesh_v[:, 0] - exact[:, 0])
    g_scale = np.abs(exact[:, 1:]).max()
    err_g = np.abs(mesh_v[:, 1:] - exact[:, 1:]).max(axis=1) / g_scale
    err_h = np.abs(mesh_dh - exact_dh) / np.abs(exact_dh).max()
    print(f"{dim}-D faces: max |d lambda| {err_l.max():.2e}, grad {err_g.max():.2e}, dh {err_h.max():.2e} (relative to the peak)")
    assert err_l.max() < 2e-3
    assert err_g.max() < 0.01
    assert err_h.max() < 0.01
    # at a convex edge the half-space over-counts: 0.2 h above the edge, and 0.4 h off both faces
    e = np.array([[hi[0], hi[1] + 0.01, 0.5][:dim], [hi[0] + 0.02, hi[1] + 0.02, 0.5][:dim]])
    ex, _ = wall_terms({**base, "obstacle": [{"min": lo, "max": hi}]}, e, h)
    me, _ = wall_terms({**base, "obstacle": [{"mesh": mesh}]}, e, h)
    for k, where in enumerate(("0.2 h above the edge", "0.4 h off both faces")):
        print(f"{dim}-D convex edge, {where}: exact lambda {ex[k, 0]:.4f}, half-space {me[k, 0]:.4f}")
    assert np.all(me[:, 0] >= ex[:, 0])


def test_mesh_floor_beside_domain_walls_union(tmp_path):
    """In the corner between a mesh floor and the domain walls the union 1 - (1 - lb)(1 - lm) gives the
    exact density to within 0.5 %; the plain sum counts the solid behind both walls twice."""
    W, F = 0.16, 0.04
    mesh = box_obj(tmp_path / "floor.obj", [-0.1, -0.1, -0.1], [W + 0.1, F, W + 0.1])
    base = {
        "simulation": {"dimension": 3, "domain_min": [0, 0, 0], "domain_max": [W, 0.24, W], "gravity": [0, -G, 0]},
        "fluid": {"spacing": 0.02, "block": [{"min": [0, F, 0], "max": [W, F + 0.12, W]}]},
    }
    rho = {}
    for name, obst, union in [("exact", {"min": [0, 0, 0], "max": [W, F, W]}, 1), ("union", {"mesh": mesh}, 1), ("sum", {"mesh": mesh}, 0)]:
        sim = Simulation(parse_scene({**base, "obstacle": [obst]}), device=DEVICE)
        sim.model.mesh_obstacles.params.combine_union = union
        sim.solver.neighbours(sim.state)
        sim.solver.density(sim.state)
        rho[name] = sim.state.numpy("rho").copy()
    d_union = np.abs(rho["union"] - rho["exact"]).max() / 1000.0
    d_sum = np.abs(rho["sum"] - rho["exact"]).max() / 1000.0
    print(f"corner density error: union {100 * d_union:.2f} %, sum {100 * d_sum:.2f} % of rho_0")
    assert d_union < 0.005
    assert d_sum > d_union


# ---------------------------------------------------------------------------
# non-penetration
# ---------------------------------------------------------------------------


def plate_scene(tmp_path, tilt_deg=0.0, extra=None):
    """A 2 mm plate (closed thin box, optionally tilted about z) across a 1 m domain at y = 0.5,
    reaching through the side walls (nothing can go around it)."""
    p = tmp_path / "plate.obj"
    box_obj(p, [-0.7, -0.001, -0.7], [0.7, 0.001, 0.7])
    if tilt_deg:
        d = load_obj(p)
        a = np.radians(tilt_deg)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        pts = d.points @ R.T
        p = tmp_path / "plate_tilted.obj"
        with open(p, "w") as fh:
            fh.writelines("v %.9g %.9g %.9g\n" % tuple(q) for q in pts)
            fh.writelines("f %d %d %d\n" % tuple(t + 1) for t in d.triangles)
    doc = {
        "simulation": {"dimension": 3, "domain_min": [0, 0, 0], "domain_max": [1, 1, 1], "gravity": [0, 0, 0]},
        "fluid": {"spacing": 0.02, "viscosity": 0.0, "block": [{"min": [0.4, 0.6, 0.4], "max": [0.5, 0.7, 0.5]}]},
        "obstacle": [{"mesh": str(p), "translate": [0.5, 0.5, 0.5]}],
    }
    for k, v in (extra or {}).items():
        doc[k] = {**doc.get(k, {}), **v}
    return doc


@pytest.mark.parametrize("tilt", [0.0, 30.0])
def test_no_tunnelling_random_segments(tmp_path, tilt):
    """enforce_mesh_walls on 20 000 random steps that all cross the plate (up to 0.5 m, 250 plate
    thicknesses): every particle stays on its side, at least the margin off the plate, with no normal
    velocity into it."""
    scene = parse_scene(plate_scene(tmp_path, tilt))
    model = Model(scene, DEVICE)
    rng = np.random.default_rng(3)
    n = 20_000
    a = np.radians(tilt)
    nrm = np.array([-np.sin(a), np.cos(a), 0.0])
    t1 = np.array([np.cos(a), np.sin(a), 0.0])
    t2 = np.array([0.0, 0.0, 1.0])
    c = np.array([0.5, 0.5, 0.5])
    side = rng.choice([-1.0, 1.0], n)
    u = rng.uniform(-0.25, 0.25, (n, 2))
    # start 0.5 mm .. 0.25 m off the plate, end 0.5 mm .. 0.25 m behind it; grazing and steep
    x0 = c + u[:, :1] * t1 + u[:, 1:] * t2 + (side * rng.uniform(0.0015, 0.25, n))[:, None] * nrm
    ue = np.clip(u + rng.normal(0.0, 0.05, (n, 2)), -0.28, 0.28)
    x1 = c + ue[:, :1] * t1 + ue[:, 1:] * t2 - (side * rng.uniform(0.0005, 0.25, n))[:, None] * nrm
    dt = 1e-3
    v = (x1 - x0) / dt  # up to ~500 m/s
    m = np.full(n, 1000.0 * 0.02**3, np.float32)
    f3 = lambda q: wp.array(q.astype(np.float32), dtype=wp.vec3, device=DEVICE)  # noqa: E731
    xa, xb, va = f3(x0), f3(x1), f3(v)
    h = wp.array(np.full(n, 0.044, np.float32), dtype=float, device=DEVICE)
    wp.launch(
        enforce_mesh_walls, dim=n,
        inputs=[xa, wp.array(m, dtype=float, device=DEVICE), h, 1000.0, WALL_MARGIN, 3, model.params.domain_lo, model.params.domain_hi, model.mesh_obstacles.params, unbounded(DEVICE)],
        outputs=[xb, va], device=DEVICE,
    )  # fmt: skip
    xe, ve = xb.numpy().astype(np.float64), va.numpy().astype(np.float64)
    dist = (xe - c) @ nrm * side  # signed distance from the plate's mid-plane, on the start side > 0
    margin = WALL_MARGIN * 0.02
    print(f"tilt {tilt}: min distance from the mid-plane {dist.min() * 1000:.3f} mm (plate half-thickness 1 mm, margin {margin * 1000:.1f} mm)")
    assert np.all(dist >= 0.001 + 0.99 * margin)
    vn = (ve @ nrm) * side
    assert np.all(vn >= -1e-3 * np.abs(v).max())


@pytest.mark.parametrize("dt_fixed", [None, 0.004])
def test_no_tunnelling_fast_particles(tmp_path, dt_fixed):
    """A block shot at 50 m/s onto a 2 mm plate: with the CFL step (3.5 mm of travel, 1.7 plate
    thicknesses) and with a fixed 4 ms step (20 cm, 100 thicknesses) nothing passes."""
    solver = {"dt_min": dt_fixed, "dt_max": dt_fixed, "cfl": 100.0} if dt_fixed else {"dt_max": 0.01}
    scene = parse_scene(plate_scene(tmp_path, extra={"solver": solver}))
    sim = Simulation(scene, device=DEVICE)
    v = np.zeros((sim.particle_count, 3), np.float32)
    v[:, 1] = -50.0
    v[:, 0] = np.linspace(-5.0, 5.0, sim.particle_count)
    sim.set_velocity(v)
    steps = sim.advance(0.02)
    y = sim.particles()["position"][:, 1]
    print(f"dt {steps[0].dt:.2e} s, {len(steps)} steps, lowest particle {1000 * (y.min() - 0.501):.3f} mm above the plate")
    assert len(steps) >= 3
    assert y.min() > 0.501


# ---------------------------------------------------------------------------
# fluid at rest on a mesh floor
# ---------------------------------------------------------------------------


def test_hydrostatic_on_mesh_floor(tmp_path):
    """2-D tank whose floor is a mesh (a polygon wider than the domain, 4 cm above the domain floor):
    at rest the density error is within the tolerance, speeds are ~0 and the pressure hydrostatic."""
    W, F, H, dx = 0.2, 0.04, 0.2, 0.02
    (tmp_path / "floor.obj").write_text(f"v -0.1 -0.1 0\nv {W + 0.1} -0.1 0\nv {W + 0.1} {F} 0\nv -0.1 {F} 0\nl 1 2 3 4 1\n")
    scene = parse_scene(
        {
            "simulation": {"dimension": 2, "domain_min": [0, 0], "domain_max": [W, F + H + 0.1], "gravity": [0, -G]},
            "fluid": {"spacing": dx, "viscosity": 0.3, "block": [{"min": [0, F], "max": [W, F + H]}]},
            "obstacle": [{"mesh": "floor.obj"}],
        },
        tmp_path / "tank.toml",
    )
    sim = Simulation(scene, device=DEVICE)
    sim.advance(3.0)
    # 0.5 s in frames of 0.02 s: the pressure is checked on its mean over the 25 snapshots, as in
    # test_hydrostatic.py (the settled tank breathes; one snapshot samples a phase, 0.93-1.06 here)
    steps, snaps = [], []
    for _ in range(25):
        steps += sim.advance(0.02)
        snaps.append(sim.particles())
    p = snaps[-1]
    x, v, pr, rho = p["position"], p["velocity"], p["pressure"], p["density"]
    tol = scene.solver.tolerance
    assert max(s.avg_density_error for s in steps) <= tol * 1.0001
    speed = np.linalg.norm(v, axis=1)
    c = np.sqrt(G * H)
    print(f"speed mean {speed.mean():.4f} p99 {np.percentile(speed, 99):.4f} max {speed.max():.4f} m/s (c = {c:.2f})")
    assert np.percentile(speed, 99) < 0.01 * c and speed.max() < 0.05 * c
    # the layer on the mesh floor: above it (margin), at rest density (the mesh's wall integral supports it)
    assert min(sn["position"][:, 1].min() for sn in snaps) > F
    floor = x[:, 1] < F + dx
    print(f"floor layer: {floor.sum()} particles, density {rho[floor].mean():.2f} (min {rho[floor].min():.1f})")
    assert abs(rho[floor].mean() / 1000.0 - 1.0) < 0.005
    # pressure hydrostatic (test_hydrostatic.py's measure: volume-equivalent depth, layers deeper than h)
    h = float(sim.state.numpy("h").max())
    per_layer = {}
    for sn in snaps:
        depth = equivalent_depth(sn["position"], sn["mass"].astype(np.float64), 1000.0, W)
        for d in np.arange(0.5 * dx, H, dx):
            layer = np.abs(depth - d) < 0.5 * dx
            if layer.sum() >= 3 and d > h:
                per_layer.setdefault(round(d, 6), []).append(sn["pressure"][layer].mean() / (1000.0 * G * depth[layer].mean()))
    ratios = [np.mean(r) for d, r in sorted(per_layer.items()) if len(r) >= 20]
    print("p / (rho g d) by layer deeper than h (mean of the snapshots):", np.round(ratios, 3))
    print("single snapshots:", np.round([min(min(r) for r in per_layer.values()), max(max(r) for r in per_layer.values())], 3))
    assert len(ratios) >= 5 and np.all(np.abs(np.array(ratios) - 1.0) < 0.05)
