import sys; sys.path.insert(0, __import__("os").path.dirname(__file__))
import numpy as np, json
from scipy import ndimage
from _common import scene_dict
from warp_asph import Simulation
from warp_asph.scene import parse_scene
ratio = int(sys.argv[1])
sim = Simulation(parse_scene(scene_dict(2, 0.005, ratio)), device="cpu")
def phi_geo(x, m):
    c = 0.005
    nx, ny = int(1.6 / c), int(1.0 / c)
    occ = np.zeros((nx + 2, ny + 2), bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = True  # walls count as fluid (not a free surface)
    ix = np.clip((x[:, 0] / c).astype(int) + 1, 1, nx); iy = np.clip((x[:, 1] / c).astype(int) + 1, 1, ny)
    rad = np.sqrt(m / 1000.0) * 0.75
    kk = np.ceil(rad / c).astype(int)
    for k in np.unique(kk):
        s = kk == k
        for dx in range(-k, k + 1):
            for dy in range(-k, k + 1):
                if (dx * dx + dy * dy) * c * c <= (k * c) ** 2:
                    occ[np.clip(ix[s] + dx, 0, nx + 1), np.clip(iy[s] + dy, 0, ny + 1)] = True
    d = ndimage.distance_transform_edt(occ) * c
    return d[ix, iy]
x0 = sim.state.x.numpy()[:sim.state.n]; id0 = sim.state.id.numpy()[:sim.state.n]
deep = id0[(x0[:, 0] < 0.235) & (x0[:, 1] < 0.635)]
for k in range(10):
    sim.advance(0.03)
    s = sim.state; n = s.n; x = s.x.numpy()[:n]; ids = s.id.numpy()[:n]
    sp = s.phi.numpy()[:n]
    m = s.m.numpy()[:n]; ph = phi_geo(x, m)
    if ratio > 1:
        m = s.m.numpy()[:n]; sel = m > 0.5 * m.max()
    else:
        sel = np.isin(ids, deep)
    print(f"t {sim.time:.2f} deep/coarse particles: min geo-phi {ph[sel].min():.3f}  5th pct {np.percentile(ph[sel], 5):.3f}  count {sel.sum()} solver-phi min {sp[sel].min():.3f} 5th {np.percentile(sp[sel],5):.3f}", flush=True)
