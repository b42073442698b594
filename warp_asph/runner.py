"""Run a scene to disk: frames to a writer (USD), metrics.jsonl, checkpoints, a preview PNG.

The solver never sees files; this module owns the frame loop and I/O.

Long runs (issue 5):

- a progress bar on stderr (frame, simulated time, particles, ms per step, ETA)
  when stderr is a terminal, or per-frame log lines otherwise;
- Ctrl-C (SIGINT) stops after the current frame: the frame is written, then a
  checkpoint, then summary.json with ``"status": "interrupted"``
  (``EXIT_INTERRUPTED``); a second Ctrl-C aborts at once;
- NaN / inf, a particle outside the domain or a diverged pressure solve stops the run with
  ``SimulationFailure`` naming frame, time and particle count; the frames already
  written stay readable and summary.json says ``"status": "failed"``;
- a checkpoint (checkpoint.py) at frame 0, every ``output.checkpoint_every``
  frames, at the last frame and on Ctrl-C; ``resume_run`` continues from it to the
  same result as a run that was never stopped (bit-identical on the CPU).

Order of the writes of one frame: USD frame, metrics line, checkpoint.  With
``write_in_background`` the USD frame is only queued there (at most 2 frames wait),
and a checkpoint first waits until every queued frame is on disk (``writer.flush``),
so a checkpoint never claims frames that are not written.  Every USD save is atomic
(temporary file, then rename), so a kill at any point loses at most the frames in
progress, and a resume re-simulates from the checkpoint: metrics.jsonl is rewritten
from the checkpoint's rows and the USD frames after the checkpoint are dropped
before they are written again.
"""

from __future__ import annotations

import json
import math
import os
import signal
import sys
import threading
import time
import warnings
from pathlib import Path

import numpy as np

from .checkpoint import CHECKPOINT_NAME, Checkpoint, checked_scene_doc, read_checkpoint, write_checkpoint
from .scene import Scene
from .simulation import Simulation, StallWarning
from .solver import STALL_STEPS
from .usd import LARGE_SINGLE_LAYER_BYTES, FrameWriter, NullWriter, estimated_single_layer_bytes, make_writer

#: exit code of a run stopped by Ctrl-C (128 + SIGINT, the shell's convention)
EXIT_INTERRUPTED = 130


#: a step whose average density error exceeds max(DIVERGED_ERROR, DIVERGED_TOLERANCES x tolerance)
#: stops the run: no incompressible step ends 10 % compressed on average (the violent geyser of
#: benchmarks/stability_map.py stays under 1 % where the default holds; a solve that diverged,
#: relaxation 0.8 on a deep tank, ended one step at 7,720 %)
DIVERGED_ERROR = 0.1
DIVERGED_TOLERANCES = 20.0
#: a frame of at least this many steps whose pressure solves all stopped at max_iterations stops the run
UNCONVERGED_STEPS = 10


class SimulationFailure(RuntimeError):
    """The run became invalid (NaN / inf, particles outside the domain); frames written so far are kept."""


# ---------------------------------------------------------------------------
class RunControl:
    """Stop requests for a running ``run_scene``: Ctrl-C, or a caller's ``request_stop``.

    ``stop_after_frame``: stop (as if by Ctrl-C) once this frame is written.
    """

    def __init__(self, stop_after_frame: int | None = None):
        self.stop_requested = False
        self.stop_after_frame = stop_after_frame

    def request_stop(self) -> None:
        self.stop_requested = True

    def should_stop(self, frame: int) -> bool:
        return self.stop_requested or (self.stop_after_frame is not None and frame >= self.stop_after_frame)


class _SigintStops:
    """While active, the first SIGINT asks ``control`` to stop after the frame; the second aborts."""

    def __init__(self, control: RunControl, say):
        self.control = control
        self.say = say
        self.previous = None

    def _handler(self, signum, frame):
        if self.control.stop_requested:
            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt
        self.control.request_stop()
        self.say("interrupt: stopping after the current frame (Ctrl-C again to abort at once)")

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            self.previous = signal.signal(signal.SIGINT, self._handler)
        return self

    def __exit__(self, *exc):
        if self.previous is not None:
            signal.signal(signal.SIGINT, self.previous)


