import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("WARP_ASPH_QUIET", "1")


@pytest.fixture(scope="session", autouse=True)
def _warp():
    import warp as wp

    wp.config.log_level = 30  # warnings only: no banner, no per-module load lines
    wp.init()
    yield


@pytest.fixture(scope="session")
def root():
    return ROOT

#: device the physics tests run on: "cpu" in CI; WARP_ASPH_TEST_DEVICE=cuda:0 on a GPU machine
DEVICE = os.environ.get("WARP_ASPH_TEST_DEVICE", "cpu")


def fingerprint(sim) -> str:
    """A hash of every particle array of a simulation (the bitwise comparisons of two runs)."""
    import hashlib

    import numpy as np

    p = sim.particles()
    h = hashlib.sha1()
    for k in sorted(p):
        h.update(np.ascontiguousarray(p[k]).tobytes())
    return h.hexdigest()


def run_dam_break_front(scene, t_end_T=2.6, shift=0.2):
    """Run a 2-D dam break scene on DEVICE and return (front_errors(...), sim, mean particle count)."""
    from warp_asph.validation import run_dam_break_front as run

    return run(scene, DEVICE, t_end_T, shift)


@pytest.fixture(scope="session")
def example_front(root):
    """The shipped 2-D dam break at its default resolution (shared by the uniform and adaptive tests)."""
    import time

    from warp_asph import load_scene

    t0 = time.perf_counter()
    (T, Zr, Zs, err), sim, n = run_dam_break_front(load_scene(root / "examples" / "dam_break_2d.toml"))
    wall = time.perf_counter() - t0
    print("uniform front errors: " + ", ".join(f"T={t:.2f}: {100 * e:+.1f}%" for t, e in zip(T, err)))
    return T, err, n, wall


def equivalent_depth(position, mass, rest_density: float, area: float):
    """Volume-equivalent depth of each particle: the mass above it (half its own) over rho_0 and
    the tank's cross-section, d = M_above / (rho_0 A).  At rest p = g M_above / A exactly,
    whatever the packing."""
    import numpy as np

    m = np.asarray(mass, dtype=np.float64)
    order = np.argsort(-np.asarray(position)[:, 1])
    above = np.empty(len(m))
    above[order] = np.cumsum(m[order]) - 0.5 * m[order]
    return above / (rest_density * area)
