"""How much does a particle's surface distance phi jump from one step to the next? (session 10)

    python benchmarks/phi_noise.py SPACING CFL RATIO      # e.g. 0.01 0.2 100

The stability map's geyser (benchmarks/stability_map.py, default variant) is stepped to t = 0.3 s,
then 30 more steps are followed particle by particle (by id): |dphi| per step in finest spacings,
|dphi| / |dx| (how much faster phi changes than the particle moves), and the share of particles
that change class (SPEC 3) per step.  A benchmark script, not a test.
"""

import sys, math, numpy as np, warp as wp
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
wp.config.log_level = 30; wp.init()
import stability_map as sm
from warp_asph import Simulation
from warp_asph.scene import parse_scene
sp, cfl, ratio = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
sim = Simulation(parse_scene(sm.scene_doc(sp, cfl, ratio, "default")), device="cpu")
def snap():
    s = sim.state
    return {k: s.numpy(k).copy() for k in ("id", "phi", "x", "m", "m_opt", "cls")}
while sim.time < 0.3:
    t_target = (math.floor(sim.time / 0.02 + 1e-6) + 1) * 0.02
    sim.step(dt_limit=t_target - sim.time)
prev = snap(); ratios = []; dphis = []; flips = 0; tot = 0; ops = 0
for k in range(30):
    st = sim.step(dt_limit=0.02); ops += st.splits + st.merges
    cur = snap()
    ip = {int(i): n for n, i in enumerate(prev["id"])}
    for n, i in enumerate(cur["id"]):
        j = ip.get(int(i))
        if j is None: continue
        dphi = abs(float(cur["phi"][n]) - float(prev["phi"][j]))
        dx = float(np.linalg.norm(cur["x"][n] - prev["x"][j]))
        dphis.append(dphi / sp); ratios.append(dphi / max(dx, 1e-3 * sp))
        tot += 1; flips += int(cur["cls"][n] != prev["cls"][j])
    prev = cur
d = np.array(dphis); r = np.array(ratios)
print(f"spacing {sp} cfl {cfl} ratio {ratio}: 30 steps from t=0.3, {ops} ops; per step |dphi|/spacing p50 {np.percentile(d,50):.3f} p99 {np.percentile(d,99):.2f} max {d.max():.2f}; |dphi|/|dx| p50 {np.percentile(r,50):.2f} p99 {np.percentile(r,99):.1f}; class changes per particle-step {flips/tot:.3f}")
