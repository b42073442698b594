"""Kernel W, grad W, dW/dh (SPEC 5, "Kernel") and the wall integrals (SPEC 6), evaluated by the Warp functions."""

from conftest import DEVICE
import numpy as np
import pytest
import warp as wp

from warp_asph.boundary import BoundaryTables, box_fraction, make_tables, orthant_tables
from warp_asph.kernels import kernel_dw_dh, kernel_grad_w, kernel_w


@wp.kernel
def _eval_kernel(
    pts: wp.array(dtype=wp.vec3), h: float, dim: int, w: wp.array(dtype=float), g: wp.array(dtype=wp.vec3), dh: wp.array(dtype=float)
):
    i = wp.tid()
    x = pts[i]
    r = wp.length(x)
    w[i] = kernel_w(r, h, dim)
    g[i] = kernel_grad_w(x, r, h, dim)
    dh[i] = kernel_dw_dh(r, h, dim)


def _eval(pts, h, dim):
    n = len(pts)
    p = wp.array(np.asarray(pts, np.float32), dtype=wp.vec3, device=DEVICE)
    w = wp.zeros(n, dtype=float, device=DEVICE)
    g = wp.zeros(n, dtype=wp.vec3, device=DEVICE)
    dh = wp.zeros(n, dtype=float, device=DEVICE)
    wp.launch(_eval_kernel, dim=n, inputs=[p, float(h), dim], outputs=[w, g, dh], device=DEVICE)
    return w.numpy().astype(np.float64), g.numpy().astype(np.float64), dh.numpy().astype(np.float64)


def _grid(dim, h, cells):
    c = (np.arange(cells) + 0.5) / cells * 2 * h - h
    axes = [c] * dim + [np.zeros(1)] * (3 - dim)
    pts = np.stack([a.ravel() for a in np.meshgrid(*axes, indexing="ij")], axis=1)
    return pts, (2 * h / cells) ** dim


@pytest.mark.parametrize("dim,cells", [(2, 400), (3, 120)])
def test_kernel_normalised_by_quadrature(dim, cells):
    h = 0.37
    pts, dv = _grid(dim, h, cells)
    w, _, _ = _eval(pts, h, dim)
    assert abs(w.sum() * dv - 1.0) < 2e-4
    # and the first moment vanishes (symmetry), the kernel is non-negative
    assert np.all(w >= 0)
    assert np.abs((w[:, None] * pts).sum(0) * dv).max() < 1e-6


@pytest.mark.parametrize("dim", [2, 3])
def test_gradient_and_dh_by_finite_differences(dim):
    rng = np.random.default_rng(1)
    h = 0.5
    n = 400
    pts = rng.uniform(-h, h, size=(n, 3))
    if dim == 2:
        pts[:, 2] = 0
    r = np.linalg.norm(pts, axis=1)
    # stay away from the kernel's breakpoints, where one-sided FD is not second order
    keep = (r > 0.02 * h) & (np.abs(r - 0.5 * h) > 0.01 * h) & (r < 0.99 * h)
    pts = pts[keep]
    w, g, dh = _eval(pts, h, dim)
    eps = 1e-3 * h
    g_fd = np.zeros_like(g)
    for k in range(dim):
        d = np.zeros(3)
        d[k] = eps
        wp_, _, _ = _eval(pts + d, h, dim)
        wm, _, _ = _eval(pts - d, h, dim)
        g_fd[:, k] = (wp_ - wm) / (2 * eps)
    scale = np.abs(g).max()
    assert np.abs(g - g_fd).max() / scale < 2e-3
    whp, _, _ = _eval(pts, h + eps, dim)
    whm, _, _ = _eval(pts, h - eps, dim)
    dh_fd = (whp - whm) / (2 * eps)
    assert np.abs(dh - dh_fd).max() / np.abs(dh).max() < 2e-3


@pytest.mark.parametrize("dim", [2, 3])
def test_orthant_tables(dim):
    F, G, H = orthant_tables(dim)
    n = F.shape[0] - 1
    mid = n // 2
    idx = (0,) * dim
    assert F[idx] == pytest.approx(1.0)
    # the orthant at the origin holds 1/2^d of the radially symmetric kernel
    assert F[(mid,) * dim] == pytest.approx(0.5**dim, abs=2e-3)
    # half space through the kernel centre: 1/2
    assert F[(mid,) + (0,) * (dim - 1)] == pytest.approx(0.5, abs=2e-3)
    # the face integral is minus the derivative of F
    nodes = np.linspace(-1, 1, n + 1)
    dF = np.gradient(F, nodes, axis=0)
    inner = (slice(2, -2),) * dim
    assert np.abs(dF[inner] + G[inner]).max() < 5e-3 * G.max()


