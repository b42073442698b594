"""Distance phi_i of every particle to the free surface (SPEC 2), on the device.

Three stages, one code path for 2-D and 3-D (positions are ``wp.vec3`` with
z = 0 in 2-D, ``dim`` a run-time int):

1. **Surface detection: the cone test.**  n_i = normalize(sum_j normalize(x_i - x_j))
   over the neighbours within the pair support h_ij = (h_i + h_j)/2; n_i points
   toward the side where neighbours are missing.  The particle is *interior* if
   any neighbour lies inside the 30 degree cone around n_i (within the support),
   otherwise it is a *surface* particle.  A particle with fewer than a quarter of
   the nominal neighbour count (unit-ball volume * (h_i / r_i)^d, about 20 in 2-D
   and 45 in 3-D, so a threshold of about 5 / 11) is a surface particle too.
   Mixed sizes: a neighbour j larger than i covers a wider angle, so for it the
   cone is widened by asin(r_j / 2 r_ij) - asin(r_i / 2 r_ij) (r = spacing
   (m / rho_0)^(1/d)); equal or smaller neighbours use the plain 30 degrees.
   Without this, a fine particle resting on coarser ones (1:8 in mass) sees the
   gaps between them and is flagged surface.

   Walls are not a free surface.  They enter the test exactly as neighbours do:
   near a wall the solid (outside the domain box, inside an obstacle box) is
   filled with *virtual wall particles* on a lattice of the particle's own
   spacing r_i = (m_i / rho_0)^(1/d), anchored at x_i (so the first layer sits
   at the mirror image of a fluid particle half a spacing off the wall).  Virtual
   points within h_i add to n_i, to the neighbour count and to the cone test like
   fluid neighbours.  So a particle on the floor or against a side wall with
   fluid above it is interior (its neighbourhood is full), while a particle in
   the top layer beside a side wall is still a surface particle: fluid below,
   wall beside, the missing neighbours are up and away from the wall, n_i points
   there, and that cone holds neither fluid nor wall.  The sampling is geometric
   (point-in-box tests), so the boundary tables (lambda) are not needed.

2. **Distance: Jacobi relaxation.**  Surface particles get phi = r_i / 2, half
   their own spacing: their centres lie that far inside the free surface, and the
   initial sampling (sampling.py) measures phi the same way, from the geometric
   surface.  (A consequence, checked in scene.py: with phi_max at most half the base
   spacing a base particle at the surface already sits at phi_max and nothing
   refines.)  Every other particle gets
   phi_i = min(phi_max, min_{j != i} (phi_j + r_ij)) over its neighbours (r_ij <
   h_ij, walls excluded: distance is measured through the fluid).  Fixed number
   of Jacobi sweeps per call, ping-pong buffers, no host reads.  One sweep moves
   information up to one support radius, so k sweeps give the exact graph
   distance to every particle within k hops of the surface, whatever the start.
   ``full=True`` (the default with ``initial=True``) starts from phi_max and
   sweeps until a device-side "changed" flag stays 0 (a host read per batch of
   sweeps: initialisation only).

   Warm start: the sweeps start from the previous step's phi *raised by*
   ``warm_inflation * r_i`` (default 0.25 r_i), phi_max at most.  Without the
   raise, a value that is too low (the surface moved away, or a particle was
   briefly flagged surface by mistake: the cone test does that on rough rims)
   is an almost-consistent distance field, which min-plus sweeps hardly lift
   (each sweep adds only r_ij (1 - cos theta) for the best-aligned neighbour), so
   phantom low values would persist for many steps and refine too much.  With
   the raise, values that are too high are corrected at once (within k hops),
   values that are too low rise by at least warm_inflation * r_i per step.  The
   price: particles further than k hops from every surface particle (beyond the
   reach of this step's sweeps) are biased up by about warm_inflation * r per k
   hops of depth (with 4 sweeps of about 2.5 r each: 2.5 % of the depth).

3. **Smoothing and temporal clamp.**  phi_i <- sum_j V_j phi_j W_ij / sum_j V_j W_ij
   (V_j = m_j / rho_0, self term included) for the interior particles; surface
   particles keep r_i / 2 (``smooth_surface=True`` smooths them too).  Then
   the change against the value phi held on entry is clamped to +- r_i (not on
   initialisation), then phi is clamped to [0, phi_max].  A particle that turns
   into a surface particle therefore approaches 0 by at most r_i per step.
"""

