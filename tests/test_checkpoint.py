"""Checkpoints and resume: the whole state is saved, and a stopped-and-resumed run equals an
uninterrupted one bit for bit on the CPU (final state, every USD frame, metrics.jsonl)."""

import shutil
import tomllib

import numpy as np
import pytest

from _rundir import ADAPTIVE, ROOT, UNIFORM, assert_same_run, checkpoint_state, clip_frame_files, metrics, usd_frames, with_layout
from warp_asph import checkpoint as ckpt_mod
from warp_asph.checkpoint import CHECKPOINT_NAME, Checkpoint, CheckpointError, read_checkpoint, scene_to_doc, write_checkpoint
from warp_asph.cli import main
from warp_asph.particles import FIELDS
from warp_asph.runner import RunControl, resume_run, run_scene
from warp_asph.scene import SceneError, load_scene, parse_scene
from warp_asph.simulation import Simulation

DEVICE = "cpu"  # bit-identity is promised on the CPU


def scene_of(text, tmp_path, name="s"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text)
    return load_scene(path)


@pytest.fixture(scope="module")
def uniform_full(tmp_path_factory):
    d = tmp_path_factory.mktemp("uniform")
    s = run_scene(scene_of(UNIFORM, d), d / "full", device=DEVICE, log=None)
    assert s["status"] == "completed" and s["frames"] == 30
    return d / "full"


@pytest.fixture(scope="module")
def adaptive_full(tmp_path_factory):
    d = tmp_path_factory.mktemp("adaptive")
    s = run_scene(scene_of(ADAPTIVE, d), d / "full", device=DEVICE, log=None)
    assert s["status"] == "completed" and s["frames"] == 10
    return d / "full"


# ---------------------------------------------------------------------------
@pytest.mark.parametrize("example", ["dam_break_2d.toml", "dam_break_2d_adaptive.toml", "dam_break_3d_adaptive.toml", "elliptical_drop_2d.toml"])
def test_scene_document_round_trip(example):
    """The scene stored in a checkpoint parses back to the same scene (resume needs no scene file)."""
    scene = load_scene(ROOT / "examples" / example)
    assert parse_scene(scene_to_doc(scene), scene.path) == scene


@pytest.mark.parametrize("value,word", [("-1", ">= 0"), ("2.5", "integer"), ('"10"', "number")])
def test_checkpoint_every_validated(tmp_path, capsys, value, word):
    text = UNIFORM.replace("checkpoint_every = 5", f"checkpoint_every = {value}")
    with pytest.raises(SceneError) as e:
        parse_scene(tomllib.loads(text))
    assert e.value.key == "output.checkpoint_every" and word in e.value.problem
    scene = tmp_path / "bad.toml"
    scene.write_text(text)
    with pytest.raises(SystemExit) as ex:
        main(["run", str(scene), "--device", DEVICE])
    assert ex.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "output.checkpoint_every" in err


def test_checkpoint_every_default_and_off():
    base = tomllib.loads(UNIFORM.replace("checkpoint_every = 5\n", ""))
    assert parse_scene(base).output.checkpoint_every == 10
    base["output"]["checkpoint_every"] = 0
    assert parse_scene(base).output.checkpoint_every == 0


def test_state_dict_holds_every_persistent_field(tmp_path):
    """The saved state is built from the FIELDS registry: a new persistent field cannot be missed."""
    sim = Simulation(parse_scene(tomllib.loads(ADAPTIVE)), device=DEVICE)
    sim.advance(0.02)
    state = sim.state_dict()
    persistent = {f.name for f in FIELDS if f.persistent}
    assert {k[len("particle.") :] for k in state if k.startswith("particle.")} == persistent
    for name in persistent:
        assert len(state[f"particle.{name}"]) == sim.particle_count  # n rows, not the capacity
    for key in ("next_id", "time", "step_count", "model.h_max", "solver.grid_valid", "adaptivity.seed", "adaptivity.step_index", "adaptivity.h_max"):
        assert key in state
    del state["particle.split_wait"]
    with pytest.raises(ValueError, match="split_wait"):
        Simulation(sim.scene, device=DEVICE, saved=state)


