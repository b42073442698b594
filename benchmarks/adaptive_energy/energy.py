import sys
sys.path.insert(0, __import__("os").path.dirname(__file__))
import numpy as np
from _common import G, dam_break_doc, totals, watch_operations
from warp_asph import Simulation
from warp_asph.scene import parse_scene
from warp_asph.adaptivity import controller
dx, ratio = float(sys.argv[1]), int(sys.argv[2])
doc = dam_break_doc(dx, ratio, sys.argv[3] if len(sys.argv) > 3 else None)
scene = parse_scene(doc)
g = G
E = totals
acc = {"split": np.zeros(4), "mergeredist": np.zeros(4), "total_adapt": np.zeros(4)}
def around(op, st, run):
    e0 = E(st)
    r = run()
    acc["split" if op == "split" else "mergeredist"] += E(st) - e0
    return r
watch_operations(around)
orig_dist = controller.Adaptivity.distribute
def dist(self, solver, state):
    e0 = E(state)
    r = orig_dist(self, solver, state)
    acc["total_adapt"] += E(state) - e0
    return r
controller.Adaptivity.distribute = dist
if "frozen" in sys.argv[4:]:
    controller.Adaptivity.apply = lambda self, solver, state: controller.AdaptivityCounters()
sim = Simulation(scene, device="cpu")
E0 = E(sim.state)
t_end = 2.6 / np.sqrt(2 * g / 0.4)
while sim.time < t_end - 1e-9:
    sim.advance(0.03)
    e = E(sim.state)
    print(f"t {sim.time:.2f} dE {e[0]+e[1]-E0[0]-E0[1]:+.2f} | adapt dKE {acc['total_adapt'][0]:+.2f} dPE {acc['total_adapt'][1]:+.2f} dM {acc['total_adapt'][2]:+.2e} | split dKE {acc['split'][0]:+.2f} dPE {acc['split'][1]:+.2f} | mr dKE {acc['mergeredist'][0]:+.2f} dPE {acc['mergeredist'][1]:+.2f}", flush=True)
