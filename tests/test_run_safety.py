"""Long-run safety through the command line: NaN / escape stop the run with one clear line and keep
every frame; Ctrl-C stops after the frame (exit 130) and resumes; SIGKILL loses at most the frame in
progress and resumes to the uninterrupted result; the progress bar."""

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest

from _rundir import ROOT, UNIFORM, assert_same_run, cli, clip_frame_files, metrics, run_cli, usd_frames, with_layout
from warp_asph.checkpoint import read_checkpoint
from warp_asph.cli import main
from warp_asph.runner import run_scene
from warp_asph.scene import load_scene
from warp_asph.simulation import Simulation

N_PARTICLES = 200  # of UNIFORM


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    d = tmp_path_factory.mktemp("full")
    (d / "s.toml").write_text(UNIFORM)
    run_scene(load_scene(d / "s.toml"), d / "full", device="cpu", log=None)
    return d / "full"


def _corrupt_after(monkeypatch, at_time, corrupt):
    real = Simulation.advance

    def advance(self, seconds):
        out = real(self, seconds)
        if self.time >= at_time - 1e-9:
            corrupt(self)
        return out

    monkeypatch.setattr(Simulation, "advance", advance)


def _nan_velocity(sim):
    v = sim.state.v.numpy()
    v[7] = np.nan
    sim.state.v.assign(v)


def _escape(sim):
    x = sim.state.x.numpy()
    x[7, 1] = sim.scene.simulation.domain_max[1] + 0.1
    sim.state.x.assign(x)


@pytest.mark.parametrize("corrupt,words", [(_nan_velocity, "NaN or inf"), (_escape, "left the domain")], ids=["nan", "escape"])
def test_invalid_state_stops_with_one_line_and_keeps_the_frames(tmp_path, capsys, monkeypatch, corrupt, words):
    scene = tmp_path / "s.toml"
    scene.write_text(UNIFORM)
    _corrupt_after(monkeypatch, 0.06, corrupt)  # frame 3 at 50 fps
    rc = main(["run", str(scene), "--device", "cpu", "--quiet"])
    assert rc == 3
    err = capsys.readouterr().err.strip().splitlines()
    err = [line for line in err if not line.startswith("Warp")]
    assert len(err) == 1, err
    assert words in err[0] and "frame 3," in err[0] and "time 0.06 s" in err[0] and f"{N_PARTICLES} particles" in err[0], err[0]
    assert "first id" in err[0]
    out = tmp_path / "s"
    frames = usd_frames(out / "fluid.usdc")
    assert sorted(frames) == [0, 1, 2]  # every frame before the failure, readable
    assert all(len(f["position"]) == N_PARTICLES and np.all(np.isfinite(f["position"])) for f in frames.values())
    assert [r["frame"] for r in metrics(out)] == [0, 1, 2]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and "frame 3," in summary["error"] and summary["last_frame"] == 2


def _start(scene_dir, out):
    return subprocess.Popen(cli("run", scene_dir / "s.toml", "--out", out, "--device", "cpu", "--quiet"),
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip


def _wait_for_lines(proc, path, n, timeout=120):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if path.is_file() and path.read_text().count("\n") >= n:
            return
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.005)
    raise AssertionError(f"{path} did not reach {n} lines")


def test_ctrl_c_stops_after_the_frame_and_resumes(tmp_path, uninterrupted):
    (tmp_path / "s.toml").write_text(UNIFORM)
    out = tmp_path / "run"
    proc = _start(tmp_path, out)
    _wait_for_lines(proc, out / "metrics.jsonl", 3)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "warp-asph resume" in err and "Traceback" not in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    last = summary["last_frame"]
    assert 2 <= last < 30
    # the frame in progress was finished: USD, metrics and checkpoint all end at the same frame
    assert sorted(usd_frames(out / "fluid.usdc")) == list(range(last + 1))
    assert [r["frame"] for r in metrics(out)] == list(range(last + 1))
    assert read_checkpoint(out).frame == last
    r = run_cli("resume", out, "--quiet")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"
    assert_same_run(uninterrupted, out)