def test_restored_simulation_equals_the_saved_one():
    """Simulation(saved=state_dict()) reproduces the arrays, counters and the step that follows."""
    scene = parse_scene(tomllib.loads(ADAPTIVE))
    a = Simulation(scene, device=DEVICE)
    a.advance(0.06)
    b = Simulation(scene, device=DEVICE, saved=a.state_dict())
    sa, sb = a.state_dict(), b.state_dict()
    assert sorted(sa) == sorted(sb)
    for k in sa:
        assert np.array_equal(sa[k], sb[k]), k
    a.advance(0.04)
    b.advance(0.04)
    for name in ("x", "v", "m", "id", "h", "phi"):
        assert np.array_equal(a.state.numpy(name), b.state.numpy(name)), name
    assert a.time == b.time and a.step_count == b.step_count


# ---------------------------------------------------------------------------
@pytest.mark.parametrize("layout", ["single", "clips"])
def test_resume_uniform_bit_identical(tmp_path, uniform_full, layout):
    """30 frames uninterrupted == stopped after frame 12 (checkpoint_every = 5: the stop writes its own) + resume.
    The clips run is compared with the uninterrupted single-layer run: the composed stages are equal."""
    scene = scene_of(with_layout(UNIFORM, layout), tmp_path)
    out = tmp_path / "stopped"
    s = run_scene(scene, out, device=DEVICE, log=None, control=RunControl(stop_after_frame=12))
    assert s["status"] == "interrupted" and s["last_frame"] == 12
    assert read_checkpoint(out).frame == 12
    assert sorted(usd_frames(out / "fluid.usdc")) == list(range(13))
    assert [r["frame"] for r in metrics(out)] == list(range(13))
    if layout == "clips":
        assert clip_frame_files(out) == list(range(13))
    s = resume_run(out, log=None)
    assert s["status"] == "completed" and s["resumed_from_frames"] == [12]
    assert_same_run(uniform_full, out)
    if layout == "clips":
        assert clip_frame_files(out) == list(range(31))


def test_resume_adaptive_bit_identical(tmp_path, adaptive_full):
    """Adaptive (splits after the stop: the split rotations' RNG counter must be restored).

    Stopped after frame 1, before the column's burst of splits in frame 2 (about 30; the later
    frames split a few particles or none, depending on the particle order)."""
    rows = metrics(adaptive_full)
    assert sum(r["splits"] for r in rows[2:]) > 10  # the resumed part does split
    scene = scene_of(ADAPTIVE, tmp_path)
    out = tmp_path / "stopped"
    s = run_scene(scene, out, device=DEVICE, log=None, control=RunControl(stop_after_frame=1))
    assert s["status"] == "interrupted" and read_checkpoint(out).frame == 1
    resume_run(out, log=None)
    assert_same_run(adaptive_full, out)


@pytest.mark.parametrize("layout", ["single", "clips"])
def test_resume_after_crash_rewrites_the_frames_after_the_checkpoint(tmp_path, monkeypatch, uniform_full, layout):
    """A crash after frame 13 with the last checkpoint at frame 10: frames 11-13 are in the USD output and
    metrics.jsonl; resume drops them, simulates them again, and the result equals the uninterrupted run
    (no duplicate or missing metrics line)."""
    out = tmp_path / "crashed"
    saved = tmp_path / "checkpoint_at_10.npz"
    real_write = ckpt_mod.write_checkpoint

    def keep_frame_10(out_dir, ckpt, **kw):
        path = real_write(out_dir, ckpt, **kw)
        if ckpt.frame == 10:
            shutil.copy(path, saved)
        return path

    monkeypatch.setattr("warp_asph.runner.write_checkpoint", keep_frame_10)
    scene = scene_of(with_layout(UNIFORM, layout), tmp_path)
    run_scene(scene, out, device=DEVICE, log=None, control=RunControl(stop_after_frame=13))
    monkeypatch.undo()
    shutil.copy(saved, out / CHECKPOINT_NAME)  # as if killed after frame 13, before the next checkpoint
    (out / "summary.json").unlink()
    assert sorted(usd_frames(out / "fluid.usdc")) == list(range(14))
    assert len(metrics(out)) == 14
    if layout == "clips":
        assert clip_frame_files(out) == list(range(14))
    s = resume_run(out, log=None)
    assert s["resumed_from_frames"] == [10]
    assert_same_run(uniform_full, out)
    if layout == "clips":
        assert clip_frame_files(out) == list(range(31))


