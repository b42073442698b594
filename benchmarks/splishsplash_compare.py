"""warp_asph against SPlisHSPlasH's IISPH on the same 3-D dam break (issue 4, item 5).

    python benchmarks/splishsplash_compare.py --engines splishsplash warp:cuda:0 warp:cpu \
        --particles 100000 --out compare.json [--gl-libs .whl/sphlibs]

Each engine runs in its own process (SPlisHSPlasH's OpenMP threads, a crash or a
missing package stay there; the JSON says what ran).  The scene is
benchmarks/gpu_suite.py's 3-D dam break: a 0.4 x 0.8 x 0.6 m column in a
1.6 x 1.0 x 0.6 m box, spacing dx from --particles, tolerance 0.1 % average
density error, XSPH viscosity 0.01, CFL 0.4, dt at most 5 ms.  In SPlisHSPlasH
(pysplishsplash, method 3 = IISPH):

- particle radius dx / 2; the fluid block is placed so that its particles sit
  on warp_asph's lattice, (k + 1/2) dx (SPlisHSPlasH samples a block
  [start, end] at start + 2 r (i + 1), i < round((end - start) / 2 r) - 1);
- IISPH maxError 0.1 (per cent, its average density error), minIterations 2,
  maxIterations 100 (warp_asph's defaults);
- XSPH: {"XSPH": {"xsph": 0.01}} in the material, its Schechter & Bridson filter a_i = -(xsph / dt) sum_j
  m_j / rho_j (v_i - v_j) W_ij, which is warp_asph's velocity update (iisph.py)
  with rho_j for (rho_i + rho_j) / 2; no other viscosity, none at the walls;
- walls: the box as an inverted volume map (Bender et al. 2019, its default),
  against warp_asph's exact box-wall integrals; map cells about two support
  radii, at most 64 a side;
- CFL: its dt = cflFactor 0.4 (2 r) / |v|max; cflFactor = (cfl / 0.4) h / dx of warp_asph
  (h = 2.2 (m / rho_0)^(1/3)) makes both dt = cfl h / |v|max (--cfl, default warp_asph's
  0.2); cflMaxTimeStepSize 0.005;
- kernel: its 3-D default (precomputed cubic spline, support 4 r = 2 dx) against
  warp_asph's cubic spline of support h = 2.2 dx / S^(1/3) (about 2.2 dx);
- all cores: OpenMP with OMP_NUM_THREADS = --threads (default: every core).
  warp_asph on the device "cpu" runs every kernel on one thread (Warp's CPU
  backend): the CPU ratio compares one core against all of them.

Timing, both codes: untimed up to --start-time of simulated time and --warmup
steps, then --steps steps (each synchronised for warp_asph; SPlisHSPlasH's
per-step time from its step callback).  Reported: median ms per step, wall
seconds per simulated second (median step over mean dt), mean pressure
iterations, and the ratios
SPlisHSPlasH / warp_asph (above 1: warp_asph is faster).

Requirements: pysplishsplash (PyPI).  Its Linux wheels link libGL and libX11
(the GUI) and bind them at load: on a machine without them, or where the
system's libGLX clashes with the wheel's own (a crash in __glDispatchInit),
--gl-libs DIR puts DIR first on LD_LIBRARY_PATH for the SPlisHSPlasH process;
``--make-gl-libs DIR`` builds one (a stub libGL.so.1 and copies of this
machine's libX11 family; needs gcc).  Wheels of pysplishsplash 2.19.0 for
Python 3.12 use AVX-512 (they crash with "Illegal instruction" on CPUs without
it); 2.18.1's use AVX2.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

BOX_OBJ = """# unit cube, outward normals (SPlisHSPlasH inverts it: mapInvert)
v -0.5 -0.5 -0.5
v 0.5 -0.5 -0.5
v 0.5 0.5 -0.5
v -0.5 0.5 -0.5
v -0.5 -0.5 0.5
v 0.5 -0.5 0.5
v 0.5 0.5 0.5
v -0.5 0.5 0.5
f 1 3 2
f 1 4 3
f 5 6 7
f 5 7 8
f 1 2 6
f 1 6 5
f 4 8 7
f 4 7 3
f 1 5 8
f 1 8 4
f 2 3 7
f 2 7 6
"""


#: warp_asph's lattice_density_factor(3, 2.2) (simulation.py), for a machine without Warp
LATTICE_FACTOR_3D = 1.0043027928946409


def scene_geometry(n_target: int) -> dict:
    """dx, the lattice counts per axis and warp_asph's h / dx for the 3-D dam break of gpu_suite."""
    from dam_break_scenes import COLUMN_3D, TANK_3D, spacing_for

    dx = spacing_for(n_target, 3)
    lo, hi = COLUMN_3D
    # seed_fluid: points (k + 1/2) dx from the domain's corner, inside the block
    counts = [int(math.floor((hi[a] - lo[a] - 0.5 * dx) / dx + 1e-9)) + 1 for a in range(3)]
    try:
        from warp_asph.simulation import lattice_density_factor

        factor = lattice_density_factor(3, 2.2)
    except ImportError:  # SPlisHSPlasH alone, where Warp is missing
        factor = LATTICE_FACTOR_3D
    h_over_dx = 2.2 * factor ** (-1.0 / 3.0)  # h = eta (m / rho_0)^(1/3), m = rho_0 dx^3 / S, eta = ETA[3] = 2.2
    return {"dx": dx, "counts": counts, "h_over_dx": h_over_dx, "column": COLUMN_3D, "tank": TANK_3D}