@pytest.mark.parametrize("layout", ["single", "clips"])
def test_sigkill_loses_at_most_the_frame_in_progress(tmp_path, uninterrupted, layout):
    """Frames are written on the background thread (the default): a frame's metrics line is written
    once its USD frame is on disk, so every frame reported done is in the file that opens."""
    (tmp_path / "s.toml").write_text(with_layout(UNIFORM, layout))
    out = tmp_path / "run"
    proc = _start(tmp_path, out)
    _wait_for_lines(proc, out / "metrics.jsonl", 8)
    time.sleep(0.013)  # somewhere inside a later frame
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    rows = metrics(out)  # every line whole JSON
    done = [r["frame"] for r in rows]
    assert done == list(range(len(done)))
    usd = sorted(usd_frames(out / "fluid.usdc"))  # the file opens
    assert usd == list(range(len(usd)))
    # the USD frame is on disk before its metrics line is written: the USD file holds every completed frame
    assert usd[-1] >= done[-1] and usd[-1] <= done[-1] + 1
    if layout == "clips":  # frame file first, then the top-level that lists it; a save cut by the kill
        files = clip_frame_files(out, temps_allowed=1)  # leaves its temporary file (removed on resume)
        assert files == list(range(len(files))) and usd[-1] <= files[-1] <= usd[-1] + 1
    ckpt = read_checkpoint(out).frame
    assert ckpt <= done[-1] and ckpt % 5 == 0
    r = run_cli("resume", out, "--quiet")
    assert r.returncode == 0, r.stderr
    assert_same_run(uninterrupted, out)
    assert not [p.name for p in out.iterdir() if ".tmp" in p.name]  # a killed save's leftovers are gone
    if layout == "clips":
        assert clip_frame_files(out) == list(range(31))


def test_metrics_line_waits_for_the_background_writer(tmp_path):
    """With a disk slower than the simulation the background writer lags, and each frame's metrics
    line waits for it: when the worker starts writing frame k, metrics.jsonl holds exactly frames
    0..k-1; checkpoints wait for the queue, so the checkpoint never claims a frame not on disk."""
    from warp_asph.async_writer import BackgroundWriter
    from warp_asph.usd import FrameWriter, make_writer

    out = tmp_path / "run"
    seen = []

    class SlowDisk(FrameWriter):
        def __init__(self, inner):
            self.inner = inner

        def write_frame(self, frame, t, parts):
            lines = (out / "metrics.jsonl").read_text().splitlines()
            seen.append((frame, [json.loads(x)["frame"] for x in lines]))
            ckpt = out / "checkpoint.npz"
            if ckpt.exists():
                assert read_checkpoint(out).frame < frame
            time.sleep(0.03)
            self.inner.write_frame(frame, t, parts)

        def close(self):
            self.inner.close()

    (tmp_path / "s.toml").write_text(UNIFORM.replace("end_time = 0.6", "end_time = 0.2"))
    scene = load_scene(tmp_path / "s.toml")
    inner = make_writer(out / "fluid.usdc", fps=50, dimension=2)
    run_scene(scene, out, device="cpu", log=None, writer=BackgroundWriter(SlowDisk(inner), max_queued=2))
    assert [f for f, _ in seen] == list(range(11))
    for frame, lines in seen:
        assert lines == list(range(frame)), (frame, lines)
    assert [r["frame"] for r in metrics(out)] == list(range(11))
    assert sorted(usd_frames(out / "fluid.usdc")) == list(range(11))


def test_progress_bar(tmp_path, capsys):
    scene = tmp_path / "s.toml"
    scene.write_text(UNIFORM.replace("end_time = 0.6", "end_time = 0.06"))
    assert main(["run", str(scene), "--device", "cpu", "--progress"]) == 0
    cap = capsys.readouterr()
    bar = cap.err.replace("\r", "\n")
    assert "frame 3/3 100%" in bar and f"{N_PARTICLES} particles" in bar and "ms/step" in bar and "t=0.0600 s" in bar
    assert "<00:00]" in bar  # elapsed < ETA
    assert "frame 1/3 t=" not in cap.out  # the bar replaces the per-frame lines
    # stderr is not a terminal here: no bar unless forced; per-frame lines on stdout instead
    assert main(["run", str(scene), "--device", "cpu"]) == 0
    cap = capsys.readouterr()
    assert "%|" not in cap.err and "frame 3/3 t=0.0600s" in cap.out
    assert main(["run", str(scene), "--device", "cpu", "--quiet"]) == 0
    cap = capsys.readouterr()
    assert "%|" not in cap.err and cap.out.splitlines() == [cap.out.splitlines()[0]] and cap.out.startswith("done:")


def _deep_tank(tmp_path, relaxation, fps):
    scene = tmp_path / "deep.toml"
    scene.write_text(
        "[simulation]\ndimension = 2\ndomain_min = [0.0, 0.0]\ndomain_max = [1.2, 0.9]\ngravity = [0.0, -9.81]\n"
        f"end_time = 0.06\nfps = {fps}\n[fluid]\nspacing = 0.03\nviscosity = 0.3\ninitial_pressure = \"zero\"\n"
        f"[[fluid.block]]\nmin = [0.0, 0.0]\nmax = [1.2, 0.6]\n[solver]\nrelaxation = {relaxation}\n"
    )
    return scene


