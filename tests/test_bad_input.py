"""Bad input: exit code 2, one line naming the key and the problem, no traceback, no output left behind."""

import subprocess
import sys

import pytest

from warp_asph.cli import main

GOOD = {
    "simulation": "dimension = 2\ndomain_min = [0.0, 0.0]\ndomain_max = [1.0, 1.0]\nend_time = 0.02\n",
    "fluid": "spacing = 0.05\n[[fluid.block]]\nmin = [0.0, 0.0]\nmax = [0.3, 0.3]\n",
}


def scene_text(sim=None, fluid=None, extra=""):
    return f"[simulation]\n{sim if sim is not None else GOOD['simulation']}\n[fluid]\n{fluid if fluid is not None else GOOD['fluid']}\n{extra}"


CASES = [
    # (id, scene text, key expected in the message, word expected in the message)
    ("dimension", scene_text(sim=GOOD["simulation"].replace("dimension = 2", "dimension = 4")), "simulation.dimension", "2 or 3"),
    ("inverted_domain", scene_text(sim=GOOD["simulation"].replace("domain_max = [1.0, 1.0]", "domain_max = [-1.0, 1.0]")), "simulation.domain_max", "inverted"),
    ("inverted_block", scene_text(fluid="spacing = 0.05\n[[fluid.block]]\nmin = [0.5, 0.0]\nmax = [0.3, 0.3]\n"), "fluid.block[0].max", "inverted"),
    ("fluid_outside", scene_text(fluid="spacing = 0.05\n[[fluid.block]]\nmin = [0.8, 0.0]\nmax = [1.3, 0.3]\n"), "fluid.block[0]", "outside the domain"),
    ("sphere_outside", scene_text(fluid="spacing = 0.05\n[[fluid.sphere]]\ncenter = [0.95, 0.5]\nradius = 0.2\n"), "fluid.sphere[0]", "outside the domain"),
    ("fluid_in_obstacle", scene_text(extra="[[obstacle]]\nmin = [0.1, 0.0]\nmax = [0.2, 0.2]\n"), "fluid.block[0]", "inside obstacle[0]"),
    ("zero_spacing", scene_text(fluid="spacing = 0.0\n[[fluid.block]]\nmin = [0.0, 0.0]\nmax = [0.3, 0.3]\n"), "fluid.spacing", "> 0"),
    ("negative_density", scene_text(fluid="rest_density = -1000.0\n" + GOOD["fluid"]), "fluid.rest_density", "> 0"),
    ("vector_length", scene_text(sim=GOOD["simulation"].replace("domain_min = [0.0, 0.0]", "domain_min = [0.0, 0.0, 0.0]")), "simulation.domain_min", "2 entries"),
    ("gravity_length", scene_text(sim=GOOD["simulation"] + "gravity = [0.0, -9.81, 0.0]\n"), "simulation.gravity", "2 entries"),
    ("unreadable_toml", "[simulation\ndimension = 2", "toml", "unreadable"),
    ("unknown_key", scene_text(sim=GOOD["simulation"] + "gravty = [0.0, -9.81]\n"), "simulation.gravty", "unknown key"),
    ("missing_key", scene_text(sim="dimension = 2\ndomain_max = [1.0, 1.0]\n"), "simulation.domain_min", "missing"),
    ("missing_spacing", scene_text(fluid="[[fluid.block]]\nmin = [0.0, 0.0]\nmax = [0.3, 0.3]\n"), "fluid.spacing", "missing"),
    ("no_fluid", scene_text(fluid="spacing = 0.05\n"), "fluid", "no fluid"),
    ("nan", scene_text(fluid="spacing = nan\n[[fluid.block]]\nmin = [0.0, 0.0]\nmax = [0.3, 0.3]\n"), "fluid.spacing", "finite"),
    ("string_number", scene_text(fluid='spacing = "0.05"\n[[fluid.block]]\nmin = [0.0, 0.0]\nmax = [0.3, 0.3]\n'), "fluid.spacing", "number"),
    ("bad_schema", scene_text(extra='[output]\nschema = "mesh"\n'), "output.schema", "one of"),
    ("too_many_particles", scene_text(fluid="spacing = 0.00001\n[[fluid.block]]\nmin = [0.0, 0.0]\nmax = [0.3, 0.3]\n"), "fluid.spacing", "max_particles"),
    ("bad_tolerance", scene_text(extra="[solver]\ntolerance = -0.1\n"), "solver.tolerance", "> 0"),
    ("shrinking_steps", scene_text(extra="[solver]\ndt_growth = 0.5\n"), "solver.dt_growth", "at least 1"),
    ("bad_enabled", scene_text(extra="[adaptivity]\nenabled = 1\n"), "adaptivity.enabled", "true or false"),
    # ratio 100 at spacing 0.05 (2-D): base spacing 0.5 m; at phi_max <= 0.25 m nothing would ever be refined
    ("phi_max_below_half_base", scene_text(extra="[adaptivity]\nenabled = true\nratio = 100.0\nphi_max = 0.2\n"), "adaptivity.phi_max", "nothing is refined"),
]


@pytest.mark.parametrize("name,text,key,word", CASES, ids=[c[0] for c in CASES])
def test_bad_scene_exit_2(tmp_path, capsys, name, text, key, word):
    scene = tmp_path / "bad.toml"
    scene.write_text(text)
    with pytest.raises(SystemExit) as e:
        main(["run", str(scene), "--device", "cpu"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert key.lower() in err.lower() and word.lower() in err.lower(), err
    # nothing that looks like a result
    assert not (tmp_path / "bad").exists()


def test_missing_file_and_bad_options(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["run", str(tmp_path / "nope.toml")])
    assert e.value.code == 2 and "file not found" in capsys.readouterr().err
    scene = tmp_path / "ok.toml"
    scene.write_text(scene_text())
    for args, key in ((["--end-time", "-1"], "--end-time"), (["--end-time", "abc"], "--end-time"), (["--device", "tpu:7"], "--device")):
        with pytest.raises(SystemExit) as e:
            main(["run", str(scene), *args])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and key in err, err
    assert not (tmp_path / "ok").exists()


def test_bad_input_in_a_subprocess_has_no_traceback(tmp_path):
    scene = tmp_path / "bad.toml"
    scene.write_text(CASES[0][1])
    r = subprocess.run([sys.executable, "-m", "warp_asph.cli", "run", str(scene)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "simulation.dimension" in r.stderr


def test_existing_results_survive_bad_input(tmp_path):
    """A bad rerun must not destroy what an earlier good run wrote."""
    out = tmp_path / "bad"
    out.mkdir()
    (out / "metrics.jsonl").write_text('{"frame": 0}\n')
    scene = tmp_path / "bad.toml"
    scene.write_text(CASES[0][1])
    with pytest.raises(SystemExit):
        main(["run", str(scene)])
    assert (out / "metrics.jsonl").read_text() == '{"frame": 0}\n'
