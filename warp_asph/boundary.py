"""Boundaries that work for every particle size (SPEC 6).

Walls contribute to a particle's density the kernel integrated over the solid:

    rho_wall_i = rho_0 * lambda_i,   lambda_i = integral over the solid of W(|x_i - y|, h_i) dy

and the pressure force uses the particle's own pressure mirrored onto the wall,
with grad(rho_0 lambda_i) in the place of sum_j m_j grad W_ij.

For axis-aligned boxes the integral is *exact* for any particle size, edges
and corners included: the integral over a box is an inclusion-exclusion sum of
orthant integrals

    F(a_1, .., a_d) = integral over {y_k > a_k for all k} of W(|y|, 1) dy

(in units of h, a_k clamped to [-1, 1]), tabulated once on a grid.  A box of
fluid walls (the domain) contributes 1 - fraction(inside the domain box); a box
obstacle contributes fraction(inside the obstacle).  A second table H = dG/da of
the face integral G(a; b, ...) = -dF/da gives the lattice (midpoint-rule) term of
box_value; the gradient is the central difference of the tabulated value.
This replaces the 1-D half-space table of SPEC 6 with its exact multi-wall form: a 1-D table double-counts the corner of a box
(VALIDATION.md reports 1.89 rho_0 in a corner for a tool that does that).

Positions are also enforced geometrically after every step: a particle that
would cross a wall (domain or obstacle) in one step is stopped at its entry
point with the normal velocity removed, so no particle of any size or speed
leaves the domain or tunnels through an obstacle.
"""

from __future__ import annotations

import functools

import numpy as np
import warp as wp

from .kernels import w_np

#: cells per axis of the orthant tables (nodes = cells + 1)
TABLE_CELLS = {2: 256, 3: 96}


