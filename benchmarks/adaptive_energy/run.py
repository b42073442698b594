import sys, time, json
sys.path.insert(0, __import__("os").path.dirname(__file__))
import numpy as np
from _common import dam_break_doc
from warp_asph import Simulation
from warp_asph.scene import parse_scene
from warp_asph.validation import surge_front, front_errors
dx, ratio = float(sys.argv[1]), int(sys.argv[2])
doc = dam_break_doc(dx, ratio, sys.argv[3] if len(sys.argv) > 3 else None)
scene = parse_scene(doc)
sim = Simulation(scene, device="cpu")
a, g = 0.4, 9.81
t0 = time.time()
ts, fs = [0.0], [surge_front(sim.particles()["position"][:, 0], 2 * sim.particles()["radius"])]
def energy(p):
    m = p["mass"].astype(np.float64); v = p["velocity"].astype(np.float64)
    return 0.5 * np.sum(m * np.sum(v * v, 1)), g * np.sum(m * p["position"][:, 1])
E0 = sum(energy(sim.particles()))
t_end = 2.6 / np.sqrt(2 * g / a)
while sim.time < t_end - 1e-9:
    st = sim.advance(0.01)
    p = sim.particles()
    ts.append(sim.time); fs.append(surge_front(p["position"][:, 0], 2 * p["radius"]))
    ke, pe = energy(p)
    if len(ts) % 3 == 0:
        print(f"t {sim.time:.3f} n {len(p['mass'])} KE {ke:.3f} PE {pe - E0 + ke:.3f}=E-E0 loss {(E0 - ke - pe):.3f} front {fs[-1]:.3f} split {sum(s.splits for s in st)} merge {sum(s.merges for s in st)} its {np.mean([s.iterations for s in st]):.1f}", flush=True)
T, Zr, Zs, err = front_errors(ts, fs, a, g=g, shift=0.2)
print(f"dx {dx} ratio {ratio} wall {time.time()-t0:.0f}s steps {len(sim.history)}")
print(" ".join(f"{t:.2f}:{100*e:+.1f}" for t, e in zip(T, err)))