@pytest.mark.filterwarnings("ignore:neighbour lists overflowed")
def test_diverged_pressure_solve_stops_the_run(tmp_path, capsys):
    """A real divergence, not a corrupted state: Jacobi relaxation 1.0 on a tank 20 particles deep never
    converges.  Each solve hands back its best iterate and halves the next step
    (iisph.pressure_convergence_kernel), so there is no NaN, no escape and no blow-up to stop the run:
    it would crawl at dt_min (20,000 steps per 0.02 s frame, measured).  The runner stops it after
    the first frame whose steps all ended at max_iterations.  (Relaxation 0.8 diverged here until
    session 11; the best iterate now holds it, test_relaxation_08_deep_tank_holds.)  The tank
    starts from zero pressure: from its hydrostatic start it is at rest at once."""
    scene = _deep_tank(tmp_path, 1.0, 200)
    rc = main(["run", str(scene), "--device", "cpu", "--quiet"])
    assert rc == 3
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("Warp")]
    assert len(err) == 1, err
    assert "pressure solve diverged" in err[0] and "max_iterations" in err[0] and "frame 2," in err[0], err[0]
    out = tmp_path / "deep"
    assert [r["frame"] for r in metrics(out)] == [0, 1]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and "diverged" in summary["error"]


@pytest.mark.filterwarnings("ignore:neighbour lists overflowed")
def test_stalled_solve_at_dt_min_stops_the_run(tmp_path, capsys):
    """The same diverging tank in 0.02 s frames: the step halves after each unconverged solve and
    reaches dt_min (1e-6 s) within the first frame, which it would then have crawled through
    for 20,000 steps.  After solver.STALL_STEPS such steps at dt_min the loop stops and the run
    fails naming the stall (before session 25 it went on: the 2-D test tank at tolerance 0.001 %
    froze at dt_min within 30 steps)."""
    scene = _deep_tank(tmp_path, 1.0, 50)
    t0 = time.perf_counter()
    rc = main(["run", str(scene), "--device", "cpu", "--quiet"])
    assert rc == 3
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("Warp")]
    assert len(err) == 1, err
    assert "pressure solve diverged and stalled" in err[0] and "dt_min" in err[0] and "frame 1," in err[0] and "solver.tolerance" in err[0], err[0]
    assert time.perf_counter() - t0 < 120.0
    out = tmp_path / "deep"
    assert [r["frame"] for r in metrics(out)] == [0]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed" and "stalled" in summary["error"]


@pytest.mark.filterwarnings("ignore:neighbour lists overflowed")
def test_stalled_advance_warns_api_callers(tmp_path):
    """Simulation.advance stops early on the stall and says so (the CLI turns it into a failed run)."""
    from warp_asph import Simulation, load_scene

    sim = Simulation(load_scene(_deep_tank(tmp_path, 1.0, 50)), device="cpu")
    with pytest.warns(RuntimeWarning, match="pressure solve stalled"):
        steps = sim.advance(0.02)
    assert sim.time < 0.02 and all(s.iterations >= sim.scene.solver.max_iterations for s in steps[-10:])


def test_stall_count_carries_over_calls(tmp_path):
    """The stall run is counted over every step, not per call: a stall that straddles two frames
    (or two advance calls) is seen whole, and one converged step ends it."""
    from warp_asph import Simulation, load_scene
    from warp_asph.solver import STALL_STEPS, StepStats

    sim = Simulation(load_scene(_deep_tank(tmp_path, 0.5, 50)), device="cpu")
    cfg = sim.scene.solver
    capped = StepStats(cfg.dt_min, cfg.max_iterations, 0.01, 0.1)
    solver = sim.solver
    solver._count_stalls([capped] * (STALL_STEPS - 4))
    assert not solver.stalled
    solver._count_stalls([capped] * 4)
    assert solver.stalled
    solver._count_stalls([StepStats(cfg.dt_min, 3, 0.0005, 0.01)])
    assert not solver.stalled
    solver._count_stalls([StepStats(2 * cfg.dt_min, cfg.max_iterations, 0.01, 0.1)] * STALL_STEPS)
    assert not solver.stalled  # steps the control can still halve are not a stall


def test_relaxation_08_deep_tank_holds(tmp_path):
    """The scene whose solve diverged at relaxation 0.8 before session 11 (average density error 7,720 %
    in its third step): with the best iterate kept and the divergence stop, every frame ends within
    the tolerance on average and under 10 % at its worst particle (measured: 0.067 / 0.065 / 0.045 %
    on average, 9.2 / 6.5 / 2.8 % at most)."""
    scene = _deep_tank(tmp_path, 0.8, 50)
    assert main(["run", str(scene), "--device", "cpu", "--quiet"]) == 0
    rows = metrics(tmp_path / "deep")[1:]
    assert len(rows) == 3
    assert all(r["avg_density_error"] <= 0.001 for r in rows), [r["avg_density_error"] for r in rows]
    assert all(r["max_density_error"] < 0.1 for r in rows), [r["max_density_error"] for r in rows]
