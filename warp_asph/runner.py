"""Run a scene to disk: frames to a writer (USD), metrics.jsonl, a preview PNG.

The solver never sees files; this module owns the frame loop and I/O.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from .scene import Scene
from .simulation import Simulation
from .usd import FrameWriter, NullWriter, make_writer


class SimulationFailure(RuntimeError):
    """The run became invalid (NaN / inf, particles outside the domain); frames written so far are kept."""


def frame_metrics(sim: Simulation, frame: int, steps, wall: float) -> dict:
    n = sim.particle_count
    return {
        "frame": frame,
        "time": round(sim.time, 9),
        "particles": n,
        "total_mass": sim.total_mass(),
        "avg_density_error": float(np.mean([s.avg_density_error for s in steps])) if steps else 0.0,
        "max_density_error": float(np.max([s.max_density_error for s in steps])) if steps else 0.0,
        "pressure_iterations": float(np.mean([s.iterations for s in steps])) if steps else 0.0,
        "steps": len(steps),
        "dt_min": float(np.min([s.dt for s in steps])) if steps else 0.0,
        "wall_seconds": wall,
        "splits": int(sum(s.splits for s in steps)),
        "merges": int(sum(s.merges for s in steps)),
        "redistributions": int(sum(s.redistributions for s in steps)),
        "mass_min": float(np.min(sim.state.numpy("m"))) if n else 0.0,
        "mass_max": float(np.max(sim.state.numpy("m"))) if n else 0.0,
    }


def check_state(sim: Simulation, parts: dict, frame: int) -> None:
    sc = sim.scene.simulation
    pos = parts["position"]
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(parts["velocity"]))):
        raise SimulationFailure(f"NaN or inf in the particle state at frame {frame}, time {sim.time:.6g} s, {len(pos)} particles")
    lo, hi = np.array(sc.domain_min), np.array(sc.domain_max)
    if len(pos) and (np.any(pos < lo) or np.any(pos > hi)):
        k = int(np.sum(np.any((pos < lo) | (pos > hi), axis=1)))
        raise SimulationFailure(f"{k} particles left the domain at frame {frame}, time {sim.time:.6g} s, {len(pos)} particles")


def run_scene(
    scene: Scene,
    out_dir,
    *,
    device=None,
    end_time: float | None = None,
    writer: FrameWriter | None = None,
    log=print,
) -> dict:
    """Simulate ``scene`` to ``end_time`` (default: the scene's) and write its outputs into ``out_dir``."""
    out = Path(out_dir)
    end_time = scene.simulation.end_time if end_time is None else float(end_time)
    fps = scene.simulation.fps
    n_frames = max(1, int(math.ceil(end_time * fps - 1e-6)))
    sim = Simulation(scene, device=device)
    out.mkdir(parents=True, exist_ok=True)
    metrics_path = out / "metrics.jsonl"
    summary_path = out / "summary.json"
    if summary_path.exists():
        summary_path.unlink()  # a stale summary must not make an unfinished run look finished
    if writer is None:
        if scene.output.usd:
            writer = make_writer(out / scene.output.usd, layout=scene.output.layout, background=scene.output.write_in_background,
                                 fps=fps, dimension=scene.dimension, schema=scene.output.schema)
        else:
            writer = NullWriter()
    t_start = time.perf_counter()
    rows = []
    try:
        with open(metrics_path, "w") as mf:
            parts = sim.particles()
            writer.write_frame(0, 0.0, parts)
            row = frame_metrics(sim, 0, [], 0.0)
            mf.write(json.dumps(row) + "\n")
            mf.flush()
            rows.append(row)
            for frame in range(1, n_frames + 1):
                t0 = time.perf_counter()
                target = min(frame / fps, end_time)
                steps = sim.advance(target - sim.time)
                parts = sim.particles()
                check_state(sim, parts, frame)
                writer.write_frame(frame, sim.time, parts)
                row = frame_metrics(sim, frame, steps, time.perf_counter() - t0)
                mf.write(json.dumps(row) + "\n")
                mf.flush()
                rows.append(row)
                if log:
                    log(
                        f"frame {frame}/{n_frames} t={sim.time:.4f}s particles={row['particles']} steps={row['steps']} "
                        f"iter={row['pressure_iterations']:.1f} err={row['avg_density_error']:.2e} "
                        f"{1000 * row['wall_seconds'] / max(row['steps'], 1):.1f} ms/step"
                    )
    finally:
        writer.close()
    if scene.output.preview:
        from .preview import write_preview_png

        write_preview_png(
            out / "preview.png",
            parts,
            dimension=scene.dimension,
            domain_min=scene.simulation.domain_min,
            domain_max=scene.simulation.domain_max,
        )
    wall = time.perf_counter() - t_start
    steps_total = sum(r["steps"] for r in rows)
    summary = {
        "scene": str(scene.path) if scene.path else None,
        "device": str(sim.device),
        "frames": n_frames,
        "end_time": sim.time,
        "particles": sim.particle_count,
        "steps": steps_total,
        "wall_seconds": wall,
        "ms_per_step": 1000.0 * sum(r["wall_seconds"] for r in rows) / max(steps_total, 1),
        "avg_density_error": float(np.mean([r["avg_density_error"] for r in rows[1:]])) if len(rows) > 1 else 0.0,
        "max_density_error": float(np.max([r["max_density_error"] for r in rows[1:]])) if len(rows) > 1 else 0.0,
        "pressure_iterations": float(np.mean([r["pressure_iterations"] for r in rows[1:]])) if len(rows) > 1 else 0.0,
        "total_mass_drift": (rows[-1]["total_mass"] - rows[0]["total_mass"]) / rows[0]["total_mass"] if rows[0]["total_mass"] else 0.0,
    }
    summary_path.write_text(json.dumps(summary, indent=2) + "\n")
    return summary