@wp.kernel
def _eval_box(pts: wp.array(dtype=wp.vec3), h: float, lo: wp.vec3, hi: wp.vec3, dim: int, tab: BoundaryTables, out: wp.array(dtype=wp.vec4)):
    i = wp.tid()
    out[i] = box_fraction(pts[i], h, lo, hi, dim, tab)


@pytest.mark.parametrize("dim", [2, 3])
def test_box_integral_against_quadrature(dim):
    """The tabulated box integral (with its lattice term removed) matches brute-force quadrature of W over a box."""
    h = 0.1
    tab = make_tables(dim, DEVICE, spacing_over_h=0.0)  # pure integral, no lattice correction
    lo = np.array([0.0, 0.0, 0.0])
    hi = np.array([0.13, 0.2, 0.07]) if dim == 3 else np.array([0.13, 0.2, 0.0])
    rng = np.random.default_rng(3)
    pts = rng.uniform(-0.1, 0.25, size=(12, 3))
    if dim == 2:
        pts[:, 2] = 0
    out = wp.zeros(len(pts), dtype=wp.vec4, device=DEVICE)
    wp.launch(_eval_box, dim=len(pts), inputs=[wp.array(pts.astype(np.float32), dtype=wp.vec3, device=DEVICE), h, wp.vec3(*lo), wp.vec3(*hi), dim, tab], outputs=[out], device=DEVICE)
    got = out.numpy()
    from warp_asph.kernels import w_np

    m = 160 if dim == 2 else 60
    axes = [np.linspace(lo[k], hi[k], int(m * (hi[k] - lo[k]) / 0.1) + 1) for k in range(dim)]
    cells = [0.5 * (a[1:] + a[:-1]) for a in axes]
    vol = np.prod([a[1] - a[0] for a in axes])
    Y = np.stack([c.ravel() for c in np.meshgrid(*cells, indexing="ij")], axis=1)
    for p, (val, *grad) in zip(pts, got):
        r = np.linalg.norm(Y - p[:dim], axis=1)
        ref = w_np(r, h, dim).sum() * vol
        assert val == pytest.approx(ref, abs=3e-3)


@pytest.mark.parametrize("dim", [2, 3])
def test_initial_density_at_walls_is_rest_density(dim):
    """VALIDATION.md: with the first layer half a spacing from each wall, the wall brings the density to rest (about 1%)."""
    from warp_asph import Simulation
    from warp_asph.scene import parse_scene

    if dim == 2:
        doc = {"simulation": {"dimension": 2, "domain_min": [0, 0], "domain_max": [0.4, 0.5]}, "fluid": {"spacing": 0.02, "block": [{"min": [0, 0], "max": [0.4, 0.3]}]}}
    else:
        doc = {"simulation": {"dimension": 3, "domain_min": [0, 0, 0], "domain_max": [0.2, 0.3, 0.2]}, "fluid": {"spacing": 0.02, "block": [{"min": [0, 0, 0], "max": [0.2, 0.2, 0.2]}]}}
    sim = Simulation(parse_scene(doc), device=DEVICE)
    p = sim.particles()
    x, rho = p["position"], p["density"]
    dx = 0.02
    top = 0.3 if dim == 2 else 0.2
    below_surface = x[:, 1] < top - 3 * dx  # the free surface is deficient by construction
    err = np.abs(rho[below_surface] / 1000.0 - 1.0)
    assert err.max() < 0.01, f"max initial density error {err.max():.4f}"
    # first layer and corner explicitly
    corner = np.argmin(np.sum(x, axis=1))
    assert abs(rho[corner] / 1000 - 1) < 0.01


