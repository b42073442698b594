"""Command line.

``warp-asph run SCENE.toml [--out DIR] [--device cpu|cuda:0] [--end-time SECONDS] [--quiet] [--progress]``
``warp-asph resume DIR [--device cpu|cuda:0] [--quiet] [--progress]``
``warp-asph preview DIR [--frames all|N..M] [--size WxH] [--fps FPS] [--device D] [--no-video]``

Exit codes: 0 done; 2 bad input (one line naming the key and the problem; no
traceback, and no output folder is created before the scene has been validated);
3 the simulation failed (NaN / inf, a particle outside the domain: one line naming
frame, time and particle count; every frame already written is kept); 130
interrupted by Ctrl-C (the current frame is finished and written, then a
checkpoint: ``warp-asph resume DIR`` continues).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)


def _bad(key: str, problem: str) -> None:
    print(f"error: {key}: {problem}", file=sys.stderr)
    sys.exit(2)


def _parse(argv):
    ap = _Parser(prog="warp-asph", description="Adaptive incompressible SPH liquids on NVIDIA Warp")
    sub = ap.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="simulate a scene file")
    run.add_argument("scene", help="scene file (TOML)")
    run.add_argument("--out", help="output folder (default: a folder named after the scene beside it)")
    run.add_argument("--device", default=None, help="cpu or cuda:N (default: Warp's preferred device)")
    run.add_argument("--end-time", type=str, default=None, help="simulated seconds (default: the scene's end_time)")
    res = sub.add_parser("resume", help="continue a run from the checkpoint in its output folder")
    res.add_argument("dir", help="output folder of the run (holds checkpoint.npz)")
    res.add_argument("--device", default=None, help="cpu or cuda:N (default: the device the run used)")
    for p in (run, res):
        p.add_argument("--quiet", action="store_true", help="no progress bar and no per-frame log")
        p.add_argument("--progress", action="store_true", help="show the progress bar even when stderr is not a terminal")
    pv = sub.add_parser("preview", help="render a run folder's frames to DIR/preview/frame.NNNN.png and DIR/preview.mp4")
    pv.add_argument("dir", help="run folder (what `warp-asph run` wrote)")
    pv.add_argument("--frames", default="all", help="all (default), N or N..M (frame numbers, inclusive)")
    pv.add_argument("--size", default=None, help="WIDTHxHEIGHT in pixels (default 1280 wide; 2-D: height from the domain, 3-D: 720)")
    pv.add_argument("--fps", default=None, help="video frames per second (default: the run's)")
    pv.add_argument("--device", default=None, help="cpu or cuda:N (default: Warp's preferred device)")
    pv.add_argument("--no-video", action="store_true", help="PNGs only, no MP4")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = _parse(sys.argv[1:] if argv is None else argv)
    if args.command == "run":
        return _run(args)
    if args.command == "resume":
        return _resume(args)
    if args.command == "preview":
        return _preview(args)
    return 2


def _init_warp(device):
    """Initialise Warp quietly and check ``device`` (exit 2 if it is not here)."""
    import warp as wp

    wp.config.log_level = 30  # warnings only: no banner, no per-module load lines
    wp.init()
    if device is not None:
        names = [str(d) for d in wp.get_devices()] + ["cuda"] * wp.is_cuda_available()
        if device not in names:
            _bad("--device", f"{device!r} is not available here (available: {', '.join(str(d) for d in wp.get_devices())})")


def _progress(args):
    return False if args.quiet else (True if args.progress else None)


def _finish(call, out) -> int:
    """Run ``call()`` (run_scene / resume_run); map its outcome to the exit code and one line."""
    from .runner import EXIT_INTERRUPTED, SimulationFailure

    try:
        summary = call()
    except SimulationFailure as e:
        print(f"error: simulation failed: {e}; the frames before it are kept in {out}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"aborted; the frames written so far are kept in {out}", file=sys.stderr)
        return EXIT_INTERRUPTED
    if summary["status"] == "interrupted":
        print(
            f"interrupted after frame {summary['last_frame']} of {summary['frames']}; continue with: warp-asph resume {out}",
            file=sys.stderr,
        )
        return EXIT_INTERRUPTED
    print(
        f"done: {summary['frames']} frames, {summary['particles']} particles, {summary['steps']} steps, "
        f"{summary['ms_per_step']:.1f} ms/step, avg density error {summary['avg_density_error']:.2e} -> {out}"
    )
    return 0


def _resume(args) -> int:
    from .checkpoint import CheckpointError, read_checkpoint
    from .scene import SceneError

    out = Path(args.dir)
    try:
        ckpt = read_checkpoint(out)
        ckpt.scene()
    except CheckpointError as e:
        _bad(e.key, e.problem)
    except SceneError as e:
        _bad(f"{out}: checkpoint scene: {e.key}", e.problem)
    device = args.device if args.device is not None else ckpt.device
    _init_warp(device)
    from .runner import resume_run

    log = None if args.quiet else print
    return _finish(lambda: resume_run(out, device=device, log=log, progress=_progress(args), checkpoint=ckpt), out)


def _run(args) -> int:
    from .scene import SceneError, check_memory, load_scene

    end_time = None
    if args.end_time is not None:
        try:
            end_time = float(args.end_time)
        except ValueError:
            _bad("--end-time", f"must be a number of seconds, got {args.end_time!r}")
        if not math.isfinite(end_time) or end_time <= 0:
            _bad("--end-time", f"must be a positive number of seconds, got {args.end_time!r}")
    try:
        scene = load_scene(args.scene)
    except SceneError as e:
        _bad(e.key, e.problem)
    device = args.device
    _init_warp(device)
    try:
        check_memory(scene, device)  # before anything is allocated or written
    except SceneError as e:
        _bad(e.key, e.problem)
    out = Path(args.out) if args.out else Path(args.scene).with_suffix("")
    if out.exists() and not out.is_dir():
        _bad("--out", f"{out} exists and is not a folder")
    from .runner import run_scene

    log = None if args.quiet else print
    return _finish(lambda: run_scene(scene, out, device=device, end_time=end_time, log=log, progress=_progress(args)), out)


def _preview(args) -> int:
    from .preview import PreviewError, preview_run

    try:
        preview_run(args.dir, frames=args.frames, size=args.size, fps=args.fps, device=args.device, video=not args.no_video)
    except PreviewError as e:
        _bad(e.key, e.problem)
    except (RuntimeError, OSError) as e:  # ffmpeg failed, or a file could not be written; the PNGs are kept
        print(f"error: {e}; the PNGs are kept in {Path(args.dir) / 'preview'}", file=sys.stderr)
        return 3
    return 0


if __name__ == "__main__":
    sys.exit(main())