from __future__ import annotations

import warp as wp

from ..launch import launch
from ..boundary import inside_box
from ..gather import gather16, xyz
from ..kernels import kernel_w, pair_support
from ..neighbors import LIST_SLICE, unbounded

#: half-angle of the cone of the surface test (30 degrees) and its cosine
CONE_ANGLE = 0.5235987755982988
COS_CONE = 0.8660254037844386
#: a particle with fewer neighbours (fluid + virtual wall) than this fraction of the nominal count is a surface particle
FEW_NEIGHBOURS = 0.25
#: warm start: the previous phi raised by this many particle spacings before the sweeps (module docstring)
WARM_INFLATION = 0.25
#: full propagation: host check of the "changed" flag every this many sweeps (even: keeps the ping-pong parity)
FULL_BATCH = 8
#: full propagation: safety bound on the number of sweeps
FULL_MAX_SWEEPS = 100_000


@wp.func
def in_solid(
    p: wp.vec3,
    dim: int,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
) -> int:
    """1 if p lies in a wall: outside the domain box or inside an obstacle box."""
    for k in range(dim):
        if p[k] < domain_lo[k] or p[k] > domain_hi[k]:
            return 1
    for o in range(obstacles_lo.shape[0]):
        if inside_box(p, obstacles_lo[o], obstacles_hi[o], dim) == 1:
            return 1
    return 0


@wp.func
def near_wall(
    x: wp.vec3,
    h: float,
    dim: int,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
) -> int:
    """1 if some wall lies within distance h of x (then virtual wall points are sampled)."""
    for k in range(dim):
        if x[k] - domain_lo[k] < h or domain_hi[k] - x[k] < h:
            return 1
    for o in range(obstacles_lo.shape[0]):
        lo = obstacles_lo[o]
        hi = obstacles_hi[o]
        d2 = float(0.0)
        for k in range(dim):
            d = wp.max(wp.max(lo[k] - x[k], x[k] - hi[k]), 0.0)
            d2 += d * d
        if d2 < h * h:
            return 1
    return 0


@wp.func
def unit_ball(dim: int) -> float:
    if dim == 2:
        return wp.pi
    return 4.0 / 3.0 * wp.pi


@wp.func
def spacing(m: float, rest_density: float, dim: int) -> float:
    """Particle spacing r = (m / rho_0)^(1/d)."""
    return wp.pow(m / rest_density, 1.0 / float(dim))


@wp.func
def cone_cos(ri: float, rj: float, r: float) -> float:
    """cos of the cone half-angle for a neighbour of spacing rj at distance r from a particle of spacing ri.

    30 degrees for neighbours no larger than the particle (SPEC 2); a larger
    neighbour covers a wider angle (its extent rj/2 seen from distance r), so the
    cone is widened by the difference of the angular radii asin(rj / 2r) - asin(ri / 2r).
    """
    if rj <= ri:
        return COS_CONE
    wide = wp.asin(wp.min(0.5 * rj / r, 1.0)) - wp.asin(wp.min(0.5 * ri / r, 1.0))
    return wp.cos(CONE_ANGLE + wide)


