"""The pressure sweeps' unrolled gathers (iisph.GATHER_UNROLL) sum the same terms in the same order
as the plain loop, so every unroll factor gives the same trajectory to the bit.

GATHER_UNROLL is a Warp constant, fixed when iisph is imported, so the other factors run in
a subprocess (WARP_ASPH_GATHER_UNROLL=1), which compiles its own iisph module once per machine.
The scenes are small falling columns in 2-D (about 20 neighbours) and 3-D (about 45), so both
loops of the unrolled code run: two entries at a time, and the tail."""

import os
import subprocess
import sys

from conftest import DEVICE, ROOT

SCRIPT = r"""
import hashlib, sys
from warp_asph import Simulation
from warp_asph.scene import parse_scene

def fingerprint(dim, device):
    lo, hi = [0.0] * dim, [0.3] * dim
    block_hi = [0.16] * dim
    scene = parse_scene({
        "simulation": {"dimension": dim, "domain_min": lo, "domain_max": hi, "gravity": [0.0] * (dim - 1) + [-9.81]},
        "fluid": {"spacing": 0.02, "block": [{"min": lo, "max": block_hi}]},
    })
    sim = Simulation(scene, device=device)
    steps = sim.advance(0.04)
    p = sim.particles()
    digest = hashlib.sha256(p["position"].tobytes() + p["velocity"].tobytes() + p["pressure"].tobytes()).hexdigest()[:16]
    return f"{dim}:{digest}:{sum(s.iterations for s in steps)}"

print(" ".join(fingerprint(d, sys.argv[1]) for d in (2, 3)))
"""


def _run(unroll: str | None) -> str:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""), WARP_ASPH_QUIET="1")
    if unroll is None:
        env.pop("WARP_ASPH_GATHER_UNROLL", None)
    else:
        env["WARP_ASPH_GATHER_UNROLL"] = unroll
    out = subprocess.run([sys.executable, "-c", SCRIPT, DEVICE], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip().splitlines()[-1]


def test_the_unrolled_sweeps_give_the_plain_loops_trajectory():
    from warp_asph import iisph

    assert iisph.GATHER_UNROLL == 2  # the default the other factors are compared against
    default = _run(None)
    # the trajectories did run their solves (not an empty comparison)
    assert all(int(f.split(":")[2]) > 20 for f in default.split()), default
    got = _run("1")
    assert got == default, f"GATHER_UNROLL=1: {got} against {default}"
