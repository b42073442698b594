"""SPEC 2: surface detection (cone test, walls are not a free surface), distance
propagation (Jacobi, warm-started), smoothing and the per-step change clamp."""

from conftest import DEVICE
import numpy as np
import pytest
import warp as wp

from warp_asph.adaptivity.surface import SurfaceDistance
from warp_asph.particles import ParticleArrays
from warp_asph.scene import parse_scene
from warp_asph.simulation import seed_fluid
from warp_asph.solver import Model, Solver

DX = 0.02


def _state(doc, jitter=0.0, seed=0):
    scene = parse_scene(doc)
    model = Model(scene, DEVICE)
    data = seed_fluid(scene)
    dim = scene.simulation.dimension
    if jitter:
        rng = np.random.default_rng(seed)
        data["x"][:, :dim] += rng.uniform(-jitter, jitter, size=(len(data["x"]), dim)) * DX
    st = ParticleArrays(len(data["x"]), DEVICE)
    st.set_from_numpy(data)
    model.set_h_max(float(data["h"].max()))
    solver = Solver(model)
    solver.neighbours(st)
    return model, solver, st, data


def _update(sd, model, solver, st, phi_max, flag=None, **kw):
    p = model.params
    sd.update(
        solver.nl, st.n, st.x, st.m, st.h, model.rest_density, model.dim,
        p.domain_lo, p.domain_hi, model.obstacles_lo, model.obstacles_hi, model.tables,
        phi_max, st.phi, surface_flag=flag, **kw,
    )  # fmt: skip


def _tank(dim, obstacle=False):
    if dim == 2:
        doc = {
            "simulation": {"dimension": 2, "domain_min": [0, 0], "domain_max": [0.4, 0.45], "gravity": [0, -9.81]},
            "fluid": {"spacing": DX, "block": [{"min": [0, 0], "max": [0.4, 0.3]}]},
        }
        if obstacle:
            doc["obstacle"] = [{"min": [0.15, 0.1], "max": [0.25, 0.2]}]
            doc["fluid"]["block"] = [
                {"min": [0, 0], "max": [0.4, 0.1]},
                {"min": [0, 0.1], "max": [0.15, 0.2]},
                {"min": [0.25, 0.1], "max": [0.4, 0.2]},
                {"min": [0, 0.2], "max": [0.4, 0.3]},
            ]
        return doc, 0.3
    doc = {
        "simulation": {"dimension": 3, "domain_min": [0, 0, 0], "domain_max": [0.24, 0.24, 0.24], "gravity": [0, -9.81, 0]},
        "fluid": {"spacing": DX, "block": [{"min": [0, 0, 0], "max": [0.24, 0.16, 0.24]}]},
    }
    return doc, 0.16


@pytest.mark.parametrize("dim,jitter", [(2, 0.0), (2, 0.15), (3, 0.0), (3, 0.1)])
def test_tank_surface_and_distance(dim, jitter):
    """(a), (c): block resting in a tank; top layer is surface, floor and side-wall layers are not."""
    doc, H = _tank(dim)
    model, solver, st, data = _state(doc, jitter=jitter, seed=dim)
    phi_max = 0.2 if dim == 2 else 0.1
    sd = SurfaceDistance(DEVICE, 1)  # grows on demand
    flag = wp.zeros(st.n, dtype=wp.int32, device=DEVICE)
    _update(sd, model, solver, st, phi_max, flag, initial=True)
    f = flag.numpy()[: st.n]
    phi = st.numpy("phi").astype(np.float64)
    x = st.numpy("x").astype(np.float64)
    layer = np.rint((data["x"][:, 1] - 0.5 * DX) / DX).astype(int)  # seeded layer index (before jitter)
    top = layer == layer.max()
    assert f[top].all(), f"{(~f[top].astype(bool)).sum()} top-layer particles not detected as surface"
    assert not f[~top].any(), f"{f[~top].sum()} particles below the top layer flagged as surface (walls are not a surface)"
    # the first layers on the floor and beside the side walls are explicitly interior
    lo, hi = np.array(doc["simulation"]["domain_min"]), np.array(doc["simulation"]["domain_max"])
    beside = np.zeros(st.n, dtype=bool)
    for k in [a for a in range(dim) if a != 1]:
        beside |= (x[:, k] - lo[k] < DX) | (hi[k] - x[:, k] < DX)
    floor = x[:, 1] < DX
    assert floor.sum() > 0 and (beside & ~top).sum() > 0
    assert not f[floor].any() and not f[beside & ~top].any()
    # the top layer beside a side wall is still surface
    assert f[beside & top].all()
    exact = np.minimum(H - x[:, 1], phi_max)
    err = np.abs(phi - exact)
    print(f"dim {dim} jitter {jitter}: max |phi - exact| = {err.max() / DX:.3f} dx, mean {err.mean() / DX:.3f} dx")
    assert err.max() < DX
    assert phi.max() <= phi_max + 1e-6 and phi.min() >= 0.0


