"""Stability map of issue 4 (benchmark script, not a test): where does the solver hold?

    python benchmarks/stability_map.py --device cpu --jobs 2 --starts 3   # the committed map (spacing 0.01 m), ~15 min on 2 cores
    python benchmarks/stability_map.py --plot-only A.json B.json C.json --out M.json   # runs of single starts merged as one map
    python benchmarks/stability_map.py --device cuda:0 --spacing 0.0025 --out docs/stability_map_gpu.json --png docs/stability_map_gpu.png
    python benchmarks/stability_map.py --plot-only docs/stability_map.json   # redraw the PNG

Scene, a "geyser": a 2-D pool (1.0 m wide, 0.4 m deep) whose central column
(0.2 m wide, floor to surface) starts upward at 3 m/s, run for
``--t-end`` (0.7 s) of simulated time: the column erupts through the surface,
rises about 0.45 m and falls back into the pool.  Chosen over the dam break and
over a block dropped into the pool because adaptivity has to work hard in it.
With the default phi_max a particle's mass grows by about 0.2 m_fine per finest
spacing of depth, so only particles brought up from deep below exceed twice
their optimal mass at the surface and split (SPEC 3, class L).  Measured at the
CPU spacing (0.02 m), ratio 100, CFL 0.4: the 2-D dam break split 1 particle
in T = 2.6 (at 0.01 m), a 0.2 m block dropped from 0.4 m into the pool 1 (its
crater is too shallow), two 0.4 m blocks colliding at 6 m/s none; the geyser
67 in 0.7 s (and 19 merges as the jet falls back): splits from the depth are
what split patterns and blending are for.  It is also violent: an impulsive
start (the first pressure solve removes the jet's divergence at its edges)
and speeds of 3 m/s at the finest particles, where the CFL condition binds.
(The column reaches the surface on purpose: a block wholly inside the pool gets
phi = phi_far from adaptivity/sampling.FluidGeometry, all its faces being
covered, and is seeded at the base mass.)

Sweep: CFL factor x adaptivity ratio (1 = uniform particles), and for the
adaptive cells the variants ``default``, ``no_blending`` ([adaptivity]
blending = false) and ``naive_patterns`` (split_patterns = "naive"), and for
every cell ``relaxed`` ([solver] density_relaxation = 0.3, the setting for
settling scenes: does it survive a violent one?) and ``wall_relaxed`` ([solver]
wall_density_relaxation = 0.5, the cheaper setting for pools: the wall layer only).
``--variants`` also takes ``offset_off``, ``offset_off_no_blending`` and ``offset_off_naive``
([adaptivity] density_offset = 0, alone and with the two switches; not in the committed map:
docs/performance.md, session 16).

The time step is the CFL condition's alone: dt = CFL h_min / max(|v|_max, v_floor)
with the velocity floor at the pool's gravity-wave speed sqrt(g H) = 1.98 m/s
and dt_max (0.1 s) out of the way.  With the solver's defaults (floor 0.1 m/s,
dt_max 0.005 s) dt_max would set the step of every CFL factor above about 0.5
at the CPU resolution, and a floor of 0.1 m/s with no dt_max lets a resting
pool take steps of CFL x 0.25 s (it fails at once, whatever the CFL factor).
With this floor CFL 0.4 gives the default's 5 ms at spacing 0.02 m (the CPU map's spacing until
session 10; now 0.01 m, where blending off first shows in the per-step largest density error).

Each cell is classified per step:

- ``NaN``: a non-finite density error, position or velocity;
- ``escape``: a particle outside the domain (by more than one spacing) or faster
  than 10 x the jet's speed;
- ``density``: average density error above 10 x the tolerance for 5 consecutive
  steps, or maximum density error above 100 % for 3 consecutive steps;
- ``not converged``: the pressure solve at max_iterations for 20 consecutive steps;
- ``dt collapse``: more than ``--max-steps`` steps (the CFL time step fell to a
  small fraction of its expected value);
- ``error``: an exception (e.g. the adaptivity stage's capacity check);
- ``held``: none of these up to t_end.

``--starts K`` runs every cell K times, start k with the fluid jittered by k x ``--jitter-step``
(0.01) spacings ([fluid] jitter, seeded): a perturbation of 1 % of a spacing is far below anything
a scene specifies, so a cell that holds for one start and fails for another is a matter of chance
there, not a boundary (session 15: of the 84 cells at CFL >= 0.8, 20 changed their outcome between
jitter 0 and 0.01 on the same code).  The map then marks each cell held (every start), failed (no
start; the first reason shown) or "held in some starts".

The recorded time of failure is the simulated time of the first step of the
triggering streak.  With the default phi_max (adaptivity/controller.py: a gentle
size gradient) the mass ratio a scene reaches is capped by its depth in finest
spacings, not by ``ratio``: each cell records the mass ratio reached
(max m / min m), shown in the map.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

DOMAIN = ([0.0, 0.0], [1.0, 1.2])
POOL = ([0.0, 0.0], [1.0, 0.4])
JET = ([0.4, 0.0], [0.6, 0.4])
JET_SPEED = 3.0
G = 9.81
TOLERANCE = 0.001
MAX_ITERATIONS = 100
#: the CFL condition's velocity floor: the pool's gravity-wave speed sqrt(g H) (module docstring)
VELOCITY_FLOOR = math.sqrt(G * (POOL[1][1] - POOL[0][1]))
DT_MAX = 0.1

#: scene overrides per variant, by table; variants with solver overrides also run uniform (ratio 1)
VARIANTS = {
    "default": {},
    "no_blending": {"adaptivity": {"blending": False}},
    "naive_patterns": {"adaptivity": {"split_patterns": "naive"}},
    "relaxed": {"solver": {"density_relaxation": 0.3}},
    "wall_relaxed": {"solver": {"wall_density_relaxation": 0.5}},
    # the operations' density offset off ([adaptivity] density_offset = 0; session 16): the offset
    # takes a split's or merge's density jump out of the pressure solve, which is what blending
    # and the optimised patterns were for; without it, do they still make the difference?
    # Chebyshev-accelerated sweeps ([solver] chebyshev = 0.9; session 20, 0.95 in session 19): the same stop
    # criterion in fewer sweeps; does the acceleration hold in a violent scene?
    "chebyshev": {"solver": {"chebyshev": 0.9}},
    "offset_off": {"adaptivity": {"density_offset": 0.0}},
    "offset_off_no_blending": {"adaptivity": {"density_offset": 0.0, "blending": False}},
    "offset_off_naive": {"adaptivity": {"density_offset": 0.0, "split_patterns": "naive"}},
}
#: the committed map's variants (--variants picks others)
DEFAULT_VARIANTS = ["default", "no_blending", "naive_patterns", "relaxed", "wall_relaxed"]
REASONS = ("held", "NaN", "escape", "density", "not converged", "dt collapse", "error", "timeout")


def scene_doc(spacing: float, cfl: float, ratio: float, variant: str, phi_max: float | None = None, jitter: float = 0.0) -> dict:
    doc = {
        "simulation": {"dimension": 2, "domain_min": DOMAIN[0], "domain_max": DOMAIN[1], "gravity": [0.0, -G]},
        "fluid": {
            "spacing": spacing,
            "viscosity": 0.01,
            # the jet first: where shapes overlap, the first one listed gives the velocity
            "block": [{"min": JET[0], "max": JET[1], "velocity": [0.0, JET_SPEED]}, {"min": POOL[0], "max": POOL[1]}],
        },
        "solver": {"tolerance": TOLERANCE, "max_iterations": MAX_ITERATIONS, "cfl": cfl, "dt_max": DT_MAX, "velocity_floor": VELOCITY_FLOOR},
    }
    doc["solver"].update(VARIANTS[variant].get("solver", {}))
    if jitter > 0.0:
        doc["fluid"]["jitter"] = jitter
    if ratio > 1:
        doc["adaptivity"] = {"enabled": True, "ratio": float(ratio), **VARIANTS[variant].get("adaptivity", {})}
        if phi_max is not None:
            doc["adaptivity"]["phi_max"] = phi_max
    return doc


class Monitor:
    """Per-step failure criteria (module docstring)."""

    def __init__(self, tolerance: float, max_iterations: int):
        self.tol = tolerance
        self.max_it = max_iterations
        self.streak = {"density_avg": [0, 0.0], "density_max": [0, 0.0], "iterations": [0, 0.0]}

    def _count(self, key: str, cond: bool, t: float, need: int):
        s = self.streak[key]
        if cond:
            if s[0] == 0:
                s[1] = t
            s[0] += 1
            return s[1] if s[0] >= need else None
        s[0] = 0
        return None

    def step(self, st, t_before: float):
        """(reason, time) if this step completes a failure, else None."""
        if not (math.isfinite(st.avg_density_error) and math.isfinite(st.max_density_error) and math.isfinite(st.dt)):
            return "NaN", t_before
        for key, cond, need in (
            ("density_avg", st.avg_density_error > 10 * self.tol, 5),
            ("density_max", st.max_density_error > 1.0, 3),
        ):
            t0 = self._count(key, cond, t_before, need)
            if t0 is not None:
                return "density", t0
        t0 = self._count("iterations", st.iterations >= self.max_it, t_before, 20)
        if t0 is not None:
            return "not converged", t0
        return None


def check_particles(sim, spacing: float):
    """(reason, detail) from a host copy of the particles, or None."""
    p = sim.particles()
    x, v = p["position"], p["velocity"]
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(v))):
        return "NaN", "non-finite position or velocity"
    lo, hi = np.array(DOMAIN[0]) - spacing, np.array(DOMAIN[1]) + spacing
    out = np.any((x < lo) | (x > hi), axis=1)
    if out.any():
        return "escape", f"{int(out.sum())} particles outside the domain"
    vmax = float(np.sqrt((v * v).sum(1)).max()) if len(v) else 0.0
    if vmax > 10 * JET_SPEED:
        return "escape", f"speed {vmax:.1f} m/s > 10 x the jet speed"
    return None


def _finite_stat(stat, values: list) -> float | None:
    """stat (np.nanmax, np.nanmedian) over the finite values, None if there are none."""
    return float(stat(values)) if values and np.any(np.isfinite(values)) else None


def run_cell(job: dict) -> dict:
    """One cell of the map (runs in a worker process when --jobs > 1)."""
    import warp as wp

    wp.config.log_level = 30
    os.environ.setdefault("WARP_ASPH_QUIET", "1")
    wp.init()
    from warp_asph import Simulation
    from warp_asph.scene import parse_scene

    spacing, cfl, ratio, variant = job["spacing"], job["cfl"], job["ratio"], job["variant"]
    rec = {"cfl": cfl, "ratio": ratio, "variant": variant, "spacing": spacing, "jitter": job.get("jitter", 0.0)}
    t_wall = time.perf_counter()
    reason, t_fail, detail = "held", None, ""
    steps = 0
    its, avg_err, max_err = [], [], []
    sim = None
    try:
        sim = Simulation(parse_scene(scene_doc(spacing, cfl, ratio, variant, job.get("phi_max"), job.get("jitter", 0.0))), device=job["device"])
        m = sim.state.numpy("m")
        rec["particles_initial"] = sim.particle_count
        rec["mass_ratio_initial"] = float(m.max() / m.min())
        mon = Monitor(TOLERANCE, MAX_ITERATIONS)
        frame = job["frame"]
        ops = np.zeros(3, dtype=np.int64)
        while sim.time < job["t_end"] - 1e-9 and reason == "held":
            t_frame = sim.time
            # step by step inside the frame, so that each step's statistics are checked
            t_target = min(t_frame + frame, job["t_end"])
            while sim.time < t_target - 1e-9:
                t_before = sim.time
                st = sim.step(dt_limit=t_target - sim.time)
                steps += 1
                its.append(st.iterations)
                avg_err.append(st.avg_density_error)
                max_err.append(st.max_density_error)
                ops += (st.splits, st.merges, st.redistributions)
                r = mon.step(st, t_before)
                if r is not None:
                    reason, t_fail = r
                    break
                if steps > job["max_steps"]:
                    reason, t_fail, detail = "dt collapse", t_before, f"more than {job['max_steps']} steps (dt {st.dt:.2e} s)"
                    break
                if time.perf_counter() - t_wall > job["cell_timeout"]:
                    reason, t_fail, detail = "timeout", t_before, f"wall time over {job['cell_timeout']:g} s"
                    break
            if reason == "held":
                r = check_particles(sim, spacing)
                if r is not None:
                    reason, detail = r
                    t_fail = t_frame
        rec.update({"splits": int(ops[0]), "merges": int(ops[1]), "redistributions": int(ops[2])})
    except Exception as e:  # classified, not raised: the map must go on
        reason, detail = "error", f"{type(e).__name__}: {e}"[:200]
        t_fail = sim.time if sim is not None else 0.0
    rec.update(
        {
            "outcome": reason,
            "t_fail": t_fail,
            "detail": detail,
            "sim_time": sim.time if sim is not None else 0.0,
            "steps": steps,
            "iterations_mean": float(np.mean(its)) if its else None,
            "avg_density_error_mean": float(np.nanmean(avg_err)) if avg_err else None,
            "avg_density_error_max": _finite_stat(np.nanmax, avg_err),
            # the largest single-particle density error per step: its median and peak over the run
            # (splits without blending show up here before they break a run)
            "max_density_error_median": _finite_stat(np.nanmedian, max_err),
            "max_density_error_peak": _finite_stat(np.nanmax, max_err),
            "wall_s": time.perf_counter() - t_wall,
        }
    )
    if sim is not None:
        try:
            m = sim.state.numpy("m")
            rec["particles_final"] = sim.particle_count
            rec["mass_ratio_final"] = float(m.max() / m.min()) if len(m) else None
        except Exception:
            pass
    return rec


# ---------------------------------------------------------------------------
# figure

COLOURS = {
    "held": "#4caf50",
    "NaN": "#d32f2f",
    "escape": "#7b1fa2",
    "density": "#f57c00",
    "not converged": "#8d6e63",
    "dt collapse": "#1976d2",
    "error": "#616161",
    "timeout": "#bdbdbd",
    "held in some starts": "#c0ca33",
}


def cell_groups(cells: list) -> dict:
    """Cells by (variant, cfl, ratio): one per start (--starts: the same cell from starts jittered
    by 0, 1, 2 ... x --jitter-step spacings)."""
    groups: dict = {}
    for c in cells:
        groups.setdefault((c["variant"], c["cfl"], c["ratio"]), []).append(c)
    return groups


def group_outcome(group: list) -> str:
    """held (every start held), the first failure's reason (none held), or 'held in some starts'."""
    held = sum(c["outcome"] == "held" for c in group)
    if held == len(group):
        return "held"
    if held == 0:
        return next(c["outcome"] for c in group if c["outcome"] != "held")
    return "held in some starts"


