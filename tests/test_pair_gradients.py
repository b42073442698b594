"""The pressure sweeps from kept pair scalars m_j (dW/dr) / r (iisph.pressure_accel_packed /
pressure_update_packed, the default, with 16-byte gathered records) against the sweeps that evaluate the kernel gradient again
(iisph.pressure_accel / pressure_update):
the same linear system, summed in the same order, so the same pressure to float32 rounding.
Mixed sizes (an adaptive 2-D dam break at 1:100 and a 3-D one at 1:10) and walls."""

import numpy as np
import pytest

from conftest import DEVICE
from warp_asph import Simulation
from warp_asph.scene import parse_scene


def _scene(dim: int) -> dict:
    lo, hi = ([0.0] * dim, [0.8, 0.5] if dim == 2 else [0.5, 0.4, 0.15])
    col = [0.2, 0.4] if dim == 2 else [0.15, 0.3, 0.15]
    return {
        "simulation": {"dimension": dim, "domain_min": lo, "domain_max": hi},
        "fluid": {"spacing": 0.02 if dim == 2 else 0.025, "block": [{"min": [0.0] * dim, "max": col}]},
        "adaptivity": {"enabled": True, "ratio": 100.0 if dim == 2 else 10.0},
    }


def _run(monkeypatch, dim: int, flag: str):
    monkeypatch.setenv("WARP_ASPH_PAIR_GRAD", flag)
    sim = Simulation(parse_scene(_scene(dim)), device=DEVICE)
    assert sim.solver.pair_mode == int(flag)
    sim.advance(0.02)
    return sim.particles()


@pytest.mark.parametrize("mode", ["2"])
@pytest.mark.parametrize("dim", [2, 3])
def test_pair_gradient_sweeps_match_reevaluated_ones(monkeypatch, dim, mode):
    a = _run(monkeypatch, dim, "0")
    b = _run(monkeypatch, dim, mode)
    assert len(a["mass"]) == len(b["mass"]) and np.ptp(a["mass"]) > 0  # mixed sizes
    order_a, order_b = np.argsort(a["id"]), np.argsort(b["id"])
    pa, pb = a["pressure"][order_a].astype(np.float64), b["pressure"][order_b].astype(np.float64)
    scale = pa.max()
    assert scale > 100.0  # a real pressure field (Pa), not an empty one
    assert np.abs(pa - pb).max() < 1e-3 * scale
    xa, xb = a["position"][order_a], b["position"][order_b]
    assert np.abs(xa - xb).max() < 1e-5