def test_obstacle_is_not_a_surface():
    """A submerged box obstacle: the particles around it are interior."""
    doc, H = _tank(2, obstacle=True)
    model, solver, st, data = _state(doc)
    sd = SurfaceDistance(DEVICE, st.n)
    flag = wp.zeros(st.n, dtype=wp.int32, device=DEVICE)
    _update(sd, model, solver, st, 0.15, flag, initial=True)
    f = flag.numpy()[: st.n]
    x = st.numpy("x")
    top = x[:, 1] > H - DX
    assert f[top].all() and not f[~top].any()
    phi = st.numpy("phi")
    exact = np.minimum(H - x[:, 1], 0.15)
    assert np.abs(phi - exact).max() < DX


def _disc(centre=(0.0, 0.0), R=0.2):
    return {
        "simulation": {"dimension": 2, "domain_min": [-1, -1], "domain_max": [1, 1], "gravity": [0, 0]},
        "fluid": {"spacing": DX, "sphere": [{"center": list(centre), "radius": R}]},
    }


@pytest.mark.parametrize("phi_max", [0.15, 0.3])
def test_disc_distance(phi_max):
    """(b): a disc of fluid far from every wall, phi ~ min(R - |x - c|, phi_max).

    phi_max = 0.3 > R compares the whole profile: the distance field has a kink at the
    centre, which the smoothing rounds (by about 0.35 dx): there the bound is 1.5 dx.
    """
    R = 0.2
    model, solver, st, data = _state(_disc(R=R))
    sd = SurfaceDistance(DEVICE, st.n)
    flag = wp.zeros(st.n, dtype=wp.int32, device=DEVICE)
    _update(sd, model, solver, st, phi_max, flag, initial=True)
    f = flag.numpy()[: st.n].astype(bool)
    x = st.numpy("x").astype(np.float64)
    rc = np.linalg.norm(x[:, :2], axis=1)
    depth = R - rc
    phi = st.numpy("phi")
    err = np.abs(phi - np.minimum(depth, phi_max))
    h = st.numpy("h").max()
    print(f"disc phi_max {phi_max}: {f.sum()} surface particles, depth {depth[f].min() / DX:.2f}..{depth[f].max() / DX:.2f} dx; "
          f"max |phi - exact| = {err.max() / DX:.3f} dx (off-centre {err[rc > 0.5 * h].max() / DX:.3f} dx), mean {err.mean() / DX:.3f} dx")  # fmt: skip
    assert depth[f].max() < DX  # surface particles are on the rim
    assert f.sum() >= 2 * np.pi * R / DX * 0.9  # and the rim is closed
    assert np.allclose(phi[f], 0.5 * DX, rtol=1e-2)  # a surface particle sits half its spacing inside the surface
    assert err[rc > 0.5 * h].max() < DX
    assert err.max() < 1.5 * DX


