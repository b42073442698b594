"""Energy budget of a tank that should come to rest (diagnostic script, not a test).

    python benchmarks/tank_energy_budget.py --dim 2 --viscosity 0.01            # the 2-D test tank, XSPH 0.01
    python benchmarks/tank_energy_budget.py --dim 3 --viscosity 0.01 --t-end 1
    python benchmarks/tank_energy_budget.py --dim 2 --viscosity 0.01 --solver dt_max=0.001

The tanks are tests/test_hydrostatic.py's (2-D: 0.4 x 0.3 m of water at 0.02 m; 3-D: 0.24 x 0.16
x 0.24 m at 0.02 m).  Every step splits the change of the total energy E = KE + PE (gravity)
into the work of each acceleration of the step on the velocity the step ends with, which is the
velocity that moves the particles (x += dt v_new):

    W_k = sum_i m_i v_new,i . a_k,i dt,   gravity's W = -dPE exactly,
    dKE + dPE = sum_(k != gravity) W_k - 1/2 sum_i m_i |v_new,i - v_old,i|^2

(the last term: v . dv = d(v^2/2) + |dv|^2 / 2, the symplectic Euler kick's own loss).  The
accelerations: the pressure's fluid pairs (SPEC 8's sum over j), its wall term -WALL_PRESSURE P_i gw_i
(SPEC 6, the mirrored pressure, 2; iisph.py), the explicit wall support a_wall = -lambda_i g, XSPH
with the pairing term, and the geometric wall clamp (boundary.enforce_walls).  A conservative
scheme at rest has the pressure terms' sum near zero; docs/validation.md ("The tank's energy
budget", session 25) has what it shows.  Reads every array to the host each step: CPU-sized tanks.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

G = 9.81


def tank(dim: int, viscosity: float) -> dict:
    """The scene document of tests/test_hydrostatic.py's tank (kept in step by hand: two boxes)."""
    if dim == 2:
        return {
            "simulation": {"dimension": 2, "domain_min": [0, 0], "domain_max": [0.4, 0.45], "gravity": [0, -G]},
            "fluid": {"spacing": 0.02, "viscosity": viscosity, "block": [{"min": [0, 0], "max": [0.4, 0.3]}]},
        }
    return {
        "simulation": {"dimension": 3, "domain_min": [0, 0, 0], "domain_max": [0.24, 0.24, 0.24], "gravity": [0, -G, 0]},
        "fluid": {"spacing": 0.02, "viscosity": viscosity, "block": [{"min": [0, 0, 0], "max": [0.24, 0.16, 0.24]}]},
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dim", type=int, choices=(2, 3), default=2)
    ap.add_argument("--viscosity", type=float, default=0.01, help="[fluid] viscosity (XSPH eps)")
    ap.add_argument("--t-end", type=float, default=2.0, help="simulated seconds")
    ap.add_argument("--every", type=float, default=0.25, help="print the running budget every this many seconds")
    ap.add_argument("--solver", nargs="*", default=[], metavar="KEY=VALUE", help="[solver] keys (numbers)")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", help="write the final budget here")
    args = ap.parse_args(argv)

    from warp_asph import Simulation
    from warp_asph.iisph import WALL_PRESSURE
    from warp_asph.scene import parse_scene

    doc = tank(args.dim, args.viscosity)
    doc["solver"] = {}
    for kv in args.solver:
        k, v = kv.split("=")
        doc["solver"][k] = float(v)
    sim = Simulation(parse_scene(doc), device=args.device)
    st = sim.state
    up = 1  # gravity along -y

    def host(a):
        return a.numpy()[: st.n].astype(np.float64)

    def energy():
        m, x, v = host(st.m), host(st.x), host(st.v)
        return float((0.5 * m * (v * v).sum(1)).sum()), float((m * G * x[:, up]).sum())

    names = ["pressure_fluid", "pressure_wall", "wall_support", "xsph_pairing", "kick_loss"]
    w = {k: 0.0 for k in names}
    g = np.zeros(3)
    g[up] = -G
    ke0, pe0 = energy()
    t_next = args.every
    sweeps = []
    while sim.time < args.t_end - 1e-9:
        v0 = host(st.v)
        s = sim.step()
        dt = s.dt
        sweeps.append(s.iterations)
        m, va, ap_, gw, P, v1, lam = (host(a) for a in (st.m, st.v_adv, st.a_p, st.gw, st.pw, st.v, st.lam))
        a_wall_p = -float(WALL_PRESSURE) * P[:, None] * gw  # SPEC 6's mirrored pressure, as iisph.pressure_accel
        support = -lam[:, None] * g[None, :]  # iisph.advect_kernel's a_wall
        other = (va - v0) / dt - g[None, :] - support  # XSPH and the pairing term

        def work(a):
            return float((m * (v1 * a).sum(1)).sum() * dt)

        w["pressure_fluid"] += work(ap_ - a_wall_p)
        w["pressure_wall"] += work(a_wall_p)
        w["wall_support"] += work(support)
        w["xsph_pairing"] += work(other)
        # the clamp removes normal velocity: v_new . (v_new - v_pressure) = 0 for the removed part,
        # so its loss shows in the kick term
        w["kick_loss"] -= float(0.5 * (m * ((v1 - v0) ** 2).sum(1)).sum())
        if sim.time >= t_next - 1e-9:
            ke, pe = energy()
            print(f"t {sim.time:.2f} s  dE {ke - ke0 + pe - pe0:+.4f} J (KE {ke:.4f}, dPE {pe - pe0:+.4f})  sum of terms {sum(w.values()):+.4f} | "
                  + "  ".join(f"{k} {w[k]:+.3f}" for k in names), flush=True)
            t_next += args.every
    ke, pe = energy()
    out = {"dim": args.dim, "viscosity": args.viscosity, "solver": doc["solver"], "t_end": sim.time, "dE": ke - ke0 + pe - pe0,
           "KE": ke, "dPE": pe - pe0, "work": w, "sweeps_per_step": float(np.mean(sweeps))}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