class Progress:
    """A tqdm bar on stderr (frame, simulated time, particles, ms/step, ETA), or log lines.

    ``bar``: True = always, False = never, None = when stderr is a terminal.
    Without a bar, ``log`` (if not None) gets one line per frame.
    """

    def __init__(self, n_frames: int, first_frame: int, *, bar: bool | None, log):
        self.log = log
        self.n_frames = n_frames
        self.bar = None
        if bar is None:
            bar = log is not None and sys.stderr.isatty()
        if bar:
            try:
                from tqdm import tqdm
            except ImportError:  # a declared dependency; a bare environment still runs, with log lines
                tqdm = None
            if tqdm is not None:
                self.bar = tqdm(
                    total=n_frames,
                    initial=first_frame,
                    unit="frame",
                    file=sys.stderr,
                    dynamic_ncols=True,
                    bar_format="frame {n}/{total} {percentage:3.0f}%|{bar}| {desc} [{elapsed}<{remaining}]",
                )

    def frame(self, frame: int, sim_time: float, row: dict) -> None:
        ms = 1000.0 * row["wall_seconds"] / max(row["steps"], 1)
        if self.bar is not None:
            self.bar.set_description_str(f"t={sim_time:.4f} s, {row['particles']} particles, {ms:.1f} ms/step", refresh=False)
            self.bar.update(1)
        elif self.log:
            self.log(
                f"frame {frame}/{self.n_frames} t={sim_time:.4f}s particles={row['particles']} steps={row['steps']} "
                f"iter={row['pressure_iterations']:.1f} err={row['avg_density_error']:.2e} {ms:.1f} ms/step"
            )

    def say(self, message: str) -> None:
        """A message that must not garble the bar (stderr)."""
        if self.bar is not None:
            self.bar.write(message, file=sys.stderr)
        else:
            print(message, file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


# ---------------------------------------------------------------------------
def make_frame_writer(scene: Scene, out: Path, *, resume_from_frame: int | None = None, say=None) -> FrameWriter:
    """The frame writer of a run (the one place where it is constructed): ``[output]`` layout
    ("single" | "clips"), on a background thread if ``write_in_background``.

    ``resume_from_frame``: continue the existing output after that frame (the frames after
    it are dropped; the resumed run writes them again).  A single-layer file that no longer
    opens is moved aside to ``NAME.broken`` and a new one started, so the run still
    completes; ``say`` reports it.  (Every save is atomic, so a kill does not damage the
    file; this covers files damaged otherwise, or written by an older version.)
    """
    if not scene.output.usd:
        return NullWriter()
    path = out / scene.output.usd
    ou = scene.output

    def writer(resume):
        return make_writer(path, layout=ou.layout, background=ou.write_in_background, fps=scene.simulation.fps,
                           dimension=scene.dimension, schema=ou.schema, resume_from_frame=resume)  # fmt: skip

    if resume_from_frame is None:
        return writer(None)
    try:
        return writer(resume_from_frame)
    except Exception as e:  # pxr raises Tf.ErrorException for a damaged layer
        if ou.layout != "single" or not path.is_file():
            raise  # the clips writer opens no existing layer; a fresh one would delete the kept frames
        broken = path.with_name(path.name + ".broken")
        os.replace(path, broken)
        (say or print)(
            f"warning: {path} does not open ({str(e).strip().splitlines()[-1][:200]}); moved to {broken.name}, "
            f"the new file holds the frames after {resume_from_frame} only"
        )
        return writer(None)


def large_single_layer_note(scene: Scene, n_particles: int, n_frames: int) -> str | None:
    """One line recommending ``layout = "clips"`` when a single-layer file would be large.

    Every save of the single layout rewrites the whole file (that keeps it valid through a
    kill), so its cost per frame grows with the frames written; the clips layout's does not.
    """
    ou = scene.output
    if not ou.usd or ou.layout != "single":
        return None
    size = estimated_single_layer_bytes(n_particles, n_frames + 1, ou.schema)
    if size <= LARGE_SINGLE_LAYER_BYTES:
        return None
    return (
        f"note: {ou.usd} will be about {size / 1024**3:.1f} GB ({n_particles} particles x {n_frames + 1} frames), "
        f'rewritten whole at every frame; set [output] layout = "clips" for a per-frame cost that does not grow'
    )


class _MetricsLog:
    """metrics.jsonl: a frame's line is written once the frame is both simulated (its row
    is added) and on disk (the writer reports it), in frame order.

    So a line in metrics.jsonl always means that the frame is in the USD output, also with
    a background writer whose frames reach the disk after the simulation has moved on.
    ``frame_on_disk`` may be called from the writer's worker thread.
    """

    def __init__(self, fh):
        self.fh = fh
        self.pending: list[dict] = []
        self.on_disk: set[int] = set()
        self.lock = threading.Lock()

    def add(self, row: dict) -> None:
        with self.lock:
            self.pending.append(row)
            self._write()

    def frame_on_disk(self, frame: int) -> None:
        with self.lock:
            self.on_disk.add(int(frame))
            self._write()

    def _write(self) -> None:
        n = 0
        while n < len(self.pending) and self.pending[n]["frame"] in self.on_disk:
            self.on_disk.discard(self.pending[n]["frame"])
            n += 1
        if n:
            self.fh.writelines(json.dumps(r) + "\n" for r in self.pending[:n])
            self.fh.flush()
            del self.pending[:n]


def _report_frames_on_disk(writer: FrameWriter, callback) -> bool:
    """Have a background writer call ``callback(frame)`` once each frame is on disk; False
    for a synchronous writer (its frames are on disk when ``write_frame`` returns)."""
    from .async_writer import BackgroundWriter

    if isinstance(writer, BackgroundWriter) and writer.on_written is None:
        writer.on_written = callback
        return True
    return False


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
        # emitters / outflow: total_mass(frame) = total_mass(previous frame) + emitted_mass - removed_mass
        "emitted": int(sum(s.emitted for s in steps)),
        "removed": int(sum(s.removed for s in steps)),
        "emitted_mass": float(sum(s.emitted_mass for s in steps)),
        "removed_mass": float(sum(s.removed_mass for s in steps)),
        "mass_min": float(np.min(sim.state.numpy("m"))) if n else 0.0,
        "mass_max": float(np.max(sim.state.numpy("m"))) if n else 0.0,
    }


