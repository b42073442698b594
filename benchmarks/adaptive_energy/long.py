"""Long dam break (past the wall impact): particle count, operations, energy, offset statistics."""
import sys, json, time
sys.path.insert(0, __import__("os").path.dirname(__file__))
import numpy as np
from _common import dam_break_doc, energy
from warp_asph import Simulation
from warp_asph.scene import parse_scene
dx, ratio, t_end = float(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
extra = json.loads(sys.argv[4]) if len(sys.argv) > 4 else {}
from warp_asph.adaptivity import controller
if "bias_max" in extra:
    controller.BIAS_MAX = float(extra.pop("bias_max"))
doc = dam_break_doc(dx, ratio, extra)
sim = Simulation(parse_scene(doc), device="cpu")
g = 9.81
def E(s):
    return sum(energy(s))
E0 = E(sim.state); t0 = time.time()
while sim.time < t_end - 1e-9:
    st = sim.advance(0.05)
    s = sim.state; n = s.n
    rb = s.rho_bias.numpy()[:n]; m = s.m.numpy()[:n]
    print(f"t {sim.time:.2f} n {n} split {sum(a.splits for a in st)} merge {sum(a.merges for a in st)} redist {sum(a.redistributions for a in st)} dE {E(s)-E0:+.1f} "
          f"bias |.|max {np.abs(rb).max():.1f} mass-wtd mean {np.sum(m*rb)/np.sum(m):+.2f} avg_err {np.mean([a.avg_density_error for a in st]):.2e} its {np.mean([a.iterations for a in st]):.1f} wall {time.time()-t0:.0f}s", flush=True)
