"""Speed and accuracy suite of issue 4 (benchmark script, not a test).

    python benchmarks/gpu_suite.py --device cuda:0 --out results.json     # full, ~6-8 min on an H100
    python benchmarks/gpu_suite.py --device cpu --out quick.json --quick  # CPU-sized, ~2-3 min on 2 cores

Configurations (--quick: CPU sizes in brackets):

- ``3d_uniform``: the 3-D dam break (column 0.4 x 0.8 x 0.6 m in a 1.6 x 1.0 x 0.6 m
  tank) at 0.1, 0.5, 1, 2, 4 million particles [5 k, 20 k];
- ``3d_adaptive``: the same at adaptivity ratios 1:10, 1:100, 1:1000 with the finest
  spacing of the 1 M uniform run [of the 5 k run];
- ``2d_uniform``: the 2-D dam break of examples/dam_break_2d.toml at spacings
  0.02 .. 0.00125 m [0.04 .. 0.01], run to T = 2.6 (Martin & Moyce units) for the
  surge-front error;
- ``2d_adaptive``: the same at ratios 1:10, 1:100, 1:1000 with the finest spacing
  0.0025 m [0.01].

3-D runs: the steps up to ``--start-time`` of simulated time (default 0.1 s,
the column mid-collapse, where the pressure solve works hardest; the first step
builds the hydrostatic pressure from zero) and ``--warmup`` more are not timed;
then ``--steps`` steps, each synchronised.  On CUDA, ``--profile-steps`` more
run under Warp's kernel timing (device time per kernel).
2-D runs: the whole run is timed (front measured every 0.01 s of simulated time,
a host copy of the positions each time).  A compile pass on tiny scenes runs
first, so no run pays for Warp's kernel compilation.

Per run (JSON, rewritten after every run so that a timeout keeps what finished):
particles, ms per step (median), ms per pressure iteration (step time over
iterations, an upper bound; and the slope of step time against iterations when
the iteration count varies), iterations per step,
wall seconds per simulated second, neighbour candidates scanned per actual
neighbour (warp_asph/diagnostics.py), memory (device: Warp's memory pool in
use by the run's arrays and the card's total - free; cpu: peak resident set),
average and maximum density error, mass drift, and for the 2-D runs the
surge-front errors against Martin & Moyce (worst over 0.8 <= T <= 2.5, the
test suite's measure, and RMS over T <= 2.5).
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import json
import math
import os
import platform
import signal
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

# the repository's package, unless PYTHONPATH already names one (device_large.sh OLD=DIR: an older
# copy, the same-card baseline; inserting the repository first had silently run the new package)
if importlib.util.find_spec("warp_asph") is None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from warp_asph import Simulation  # noqa: E402
from warp_asph.diagnostics import device_memory, neighbour_statistics  # noqa: E402
from warp_asph.particles import FIELDS  # noqa: E402
from warp_asph.scene import parse_scene  # noqa: E402
from warp_asph.validation import run_dam_break_front  # noqa: E402

from dam_break_scenes import COLUMN_2D, COLUMN_3D, TANK_2D, TANK_3D, TOLERANCE, scene_dict, spacing_for  # noqa: E402,F401


def plan(quick: bool) -> list[dict]:
    """The configurations, in run order (most wanted first)."""
    if quick:
        sizes3, adapt3_from, spacings2, fine2 = [5_000, 20_000], 5_000, [0.04, 0.02, 0.01], 0.01
    else:
        sizes3, adapt3_from = [100_000, 500_000, 1_000_000, 2_000_000, 4_000_000], 1_000_000
        spacings2, fine2 = [0.02, 0.01, 0.005, 0.0025, 0.00125], 0.0025
    out = []
    for n in sizes3:
        out.append({"name": f"3d_uniform_{n // 1000}k", "kind": "3d_uniform", "dim": 3, "spacing": spacing_for(n), "ratio": 1})
    for r in (10, 100, 1000):
        out.append({"name": f"3d_adaptive_1to{r}", "kind": "3d_adaptive", "dim": 3, "spacing": spacing_for(adapt3_from), "ratio": r})
    for dx in spacings2:
        out.append({"name": f"2d_uniform_dx{dx:g}", "kind": "2d_uniform", "dim": 2, "spacing": dx, "ratio": 1})
    for r in (10, 100, 1000):
        out.append({"name": f"2d_adaptive_1to{r}", "kind": "2d_adaptive", "dim": 2, "spacing": fine2, "ratio": r})
    if not quick:
        # the finest uniform spacing, adaptive: what adaptivity saves where it matters most
        out.append({"name": "2d_adaptive_1to100_fine", "kind": "2d_adaptive", "dim": 2, "spacing": spacings2[-1], "ratio": 100})
    return out


# ---------------------------------------------------------------------------


def state_bytes(state) -> int:
    """Bytes of every per-particle array (capacity, not count)."""
    return int(sum(getattr(state, f.name).size * wp.types.type_size_in_bytes(getattr(state, f.name).dtype) for f in FIELDS))


def pool_in_use(device) -> int:
    dev = wp.get_device(device)
    if dev.is_cuda and wp.is_mempool_enabled(dev):
        return int(wp.get_mempool_used_mem_current(dev))
    return 0


def mass_summary(sim) -> dict:
    m = sim.state.numpy("m").astype(np.float64)
    return {"mass_ratio_achieved": float(m.max() / m.min()) if len(m) else float("nan")}


def memory_record(sim, device, pool_before: int) -> dict:
    out = device_memory(device)
    out["state_bytes"] = state_bytes(sim.state)
    if wp.get_device(device).is_cuda:
        out["run_pool_bytes"] = pool_in_use(device) - pool_before
    return out


def iteration_fit(times_ms: np.ndarray, its: np.ndarray) -> dict:
    """ms per step = fixed + slope x iterations, least squares over the timed steps.

    The slope is the cost of one pressure iteration (two neighbour kernels and the
    convergence read); it needs at least three distinct iteration counts.
    """
    if len(np.unique(its)) < 3:
        return {"ms_per_iteration_fit": None, "ms_per_step_fixed_fit": None}
    slope, fixed = np.polyfit(its.astype(np.float64), times_ms, 1)
    return {"ms_per_iteration_fit": float(slope), "ms_per_step_fixed_fit": float(fixed)}


def kernel_profile(sim, steps: int) -> dict:
    """CUDA only: device time per kernel over ``steps`` steps (Warp's activity timing), per step.

    Also the device time of one pressure iteration: the pressure kernels' total over the
    steps' iterations (one pressure_accel per step is the final one, counted in).
    """
    if steps <= 0 or not sim.device.is_cuda:
        return {}
    try:
        wp.timing_begin()  # every activity: kernels, copies, and graph launches (a captured step times as one)
        its = 0
        t0 = time.perf_counter()
        for _ in range(steps):
            its += sim.step().iterations
        wall = time.perf_counter() - t0
        results = wp.timing_end()
    except Exception as e:  # profiling is a diagnostic: never lose the run for it
        return {"profile_error": f"{type(e).__name__}: {e}"}
    per = {}
    for r in results:
        per[r.name] = per.get(r.name, 0.0) + r.elapsed
    total = sum(per.values())
    pressure = sum(v for k, v in per.items() if "pressure_accel" in k or "pressure_update" in k)
    top = sorted(per.items(), key=lambda kv: -kv[1])[:12]
    return {
        "profile_steps": steps,
        "profile_wall_ms_per_step": 1000 * wall / steps,
        "profile_device_ms_per_step": total / steps,
        "profile_device_ms_per_iteration": pressure / max(its, 1),
        "profile_top_ms_per_step": {k: v / steps for k, v in top},
    }


#: 3-D: most untimed steps spent reaching --start-time
MAX_UNTIMED = 300


class RunTimeout(Exception):
    pass


def _alarm(signum, frame):
    raise RunTimeout()


def run_3d(cfg: dict, device, warmup: int, steps: int, start_time: float = 0.0, profile_steps: int = 0, frame: float = 0.02, loop: str = "auto") -> dict:
    """One 3-D run.  ``loop``: "auto" times the path Simulation.advance takes (the device loop,
    a CUDA graph per frame, where the scene allows it; else step by step from the host), "host"
    forces step-by-step timing."""
    scene = parse_scene(scene_dict(3, cfg["spacing"], cfg["ratio"], gravity_cfl=cfg.get("gravity_cfl")))
    pool0 = pool_in_use(device)
    t0 = time.perf_counter()
    sim = Simulation(scene, device=device)
    wp.synchronize_device(sim.device)
    setup_s = time.perf_counter() - t0
    m0 = sim.total_mass()
    n0 = sim.particle_count
    device_loop = loop != "host" and bool(getattr(sim.solver, "supports_device_loop", False)) and bool(getattr(sim, "device_loop", False))
    if loop == "host" and hasattr(sim, "device_loop"):
        sim.device_loop = False
    rec = {"loop": "device" if device_loop else "host", "particles_initial": n0, "spacing": cfg["spacing"], "setup_s": setup_s}
    if device_loop:
        # frames of `frame` simulated seconds through Simulation.advance; the first one (graph capture,
        # the hydrostatic pressure built from zero) and those up to start_time are not timed
        t0 = time.perf_counter()
        sim.advance(max(start_time, frame))
        rec["first_advance_s"] = time.perf_counter() - t0
        rec["first_step_iterations"] = sim.history[0].iterations if sim.history else None
        for _ in range(max(1, warmup // 5)):
            sim.advance(frame)
        untimed = sim.step_count
        walls, nst, its_f, dts_f, avg, mx, its, caps_f = [], [], [], [], [], [], [], []
        while sum(nst) < steps and len(walls) < 200:
            c0 = int(getattr(sim.solver, "graph_captures", 0))
            t0 = time.perf_counter()
            out = sim.advance(frame)
            wp.synchronize_device(sim.device)
            walls.append(time.perf_counter() - t0)
            caps_f.append(int(getattr(sim.solver, "graph_captures", 0)) - c0)
            nst.append(len(out))
            its_f.append(sum(st.iterations for st in out))
            dts_f.append(sum(st.dt for st in out))
            avg += [st.avg_density_error for st in out]
            mx += [st.max_density_error for st in out]
            its += [st.iterations for st in out]
            if not out or not math.isfinite(out[-1].avg_density_error):
                break
        walls, nst, its_f = np.array(walls), np.maximum(np.array(nst), 1), np.array(its_f)
        per_step = walls / nst
        # frames without a graph capture (a capture costs tens of ms; session 12's only timed frame
        # likely held one: 51 ms over its 22 steps' kernels, docs/performance.md, session 14)
        clean = np.array(caps_f) == 0
        rec.update(
            {
                "frame_s": frame,
                "timed_frames": len(walls),
                # graphs captured during the timed frames (each costs tens of ms: they should be 0)
                "graph_captures_timed": int(sum(caps_f)),
                "ms_per_frame": [1000 * float(w) for w in walls],
                "graph_captures_per_frame": caps_f,
                "ms_per_step_median_no_capture": 1000 * float(np.median(per_step[clean])) if clean.any() else None,
                "steps_per_frame": [int(k) for k in nst],
                "untimed_steps": untimed,
                "start_time_reached": True,
                "measured_from_time": float(sum(st.dt for st in sim.history[:untimed])),
                "measured_steps": int(nst.sum()),
                "ms_per_step_median": 1000 * float(np.median(per_step)),
                "ms_per_step_p90": 1000 * float(np.percentile(per_step, 90)),
                "ms_per_step_mean": 1000 * float(walls.sum() / nst.sum()),
                "ms_per_iteration": 1000 * float(walls.sum() / max(its_f.sum(), 1)),
                "dt_mean": float(np.sum(dts_f) / nst.sum()),
                "wall_s_per_sim_s": float(walls.sum() / np.sum(dts_f)),
            }
        )
        if len(walls) >= 3 and len(np.unique(its_f / nst)) >= 3:
            coef, *_ = np.linalg.lstsq(np.stack([nst, its_f], axis=1).astype(np.float64), 1000 * walls, rcond=None)
            rec.update({"ms_per_step_fixed_fit": float(coef[0]), "ms_per_iteration_fit": float(coef[1])})
        else:
            rec.update({"ms_per_iteration_fit": None, "ms_per_step_fixed_fit": None})
        ops = np.zeros(3, dtype=np.int64)
        counts = [sim.particle_count]
    else:
        t0 = time.perf_counter()
        first = sim.step()
        wp.synchronize_device(sim.device)
        rec["first_step_ms"] = 1000 * (time.perf_counter() - t0)
        rec["first_step_iterations"] = first.iterations
        # at most MAX_UNTIMED steps to reach start_time: a run whose time step collapses is measured where it is
        while sim.time < start_time and sim.step_count < MAX_UNTIMED:
            sim.step()
        reached = sim.time >= start_time - 1e-9
        for _ in range(warmup):
            sim.step()
        wp.synchronize_device(sim.device)
        untimed = sim.step_count
        times, its, avg, mx, dts, counts = [], [], [], [], [], []
        ops = np.zeros(3, dtype=np.int64)
        for _ in range(steps):
            t0 = time.perf_counter()
            st = sim.step()
            wp.synchronize_device(sim.device)
            times.append(time.perf_counter() - t0)
            its.append(st.iterations)
            avg.append(st.avg_density_error)
            mx.append(st.max_density_error)
            dts.append(st.dt)
            counts.append(sim.particle_count)
            ops += (st.splits, st.merges, st.redistributions)
            if not math.isfinite(st.avg_density_error):
                break
        times, its_a = np.array(times), np.array(its)
        rec.update(
            {
                "untimed_steps": untimed,
                "start_time_reached": bool(reached),
                "measured_from_time": float(sum(st.dt for st in sim.history[:untimed])),
                "measured_steps": len(times),
                "ms_per_step_median": 1000 * float(np.median(times)),
                "ms_per_step_p90": 1000 * float(np.percentile(times, 90)),
                "ms_per_step_mean": 1000 * float(np.mean(times)),
                "ms_per_iteration": 1000 * float(np.median(times / np.maximum(its_a, 1))),
                "dt_mean": float(np.mean(dts)),
                "wall_s_per_sim_s": float(np.sum(times) / np.sum(dts)),
            }
        )
        rec.update(iteration_fit(1000 * times, its_a))
    rec.update(
        {
            "particles": int(round(np.mean(counts))),
            "iterations_mean": float(np.mean(its)),
            "iterations_max": int(np.max(its)),
            "avg_density_error": float(np.mean(avg)),
            "max_density_error": float(np.max(mx)),
            "mass_drift": (sim.total_mass() - m0) / m0,
            "sim_time": sim.time,
            "splits": int(ops[0]),
            "merges": int(ops[1]),
            "redistributions": int(ops[2]),
        }
    )
    rec.update(mass_summary(sim))
    rec.update(neighbour_statistics(sim.solver, sim.state, rec["iterations_mean"]))
    rec["graph_captures"] = int(getattr(sim.solver, "graph_captures", -1))
    # the host step's replayed solve graph (WARP_ASPH_HOST_SOLVE_GRAPH=1): captures over the whole run
    rec["solve_graph_captures"] = int(getattr(sim.solver, "solve_graph_captures", -1))
    # the adaptive step's graphs (WARP_ASPH_STEP_GRAPH=1): captures over the whole run
    rec["step_graph_captures"] = int(getattr(sim.solver, "step_graph_captures", -1))
    rec["memory"] = memory_record(sim, device, pool0)
    rec.update(kernel_profile(sim, profile_steps))
    return rec


def worst(T, err, lo=0.8, hi=2.5) -> float:
    sel = (T >= lo) & (T <= hi)
    return float(np.abs(err[sel]).max()) if sel.any() else float("nan")


def run_2d(cfg: dict, device, t_end_T: float) -> dict:
    scene = parse_scene(scene_dict(2, cfg["spacing"], cfg["ratio"]))
    pool0 = pool_in_use(device)
    t0 = time.perf_counter()
    sim = Simulation(scene, device=device)
    wp.synchronize_device(sim.device)
    setup_s = time.perf_counter() - t0
    m0 = sim.total_mass()
    t0 = time.perf_counter()
    (T, Zr, Zs, err), sim, n_mean = run_dam_break_front(scene, device, t_end_T=t_end_T, sim=sim)
    wp.synchronize_device(sim.device)
    wall = time.perf_counter() - t0
    h = sim.history
    its = np.array([s.iterations for s in h])
    avg = np.array([s.avg_density_error for s in h])
    rec = {
        "particles": int(round(n_mean)),
        "spacing": cfg["spacing"],
        "setup_s": setup_s,
        "steps": len(h),
        "wall_s": wall,
        "sim_time": sim.time,
        "wall_s_per_sim_s": wall / sim.time if sim.time > 0 else float("nan"),
        "ms_per_step_mean": 1000 * wall / max(len(h), 1),
        "iterations_mean": float(np.mean(its)) if len(its) else 0.0,
        "iterations_max": int(np.max(its)) if len(its) else 0,
        "avg_density_error": float(np.mean(avg)) if len(avg) else float("nan"),
        "max_density_error": float(np.max([s.max_density_error for s in h])) if h else float("nan"),
        "front_T": [float(t) for t in T],
        "front_error": [float(e) for e in err],
        "front_error_worst_08_25": worst(T, err),
        "front_error_worst_all": worst(T, err, 0.0, 2.5),
        "front_error_rms": float(np.sqrt(np.mean(err[T <= 2.5] ** 2))) if np.any(T <= 2.5) else float("nan"),
        "reached_T": float(sim.time * np.sqrt(2 * 9.81 / 0.4)),
        "splits": int(sum(s.splits for s in h)),
        "merges": int(sum(s.merges for s in h)),
        "redistributions": int(sum(s.redistributions for s in h)),
        "mass_drift": (sim.total_mass() - m0) / m0,
        "solve_graph_captures": int(getattr(sim.solver, "solve_graph_captures", -1)),
        "step_graph_captures": int(getattr(sim.solver, "step_graph_captures", -1)),
    }
    rec.update(mass_summary(sim))
    rec.update(neighbour_statistics(sim.solver, sim.state, rec["iterations_mean"]))
    rec["memory"] = memory_record(sim, device, pool0)
    return rec


def compile_pass(device, adaptive: bool = True, dims=(2, 3)) -> float:
    """Step tiny 2-D and 3-D scenes, uniform and adaptive, so that every kernel module is loaded."""
    t0 = time.perf_counter()
    for dim, dx in ((d, {2: 0.05, 3: 0.08}[d]) for d in dims):
        for ratio in (1, 10) if adaptive else (1,):
            sim = Simulation(parse_scene(scene_dict(dim, dx, ratio)), device=device)
            for _ in range(3):
                sim.step()
            sim.particles()
            neighbour_statistics(sim.solver, sim.state)
    wp.synchronize_device(device)
    return time.perf_counter() - t0


def write(path: Path, doc: dict) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=float))
    os.replace(tmp, path)


def table(runs: list[dict]) -> str:
    head = f"{'run':<22} {'particles':>10} {'ms/step':>9} {'ms/it':>7} {'it/step':>7} {'s/sim s':>9} {'cand/nbr':>8} {'rho err':>8} {'front':>7} {'mem MiB':>8} status"
    lines = [head, "-" * len(head)]
    for r in runs:
        if r.get("status") != "ok":
            lines.append(f"{r['name']:<22} {'':>10} {'':>9} {'':>7} {'':>7} {'':>9} {'':>8} {'':>8} {'':>7} {'':>8} {r.get('status')}: {r.get('error', '')[:60]}")
            continue
        ms = r.get("ms_per_step_median", r.get("ms_per_step_mean"))
        mpi = r.get("ms_per_iteration", ms / max(r["iterations_mean"], 1))
        front = r.get("front_error_worst_08_25")
        mem = r["memory"]
        mb = mem.get("run_pool_bytes", mem.get("host_peak_rss_bytes", 0)) / 2**20
        lines.append(
            f"{r['name']:<22} {r['particles']:>10,} {ms:>9.2f} {mpi:>7.3f} {r['iterations_mean']:>7.1f} {r['wall_s_per_sim_s']:>9.1f} "
            f"{r['candidates_per_neighbour']:>8.2f} {100 * r['avg_density_error']:>7.3f}% "
            f"{'' if front is None else f'{100 * front:.1f}%':>7} {mb:>8.0f} ok"
        )
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default=None, help="Warp device (cuda:0, cpu); default: Warp's default")
    ap.add_argument("--out", default="results.json", help="JSON file, rewritten after every run")
    ap.add_argument("--quick", action="store_true", help="CPU-sized configurations (~2-3 min on 2 cores)")
    ap.add_argument("--warmup", type=int, default=None, help="3-D: untimed steps after the first (default 5, quick 1)")
    ap.add_argument("--steps", type=int, default=None, help="3-D: timed steps (default 20, quick 4)")
    ap.add_argument("--start-time", type=float, default=None, help="3-D: simulated seconds run untimed before the warm-up (default 0.1: the column mid-collapse; quick 0.02)")
    ap.add_argument("--profile-steps", type=int, default=3, help="3-D on CUDA: steps after the timed ones under Warp's kernel timing (0 = off)")
    ap.add_argument("--frame", type=float, default=0.02, help="3-D, device loop: simulated seconds per timed advance() call")
    ap.add_argument("--loop", choices=("auto", "host"), default="auto", help="3-D: auto = the path Simulation.advance takes (device loop where possible); host = step by step")
    ap.add_argument("--t-end", type=float, default=2.6, help="2-D: end of the run in Martin & Moyce's T (default 2.6)")
    ap.add_argument("--only", nargs="*", default=None, help="run only configurations whose name starts with one of these")
    ap.add_argument("--budget-s", type=float, default=None, help="start no new run after this many seconds (later runs: status 'skipped')")
    ap.add_argument("--run-timeout", type=int, default=150, help="seconds per run before it is stopped (status 'timeout'), e.g. a collapsing time step")
    args = ap.parse_args(argv)
    warmup = args.warmup if args.warmup is not None else (1 if args.quick else 5)
    steps = args.steps if args.steps is not None else (4 if args.quick else 20)
    start_time = args.start_time if args.start_time is not None else (0.02 if args.quick else 0.1)
    wp.config.log_level = 30
    os.environ.setdefault("WARP_ASPH_QUIET", "1")
    wp.init()
    device = wp.get_device(args.device)
    configs = plan(args.quick)
    if args.only:
        configs = [c for c in configs if any(c["name"].startswith(p) for p in args.only)]
    out = Path(args.out)
    t_start = time.perf_counter()
    doc = {
        "suite": "gpu_suite",
        "quick": args.quick,
        "device": str(device),
        "device_name": device.name,
        "cpu_cores": os.cpu_count(),
        "platform": platform.platform(),
        "warp": wp.config.version,
        "warp_asph": str(Path(sys.modules["warp_asph"].__file__).resolve().parent),
        "tolerance": TOLERANCE,
        "warmup_steps": warmup,
        "measured_steps": steps,
        "start_time": start_time,
        "frame_s": args.frame,
        "loop": args.loop,
        "t_end_T": args.t_end,
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
        "runs": [],
    }
    # compile only what the selected runs use (each module's first load compiles it, ~2-10 s on NVRTC)
    doc["compile_pass_s"] = compile_pass(device, adaptive=any(c["ratio"] > 1 for c in configs), dims=tuple(sorted({c["dim"] for c in configs})) or (2, 3))
    print(f"compile pass {doc['compile_pass_s']:.1f} s on {device} ({device.name})", flush=True)
    write(out, doc)
    for cfg in configs:
        rec = {"name": cfg["name"], "kind": cfg["kind"], "dim": cfg["dim"], "ratio": cfg["ratio"]}
        # the A/B switches this run was made with (WARP_ASPH_GRID_CELL, _HOST_SOLVE_GRAPH, ...)
        rec["env"] = {k: v for k, v in sorted(os.environ.items()) if k.startswith("WARP_ASPH_") and k != "WARP_ASPH_QUIET"}
        if args.budget_s is not None and time.perf_counter() - t_start > args.budget_s:
            rec["status"] = "skipped"
            rec["error"] = f"budget of {args.budget_s:g} s spent"
            doc["runs"].append(rec)
            write(out, doc)
            continue
        t0 = time.perf_counter()
        signal.signal(signal.SIGALRM, _alarm)
        signal.alarm(args.run_timeout)
        try:
            if cfg["dim"] == 3:
                rec.update(run_3d(cfg, device, warmup, steps, start_time, args.profile_steps, args.frame, args.loop))
            else:
                rec.update(run_2d(cfg, device, args.t_end))
            rec["status"] = "ok"
        except RunTimeout:
            rec["status"] = "timeout"
            rec["error"] = f"stopped after {args.run_timeout} s"
        except Exception as e:  # a run that fails (out of memory, solver error) must not lose the others
            rec["status"] = "failed"
            rec["error"] = f"{type(e).__name__}: {e}"
        finally:
            signal.alarm(0)
        rec["run_wall_s"] = time.perf_counter() - t0
        doc["runs"].append(rec)
        doc["elapsed_s"] = time.perf_counter() - t_start
        write(out, doc)
        msg = rec.get("error", "") if rec["status"] != "ok" else f"{rec['particles']:,} particles"
        print(f"[{doc['elapsed_s']:7.1f} s] {cfg['name']}: {rec['status']} {msg} ({rec['run_wall_s']:.1f} s)", flush=True)
        gc.collect()
    print()
    print(table(doc["runs"]))
    print(f"\n{out}: {len(doc['runs'])} runs in {time.perf_counter() - t_start:.0f} s on {device} ({device.name})")


if __name__ == "__main__":
    main()