@functools.lru_cache(maxsize=None)
def orthant_tables(dim: int, cells: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(F, G) on the node grid a_k = -1 + 2 k / cells, float64.

    F[k, l(, m)] = integral of W(., 1) over {y_1 > a_k, y_2 > a_l (, y_3 > a_m)}
    G[k, l(, m)] = integral of W(., 1) over the face {y_1 = a_k, y_2 > a_l (, y_3 > a_m)}
    H[k, l(, m)] = dG/da_1 (the lattice correction below)
    Midpoint sums on the cells, normalised so that F(-1, ..) = 1 exactly.
    """
    n = cells or TABLE_CELLS[dim]
    nodes = np.linspace(-1.0, 1.0, n + 1)
    centres = 0.5 * (nodes[1:] + nodes[:-1])
    d = 2.0 / n
    if dim == 2:
        X, Y = np.meshgrid(centres, centres, indexing="ij")
        wc = w_np(np.hypot(X, Y), 1.0, 2) * d * d
        total = wc.sum()
        F = np.zeros((n + 1, n + 1))
        F[:n, :n] = wc[::-1, ::-1].cumsum(0).cumsum(1)[::-1, ::-1]
        F /= total
        XN, YC = np.meshgrid(nodes, centres, indexing="ij")
        wf = w_np(np.hypot(XN, YC), 1.0, 2) * d
        G = np.zeros((n + 1, n + 1))
        G[:, :n] = wf[:, ::-1].cumsum(1)[:, ::-1]
        G /= total
    else:
        X, Y, Z = np.meshgrid(centres, centres, centres, indexing="ij")
        wc = w_np(np.sqrt(X * X + Y * Y + Z * Z), 1.0, 3) * d**3
        total = wc.sum()
        F = np.zeros((n + 1, n + 1, n + 1))
        F[:n, :n, :n] = wc[::-1, ::-1, ::-1].cumsum(0).cumsum(1).cumsum(2)[::-1, ::-1, ::-1]
        F /= total
        XN, YC, ZC = np.meshgrid(nodes, centres, centres, indexing="ij")
        wf = w_np(np.sqrt(XN * XN + YC * YC + ZC * ZC), 1.0, 3) * d * d
        G = np.zeros((n + 1, n + 1, n + 1))
        G[:, :n, :n] = wf[:, ::-1, ::-1].cumsum(1).cumsum(2)[:, ::-1, ::-1]
        G /= total
    H = np.gradient(G, nodes, axis=0)
    return F, G, H


@wp.struct
class BoundaryTables:
    """Orthant tables on the device; the unused dimension's tables are 1-element placeholders."""

    f2: wp.array2d(dtype=float)
    h2: wp.array2d(dtype=float)
    f3: wp.array3d(dtype=float)
    h3: wp.array3d(dtype=float)
    n2: int
    n3: int
    #: (dx / h)^2 / 24 of the particles' lattice: weight of the midpoint-rule boundary correction
    em: float


def make_tables(dim: int, device, spacing_over_h: float) -> BoundaryTables:
    """Device tables for dimension dim; spacing_over_h = dx / h of the particles (1/eta up to the lattice factor)."""
    t = BoundaryTables()
    F, _, H = orthant_tables(dim)  # G only serves to build H: the gradient is taken from F and H
    put = lambda a: wp.array(a.astype(np.float32), dtype=float, device=device)  # noqa: E731
    z2 = lambda: wp.zeros((1, 1), dtype=float, device=device)  # noqa: E731
    z3 = lambda: wp.zeros((1, 1, 1), dtype=float, device=device)  # noqa: E731
    if dim == 2:
        t.f2, t.h2 = put(F), put(H)
        t.f3, t.h3 = z3(), z3()
        t.n2, t.n3 = F.shape[0] - 1, 0
    else:
        t.f2, t.h2 = z2(), z2()
        t.f3, t.h3 = put(F), put(H)
        t.n2, t.n3 = 0, F.shape[0] - 1
    t.em = float(spacing_over_h) ** 2 / 24.0
    return t


@wp.func
def _tcoord(a: float, n: int) -> float:
    return wp.clamp((a + 1.0) * 0.5 * float(n), 0.0, float(n))


@wp.func
def _lerp2(t: wp.array2d(dtype=float), a: float, b: float, n: int) -> float:
    u = _tcoord(a, n)
    v = _tcoord(b, n)
    i = wp.min(int(u), n - 1)
    j = wp.min(int(v), n - 1)
    fu = u - float(i)
    fv = v - float(j)
    return (
        (1.0 - fu) * ((1.0 - fv) * t[i, j] + fv * t[i, j + 1])
        + fu * ((1.0 - fv) * t[i + 1, j] + fv * t[i + 1, j + 1])
    )


@wp.func
def _lerp3(t: wp.array3d(dtype=float), a: float, b: float, c: float, n: int) -> float:
    u = _tcoord(a, n)
    v = _tcoord(b, n)
    w = _tcoord(c, n)
    i = wp.min(int(u), n - 1)
    j = wp.min(int(v), n - 1)
    k = wp.min(int(w), n - 1)
    fu = u - float(i)
    fv = v - float(j)
    fw = w - float(k)
    c00 = (1.0 - fw) * t[i, j, k] + fw * t[i, j, k + 1]
    c01 = (1.0 - fw) * t[i, j + 1, k] + fw * t[i, j + 1, k + 1]
    c10 = (1.0 - fw) * t[i + 1, j, k] + fw * t[i + 1, j, k + 1]
    c11 = (1.0 - fw) * t[i + 1, j + 1, k] + fw * t[i + 1, j + 1, k + 1]
    return (1.0 - fu) * ((1.0 - fv) * c00 + fv * c01) + fu * ((1.0 - fv) * c10 + fv * c11)


@wp.func
def inside_box(x: wp.vec3, lo: wp.vec3, hi: wp.vec3, dim: int) -> int:
    for k in range(dim):
        if x[k] <= lo[k] or x[k] >= hi[k]:
            return 0
    return 1


@wp.func
def box_value(x: wp.vec3, h: float, lo: wp.vec3, hi: wp.vec3, dim: int, tab: BoundaryTables) -> float:
    """Lattice-consistent integral of W(|x - y|, h) over the box [lo, hi].

    Inclusion-exclusion of orthant integrals F over the 2^d corners, each with the
    midpoint-rule boundary correction (dx/h)^2/24 * sum_k dG/da_k: a particle's
    neighbours sample the kernel on a lattice of spacing dx, and over a half-space
    that sum exceeds the integral by (dx^2/24) times the kernel's slice derivative
    at the face (Euler-Maclaurin).  Without it the first layer at dx/2 from a wall
    starts 2.0 % (2-D) / 2.8 % (3-D) above rest density and the fluid is kicked off
    the wall; with it 0.4 %.
    """
    inv_h = 1.0 / h
    lx = (lo[0] - x[0]) * inv_h
    hx = (hi[0] - x[0]) * inv_h
    ly = (lo[1] - x[1]) * inv_h
    hy = (hi[1] - x[1]) * inv_h
    lz = float(0.0)
    hz = float(0.0)
    if dim == 3:
        lz = (lo[2] - x[2]) * inv_h
        hz = (hi[2] - x[2]) * inv_h
    val = float(0.0)
    # the 2^d corners in a loop of runtime length (corner c = cx cy cz in binary, the order of
    # three nested loops): Warp unrolls loops of constant length, and this function is called
    # in loops itself; unrolled, its 8 corners x 4 table reads made density_walls_kernel 255
    # registers and 354 KB of code (docs/performance.md, session 12)
    for c in range(1 << dim):
        cx = c >> (dim - 1)
        cy = (c >> (dim - 2)) & 1
        ax = lx
        sx = 1.0
        if cx == 1:
            ax = hx
            sx = -1.0
        ay = ly
        sy = 1.0
        if cy == 1:
            ay = hy
            sy = -1.0
        # An orthant beyond the support along an axis (a_k >= 1) has F = 0 and every H with a_k
        # among its orthant bounds = 0 exactly (the tables are 0 on those faces; only H's own face
        # coordinate, its first argument, may be nonzero there): with two such axes the corner adds
        # exactly 0, with one only the H whose first argument it is.  Beside one face of the box
        # that leaves 7 of the 32 table reads (3-D; 2 of 12 in 2-D), the same sum to the bit
        # (docs/performance.md, session 17).
        far_x = ax >= 1.0
        far_y = ay >= 1.0
        if dim == 2:
            n2 = tab.n2
            if far_x and far_y:
                continue
            if far_x:
                val += sx * sy * (tab.em * _lerp2(tab.h2, ax, ay, n2))
            elif far_y:
                val += sx * sy * (tab.em * _lerp2(tab.h2, ay, ax, n2))
            else:
                val += sx * sy * (_lerp2(tab.f2, ax, ay, n2) + tab.em * (_lerp2(tab.h2, ax, ay, n2) + _lerp2(tab.h2, ay, ax, n2)))
        else:
            n3 = tab.n3
            az = lz
            sz = 1.0
            if (c & 1) == 1:
                az = hz
                sz = -1.0
            far_z = az >= 1.0
            n_far = int(far_x) + int(far_y) + int(far_z)
            if n_far >= 2:
                continue
            # F(ax, ay, az) + em (G(ax, ay, az) + G(ay, ax, az) + G(az, ax, ay)), the four
            # table reads in a loop too (one inlined _lerp3); with one far axis only q = 1, 2 or
            # 3, the H whose first argument is that axis
            q_only = int(-1)
            if far_x:
                q_only = 1
            elif far_y:
                q_only = 2
            elif far_z:
                q_only = 3
            f = float(0.0)
            cc = float(0.0)
            for q in range(dim + 1):
                if q_only >= 0 and q != q_only:
                    continue
                u = ax
                v = ay
                w = az
                if q == 2:
                    u = ay
                    v = ax
                elif q == 3:
                    u = az
                    v = ax
                    w = ay
                if q == 0:
                    f = _lerp3(tab.f3, u, v, w, n3)
                else:
                    t = _lerp3(tab.h3, u, v, w, n3)
                    if q == 1 or q == q_only:
                        cc = t
                    else:
                        cc = cc + t
            val += sx * sy * sz * (f + tab.em * cc)
    return val


@wp.func
def box_influence(x: wp.vec3, h: float, lo: wp.vec3, hi: wp.vec3, dim: int) -> int:
    """0 if the kernel of support h at x lies wholly inside or wholly outside [lo, hi]; 1 if it straddles a face."""
    inside = int(1)
    for k in range(dim):
        if x[k] < lo[k] - h or x[k] > hi[k] + h:
            return 0
        if x[k] < lo[k] + h or x[k] > hi[k] - h:
            inside = 0
    if inside == 1:
        return 0
    return 1


@wp.func
def box_fraction(x: wp.vec3, h: float, lo: wp.vec3, hi: wp.vec3, dim: int, tab: BoundaryTables) -> wp.vec4:
    """box_value and its gradient in x (central differences of the tabulated, piecewise-linear value)."""
    if box_influence(x, h, lo, hi, dim) == 0:
        v0 = float(0.0)
        if inside_box(x, lo, hi, dim) == 1:
            v0 = 1.0
        return wp.vec4(v0, 0.0, 0.0, 0.0)
    e = 1.0e-3 * h
    val = float(0.0)
    plus = float(0.0)
    g = wp.vec3(0.0)
    # sample s = 0: x; s = 2k + 1, 2k + 2: x +- e along axis k (one inlined box_value).  Along an
    # axis whose two faces are both beyond the support of x +- e (with 1 % to spare for
    # rounding), every table coordinate of that axis clamps the same way for x, x + e and x - e:
    # the two samples equal the value and the gradient component is exactly 0, so they are
    # skipped (beside the floor only the vertical pair is evaluated; docs/performance.md, session 17)
    reach = 1.01 * h + e
    for s in range(2 * dim + 1):
        xs = x
        k = (s - 1) // 2
        if s > 0:
            if x[k] - lo[k] >= reach and hi[k] - x[k] >= reach:
                continue
            if s % 2 == 1:
                xs[k] = x[k] + e
            else:
                xs[k] = x[k] - e
        v = box_value(xs, h, lo, hi, dim, tab)
        if s == 0:
            val = v
        elif s % 2 == 1:
            plus = v
        else:
            g[k] = (plus - v) / (2.0 * e)
    return wp.vec4(val, g[0], g[1], g[2])


@wp.func
def box_fraction_dh(x: wp.vec3, h: float, lo: wp.vec3, hi: wp.vec3, dim: int, tab: BoundaryTables) -> float:
    """d/dh of the integral of W(|x - y|, h) over [lo, hi] (for Omega, SPEC 7).

    Central difference in h of the tabulated value.
    """
    if box_influence(x, h * 1.01, lo, hi, dim) == 0:
        return 0.0
    eps = 1.0e-3 * h
    vp = float(0.0)
    vm = float(0.0)
    for s in range(2 + dim - dim):  # runtime length: one inlined box_value
        hs = h + eps
        if s == 1:
            hs = h - eps
        v = box_value(x, hs, lo, hi, dim, tab)
        if s == 0:
            vp = v
        else:
            vm = v
    return (vp - vm) / (2.0 * eps)


@wp.func
def wall_box(b: int, domain_corner: wp.vec3, obstacle_corners: wp.array(dtype=wp.vec3)) -> wp.vec3:
    """Corner of wall box b: b = 0 the domain box, b > 0 obstacle b - 1 (wall_density's loop)."""
    if b == 0:
        return domain_corner
    return obstacle_corners[b - 1]


@wp.func
def wall_density(
    x: wp.vec3,
    h: float,
    dim: int,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
    tab: BoundaryTables,
) -> wp.vec4:
    """lambda_i and grad lambda_i of all walls (domain box + obstacles), packed (value, gradient)."""
    # the domain box (b = 0) and the obstacles in one loop: one inlined box_fraction
    out = wp.vec4(0.0)
    for b in range(obstacles_lo.shape[0] + 1):
        f = box_fraction(x, h, wall_box(b, domain_lo, obstacles_lo), wall_box(b, domain_hi, obstacles_hi), dim, tab)
        if b == 0:
            out = wp.vec4(1.0 - f[0], -f[1], -f[2], -f[3])
        else:
            out = out + f
    return out


@wp.func
def wall_density_dh(
    x: wp.vec3,
    h: float,
    dim: int,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
    tab: BoundaryTables,
) -> float:
    out = float(0.0)
    for b in range(obstacles_lo.shape[0] + 1):
        f = box_fraction_dh(x, h, wall_box(b, domain_lo, obstacles_lo), wall_box(b, domain_hi, obstacles_hi), dim, tab)
        if b == 0:
            out = -f
        else:
            out += f
    return out


# ---------------------------------------------------------------------------
# geometric enforcement: nothing leaves the domain, nothing tunnels
# ---------------------------------------------------------------------------


@wp.func
def segment_box_entry(x0: wp.vec3, x1: wp.vec3, lo: wp.vec3, hi: wp.vec3, dim: int) -> wp.vec2:
    """Slab test of the segment x0 -> x1 against [lo, hi]: (t_enter, axis) or (2, -1) if no entry."""
    t_enter = float(-1.0e30)
    t_exit = float(1.0e30)
    axis = int(-1)
    hit = int(1)
    for k in range(dim):
        dx = x1[k] - x0[k]
        if wp.abs(dx) < 1.0e-20:
            if x0[k] < lo[k] or x0[k] > hi[k]:
                hit = 0
        else:
            ta = (lo[k] - x0[k]) / dx
            tb = (hi[k] - x0[k]) / dx
            tn = wp.min(ta, tb)
            tf = wp.max(ta, tb)
            if tn > t_enter:
                t_enter = tn
                axis = k
            t_exit = wp.min(t_exit, tf)
    if hit == 1 and t_enter <= t_exit and t_enter >= 0.0 and t_enter <= 1.0 and axis >= 0:
        return wp.vec2(t_enter, float(axis))
    return wp.vec2(2.0, -1.0)


@wp.func
def clamp_into_domain(xi: wp.vec3, vi: wp.vec3, e: float, dim: int, domain_lo: wp.vec3, domain_hi: wp.vec3):
    """Clamp a position e inside the domain box and remove the velocity into the wall it touches."""
    for a in range(dim):
        lo_a = domain_lo[a] + e
        hi_a = domain_hi[a] - e
        if xi[a] < lo_a:
            xi[a] = lo_a
            if vi[a] < 0.0:
                vi[a] = 0.0
        if xi[a] > hi_a:
            xi[a] = hi_a
            if vi[a] > 0.0:
                vi[a] = 0.0
    return xi, vi


@wp.kernel
def enforce_walls(
    x_old: wp.array(dtype=wp.vec3),
    m: wp.array(dtype=float),
    rest_density: float,
    margin_fraction: float,
    dim: int,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """Stop particles at walls: clamp into the domain, stop at an obstacle's entry point.

    The margin, margin_fraction of the particle's own spacing (m / rho_0)^(1/d), keeps
    particles off the wall so that the wall integral stays well defined.  Normal velocity into a wall is removed.
    """
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    xi = x[i]
    vi = v[i]
    e = margin_fraction * wp.pow(m[i] / rest_density, 1.0 / float(dim))
    # obstacles, expanded by the margin: segment test from the previous position
    for k in range(obstacles_lo.shape[0]):
        lo = obstacles_lo[k] - wp.vec3(e)
        hi = obstacles_hi[k] + wp.vec3(e)
        if dim == 2:
            lo = wp.vec3(lo[0], lo[1], -1.0)
            hi = wp.vec3(hi[0], hi[1], 1.0)
        x0 = x_old[i]
        if inside_box(x0, lo, hi, dim) == 1:
            # started inside (should not happen): push out through the nearest face
            best = float(1.0e30)
            ax = int(0)
            side = float(0.0)
            for a in range(dim):
                dl = x0[a] - lo[a]
                dh = hi[a] - x0[a]
                if dl < best:
                    best = dl
                    ax = a
                    side = -1.0
                if dh < best:
                    best = dh
                    ax = a
                    side = 1.0
            if side < 0.0:
                xi[ax] = lo[ax]
            else:
                xi[ax] = hi[ax]
            if vi[ax] * side < 0.0:
                vi[ax] = 0.0
        else:
            hit = segment_box_entry(x0, xi, lo, hi, dim)
            if hit[1] >= 0.0:
                ax = int(hit[1])
                t = hit[0]
                xi = x0 + (xi - x0) * t
                # place exactly on the face it entered through
                if x0[ax] <= lo[ax]:
                    xi[ax] = lo[ax]
                    if vi[ax] > 0.0:
                        vi[ax] = 0.0
                else:
                    xi[ax] = hi[ax]
                    if vi[ax] < 0.0:
                        vi[ax] = 0.0
    # domain: clamp
    xi, vi = clamp_into_domain(xi, vi, e, dim, domain_lo, domain_hi)
    x[i] = xi
    v[i] = vi
