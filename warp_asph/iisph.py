"""Implicit incompressible SPH (Ihmsen et al. 2014) for particles of individually
varying mass m_i and support radius h_i, in the grad-h form of SPEC (6)-(8).

With P_i = p_i / (rho_i^2 Omega_i) and pair support h_ij = (h_i + h_j) / 2:

    a_i^p        = -sum_j m_j (P_i + P_j) grad W_ij - 2 P_i gw_i                 (8) + wall
    drho_i/dt    = (1/Omega_i) [ sum_j m_j v_ij . grad W_ij + v_i . gw_i ]       (6) + wall
    (A p)_i      = dt^2 / Omega_i [ sum_j m_j (a_i^p - a_j^p) . grad W_ij + a_i^p . gw_i ]
    rho_adv_i    = rho_i - (1 - kappa) clamp(rho_i - rho_0, -b, b) + dt drho_i/dt (v_adv)
    A p          = rho_0 - rho_adv     (solved by relaxed Jacobi, p >= 0)

Density-error relaxation, kappa = [solver] density_relaxation: Ihmsen et al.'s source
term (kappa = 1, SPEC 5) removes the whole current density error within one step, with
velocities ~ error h / dt.  The error left at the start of a step is mostly the last
solve's own residual, and removing it in full every step drove settled tanks into a
jitter that did not decay (uniform 0.03 m tank at 0.1 %: floor layer at 0.4-0.8 m/s
after 0.6 s; 2-D adaptive tank: bursts of 0.5-1 m/s in the coarse floor layer;
docs/validation.md).  kappa < 1 removes that share per step, as Asai et al. 2012 relax
the density-invariance term ("A stabilized incompressible SPH method by relaxing the
density invariance condition", J. Appl. Math.), up to b = RELAXATION_BAND tolerances
of error; the excess (a splash) is still removed at once.  The error reported and held to the
tolerance is the predicted error of the real density,
(rho_i + dt drho/dt + (A p)_i - rho_0) / rho_0 = relaxed residual + (1 - kappa) clamp(rho_i - rho_0, -b, b) / rho_0,
so kappa < 1 costs iterations (the relaxed system must be solved to about kappa times the
tolerance), and a step that starts off rest density ends above the tolerance, by at most
(1 - kappa) b (pressure_convergence_kernel).  [solver] wall_density_relaxation sets a smaller
kappa within one support radius of a wall only (particle_kappa), where the jitter starts.

where gw_i = rho_0 grad lambda_i is the walls' counterpart of sum_j m_j grad W_ij
(boundary.py) and the wall pressure is the particle's own, mirrored.  The
diagonal follows from the same expressions (derivation in ``iisph_setup``).
Pair forces m_i m_j (P_i + P_j) grad W_ij are antisymmetric because grad W_ij
uses the symmetric h_ij: fluid-fluid pressure forces sum to zero exactly.

Viscosity is XSPH (Schechter & Bridson 2012 form, symmetric in i and j so that
momentum is conserved): v_i += eps sum_j 2 m_j / (rho_i + rho_j) (v_j - v_i) W_ij,
eps = [fluid] viscosity (dimensionless).
"""

from __future__ import annotations

import os

import warp as wp

from .boundary import BoundaryTables, wall_density, wall_density_dh
from .mesh_boundary import MeshWalls, walls_density_dh
from .kernels import kernel_dw_dh, kernel_grad_coef, kernel_grad_w, kernel_w, pair_support, pairing_coef
from .gather import gather16, xyz
from .neighbors import LIST_SLICE

CLASS_L = 3  # class l of SPEC (3): "too heavy, redistributes" (Omega uses the self term only)
#: partial sums of the pressure solve's error measure (contention of the atomics)
ERROR_SLOTS = wp.constant(256)
#: density errors beyond this many tolerances are removed within one step even when
#: kappa < 1 (module docstring): measured on the geyser of benchmarks/stability_map.py,
#: kappa = 0.3 relaxing every error failed ("density") at CFL >= 0.6; with the band it
#: holds wherever kappa = 1 does, and the settled tanks are unchanged (their errors stay
#: inside it)
RELAXATION_BAND = 5.0
#: step control (dt_control_kernel): a solve that took at least this share of max_iterations
#: caps the next step at BUSY_SOLVE_SHRINK x this one.  Measured on the geyser stability map
#: (benchmarks/stability_map.py, CPU, session 9), same code otherwise: 115 -> 124 of 132 cells
#: held at spacing 0.02, 130 -> 132 at 0.025, 118 -> 123 at 0.016 (22 cells newly held, 6 newly
#: failed, all at CFL >= 1.0, where single runs flip).  Solves under half of max_iterations (the
#: default-CFL runs) are unaffected.
BUSY_SOLVE_SHARE = wp.constant(0.5)
BUSY_SOLVE_SHRINK = wp.constant(0.8)
#: a pressure solve whose average density error has risen to this many times its best is
#: diverging: it stops and hands back its best iterate (pressure_convergence_kernel)
DIVERGENCE_FACTOR = wp.constant(1.5)
#: ... checked from this sweep on (the first sweeps of a step may rise before they fall)
DIVERGENCE_MIN_ITERATIONS = wp.constant(10)
#: the pairing repulsion of advect_kernel moves a particle by at most this share of its
#: support radius per step
PAIRING_MAX_SHIFT = wp.constant(0.05)
#: the wall's pressure force -WALL_PRESSURE P_i gw_i: the particle's own pressure mirrored onto the
#: wall (SPEC 6), once as P_i and once as the mirrored neighbour's P_j = P_i
WALL_PRESSURE = wp.constant(2.0)
#: the walls' share of the density rate, WALL_RATE x v_i . gw_i (SPEC 6; 1 = the rate of the
#: wall integral rho_0 lambda(x_i) itself).  Against the force's WALL_PRESSURE = 2 the pressure
#: step is then an oblique projection: the force is not the adjoint of the divergence the solve
#: zeroes, and it can put kinetic energy in (docs/validation.md, "The walls' two factors",
#: session 25).  2 makes the pair adjoint and brings the 2-D deep tank to rest and the
#: low-viscosity tanks to losing energy, but moves the 2-D dam-break front to +5.4 % and stalls
#: the relaxation-0.8 deep tank: not the default.  WARP_ASPH_WALL_RATE sets it for A/B runs.
WALL_RATE = wp.constant(float(os.environ.get("WARP_ASPH_WALL_RATE", "1.0")))


@wp.struct
class FluidParams:
    dim: int
    rest_density: float
    gravity: wp.vec3
    xsph: float
    #: largest support radius of any particle: the hash grid cell size
    h_max: float
    domain_lo: wp.vec3
    domain_hi: wp.vec3
    #: the optimal-size field of SPEC (2) for the wall's size-gradient term: dm_opt/dphi
    #: (0: uniform particles, no term) and the depth phi_max from which it is flat
    size_dm_dphi: float
    size_phi_max: float
    #: 1 = Omega of SPEC (7), 0 = Omega = 1 (the constant-h form)
    grad_h: int
    omega_min: float
    omega_max: float


@wp.func
def wall_size_gradient_term(
    xi: wp.vec3,
    hi: float,
    grad_lam: wp.vec3,
    grad_h: wp.vec3,
    dim: int,
    fp: FluidParams,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
    tab: BoundaryTables,
    mw: MeshWalls,
):
    """First-order wall term of a varying support field (added to grad lambda_i).

    The fluid sum uses h_ij = (h_i + h_j)/2, which varies with the neighbour's size;
    the wall integral uses h_i.  Where the support field varies, the fluid sum
    sum_j m_j grad W_ij then differs at first order from minus the wall term, and a
    uniform pressure pushes particles along the wall (measured: fine particles slid
    down the side walls of a 1:100 tank at 5-8 cm/s and kept it circulating).
    Continuing the fluid's size field into the wall, h_w(y) = h_i + grad h . (y - x_i),
    adds  C = -d/dh T . b,  b = grad h / 2,  T_kl = int_wall d_k W(u) u_l du.
    For a plane wall with unit normal n (integration by parts; Euler's relation of
    W(u, h) = h^-d w(u / h) gives the face term), T = -lambda I - h dlambda/dh n n^T, so
        C = dlambda/dh b + d/dh (h dlambda/dh) (b . n) n,
    with n along grad lambda (the nearest wall; approximate in corners) and the second
    derivative by a central difference in h.
    """
    b = 0.5 * grad_h
    dl = walls_density_dh(xi, hi, dim, fp.domain_lo, fp.domain_hi, obstacles_lo, obstacles_hi, tab, mw)
    c = dl * b
    ln = wp.length(grad_lam)
    if ln > 1.0e-12:
        nrm = grad_lam / ln
        e = 0.05 * hi
        dlp = walls_density_dh(xi, hi + e, dim, fp.domain_lo, fp.domain_hi, obstacles_lo, obstacles_hi, tab, mw)
        dlm = walls_density_dh(xi, hi - e, dim, fp.domain_lo, fp.domain_hi, obstacles_lo, obstacles_hi, tab, mw)
        face = dl + hi * (dlp - dlm) / (2.0 * e)
        c += face * wp.dot(b, nrm) * nrm
    return c


