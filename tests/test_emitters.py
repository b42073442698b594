"""Emitters and outflow (emitters.py): emitted volume, fresh ids, removal, mass accounting, resume;
bad scene keys of meshes, emitters and outflows (exit 2, one line)."""

import math

from conftest import DEVICE
import numpy as np
import pytest

from warp_asph import Simulation, parse_scene
from warp_asph.cli import main
from warp_asph.emitters import emitter_layout
from warp_asph.scene import Emitter


def emitter_scene(dim=3, emitter=None, outflow=None, fluid_block=True, **sim):
    lo = [0.0] * dim
    hi = [0.6, 1.0, 0.6][:dim]
    doc = {
        "simulation": {"dimension": dim, "domain_min": lo, "domain_max": hi, **sim},
        "fluid": {"spacing": 0.02},
    }
    if fluid_block:
        doc["fluid"]["block"] = [{"min": lo, "max": [0.2, 0.1, 0.2][:dim]}]
    if emitter:
        doc["emitter"] = emitter
    if outflow:
        doc["outflow"] = outflow
    return parse_scene(doc)


def test_box_emitter_volume_and_particles():
    """Emitter only, box face 0.1 x 0.1 at 2 m/s for 0.4 s: count x dx^3 = area |v| t (to one layer),
    the finest mass, fresh unique ids, layers one spacing apart along v."""
    dx, v, t = 0.02, 2.0, 0.4
    scene = emitter_scene(
        3, fluid_block=False, gravity=[0.0, 0.0, 0.0],
        emitter=[{"shape": "box", "min": [0.25, 0.8, 0.25], "max": [0.35, 0.9, 0.35], "velocity": [0.0, -v, 0.0]}],
    )  # fmt: skip
    sim = Simulation(scene, device=DEVICE)
    assert sim.particle_count == 0
    steps = sim.advance(t)
    n = sim.particle_count
    area = 0.1 * 0.1
    print(f"{len(steps)} steps, {n} particles: emitted volume {n * dx**3:.6f} m^3, area |v| t = {area * v * t:.6f} m^3")
    assert sum(s.emitted for s in steps) == n
    assert n == pytest.approx(area * v * t / dx**3, rel=0.03)
    assert n % 25 == 0  # whole layers of the 5 x 5 lattice
    p = sim.particles()
    assert len(np.unique(p["id"])) == n and p["id"].min() == 0 and p["id"].max() == n - 1
    assert np.allclose(p["mass"], sim.sources.mass) and np.allclose(sim.state.numpy("h"), sim.sources.support)
    # no gravity, no fluid in front: the jet stays on its lattice, layers dx apart along -y
    y = np.unique(np.round(p["position"][:, 1], 4))
    assert np.allclose(np.diff(y), dx, atol=2e-3)
    assert np.allclose(p["velocity"], [0.0, -v, 0.0], atol=0.05)


def test_disc_emitter_layouts():
    """Disc lattices hold area / dx^(d-1) points to within a few %: a disc in 3-D, a segment in 2-D,
    oblique normals; the inflow per second is area (v . n)."""
    dx = 0.01
    for r in (0.05, 0.1):
        lay = emitter_layout(Emitter("disc", (0.0, -1.0, 0.0), center=(0.5, 0.5, 0.5), radius=r), 3, dx)
        print(f"disc r = {r}: {len(lay.points)} points, {lay.area / (math.pi * r * r):.4f} of pi r^2")
        assert lay.area == pytest.approx(math.pi * r * r, rel=0.03)
        assert np.allclose(np.linalg.norm(lay.points - [0.5, 0.5, 0.5], axis=1).max(), r, atol=dx)
        assert np.allclose((lay.points - [0.5, 0.5, 0.5]) @ lay.normal, 0.0, atol=1e-12)
    tilted = emitter_layout(Emitter("disc", (1.0, -1.0, 0.0), center=(0.5, 0.5, 0.5), radius=0.1, normal=(0.0, -1.0, 0.0)), 3, dx)
    assert tilted.period == pytest.approx(dx / 1.0)  # v . n = 1 m/s
    seg = emitter_layout(Emitter("disc", (0.0, -1.5), center=(0.3, 0.7), radius=0.05), 2, dx)
    assert len(seg.points) == 10 and seg.area == pytest.approx(0.1)
    assert np.allclose(seg.points[:, 1], 0.7) and np.allclose(seg.points[:, 2], 0.0)


