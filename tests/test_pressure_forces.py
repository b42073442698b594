"""SPEC (8): pair pressure forces are antisymmetric with h_ij = (h_i + h_j)/2, so they sum to zero
for any configuration of mixed sizes; XSPH viscosity conserves momentum the same way."""

from conftest import DEVICE
import numpy as np
import pytest
import warp as wp

from warp_asph import iisph
from warp_asph.scene import parse_scene
from warp_asph.solver import Model, Solver
from warp_asph.particles import ParticleArrays


def _random_state(dim, n, seed, box: float = 10.0):
    """n particles of random positions in [0, 1]^dim and masses over 1:100, in a domain box of
    half-width ``box`` around the origin."""
    rng = np.random.default_rng(seed)
    L = 1.0
    doc = {
        "simulation": {"dimension": dim, "domain_min": [-box] * dim, "domain_max": [box] * dim, "gravity": [0.0] * dim},
        "fluid": {"spacing": 0.05, "block": [{"min": [0.0] * dim, "max": [L] * dim}]},
    }
    scene = parse_scene(doc)
    model = Model(scene, DEVICE)
    x = np.zeros((n, 3))
    x[:, :dim] = rng.uniform(0, L, size=(n, dim))
    # masses over two orders of magnitude (sizes over 1:100^(1/d)), SPEC (1) for h
    m = 1000.0 * 0.05**dim * 10.0 ** rng.uniform(-2, 0, size=n)
    h = 2.5 * (m / 1000.0) ** (1.0 / dim) * (1.0 if dim == 2 else 0.9)
    st = ParticleArrays(n, DEVICE)
    st.set_from_numpy({"x": x, "v": np.zeros((n, 3)), "m": m, "h": h, "id": np.arange(n), "cls": np.full(n, 2), "p": rng.uniform(0, 1e4, n)})
    model.set_h_max(h.max())
    solver = Solver(model)
    solver.neighbours(st)
    solver.density(st)
    return model, solver, st, rng


@pytest.mark.parametrize("dim", [2, 3])
def test_pressure_forces_sum_to_zero(dim):
    model, solver, st, rng = _random_state(dim, 1500 if dim == 2 else 2000, seed=dim)
    pw = st.pw.numpy()
    pw[: st.n] = st.numpy("p") / (st.numpy("rho") ** 2 * st.numpy("omega"))  # P_i of SPEC (8), as the solve keeps it
    st.pw.assign(pw)
    wp.launch(
        iisph.pressure_accel,
        dim=st.n,
        inputs=[solver.nl.start, solver.nl.end, solver.nl.index, st.x, st.m, st.h, st.pw, st.gw, model.params, solver._one],
        outputs=[st.a_p],
        device=DEVICE,
    )
    m = st.numpy("m").astype(np.float64)
    a = st.numpy("a_p").astype(np.float64)
    # the walls are 10 m away: no wall force
    assert np.abs(st.numpy("gw")).max() == 0.0
    f = m[:, None] * a
    total = np.abs(f.sum(0)).max()
    scale = np.abs(f).sum(0).max()
    assert scale > 0
    assert total / scale < 1e-5, f"net pressure force {total:.3e} vs sum of |forces| {scale:.3e}"
    # and the forces are not trivially zero: mixed sizes do interact
    assert np.count_nonzero(np.linalg.norm(a, axis=1)) > 0.7 * st.n


@pytest.mark.parametrize("dim", [2, 3])
def test_xsph_viscosity_conserves_momentum(dim):
    model, solver, st, rng = _random_state(dim, 800, seed=10 + dim)
    v = np.zeros((st.n, 3))
    v[:, :dim] = rng.normal(size=(st.n, dim))
    st.v.assign(v.astype(np.float32))
    model.params.xsph = 0.5
    dt = wp.array([0.0], dtype=float, device=DEVICE)  # no gravity step: only the viscous exchange
    st.pw.zero_()  # no pressure: no pairing term
    solver.advect(st, dt)  # iisph.advect_kernel
    m = st.numpy("m").astype(np.float64)
    p0 = (m[:, None] * v).sum(0)
    p1 = (m[:, None] * st.numpy("v_adv").astype(np.float64)).sum(0)
    change = np.abs(st.numpy("v_adv") - v).max()
    assert change > 1e-3  # it did something
    assert np.abs(p1 - p0).max() / np.abs(m[:, None] * v).sum(0).max() < 1e-5


@pytest.mark.parametrize("dim", [2, 3])
def test_pairing_repulsion_conserves_momentum_and_separates_pairs(dim):
    """iisph.advect_kernel's pairing term (kernels.pairing_coef): pairs closer than h/3 under
    positive pressure are pushed apart, antisymmetrically (the total momentum does not change),
    and a particle with no neighbour that close feels nothing."""
    model, solver, st, rng = _random_state(dim, 800, seed=20 + dim)
    n = st.n
    x = st.numpy("x").astype(np.float64)
    h = st.numpy("h").astype(np.float64)
    # move every 8th particle next to its successor: pairs at 0.02-0.3 of the support radius
    k = np.arange(0, n - 1, 8)
    off = rng.normal(size=(len(k), 3))
    off[:, dim:] = 0
    off /= np.linalg.norm(off, axis=1)[:, None]
    x[k] = x[k + 1] + off * (rng.uniform(0.02, 0.3, size=len(k)) * h[k])[:, None]
    st.x.assign(x.astype(np.float32))
    solver.neighbours(st)
    st.v.zero_()
    st.p.assign(rng.uniform(100.0, 1000.0, size=n).astype(np.float32))
    solver.density(st)  # rho, Omega and pw = P of that pressure
    model.params.xsph = 0.0
    model.params.gravity = wp.vec3(0.0, 0.0, 0.0)
    dt = wp.array([1.0e-4], dtype=float, device=DEVICE)
    solver.advect(st, dt)  # iisph.advect_kernel
    m = st.numpy("m").astype(np.float64)
    va = st.numpy("v_adv").astype(np.float64)
    mom = (m[:, None] * va).sum(0)
    scale = (m[:, None] * np.abs(va)).sum(0).max()
    assert scale > 0
    assert np.abs(mom).max() / scale < 1e-5
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    close = d < 0.5 * (h[:, None] + h[None, :]) / 3.0
    # each moved pair with no third particle within h/3 of either moves apart
    only = close[k, k + 1] & (close[k].sum(1) == 1) & (close[k + 1].sum(1) == 1)
    assert only.sum() >= 20
    sep = np.einsum("ij,ij->i", va[k] - va[k + 1], x[k] - x[k + 1])
    assert np.all(sep[only] > 0)
    # particles with no neighbour within h/3 are untouched
    alone = ~close.any(axis=1)
    assert alone.sum() >= 100
    assert np.abs(va[alone]).max() == 0.0