def splishsplash_scene(geo: dict, tolerance: float, cfl: float, xsph: float) -> dict:
    dx = geo["dx"]
    r = 0.5 * dx
    tank_lo, tank_hi = geo["tank"]
    size = [tank_hi[a] - tank_lo[a] for a in range(3)]
    support = 4.0 * r
    res = [int(min(64, max(10, math.ceil(s / (2.0 * support))))) for s in size]
    start = [-0.5 * dx] * 3
    end = [start[a] + (geo["counts"][a] + 1) * dx for a in range(3)]
    return {
        "Configuration": {
            "particleRadius": r,
            "simulationMethod": 3,
            "gravitation": [0.0, -9.81, 0.0],
            "timeStepSize": 0.005,
            "cflMethod": 1,
            "cflFactor": cfl / 0.4 * geo["h_over_dx"],
            "cflMaxTimeStepSize": 0.005,
            "boundaryHandlingMethod": 2,
            "enableZSort": True,
            "IISPH": {"minIterations": 2, "maxIterations": 100, "maxError": 100.0 * tolerance},
        },
        # XSPH's parameters are read from a block named "XSPH" (a flat "xsph" key is ignored:
        # measured, 2.18.1, no effect on the velocities even at 0.5)
        "Materials": [{"id": "Fluid", "density0": 1000.0, "viscosityMethod": 0, "XSPH": {"xsph": xsph, "xsphBoundary": 0.0}}],
        "RigidBodies": [
            {
                "geometryFile": "box.obj",
                "translation": [0.5 * (tank_lo[a] + tank_hi[a]) for a in range(3)],
                "scale": size,
                "isDynamic": False,
                "isWall": True,
                "mapInvert": True,
                "mapThickness": 0.0,
                "mapResolution": res,
            }
        ],
        "FluidBlocks": [{"denseMode": 0, "start": start, "end": end}],
    }


