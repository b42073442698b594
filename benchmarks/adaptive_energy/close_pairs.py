import sys, numpy as np
sys.path.insert(0, __import__("os").path.dirname(__file__))
from _common import dam_break_doc
from warp_asph import Simulation
from warp_asph.scene import parse_scene
dx, ratio, off = float(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
doc = dam_break_doc(dx, ratio, {"adaptivity.density_offset": off} if ratio > 1 else None)
sim = Simulation(parse_scene(doc), device="cpu")
worst = []
while sim.time < 0.37:
    sim.advance(0.02)
    p = sim.particles()
    x = p["position"].astype(np.float64); s = np.sqrt(p["mass"] / 1000.0)  # own spacing (2-D)
    close = 0; dmin = 9.0
    for a in range(0, len(x), 2000):
        d = np.sqrt(((x[a:a+2000, None, :] - x[None, :, :]) ** 2).sum(-1))
        np.fill_diagonal(d[:, a:a+2000], np.inf)
        pair = 0.5 * (s[a:a+2000, None] + s[None, :])
        rel = d / pair
        close += int((rel.min(1) < 0.3).sum()); dmin = min(dmin, float(rel.min()))
    worst.append((sim.time, close, dmin))
print(f"dx {dx} ratio {ratio} offset {off}: close pairs (< 0.3 mean spacing) max {max(w[1] for w in worst)}, smallest distance / spacing {min(w[2] for w in worst):.3f}")
print(" ".join(f"{t:.2f}:{c}/{d:.2f}" for t, c, d in worst))