def check_state(sim: Simulation, parts: dict, frame: int, steps=()) -> None:
    """Raise SimulationFailure naming frame, time and particle count if the state is invalid."""
    sc = sim.scene.simulation
    pos, vel = parts["position"], parts["velocity"]
    n = len(pos)
    where = f"frame {frame}, time {sim.time:.6g} s, {n} particles"
    if any(not math.isfinite(s.avg_density_error) for s in steps):
        raise SimulationFailure(f"NaN or inf in the pressure solve at {where}")
    tol = sim.scene.solver.tolerance
    # the solve first: it is the cause where positions went bad after it
    worst = max((s.avg_density_error for s in steps), default=0.0)
    if worst > max(DIVERGED_ERROR, DIVERGED_TOLERANCES * tol):
        # the walls clamp every particle back into the box, so a diverged solve leaves no NaN
        # and no escape behind, only a collapsed state written as if it were fluid
        raise SimulationFailure(
            f"the pressure solve diverged: average density error {100 * worst:.3g} % in a step "
            f"(tolerance {100 * tol:.3g} %) at {where}; a smaller solver.cfl or solver.relaxation may hold"
        )
    cap = sim.scene.solver.max_iterations
    if sim.solver.stalled:
        # the loop stopped before the frame's end (solver.STALL_STEPS): the step is at dt_min
        # and still no solve converges, so nothing but a changed scene lets the run go on
        raise SimulationFailure(
            f"the pressure solve diverged and stalled: the last {STALL_STEPS} steps before {where} were at dt_min "
            f"{sim.scene.solver.dt_min:g} s and each stopped at max_iterations {cap}; "
            f"a larger solver.tolerance, or a smaller solver.cfl or solver.relaxation, may hold"
        )
    # a solve that diverges hands back its best iterate and halves the next step
    # (iisph.pressure_convergence_kernel), so a run that cannot converge does not blow up: it
    # crawls at dt_min with every solve at max_iterations (relaxation 1.0 on a deep tank:
    # 20,000 steps per 0.02 s frame).  A frame of only such steps stops it, and so does a stall
    # at dt_min (above; the device loop stops there).
    if len(steps) >= UNCONVERGED_STEPS and all(s.iterations >= cap for s in steps):
        raise SimulationFailure(
            f"the pressure solve diverged: none of the {len(steps)} steps before {where} converged "
            f"(each stopped at max_iterations {cap}); "
            f"a larger solver.tolerance, or a smaller solver.cfl or solver.relaxation, may hold"
        )
    bad = ~(np.all(np.isfinite(pos), axis=1) & np.all(np.isfinite(vel), axis=1))
    if np.any(bad):
        first = int(parts["id"][np.argmax(bad)])
        raise SimulationFailure(f"NaN or inf in the positions or velocities of {int(np.sum(bad))} particles (first id {first}) at {where}")
    lo, hi = np.array(sc.domain_min), np.array(sc.domain_max)
    out = np.any((pos < lo) | (pos > hi), axis=1)
    if np.any(out):
        first = int(parts["id"][np.argmax(out)])
        raise SimulationFailure(f"{int(np.sum(out))} particles left the domain (first id {first}) at {where}")


