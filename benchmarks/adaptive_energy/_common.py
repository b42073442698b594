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


def totals(state) -> np.ndarray:
    """(kinetic, potential g sum m y, mass, x momentum) of a ParticleArrays, float64 (per m of depth)."""
    n = state.n
    m = state.m.numpy()[:n].astype(np.float64)
    v = state.v.numpy()[:n].astype(np.float64)
    x = state.x.numpy()[:n].astype(np.float64)
    return np.array([0.5 * np.sum(m * np.sum(v * v, 1)), G * np.sum(m * x[:, 1]), np.sum(m), np.sum(m * v[:, 0])])


def energy(state) -> tuple[float, float]:
    """(kinetic, potential g sum m y) of a ParticleArrays, in float64 [J per m of depth]."""
    t = totals(state)
    return float(t[0]), float(t[1])


def watch_operations(around) -> None:
    """Route every split, merge and redistribution launch of the adaptivity stage through
    around(op, state, run): op is "split", "merge" or "redist", run() launches it (a split then
    reads the new particle count) and returns the launch's result."""
    import warp as wp
    from warp_asph.adaptivity import controller

    cur = {}

    def launch(kernel, *a, **k):
        name = getattr(kernel, "key", "")
        st = cur.get("state")
        if st is None or name not in ("split_kernel", "merge_redistribute_kernel"):
            return wp.launch(kernel, *a, **k)
        op = "split" if name == "split_kernel" else ("merge" if k["inputs"][5] == 0 else "redist")

        def run():
            r = wp.launch(kernel, *a, **k)
            if op == "split":
                st.sync_count()
            return r

        return around(op, st, run)

    controller.wp = type("W", (), {"__getattr__": lambda s, n: launch if n == "launch" else getattr(wp, n)})()
    orig = controller.Adaptivity.distribute

    def distribute(self, solver, state):
        cur["state"] = state
        try:
            return orig(self, solver, state)
        finally:
            cur["state"] = None

    controller.Adaptivity.distribute = distribute