def worker_splishsplash(args) -> dict:
    import numpy as np
    import pysplishsplash as sph

    geo = scene_geometry(args.particles)
    work = Path(tempfile.mkdtemp(prefix="sph_compare_"))
    (work / "box.obj").write_text(BOX_OBJ)
    scene = splishsplash_scene(geo, args.tolerance, args.cfl, args.xsph)
    (work / "scene.json").write_text(json.dumps(scene, indent=1))
    t0 = time.perf_counter()
    base = sph.Exec.SimulatorBase()
    base.init(sceneFile=str(work / "scene.json"), useCache=False, outputDir=str(work / "out"), initialPause=False, useGui=False, stopAt=1.0e6)
    base.initSimulation()
    sim = sph.Simulation.getCurrent()
    tm = sph.TimeManager.getCurrent()
    fm = sim.getFluidModel(0)
    ts = sim.getTimeStep()
    it_id = sph.TimeStepIISPH.SOLVER_ITERATIONS
    state = {"last": time.perf_counter(), "phase": "untimed", "left": args.warmup, "first": None}
    rec = {"times": [], "its": [], "dts": []}

    def on_step():
        now = time.perf_counter()
        wall = now - state["last"]
        if state["first"] is None:
            state["first"] = wall  # includes the deferred initialisation (volume map)
        t = tm.getTime()
        if state["phase"] == "timed":
            rec["times"].append(wall)
            rec["its"].append(ts.getValueInt(it_id))
            rec["dts"].append(tm.getTimeStepSize())
            if len(rec["times"]) >= args.steps:
                base.setValueFloat(base.STOP_AT, max(1e-9, 0.5 * t))  # timeStepNoGUI returns False next
        elif t >= args.start_time:
            if state["left"] <= 0:
                state["phase"] = "timed"
            state["left"] -= 1
        state["last"] = time.perf_counter()

    base.setTimeStepCB(on_step)
    setup_s = time.perf_counter() - t0
    base.runSimulation()
    times = np.array(rec["times"])
    out = {
        "engine": "splishsplash",
        "version": getattr(sph, "__version__", None) or _dist_version("pysplishsplash"),
        "particles": int(fm.numActiveParticles()),
        "particle_radius": float(sim.getParticleRadius()),
        "support_radius": float(sim.getSupportRadius()),
        "omp_threads": os.environ.get("OMP_NUM_THREADS", f"default ({os.cpu_count()} cores)"),
        "setup_s": setup_s,
        "first_step_s": state["first"],
        "measured_steps": len(times),
        "ms_per_step_median": 1000 * float(np.median(times)),
        "iterations_mean": float(np.mean(rec["its"])),
        "dt_mean": float(np.mean(rec["dts"])),
        "wall_s_per_sim_s": float(np.sum(times) / np.sum(rec["dts"])),
        "sim_time": float(tm.getTime()),
        "scene": scene,
    }
    shutil.rmtree(work, ignore_errors=True)
    return out


def _dist_version(name: str):
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:
        return None


def worker_warp(args, device: str) -> dict:
    import warp as wp

    wp.config.log_level = 30
    os.environ.setdefault("WARP_ASPH_QUIET", "1")
    wp.init()
    from dam_break_scenes import spacing_for
    from gpu_suite import compile_pass, run_3d

    dev = wp.get_device(device)
    t0 = time.perf_counter()
    compile_pass(dev, adaptive=False, dims=(3,))  # the kernels of a uniform 3-D run (Warp CPU compiles slowly)
    compile_s = time.perf_counter() - t0
    warmup, steps = (args.warmup, args.steps) if dev.is_cuda else (args.cpu_warmup, args.cpu_steps)
    cfg = {"name": f"warp_{device}", "dim": 3, "spacing": spacing_for(args.particles), "ratio": 1,
           "gravity_cfl": 0.0}  # the same step rule as SPlisHSPlasH (CFL and cflMaxTimeStepSize)
    rec = run_3d(cfg, dev, warmup, steps, args.start_time, profile_steps=0)
    rec.update({"engine": f"warp:{device}", "device_name": dev.name, "compile_pass_s": compile_s, "warp": wp.config.version})
    return rec


# ---------------------------------------------------------------------------