@wp.func
def pressure_term(p: float, rho: float, omega: float) -> float:
    """P_i = p_i / (rho_i^2 Omega_i) of SPEC (8)."""
    return p / (rho * rho * omega)


# The density is three kernels (Solver.density): the walls per particle, the pair sums, and the
# walls' size-gradient term per particle.  As one kernel the inlined wall code (box tables,
# central differences, the mesh walls) took it to 255 registers and 680 KB of code, so the
# pair loop ran at an eighth of the occupancy of the other pair loops: 2.33 ms at 1 M
# particles on an H100, 6 x its DRAM bound, against 0.45 ms for iisph_setup's loop over the
# same pairs (docs/performance.md, session 11).  Each kernel does its share in the original
# order of operations, so the results are the same to the bit on the CPU.


#: Register caps of the hot pair loops (CUDA __maxnreg__; the CPU ignores them).  Left to the
#: compiler, density_pairs_kernel takes 57 registers, advect_kernel 50, iisph_setup 48 and
#: pressure_update_packed 54, so an SM holds 4 blocks of 256 threads (32 of its 64 warps); these
#: kernels wait on their neighbours' gathers, which more warps in flight hide.  Measured on the
#: H200 at 1 M (docs/performance.md, session 22): at 40 registers density_pairs 0.428 -> 0.349 ms,
#: advect 0.381 -> 0.309, setup 0.377 -> 0.346; the sweep's update is fastest at 48 (at 40 the
#: solve was 1.3 % slower); density_walls_kernel (80) is slower under any cap, so it has none.
#: WARP_ASPH_REGISTER_CAPS=0: none (the A/B knob; the results are the same to the bit).
REGISTER_CAPS = {"density_pairs_kernel": 40, "advect_kernel": 40, "iisph_setup": 40, "pressure_update_packed": 48}
if os.environ.get("WARP_ASPH_REGISTER_CAPS", "1") == "0":
    REGISTER_CAPS = {}


def _caps(name: str) -> dict:
    """wp.kernel options of kernel ``name``: its register cap, if it has one."""
    return {"cuda_max_registers": REGISTER_CAPS[name]} if name in REGISTER_CAPS else {}


#: Entries of a list the sweeps gather per loop iteration (WARP_ASPH_GATHER_UNROLL: 1 or 2): the
#: loads of two neighbours issued before their terms are summed, in the same order, so the sums
#: are the same to the bit; two gathers in flight per thread, where a sweep waits on them.  H200,
#: 1 M (docs/performance.md, session 22): the solve 4.53 ms with 1, 4.13 with 2, 4.26 with 4 (the
#: four-entry loop, slower, is at commit 28c2877).
GATHER_UNROLL = wp.constant(int(os.environ.get("WARP_ASPH_GATHER_UNROLL", "2")))