@wp.kernel
def surface_detect_kernel(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    xh: wp.array(dtype=wp.vec4),
    m: wp.array(dtype=float),
    rest_density: float,
    dim: int,
    domain_lo: wp.vec3,
    domain_hi: wp.vec3,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
    count: wp.array(dtype=wp.int32),
    surf: wp.array(dtype=wp.int32),
):
    """Cone test with the walls as virtual neighbours: surf_i = 1 (surface) or 0 (interior).
    ``xh``: the lists' (x, h) records (neighbors.NeighbourLists.xh, gather.py)."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    ri4 = xh[i]
    xi = xyz(ri4)
    hi = ri4[3]
    ri = spacing(m[i], rest_density, dim)
    # virtual wall lattice: offsets k rv, |k| <= K; rv = r_i (h_i = eta r_i, so K = 2), at most 4 points per support radius
    rv = wp.max(ri, 0.25 * hi)
    K = int(hi / rv)
    kz = K
    if dim == 2:
        kz = 0
    wall = near_wall(xi, hi, dim, domain_lo, domain_hi, obstacles_lo, obstacles_hi)

    # pass 1: n_i and the neighbour count
    s = wp.vec3(0.0)
    found = int(0)
    for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
        j = nbr[k]
        if j != i:
            rj = gather16(xh, j)
            xij = xi - xyz(rj)
            r = wp.length(xij)
            if r < pair_support(hi, rj[3]) and r > 1.0e-9 * hi:
                s += xij / r
                found += 1
    if wall == 1:
        for a in range(-K, K + 1):
            for b in range(-K, K + 1):
                for c in range(-kz, kz + 1):
                    off = wp.vec3(float(a), float(b), float(c)) * rv
                    rr = wp.length(off)
                    if rr > 0.0 and rr < hi:
                        if in_solid(xi + off, dim, domain_lo, domain_hi, obstacles_lo, obstacles_hi) == 1:
                            s -= off / rr
                            found += 1

    nominal = unit_ball(dim) * wp.pow(hi / ri, float(dim))
    if float(found) < FEW_NEIGHBOURS * nominal:
        surf[i] = 1
        return
    ls = wp.length(s)
    if ls < 1.0e-4:
        # balanced neighbourhood (bulk of a lattice): interior
        surf[i] = 0
        return
    n = s / ls

    # pass 2: is any neighbour (fluid or wall) inside the cone around n?
    interior = int(0)
    for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
        j = nbr[k]
        if interior == 0 and j != i:
            rj = gather16(xh, j)
            xji = xyz(rj) - xi
            r = wp.length(xji)
            if r < pair_support(hi, rj[3]) and r > 1.0e-9 * hi:
                if wp.dot(xji, n) > cone_cos(ri, spacing(m[j], rest_density, dim), r) * r:
                    interior = 1
    if interior == 0 and wall == 1:
        for a in range(-K, K + 1):
            for b in range(-K, K + 1):
                for c in range(-kz, kz + 1):
                    off = wp.vec3(float(a), float(b), float(c)) * rv
                    rr = wp.length(off)
                    if rr > 0.0 and rr < hi:
                        if wp.dot(off, n) > COS_CONE * rr:
                            if in_solid(xi + off, dim, domain_lo, domain_hi, obstacles_lo, obstacles_hi) == 1:
                                interior = 1
    surf[i] = 1 - interior


@wp.kernel
def distance_init_kernel(
    m: wp.array(dtype=float), rest_density: float, dim: int, surf: wp.array(dtype=wp.int32), phi_max: float, d: wp.array(dtype=float)
):
    """Cold start of the relaxation: half a spacing on the surface, phi_max elsewhere.

    A surface particle's centre lies half its spacing inside the free surface: phi is
    the distance to the surface itself, as the initial sampling measures it.
    """
    i = wp.tid()
    if surf[i] == 1:
        d[i] = 0.5 * spacing(m[i], rest_density, dim)
    else:
        d[i] = phi_max


@wp.kernel
def distance_warm_kernel(
    m: wp.array(dtype=float),
    rest_density: float,
    dim: int,
    surf: wp.array(dtype=wp.int32),
    phi: wp.array(dtype=float),
    inflation: float,
    phi_max: float,
    count: wp.array(dtype=wp.int32),
    d: wp.array(dtype=float),
):
    """Warm start of the relaxation: half a spacing on the surface, the previous phi + inflation * r_i elsewhere."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    if surf[i] == 1:
        d[i] = 0.5 * spacing(m[i], rest_density, dim)
    else:
        d[i] = wp.min(phi[i] + inflation * spacing(m[i], rest_density, dim), phi_max)


