"""The dam-break scenes of the benchmarks, as scene dicts (numpy only: no Warp import, so that
benchmarks/splishsplash_compare.py can build SPlisHSPlasH's scene where Warp is missing)."""

from __future__ import annotations

import json
import os

import numpy as np

#: the 3-D column and tank (as benchmarks/step_time.py and examples/dam_break_3d_adaptive.toml)
COLUMN_3D = ([0.0, 0.0, 0.0], [0.4, 0.8, 0.6])
TANK_3D = ([0.0, 0.0, 0.0], [1.6, 1.0, 0.6])
COLUMN_2D = ([0.0, 0.0], [0.4, 0.8])
TANK_2D = ([0.0, 0.0], [1.6, 1.0])
TOLERANCE = 0.001


def spacing_for(n_target: int, dim: int = 3) -> float:
    lo, hi = COLUMN_3D if dim == 3 else COLUMN_2D
    return float((np.prod(np.subtract(hi, lo)) / n_target) ** (1.0 / dim))



def scene_dict(dim: int, spacing: float, ratio: float | None = None, cfl: float | None = None, gravity_cfl: float | None = None) -> dict:
    col, tank = (COLUMN_3D, TANK_3D) if dim == 3 else (COLUMN_2D, TANK_2D)
    doc = {
        "simulation": {"dimension": dim, "domain_min": tank[0], "domain_max": tank[1], "max_particles": 100_000_000},
        "fluid": {"spacing": float(spacing), "viscosity": 0.01, "block": [{"min": col[0], "max": col[1]}]},
        # gravity_cfl (default: 0.07 in 3-D, off in 2-D): the fine 3-D columns (500 k particles
        # and more) explode without it (docs/validation.md, "Time step at fine spacings"); the
        # 2-D runs hold without it, and with it the 2-D adaptive fronts were 7-11 % off
        # against 5-6 % (CPU quick suite, session 5)
        "solver": {"tolerance": TOLERANCE, "gravity_cfl": (0.07 if dim == 3 else 0.0) if gravity_cfl is None else gravity_cfl},
    }
    # the column (80 to 640 particles tall) starts from its hydrostatic pressure, the default
    # (scene.FluidConfig.initial_pressure): from zero pressure the first 5 ms steps of columns
    # 320 tall exploded (the GPU suite's 2-D runs at 2.5 mm, session 7; docs/validation.md)
    if cfl is not None:
        doc["solver"]["cfl"] = cfl
    # WARP_ASPH_BENCH_SOLVER='{"chebyshev": 0.95}': [solver] keys for every benchmark scene (the A/B
    # runs of benchmarks/device_large.sh; a bad key fails the scene's validation, exit 2)
    extra = os.environ.get("WARP_ASPH_BENCH_SOLVER")
    if extra:
        doc["solver"].update(json.loads(extra))
    if ratio is not None and ratio > 1:
        doc["adaptivity"] = {"enabled": True, "ratio": float(ratio)}
    return doc
