"""USD conventions of the output of short real runs (uniform 2-D tiny scene), in both layouts.

- OpenUSD's compliance checker passes: ``pxr.UsdUtils.ComplianceChecker``
  where usd-core still ships it, else its successor, the ``pxr.UsdValidation``
  framework with every registered validator (what ``usdchecker`` runs since
  OpenUSD 25; ``UsdUtils.ComplianceChecker`` is gone from usd-core 26).
- Points carry ``widths`` as the schema attribute, not ``primvars:widths``
  (Blender reads the attribute as radius = widths / 2).
- The instancer's (and the points') per-frame arrays agree in length at every frame.
"""

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Sdf, Usd, UsdGeom, UsdUtils  # noqa: E402

from warp_asph import load_scene  # noqa: E402
from warp_asph.runner import run_scene  # noqa: E402

from conftest import DEVICE  # noqa: E402

SCENE = """
[simulation]
dimension = 2
domain_min = [0.0, 0.0]
domain_max = [0.4, 0.3]
end_time = 0.06
fps = 50
[fluid]
spacing = 0.025
[[fluid.block]]
min = [0.0, 0.0]
max = [0.15, 0.2]
[output]
usd = "fluid.usdc"
schema = "both"
preview = false
layout = "{layout}"
"""


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """{layout: (top-level path, metrics rows)} of one short run per layout."""
    import json

    out = {}
    for layout in ("single", "clips"):
        d = tmp_path_factory.mktemp(layout)
        (d / "tiny.toml").write_text(SCENE.format(layout=layout))
        scene = load_scene(d / "tiny.toml")
        assert scene.output.layout == layout and scene.output.write_in_background
        run_scene(scene, d / "out", device=DEVICE, log=None)
        rows = [json.loads(x) for x in (d / "out" / "metrics.jsonl").read_text().splitlines()]
        out[layout] = (d / "out" / "fluid.usdc", rows)
    return out


def compliance(path):
    """(errors, failed checks, warnings) of OpenUSD's checker on the stage at ``path``."""
    if hasattr(UsdUtils, "ComplianceChecker"):  # usd-core < 26
        checker = UsdUtils.ComplianceChecker(arkit=False, skipARKitRootLayerCheck=False,
                                             rootPackageOnly=False, skipVariants=False, verbose=False)
        checker.CheckCompliance(str(path))
        return list(checker.GetErrors()), list(checker.GetFailedChecks()), list(checker.GetWarnings())
    from pxr import UsdValidation

    registry = UsdValidation.ValidationRegistry()
    validators = registry.GetOrLoadAllValidators()
    assert len(validators) >= 20  # the standard validators are registered, not a stub
    found = UsdValidation.ValidationContext(validators).Validate(Usd.Stage.Open(str(path)))
    Type = UsdValidation.ValidationErrorType
    text = [f"{e.GetValidator().GetMetadata().name}: {e.GetErrorAsString()}" for e in found]
    errors = [t for t, e in zip(text, found) if e.GetType() == Type.Error]
    failed = [t for t, e in zip(text, found) if e.GetType() not in (Type.Error, Type.Warn, Type.Info, Type.None_)]
    warnings = [t for t, e in zip(text, found) if e.GetType() == Type.Warn]
    return errors, failed, warnings


def test_checker_finds_problems(tmp_path):
    """The checker as called here does report a non-compliant stage (no defaultPrim, upAxis, metersPerUnit)."""
    bad = tmp_path / "bad.usda"
    stage = Usd.Stage.CreateNew(str(bad))
    UsdGeom.Points.Define(stage, "/fluid/points")
    stage.GetRootLayer().Save()
    errors, failed, _ = compliance(bad)
    problems = " ".join(errors + failed)
    assert errors or failed
    assert "defaultPrim" in problems and "metersPerUnit" in problems


@pytest.mark.parametrize("layout", ["single", "clips"])
def test_compliance_checker_passes(runs, layout):
    path, rows = runs[layout]
    paths = [path]
    if layout == "clips":  # every frame layer is a stage of its own: check one as well
        paths += [path.parent / "frames" / "fluid.0002.usdc"]
    for p in paths:
        errors, failed, warnings = compliance(p)
        for w in warnings:
            print(f"compliance warning ({p.name}): {w}")
        assert errors == [], p
        assert failed == [], p