def make_gl_libs(dest: Path) -> None:
    """A stub libGL.so.1 (the wheel's bundled GLU binds it at load; nothing calls it without the GUI)
    and copies of this machine's libX11, libXext and their dependencies."""
    dest.mkdir(parents=True, exist_ok=True)
    src = dest / "gl_stub.c"
    src.write_text("void warp_asph_gl_stub(void) {}\n")
    subprocess.run(["gcc", "-shared", "-fPIC", "-o", str(dest / "libGL.so.1"), "-Wl,-soname,libGL.so.1", str(src)], check=True)
    src.unlink()
    libdir = Path("/lib/x86_64-linux-gnu")
    for name in ("libX11.so.6", "libXext.so.6", "libxcb.so.1", "libXau.so.6", "libXdmcp.so.6", "libbsd.so.0", "libmd.so.0"):
        shutil.copy2(libdir / name, dest / name, follow_symlinks=True)
    print(f"{dest}: {', '.join(sorted(p.name for p in dest.iterdir()))}")


def run_engine(engine: str, args) -> dict:
    """One engine in a child process; returns its record or the failure."""
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        out = Path(f.name)
    cmd = [sys.executable, __file__, "--worker", engine, "--worker-out", str(out)] + args.passthrough
    env = dict(os.environ)
    if engine == "splishsplash":
        if args.gl_libs:
            env["LD_LIBRARY_PATH"] = str(Path(args.gl_libs).resolve()) + (":" + env["LD_LIBRARY_PATH"] if env.get("LD_LIBRARY_PATH") else "")
        if args.threads:
            env["OMP_NUM_THREADS"] = str(args.threads)
    t0 = time.perf_counter()
    try:
        limit = args.cpu_timeout if engine == "warp:cpu" else args.engine_timeout
        p = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=limit)
        rc, tail = p.returncode, (p.stdout + p.stderr)[-1500:]
    except subprocess.TimeoutExpired as e:
        rc, tail = "timeout", str(e)[-500:]
    wall = time.perf_counter() - t0
    if rc == 0 and out.exists() and out.stat().st_size:
        rec = json.loads(out.read_text())
        rec["status"] = "ok"
    else:
        rec = {"engine": engine, "status": "failed", "returncode": rc, "output_tail": tail}
    rec["process_wall_s"] = wall
    out.unlink(missing_ok=True)
    return rec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--engines", nargs="+", default=["splishsplash", "warp:cuda:0", "warp:cpu"], help="splishsplash, warp:DEVICE")
    ap.add_argument("--particles", type=int, default=100_000)
    ap.add_argument("--tolerance", type=float, default=0.001)
    ap.add_argument("--cfl", type=float, default=0.2)
    ap.add_argument("--xsph", type=float, default=0.01)
    ap.add_argument("--start-time", type=float, default=0.0, help="untimed simulated seconds before the warm-up")
    ap.add_argument("--warmup", type=int, default=5, help="untimed steps (SPlisHSPlasH, warp_asph on CUDA)")
    ap.add_argument("--steps", type=int, default=20, help="timed steps (SPlisHSPlasH, warp_asph on CUDA)")
    ap.add_argument("--cpu-warmup", type=int, default=1, help="untimed steps, warp_asph on the CPU (single-threaded: slow)")
    ap.add_argument("--cpu-steps", type=int, default=4, help="timed steps, warp_asph on the CPU")
    ap.add_argument("--threads", type=int, default=None, help="SPlisHSPlasH's OMP_NUM_THREADS (default: unset = every core)")
    ap.add_argument("--gl-libs", default=None, help="folder put first on LD_LIBRARY_PATH for SPlisHSPlasH (see --make-gl-libs)")
    ap.add_argument("--make-gl-libs", metavar="DIR", default=None, help="build that folder here and exit")
    ap.add_argument("--engine-timeout", type=float, default=300.0, help="seconds per engine process (SPlisHSPlasH, warp_asph on CUDA)")
    ap.add_argument("--cpu-timeout", type=float, default=300.0, help="seconds for the warp:cpu process (its CPU kernels compile first)")
    ap.add_argument("--label", default=None, help="machine label for the report (default: CPU model and core count)")
    ap.add_argument("--out", default="compare.json")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--worker-out", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.make_gl_libs:
        make_gl_libs(Path(args.make_gl_libs))
        return
    if args.worker:
        rec = worker_splishsplash(args) if args.worker == "splishsplash" else worker_warp(args, args.worker.split(":", 1)[1])
        Path(args.worker_out).write_text(json.dumps(rec, default=float))
        return
    keys = ("particles", "tolerance", "cfl", "xsph", "start_time", "warmup", "steps", "cpu_warmup", "cpu_steps")
    args.passthrough = [x for k in keys for x in (f"--{k.replace('_', '-')}", str(getattr(args, k)))]
    doc = {
        "machine": args.label or machine_label(),
        "cpu_cores": os.cpu_count(),
        "particles_target": args.particles,
        "settings": {k: getattr(args, k) for k in keys},
        "runs": [],
    }
    for engine in args.engines:
        rec = run_engine(engine, args)
        doc["runs"].append(rec)
        Path(args.out).write_text(json.dumps(doc, indent=1, default=float))
        msg = f"{rec.get('particles', 0):,} particles, {rec.get('ms_per_step_median', float('nan')):.1f} ms/step" if rec["status"] == "ok" else rec.get("output_tail", "")[-300:]
        print(f"{engine}: {rec['status']} {msg} ({rec['process_wall_s']:.0f} s)", flush=True)
    doc["ratios"] = ratios(doc["runs"])
    Path(args.out).write_text(json.dumps(doc, indent=1, default=float))
    print(report(doc))


