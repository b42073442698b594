"""Momentum and KE that the SPEC 5 velocity blending changes in integrate_kernel (against the
unblended v_adv + dt a_p), summed over the run; and sum m dt a_p (the fluid's pressure impulse)."""
import sys, json
sys.path.insert(0, __import__("os").path.dirname(__file__))
import numpy as np
import warp as wp
from _common import dam_break_doc
from warp_asph import Simulation
from warp_asph.scene import parse_scene
from warp_asph import solver as sm
dx, ratio = float(sys.argv[1]), int(sys.argv[2])
doc = dam_break_doc(dx, ratio, sys.argv[3] if len(sys.argv) > 3 else None)
acc = np.zeros(5)
orig = wp.launch
def launch(kernel, *a, **k):
    if getattr(kernel, "key", "") == "integrate_kernel":
        v_adv, a_p, dt, v_o = k["inputs"]; beta = k["outputs"][0]
        n = k["dim"]; st = SIM["s"].state
        m = st.m.numpy()[:n].astype(np.float64)
        vn = v_adv.numpy()[:n].astype(np.float64) + float(dt.numpy()[0]) * a_p.numpy()[:n].astype(np.float64)
        b = beta.numpy()[:n].astype(np.float64)[:, None]
        vb = np.where(b > 0, (1 - b) * vn + b * v_o.numpy()[:n].astype(np.float64), vn)
        dp = (m[:, None] * (vb - vn)).sum(0)
        acc[0] += dp[0]; acc[1] += dp[1]
        acc[2] += 0.5 * np.sum(m * ((vb * vb).sum(1) - (vn * vn).sum(1)))
        acc[3] += np.abs(m[:, None] * (vb - vn)).sum()
        acc[4] += np.abs(m[:, None] * float(dt.numpy()[0]) * a_p.numpy()[:n]).sum()
    return orig(kernel, *a, **k)
sm.wp = type("W", (), {"__getattr__": lambda s, n: launch if n == "launch" else getattr(wp, n)})()
SIM = {}
SIM["s"] = sim = Simulation(parse_scene(doc), device="cpu")
sim.advance(0.37)
print(f"blending: net momentum change ({acc[0]:+.3f}, {acc[1]:+.3f}) kg m/s (per m), sum |m dv| {acc[3]:.2f}, KE change {acc[2]:+.2f} J; sum |m dt a_p| {acc[4]:.1f}")