@wp.kernel
def distance_sweep_kernel(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    xh: wp.array(dtype=wp.vec4),
    surf: wp.array(dtype=wp.int32),
    phi_max: float,
    d_in: wp.array(dtype=float),
    count: wp.array(dtype=wp.int32),
    d_out: wp.array(dtype=float),
    changed: wp.array(dtype=wp.int32),
):
    """One Jacobi sweep: d_i fixed on the surface, else min(phi_max, min_{j != i} d_j + r_ij)."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    best = d_in[i]
    if surf[i] == 0:
        ri4 = xh[i]
        xi = xyz(ri4)
        hi = ri4[3]
        best = phi_max
        for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
            j = nbr[k]
            if j != i:
                rj = gather16(xh, j)
                r = wp.length(xi - xyz(rj))
                if r < pair_support(hi, rj[3]):
                    best = wp.min(best, d_in[j] + r)
    d_out[i] = best
    if best != d_in[i]:
        changed[0] = 1


@wp.kernel
def distance_smooth_kernel(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    xh: wp.array(dtype=wp.vec4),
    m: wp.array(dtype=float),
    rest_density: float,
    dim: int,
    d: wp.array(dtype=float),
    surf: wp.array(dtype=wp.int32),
    phi_max: float,
    smooth_surface: int,
    clamp_change: int,
    count: wp.array(dtype=wp.int32),
    phi: wp.array(dtype=float),
):
    """phi_i = Shepard average of d (weights V_j W_ij; surface particles keep 0 unless smooth_surface),
    change vs phi_i on entry clamped to +- r_i (clamp_change), then to [0, phi_max]."""
    i = wp.tid()
    if i >= count[0]:
        return  # past the device-side count (a launch over the capacity)
    val = d[i]
    if surf[i] == 0 or smooth_surface == 1:
        ri4 = xh[i]
        xi = xyz(ri4)
        hi = ri4[3]
        num = float(0.0)
        den = float(0.0)
        for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
            j = nbr[k]
            rj = gather16(xh, j)
            r = wp.length(xi - xyz(rj))
            hij = pair_support(hi, rj[3])
            if r < hij:
                w = m[j] / rest_density * kernel_w(r, hij, dim)
                num += w * d[j]
                den += w
        if den > 0.0:
            val = num / den
    if clamp_change == 1:
        prev = phi[i]
        ri = spacing(m[i], rest_density, dim)
        val = wp.clamp(val, prev - ri, prev + ri)
    phi[i] = wp.clamp(val, 0.0, phi_max)


class SurfaceDistance:
    """Scratch buffers and the launch sequence of the surface distance (module docstring).

    ``update`` launches only kernels (no host synchronisation) unless ``full``
    propagation is asked for; it grows the scratch buffers when n exceeds the
    capacity (an allocation: call ``grow`` beforehand inside a CUDA graph capture).
    """

    def __init__(self, device, capacity: int):
        self.device = device
        self.capacity = 0
        self.changed = wp.zeros(1, dtype=wp.int32, device=device)
        #: sweeps done by the last ``update`` (full propagation: the count until convergence)
        self.last_sweeps = 0
        self.grow(max(int(capacity), 1))

    def grow(self, capacity: int) -> None:
        capacity = int(capacity)
        if capacity <= self.capacity:
            return
        dev = self.device
        self.d_a = wp.zeros(capacity, dtype=float, device=dev)
        self.d_b = wp.zeros(capacity, dtype=float, device=dev)
        self.surf = wp.zeros(capacity, dtype=wp.int32, device=dev)
        self.capacity = capacity

    def update(
        self,
        lists,
        n,
        x,
        m,
        h,
        rest_density,
        dim,
        domain_lo,
        domain_hi,
        obstacles_lo,
        obstacles_hi,
        tables,
        phi_max,
        phi,
        surface_flag=None,
        sweeps=4,
        initial=False,
        full=None,
        smooth_surface=False,
        warm_inflation=WARM_INFLATION,
        count=None,
    ) -> None:
        """Update phi[:n] in place (warm start from its contents unless ``initial``).

        lists: the sliced CSR neighbour lists of x[:n] (``solver.nl``, neighbors.NeighbourLists, built on the
        current positions and radii; the kernels read x and h from the (x, h) records that build
        packed, ``lists.xh``, so x and h must be what the lists were built from): every kernel here visits exactly the pairs within h_ij,
        which a hash-grid query of radius (h_i + h_max) / 2 finds among many more candidates when
        sizes vary (the level grids' point).
        tables: ``boundary.BoundaryTables``, accepted for a uniform wall interface;
        the walls are sampled geometrically (module docstring) and need no tables.
        surface_flag: optional int32 array (length >= n), written 1 = surface, 0 = interior.
        sweeps: Jacobi sweeps when not ``full`` (>= 1).
        initial: cold start (phi_max everywhere off the surface), no per-step clamp;
        implies ``full`` unless full is given.
        full: sweep until nothing changes (reads a device flag on the host per batch).
        warm_inflation: the warm start is phi + warm_inflation * r_i (module docstring).
        smooth_surface: smooth the surface particles too (default False: they keep r_i / 2,
        the geometric depth of their centres).
        count: the particles' device-side count where n is the capacity (a captured adaptive
        step: the kernels stop at it; the warm start only).
        """
        n = int(n)
        if n <= 0:
            return
        if n > self.capacity:
            self.grow(n)
        if full is None:
            full = bool(initial)
        dev = self.device
        dim = int(dim)
        rho0 = float(rest_density)
        phi_max = float(phi_max)
        surf = surface_flag if surface_flag is not None else self.surf
        count = unbounded(dev) if count is None else count
        launch(
            surface_detect_kernel,
            dim=n,
            inputs=[lists.start, lists.end, lists.index, lists.xh, m, rho0, dim, domain_lo, domain_hi, obstacles_lo, obstacles_hi, count],
            outputs=[surf],
            device=dev,
        )
        if initial:
            launch(distance_init_kernel, dim=n, inputs=[m, rho0, dim, surf, phi_max], outputs=[self.d_a], device=dev)
        else:
            launch(
                distance_warm_kernel,
                dim=n,
                inputs=[m, rho0, dim, surf, phi, float(warm_inflation), phi_max, count],
                outputs=[self.d_a],
                device=dev,
            )
        src = self.d_a
        bufs = (self.d_b, self.d_a)

        def sweep(k: int, src):
            dst = bufs[k % 2]
            launch(
                distance_sweep_kernel,
                dim=n,
                inputs=[lists.start, lists.end, lists.index, lists.xh, surf, phi_max, src, count],
                outputs=[dst, self.changed],
                device=dev,
            )
            return dst

        k = 0
        if full:
            while k < FULL_MAX_SWEEPS:
                self.changed.zero_()
                for _ in range(FULL_BATCH):
                    src = sweep(k, src)
                    k += 1
                if int(self.changed.numpy()[0]) == 0:
                    break
        else:
            for _ in range(max(int(sweeps), 1)):
                src = sweep(k, src)
                k += 1
        self.last_sweeps = k
        launch(
            distance_smooth_kernel,
            dim=n,
            inputs=[lists.start, lists.end, lists.index, lists.xh, m, rho0, dim, src, surf, phi_max, 1 if smooth_surface else 0, 0 if initial else 1, count],
            outputs=[phi],
            device=dev,
        )