def s_per_sim_s(r: dict) -> float:
    """Median step time over the mean time step: robust to one slow step among few."""
    return r["ms_per_step_median"] / 1000.0 / r["dt_mean"]


def ratios(runs: list[dict]) -> dict:
    ok = {r["engine"]: r for r in runs if r.get("status") == "ok"}
    out = {}
    if "splishsplash" not in ok:
        return out
    s = ok["splishsplash"]
    for name, r in ok.items():
        if name.startswith("warp:"):
            out[f"splishsplash_over_{name}"] = {
                "per_step": s["ms_per_step_median"] / r["ms_per_step_median"],
                "per_simulated_second": s_per_sim_s(s) / s_per_sim_s(r),
            }
    return out


def report(doc: dict) -> str:
    lines = [
        f"Machine: {doc['machine']}",
        "",
        "| engine | particles | ms per step (median) | pressure iterations | mean dt [ms] | wall s per simulated s |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for r in doc["runs"]:
        if r.get("status") != "ok":
            lines.append(f"| {r['engine']} | failed | | | | |")
            continue
        name = r["engine"]
        if name == "splishsplash":
            name = f"SPlisHSPlasH {r.get('version') or ''} IISPH, OpenMP {r['omp_threads']}"
        elif name == "warp:cpu":
            name = "warp_asph, Warp CPU (one thread)"
        else:
            name = f"warp_asph, {r.get('device_name', name)}"
        lines.append(f"| {name} | {r['particles']:,} | {r['ms_per_step_median']:.1f} | {r['iterations_mean']:.1f} | {1000 * r['dt_mean']:.2f} | {s_per_sim_s(r):.2f} |")
    for k, v in doc.get("ratios", {}).items():
        lines.append(f"\n{k.replace('_', ' ')}: {v['per_step']:.2f} x per step, {v['per_simulated_second']:.2f} x per simulated second")
    return "\n".join(lines)


def machine_label() -> str:
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{model}, {os.cpu_count()} cores"


if __name__ == "__main__":
    main()