def test_outflow_removes_and_mass_closes():
    """2-D: a block falls into an outflow while an emitter pours: every step
    total mass = initial + emitted - removed (float64, 1e-9), nothing left inside the outflow."""
    scene = emitter_scene(
        2,
        emitter=[{"shape": "disc", "center": [0.45, 0.8], "radius": 0.06, "velocity": [0.0, -1.0]}],
        outflow=[{"min": [0.0, 0.0], "max": [0.3, 0.06]}],
    )
    sim = Simulation(scene, device=DEVICE)
    m0 = sim.total_mass()
    n0 = sim.particle_count
    emitted = removed = 0
    e_mass = r_mass = 0.0
    worst = 0.0
    while sim.time < 0.3 - 1e-9:
        st = sim.step(0.3 - sim.time)
        emitted += st.emitted
        removed += st.removed
        e_mass += st.emitted_mass
        r_mass += st.removed_mass
        m = sim.total_mass()
        worst = max(worst, abs(m - (m0 + e_mass - r_mass)) / m)
        assert sim.particle_count == n0 + emitted - removed
    x = sim.particles()["position"]
    print(f"emitted {emitted}, removed {removed}, particles {n0} -> {sim.particle_count}, worst mass balance {worst:.1e}")
    assert emitted > 0 and removed > 0.2 * n0
    assert worst < 1e-9
    assert not np.any((x[:, 0] < 0.3) & (x[:, 1] < 0.06))
    ids = sim.particles()["id"]
    assert len(np.unique(ids)) == len(ids)


def test_runner_metrics_report_emitted_and_removed(tmp_path):
    """metrics.jsonl carries emitted / removed counts and masses per frame, and they close the mass balance."""
    from warp_asph.runner import run_scene
    from warp_asph.usd import NullWriter

    scene = emitter_scene(
        2,
        emitter=[{"shape": "box", "min": [0.4, 0.7], "max": [0.5, 0.75], "velocity": [0.0, -1.0], "end": 0.1}],
        outflow=[{"min": [0.0, 0.0], "max": [0.3, 0.06]}],
        end_time=0.2,
        fps=50,
    )
    scene.output.preview = False
    scene.output.checkpoint_every = 0
    run_scene(scene, tmp_path, device=DEVICE, writer=NullWriter(), log=None)
    import json

    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert sum(r["emitted"] for r in rows) == 5 * 5  # 5 points a layer, a layer every dx / v = 0.02 s until 0.1 s
    assert sum(r["removed"] for r in rows) > 0
    balance = rows[0]["total_mass"] + sum(r["emitted_mass"] - r["removed_mass"] for r in rows)
    assert balance == pytest.approx(rows[-1]["total_mass"], rel=1e-9)
    # the emission stops at end = 0.1 s
    assert all(r["emitted"] == 0 for r in rows if r["time"] > 0.1 + 1e-9)


def test_resume_with_emitter_equals_uninterrupted():
    scene = emitter_scene(
        2,
        emitter=[{"shape": "disc", "center": [0.45, 0.8], "radius": 0.04, "velocity": [0.0, -1.5]}],
        outflow=[{"min": [0.0, 0.0], "max": [0.3, 0.06]}],
    )
    a = Simulation(scene, device=DEVICE)
    a.advance(0.05)
    saved = a.state_dict()
    b = Simulation(scene, device=DEVICE, saved=saved)
    a.advance(0.05)
    b.advance(0.05)
    pa, pb = a.particles(), b.particles()
    assert a.particle_count == b.particle_count
    for k in pa:
        assert np.array_equal(pa[k], pb[k]), k


# ---------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------

SIM2 = "[simulation]\ndimension = 2\ndomain_min = [0.0, 0.0]\ndomain_max = [1.0, 1.0]\nend_time = 0.02\n"
FLUID2 = "[fluid]\nspacing = 0.05\n[[fluid.block]]\nmin = [0.0, 0.0]\nmax = [0.3, 0.3]\n"
SIM3 = "[simulation]\ndimension = 3\ndomain_min = [0.0, 0.0, 0.0]\ndomain_max = [1.0, 1.0, 1.0]\nend_time = 0.02\n"
FLUID3 = "[fluid]\nspacing = 0.05\n[[fluid.block]]\nmin = [0.0, 0.0, 0.0]\nmax = [0.3, 0.3, 0.3]\n"
CUBE = "".join(f"v {x} {y} {z}\n" for z in (0, 1) for y in (0, 1) for x in (0, 1)) + (
    "f 1 3 4 2\nf 5 6 8 7\nf 1 2 6 5\nf 3 7 8 4\nf 1 5 7 3\nf 2 4 8 6\n"
)
EMIT2 = '[[emitter]]\nshape = "disc"\ncenter = [0.6, 0.8]\nradius = 0.1\nvelocity = [0.0, -1.0]\n'

