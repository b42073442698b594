"""Shared by the adaptive-energy diagnostics (docs/validation.md, "Energy and the operations'
density jumps"): the suite's 2-D dam break with scene overrides, and its total energy."""
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: dam_break_scenes
import numpy as np  # noqa: E402

from dam_break_scenes import scene_dict  # noqa: E402

G = 9.81


def dam_break_doc(dx: float, ratio: int, overrides: dict | str | None = None) -> dict:
    """scene_dict(2, dx, ratio) with {"section.key": value} overrides (a dict or its JSON)."""
    if isinstance(overrides, str):
        overrides = json.loads(overrides)
    doc = scene_dict(2, dx, ratio)
    for k, v in (overrides or {}).items():
        section, key = k.split(".")
        doc.setdefault(section, {})[key] = v
    return doc


def energy(state) -> tuple[float, float]:
    """(kinetic, potential g sum m y) of a ParticleArrays, in float64 [J per m of depth]."""
    n = state.n
    m = state.m.numpy()[:n].astype(np.float64)
    v = state.v.numpy()[:n].astype(np.float64)
    x = state.x.numpy()[:n].astype(np.float64)
    return 0.5 * float(np.sum(m * np.sum(v * v, 1))), G * float(np.sum(m * x[:, 1]))
