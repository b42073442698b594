"""Mass distribution on the device (SPEC 2-4): optimal mass, classification, split,
merge, redistribute, blending, compaction.

Every operation is a Warp kernel.  Topology changes follow mark -> claim -> scatter:

- ``classify``: m_opt of SPEC (2) from phi, class S s o l L of SPEC (3), and for L
  the number of children n = round(m / m_opt) (capped, SPEC 3), summed on the device;
- ``split``: the children's slots and ids come from an exclusive scan of the children
  each particle asks for, so they follow the particle order, not the order in which
  threads run (the host only checks that the capacity suffices, growing it first: a
  split is never dropped); children are placed at the optimised pattern (SPEC 3.1) of
  the parent's support radius, randomly rotated;
- ``merge`` / ``redistribute``: the merging donors are those with no donor of smaller index
  among their candidates (an independent set); each donor bids for its first partners with
  an atomic minimum of its index on a per-particle bid word, and takes the partners whose
  bid it holds, marking them in the claim word, so a
  particle takes part in at most one operation per step (SPEC 3), partners within half
  the pair support; receivers keep mass, momentum and centre of mass exactly.  Both are
  independent of the threads' order: the same state gives the same operations on
  every device (the compare-and-swap claims before session 20 did not: on a GPU the
  order in which threads ran decided the partners);
- ``compact``: deleted particles leave by an exclusive scan and a scatter of every
  persistent field (particles.FIELDS): nothing can be forgotten.

Mass is moved, never created: each kernel conserves the total exactly up to
float32 rounding of the sums, which the tests check in float64.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..launch import launch
from ..boundary import inside_box
from ..neighbors import LIST_SLICE

CLASS_S = 0  # m_rel < 0.5: merge
CLASS_s = 1  # 0.5 <= m_rel <= 0.9: may receive
CLASS_o = 2  # fine
CLASS_l = 3  # 1.1 <= m_rel <= 2: redistribute
CLASS_L = 4  # m_rel > 2: split

#: SPEC 4: blending weights right after an operation, and their decay per step
BETA_SPLIT = 0.5
BETA_MERGE = 0.2
BETA_DECAY = 0.1


@wp.struct
class AdaptParams:
    dim: int
    rest_density: float
    #: m_base of SPEC (2) [kg]
    m_base: float
    #: alpha = m_fine / m_base
    alpha: float
    #: phi_max [m]
    phi_max: float
    eta: float
    #: largest number of children of one split (SPEC 3: 16)
    max_children: int
    #: steps a particle must stay in class L before it splits, or in class S before it merges (SPEC 8)
    split_delay: int
    #: merge / redistribution partners within this fraction of the pair support (SPEC 3)
    partner_radius: float
    #: largest number of partners of one merge or redistribution
    max_partners: int
    h_max: float
    domain_lo: wp.vec3
    domain_hi: wp.vec3
    #: keep children this fraction of their spacing off the walls
    wall_margin: float
    #: beta given to split children and merge receivers (BETA_SPLIT, BETA_MERGE; 0 = blending off)
    beta_split: float
    beta_merge: float


@wp.func
def optimal_mass(phi: float, ap: AdaptParams) -> float:
    """SPEC (2)."""
    return ap.m_base * (wp.min(wp.abs(phi), ap.phi_max) / ap.phi_max * (1.0 - ap.alpha) + ap.alpha)


@wp.func
def support_from_mass(m: float, ap: AdaptParams) -> float:
    """SPEC (1) with rho_0."""
    return ap.eta * wp.pow(m / ap.rest_density, 1.0 / float(ap.dim))


@wp.kernel
def classify_kernel(
    m: wp.array(dtype=float),
    phi: wp.array(dtype=float),
    beta: wp.array(dtype=float),
    ap: AdaptParams,
    count: wp.array(dtype=wp.int32),
    m_opt: wp.array(dtype=float),
    cls: wp.array(dtype=wp.int32),
    split_wait: wp.array(dtype=wp.int32),
    n_split: wp.array(dtype=wp.int32),
    claim: wp.array(dtype=wp.int32),
    extra: wp.array(dtype=wp.int32),
    children_total: wp.array(dtype=wp.int32),
):
    """m_opt (SPEC 2), class (SPEC 3); L particles that have waited long enough ask for children
    (n_split; extra: the slots beyond their own, n - 1, which split_kernel's offsets scan).
    Launched over the capacity (the stage's graph, controller.Adaptivity._operations), the slots
    from the device count on ask for none, so the scan and split_kernel may run over them too."""
    i = wp.tid()
    if i >= count[0]:
        n_split[i] = 0
        extra[i] = 0
        return
    mo = optimal_mass(phi[i], ap)
    m_opt[i] = mo
    r = m[i] / mo
    c = CLASS_o
    if r < 0.5:
        c = CLASS_S
    elif r <= 0.9:
        c = CLASS_s
    elif r < 1.1:
        c = CLASS_o
    elif r <= 2.0:
        c = CLASS_l
    else:
        c = CLASS_L
    # steps spent in the current class: splits and merges need a persistent class (SPEC 8),
    # so that noise in the sizing field does not make particles flip between them
    age = int(1)
    if cls[i] == c:
        age = split_wait[i] + 1
    split_wait[i] = age
    cls[i] = c
    claim[i] = 0
    ns = int(0)
    if c == CLASS_L and beta[i] <= 0.0 and age >= ap.split_delay:
        ns = wp.min(int(r + 0.5), ap.max_children)
        wp.atomic_add(children_total, 0, ns - 1)
    n_split[i] = ns
    extra[i] = wp.max(ns - 1, 0)


@wp.func
def random_rotation(state: wp.uint32, dim: int) -> wp.mat33:
    if dim == 2:
        a = wp.randf(state) * 2.0 * wp.pi
        c = wp.cos(a)
        s = wp.sin(a)
        return wp.mat33(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
    # uniform random unit quaternion (Shoemake)
    u1 = wp.randf(state)
    u2 = wp.randf(state) * 2.0 * wp.pi
    u3 = wp.randf(state) * 2.0 * wp.pi
    a = wp.sqrt(1.0 - u1)
    b = wp.sqrt(u1)
    q = wp.quat(a * wp.sin(u2), a * wp.cos(u2), b * wp.sin(u3), b * wp.cos(u3))
    return wp.quat_to_matrix(q)


@wp.kernel
def split_kernel(
    n_split: wp.array(dtype=wp.int32),
    offset: wp.array(dtype=wp.int32),
    pat_offsets: wp.array(dtype=wp.vec3),
    pat_start: wp.array(dtype=wp.int32),
    ap: AdaptParams,
    obstacles_lo: wp.array(dtype=wp.vec3),
    obstacles_hi: wp.array(dtype=wp.vec3),
    seed_base: int,
    split_steps: wp.array(dtype=wp.int32),
    capacity: int,
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    m: wp.array(dtype=float),
    h: wp.array(dtype=float),
    rho: wp.array(dtype=float),
    p: wp.array(dtype=float),
    omega: wp.array(dtype=float),
    pid: wp.array(dtype=wp.int32),
    beta: wp.array(dtype=float),
    cls: wp.array(dtype=wp.int32),
    phi: wp.array(dtype=float),
    rho_o: wp.array(dtype=float),
    v_o: wp.array(dtype=wp.vec3),
    split_wait: wp.array(dtype=wp.int32),
    claim: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    next_id: wp.array(dtype=wp.int32),
    counters: wp.array(dtype=wp.int32),
    split_end: wp.array(dtype=wp.int32),
):
    """Split particle i into n children of mass m_i / n at the rotated optimised pattern.

    The parent becomes child 0 (keeps its id); children 1..n-1 take fresh slots and ids.
    The pattern is scaled by the parent's support radius h_o; children are kept inside
    the domain and out of obstacles (SPEC 8: children inside a wall).

    A split whose children do not fit the capacity is refused, not dropped (SPEC 8): the
    parent is left whole, counted in counters[3], and splits in a later step, after the host
    has grown the capacity (controller.Adaptivity.distribute; no host read before this launch).
    Particle i's children take the slots count + offset[i] onwards and the ids next_id +
    offset[i] onwards (offset: the exclusive scan of the children asked for before i), so the
    granted splits are a prefix in particle order: split_end, their end (atomic max), is the new
    particle count, and split_finish_kernel advances count and next_id to it.  The random
    rotation's seed is seed_base + split_steps[0], the number of steps with splits so far.
    """
    i = wp.tid()
    ns = n_split[i]
    if ns < 2:
        return
    base = count[0] + offset[i]
    if base + ns - 1 > capacity:
        wp.atomic_add(counters, 3, 1)
        return
    wp.atomic_max(split_end, 0, base + ns - 1)
    first_id = next_id[0] + offset[i]
    wp.atomic_add(counters, 0, 1)
    state = wp.rand_init(seed_base + split_steps[0], i)
    R = random_rotation(state, ap.dim)
    xo = x[i]
    vo = v[i]
    ho = h[i]
    mc = m[i] / float(ns)
    hc = support_from_mass(mc, ap)
    margin = ap.wall_margin * wp.pow(mc / ap.rest_density, 1.0 / float(ap.dim))
    s0 = pat_start[ns]
    # the pattern's centre of mass is the origin, so the children's centre of mass is x_o
    for k in range(ns):
        xc = xo + ho * (R * pat_offsets[s0 + k])
        for a in range(ap.dim):
            xc[a] = wp.clamp(xc[a], ap.domain_lo[a] + margin, ap.domain_hi[a] - margin)
        for b in range(obstacles_lo.shape[0]):
            if inside_box(xc, obstacles_lo[b] - wp.vec3(margin), obstacles_hi[b] + wp.vec3(margin), ap.dim) == 1:
                xc = xo  # rare: a child placed inside an obstacle stays at the parent's position
        j = i
        if k > 0:
            j = base + k - 1
            pid[j] = first_id + k - 1
            p[j] = p[i]
            omega[j] = omega[i]
            phi[j] = phi[i]
            cls[j] = CLASS_o
        x[j] = xc
        v[j] = vo
        m[j] = mc
        h[j] = hc
        rho[j] = rho[i]
        rho_o[j] = rho[i]
        v_o[j] = vo
        beta[j] = ap.beta_split
        split_wait[j] = 0
        claim[j] = 1


@wp.kernel
def split_prepare_kernel(
    children_total: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), split_steps: wp.array(dtype=wp.int32), split_end: wp.array(dtype=wp.int32), listed: wp.array(dtype=wp.int32)
):
    """One thread, before split_kernel: count this step if it asks for children (the rotation
    seed's step index), start split_end at the particle count, and keep that count in listed
    (the particles the stage's lists hold, the merges' launch bound: the children come after)."""
    if children_total[0] > 0:
        split_steps[0] = split_steps[0] + 1
    split_end[0] = count[0]
    listed[0] = count[0]


@wp.kernel
def split_finish_kernel(split_end: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), next_id: wp.array(dtype=wp.int32)):
    """One thread, after split_kernel: the particle count is the end of the granted children,
    and the next free id moves on by their number."""
    next_id[0] = next_id[0] + split_end[0] - count[0]
    count[0] = split_end[0]


#: bid word of a particle no donor has bid for (operations.merge_bid_kernel): 2^31 - 1, which
#: no donor_priority takes
BID_FREE = wp.constant(2147483647)
#: donor_priority's multiplier: 48271^3 mod (2^31 - 1) (48271: a primitive root, Park & Miller 1993)
PRIORITY_MULTIPLIER = wp.constant(wp.int64(1291394886))


@wp.func
def donor_priority(i: int) -> int:
    """A donor's priority in the merges' bids: i -> a i mod (2^31 - 1), a bijection of the particle
    indices onto [0, 2^31 - 2] (so no two donors tie and none takes BID_FREE) that scatters
    neighbouring indices.  With the index itself as the priority, a chain of donors along the
    particle order would let only its first merge (each is blocked by its predecessor); with
    scattered priorities the local minima are about one in (candidates + 1) (Luby 1986)."""
    return int((wp.int64(i) * PRIORITY_MULTIPLIER) % wp.int64(2147483647))


@wp.func
def donor_eligible(i: int, mode: int, ap: AdaptParams, cls: wp.array(dtype=wp.int32), class_age: wp.array(dtype=wp.int32), beta: wp.array(dtype=float), claim: wp.array(dtype=wp.int32)) -> int:
    """1 if particle i gives mass in this mode: class S that kept its class split_delay steps
    (mode 0, merge) or class l (mode 1, redistribute), not blending, in no operation yet."""
    c = cls[i]
    ok = int(1)
    if mode == 0 and (c != CLASS_S or class_age[i] < ap.split_delay):
        ok = 0
    if mode == 1 and c != CLASS_l:
        ok = 0
    if beta[i] > 0.0 or claim[i] != 0:
        ok = 0
    return ok


@wp.func
def partner_candidate(i: int, j: int, mode: int, ap: AdaptParams, cls: wp.array(dtype=wp.int32), beta: wp.array(dtype=float), claim: wp.array(dtype=wp.int32), x: wp.array(dtype=wp.vec3), h: wp.array(dtype=float)) -> int:
    """1 if listed particle j may receive donor i's mass: class s (or S for merges), not
    blending, in no operation yet, within partner_radius x the pair support (SPEC 3)."""
    if j == i:
        return 0
    cj = cls[j]
    ok = int(0)
    if mode == 0 and (cj == CLASS_S or cj == CLASS_s):
        ok = 1
    if mode == 1 and cj == CLASS_s:
        ok = 1
    if ok == 1 and (beta[j] > 0.0 or claim[j] != 0):
        ok = 0
    if ok == 1 and wp.length(x[i] - x[j]) >= ap.partner_radius * 0.5 * (h[i] + h[j]):
        ok = 0
    return ok


@wp.kernel
def merge_select_kernel(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
    ap: AdaptParams,
    mode: int,
    cls: wp.array(dtype=wp.int32),
    class_age: wp.array(dtype=wp.int32),
    beta: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    claim: wp.array(dtype=wp.int32),
    bid: wp.array(dtype=wp.int32),
    donor: wp.array(dtype=wp.int32),
):
    """Before merge_bid_kernel, every particle sets its own donor flag and bid word: a donor of this
    round bids its own priority (donor_priority), every other particle is free (BID_FREE), so no
    launch of its own frees the words between rounds (nor classify_kernel before the first).  Mode 1 (redistribute): every eligible donor, since
    its donors (class l) are never candidates.  Mode 0 (merge): the donors with no eligible donor
    of smaller priority among their partner candidates.  Class S particles are donors and
    candidates at once, so without this a donor bid for by another donor would be lost to it; the
    local minima are an independent set (Luby 1986) where the lists are symmetric, and depend on
    the particle order, not on the threads'.  Where a list is cut and the relation is not
    symmetric, a selected donor can still be bid for by a smaller one: it then receives instead
    of giving (merge_redistribute_kernel gives only from a donor that still holds its own bid)."""
    i = wp.tid()
    if i >= listed[0]:
        return
    d = int(0)
    if donor_eligible(i, mode, ap, cls, class_age, beta, claim) == 1:
        d = int(1)
        if mode == 0:
            pi = donor_priority(i)
            for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
                j = nbr[k]
                if partner_candidate(i, j, 0, ap, cls, beta, claim, x, h) == 1:
                    if donor_eligible(j, 0, ap, cls, class_age, beta, claim) == 1 and donor_priority(j) < pi:
                        d = int(0)
                        break
    donor[i] = d
    if d == 1:
        bid[i] = donor_priority(i)
    else:
        bid[i] = BID_FREE


@wp.kernel
def merge_bid_kernel(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
    ap: AdaptParams,
    mode: int,
    cls: wp.array(dtype=wp.int32),
    beta: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    h: wp.array(dtype=float),
    claim: wp.array(dtype=wp.int32),
    donor: wp.array(dtype=wp.int32),
    bid: wp.array(dtype=wp.int32),
):
    """Every donor of this round (merge_select_kernel's donor flag) bids its priority for its first
    max_partners candidates in list order (partner_candidate).  A candidate's bid word keeps the
    smallest bidder (atomic minimum: the same result in any thread order); a selected donor is
    no one's candidate where the lists are symmetric, so the donors' own bids stay.  Nothing
    this kernel reads is written by it (the flag, not the bid word, says who bids)."""
    i = wp.tid()
    if i >= listed[0] or donor[i] == 0:
        return
    pi = donor_priority(i)
    n = int(0)
    for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
        j = nbr[k]
        if n < ap.max_partners and n < 8 and partner_candidate(i, j, mode, ap, cls, beta, claim, x, h) == 1:
            wp.atomic_min(bid, j, pi)
            n += 1


@wp.kernel
def merge_redistribute_kernel(
    nbr_start: wp.array(dtype=wp.int32),
    nbr_end: wp.array(dtype=wp.int32),
    nbr: wp.array(dtype=wp.int32),
    listed: wp.array(dtype=wp.int32),
    ap: AdaptParams,
    mode: int,
    m_opt: wp.array(dtype=float),
    donor: wp.array(dtype=wp.int32),
    bid: wp.array(dtype=wp.int32),
    rho: wp.array(dtype=float),
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    m: wp.array(dtype=float),
    h: wp.array(dtype=float),
    rho_o: wp.array(dtype=float),
    v_o: wp.array(dtype=wp.vec3),
    beta: wp.array(dtype=float),
    claim: wp.array(dtype=wp.int32),
    deleted: wp.array(dtype=wp.int32),
    counters: wp.array(dtype=wp.int32),
):
    """Last of the three (after merge_bid_kernel): a donor that holds its own bid gives its mass
    to the listed particles whose bid it holds; mode 0: Merge (class S gives all its mass to partners
    of class s or S and is deleted); mode 1: Redistribute (class l gives m - m_opt to partners
    of class s).  Donor and partners get claim = donor + 1: no other operation this step.

    Receivers j keep mass, momentum and centre of mass:
    x_j' = (m_j x_j + dm x_i) / (m_j + dm), v_j' likewise.

    Partners come from the neighbour lists of the stage's positions (n_listed particles: a split's
    children, appended after them, have no list and are blending, so neither donor nor partner).
    The partner radius lies inside the pair support, so the lists hold every candidate, in the
    order of the hash-grid query they were built from: with one grid the same partners as a
    query of the grid itself (session 12: 1.7 ms per step at 389 k particles on the H200, about
    420 candidates per query against 40 listed neighbours).  Each particle is written by its
    one owner only, and the bids are not written here: no thread's result depends on another's.
    """
    i = wp.tid()
    if i >= listed[0] or donor[i] == 0:
        return
    pi = donor_priority(i)
    if bid[i] != pi:
        return  # a donor bid for by a smaller one (a cut list): it receives instead
    me = i + 1
    claim[i] = me  # a donor without partners keeps its claim: it takes part in nothing else this step either
    partners = wp.vector(dtype=wp.int32, length=8)
    n = int(0)
    for k in range(nbr_start[i], nbr_end[i], LIST_SLICE):
        j = nbr[k]
        if j != i and n < 8 and bid[j] == pi:
            partners[n] = j
            n += 1
    if n == 0:
        return
    mi = m[i]
    give = mi
    if mode == 1:
        give = mi - m_opt[i]
    dm = give / float(n)
    xi = x[i]
    vi = v[i]
    for k in range(n):
        jj = partners[k]
        claim[jj] = me
        mj = m[jj]
        mn = mj + dm
        x[jj] = (mj * x[jj] + dm * xi) / mn
        vn = (mj * v[jj] + dm * vi) / mn
        v[jj] = vn
        m[jj] = mn
        h[jj] = support_from_mass(mn, ap)
        if mode == 0:
            rho_o[jj] = rho[jj]
            v_o[jj] = vn
            beta[jj] = ap.beta_merge
    if mode == 0:
        m[i] = 0.0
        deleted[i] = 1
        wp.atomic_add(counters, 1, 1)
    else:
        m[i] = mi - give
        h[i] = support_from_mass(mi - give, ap)
        wp.atomic_add(counters, 2, 1)


#: rounds of merges per step (merge_redistribute): each round's donors are an independent set
#: of the donors left (about one in (candidates + 1)); greedy claiming in one pass took more
MERGE_ROUNDS = 3


def merge_redistribute(state, nl, listed, ap, counters, device, dim: int) -> None:
    """The merges, then the redistributions (SPEC 3): the merging donors (merge_select_kernel),
    the bids for partners (merge_bid_kernel), the transfers (merge_redistribute_kernel); a
    particle takes part in one at most.  The merges run in MERGE_ROUNDS rounds, each
    over the particles no earlier round took: one round's independent set of donors is about
    one in (candidates + 1) of them, 4 merges where the compare-and-swap claims before session 20
    made 11 in test_adaptivity_switches' lattice.  3 launches per round (select, bid, transfer),
    12 in all, where the claims took two.  The claim words come from classify_kernel and the
    splits.

    ``listed``: the particles the lists hold, a 1-element device array (split_prepare_kernel
    writes it); the launches go over ``dim``, at least that many, and stop there (the stage's
    graph launches over the capacity)."""
    for mode in (0, 1):
        for _ in range(MERGE_ROUNDS if mode == 0 else 1):
            launch(
                merge_select_kernel,
                dim=dim,
                inputs=[nl.start, nl.end, nl.index, listed, ap, mode, state.cls, state.split_wait, state.beta, state.x, state.h, state.claim],
                outputs=[state.bid, state.donor],
                device=device,
            )
            launch(
                merge_bid_kernel,
                dim=dim,
                inputs=[nl.start, nl.end, nl.index, listed, ap, mode, state.cls, state.beta, state.x, state.h, state.claim, state.donor],
                outputs=[state.bid],
                device=device,
            )
            launch(
                merge_redistribute_kernel,
                dim=dim,
                inputs=[nl.start, nl.end, nl.index, listed, ap, mode, state.m_opt, state.donor, state.bid, state.rho],
                outputs=[state.x, state.v, state.m, state.h, state.rho_o, state.v_o, state.beta, state.claim, state.deleted, counters],
                device=device,
            )


@wp.kernel
def initial_mass_correction_kernel(
    rho: wp.array(dtype=float),
    phi: wp.array(dtype=float),
    ap: AdaptParams,
    max_change: float,
    m: wp.array(dtype=float),
    h: wp.array(dtype=float),
):
    """m_i <- m_i rho_0 / rho_i (clamped) for particles whose support lies inside the fluid.

    The adaptive sampling joins sub-lattices of different spacings; at their seams the
    interior density is off by up to +-2.5 % (measured, 2-D tank 1:100), and IISPH removes
    such an error within one step (v ~ error h / dt): the first steps kicked the whole
    tank up at 9 cm/s.  Scaling masses to rest density (a few Jacobi sweeps; h follows
    from SPEC 1) removes that kick.  Particles within their support of the free surface
    keep their mass: their deficit is the surface's, not the sampling's.
    """
    i = wp.tid()
    if wp.abs(phi[i]) < h[i]:
        return
    f = wp.clamp(ap.rest_density / rho[i], 1.0 - max_change, 1.0 + max_change)
    mi = m[i] * f
    m[i] = mi
    h[i] = support_from_mass(mi, ap)


@wp.kernel
def keep_flags_kernel(deleted: wp.array(dtype=wp.int32), count: wp.array(dtype=wp.int32), keep: wp.array(dtype=wp.int32)):
    """keep = 1 for the particles below the device count that no merge or outflow deleted."""
    i = wp.tid()
    k = int(0)
    if i < count[0]:
        k = 1 - deleted[i]
    keep[i] = k


@wp.kernel
def scatter_index_kernel(keep: wp.array(dtype=wp.int32), offsets: wp.array(dtype=wp.int32), perm: wp.array(dtype=wp.int32), new_count: wp.array(dtype=wp.int32)):
    """perm[new] = old for kept particles (exclusive scan offsets)."""
    i = wp.tid()
    if keep[i] == 1:
        perm[offsets[i]] = i
    if i == keep.shape[0] - 1:
        new_count[0] = offsets[i] + keep[i]


@wp.kernel
def mass_extrema_kernel(m: wp.array(dtype=float), h: wp.array(dtype=float), keep: wp.array(dtype=wp.int32), use_keep: int, out: wp.array2d(dtype=float)):
    """out[k] = (min m, max m, max h) over the particles i = k mod out.shape[0] (the caller reduces
    the rows): three atomic addresses for every particle took 0.31 ms per step at 390 k particles
    on the H200 (the atomics serialise; docs/performance.md, session 12).  use_keep = 1: over
    the particles keep_flags_kernel kept (before the compaction; launched over the capacity)."""
    i = wp.tid()
    if use_keep == 1 and keep[i] == 0:
        return
    k = i % out.shape[0]
    mi = m[i]
    hi = h[i]
    if mi < out[k, 0]:
        wp.atomic_min(out, k, 0, mi)
    if mi > out[k, 1]:
        wp.atomic_max(out, k, 1, mi)
    if hi > out[k, 2]:
        wp.atomic_max(out, k, 2, hi)


def pattern_arrays(dim: int, device, kind: str = "optimised"):
    """The split-pattern table on the device: "optimised" (assets/split_patterns.json) or "naive"."""
    from .patterns import load_split_patterns, naive_table

    t = load_split_patterns()[dim]
    if kind == "naive":
        t = naive_table(dim, t.nmax)
    elif kind != "optimised":
        raise ValueError(f"unknown split-pattern kind {kind!r}")
    return (
        wp.array(t.offsets.astype(np.float32), dtype=wp.vec3, device=device),
        wp.array(t.start.astype(np.int32), dtype=wp.int32, device=device),
        t.nmax,
    )


@wp.kernel
def stage_summary_kernel(
    counters: wp.array(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    extrema: wp.array2d(dtype=float),
    children_total: wp.array(dtype=wp.int32),
    list_overflow: wp.array(dtype=wp.int32),
    step_stats: wp.array(dtype=wp.float64),
    out: wp.array(dtype=wp.float64),
):
    """One thread: the adaptivity stage's four counters, the particle count after compaction and
    the reduced mass range (min m, max m, max h) in one array, so the host reads them at once;
    out[8] the children asked for, out[9] the pair entries cut from the stage's first (unchecked)
    list build, out[10:14] the step's statistics (Solver.step_stats: iterations, errors, dt)."""
    out[8] = wp.float64(children_total[0])
    out[9] = wp.float64(list_overflow[0])
    for k in range(4):
        out[10 + k] = step_stats[k]
    mn = float(1e30)
    mx = float(0.0)
    hx = float(0.0)
    for k in range(extrema.shape[0]):
        mn = wp.min(mn, extrema[k, 0])
        mx = wp.max(mx, extrema[k, 1])
        hx = wp.max(hx, extrema[k, 2])
    for c in range(4):
        out[c] = wp.float64(counters[c])
    out[4] = wp.float64(count[0])
    out[5] = wp.float64(mn)
    out[6] = wp.float64(mx)
    out[7] = wp.float64(hx)


def compaction_index(state, n: int | None = None) -> None:
    """perm (new index -> old) of the particles below state.count with deleted = 0, and their
    number in state.count: exclusive scan of the keep flags on the device (state.n unchanged;
    state.permute applies it).  ``n``: the launch size, at least the device count (default
    state.n; the adaptivity stage passes the capacity, its count after the splits being on the
    device only)."""
    n = state.n if n is None else int(n)
    dev = state.device
    launch(keep_flags_kernel, dim=n, inputs=[state.deleted, state.count], outputs=[state.keep], device=dev)
    wp.utils.array_scan(state.keep[:n], state.scan[:n], inclusive=False)
    launch(scatter_index_kernel, dim=n, inputs=[state.keep[:n], state.scan[:n]], outputs=[state.perm, state.count], device=dev)