CASES = [
    ("mesh_and_box", SIM3 + FLUID3 + '[[obstacle]]\nmesh = "cube.obj"\nmin = [0.5, 0.5, 0.5]\n', "obstacle[0]", "not both"),
    ("mesh_missing", SIM3 + FLUID3 + '[[obstacle]]\nmesh = "nothere.obj"\n', "obstacle[0].mesh", "file not found"),
    ("mesh_format", SIM3 + FLUID3 + '[[obstacle]]\nmesh = "cube.stl"\n', "obstacle[0].mesh", "format"),
    ("mesh_unknown_key", SIM3 + FLUID3 + '[[obstacle]]\nmesh = "cube.obj"\nrotate = [0.0, 0.0, 0.0]\n', "obstacle[0].rotate", "unknown key"),
    ("mesh_prim_on_obj", SIM3 + FLUID3 + '[[obstacle]]\nmesh = "cube.obj"\nprim = "/World"\n', "obstacle[0].prim", "usd"),
    ("mesh_scale", SIM3 + FLUID3 + '[[obstacle]]\nmesh = "cube.obj"\nscale = [1.0, -1.0, 1.0]\n', "obstacle[0].scale[1]", "> 0"),
    ("box_with_scale", SIM3 + FLUID3 + "[[obstacle]]\nmin = [0.5, 0.5, 0.5]\nmax = [0.6, 0.6, 0.6]\nscale = 2.0\n", "obstacle[0].scale", "mesh obstacles only"),
    ("mesh_bad_vertex", SIM3 + FLUID3 + '[[obstacle]]\nmesh = "bad.obj"\n', "obstacle[0].mesh", "line 2"),
    ("mesh_outside", SIM3 + FLUID3 + '[[obstacle]]\nmesh = "cube.obj"\ntranslate = [5.0, 0.0, 0.0]\n', "obstacle[0]", "outside the domain"),
    ("fluid_in_mesh", SIM3 + FLUID3 + '[[obstacle]]\nmesh = "cube.obj"\nscale = 0.2\ntranslate = [0.05, 0.05, 0.05]\n', "fluid.block[0]", "inside obstacle[0]"),
    ("emitter_in_mesh", SIM3 + FLUID3 + '[[obstacle]]\nmesh = "cube.obj"\nscale = 0.3\ntranslate = [0.5, 0.5, 0.5]\n[[emitter]]\nshape = "disc"\ncenter = [0.65, 0.7, 0.65]\nradius = 0.05\nvelocity = [0.0, -1.0, 0.0]\n', "emitter[0]", "inside obstacle[0]"),
    ("emitter_no_shape", SIM2 + FLUID2 + "[[emitter]]\ncenter = [0.6, 0.8]\nradius = 0.1\nvelocity = [0.0, -1.0]\n", "emitter[0].shape", "missing"),
    ("emitter_bad_shape", SIM2 + FLUID2 + EMIT2.replace('"disc"', '"cone"'), "emitter[0].shape", "one of"),
    ("emitter_unknown_key", SIM2 + FLUID2 + EMIT2 + "min = [0.0, 0.0]\n", "emitter[0].min", "unknown key"),
    ("emitter_zero_velocity", SIM2 + FLUID2 + EMIT2.replace("[0.0, -1.0]", "[0.0, 0.0]"), "emitter[0].velocity", "zero"),
    ("emitter_against_normal", SIM2 + FLUID2 + EMIT2 + "normal = [0.0, 1.0]\n", "emitter[0].velocity", "normal"),
    ("emitter_box_oblique", SIM2 + FLUID2 + '[[emitter]]\nshape = "box"\nmin = [0.5, 0.5]\nmax = [0.7, 0.6]\nvelocity = [1.0, -1.0]\n', "emitter[0].velocity", "one axis"),
    ("emitter_outside", SIM2 + FLUID2 + EMIT2.replace("[0.6, 0.8]", "[0.95, 0.8]"), "emitter[0]", "outside the domain"),
    ("emitter_in_outflow", SIM2 + FLUID2 + EMIT2 + "[[outflow]]\nmin = [0.4, 0.7]\nmax = [0.9, 0.9]\n", "emitter[0]", "inside outflow[0]"),
    ("emitter_end", SIM2 + FLUID2 + EMIT2 + "start = 0.5\nend = 0.2\n", "emitter[0].end", "exceed start"),
    ("emitter_too_small", SIM2 + FLUID2 + EMIT2.replace("radius = 0.1", "radius = 0.01"), "emitter[0].radius", "spacing"),
    ("outflow_unknown_key", SIM2 + FLUID2 + "[[outflow]]\nmin = [0.4, 0.0]\nmax = [0.9, 0.1]\nvelocity = [0.0, 0.0]\n", "outflow[0].velocity", "unknown key"),
    ("outflow_not_array", SIM2 + FLUID2 + "[outflow]\nmin = [0.4, 0.0]\nmax = [0.9, 0.1]\n", "outflow", "array of tables"),
]


