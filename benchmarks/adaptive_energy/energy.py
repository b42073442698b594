import sys, time, json
sys.path.insert(0, __import__("os").path.dirname(__file__))
import numpy as np
from _common import dam_break_doc
from warp_asph import Simulation
from warp_asph.scene import parse_scene
from warp_asph.adaptivity import controller, operations as ops
import warp as wp
dx, ratio = float(sys.argv[1]), int(sys.argv[2])
doc = dam_break_doc(dx, ratio, sys.argv[3] if len(sys.argv) > 3 else None)
scene = parse_scene(doc)
g = 9.81
def E(state):
    n = state.n
    m = state.m.numpy()[:n].astype(np.float64); v = state.v.numpy()[:n].astype(np.float64); x = state.x.numpy()[:n].astype(np.float64)
    return np.array([0.5 * np.sum(m * np.sum(v * v, 1)), g * np.sum(m * x[:, 1]), np.sum(m), np.sum(m[:, None] * v, 0)[0]])
acc = {"split": np.zeros(4), "mergeredist": np.zeros(4), "total_adapt": np.zeros(4)}
orig_launch = wp.launch
cur = {}
def launch(kernel, *a, **k):
    name = getattr(kernel, "key", "")
    st = cur.get("state")
    if st is not None and name in ("split_kernel", "merge_redistribute_kernel"):
        e0 = E(st)
        r = orig_launch(kernel, *a, **k)
        if name == "split_kernel":
            st.sync_count()
        e1 = E(st)
        acc["split" if name == "split_kernel" else "mergeredist"] += e1 - e0
        return r
    return orig_launch(kernel, *a, **k)
ops_wp = controller.wp
class P: pass
controller.wp = type("W", (), {"__getattr__": lambda s, n: launch if n == "launch" else getattr(wp, n)})()
orig_dist = controller.Adaptivity.distribute
def dist(self, solver, state):
    cur["state"] = state
    e0 = E(state)
    r = orig_dist(self, solver, state)
    acc["total_adapt"] += E(state) - e0
    cur["state"] = None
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
