"""The comparison switches of [adaptivity] (benchmarks/stability_map.py): blending = false
leaves beta = 0 after splits and merges; split_patterns = "naive" puts the naive patterns
on the device, and those have a higher density error E than the optimised table."""

from conftest import DEVICE
import numpy as np
import pytest

from warp_asph.adaptivity import operations as ops
from warp_asph.adaptivity import patterns as pat
from warp_asph.adaptivity.controller import Adaptivity
from warp_asph.kernels import ETA
from warp_asph.particles import ParticleArrays
from warp_asph.scene import SceneError, parse_scene
from warp_asph.simulation import lattice_density_factor
from warp_asph.solver import Model, Solver


def _doc(dim, dx, **adapt):
    # phi_max must exceed half the base spacing (scene.py): the tests at dx = 0.25 pass phi_max = 2.0
    return {
        "simulation": {"dimension": dim, "domain_min": [-0.5] * dim, "domain_max": [1.5] * dim, "gravity": [0.0] * dim},
        "fluid": {"spacing": dx, "block": [{"min": [0.0] * dim, "max": [1.0] * dim}]},
        "adaptivity": {"enabled": True, "ratio": 100.0, "phi_max": 0.5, **adapt},
    }


def _heavy_and_light(blending, dim=2, n_side=16):
    """A lattice whose particles are 3 x m_opt (split) or 0.3 x m_opt (merge), alternating."""
    dx = 1.0 / n_side
    scene = parse_scene(_doc(dim, dx, blending=blending))
    model = Model(scene, DEVICE)
    ad = Adaptivity(model, lattice_density_factor(dim, ETA[dim]))
    ad.params.split_delay = 1
    g = (np.arange(n_side) + 0.5) * dx
    X = np.stack([a.ravel() for a in np.meshgrid(*([g] * dim), indexing="ij")], axis=1)
    n = len(X)
    x = np.zeros((n, 3))
    x[:, :dim] = X
    phi = np.full(n, 0.25)
    m_opt = ad.m_base * (0.25 / 0.5 * (1 - 1 / 100.0) + 1 / 100.0)
    m = np.where(np.arange(n) % 2 == 0, 3.0, 0.3) * m_opt
    st = ParticleArrays(n, DEVICE)
    st.set_from_numpy({"x": x, "m": m, "h": ETA[dim] * (m / 1000.0) ** (1 / dim), "id": np.arange(n), "cls": np.full(n, 2), "phi": phi, "rho": np.full(n, 1000.0)})
    solver = Solver(model)
    solver.adaptivity = ad
    ad.update_h_max(st)
    solver.neighbours(st)
    c = ad.distribute(solver, st)
    return c, st.numpy("beta")


@pytest.mark.parametrize("blending", [True, False])
def test_blending_switch_sets_beta_after_split_and_merge(blending):
    c, beta = _heavy_and_light(blending)
    assert c.splits > 20 and c.merges > 5, (c.splits, c.merges)
    if blending:
        # SPEC 4: children start at beta = 0.5 (3 per split), merge receivers at 0.2
        assert np.count_nonzero(np.isclose(beta, ops.BETA_SPLIT)) == 3 * c.splits
        assert np.count_nonzero(np.isclose(beta, ops.BETA_MERGE)) >= c.merges
    else:
        assert np.all(beta == 0.0)


@pytest.mark.parametrize("dim", [2, 3])
def test_naive_split_patterns_switch(dim):
    scene = parse_scene(_doc(dim, 0.25, split_patterns="naive", phi_max=2.0))
    ad = Adaptivity(Model(scene, DEVICE), lattice_density_factor(dim, ETA[dim]))
    opt = pat.load_split_patterns()[dim]
    naive = pat.naive_table(dim, opt.nmax)
    # the device table the split kernel reads is the naive one, laid out as the optimised one
    assert np.array_equal(ad.pat_start.numpy(), opt.start)
    assert np.allclose(ad.pat_offsets.numpy(), naive.offsets)
    for n in range(2, 9):
        p_opt, p_naive = opt.pattern(n), naive.pattern(n)
        assert np.abs(p_opt - p_naive).max() > 0.02, n
        # both keep the children's centre of mass at the parent
        assert np.allclose(p_naive[:, :dim].mean(0), 0.0, atol=1e-6)
        e_opt = pat.total_from_rms(dim, n, *pat.pattern_energy(dim, p_opt))
        e_naive = pat.total_from_rms(dim, n, *pat.pattern_energy(dim, p_naive))
        assert e_naive > 1.2 * e_opt, (n, e_naive, e_opt)


def test_switches_are_validated():
    with pytest.raises(SceneError) as e:
        parse_scene(_doc(2, 0.25, split_patterns="random", phi_max=2.0))
    assert e.value.key == "adaptivity.split_patterns"
    with pytest.raises(SceneError) as e:
        parse_scene(_doc(2, 0.25, blending=1, phi_max=2.0))
    assert e.value.key == "adaptivity.blending"
    s = parse_scene(_doc(2, 0.25, phi_max=2.0))
    assert s.adaptivity.blending is True and s.adaptivity.split_patterns == "optimised"