@pytest.mark.parametrize("dim", [2, 3])
def test_initial_lattice_fits_walls_at_any_spacing(dim):
    """A spacing that does not divide the domain: the lattice is fitted (simulation.lattice_spacing), so
    the outer layers sit half a spacing from both walls and the initial density stays at rest there
    (anchored at domain_min alone, the last layer stood 0.25 dx from the far wall here)."""
    from warp_asph import Simulation
    from warp_asph.scene import parse_scene

    dx = 0.02
    if dim == 2:
        lo, hi, top = [0.0, 0.0], [0.415, 0.5], 0.3
        block = {"min": [0.0, 0.0], "max": [0.415, top]}
    else:
        lo, hi, top = [0.0, 0.0, 0.0], [0.215, 0.3, 0.175], 0.2
        block = {"min": [0.0, 0.0, 0.0], "max": [0.215, top, 0.175]}
    doc = {"simulation": {"dimension": dim, "domain_min": lo, "domain_max": hi}, "fluid": {"spacing": dx, "block": [block]}}
    sim = Simulation(parse_scene(doc), device=DEVICE)
    p = sim.particles()
    x, rho = p["position"][:, :dim].astype(np.float64), p["density"]
    for k in range(dim):
        if k == 1:
            continue  # the free surface's axis
        step = (hi[k] - lo[k]) / round((hi[k] - lo[k]) / dx)
        assert x[:, k].min() - lo[k] == pytest.approx(0.5 * step, rel=1e-4)
        assert hi[k] - x[:, k].max() == pytest.approx(0.5 * step, rel=1e-4)
    below_surface = x[:, 1] < top - 3 * dx
    err = np.abs(rho[below_surface] / 1000.0 - 1.0)
    assert err.max() < 0.01, f"max initial density error {err.max():.4f}"


@pytest.mark.parametrize("dim", [2, 3])
def test_box_gradient_is_the_central_difference_of_the_value(dim):
    """box_fraction's gradient is (value(x + e) - value(x - e)) / 2e along each axis, e = 1e-3 h,
    also where it skips an axis whose faces are both beyond the support (the component is then
    exactly 0): against its own value at the shifted points, to the value's float32 rounding over
    2e (about 5e-4), and exactly 0 where the axis is skipped."""
    h = 0.1
    tab = make_tables(dim, DEVICE, spacing_over_h=0.5)
    lo, hi = np.array([0.0, 0.0, 0.0]), (np.array([0.6, 0.5, 0.4]) if dim == 3 else np.array([0.6, 0.5, 0.0]))
    rng = np.random.default_rng(11)
    pts = rng.uniform(0.01, 0.59, size=(400, 3)).astype(np.float32) * np.array([1.0, 0.5 / 0.6, 0.4 / 0.6], dtype=np.float32)
    if dim == 2:
        pts[:, 2] = 0
    e = np.float32(1.0e-3) * np.float32(h)
    shifted = [pts]
    for k in range(dim):
        for sgn in (1, -1):
            q = pts.copy()
            q[:, k] = pts[:, k] + sgn * e
            shifted.append(q)
    allp = np.concatenate(shifted).astype(np.float32)
    out = wp.zeros(len(allp), dtype=wp.vec4, device=DEVICE)
    wp.launch(_eval_box, dim=len(allp), inputs=[wp.array(allp, dtype=wp.vec3, device=DEVICE), h, wp.vec3(*lo), wp.vec3(*hi), dim, tab], outputs=[out], device=DEVICE)
    got = out.numpy().reshape(1 + 2 * dim, len(pts), 4)
    near = 0
    for k in range(dim):
        vp, vm = got[1 + 2 * k, :, 0], got[2 + 2 * k, :, 0]
        want = (vp.astype(np.float64) - vm) / (2.0 * float(e))
        # box_influence's early exit (value 1, no gradient, for a kernel wholly inside) is a step
        # of the lattice term's size at distance h from a face: points within 2e of it are left out
        d = np.minimum(np.abs(pts[:, :dim] - lo[:dim]), np.abs(hi[:dim] - pts[:, :dim]))
        ok = np.all(np.abs(d - h) > 2 * e, axis=1)
        assert ok.sum() > 300
        assert np.allclose(got[0, ok, 1 + k], want[ok], rtol=1e-4, atol=1e-3), k
        flat = (pts[:, k] - lo[k] >= 1.01 * h + e) & (hi[k] - pts[:, k] >= 1.01 * h + e)
        assert flat.any() and np.all(got[0, flat, 1 + k] == 0.0) and np.array_equal(vp[flat], vm[flat]), k
        near += np.count_nonzero(want)
    assert near > 50  # some points are near faces: the gradient is not trivially zero