def test_warm_start_follows_motion():
    """(d): the disc drifts by 0.3 dx per step (plus a little jitter); 2 warm-started sweeps per step keep phi current.

    (Jitter of 0.05 dx and more on this lattice disc makes the cone test flag the odd
    second-row particle of the staircase rim as surface, 1.3 dx deep: a detection
    limit, not a warm-start one; a cold recomputation gives the same.)
    """
    R, PHI = 0.2, 0.15
    model, solver, st, data = _state(_disc(R=R))
    sd = SurfaceDistance(DEVICE, st.n)
    _update(sd, model, solver, st, PHI, initial=True)
    x0 = data["x"].copy()
    rng = np.random.default_rng(7)
    worst = 0.0
    for step in range(1, 7):
        c = np.array([0.3 * DX * step, 0.15 * DX * step, 0.0])
        x = x0 + c
        x[:, :2] += rng.uniform(-0.02, 0.02, size=(st.n, 2)) * DX
        st.x.assign(np.pad(x, ((0, st.capacity - st.n), (0, 0))).astype(np.float32))
        solver.neighbours(st)
        phi_prev = st.numpy("phi").copy()
        _update(sd, model, solver, st, PHI, sweeps=2)
        phi = st.numpy("phi")
        depth = np.minimum(R - np.linalg.norm(x[:, :2] - c[:2], axis=1), PHI)
        err = np.abs(phi - depth).max()
        worst = max(worst, err)
        r = (st.numpy("m") / model.rest_density) ** 0.5
        assert np.all(np.abs(phi - phi_prev) <= r * (1 + 1e-5) + 1e-7)
    print(f"warm start: worst max |phi - exact| over 6 steps = {worst / DX:.3f} dx")
    assert worst < DX
    assert sd.last_sweeps == 2


def test_change_clamp():
    """(e): the per-step change is clamped to +- r_i; the initialisation is not clamped."""
    doc, H = _tank(2)
    model, solver, st, data = _state(doc)
    phi_max = 0.2
    sd = SurfaceDistance(DEVICE, st.n)
    r = (data["m"] / model.rest_density) ** 0.5
    x = data["x"]
    exact = np.minimum(H - x[:, 1], phi_max)
    # initialisation from a wrong phi: not clamped, reaches the answer
    st.phi.assign(np.zeros(st.capacity, dtype=np.float32))
    _update(sd, model, solver, st, phi_max, initial=True)
    assert np.abs(st.numpy("phi") - exact).max() < DX
    for start in (0.0, phi_max):
        st.phi.assign(np.full(st.capacity, start, dtype=np.float32))
        prev = st.numpy("phi").astype(np.float64)
        _update(sd, model, solver, st, phi_max, sweeps=4)
        phi = st.numpy("phi").astype(np.float64)
        change = phi - prev
        assert np.all(np.abs(change) <= r * (1 + 1e-5) + 1e-7), np.abs(change).max() / r[0]
        # the clamp is active: the deep (start 0) / shallow (start phi_max) particles move by exactly r
        assert np.isclose(np.abs(change).max(), r.max(), rtol=1e-4)
    # repeated steps walk to the answer at <= r per step, also with a full propagation
    for _ in range(int(np.ceil(phi_max / r.min())) + 1):
        _update(sd, model, solver, st, phi_max, full=True)
    assert np.abs(st.numpy("phi") - exact).max() < DX