def plot(doc: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    cells = doc["cells"]
    groups = cell_groups(cells)
    cfls = sorted({c["cfl"] for c in cells})
    ratios = sorted({c["ratio"] for c in cells})
    variants = [v for v in VARIANTS if any(c["variant"] == v for c in cells if c["ratio"] > 1)]
    fig, axes = plt.subplots(1, len(variants), figsize=(5.4 * len(variants), 0.95 * len(ratios) + 2.2), squeeze=False)
    for ax, var in zip(axes[0], variants):
        for iy, r in enumerate(ratios):
            for ix, cfl in enumerate(cfls):
                want = var if (r > 1 or "solver" in VARIANTS.get(var, {})) else "default"
                group = groups.get((want, cfl, r))
                if not group:
                    continue
                outcome = group_outcome(group)
                held = [c for c in group if c["outcome"] == "held"]
                ax.add_patch(plt.Rectangle((ix, iy), 1, 1, facecolor=COLOURS[outcome], edgecolor="white", lw=2))
                if held:
                    txt = "held" if len(group) == 1 else f"held {len(held)}/{len(group)}"
                    txt += f"\nit {np.mean([c['iterations_mean'] for c in held]):.0f}\nerr {100 * max(c['avg_density_error_max'] for c in held):.1f}%"
                    if len(group) == 1 and group[0].get("max_density_error_median") is not None:
                        txt += f"\nmax {100 * group[0]['max_density_error_median']:.1f}%"
                    if len(held) < len(group):
                        failed = [c for c in group if c["outcome"] != "held"]
                        txt += f"\n{failed[0]['outcome']} t={min(c['t_fail'] or 0.0 for c in failed):.2f}s"
                else:
                    fails = [c["t_fail"] for c in group if c.get("t_fail") is not None]
                    txt = f"{outcome}\nt={min(fails):.2f}s" if fails else outcome
                    if len(group) > 1:
                        txt = f"0/{len(group)} " + txt
                c = group[0]
                if r > 1 and c.get("mass_ratio_final"):
                    txt += f"\nm {c['mass_ratio_final']:.0f}x"
                ax.text(ix + 0.5, iy + 0.5, txt, ha="center", va="center", fontsize=6, color="white" if outcome not in ("timeout", "held in some starts") else "black")
        ax.set_xlim(0, len(cfls))
        ax.set_ylim(0, len(ratios))
        ax.set_xticks(np.arange(len(cfls)) + 0.5, [f"{c:g}" for c in cfls])
        ax.set_yticks(np.arange(len(ratios)) + 0.5, ["uniform" if r == 1 else f"1:{r:,.0f}" for r in ratios])
        ax.set_xlabel("CFL factor")
        ax.set_title({"default": "default (blending, optimised patterns)", "no_blending": "blending off", "naive_patterns": "naive split patterns", "relaxed": "density_relaxation 0.3 (uniform row too)", "wall_relaxed": "wall_density_relaxation 0.5 (uniform row too)", "chebyshev": "chebyshev 0.9 (uniform row too)",
                      "offset_off": "density offset off", "offset_off_no_blending": "offset off, blending off",
                      "offset_off_naive": "offset off, naive patterns"}[var], fontsize=9)
        ax.set_aspect("auto")
    axes[0][0].set_ylabel("adaptivity ratio [adaptivity] ratio")
    seen = sorted({group_outcome(g) for g in groups.values()}, key=(REASONS + ("held in some starts",)).index)
    fig.legend(handles=[Patch(color=COLOURS[k], label=k) for k in seen], loc="lower center", ncol=len(seen), fontsize=8, frameon=False)
    meta = doc["meta"]
    fig.suptitle(
        f"Stability map: 2-D geyser (pool, column launched at {meta['jet_speed']:g} m/s), finest spacing {meta['spacing']:g} m, {meta['t_end']:g} s simulated "
        f"({meta['device_label']}{starts_label(meta)})\n'it' = mean pressure iterations, 'err' = peak average density error (tolerance {100 * meta['tolerance']:g} %), "
        f"'max' = median over the steps of the largest particle's density error, 'm' = mass ratio reached",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.06, 1, 0.93))
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=130)
    plt.close(fig)


