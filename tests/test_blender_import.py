"""Blender's own USD importer reads our output: point count and radius at two frames.

Uses Blender as a Python module (PyPI ``bpy``, 4.2 LTS for Python 3.11); the
test is skipped where it is not installed (it is not a dependency of the
package).  Blender runs in a child process of the same Python, so its global
state (factory settings, its own bundled USD libraries, its exit handlers)
cannot touch the rest of the test session.

What Blender 4.2 does with our stage (recorded by this test's output):
``/fluid/points`` (UsdGeom.Points) becomes a point cloud object animated by a
Mesh Sequence Cache modifier: per frame the count changes, ``radius`` is
widths / 2 and the primvars (radius, mass, density) and velocities become
point attributes.  ``/fluid/instancer`` (time-sampled PointInstancer) becomes
a point cloud with a geometry-nodes instancing modifier holding the first
frame's instances only: it is not animated.  Use the points prim in Blender.
"""

import importlib.util
import json
import subprocess
import sys
import textwrap

import numpy as np
import pytest

if importlib.util.find_spec("bpy") is None:  # = pytest.importorskip("bpy"), without importing it here
    pytest.skip("bpy (Blender as a Python module) is not installed", allow_module_level=True)
pytest.importorskip("pxr")

from warp_asph.usd import make_writer  # noqa: E402

COUNTS = [30, 45, 20, 60]  # frame 1 and 3 are checked: different counts and radii
FPS = 24.0

BLENDER = textwrap.dedent("""
    import json, sys
    import bpy
    import numpy as np

    out = {"blender": bpy.app.version_string, "files": {}}
    for path in sys.argv[1:]:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        assert bpy.ops.wm.usd_import(filepath=path) == {"FINISHED"}
        scene = bpy.context.scene
        seen = {"frame_range": [scene.frame_start, scene.frame_end], "fps": scene.render.fps,
                "objects": sorted((o.name, o.type) for o in scene.objects), "frames": {}}
        for frame in (1, 3):
            scene.frame_set(frame)
            dg = bpy.context.evaluated_depsgraph_get()
            pts = scene.objects["points"].evaluated_get(dg).data
            n = len(pts.points)
            radius = np.zeros(n, np.float32)
            pts.attributes["radius"].data.foreach_get("value", radius)
            pos = np.zeros(3 * n, np.float32)
            pts.attributes["position"].data.foreach_get("vector", pos)
            inst = [i for i in dg.object_instances
                    if i.is_instance and i.parent and i.parent.name == "instancer"]
            seen["frames"][frame] = {
                "points_type": type(pts).__name__,
                "count": n,
                "radius": radius.tolist(),
                "position": pos.reshape(-1, 3).tolist(),
                "attributes": sorted(a.name for a in pts.attributes),
                "modifiers": [m.type for m in scene.objects["points"].modifiers],
                "instancer_instances": len(inst),
                "instancer_modifiers": [m.type for m in scene.objects["instancer"].modifiers],
            }
        out["files"][path] = seen
    print("RESULT " + json.dumps(out))
""")


def make_frames():
    frames = []
    for k, n in enumerate(COUNTS):
        rng = np.random.default_rng(100 + k)
        frames.append({
            "position": rng.random((n, 3), dtype=np.float32),
            "velocity": rng.standard_normal((n, 3)).astype(np.float32),
            "radius": rng.uniform(0.005, 0.02, n).astype(np.float32) * (k + 1),
            "mass": rng.uniform(0.5, 2.0, n),
            "density": rng.uniform(950.0, 1050.0, n),
            "id": np.arange(n, dtype=np.int64) + 1000 * k,
        })
    return frames


def test_blender_reads_points_count_and_radius(tmp_path):
    frames = make_frames()
    paths = []
    for layout in ("single", "clips"):
        path = tmp_path / layout / "fluid.usdc"
        with make_writer(path, layout=layout, background=True, fps=FPS, dimension=3, schema="both") as w:
            for k, f in enumerate(frames):
                w.write_frame(k, k / FPS, f)
        paths.append(str(path))
    script = tmp_path / "blender_import.py"
    script.write_text(BLENDER)
    r = subprocess.run([sys.executable, str(script), *paths], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    result = json.loads(next(x for x in r.stdout.splitlines() if x.startswith("RESULT "))[7:])
    print(f"Blender {result['blender']}")
    for path in paths:
        seen = result["files"][path]
        assert seen["frame_range"] == [0, len(COUNTS) - 1]
        assert seen["fps"] == FPS
        assert ("points", "POINTCLOUD") in [tuple(o) for o in seen["objects"]]
        for frame in ("1", "3"):
            f, got = frames[int(frame)], seen["frames"][frame]
            print(f"{path}: frame {frame}: points {got['count']} (written {COUNTS[int(frame)]}), "
                  f"attributes {got['attributes']}, modifiers {got['modifiers']}; instancer: "
                  f"{got['instancer_instances']} instances, modifiers {got['instancer_modifiers']}")
            assert got["points_type"] == "PointCloud"
            assert got["count"] == COUNTS[int(frame)]
            np.testing.assert_allclose(got["radius"], f["radius"], rtol=1e-6)
            np.testing.assert_allclose(got["position"], f["position"], rtol=1e-6, atol=1e-7)
            assert {"radius", "mass", "density", "velocity"} <= set(got["attributes"])
