"""Bad input at scale: hundreds of broken scenes, each a clean exit 2 with one line naming the key and the problem.

The cases are generated deterministically from a valid 2-D and a valid 3-D scene
(every key of every table filled in) by single mutations: a required key
deleted, a wrong type (string, bool, list, list of strings, nested table, date
for a number; a number, string, nested list for a vector ...), NaN / inf, a
vector of the wrong length, zero or negative values, inverted or empty boxes,
fluid outside the domain or inside an obstacle, unknown keys, enormous particle
counts (refused by simulation.max_particles or, above it, by the memory
estimate), unreadable TOML (syntax errors, invalid UTF-8, truncations).

Most cases call the command line's main() in-process, with the simulator
replaced by a tripwire, a per-case alarm and a check that nothing was written;
a seeded sample runs as real subprocesses to prove that no traceback escapes.
"""

import copy
import datetime
import io
import math
import random
import re
import signal
import subprocess
import sys
import time
from contextlib import redirect_stderr, redirect_stdout

import pytest

import warp_asph.runner
from warp_asph.cli import main
from warp_asph.scene import parse_scene

PER_CASE_SECONDS = 5.0  # alarm: a case that takes this long is a hang
FAST_SECONDS = 1.0  # what a case may take (they take about a millisecond)


def base_scene(dim: int) -> dict:
    """A valid scene with every table and key present."""
    v = (lambda *c: list(c[:dim]))
    return {
        "simulation": {
            "dimension": dim,
            "domain_min": v(0.0, 0.0, 0.0),
            "domain_max": v(1.0, 0.6, 0.5),
            "gravity": v(0.0, -9.81, 0.0),
            "end_time": 0.02,
            "fps": 50.0,
            "max_particles": 100_000,
        },
        "fluid": {
            "spacing": 0.05,
            "rest_density": 1000.0,
            "viscosity": 0.01,
            "initial_pressure": "hydrostatic",
            "jitter": 0.0,
            "block": [{"min": v(0.0, 0.0, 0.0), "max": v(0.3, 0.3, 0.3), "velocity": v(0.0, 0.0, 0.0)}],
            "sphere": [{"center": v(0.75, 0.4, 0.25), "radius": 0.1, "velocity": v(0.0, -1.0, 0.0),
                        "velocity_gradient": [v(-1.0, 0.0, 0.0), v(0.0, 1.0, 0.0), v(0.0, 0.0, 0.0)][:dim]}],
        },
        "obstacle": [{"min": v(0.45, 0.0, 0.1), "max": v(0.5, 0.1, 0.4)}],
        "solver": {
            "tolerance": 0.001, "max_iterations": 100, "min_iterations": 2, "relaxation": 0.5, "warm_start": 0.5,
            "density_relaxation": 1.0, "wall_density_relaxation": 1.0, "cfl": 0.2, "dt_min": 1e-6, "dt_max": 0.005, "velocity_floor": 0.1, "grad_h": False,
            "dt_growth": 1.1, "dt_start": 0.0, "chebyshev": 0.0, "chebyshev_start": 1,
        },
        "adaptivity": {"enabled": dim == 3, "ratio": 16.0, "phi_max": 0.2},
        "output": {"usd": "fluid.usdc", "schema": "both", "preview": True},
    }


# --------------------------------------------------------------------------- a small TOML writer