def test_collapsed_bubble_recovers():
    """Values that are too low (a bubble in the disc closes): phi rises at the clamp rate r per step."""
    from warp_asph.particles import ParticleArrays as PA

    R, PHI = 0.2, 0.15
    model, solver, st, data = _state(_disc(R=R))
    x = data["x"]
    depth = np.minimum(R - np.linalg.norm(x[:, :2], axis=1), PHI)
    keep = np.linalg.norm(x[:, :2], axis=1) > 2.5 * DX
    holed = PA(int(keep.sum()), DEVICE)
    holed.set_from_numpy({k: v[keep] for k, v in data.items()})
    sd = SurfaceDistance(DEVICE, st.n)
    solver.neighbours(holed)
    _update(sd, model, solver, holed, PHI, initial=True)
    phi0 = np.zeros(st.n)
    phi0[keep] = holed.numpy("phi")  # the refilled bubble's particles start at 0
    assert np.abs(phi0 - depth).max() > 5 * DX
    st.phi.assign(np.pad(phi0, (0, st.capacity - st.n)).astype(np.float32))
    solver.neighbours(st)
    errs = []
    for _ in range(8):
        _update(sd, model, solver, st, PHI, sweeps=4)
        errs.append(np.abs(st.numpy("phi") - depth).max() / DX)
    print("bubble: max error per step [dx]", " ".join(f"{e:.2f}" for e in errs))
    assert all(b <= a + 1e-6 for a, b in zip(errs, errs[1:]))
    assert errs[-1] < 1.0


@pytest.mark.parametrize("dim,ratio", [(2, 4), (3, 8)])
def test_mixed_sizes(dim, ratio):
    """Fine particles (the top 6 layers) resting on coarse ones (mass ratio 1:ratio): only the top is surface.

    A fine particle on coarse ones sees the gaps between them; the cone is widened
    for larger neighbours (surface.cone_cos), else the interface is flagged surface.
    """
    from warp_asph.kernels import ETA
    from warp_asph.simulation import lattice_density_factor

    L, H = (0.4, 0.3) if dim == 2 else (0.24, 0.2)
    doc = {
        "simulation": {"dimension": dim, "domain_min": [0] * dim, "domain_max": [L, 0.45] if dim == 2 else [L, 0.3, L], "gravity": [0, -9.81] + [0] * (dim - 2)},
        "fluid": {"spacing": DX, "block": [{"min": [0] * dim, "max": [L, H] if dim == 2 else [L, H, L]}]},
    }  # fmt: skip
    model = Model(parse_scene(doc), DEVICE)
    S = lattice_density_factor(dim, ETA[dim])

    def lattice(dx, ylo, yhi):
        axes = [np.arange(dx / 2, L, dx), np.arange(ylo + dx / 2, yhi - 1e-9, dx)] + ([np.arange(dx / 2, L, dx)] if dim == 3 else [])
        g = np.stack([a.ravel() for a in np.meshgrid(*axes, indexing="ij")], 1)
        return g, np.full(len(g), 1000.0 * dx**dim / S), np.full(len(g), dx)

    y_int = H - 6 * DX
    parts = [lattice(DX * ratio ** (1.0 / dim), 0.0, y_int), lattice(DX, y_int, H)]
    pos, m, sp = (np.concatenate([p[k] for p in parts]) for k in range(3))
    n = len(m)
    x = np.zeros((n, 3))
    x[:, :dim] = pos
    h = ETA[dim] * (m / 1000.0) ** (1.0 / dim)
    st = ParticleArrays(n, DEVICE)
    st.set_from_numpy({"x": x, "v": np.zeros((n, 3)), "m": m, "h": h, "id": np.arange(n), "cls": np.full(n, 2)})
    model.set_h_max(h.max())
    solver = Solver(model)
    solver.neighbours(st)
    sd = SurfaceDistance(DEVICE, n)
    flag = wp.zeros(n, dtype=wp.int32, device=DEVICE)
    phi_max = 0.25 if dim == 2 else 0.15
    _update(sd, model, solver, st, phi_max, flag, initial=True)
    f = flag.numpy()[:n]
    top = x[:, 1] > H - DX
    assert f[top].all() and not f[~top].any(), f"{f[~top].sum()} false surface particles"
    err = np.abs(st.numpy("phi") - np.minimum(H - x[:, 1], phi_max))
    print(f"mixed {dim}-D 1:{ratio}: max |phi - exact| / own spacing = {(err / sp).max():.3f}")
    assert np.all(err < sp)