def starts_label(meta: dict) -> str:
    k = int(meta.get("starts", 1))
    if k <= 1:
        return ""
    return f"; {k} starts per cell, jittered by 0 ... {(k - 1) * meta['jitter_step']:g} spacings"


# ---------------------------------------------------------------------------


def device_label(device: str | None, label: str | None) -> str:
    if label:
        return label
    import warp as wp

    wp.config.log_level = 30
    wp.init()
    d = wp.get_device(device)
    if d.is_cpu:
        return f"CPU, {os.cpu_count()} cores"
    return d.name


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--spacing", type=float, default=0.01, help="finest particle spacing [m] (CPU 0.01: 4,000 uniform particles, about 6 minutes on 2 cores; GPU 0.005: 16,000)")
    ap.add_argument("--cfl", type=float, nargs="+", default=[0.2, 0.4, 0.6, 0.8, 1.0, 1.5])
    ap.add_argument("--ratios", type=float, nargs="+", default=[1, 10, 100, 1000, 10000, 100000])
    ap.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS, choices=list(VARIANTS))
    ap.add_argument("--phi-max", type=float, default=None, help="[adaptivity] phi_max [m] (default: the solver's default)")
    ap.add_argument("--t-end", type=float, default=0.7, help="simulated seconds per cell")
    ap.add_argument("--jitter", type=float, default=0.0, help="[fluid] jitter of the first start (share of the spacing): a seeded perturbation")
    ap.add_argument("--starts", type=int, default=1, help="runs per cell, start k jittered by --jitter + k x --jitter-step spacings: which outcomes are a matter of chance")
    ap.add_argument("--jitter-step", type=float, default=0.01)
    ap.add_argument("--frame", type=float, default=0.02, help="particle checks (escape, NaN) every this many simulated seconds")
    ap.add_argument("--max-steps", type=int, default=4000, help="more steps than this in one cell: 'dt collapse'")
    ap.add_argument("--cell-timeout", type=float, default=180.0, help="wall seconds per cell before 'timeout'")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes (CPU device only)")
    ap.add_argument("--out", default="docs/stability_map.json")
    ap.add_argument("--png", default=None, help="figure (default: the JSON's name with .png)")
    ap.add_argument("--label", default=None, help="device label in the title (default: 'CPU, N cores' or the GPU's name)")
    ap.add_argument("--plot-only", metavar="JSON", nargs="+", default=None, help="redraw the figure of an existing JSON; several: their cells merged as starts of one map (written to --out)")
    args = ap.parse_args(argv)
    if args.plot_only:
        docs = [json.loads(Path(f).read_text()) for f in args.plot_only]
        doc = docs[0]
        if len(docs) > 1:
            jit = sorted({float(c.get("jitter", d["meta"].get("jitter", 0.0))) for d in docs for c in d["cells"]})
            for d in docs:
                for c in d["cells"]:
                    c.setdefault("jitter", d["meta"].get("jitter", 0.0))
            doc = {"meta": {**docs[0]["meta"], "starts": len(docs), "jitter": jit[0], "jitter_step": (jit[-1] - jit[0]) / max(len(jit) - 1, 1),
                            "merged_from": list(args.plot_only)},
                   "cells": [c for d in docs for c in d["cells"]]}  # fmt: skip
            out = Path(args.out)
            out.write_text(json.dumps(doc, indent=1))
            png = Path(args.png) if args.png else out.with_suffix(".png")
        else:
            png = Path(args.png) if args.png else Path(args.plot_only[0]).with_suffix(".png")
        plot(doc, png)
        print(png)
        summary(doc)
        return
    out = Path(args.out)
    png = Path(args.png) if args.png else out.with_suffix(".png")
    jobs = []
    for r in args.ratios:
        for var in ([v for v in args.variants if v == "default" or "solver" in VARIANTS[v]] if r == 1 else args.variants):
            for cfl in args.cfl:
                for k in range(max(args.starts, 1)):
                    jobs.append(
                        {"spacing": args.spacing, "cfl": cfl, "ratio": r, "variant": var, "device": args.device, "phi_max": args.phi_max,
                         "t_end": args.t_end, "frame": args.frame, "max_steps": args.max_steps, "cell_timeout": args.cell_timeout,
                         "jitter": args.jitter + k * args.jitter_step}
                    )  # fmt: skip
    doc = {
        "meta": {
            "scene": "2-D geyser: pool with a column launched upward",
            "domain": DOMAIN, "pool": POOL, "jet": JET, "jet_speed": JET_SPEED,
            "spacing": args.spacing, "t_end": args.t_end, "tolerance": TOLERANCE, "max_iterations": MAX_ITERATIONS,
            "dt_max": DT_MAX, "velocity_floor": VELOCITY_FLOOR, "phi_max": args.phi_max, "jitter": args.jitter, "starts": max(args.starts, 1), "jitter_step": args.jitter_step, "device": args.device,
            "device_label": device_label(args.device, args.label), "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        },
        "cells": [],
    }  # fmt: skip
    t0 = time.perf_counter()

    def done(rec):
        doc["cells"].append(rec)
        doc["meta"]["elapsed_s"] = time.perf_counter() - t0
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(doc, indent=1))
        os.replace(tmp, out)
        tf = f" t={rec['t_fail']:.3f}s" if rec.get("t_fail") is not None else ""
        print(
            f"[{doc['meta']['elapsed_s']:6.0f} s] cfl {rec['cfl']:<4g} ratio {rec['ratio']:<7g} {rec['variant']:<15} "
            f"{rec['outcome']}{tf} {rec['detail']} ({rec['steps']} steps, {rec['wall_s']:.1f} s)",
            flush=True,
        )

    if args.jobs > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(args.jobs) as pool:
            for rec in pool.imap_unordered(run_cell, jobs):
                done(rec)
    else:
        for job in jobs:
            done(run_cell(job))
    plot(doc, png)
    held = sum(c["outcome"] == "held" for c in doc["cells"])
    print(f"{out}, {png}: {held}/{len(doc['cells'])} runs held, {time.perf_counter() - t0:.0f} s")
    summary(doc)


def summary(doc: dict) -> None:
    """Per variant: cells held in every start, in some, in none; and per CFL factor."""
    groups = cell_groups(doc["cells"])
    for key in sorted({k[0] for k in groups}, key=list(VARIANTS).index):
        gs = [g for k, g in groups.items() if k[0] == key]
        outs = [group_outcome(g) for g in gs]
        print(f"  {key:15s} held {outs.count('held')}/{len(gs)}, in some starts {outs.count('held in some starts')}")
    for cfl in sorted({k[1] for k in groups}):
        outs = [group_outcome(g) for k, g in groups.items() if k[1] == cfl]
        print(f"  CFL {cfl:<4g} held {outs.count('held')}/{len(outs)}, in some starts {outs.count('held in some starts')}")


if __name__ == "__main__":
    main()