def _scalar(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return '"' + "".join(c if 32 <= ord(c) < 127 and c not in '"\\' else f"\\u{ord(c):04x}" for c in v) + '"'
    if isinstance(v, (datetime.date, datetime.time)):
        return v.isoformat()
    if isinstance(v, list):
        return "[" + ", ".join(_scalar(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {_scalar(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def _is_aot(v) -> bool:
    return isinstance(v, list) and v and all(isinstance(x, dict) for x in v)


def to_toml(doc: dict, prefix: str = "") -> str:
    lines = []
    for k, v in doc.items():
        if not (isinstance(v, dict) or _is_aot(v)):
            lines.append(f"{k} = {_scalar(v)}")
    for k, v in doc.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            lines.append(f"\n[{name}]")
            lines.append(to_toml(v, name + "."))
        elif _is_aot(v):
            for item in v:
                lines.append(f"\n[[{name}]]")
                lines.append(to_toml(item, name + "."))
    return "\n".join(x for x in lines if x != "")


# --------------------------------------------------------------------------- mutations


REQUIRED = ["simulation.dimension", "simulation.domain_min", "simulation.domain_max", "fluid.spacing",
            "fluid.block[0].min", "fluid.block[0].max", "fluid.sphere[0].center", "fluid.sphere[0].radius",
            "obstacle[0].min", "obstacle[0].max"]
VECTORS = ["simulation.domain_min", "simulation.domain_max", "simulation.gravity", "fluid.block[0].min",
           "fluid.block[0].max", "fluid.block[0].velocity", "fluid.sphere[0].center", "fluid.sphere[0].velocity",
           "obstacle[0].min", "obstacle[0].max"]
POSITIVE = ["simulation.end_time", "simulation.fps", "simulation.max_particles", "fluid.spacing", "fluid.rest_density",
            "fluid.sphere[0].radius", "solver.tolerance", "solver.max_iterations", "solver.min_iterations",
            "solver.relaxation", "solver.density_relaxation", "solver.wall_density_relaxation", "solver.cfl", "solver.dt_min", "solver.dt_max", "solver.velocity_floor",
            "solver.dt_growth", "solver.chebyshev_start", "adaptivity.ratio", "adaptivity.phi_max"]
NONNEG = ["fluid.viscosity", "fluid.jitter", "solver.warm_start", "solver.dt_start", "solver.chebyshev"]
MATRICES = ["fluid.sphere[0].velocity_gradient", "fluid.block[0].velocity_gradient"]
NUMBERS = POSITIVE + NONNEG
BOOLS = ["solver.grad_h", "adaptivity.enabled", "output.preview"]
STRINGS = ["output.usd", "output.schema", "fluid.initial_pressure"]
TABLES = ["", "simulation", "fluid", "fluid.block[0]", "fluid.sphere[0]", "obstacle[0]", "solver", "adaptivity", "output"]


def _split(path: str):
    """'fluid.block[0].min' -> ['fluid', 'block', 0, 'min']"""
    out = []
    for part in path.split("."):
        m = re.fullmatch(r"(\w+)\[(\d+)\]", part)
        out += [m.group(1), int(m.group(2))] if m else [part]
    return out


def _parent(doc, path):
    keys = _split(path)
    node = doc
    for k in keys[:-1]:
        node = node[k]
    return node, keys[-1]


def setv(doc, path, value):
    node, k = _parent(doc, path)
    node[k] = value


def getv(doc, path):
    node, k = _parent(doc, path)
    return node[k]


def delv(doc, path):
    node, k = _parent(doc, path)
    del node[k]


class Case:
    def __init__(self, name, text, key, problem):
        self.name, self.text, self.key, self.problem = name, text, key, problem

    def __repr__(self):
        return self.name


def generate_cases() -> list[Case]:
    rng = random.Random(20240605)
    cases = []

    for dim in (2, 3):
        base = base_scene(dim)
        tag = f"{dim}d"

        def add(name, doc, key, problem):
            cases.append(Case(f"{tag}-{name}", to_toml(doc), key, problem))

        def mutated(path, value):
            d = copy.deepcopy(base)
            setv(d, path, value)
            return d

        # a required key deleted; required tables deleted
        for path in REQUIRED:
            d = copy.deepcopy(base)
            delv(d, path)
            add(f"delete-{path}", d, path, "missing")
        for table in ("simulation", "fluid"):
            d = copy.deepcopy(base)
            del d[table]
            add(f"delete-{table}", d, table, "missing")
        d = copy.deepcopy(base)
        del d["fluid"]["block"], d["fluid"]["sphere"]
        add("delete-all-fluid", d, "fluid", "no fluid")

        # wrong types for numbers
        for path in NUMBERS:
            for label, bad in (("string", "0.5"), ("bool", True), ("list", [1.0, 2.0]), ("strings", ["a", "b"]),
                               ("table", {"value": 1.0}), ("date", datetime.date(2020, 1, 1))):
                add(f"type-{label}-{path}", mutated(path, bad), path, "must be a number")
        # wrong types for vectors: whole value, then one entry
        for path in VECTORS:
            for label, bad in (("number", 1.0), ("string", "0 0"), ("bool", False), ("table", {"x": 0.0})):
                add(f"type-{label}-{path}", mutated(path, bad), path, "must be a list")
            for label, entry in (("string", "1"), ("bool", True), ("nested", [0.0]), ("table", {"x": 1.0})):
                vec = list(getv(base, path))
                k = rng.randrange(dim)
                vec[k] = entry
                add(f"type-entry-{label}-{path}", mutated(path, vec), f"{path}[{k}]", "must be a number")
        for path in BOOLS:
            for label, bad in (("int", 1), ("string", "true"), ("float", 0.0), ("list", [True])):
                add(f"type-{label}-{path}", mutated(path, bad), path, "true or false")
        for path in STRINGS:
            for label, bad in (("int", 5), ("bool", False), ("list", ["fluid.usdc"]), ("table", {"a": "b"})):
                add(f"type-{label}-{path}", mutated(path, bad), path, "must be a string")
        for label, bad in (("float", float(dim)), ("string", str(dim)), ("bool", True), ("list", [dim]), ("four", 4),
                           ("one", 1), ("zero", 0), ("negative", -dim), ("nan", math.nan), ("huge", 10**30)):
            add(f"type-{label}-simulation.dimension", mutated("simulation.dimension", bad), "simulation.dimension", "2 or 3")
        for table in ("simulation", "fluid", "solver", "adaptivity", "output"):
            for label, bad in (("number", 1), ("list", [1, 2]), ("string", "x")):
                add(f"type-{label}-{table}", mutated(table, bad), table, "must be a table")
        for path, label, bad, key, problem in (
            ("fluid.block", "table", {"min": [0.0] * dim, "max": [0.3] * dim}, "fluid.block", "array of tables"),
            ("fluid.sphere", "number", 3, "fluid.sphere", "array of tables"),
            ("fluid.block", "numbers", [1, 2], "fluid.block[0]", "must be a table"),
            ("obstacle", "table", {"min": [0.0] * dim, "max": [0.1] * dim}, "obstacle", "array of tables"),
            ("obstacle", "strings", ["box"], "obstacle[0]", "must be a table"),
        ):
            add(f"type-{label}-{path}", mutated(path, bad), key, problem)

        # velocity gradients: not a dim x dim matrix of finite numbers
        for path in MATRICES:
            good = [[0.0] * dim for _ in range(dim)]
            for label, bad in (("number", 1.0), ("string", "0"), ("table", {"x": 0.0})):
                add(f"type-{label}-{path}", mutated(path, bad), path, f"must be a list of {dim} rows")
            for n in sorted({0, 1, dim + 1} - {dim}):
                add(f"rows{n}-{path}", mutated(path, [[0.0] * dim] * n), path, f"must be a list of {dim} rows")
            k = rng.randrange(dim)
            for label, row, key, problem in (("short", [0.0] * (dim - 1), f"{path}[{k}]", f"must have {dim} entries"),
                                             ("number", 0.0, f"{path}[{k}]", "must be a list"),
                                             ("nan", [math.nan] + [0.0] * (dim - 1), f"{path}[{k}][0]", "must be finite"),
                                             ("string", ["1"] + [0.0] * (dim - 1), f"{path}[{k}][0]", "must be a number")):
                m = copy.deepcopy(good)
                m[k] = row
                add(f"row-{label}-{path}", mutated(path, m), key, problem)

        # NaN and inf: every number, every vector entry
        for path in NUMBERS + ["simulation.dimension"]:
            for label, bad in (("nan", math.nan), ("inf", math.inf), ("-inf", -math.inf)):
                add(f"{label}-{path}", mutated(path, bad), path,
                    "2 or 3" if path == "simulation.dimension" else "must be finite")
        for path in VECTORS:
            for k in range(dim):
                for label, bad in (("nan", math.nan), ("inf", math.inf), ("-inf", -math.inf)):
                    vec = list(getv(base, path))
                    vec[k] = bad
                    add(f"{label}-{path}[{k}]", mutated(path, vec), f"{path}[{k}]", "must be finite")
        # an integer beyond float range
        for path in ("fluid.spacing", "simulation.max_particles", "solver.max_iterations"):
            add(f"bigint-{path}", mutated(path, 10**400), path, "must be finite")
        add("bigint-entry-domain_max", mutated("simulation.domain_max", [10**400] + [1.0] * (dim - 1)),
            "simulation.domain_max[0]", "must be finite")

        # vectors of the wrong length
        for path in VECTORS:
            for n in sorted({0, 1, dim - 1, dim + 1, 7} - {dim}):
                vec = (list(getv(base, path)) * 7)[:n]
                add(f"length{n}-{path}", mutated(path, vec), path, f"must have {dim} entries")

        # zero, negative, out of range
        for path in POSITIVE:
            for label, bad in (("zero", 0), ("negative", -1.0), ("tiny-negative", -1e-300)):
                integer = path in ("simulation.max_particles", "solver.max_iterations", "solver.min_iterations", "solver.chebyshev_start")
                add(f"{label}-{path}", mutated(path, bad), path,
                    "must be an integer" if integer and label == "tiny-negative" else "must be > 0")
        for path in NONNEG:
            add(f"negative-{path}", mutated(path, -0.5), path, "must be >= 0")
        for path, bad, problem in (
            ("solver.max_iterations", 2.5, "must be an integer"), ("simulation.max_particles", 1e3 + 0.5, "must be an integer"),
            ("solver.warm_start", 1.5, "must be in [0, 1]"), ("solver.relaxation", 1.5, "must be in (0, 1]"),
            ("solver.density_relaxation", 1.5, "must be in (0, 1]"), ("solver.wall_density_relaxation", 1.5, "must be in (0, 1]"),
            ("solver.chebyshev", 1.0, "must be in [0, 1)"), ("solver.chebyshev_start", 1.5, "must be an integer"),
            ("adaptivity.ratio", 0.5, "must be >= 1"), ("solver.min_iterations", 500, "must not exceed max_iterations"),
            ("solver.dt_min", 0.01, "must not exceed dt_max"), ("output.schema", "mesh", "must be one of"),
            ("fluid.initial_pressure", "hydrodynamic", "must be one of"), ("fluid.jitter", 0.3, "must be at most"),
            ("output.usd", "fluid.vdb", "must end in"), ("output.usd", "sub/fluid.usdc", "not a path"),
            ("output.usd", "fl\x00uid.usdc", "control characters"), ("output.usd", "fluid\n.usdc", "control characters"),
            ("simulation.end_time", 1e9, "frames"), ("simulation.fps", 1e12, "frames"),
        ):
            key = "simulation.end_time" if path == "simulation.fps" else path
            add(f"range-{path}={bad!r}", mutated(path, bad), key, problem)

        # inverted and empty boxes
        for box, key in (("simulation.domain", "simulation.domain_max"), ("fluid.block[0].", "fluid.block[0].max"),
                         ("obstacle[0].", "obstacle[0].max")):
            lo_path, hi_path = (box + "_min", box + "_max") if box.startswith("simulation") else (box + "min", box + "max")
            for k in range(dim):
                lo, hi = list(getv(base, lo_path)), list(getv(base, hi_path))
                d = copy.deepcopy(base)
                lo[k], hi[k] = hi[k], lo[k]
                setv(d, lo_path, lo)
                setv(d, hi_path, hi)
                add(f"inverted-{hi_path}[{k}]", d, key, "must exceed")
                hi2 = list(getv(base, hi_path))
                hi2[k] = getv(base, lo_path)[k]
                add(f"empty-{hi_path}[{k}]", mutated(hi_path, hi2), key, "must exceed")
        add("overflow-domain", _with(base, {"simulation.domain_min": [-1e308] + [0.0] * (dim - 1),
                                            "simulation.domain_max": [1e308] + base["simulation"]["domain_max"][1:]}),
            "simulation.domain_max", "overflows")

        # fluid outside the domain, obstacles outside, fluid inside obstacles, fluid thinner than a spacing
        for k in range(dim):
            ext = base["simulation"]["domain_max"][k]
            for sign in (1, -1):
                lo = [c + sign * ext * (i == k) for i, c in enumerate(base["fluid"]["block"][0]["min"])]
                hi = [c + sign * ext * (i == k) for i, c in enumerate(base["fluid"]["block"][0]["max"])]
                add(f"outside-block-axis{k}{'+-'[sign < 0]}", _with(base, {"fluid.block[0].min": lo, "fluid.block[0].max": hi}),
                    "fluid.block[0]", "outside the domain")
            c = list(base["fluid"]["sphere"][0]["center"])
            c[k] = base["simulation"]["domain_max"][k] - 0.05
            add(f"outside-sphere-axis{k}", mutated("fluid.sphere[0].center", c), "fluid.sphere[0]", "outside the domain")
            lo = [c + 2 * ext * (i == k) for i, c in enumerate(base["obstacle"][0]["min"])]
            hi = [c + 2 * ext * (i == k) for i, c in enumerate(base["obstacle"][0]["max"])]
            add(f"outside-obstacle-axis{k}", _with(base, {"obstacle[0].min": lo, "obstacle[0].max": hi}), "obstacle[0]", "outside the domain")
        add("inside-obstacle-block", _with(base, {"obstacle[0].min": [0.1] * dim, "obstacle[0].max": [0.2] * dim}),
            "fluid.block[0]", "inside obstacle[0]")
        add("inside-obstacle-sphere", _with(base, {"obstacle[0].min": list(base["fluid"]["sphere"][0]["center"]),
                                                   "obstacle[0].max": [c + 0.02 for c in base["fluid"]["sphere"][0]["center"]]}),
            "fluid.sphere[0]", "inside obstacle[0]")
        add("thin-block", mutated("fluid.block[0].max", [0.02] + [0.3] * (dim - 1)), "fluid.block[0]", "smaller than one particle spacing")
        add("huge-spacing", mutated("fluid.spacing", 10.0), "fluid.block[0]", "smaller than one particle spacing")

        # unknown keys at every level, and typos of real ones
        for table in TABLES:
            for bad in ("bogus", "Spacing", "gravty"):
                d = copy.deepcopy(base)
                (getv(d, table) if table else d)[bad] = 1.0
                add(f"unknown-{table or 'top'}.{bad}", d, f"{table}.{bad}" if table else bad, "unknown key")
        add("unknown-obstacle-velocity", mutated("obstacle[0].velocity", [0.0] * dim), "obstacle[0].velocity", "unknown key")
        d = copy.deepcopy(base)
        d["simulation"]["sub"] = {"x": 1}
        add("unknown-subtable", d, "simulation.sub", "unknown key")

        # enormous particle counts: over max_particles, or allowed by it and refused by the memory estimate
        for dx in (1e-4, 1e-5, 1e-7, 1e-30, 1e-300):
            add(f"count-spacing{dx:g}", mutated("fluid.spacing", dx), "fluid.spacing", "max_particles")
        for dx in (1e-4, 1e-5) if dim == 3 else (1e-5, 1e-6):
            add(f"memory-spacing{dx:g}", _with(base, {"fluid.spacing": dx, "simulation.max_particles": 10**18}),
                "fluid.spacing", "free")
        add("count-maxparticles1", mutated("simulation.max_particles", 1), "fluid.spacing", "max_particles")

    # unreadable files
    text = to_toml(base_scene(2))
    for name, bad in (
        ("unclosed-table", "[simulation\ndimension = 2\n"),
        ("unclosed-array", text.replace("domain_min = [0.0, 0.0]", "domain_min = [0.0, 0.0")),
        ("duplicate-key", text.replace("dimension = 2", "dimension = 2\ndimension = 3")),
        ("duplicate-table", text + "\n[solver]\ncfl = 0.3\n"),
        ("bad-escape", text.replace('usd = "fluid.usdc"', 'usd = "flu\\qid.usdc"')),
        ("bare-word", text.replace("spacing = 0.05", "spacing = fast")),
        ("no-value", text.replace("spacing = 0.05", "spacing =")),
        ("python-none", text.replace("viscosity = 0.01", "viscosity = None")),
        ("json", '{"simulation": {"dimension": 2}}'),
        ("yaml", "simulation:\n  dimension: 2\n"),
    ):
        cases.append(Case(f"toml-{name}", bad, None, "unreadable TOML"))
    cases.append(Case("toml-invalid-utf8", b"[simulation]\ndimension = 2\n# \xff\xfe\n", None, "unreadable"))
    cases.append(Case("toml-binary", bytes(random.Random(5).randrange(256) for _ in range(300)), None, "unreadable"))
    cases.append(Case("toml-empty", "", "simulation", "missing"))
    cuts = set()
    while len(cuts) < 12:  # truncated at 12 seeded offsets before the first fluid shape: unreadable, or a key missing
        cuts.add(rng.randrange(1, text.index("[[fluid.block]]")))
    for cut in sorted(cuts):
        cases.append(Case(f"toml-truncated-{cut}", text[:cut], "?", ""))
    return cases


def _with(base, changes: dict) -> dict:
    d = copy.deepcopy(base)
    for path, value in changes.items():
        setv(d, path, value)
    return d


CASES = generate_cases()


def test_enough_cases_and_the_bases_are_valid():
    assert len(CASES) >= 300
    assert len({c.name for c in CASES}) == len(CASES)
    import tomllib

    for dim in (2, 3):
        text = to_toml(base_scene(dim))
        assert tomllib.loads(text) == base_scene(dim)  # the writer round-trips
        parse_scene(tomllib.loads(text))  # the unmutated scene is fine


@pytest.fixture
def tripwire(monkeypatch):
    """The simulator must never be reached by a bad scene."""

    def reached(*a, **k):
        raise AssertionError("a bad scene reached run_scene")

    monkeypatch.setattr(warp_asph.runner, "run_scene", reached)


class Hang(Exception):
    pass


def _alarm(signum, frame):
    raise Hang(f"case ran past {PER_CASE_SECONDS} s")


def check_message(case, err: str, rc, scene_path):
    assert rc == 2, (rc, err)
    assert "Traceback" not in err and "Error:" not in err.replace("error:", ""), err
    lines = [x for x in err.splitlines() if x.strip()]
    assert len(lines) == 1, err
    line = lines[0]
    m = re.fullmatch(r"error: (.+?): (.+)", line)
    assert m, line
    key, problem = m.groups()
    if case.key is None:  # unreadable: the file is the key
        assert key == str(scene_path), line
    elif case.key != "?":
        assert key == case.key, f"{case.name}: expected key {case.key!r}, got: {line}"
    assert case.problem in problem, f"{case.name}: expected {case.problem!r} in: {line}"
    assert len(problem.split()) >= 2, line


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_scene_exit_2(case, tmp_path, tripwire):
    scene = tmp_path / "bad.toml"
    if isinstance(case.text, bytes):
        scene.write_bytes(case.text)
    else:
        scene.write_text(case.text)
    out, err = io.StringIO(), io.StringIO()
    old = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, PER_CASE_SECONDS)
    t0 = time.perf_counter()
    try:
        with redirect_stdout(out), redirect_stderr(err):
            try:
                rc = main(["run", str(scene), "--device", "cpu", "--quiet"])
            except SystemExit as e:
                rc = e.code
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    elapsed = time.perf_counter() - t0
    check_message(case, err.getvalue(), rc, scene)
    assert out.getvalue() == ""
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]  # no output folder, nothing written
    assert elapsed < FAST_SECONDS, elapsed


def _subprocess_sample() -> list:
    """10 cases for real subprocesses: one memory refusal, one unreadable file, one invalid UTF-8, seeded others."""
    pick = random.Random(7)
    by = lambda prefix: [c for c in CASES if c.name.startswith(prefix)]  # noqa: E731
    chosen = [pick.choice(by("3d-memory")), pick.choice(by("toml-duplicate")), by("toml-invalid-utf8")[0]]
    rest = [c for c in CASES if c not in chosen]
    return chosen + pick.sample(rest, 10 - len(chosen))


SUBPROCESS_SAMPLE = _subprocess_sample()


@pytest.mark.parametrize("case", SUBPROCESS_SAMPLE, ids=[c.name for c in SUBPROCESS_SAMPLE])
def test_bad_scene_in_a_subprocess(case, tmp_path):
    scene = tmp_path / "bad.toml"
    if isinstance(case.text, bytes):
        scene.write_bytes(case.text)
    else:
        scene.write_text(case.text)
    r = subprocess.run([sys.executable, "-m", "warp_asph.cli", "run", str(scene), "--device", "cpu"], capture_output=True,
                       text=True, timeout=60)
    # Warp's CUDA probe may print a warning on machines without a driver: not ours, and only where Warp was imported
    err = "\n".join(x for x in r.stderr.splitlines() if not x.startswith("Warp CUDA warning"))
    check_message(case, err, r.returncode, scene)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]


def test_memory_refusal_names_the_estimate(tmp_path, capsys, tripwire):
    """Past max_particles' reach, a scene that cannot fit is refused with the estimate, before any allocation."""
    from warp_asph.scene import available_memory, estimate_memory, parse_scene

    doc = _with(base_scene(3), {"fluid.spacing": 1e-4, "simulation.max_particles": 10**18})
    need, n = estimate_memory(parse_scene(doc), "cpu")
    free, _ = available_memory("cpu")
    assert need > free
    scene = tmp_path / "big.toml"
    scene.write_text(to_toml(doc))
    with pytest.raises(SystemExit) as e:
        main(["run", str(scene), "--device", "cpu"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    m = re.fullmatch(r"error: fluid\.spacing: the scene needs about ([\d.]+) (TiB|GiB) for ([\d.e+]+) particles, "
                     r"device cpu has ([\d.]+) (GiB|MiB) free", err)
    assert m, err
    assert float(m.group(3)) == pytest.approx(n, rel=1e-2)
    unit = {"TiB": 2.0**40, "GiB": 2.0**30, "MiB": 2.0**20}
    assert float(m.group(1)) * unit[m.group(2)] == pytest.approx(need, rel=1e-2)
    assert float(m.group(4)) * unit[m.group(5)] == pytest.approx(free, rel=0.2)  # free memory moves a little


def test_particle_and_memory_estimates():
    """Uniform: the estimate is the seeded count; adaptive: an upper bound within a factor of two; bytes from FIELDS."""
    import warp as wp

    from warp_asph.particles import FIELDS
    from warp_asph.scene import estimate_memory, estimate_particles
    from warp_asph.simulation import Simulation

    field_bytes = sum(12 if f.dtype is wp.vec3 else 4 for f in FIELDS)
    assert field_bytes >= 150  # the registry, not a guess: 28 fields, 8 of them vec3
    doc = base_scene(2)
    del doc["fluid"]["sphere"]
    scene = parse_scene(doc)
    n = Simulation(scene, device="cpu").particle_count
    assert estimate_particles(scene) == pytest.approx(n, rel=1e-9)  # 0.3 x 0.3 at 0.05: 36
    need, est = estimate_memory(scene, "cuda:0")  # device memory only
    assert need == pytest.approx(1.1 * (est * (field_bytes + 16) + 256 * 256 * 8))
    doc = base_scene(3)
    del doc["fluid"]["sphere"]
    doc["adaptivity"] = {"enabled": True, "ratio": 16.0}
    doc["fluid"]["spacing"] = 0.03
    scene = parse_scene(doc)
    n = Simulation(scene, device="cpu").particle_count
    est = estimate_particles(scene)
    assert n <= est <= 2.0 * n, (n, est)