def test_resume_of_a_finished_run_changes_nothing(tmp_path, uniform_full):
    out = tmp_path / "copy"
    shutil.copytree(uniform_full, out)
    s = resume_run(out, log=None)
    assert s["status"] == "completed" and s["resumed_from_frames"] == [30]
    assert_same_run(uniform_full, out)


# ---------------------------------------------------------------------------
def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    """A failure (or kill) while the new checkpoint is written leaves the previous one whole."""
    state = {"x": np.arange(6, dtype=np.float32)}
    doc = tomllib.loads(UNIFORM)
    write_checkpoint(tmp_path, Checkpoint(frame=5, n_frames=30, end_time=0.6, scene_doc=doc, scene_path=None, device="cpu", metrics=[], state=state))

    def dies_half_way(fh, **arrays):
        fh.write(b"PK\x03\x04 half a zip")
        raise OSError("killed")

    monkeypatch.setattr(ckpt_mod.np, "savez", dies_half_way)
    with pytest.raises(OSError):
        write_checkpoint(tmp_path, Checkpoint(frame=10, n_frames=30, end_time=0.6, scene_doc=doc, scene_path=None, device="cpu", metrics=[], state=state))
    monkeypatch.undo()
    back = read_checkpoint(tmp_path)
    assert back.frame == 5 and np.array_equal(back.state["x"], state["x"])


def test_resume_refuses_a_folder_without_checkpoint(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / CHECKPOINT_NAME).write_bytes(b"not a zip")
    for name, word in (("empty", "checkpoint_every = 0"), ("broken", "unreadable")):
        with pytest.raises(SystemExit) as e:
            main(["resume", str(tmp_path / name)])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and word in err, err
    with pytest.raises(CheckpointError):
        read_checkpoint(tmp_path / "empty")


def test_checkpoint_off_writes_none_and_removes_a_stale_one(tmp_path):
    out = tmp_path / "o"
    out.mkdir()
    (out / CHECKPOINT_NAME).write_bytes(b"stale")
    text = UNIFORM.replace("checkpoint_every = 5", "checkpoint_every = 0").replace("end_time = 0.6", "end_time = 0.06")
    s = run_scene(scene_of(text, tmp_path), out, device=DEVICE, log=None)
    assert s["status"] == "completed"
    assert not (out / CHECKPOINT_NAME).exists()


def test_checkpoint_schedule(tmp_path, monkeypatch):
    """Checkpoints at frame 0, every checkpoint_every frames and at the last frame."""
    frames = []
    real_write = ckpt_mod.write_checkpoint

    def record(out_dir, ckpt, **kw):
        frames.append(ckpt.frame)
        return real_write(out_dir, ckpt, **kw)

    monkeypatch.setattr("warp_asph.runner.write_checkpoint", record)
    text = UNIFORM.replace("end_time = 0.6", "end_time = 0.24")  # 12 frames
    run_scene(scene_of(text, tmp_path), tmp_path / "o", device=DEVICE, log=None)
    assert frames == [0, 5, 10, 12]
    assert checkpoint_state(tmp_path / "o")["time"] == pytest.approx(0.24)


def _frame_data(frame, n=None):
    n = 3 + frame if n is None else n  # the count changes from frame to frame
    pos = np.full((n, 3), float(frame), np.float32)
    return {"position": pos, "velocity": pos, "radius": np.full(n, 0.01, np.float32), "mass": np.ones(n, np.float32),
            "density": np.ones(n, np.float32), "id": np.arange(n)}  # fmt: skip