def _write_lines_atomically(path: Path, rows: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as fh:
        fh.writelines(json.dumps(r) + "\n" for r in rows)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def _summary(scene, sim, rows, n_frames, wall, status, **extra) -> dict:
    steps_total = sum(r["steps"] for r in rows)
    later = rows[1:]
    return {
        "status": status,
        "scene": str(scene.path) if scene.path else None,
        "device": str(sim.device),
        "frames": n_frames,
        "last_frame": rows[-1]["frame"] if rows else None,
        "end_time": sim.time,
        "particles": sim.particle_count,
        "steps": steps_total,
        "wall_seconds": wall,
        "ms_per_step": 1000.0 * sum(r["wall_seconds"] for r in rows) / max(steps_total, 1),
        "avg_density_error": float(np.mean([r["avg_density_error"] for r in later])) if later else 0.0,
        "max_density_error": float(np.max([r["max_density_error"] for r in later])) if later else 0.0,
        "pressure_iterations": float(np.mean([r["pressure_iterations"] for r in later])) if later else 0.0,
        "total_mass_drift": (rows[-1]["total_mass"] - rows[0]["total_mass"]) / rows[0]["total_mass"] if rows and rows[0]["total_mass"] else 0.0,
        **extra,
    }


# ---------------------------------------------------------------------------
def run_scene(
    scene: Scene,
    out_dir,
    *,
    device=None,
    end_time: float | None = None,
    writer: FrameWriter | None = None,
    log=print,
    progress: bool | None = None,
    control: RunControl | None = None,
) -> dict:
    """Simulate ``scene`` to ``end_time`` (default: the scene's) and write its outputs into ``out_dir``.

    Returns the summary (also written to summary.json); ``summary["status"]`` is
    "completed" or "interrupted" (Ctrl-C / ``control``).  Raises SimulationFailure.
    """
    out = Path(out_dir)
    end_time = scene.simulation.end_time if end_time is None else float(end_time)
    n_frames = max(1, int(math.ceil(end_time * scene.simulation.fps - 1e-6)))
    scene_doc = checked_scene_doc(scene) if scene.output.checkpoint_every else None
    out.mkdir(parents=True, exist_ok=True)
    # a stale checkpoint or summary must not make this run resumable as another one, or look finished
    for stale in (out / "summary.json", out / CHECKPOINT_NAME):
        if stale.exists():
            stale.unlink()
    sim = Simulation(scene, device=device)
    return _frame_loop(scene, sim, out, n_frames=n_frames, end_time=end_time, scene_doc=scene_doc,
                       rows=[], start_frame=0, wall_before=0.0, writer=writer, log=log, progress=progress,
                       control=control, extra={})  # fmt: skip


def resume_run(
    out_dir,
    *,
    device=None,
    writer: FrameWriter | None = None,
    log=print,
    progress: bool | None = None,
    control: RunControl | None = None,
    checkpoint: Checkpoint | None = None,
) -> dict:
    """Continue the run in ``out_dir`` from its checkpoint (device: the checkpoint's unless given).

    Raises checkpoint.CheckpointError (no / unreadable checkpoint), SimulationFailure.
    """
    out = Path(out_dir)
    ckpt = read_checkpoint(out) if checkpoint is None else checkpoint
    scene = ckpt.scene()
    summary_path = out / "summary.json"
    if summary_path.exists():
        summary_path.unlink()
    sim = Simulation(scene, device=ckpt.device if device is None else device, saved=ckpt.state)
    rows = list(ckpt.metrics[: ckpt.frame + 1])
    # metrics.jsonl = the checkpoint's rows: lines of frames re-simulated below (or cut by a kill) go
    _write_lines_atomically(out / "metrics.jsonl", rows)
    resumed = list(ckpt.extra.get("resumed_from_frames", [])) + [ckpt.frame]
    return _frame_loop(scene, sim, out, n_frames=ckpt.n_frames, end_time=ckpt.end_time, scene_doc=ckpt.scene_doc,
                       rows=rows, start_frame=ckpt.frame + 1, wall_before=ckpt.wall_seconds, writer=writer, log=log,
                       progress=progress, control=control, extra={"resumed_from_frames": resumed})  # fmt: skip


def _frame_loop(scene, sim, out, *, n_frames, end_time, scene_doc, rows, start_frame, wall_before, writer, log,
                progress, control, extra) -> dict:  # fmt: skip
    fps = scene.simulation.fps
    every = scene.output.checkpoint_every
    control = RunControl() if control is None else control
    metrics_path = out / "metrics.jsonl"
    t_start = time.perf_counter()
    bar = Progress(n_frames, max(start_frame - 1, 0), bar=progress, log=log)
    if writer is None:
        try:
            writer = make_frame_writer(scene, out, resume_from_frame=start_frame - 1 if start_frame > 0 else None, say=bar.say)
        except BaseException:
            bar.close()
            raise
        note = large_single_layer_note(scene, sim.particle_count, n_frames)
        if note:
            bar.say(note)

    def checkpoint(frame: int) -> None:
        writer.flush()  # the checkpoint must not claim frames that are not on disk yet
        write_checkpoint(out, Checkpoint(
            frame=frame, n_frames=n_frames, end_time=end_time, scene_doc=scene_doc,
            scene_path=str(scene.path) if scene.path else None, device=str(sim.device), metrics=rows,
            state=sim.state_dict(), wall_seconds=wall_before + time.perf_counter() - t_start, extra=extra,
        ))  # fmt: skip

    status = "completed"
    parts = sim.particles()
    mf = open(metrics_path, "a" if start_frame > 0 else "w")
    mlog = _MetricsLog(mf)
    reports = _report_frames_on_disk(writer, mlog.frame_on_disk)
    try:
        with _SigintStops(control, bar.say):

            def emit(row: dict) -> None:
                rows.append(row)
                mlog.add(row)
                if not reports:  # a synchronous writer: the frame is on disk once write_frame returns
                    mlog.frame_on_disk(row["frame"])

            last_checkpoint = start_frame - 1
            if start_frame == 0:
                writer.write_frame(0, 0.0, parts)
                emit(frame_metrics(sim, 0, [], 0.0))
                if every:
                    checkpoint(0)
                last_checkpoint, start_frame = 0, 1
            for frame in range(start_frame, n_frames + 1):
                if control.should_stop(frame - 1):
                    break
                t0 = time.perf_counter()
                target = min(frame / fps, end_time)
                with warnings.catch_warnings():
                    # check_state below fails the run with its one line instead
                    warnings.simplefilter("ignore", StallWarning)
                    steps = sim.advance(target - sim.time)
                parts = sim.particles()
                try:
                    check_state(sim, parts, frame, steps)
                except SimulationFailure as e:
                    wall = wall_before + time.perf_counter() - t_start
                    summary = _summary(scene, sim, rows, n_frames, wall, "failed", error=str(e), **extra)
                    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
                    raise
                writer.write_frame(frame, sim.time, parts)
                emit(frame_metrics(sim, frame, steps, time.perf_counter() - t0))
                if every and (frame % every == 0 or frame == n_frames):
                    checkpoint(frame)
                    last_checkpoint = frame
                bar.frame(frame, sim.time, rows[-1])
            last = rows[-1]["frame"]
            if last < n_frames:  # stopped: Ctrl-C or control
                status = "interrupted"
                if every and last_checkpoint != last:
                    checkpoint(last)
    finally:
        bar.close()
        try:
            writer.close()  # writes the queued frames (and so their metrics lines)
        finally:
            mf.close()
    if scene.output.preview:
        from .preview import write_preview_png

        write_preview_png(
            out / "preview.png",
            parts,
            dimension=scene.dimension,
            domain_min=scene.simulation.domain_min,
            domain_max=scene.simulation.domain_max,
        )
    wall = wall_before + time.perf_counter() - t_start
    summary = _summary(scene, sim, rows, n_frames, wall, status, **extra)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