@pytest.mark.parametrize("layout", ["single", "clips"])
def test_widths_attribute_and_per_frame_lengths(runs, layout):
    path, rows = runs[layout]
    stage = Usd.Stage.Open(str(path))
    frames = [r["frame"] for r in rows]
    assert frames == [0, 1, 2, 3]
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 3)

    pts_prim = stage.GetPrimAtPath("/fluid/points")
    pts = UsdGeom.Points(pts_prim)
    widths = pts.GetWidthsAttr()
    assert widths.IsAuthored() and widths.GetName() == "widths"
    assert not pts_prim.HasAttribute("primvars:widths")
    assert not UsdGeom.PrimvarsAPI(pts_prim).HasPrimvar("widths")
    assert pts.GetWidthsInterpolation() == UsdGeom.Tokens.vertex

    inst = UsdGeom.PointInstancer(stage.GetPrimAtPath("/fluid/instancer"))
    inst_pv = UsdGeom.PrimvarsAPI(inst.GetPrim())
    pts_pv = UsdGeom.PrimvarsAPI(pts_prim)
    for r in rows:
        t, n = float(r["frame"]), r["particles"]
        inst_arrays = {
            "positions": inst.GetPositionsAttr().Get(t),
            "protoIndices": inst.GetProtoIndicesAttr().Get(t),
            "ids": inst.GetIdsAttr().Get(t),
            "scales": inst.GetScalesAttr().Get(t),
            "velocities": inst.GetVelocitiesAttr().Get(t),
            **{f"primvars:{p.GetPrimvarName()}": p.Get(t) for p in inst_pv.GetAuthoredPrimvars()},
        }
        assert set(inst_arrays) == {"positions", "protoIndices", "ids", "scales", "velocities",
                                    "primvars:radius", "primvars:mass", "primvars:density"}
        assert {k: len(v) for k, v in inst_arrays.items()} == {k: n for k in inst_arrays}, t
        pts_arrays = {
            "points": pts.GetPointsAttr().Get(t),
            "widths": widths.Get(t),
            "ids": pts.GetIdsAttr().Get(t),
            "velocities": pts.GetVelocitiesAttr().Get(t),
            **{f"primvars:{p.GetPrimvarName()}": p.Get(t) for p in pts_pv.GetAuthoredPrimvars()},
        }
        assert set(pts_arrays) == {"points", "widths", "ids", "velocities",
                                   "primvars:radius", "primvars:mass", "primvars:density"}
        assert {k: len(v) for k, v in pts_arrays.items()} == {k: n for k in pts_arrays}, t
        # widths is twice the radius primvar; scales are the radius
        rad = np.asarray(pts_pv.GetPrimvar("radius").Get(t))
        np.testing.assert_array_equal(np.asarray(widths.Get(t)), 2 * rad)
        np.testing.assert_array_equal(np.asarray(inst_arrays["scales"]), np.repeat(rad[:, None], 3, axis=1))
        assert np.all(np.asarray(inst_arrays["protoIndices"]) == 0)
        # 2-D: z = 0, extent brackets every sphere
        pos = np.asarray(inst_arrays["positions"])
        assert np.all(pos[:, 2] == 0)
        lo, hi = np.asarray(inst.GetExtentAttr().Get(t))
        assert np.all(pos - rad[:, None] >= lo - 1e-6) and np.all(pos + rad[:, None] <= hi + 1e-6)


def test_layouts_agree_on_real_run(runs):
    """The two runs are the same simulation: the composed data agree at every frame."""
    a = Usd.Stage.Open(str(runs["single"][0]))
    b = Usd.Stage.Open(str(runs["clips"][0]))
    pa = UsdGeom.Points(a.GetPrimAtPath("/fluid/points")).GetPointsAttr()
    pb = UsdGeom.Points(b.GetPrimAtPath("/fluid/points")).GetPointsAttr()
    assert pa.GetTimeSamples() == pb.GetTimeSamples() == [0.0, 1.0, 2.0, 3.0]
    for t in pa.GetTimeSamples():
        np.testing.assert_array_equal(np.asarray(pa.Get(t)), np.asarray(pb.Get(t)))
    assert Sdf.Layer.FindOrOpen(str(runs["clips"][0])).GetPrimAtPath("/fluid").GetInfo("clips")