@wp.kernel
def density_walls_kernel(
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    cls: wp.array(dtype=wp.int32),
    fp: FluidParams,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
    tab: BoundaryTables,
    count: wp.array(dtype=wp.int32),
    lam: wp.array(dtype=float),
    grad_lam: wp.array(dtype=wp.vec3),
    wall_dh: wp.array(dtype=float),
    want_dh: wp.array(dtype=wp.int32),
):
    """The box walls' share of particle i's kernel (SPEC 6): lambda_i, grad lambda_i, and for Omega
    (SPEC 7) d lambda_i / dh (0 where Omega does not use it)."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    xi = x[i]
    hi = h[i]
    dim = fp.dim
    # the boxes only; mesh_boundary.density_mesh_walls_kernel adds the mesh walls after it
    lamv = wall_density(xi, hi, dim, fp.domain_lo, fp.domain_hi, obstacles_lo, obstacles_hi, tab)
    lam[i] = lamv[0]
    grad_lam[i] = wp.vec3(lamv[1], lamv[2], lamv[3])
    dl = float(0.0)
    want = int(0)
    if fp.grad_h == 1 and cls[i] != CLASS_L:
        dl = wall_density_dh(xi, hi, dim, fp.domain_lo, fp.domain_hi, obstacles_lo, obstacles_hi, tab)
        want = 1
    wall_dh[i] = dl
    want_dh[i] = want


@wp.kernel(**_caps("density_pairs_kernel"))
def density_pairs_kernel(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    xh: wp.array(dtype=wp.vec4),
    m: wp.array(dtype=float),
    cls: wp.array(dtype=wp.int32),
    beta: wp.array(dtype=float),
    rho_o: wp.array(dtype=float),
    rho_bias: wp.array(dtype=float),
    phi: wp.array(dtype=float),
    lam: wp.array(dtype=float),
    wall_dh: wp.array(dtype=float),
    p: wp.array(dtype=float),
    fp: FluidParams,
    bias_set: int,
    max_bias: float,
    count: wp.array(dtype=wp.int32),
    rho: wp.array(dtype=float),
    omega: wp.array(dtype=float),
    size_grad: wp.array(dtype=wp.vec3),
    pw: wp.array(dtype=float),
):
    """rho_i = sum_j m_j W(r_ij, h_ij) + rho_0 lambda_i; Omega_i of SPEC (7); near a wall, the
    gradient of the optimal-size field that density_size_term_kernel turns into the wall term;
    and pw_i = P_i of the pressure the step starts from, for advect_kernel's pairing term
    (iisph_setup overwrites it with the warm start's).

    bias_set = 1: the first density after the adaptivity operations (controller.Adaptivity._bias):
    rho holds every particle's density before them, and the offset becomes kernel sum - rho
    (clamped at +-max_bias), so that this density equals it; rho_bias is written.
    ``xh``: the (x, h) records of the lists' build (neighbors.NeighbourLists.xh, gather.py)."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    ri = xh[i]
    xi = xyz(ri)
    hi = ri[3]
    dim = fp.dim
    rho_i = float(0.0)
    # SPEC (7): sum_j m_j dW_ij/dh, the derivative with respect to the pair support h_ij
    # (as the SPEC writes it; halving the j != i terms by the chain rule of h_ij = (h_i + h_j)/2
    # would leave Omega ~ 0.87 inside a uniform fluid, where the continuum gives exactly 1)
    drho_dh = float(0.0)
    rho0 = fp.rest_density
    lam_i = lam[i]
    phi_i = phi[i]
    near_wall = lam_i > 0.0 and fp.size_dm_dphi > 0.0 and wp.abs(phi_i) < fp.size_phi_max
    # near a wall: the gradient of the optimal-size field h_opt(phi) of SPEC (1, 2),
    # dh/dm dm_opt/dphi grad phi, with grad phi = sum_j V_j (phi_j - phi_i) grad W_ij
    # normalised by tr(sum_j V_j grad W_ij (x_j - x_i)) / d (the kernel is cut by the wall).
    # The particles' own h would carry their mass noise (m / m_opt scatters by +-30 %),
    # and this term is multiplied by the pressure: at the floor of a 1:100 tank that
    # noise drove the bottom layer along the floor at 0.5 m/s.
    gh = wp.vec3(0.0)
    tr = float(0.0)
    for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
        j = nbr[k]
        rj = gather16(xh, j)
        xij = xi - xyz(rj)
        r = wp.length(xij)
        hij = pair_support(hi, rj[3])
        if r < hij:
            rho_i += m[j] * kernel_w(r, hij, dim)
            drho_dh += m[j] * kernel_dw_dh(r, hij, dim)
            if near_wall and j != i:
                g = kernel_grad_w(xij, r, hij, dim)
                vj = m[j] / rho0
                gh += vj * (phi[j] - phi_i) * g
                tr -= vj * wp.dot(g, xij)
    rho_i += rho0 * lam_i
    sg = wp.vec3(0.0)
    if near_wall and tr > 0.0:
        dh_dphi = hi / (float(dim) * m[i]) * fp.size_dm_dphi
        sg = gh * (dh_dphi * float(dim) / tr)
    size_grad[i] = sg
    om = float(1.0)
    if fp.grad_h == 1:
        if cls[i] == CLASS_L:
            # SPEC (7), C_i(t-1) = l: the self term only
            drho_dh = m[i] * kernel_dw_dh(0.0, hi, dim)
        else:
            drho_dh += rho0 * wall_dh[i]
        om = 1.0 + hi / (float(dim) * rho_i) * drho_dh
        om = wp.clamp(om, fp.omega_min, fp.omega_max)
    # the density jump the adaptivity operations made without moving matter (controller.py,
    # adaptivity_bias_*_kernel): not a compression, so the pressure must not remove it
    if bias_set == 1:
        bi = wp.clamp(rho_i - rho[i], -max_bias, max_bias)
        rho_bias[i] = bi
        rho_i -= bi
    else:
        rho_i -= rho_bias[i]
    # SPEC (4): particles made by a split or merge blend towards the pre-operation density
    b = beta[i]
    if b > 0.0:
        rho_i = (1.0 - b) * rho_i + b * rho_o[i]
    rho[i] = rho_i
    omega[i] = om
    pw[i] = pressure_term(p[i], rho_i, om)


@wp.func
def raw_density(
    i: int,
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    m: wp.array(dtype=float),
    h: wp.array(dtype=float),
    lam: wp.array(dtype=float),
    fp: FluidParams,
):
    """sum_j m_j W(r_ij, h_ij) + rho_0 lambda_i: density_pairs_kernel's kernel sum without offset or blending."""
    xi = x[i]
    hi = h[i]
    r_i = float(0.0)
    for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
        j = nbr[k]
        r = wp.length(xi - x[j])
        hij = pair_support(hi, h[j])
        if r < hij:
            r_i += m[j] * kernel_w(r, hij, fp.dim)
    return r_i + fp.rest_density * lam[i]


@wp.kernel
def seed_offset_kernel(rest_density: float, max_bias: float, rho: wp.array(dtype=float), rho_bias: wp.array(dtype=float)):
    """The seeded state's excess density as the operations' offset (controller.Adaptivity.offset_seed_compression):
    rho_bias_i = min(max(rho_i - rho_0, 0), max_bias), and rho_i loses it.  rho holds the kernel sum
    (no offset yet)."""
    i = wp.tid()
    b = wp.min(wp.max(rho[i] - rest_density, 0.0), max_bias)
    rho_bias[i] = b
    rho[i] = rho[i] - b


@wp.kernel
def adaptivity_bias_pre_kernel(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    m: wp.array(dtype=float),
    h: wp.array(dtype=float),
    lam: wp.array(dtype=float),
    fp: FluidParams,
    decay: float,
    count: wp.array(dtype=wp.int32),
    rho_bias: wp.array(dtype=float),
    rho: wp.array(dtype=float),
):
    """Before the adaptivity operations: the offset decays (one step), rho_i = kernel sum - offset."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    b = decay * rho_bias[i]
    rho_bias[i] = b
    rho[i] = raw_density(i, nbr_start, nbr_end, nbr, x, m, h, lam, fp) - b


@wp.kernel
def density_size_term_kernel(
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    grad_lam: wp.array(dtype=wp.vec3),
    size_grad: wp.array(dtype=wp.vec3),
    fp: FluidParams,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
    tab: BoundaryTables,
    mw: MeshWalls,
    count: wp.array(dtype=wp.int32),
    gw: wp.array(dtype=wp.vec3),
):
    """gw_i = rho_0 (grad lambda_i + the walls' size-gradient term, wall_size_gradient_term); the
    term only where density_pairs_kernel left a nonzero size gradient (near a wall, SPEC 2's field)."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    gwi = grad_lam[i]
    sg = size_grad[i]
    if wp.length_sq(sg) > 0.0:
        gwi += wall_size_gradient_term(x[i], h[i], gwi, sg, fp.dim, fp, obstacles_lo, obstacles_hi, tab, mw)
    gw[i] = fp.rest_density * gwi


@wp.kernel(**_caps("advect_kernel"))
def advect_kernel(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    xh: wp.array(dtype=wp.vec4),
    vm: wp.array(dtype=wp.vec4),
    rho: wp.array(dtype=float),
    pw: wp.array(dtype=float),
    lam: wp.array(dtype=float),
    fp: FluidParams,
    dt: wp.array(dtype=float),
    count: wp.array(dtype=wp.int32),
    v_adv: wp.array(dtype=wp.vec3),
    vm_adv: wp.array(dtype=wp.vec4),
):
    """v_adv = v + dt (g + a_wall + a_pair) + XSPH viscosity (symmetric, momentum conserving).

    a_wall = -lambda_i g is the wall's share of the pressure
    gradient: with the pressure behind the wall extrapolated hydrostatically,
    p_w(y) = p_i + rho_0 g . (y - x_i) (Adami et al. 2012 for a static wall), the
    wall term of SPEC (8) gains -(rho_0^2 / rho_i^2) integral_wall (y - x_i) g . grad W dy,
    whose tangential part is exactly -(rho_0 / rho_i)^2 lambda_i g; rho_i ~ rho_0 is used
    (at the free surface the deficient rho_i would over-support).  Without it a particle
    beside a vertical wall feels only (1 - lambda) of the hydrostatic support
    and slides down the wall: a hydrostatic tank starts to circulate.

    a_pair = sum_j m_j (P_i + P_j) pairing_coef(r_ij, h_ij) x_ij, with P = p / (rho^2 Omega) of
    the pressure the step starts from (pw, written by density_pairs_kernel): the share of SPEC (8)'s pair force
    that a gradient held at its maximum below r = h/3 (Thomas & Couchman 1992) adds.  Zero for
    every pair at r >= h/3 (at rest the nearest neighbour is at 0.40 h in 2-D, 0.45 h in 3-D);
    antisymmetric, so momentum is kept.  Without it compressed particles pair up: in the 2-D
    dam break at 2.5 mm the particles whose nearest neighbour was closer than 0.3 spacings
    went from 106 to 1,698 in 18 ms, and then the pressure solve diverged on the pairs
    (docs/validation.md, session 11).  It is explicit (outside the pressure system), so the
    solve and its wall terms keep the exact kernel gradient.

    Gathers: the (x, h) records of the lists' build (xh) and (v, m) records (vm, packed before
    it, gather.py); writes v_adv and its (v_adv, m) record for iisph_setup (vm_adv).
    """
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    ri = xh[i]
    xi = xyz(ri)
    hi = ri[3]
    qi = vm[i]
    vi = xyz(qi)
    rho_i = rho[i]
    Pi = pw[i]
    dv = wp.vec3(0.0)
    ap = wp.vec3(0.0)
    for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
        j = nbr[k]
        if j != i:
            rj = gather16(xh, j)
            xij = xi - xyz(rj)
            r = wp.length(xij)
            hij = pair_support(hi, rj[3])
            if r < hij:
                qj = gather16(vm, j)
                mj = qj[3]
                dv += (2.0 * mj / (rho_i + rho[j]) * kernel_w(r, hij, fp.dim)) * (xyz(qj) - vi)
                c = pairing_coef(r, hij, fp.dim)
                if c > 0.0:
                    ap += (mj * (Pi + pw[j]) * c) * xij
    # a regularisation, not a force the flow resolves: at most PAIRING_MAX_SHIFT h_i of
    # displacement per step.  Inactive in a resolved flow (2-D dam break at 2.5 mm: at most
    # ~75 m/s^2 against a cap of ~900); it bounds the term when the pressure it reads has
    # diverged (then the run stops on the divergence check, not on a NaN)
    dti = dt[0]
    la = wp.length(ap)
    cap = PAIRING_MAX_SHIFT * hi / wp.max(dti * dti, 1.0e-30)
    if la > cap:
        ap = ap * (cap / la)
    a_wall = -lam[i] * fp.gravity
    va = vi + dti * (fp.gravity + a_wall + ap) + fp.xsph * dv
    v_adv[i] = va
    vm_adv[i] = wp.vec4(va[0], va[1], va[2], qi[3])


@wp.func
def particle_kappa(gwi: wp.vec3, kappa: float, kappa_wall: float) -> float:
    """kappa of particle i: [solver] density_relaxation, or wall_density_relaxation where smaller
    within one support of a wall (gw_i = rho_0 grad lambda_i != 0, exactly zero farther away).

    The wall layer is where the one-step correction (kappa = 1) is unstable: the mirrored wall
    pressure of SPEC 6 (-2 P_i gw_i) accelerates a floor particle by its own pressure 460 x more
    per pascal than a bulk particle, while its own motion hardly changes its own density, so an
    odd-even pressure mode along the floor grows (a 2-D tank 20 particles deep: p99 speed
    0.2-0.5 m/s after 1 s; docs/validation.md, "Deep tanks")."""
    k = kappa
    if wp.length_sq(gwi) > 0.0:
        k = wp.min(kappa, kappa_wall)
    return k


@wp.kernel(**_caps("iisph_setup"))
def iisph_setup(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    xh: wp.array(dtype=wp.vec4),
    vm_adv: wp.array(dtype=wp.vec4),
    rho: wp.array(dtype=float),
    omega: wp.array(dtype=float),
    gw: wp.array(dtype=wp.vec3),
    fp: FluidParams,
    dt: wp.array(dtype=float),
    warm_start: wp.array(dtype=float),
    kappa: float,
    kappa_wall: float,
    band: float,
    pair_mode: int,
    count: wp.array(dtype=wp.int32),
    rho_adv: wp.array(dtype=float),
    a_ii: wp.array(dtype=float),
    p: wp.array(dtype=float),
    pw: wp.array(dtype=float),
    pair_coef: wp.array(dtype=float),
    xp: wp.array(dtype=wp.vec4),
):
    """Source term rho_adv (relaxed by kappa, module docstring), diagonal a_ii, warm start p = warm_start[0] * p_prev (SPEC 5: 1/2;
    1 in the first step, which starts from the hydrostatic pressure of hydrostatic.py),
    and its pressure term pw = P_i of SPEC (8).

    (A p)_i depends on p_i through a_i^p (coefficient D_i = -(sum_j m_j grad W_ij + 2 gw_i) / (rho_i^2 Omega_i))
    and through every a_j^p (coefficient +m_i grad W_ij / (rho_i^2 Omega_i)), so
    a_ii = dt^2/Omega_i [ D_i . (sum_j m_j grad W_ij + gw_i) - m_i/(rho_i^2 Omega_i) sum_j m_j |grad W_ij|^2 ].

    Gathers the (x, h) and (v_adv, m) records (xh of the lists' build, vm_adv of advect_kernel).
    """
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    ri = xh[i]
    xi = xyz(ri)
    hi = ri[3]
    qi = vm_adv[i]
    vi = xyz(qi)
    dim = fp.dim
    sum_grad = wp.vec3(0.0)
    sum_grad2 = float(0.0)
    div = float(0.0)
    for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
        j = nbr[k]
        cf = float(0.0)
        if j != i:
            rj = gather16(xh, j)
            xij = xi - xyz(rj)
            r = wp.length(xij)
            hij = pair_support(hi, rj[3])
            if r < hij:
                c = kernel_grad_coef(r, hij, dim)
                g = xij * c  # kernel_grad_w, with the scalar kept for the sweeps
                qj = gather16(vm_adv, j)
                mj = qj[3]
                cf = mj * c
                sum_grad += mj * g
                sum_grad2 += mj * wp.dot(g, g)
                div += mj * wp.dot(vi - xyz(qj), g)
        # kept for the sweeps (pair_mode 2: m_j (dW/dr) / r, pressure_*_coef, which rebuild the
        # gradient from x_j; 0: nothing kept, pressure_accel / pressure_update): zero for i itself
        if pair_mode == 2:
            pair_coef[k] = cf
    gwi = gw[i]
    div += WALL_RATE * wp.dot(vi, gwi)
    om = omega[i]
    rho_i = rho[i]
    dti = dt[0]
    rho0 = fp.rest_density
    ki = particle_kappa(gwi, kappa, kappa_wall)
    rho_adv[i] = rho_i - (1.0 - ki) * wp.clamp(rho_i - rho0, -band, band) + dti * div / om
    c = 1.0 / (rho_i * rho_i * om)
    d_i = -c * (sum_grad + WALL_PRESSURE * gwi)
    a_ii[i] = dti * dti / om * (wp.dot(d_i, sum_grad + WALL_RATE * gwi) - c * qi[3] * sum_grad2)
    p0 = warm_start[0] * p[i]
    p[i] = p0
    P0 = pressure_term(p0, rho_i, om)
    pw[i] = P0
    if pair_mode == 2:
        # the packed sweeps' (x, P) record (pressure_accel_packed), written here instead of by a
        # pack pass of its own before the solve
        xp[i] = wp.vec4(xi[0], xi[1], xi[2], P0)


@wp.kernel
def pressure_accel(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    m: wp.array(dtype=float),
    h: wp.array(dtype=float),
    pw: wp.array(dtype=float),
    gw: wp.array(dtype=wp.vec3),
    fp: FluidParams,
    active: wp.array(dtype=wp.int32),
    a_p: wp.array(dtype=wp.vec3),
):
    """SPEC (8) with the walls' mirrored pressure.

    pw = P_i, kept by iisph_setup and pressure_update: one gather per neighbour where
    p, rho and Omega would be three.  ``active[0] == 0``: nothing (a sweep launched after the
    solve converged, Solver.pressure_solve's batches; the final call passes an array holding 1).
    """
    if active[0] == 0:
        return
    i = wp.tid()
    xi = x[i]
    hi = h[i]
    Pi = pw[i]
    acc = -WALL_PRESSURE * Pi * gw[i]
    for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
        j = nbr[k]
        if j != i:
            xij = xi - x[j]
            r = wp.length(xij)
            hij = pair_support(hi, h[j])
            if r < hij:
                acc -= m[j] * (Pi + pw[j]) * kernel_grad_w(xij, r, hij, fp.dim)
    a_p[i] = acc


@wp.func
def jacobi_finish(
    i: int,
    acc: float,
    m: wp.array(dtype=float),
    rho: wp.array(dtype=float),
    omega: wp.array(dtype=float),
    rho_adv: wp.array(dtype=float),
    a_ii: wp.array(dtype=float),
    fp: FluidParams,
    dt: wp.array(dtype=float),
    relaxation: float,
    ki: float,
    band: float,
    p: wp.array(dtype=float),
    pw: wp.array(dtype=float),
    err_sum: wp.array(dtype=wp.float64),
    err_max: wp.array(dtype=float),
    p_prev: wp.array(dtype=float),
    cheb: wp.array(dtype=float),
):
    """The Jacobi update of particle i from acc = sum_j m_j (a_i - a_j) . grad W_ij + a_i . gw_i
    (its (A p)_i = dt^2 acc / Omega_i, SPEC 8), and its two density errors (pressure_update);
    ki: the particle's kappa (particle_kappa)."""
    dti = dt[0]
    rho_i = rho[i]
    om = omega[i]
    ap = dti * dti * acc / om
    rho0 = fp.rest_density
    rho_pred = rho_adv[i] + ap
    pi = p[i]
    res = (rho_pred - rho0) / rho0
    err = res + (1.0 - ki) * wp.clamp(rho_i - rho0, -band, band) / rho0
    if pi <= 0.0:
        err = wp.max(err, 0.0)
        res = wp.max(res, 0.0)
    else:
        err = wp.abs(err)
        res = wp.abs(res)
    # mass-weighted (= volume-weighted) average: with adaptive sizes a per-particle average
    # would let the many fine particles hide an unconverged coarse interior
    # spread over ERROR_SLOTS addresses: one address taking every thread's float64 atomics
    # serialises them (pressure_convergence_kernel adds the slots up and clears them)
    # (err_sum: ERROR_SLOTS slots of sum m e, then of sum m, then of sum m (r / kappa_i - e)
    # over the relaxed particles: r / kappa_i is the error at the relaxed update's fixed point,
    # and it is e where kappa_i = 1, so only relaxed particles add to it)
    slot = i % ERROR_SLOTS
    mi = wp.float64(m[i])
    wp.atomic_add(err_sum, slot, mi * wp.float64(err))
    wp.atomic_add(err_sum, ERROR_SLOTS + slot, mi)
    if ki < 1.0:
        wp.atomic_add(err_sum, 2 * ERROR_SLOTS + slot, mi * wp.float64(res / ki - err))
    wp.atomic_max(err_max, slot, err)
    # Chebyshev semi-iterative acceleration (chebyshev_weight): the new iterate is
    # w (p_jacobi - p^(k-1)) + p^(k-1), where p_prev still holds p^(k-1) (the iterate this
    # sweep's predecessor measured); w = 1 is the plain relaxed Jacobi sweep of SPEC 5
    w = cheb[0]
    p_km1 = pi
    if w != 1.0:
        p_km1 = p_prev[i]
    p_prev[i] = pi
    diag = a_ii[i]
    if wp.abs(diag) > 1.0e-20:
        pi = wp.max(pi + relaxation * (rho0 - rho_pred) / diag, 0.0)
    else:
        pi = 0.0
    if w != 1.0:
        pi = wp.max(w * (pi - p_km1) + p_km1, 0.0)
    p[i] = pi
    pw[i] = pressure_term(pi, rho_i, om)


@wp.kernel
def pressure_update(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    m: wp.array(dtype=float),
    h: wp.array(dtype=float),
    rho: wp.array(dtype=float),
    omega: wp.array(dtype=float),
    gw: wp.array(dtype=wp.vec3),
    a_p: wp.array(dtype=wp.vec3),
    rho_adv: wp.array(dtype=float),
    a_ii: wp.array(dtype=float),
    fp: FluidParams,
    dt: wp.array(dtype=float),
    relaxation: float,
    kappa: float,
    kappa_wall: float,
    band: float,
    active: wp.array(dtype=wp.int32),
    cheb: wp.array(dtype=float),
    p: wp.array(dtype=float),
    pw: wp.array(dtype=float),
    err_sum: wp.array(dtype=wp.float64),
    err_max: wp.array(dtype=float),
    p_prev: wp.array(dtype=float),
):
    """One relaxed Jacobi sweep: p_i <- max(0, p_i + omega (rho_0 - rho_adv_i - (A p)_i) / a_ii).

    Two density errors of the current iterate are accumulated before the update,
    mass-weighted (err_sum: sum m_i e_i, sum m_i, sum m_i r_i, each over ERROR_SLOTS slots): the real one,
    e_i = (rho_i + dt drho/dt + (A p)_i - rho_0) / rho_0 (reported, with its maximum), and
    the relaxed system's residual r_i = (rho_adv_i + (A p)_i - rho_0) / rho_0; e_i - r_i is
    the share of the current error left for later steps (module docstring).
    Each counts where the particle is compressed or carries pressure (a free-surface
    particle below rest density with p = 0 is not an error).  ``active[0] == 0``: nothing
    (pressure_accel).
    """
    if active[0] == 0:
        return
    i = wp.tid()
    xi = x[i]
    hi = h[i]
    ai = a_p[i]
    acc = float(0.0)
    for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
        j = nbr[k]
        if j != i:
            xij = xi - x[j]
            r = wp.length(xij)
            hij = pair_support(hi, h[j])
            if r < hij:
                acc += m[j] * wp.dot(ai - a_p[j], kernel_grad_w(xij, r, hij, fp.dim))
    gwi = gw[i]
    acc += WALL_RATE * wp.dot(ai, gwi)
    ki = particle_kappa(gwi, kappa, kappa_wall)
    jacobi_finish(i, acc, m, rho, omega, rho_adv, a_ii, fp, dt, relaxation, ki, band, p, pw, err_sum, err_max, p_prev, cheb)


# --- the sweeps with 16-byte records (Solver.packed_gathers) ----------------------------------
# A Warp vec3 / vec4 is a struct of floats with 4-byte alignment, so a gathered x_j is three
# 4-byte loads, and the sweeps gather per list entry x_j and pw_j (accel) or x_j and a_j (update):
# 4 and 6 loads whose addresses scatter over tens of cache lines per warp.  Kept as 16-byte
# records (xp = (x, P), ap4 = (a_p, 0)) read by one 128-bit load each (gather.gather16), the same
# bytes come in 1 and 2 load instructions (docs/performance.md, session 17).  The arithmetic is
# that of session 16's vec3 / float kernels (pressure_accel_coef, pressure_update_coef), term for
# term: the results were the same to the bit (CPU), and the step 7.6 % faster at 1 M on the H200.


@wp.func
def accel_term(Pi: float, xi: wp.vec3, rj: wp.vec4, c: float) -> wp.vec3:
    """One pair's share of a_p (accel_from_records): (P_i + P_j) c_ij x_ij from j's (x, P) record."""
    return ((Pi + rj[3]) * c) * (xi - xyz(rj))


@wp.func
def update_term(ai: wp.vec3, xi: wp.vec3, aj: wp.vec4, rj: wp.vec4, c: float) -> float:
    """One pair's share of pressure_update_packed's sum: c_ij (a_i - a_j) . x_ij."""
    return c * wp.dot(ai - xyz(aj), xi - xyz(rj))


@wp.func
def accel_from_records(
    i: int,
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    pair_coef: wp.array(dtype=float),
    xp: wp.array(dtype=wp.vec4),
    gw: wp.array(dtype=wp.vec3),
) -> wp.vec3:
    """a_p of SPEC (8) from the kept scalars c_ij = m_j (dW/dr) / r (m_j grad W_ij = c_ij x_ij)
    and the (x, P) records: x_j and P_j in one 16-byte gather per pair, 4 B of c_ij streamed
    (pressure_accel's x, h, m and its spline not needed)."""
    ri = xp[i]
    xi = xyz(ri)
    Pi = ri[3]
    acc = -WALL_PRESSURE * Pi * gw[i]
    k = nbr_start[i]
    end = nbr_end[i]
    if GATHER_UNROLL >= 2:
        while k + LIST_SLICE < end:
            r0 = gather16(xp, nbr[k])
            r1 = gather16(xp, nbr[k + LIST_SLICE])
            acc -= accel_term(Pi, xi, r0, pair_coef[k])
            acc -= accel_term(Pi, xi, r1, pair_coef[k + LIST_SLICE])
            k += 2 * LIST_SLICE
    while k < end:
        acc -= accel_term(Pi, xi, gather16(xp, nbr[k]), pair_coef[k])
        k += LIST_SLICE
    return acc


@wp.kernel
def pressure_accel_packed(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    pair_coef: wp.array(dtype=float),
    xp: wp.array(dtype=wp.vec4),
    gw: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    ap4: wp.array(dtype=wp.vec4),
):
    """A sweep's a_p (accel_from_records), written padded for pressure_update_packed's gathers.
    ``active``: as pressure_accel.  ``count``: the particles in use (the device-side count): the
    sweeps may be launched over the capacity (Solver.pressure_solve's replayed graph)."""
    if active[0] == 0:
        return
    i = wp.tid()
    if i >= count[0]:
        return
    acc = accel_from_records(i, nbr_start, nbr_end, nbr, pair_coef, xp, gw)
    ap4[i] = wp.vec4(acc[0], acc[1], acc[2], 0.0)


@wp.kernel
def pressure_accel_final_packed(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    pair_coef: wp.array(dtype=float),
    xp: wp.array(dtype=wp.vec4),
    gw: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=wp.int32),
    a_p: wp.array(dtype=wp.vec3),
):
    """The solve's final a_p (accel_from_records) for integrate_kernel: xp holds the final P
    (pressure_update_packed and restore_best_kernel keep it current)."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    a_p[i] = accel_from_records(i, nbr_start, nbr_end, nbr, pair_coef, xp, gw)


@wp.kernel(**_caps("pressure_update_packed"))
def pressure_update_packed(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    pair_coef: wp.array(dtype=float),
    xp: wp.array(dtype=wp.vec4),
    m: wp.array(dtype=float),
    rho: wp.array(dtype=float),
    omega: wp.array(dtype=float),
    gw: wp.array(dtype=wp.vec3),
    ap4: wp.array(dtype=wp.vec4),
    rho_adv: wp.array(dtype=float),
    a_ii: wp.array(dtype=float),
    fp: FluidParams,
    dt: wp.array(dtype=float),
    relaxation: float,
    kappa: float,
    kappa_wall: float,
    band: float,
    active: wp.array(dtype=wp.int32),
    cheb: wp.array(dtype=float),
    count: wp.array(dtype=wp.int32),
    p: wp.array(dtype=float),
    pw: wp.array(dtype=float),
    err_sum: wp.array(dtype=wp.float64),
    err_max: wp.array(dtype=float),
    p_prev: wp.array(dtype=float),
):
    """The Jacobi sweep from the kept scalars c_ij = m_j (dW/dr) / r (grad W_ij = c_ij x_ij / m_j),
    with x_j and a_j from 16-byte records: pressure_update's system, term for term (session 16's
    vec3 / float gathers, pressure_update_coef, were 7.6 % slower per 1 M step on the H200 and are
    gone; docs/performance.md, session 17).  The new P_i goes into
    xp[i][3] by a 4-byte store: the other threads' gathers of xp read only its x, which no
    thread changes.  ``count``: as pressure_accel_packed."""
    if active[0] == 0:
        return
    i = wp.tid()
    if i >= count[0]:
        return
    xi = xyz(xp[i])
    ai = xyz(ap4[i])
    acc = float(0.0)
    k = nbr_start[i]
    end = nbr_end[i]
    if GATHER_UNROLL >= 2:
        while k + LIST_SLICE < end:
            j0 = nbr[k]
            j1 = nbr[k + LIST_SLICE]
            a0 = gather16(ap4, j0)
            x0 = gather16(xp, j0)
            a1 = gather16(ap4, j1)
            x1 = gather16(xp, j1)
            acc += update_term(ai, xi, a0, x0, pair_coef[k])
            acc += update_term(ai, xi, a1, x1, pair_coef[k + LIST_SLICE])
            k += 2 * LIST_SLICE
    while k < end:
        j = nbr[k]
        acc += update_term(ai, xi, gather16(ap4, j), gather16(xp, j), pair_coef[k])
        k += LIST_SLICE
    gwi = gw[i]
    acc += WALL_RATE * wp.dot(ai, gwi)
    ki = particle_kappa(gwi, kappa, kappa_wall)
    jacobi_finish(i, acc, m, rho, omega, rho_adv, a_ii, fp, dt, relaxation, ki, band, p, pw, err_sum, err_max, p_prev, cheb)
    xp[i][3] = pw[i]


@wp.kernel
def integrate_kernel(
    v_adv: wp.array(dtype=wp.vec3),
    a_p: wp.array(dtype=wp.vec3),
    dt: wp.array(dtype=float),
    v_o: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=wp.int32),
    beta: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    x_old: wp.array(dtype=wp.vec3),
):
    """Symplectic Euler: v = v_adv + dt a^p (blended by SPEC (5) while beta > 0), x += dt v.

    beta then drops by 0.1 (SPEC 4).
    """
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    vi = v_adv[i] + dt[0] * a_p[i]
    b = beta[i]
    if b > 0.0:
        vi = (1.0 - b) * vi + b * v_o[i]
        nb = b - 0.1
        if nb < 1.0e-4:
            nb = 0.0  # float32: 0.5 - 5 x 0.1 is not exactly 0
        beta[i] = nb
    x_old[i] = x[i]
    x[i] = x[i] + dt[0] * vi
    v[i] = vi


@wp.kernel
def cfl_kernel(
    v: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    cfl: float,
    v_floor: float,
    count: wp.array(dtype=wp.int32),
    dt_out: wp.array(dtype=float),
):
    """dt = cfl * min_i h_i / max(|v_i|, v_floor) (SPEC 5); fine particles set the step.

    Each particle's bound goes to one of ERROR_SLOTS partial minima (slots_min reduces them):
    one float atomic_min address for every particle took 0.12 ms per step at 100 k particles as
    at 1 M on the H200 (the atomics serialise; docs/performance.md, session 12)."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    s = wp.max(wp.length(v[i]), v_floor)
    d = cfl * h[i] / s
    k = i % ERROR_SLOTS
    if d < dt_out[k]:
        wp.atomic_min(dt_out, k, d)


@wp.func
def slots_min(slots: wp.array(dtype=float)) -> float:
    """The smallest of cfl_kernel's partial minima."""
    d = float(1.0e30)
    for k in range(slots.shape[0]):
        d = wp.min(d, slots[k])
    return d


@wp.kernel
def dt_slots_start_kernel(slots: wp.array(dtype=float)):
    slots[wp.tid()] = 1.0e30


@wp.func
def capped_step(dt_min: float, dt_max: float, dt: wp.array(dtype=float), dt_cap: wp.array(dtype=float)) -> float:
    """The CFL step dt[0], at most the step control's cap (dt_control_kernel), clamped to
    [dt_min, dt_max].  dt_cap then holds this step before any fitting to a frame end: the next
    step's growth is measured from it, so a step split at a frame boundary does not slow the
    next frame."""
    d = wp.clamp(wp.min(dt[0], dt_cap[0]), dt_min, dt_max)
    dt_cap[0] = d
    return d


@wp.kernel
def clamp_dt_kernel(slots: wp.array(dtype=float), dt_min: float, dt_max: float, dt: wp.array(dtype=float), dt_cap: wp.array(dtype=float)):
    """capped_step of cfl_kernel's minimum, for the host step (Solver.compute_dt fits it to the frame on the host)."""
    dt[0] = slots_min(slots)
    dt[0] = capped_step(dt_min, dt_max, dt, dt_cap)


@wp.kernel
def dt_control_kernel(
    it: wp.array(dtype=wp.int32),
    max_iterations: int,
    growth: float,
    warm_start: float,
    dt: wp.array(dtype=float),
    dt_cap: wp.array(dtype=float),
    warm: wp.array(dtype=float),
):
    """After the pressure solve: the cap on the next step (SPEC 5's CFL bounds the motion by the
    velocity at the start of a step, not the compression the step builds).

    A solve that ended at max_iterations did not meet the stop criterion: the next step is at
    most half this one.  A solve that needed at least BUSY_SOLVE_SHARE of max_iterations is near
    the step length at which the relaxed Jacobi iteration stops converging: the next step is at
    most BUSY_SOLVE_SHRINK of this one (at CFL 1.0 the geyser's solves climbed to 80-93 iterations
    before one diverged, docs/performance.md, session 9).  Otherwise the step may grow by ``growth`` over the unfitted step
    (dt_cap, written by clamp_dt_kernel / fit_dt_kernel).  With the small first step of
    Solver.dt_start, a column released from zero pressure builds its hydrostatic pressure over
    steps that its Jacobi sweeps can follow (docs/validation.md, session 7: the 2-D dam break at
    2.5 mm exploded in its second 5 ms step); the default hydrostatic start needs no small step.

    Also sets the warm start's share of the previous pressure (warm, read by iisph_setup) to
    [solver] warm_start: the first step starts from the whole initial pressure (hydrostatic.py)."""
    warm[0] = warm_start
    if it[0] >= max_iterations:
        dt_cap[0] = 0.5 * dt[0]
    elif float(it[0]) >= BUSY_SOLVE_SHARE * float(max_iterations):
        dt_cap[0] = BUSY_SOLVE_SHRINK * dt[0]
    else:
        dt_cap[0] = growth * dt_cap[0]


# ----------------------------------------------------------------------------
# device-side control of the step loop and of the pressure iteration (no host reads:
# the loops run as wp.capture_while, CUDA graph conditional nodes when captured)


@wp.func
def clear_error_slots(lane: int, stride: int, err_sum: wp.array(dtype=wp.float64), err_max: wp.array(dtype=float)):
    """Zero the error slots q = lane, lane + stride, ... (err_sum's three rows and err_max)."""
    for q in range(lane, ERROR_SLOTS, stride):
        err_sum[q] = wp.float64(0.0)
        err_sum[ERROR_SLOTS + q] = wp.float64(0.0)
        err_sum[2 * ERROR_SLOTS + q] = wp.float64(0.0)
        err_max[q] = 0.0


@wp.kernel
def pressure_loop_start_kernel(
    it: wp.array(dtype=wp.int32),
    flag: wp.array(dtype=wp.int32),
    best: wp.array(dtype=float),
    improved: wp.array(dtype=wp.int32),
    err_sum: wp.array(dtype=wp.float64),
    err_max: wp.array(dtype=float),
    cheb: wp.array(dtype=float),
):
    """The solve's loop state, and the error slots cleared (one thread per slot, ERROR_SLOTS
    threads: what two memsets did before; each sweep's convergence check clears them again)."""
    k = wp.tid()
    clear_error_slots(k, ERROR_SLOTS, err_sum, err_max)
    if k == 0:
        it[0] = 0
        flag[0] = 1
        best[0] = 1.0e30
        best[1] = 0.0
        improved[0] = 0
        improved[1] = 0
        cheb[0] = 1.0


@wp.func
def chebyshev_weight(sweep: int, rho_s: float, start: int, w_prev: float) -> float:
    """The Chebyshev semi-iterative weight of sweep ``sweep`` (1-based) of the relaxed Jacobi
    iteration whose spectral radius is estimated at rho_s (Golub & Varga 1961; Wang 2015 for
    position-based dynamics): 1 for the first ``start`` sweeps, then 2 / (2 - rho_s^2), then
    w_k = 4 / (4 - rho_s^2 w_(k-1)), falling towards 2 / (1 + sqrt(1 - rho_s^2)).  rho_s = 0: off
    (w = 1 every sweep, the plain sweep of SPEC 5)."""
    w = float(1.0)
    if rho_s > 0.0 and sweep > start:
        r2 = rho_s * rho_s
        if sweep == start + 1:
            w = 2.0 / (2.0 - r2)
        else:
            w = 4.0 / (4.0 - r2 * w_prev)
    return w


@wp.func
def convergence_decide(
    num: wp.float64,
    den: wp.float64,
    res: wp.float64,
    emax: float,
    min_iterations: int,
    max_iterations: int,
    tolerance: float,
    accel_tolerance: float,
    dt: wp.array(dtype=float),
    it: wp.array(dtype=wp.int32),
    avg_out: wp.array(dtype=float),
    max_out: wp.array(dtype=float),
    flag: wp.array(dtype=wp.int32),
    best: wp.array(dtype=float),
    improved: wp.array(dtype=wp.int32),
    cheb_rho: float,
    cheb_start: int,
    cheb: wp.array(dtype=float),
):
    """pressure_convergence_kernel's decision from the slot sums (num, den, res) and the largest
    error: count the sweep, record the average, keep the best, go on or stop."""
    tol = tolerance
    if accel_tolerance > 0.0:
        dti = dt[0]
        tol = wp.min(tol, accel_tolerance * dti * dti)
    n = it[0] + 1
    it[0] = n
    avg = float(0.0)
    avg_res = float(0.0)
    if den > wp.float64(0.0):
        avg = float(num / den)
        # res: sum m (r / kappa_i - e) over the relaxed particles (0 when none is)
        avg_res = float((num + res) / den)
    avg_out[0] = avg
    max_out[0] = emax
    imp = 0
    if avg < best[0]:
        best[0] = avg
        best[1] = emax
        imp = 1
    improved[0] = imp
    go = 1
    converged = n >= min_iterations and (avg <= tol or avg_res <= tol)
    if converged:
        go = 0
    elif n >= max_iterations or (n >= DIVERGENCE_MIN_ITERATIONS and avg > DIVERGENCE_FACTOR * best[0]):
        go = 0
        it[0] = max_iterations
        if imp == 0:
            # hand back the best iterate (restore_best_kernel) and report its errors
            improved[1] = 1
            avg_out[0] = best[0]
            max_out[0] = best[1]
    flag[0] = go
    cheb[0] = chebyshev_weight(n + 1, cheb_rho, cheb_start, cheb[0])


@wp.kernel
def pressure_convergence_kernel(
    err_sum: wp.array(dtype=wp.float64),
    err_max: wp.array(dtype=float),
    min_iterations: int,
    max_iterations: int,
    tolerance: float,
    accel_tolerance: float,
    dt: wp.array(dtype=float),
    cheb_rho: float,
    cheb_start: int,
    it: wp.array(dtype=wp.int32),
    avg_out: wp.array(dtype=float),
    max_out: wp.array(dtype=float),
    flag: wp.array(dtype=wp.int32),
    best: wp.array(dtype=float),
    improved: wp.array(dtype=wp.int32),
    cheb: wp.array(dtype=float),
):
    """After a Jacobi sweep: count it, record the mass-weighted average error, decide whether to go on.

    One block of ERROR_SLOTS threads (``wp.launch_tiled``): the slot sums are tile reductions,
    and the block zeroes the slots for the next sweep, so the sweep needs no memset before it
    (``Solver.pressure_solve``'s loop start zeroes them once).  On the CPU the solver launches
    pressure_convergence_serial_kernel instead.  Session 7's H200 profile had
    the one-thread version, whose loads waited on one another, at 42-47 us per sweep: 15 % of
    a 100 k step.

    SPEC 5: at least min_iterations, at most max_iterations, until the average density
    error is at most the tolerance: the real error e, or, where particles are relaxed
    (kappa_i < 1, particle_kappa), the error at the relaxed update's fixed point, r_i / kappa_i
    (e_i where kappa_i = 1), on average at most the tolerance.  The second ends a step that
    starts with a large error (a splash): its real error cannot drop below (1 - kappa) e_0
    within the step, and at the fixed point of the relaxed update (e = (1 - kappa) e + r) it
    is r / kappa.  With one kappa everywhere this is session 3's test, relaxed residual at
    most kappa * tolerance.

    The best iterate (lowest average error e; best[0] its error, best[1] its maximum) is
    kept: improved[0] = 1 tells keep_best_kernel to copy it.  The relaxed Jacobi iteration
    is not convergent on every configuration: where its average error stalls just above the
    tolerance, a slowly growing mode takes over (the 2-D dam break at 2.5 mm: 0.00100 after
    12 sweeps, then 0.0046 with a maximum error of 112 % after 100; the 3-D one at 4 M
    particles blew up two steps after such a solve, docs/validation.md, session 11).  So a
    solve whose error has risen to DIVERGENCE_FACTOR x its best stops, and a solve that
    ends unconverged (that, or max_iterations) hands back its best iterate (improved[1] = 1:
    restore_best_kernel) and reports max_iterations, so that the step control halves the
    next step (dt_control_kernel).

    accel_tolerance (> 0: [solver] gravity_tolerance |g| / h_min) caps the tolerance at
    accel_tolerance dt^2: a pressure whose acceleration is off by da leaves a density error of
    about da dt^2 / h after the step, so a fixed density tolerance admits an acceleration
    error ~ tolerance h / dt^2, of the order of g at short steps (a settled tank then rests
    at 0.1-3 x rho_0 g d, docs/validation.md); the cap bounds it at gravity_tolerance |g|.
    """
    _block, lane = wp.tid()
    if flag[0] == 0:
        # a sweep launched after the solve ended (Solver.pressure_solve's batches): its kernels did
        # nothing and the slots are clear; only keep_best_kernel must not copy again
        if lane == 0:
            improved[0] = 0
        return
    num = wp.tile_sum(wp.tile_load(err_sum, shape=ERROR_SLOTS, offset=0))[0]
    den = wp.tile_sum(wp.tile_load(err_sum, shape=ERROR_SLOTS, offset=ERROR_SLOTS))[0]
    res = wp.tile_sum(wp.tile_load(err_sum, shape=ERROR_SLOTS, offset=2 * ERROR_SLOTS))[0]
    emax = wp.tile_max(wp.tile_load(err_max, shape=ERROR_SLOTS))[0]
    # every lane has loaded its slots (the reductions are cooperative): clear them for the next sweep
    clear_error_slots(lane, wp.block_dim(), err_sum, err_max)
    if lane == 0:
        convergence_decide(num, den, res, emax, min_iterations, max_iterations, tolerance, accel_tolerance, dt, it, avg_out, max_out, flag, best, improved, cheb_rho, cheb_start, cheb)


@wp.kernel
def pressure_convergence_serial_kernel(
    err_sum: wp.array(dtype=wp.float64),
    err_max: wp.array(dtype=float),
    min_iterations: int,
    max_iterations: int,
    tolerance: float,
    accel_tolerance: float,
    dt: wp.array(dtype=float),
    cheb_rho: float,
    cheb_start: int,
    it: wp.array(dtype=wp.int32),
    avg_out: wp.array(dtype=float),
    max_out: wp.array(dtype=float),
    flag: wp.array(dtype=wp.int32),
    best: wp.array(dtype=float),
    improved: wp.array(dtype=wp.int32),
    cheb: wp.array(dtype=float),
):
    """pressure_convergence_kernel as one thread, for the CPU (the same arguments; the clearing
    and the decision are the shared functions).  Warp's CPU backend costs a tiled kernel about
    58 us per sweep even where its tile reductions are not taken (a kernel with both paths and a
    switch measured 55 us on the CPU), this one 16 us (docs/performance.md, session 17).  The
    slots are summed in index order, as the tile reduction does there: the same sums to the bit."""
    if flag[0] == 0:
        improved[0] = 0
        return
    num = wp.float64(0.0)
    den = wp.float64(0.0)
    res = wp.float64(0.0)
    emax = float(0.0)
    for q in range(ERROR_SLOTS):
        num += err_sum[q]
        den += err_sum[ERROR_SLOTS + q]
        res += err_sum[2 * ERROR_SLOTS + q]
        emax = wp.max(emax, err_max[q])
    clear_error_slots(0, 1, err_sum, err_max)
    convergence_decide(num, den, res, emax, min_iterations, max_iterations, tolerance, accel_tolerance, dt, it, avg_out, max_out, flag, best, improved, cheb_rho, cheb_start, cheb)


@wp.kernel
def keep_best_kernel(improved: wp.array(dtype=wp.int32), p_prev: wp.array(dtype=float), count: wp.array(dtype=wp.int32), p_best: wp.array(dtype=float)):
    """After the convergence check: copy the iterate the last sweep measured if it was the best
    so far (pressure_convergence_kernel).  ``count``: as pressure_accel_packed."""
    i = wp.tid()
    if improved[0] == 1 and i < count[0]:
        p_best[i] = p_prev[i]


@wp.kernel
def restore_best_kernel(
    improved: wp.array(dtype=wp.int32),
    p_best: wp.array(dtype=float),
    rho: wp.array(dtype=float),
    omega: wp.array(dtype=float),
    count: wp.array(dtype=wp.int32),
    p: wp.array(dtype=float),
    pw: wp.array(dtype=float),
    xp: wp.array(dtype=wp.vec4),
):
    """After an unconverged solve: its best iterate instead of the last (pressure_convergence_kernel);
    its P also into the (x, P) records the final acceleration reads (pressure_accel_final_packed).
    ``count``: as pressure_accel_packed."""
    i = wp.tid()
    if improved[1] == 1 and i < count[0]:
        pb = p_best[i]
        p[i] = pb
        P = pressure_term(pb, rho[i], omega[i])
        pw[i] = P
        xp[i][3] = P


@wp.kernel
def fit_dt_kernel(
    slots: wp.array(dtype=float),
    t: wp.array(dtype=wp.float64),
    t_end: wp.array(dtype=wp.float64),
    dt_min: float,
    dt_max: float,
    dt: wp.array(dtype=float),
    last: wp.array(dtype=wp.int32),
    dt_cap: wp.array(dtype=float),
):
    """capped_step, then fitted to the frame end (as Solver.compute_dt).

    Near the end the remaining time is split rather than clipped: a sliver of a step is
    dangerous in IISPH, whose pressure corrects the remaining density error within one
    step (velocity ~ error / dt).  ``last`` = 1 when this step lands on t_end.
    """
    dt[0] = slots_min(slots)
    d = capped_step(dt_min, dt_max, dt, dt_cap)
    rem = float(t_end[0] - t[0])
    lst = 0
    if rem <= d * 1.0001:
        d = rem
        lst = 1
    elif rem < 2.0 * d:
        d = 0.5 * rem
    dt[0] = d
    last[0] = lst


@wp.kernel
def fit_dt_limit_kernel(limit: wp.array(dtype=wp.float64), close: wp.float64, dt: wp.array(dtype=float), out: wp.array(dtype=wp.float64)):
    """The host step's CFL step dt[0] (clamp_dt_kernel) fitted to the time left to the frame end,
    limit[0], on the device: the rule of Solver.compute_dt (a remainder under two steps is split in
    two halves, not clipped), in float64 as the host computed it.  out[3] = the step in float64 (the
    host advances its clock by it: exactly the limit on a frame's last step), read with the step's
    statistics (step_stats_kernel) instead of a read of its own before the step.  The limit is an
    array that the host fills before each step, so that a captured step reads the current one."""
    dt_limit = limit[0]
    d = wp.float64(dt[0])
    if dt_limit <= d * close:
        d = dt_limit
        dt[0] = float(d)
    elif dt_limit < wp.float64(2.0) * d:
        d = wp.float64(0.5) * dt_limit
        dt[0] = float(d)
    out[3] = d


@wp.kernel
def step_stats_kernel(it: wp.array(dtype=wp.int32), err_avg: wp.array(dtype=float), err_max: wp.array(dtype=float), out: wp.array(dtype=wp.float64)):
    """The host step's statistics (iterations, average and largest density error; out[3], the step,
    from fit_dt_limit_kernel) in one array: one host read instead of four."""
    out[0] = wp.float64(it[0])
    out[1] = wp.float64(err_avg[0])
    out[2] = wp.float64(err_max[0])


@wp.kernel
def end_step_kernel(
    dt: wp.array(dtype=float),
    last: wp.array(dtype=wp.int32),
    t_end: wp.array(dtype=wp.float64),
    eps: wp.float64,
    it: wp.array(dtype=wp.int32),
    avg: wp.array(dtype=float),
    mx: wp.array(dtype=float),
    record_capacity: int,
    max_iterations: int,
    dt_stall: float,
    stall_steps: int,
    t: wp.array(dtype=wp.float64),
    rec_count: wp.array(dtype=wp.int32),
    rec_dt: wp.array(dtype=float),
    rec_it: wp.array(dtype=wp.int32),
    rec_avg: wp.array(dtype=float),
    rec_max: wp.array(dtype=float),
    stalled: wp.array(dtype=wp.int32),
    flag: wp.array(dtype=wp.int32),
):
    """t += dt (exactly t_end on the last step), record the step's statistics, continue while t < t_end.

    stalled counts the consecutive steps at dt_min (dt <= dt_stall) whose solve stopped at
    max_iterations; at stall_steps the loop stops (solver.STALL_STEPS: the step cannot shorten
    further, so the run would crawl on at dt_min)."""
    tn = t[0] + wp.float64(dt[0])
    if last[0] == 1:
        tn = t_end[0]
    t[0] = tn
    k = rec_count[0]
    if k < record_capacity:
        rec_dt[k] = dt[0]
        rec_it[k] = it[0]
        rec_avg[k] = avg[0]
        rec_max[k] = mx[0]
    rec_count[0] = k + 1
    go = 0
    if tn < t_end[0] - eps and k + 1 < record_capacity:
        go = 1
    a = avg[0]
    if not wp.isfinite(a):
        go = 0
    c = int(0)
    if it[0] >= max_iterations and dt[0] <= dt_stall:
        c = stalled[0] + 1
    stalled[0] = c
    if c >= stall_steps:
        go = 0
    flag[0] = go
