"""Density jump and 'released compression energy' Q = sum m p (rho - rho0)/rho0^2 created by each
adaptivity op type (split, merge, redistribute), raw density (no blending) and seen (blended)."""
import sys, json
sys.path.insert(0, __import__("os").path.dirname(__file__))
import numpy as np
from scipy.spatial import cKDTree
from _common import dam_break_doc, watch_operations
from warp_asph import Simulation
from warp_asph.scene import parse_scene
from warp_asph.kernels import w_np
dx, ratio = float(sys.argv[1]), int(sys.argv[2])
extra = json.loads(sys.argv[3]) if len(sys.argv) > 3 and sys.argv[3].startswith("{") else {}
doc = dam_break_doc(dx, ratio, extra)
scene = parse_scene(doc)
RHO0 = scene.fluid.rest_density
SIM = {}
def dens(st):
    n = st.n
    x = st.x.numpy()[:n, :2].astype(np.float64); h = st.h.numpy()[:n].astype(np.float64); m = st.m.numpy()[:n].astype(np.float64)
    SIM["solver"].walls(st)  # lambda into st.lam (scratch: the next density pass writes it again)
    lam = st.lam[:n]
    tree = cKDTree(x)
    pairs = tree.query_pairs(h.max(), output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    r = np.linalg.norm(x[i] - x[j], axis=1); hij = 0.5 * (h[i] + h[j])
    w = w_np(r, hij, 2)
    rho = m * w_np(np.zeros(n), h, 2) + RHO0 * lam.numpy().astype(np.float64)
    np.add.at(rho, i, m[j] * w); np.add.at(rho, j, m[i] * w)
    return rho
def seen(st, rho):
    n = st.n
    b = st.beta.numpy()[:n].astype(np.float64); ro = st.rho_o.numpy()[:n].astype(np.float64)
    return np.where(b > 0, (1 - b) * rho + b * ro, rho)
def Q(st, rho):
    n = st.n
    m = st.m.numpy()[:n].astype(np.float64); p = st.p.numpy()[:n].astype(np.float64)
    return np.sum(m * p * (rho - RHO0)) / RHO0**2, np.sum(m * (rho - RHO0)) / RHO0 / np.sum(m)
acc = {k: np.zeros(4) for k in ("split", "merge", "redist")}
big = {k: np.zeros(3) for k in ("split", "merge", "redist")}
det = {k: np.zeros(5) for k in ("split", "merge", "redist")}
def around(op, st, run):
    r0 = dens(st); q0r = Q(st, r0); q0s = Q(st, seen(st, r0))
    n0 = st.n; m0 = st.m.numpy()[:n0].copy(); p0 = st.p.numpy()[:n0].astype(np.float64)
    ns = st.n_split.numpy()[:n0].copy() if op == "split" else None
    res = run()
    r1 = dens(st); q1r = Q(st, r1); q1s = Q(st, seen(st, r1))
    acc[op] += [q1r[0] - q0r[0], q1s[0] - q0s[0], q1r[1] - q0r[1], q1s[1] - q0s[1]]
    n1 = st.n; m1 = st.m.numpy()[:n1].astype(np.float64); p1 = st.p.numpy()[:n1].astype(np.float64)
    if op == "split":
        part0 = ns >= 2
    else:
        part0 = m1[:n0] != m0
    part1 = np.ones(n1, bool); part1[:n0] = part0
    # energy proxy per group: participants (before: their own mass; after: incl. children), others
    e0 = m0 * p0 * (r0 - RHO0) / RHO0**2; e1 = m1 * p1 * (r1 - RHO0) / RHO0**2
    d = np.abs(r1[part1] - np.concatenate([r0[part0], np.repeat(r0[ns >= 2], ns[ns >= 2] - 1)]) if op == "split" else r1[:n0][part0] - r0[part0]) / RHO0 if op != "merge" else np.abs(r1[:n0][part0 & (m1[:n0] > 0)] - r0[part0 & (m1[:n0] > 0)]) / RHO0
    if d.size:
        big[op] += [d.size, np.sum(d > 0.1), np.sum(d > 0.3)]
    det[op] += [e1[part1].sum() - e0[part0].sum(), e1[:n0][~part0].sum() - e0[~part0].sum(),
                (m1[part1] * (r1[part1] - RHO0)).sum() / RHO0 - (m0[part0] * (r0[part0] - RHO0)).sum() / RHO0,
                (m1[:n0][~part0] * (r1[:n0][~part0] - r0[~part0])).sum() / RHO0, part0.sum()]
    return res
watch_operations(around)
sim = Simulation(scene, device="cpu")
SIM["solver"] = sim.solver
st = sim.state; sim.solver.neighbours(st); sim.solver.density(st)
rr = dens(st); print("check dens vs solver:", np.abs(rr - st.rho.numpy()[:st.n]).max(), rr.mean())
g = 9.81
import os
t_end = float(os.environ.get("T_END", 2.6 / np.sqrt(2 * g / 0.4)))
while sim.time < t_end - 1e-9:
    sim.advance(0.03)
    print(f"t {sim.time:.2f} " + " | ".join(f"{k}: Qraw {v[0]:+.2f} J Qseen {v[1]:+.2f} J  drho_raw {1e3*v[2]:+.3f} e-3 seen {1e3*v[3]:+.3f}e-3" for k, v in acc.items()), flush=True)
    print("   participants with |jump| > 10 % / > 30 %: " + " | ".join(f"{k}: {v[1]:.0f} / {v[2]:.0f} of {v[0]:.0f}" for k, v in big.items()), flush=True)
    print("   detail: " + " | ".join(f"{k}: Q part {v[0]:+.2f} others {v[1]:+.2f}  dM(rho err) part {v[2]:+.4f} others {v[3]:+.4f} kg  n {v[4]:.0f}" for k, v in det.items()), flush=True)
