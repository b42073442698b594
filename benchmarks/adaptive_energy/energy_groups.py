import sys, json
sys.path.insert(0, __import__("os").path.dirname(__file__))
import numpy as np
from _common import dam_break_doc
from warp_asph import Simulation
from warp_asph.scene import parse_scene
from warp_asph.adaptivity import controller
from warp_asph import solver as solver_mod
dx, ratio = float(sys.argv[1]), int(sys.argv[2])
doc = dam_break_doc(dx, ratio, sys.argv[3] if len(sys.argv) > 3 else None)
scene = parse_scene(doc)
g = 9.81
snap = {}
acc = np.zeros(4)
bins = np.zeros((2, 4))  # dE of beta>0 particles, beta=0 particles, wall-near?, count steps
def grab(st):
    n = st.n
    return st.m.numpy()[:n].astype(np.float64), st.v.numpy()[:n].astype(np.float64), st.x.numpy()[:n].astype(np.float64), st.beta.numpy()[:n].copy(), st.m.numpy()[:n] / np.maximum(st.m.numpy()[:n].max(), 1e-30)
orig_step = solver_mod.Solver.step
def step(self, state, dt_limit=float("inf")):
    snap["s"] = grab(state)
    return orig_step(self, state, dt_limit)
solver_mod.Solver.step = step
orig_apply = controller.Adaptivity.apply
def apply(self, solver, state):
    m, v0, x0, b0, _ = snap["s"]
    _, v1, x1, _, _ = grab(state)
    dE = 0.5 * m * (np.sum(v1 * v1, 1) - np.sum(v0 * v0, 1)) + m * g * (x1[:, 1] - x0[:, 1])
    hot = b0 > 0
    acc[0] += dE[hot].sum(); acc[1] += dE[~hot].sum(); acc[3] += 1
    acc[2] += hot.sum()
    mr = m / m.min()
    cb = np.digitize(mr, [2, 10, 50])
    if hot.any():
        d2 = ((x0[:, None, :2] - x0[None, hot, :2]) ** 2).sum(-1).min(1)
        near = d2 < (3 * 0.005 * np.sqrt(mr)) ** 2
    else:
        near = np.zeros(len(m), bool)
    for c in range(4):
        bins[0, c] += dE[(~hot) & near & (cb == c)].sum()
        bins[1, c] += dE[(~hot) & (~near) & (cb == c)].sum()
    return orig_apply(self, solver, state)
controller.Adaptivity.apply = apply
sim = Simulation(scene, device="cpu")
t_end = 2.6 / np.sqrt(2 * g / 0.4)
while sim.time < t_end - 1e-9:
    sim.advance(0.03)
    print(f"t {sim.time:.2f} solver dE: beta>0 {acc[0]:+.2f} J   beta=0 {acc[1]:+.2f} J  mean hot {acc[2]/max(acc[3],1):.0f} | near hot by size <2,2-10,10-50,>50: {np.round(bins[0],1)} far: {np.round(bins[1],1)}", flush=True)