@pytest.mark.parametrize("layout", ["single", "clips"])
def test_usd_writer_resume_keeps_frames_up_to_the_checkpoint(tmp_path, layout):
    """Writer(resume_from_frame=k) keeps frames 0..k of the existing output, drops the later ones, appends;
    temporary files that a killed writer left are removed."""
    from warp_asph.usd import make_writer, open_stage_fresh

    path = tmp_path / "f.usdc"
    w = make_writer(path, layout=layout, fps=50, dimension=2)
    for f in range(6):
        w.write_frame(f, f / 50, _frame_data(f))
    w.close()
    stale = [tmp_path / ".f.tmp999.usdc", tmp_path / ".f.tmp999.a1B2c3"]  # ours, and Export's own
    if layout == "clips":
        assert clip_frame_files(tmp_path, "f") == list(range(6))
        stale += [tmp_path / "frames" / ".f.0006.tmp999.usdc", tmp_path / "frames" / ".f.manifest.tmp999.usda"]
    for p in stale:
        p.write_bytes(b"half a file")
    w = make_writer(path, layout=layout, fps=50, dimension=2, resume_from_frame=3)
    assert sorted(usd_frames(path)) == [0, 1, 2, 3]  # saved on opening: a kill now keeps 0..3
    assert not any(p.exists() for p in stale)
    if layout == "clips":
        assert clip_frame_files(tmp_path, "f") == [0, 1, 2, 3]
    w.write_frame(4, 0.08, _frame_data(40))
    w.close()
    frames = usd_frames(path)
    assert sorted(frames) == [0, 1, 2, 3, 4]
    for f in range(4):
        assert len(frames[f]["position"]) == 3 + f and np.all(frames[f]["position"] == f)
    assert len(frames[4]["position"]) == 43 and frames[4]["time"] == pytest.approx(0.08)
    stage = open_stage_fresh(path)
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 4)


@pytest.mark.parametrize("layout", ["single", "clips"])
@pytest.mark.parametrize("schema", ["both", "instancer"])
def test_resume_finds_the_existing_prims(tmp_path, layout, schema):
    """Resuming at the last frame and closing leaves the output's layers exactly as they were: the
    writer finds the prims, attributes and primvars of the file (and their samples) instead of
    authoring new or different ones."""
    from pxr import Sdf, UsdGeom

    from warp_asph.usd import make_writer, open_stage_fresh

    path = tmp_path / "f.usdc"
    with make_writer(path, layout=layout, fps=50, dimension=3, schema=schema) as w:
        for f in range(3):
            w.write_frame(f, f / 50, _frame_data(f))

    def text():
        return Sdf.Layer.OpenAsAnonymous(str(path)).ExportToString()

    before = text()
    assert before.count('def Points "points"') == (schema == "both")
    assert before.count('def PointInstancer "instancer"') == 1
    with make_writer(path, layout=layout, fps=50, dimension=3, schema=schema, resume_from_frame=2):
        pass
    assert text() == before
    with make_writer(path, layout=layout, fps=50, dimension=3, schema=schema, resume_from_frame=2) as w:
        w.write_frame(3, 3 / 50, _frame_data(3))
    after = text()
    assert after != before and after.count('def PointInstancer "instancer"') == 1
    stage = open_stage_fresh(path)
    positions = UsdGeom.PointInstancer(stage.GetPrimAtPath("/fluid/instancer")).GetPositionsAttr()
    assert list(positions.GetTimeSamples()) == [0.0, 1.0, 2.0, 3.0]
    assert np.all(np.asarray(positions.Get(3)) == 3.0) and np.all(np.asarray(positions.Get(2)) == 2.0)


def test_resume_with_a_damaged_usd_file_still_completes(tmp_path, capsys, uniform_full):
    """A USD file that no longer opens (killed inside its save) is moved aside; the run completes."""
    out = tmp_path / "damaged"
    run_scene(scene_of(UNIFORM, tmp_path), out, device=DEVICE, log=None, control=RunControl(stop_after_frame=8))
    (out / "fluid.usdc").write_bytes(b"PXR-USDC" + b"\0" * 64)
    s = resume_run(out, log=None)
    assert s["status"] == "completed"
    assert "fluid.usdc.broken" in capsys.readouterr().err
    assert (out / "fluid.usdc.broken").is_file()
    frames, full = usd_frames(out / "fluid.usdc"), usd_frames(uniform_full / "fluid.usdc")
    assert sorted(frames) == list(range(9, 31))
    assert all(np.array_equal(frames[t]["position"], full[t]["position"]) for t in frames)


def test_state_saved_before_the_density_offset_loads_with_zero_offset():
    """particle.rho_bias (adaptivity/controller.Adaptivity._bias) came after format 1: a state
    without it loads, with the offset 0."""
    import numpy as np
    from warp_asph.particles import FIELDS
    from warp_asph.simulation import _saved_particles

    n = 5
    saved = {f"particle.{f.name}": np.zeros((n, 3) if f.name in ("x", "v", "v_o") else n, dtype=np.float32) for f in FIELDS if f.persistent and f.name != "rho_bias"}
    data = _saved_particles(saved)
    assert np.array_equal(data["rho_bias"], np.zeros(n, dtype=np.float32))