@pytest.mark.parametrize("name,text,key,word", CASES, ids=[c[0] for c in CASES])
def test_bad_mesh_emitter_keys_exit_2(tmp_path, capsys, name, text, key, word):
    (tmp_path / "cube.obj").write_text(CUBE)
    (tmp_path / "cube.stl").write_text("solid x\n")
    (tmp_path / "bad.obj").write_text("v 0 0 0\nv 0 zero 0\n")
    scene = tmp_path / "bad.toml"
    scene.write_text(text)
    with pytest.raises(SystemExit) as e:
        main(["run", str(scene), "--device", "cpu"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert key.lower() in err.lower() and word.lower() in err.lower(), err
    assert not (tmp_path / "bad").exists()


def test_good_mesh_scene_parses(tmp_path):
    """The same keys, valid: a mesh relative to the scene file, resolved; an emitter-only scene is allowed."""
    (tmp_path / "cube.obj").write_text(CUBE)
    text = SIM3 + "[fluid]\nspacing = 0.05\n" + '[[obstacle]]\nmesh = "cube.obj"\nscale = 0.3\ntranslate = [0.5, 0.0, 0.5]\n'
    text += '[[emitter]]\nshape = "disc"\ncenter = [0.5, 0.8, 0.5]\nradius = 0.1\nvelocity = [0.0, -1.0, 0.0]\n'
    text += "[[outflow]]\nmin = [0.0, 0.0, 0.0]\nmax = [0.1, 0.1, 1.0]\n"
    (tmp_path / "ok.toml").write_text(text)
    from warp_asph import load_scene
    from warp_asph.checkpoint import checked_scene_doc

    s = load_scene(tmp_path / "ok.toml")
    assert s.mesh_obstacles[0].mesh == str((tmp_path / "cube.obj").resolve())
    assert s.mesh_obstacles[0].scale == (0.3, 0.3, 0.3) and len(s.emitters) == 1 and len(s.outflows) == 1
    checked_scene_doc(s)  # the checkpoint's scene round trip keeps meshes, emitters, outflows


def test_shipped_mesh_examples_load(root):
    """The mesh / emitter examples parse (their meshes resolve relative to the scene file) and the assets stay small."""
    pytest.importorskip("pxr", reason="the examples' rock is a USD mesh (usd-core, a dependency; the GPU machine's payload carries no usd-core)")
    from warp_asph import load_scene

    for name in ("mesh_emitter_3d.toml", "mesh_emitter_2d.toml"):
        s = load_scene(root / "examples" / name)
        assert s.mesh_obstacles and s.emitters and s.outflows
    for p in ("ramp.obj", "ramp_2d.obj", "rock.usda"):
        assert (root / "assets" / p).stat().st_size < 200_000


def test_blocked_emitter_stops_instead_of_stacking():
    """An emitter spanning a closed channel 3 spacings above its floor, pointing at it: once the space
    in front is full it creates no more layers (they are dropped, not stacked), and the fluid stays sane.
    (A jet onto an open floor spreads sideways and keeps emitting, as it should.)"""
    dx = 0.02
    scene = parse_scene(
        {
            "simulation": {"dimension": 2, "domain_min": [0.0, 0.0], "domain_max": [0.1, 0.5]},
            "fluid": {"spacing": dx},
            "emitter": [{"shape": "disc", "center": [0.05, 3 * dx], "radius": 0.05, "velocity": [0.0, -1.0]}],
        }
    )
    sim = Simulation(scene, device=DEVICE)
    steps = sim.advance(0.5)
    npts = len(sim.sources.layouts[0].points)
    layers = sim.particle_count // npts
    print(f"{sim.particle_count} particles = {layers} layers of {npts}; {int(sim.sources.blocked_layers[0])} layers blocked")
    assert sim.particle_count == sum(s.emitted for s in steps)
    assert layers <= 4 and sim.sources.blocked_layers[0] >= 20
    p = sim.particles()
    assert np.all(np.isfinite(p["position"])) and p["density"].max() < 1.3 * scene.fluid.rest_density
