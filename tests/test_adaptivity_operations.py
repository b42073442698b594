"""Mass distribution (SPEC 3, 4): conservation through thousands of operations, the
one-operation-per-step rule, the blending schedule, compaction of every field."""

from conftest import DEVICE
import numpy as np
import pytest
import warp as wp

from warp_asph import iisph
from warp_asph.adaptivity import operations as ops
from warp_asph.adaptivity.controller import Adaptivity
from warp_asph.kernels import ETA
from warp_asph.particles import FIELDS, ParticleArrays
from warp_asph.scene import parse_scene
from warp_asph.simulation import lattice_density_factor
from warp_asph.solver import Model, Solver


def _setup(dim, n_side, seed=0, ratio=100.0, delay=1):
    rng = np.random.default_rng(seed)
    L = 1.0
    dx = L / n_side
    doc = {
        # walls far enough that no split child is clamped inside the domain (split_kernel, SPEC 8:
        # a clamped child moves the family's centre of mass, which the conservation test checks)
        "simulation": {"dimension": dim, "domain_min": [-2.0] * dim, "domain_max": [L + 2.0] * dim, "gravity": [0.0] * dim},
        "fluid": {"spacing": dx, "block": [{"min": [0.0] * dim, "max": [L] * dim}]},
        "adaptivity": {"enabled": True, "ratio": ratio, "phi_max": 0.5},
    }
    scene = parse_scene(doc)
    model = Model(scene, DEVICE)
    S = lattice_density_factor(dim, ETA[dim])
    ad = Adaptivity(model, S)
    # a jittered lattice with masses spread over [0.2, 3] x m_opt: every class occurs
    g = (np.arange(n_side) + 0.5) * dx
    X = np.stack([a.ravel() for a in np.meshgrid(*([g] * dim), indexing="ij")], axis=1)
    X += rng.uniform(-0.1, 0.1, X.shape) * dx
    n = len(X)
    x = np.zeros((n, 3))
    x[:, :dim] = X
    phi = rng.uniform(0, 0.5, n)
    m_opt = ad.m_base * (np.minimum(phi, 0.5) / 0.5 * (1 - 1 / ratio) + 1 / ratio)
    m = m_opt * np.exp(rng.uniform(np.log(0.2), np.log(3.0), n))
    h = ETA[dim] * (m / 1000.0) ** (1 / dim)
    v = np.zeros((n, 3))
    v[:, :dim] = rng.normal(size=(n, dim))
    st = ParticleArrays(n, DEVICE)
    st.set_from_numpy({"x": x, "v": v, "m": m, "h": h, "id": np.arange(n), "cls": np.full(n, 2), "phi": phi, "rho": np.full(n, 1000.0)})
    solver = Solver(model)
    solver.adaptivity = ad
    ad.params.split_delay = delay  # the persistence rule has its own test
    ad.update_h_max(st)
    solver.neighbours(st)
    return ad, solver, st


def _totals(st):
    m = st.numpy("m").astype(np.float64)
    x = st.numpy("x").astype(np.float64)
    v = st.numpy("v").astype(np.float64)
    return m.sum(), (m[:, None] * v).sum(0), (m[:, None] * x).sum(0)


@pytest.mark.parametrize("dim", [2, 3])
def test_mass_momentum_centre_conserved_through_thousands_of_operations(dim):
    ad, solver, st = _setup(dim, 40 if dim == 2 else 12)
    M0, P0, C0 = _totals(st)
    n0 = st.n
    ops_count = 0
    rng = np.random.default_rng(11)
    dt = wp.array([0.0], dtype=float, device=DEVICE)
    for k in range(12):
        # a new sizing field every pass (a stress test, far noisier than a real surface), and
        # the blending weights run down (beta decays in the integrator, here with dt = 0)
        phi = np.zeros(st.capacity, dtype=np.float32)
        phi[: st.n] = rng.uniform(0, 0.5, st.n)
        st.phi.assign(phi)
        st.v_adv.assign(st.v.numpy())  # integrate_kernel writes v = v_adv + dt a_p: keep the velocities
        st.a_p.zero_()
        for _ in range(5):
            wp.launch(iisph.integrate_kernel, dim=st.n, inputs=[st.v_adv, st.a_p, dt, st.v_o, st.count], outputs=[st.beta, st.x, st.v, st.x_old], device=DEVICE)
        c = ad.distribute(solver, st)
        ops_count += c.splits + c.merges + c.redistributions
    M1, P1, C1 = _totals(st)
    assert ops_count > 1000, ops_count
    assert abs(M1 - M0) / M0 < 1e-6
    assert np.abs(P1 - P0).max() / (M0 * 1.0) < 1e-5
    assert np.abs(C1 - C0).max() / M0 < 1e-5
    # ids stay unique, no particle is lost or has zero mass
    ids = st.numpy("id")
    assert len(np.unique(ids)) == st.n
    assert st.numpy("m").min() > 0
    assert st.n != n0


@pytest.mark.parametrize("dim", [2, 3])
def test_one_operation_per_particle_per_step(dim):
    """Every particle is claimed by at most one operation: check the claim words after one pass."""
    ad, solver, st = _setup(dim, 30 if dim == 2 else 10, seed=3)
    n = st.n
    m_before = st.numpy("m").astype(np.float64)
    ad.counters.zero_()
    ad.children_total.zero_()
    ap = ad.params
    wp.launch(ops.classify_kernel, dim=n, inputs=[st.m, st.phi, st.beta, ap, st.count], outputs=[st.m_opt, st.cls, st.split_wait, st.n_split, st.claim, st.keep, ad.children_total], device=DEVICE)
    st.deleted.zero_()
    ops.merge_redistribute(st, solver.nl, wp.array([n], dtype=wp.int32, device=DEVICE), ap, ad.counters, DEVICE, dim=n)
    claim = st.numpy("claim")
    m_after = st.numpy("m").astype(np.float64)
    cls = st.numpy("cls")
    changed = np.nonzero(np.abs(m_after - m_before) > 1e-12 * m_before.max())[0]
    assert len(changed) > 50
    # every particle whose mass changed was claimed, by exactly one owner (the claim word)
    assert np.all(claim[changed] > 0)
    owners = claim[changed] - 1
    # a receiver's owner is a donor that claimed itself
    recv = changed[owners != changed]
    assert np.all(claim[owners[owners != changed]] == owners[owners != changed] + 1)
    # receivers were light (s, or S for merges) and each took mass from one donor only: the
    # received mass is the donor's share, dm = give / n_partners, identical within a group
    for d in np.unique(owners[owners != changed])[:200]:
        group = recv[owners[owners != changed] == d]
        dm = m_after[group] - m_before[group]
        assert np.allclose(dm, dm[0], rtol=1e-4)
        assert np.all(np.isin(cls[group], [ops.CLASS_S, ops.CLASS_s]))


@pytest.mark.parametrize("dim", [2, 3])
def test_merge_bids_follow_the_smallest_donor_index(dim):
    """The merge partners do not depend on the order in which threads run (session 20; the
    compare-and-swap claims before it did, on a GPU): the merging donors are the eligible ones
    with no eligible donor of smaller priority (operations.donor_priority) among their
    candidates (merge_select_kernel), each particle's bid word is the smallest priority among the
    donors that bid for it
    (merge_bid_kernel), both computed here in numpy from the same lists, and
    merge_redistribute_kernel gives each donor exactly the listed particles whose bid it holds."""
    ad, solver, st = _setup(dim, 30 if dim == 2 else 10, seed=4)
    n = st.n
    ap = ad.params
    ad.counters.zero_()
    ad.children_total.zero_()
    wp.launch(ops.classify_kernel, dim=n, inputs=[st.m, st.phi, st.beta, ap, st.count], outputs=[st.m_opt, st.cls, st.split_wait, st.n_split, st.claim, st.keep, ad.children_total], device=DEVICE)
    nl = solver.nl
    # launched over the capacity, as the stage's graph launches them, bounded by the listed count
    listed = wp.array([n], dtype=wp.int32, device=DEVICE)
    st.grow(n + 64)  # free slots past n, which the bound must leave alone
    cap = st.capacity
    wp.launch(
        ops.merge_select_kernel,
        dim=cap,
        inputs=[nl.start, nl.end, nl.index, listed, ap, 0, st.cls, st.split_wait, st.beta, st.x, st.h, st.claim],
        outputs=[st.bid, st.donor],
        device=DEVICE,
    )
    wp.launch(
        ops.merge_bid_kernel,
        dim=cap,
        inputs=[nl.start, nl.end, nl.index, listed, ap, 0, st.cls, st.beta, st.x, st.h, st.claim, st.donor],
        outputs=[st.bid],
        device=DEVICE,
    )
    bid = st.numpy("bid").astype(np.int64)
    cls, age, beta, claim = st.numpy("cls"), st.numpy("split_wait"), st.numpy("beta"), st.numpy("claim")
    x, h = st.numpy("x").astype(np.float64), st.numpy("h").astype(np.float64)
    start, end, index = nl.start.numpy(), nl.end.numpy(), nl.index.numpy()
    from warp_asph.neighbors import LIST_SLICE

    ref = np.full(n, 2**31 - 1, dtype=np.int64)
    eligible = (cls == ops.CLASS_S) & (age >= ap.split_delay) & (beta <= 0) & (claim == 0)
    donors = np.nonzero(eligible)[0]

    def candidates(i):
        out = []
        for k in range(start[i], end[i], LIST_SLICE):
            j = index[k]
            if j != i and cls[j] in (ops.CLASS_S, ops.CLASS_s) and beta[j] <= 0 and claim[j] == 0:
                if np.linalg.norm(x[i] - x[j]) < ap.partner_radius * 0.5 * (h[i] + h[j]) * (1 - 1e-6):
                    out.append(j)
        return out

    # the merging donors: no eligible donor of smaller priority among the candidates
    prio = (np.arange(n, dtype=np.int64) * (48271**3 % (2**31 - 1))) % (2**31 - 1)
    active = [i for i in donors if not any(eligible[j] and prio[j] < prio[i] for j in candidates(i))]
    for i in active:
        ref[i] = prio[i]
    for i in active:
        for j in candidates(i)[: min(ap.max_partners, 8)]:
            ref[j] = min(ref[j], prio[i])
    assert len(donors) > 20 and len(active) > 5
    # (the lists need not be symmetric, so a donor of the independent set can still be bid for
    # by one of smaller priority that lists it: it then receives instead of giving)
    assert np.array_equal(bid, ref)
    m0 = st.numpy("m").astype(np.float64)
    st.deleted.zero_()
    wp.launch(
        ops.merge_redistribute_kernel,
        dim=cap,
        inputs=[nl.start, nl.end, nl.index, listed, ap, 0, st.m_opt, st.donor, st.bid, st.rho],
        outputs=[st.x, st.v, st.m, st.h, st.rho_o, st.v_o, st.beta, st.claim, st.deleted, ad.counters],
        device=DEVICE,
    )
    deleted = np.nonzero(st.numpy("deleted"))[0]
    claim = st.numpy("claim")
    m1 = st.numpy("m").astype(np.float64)
    partnered = {i for i in active if bid[i] == prio[i] and np.any((bid == prio[i]) & (np.arange(n) != i))}
    assert set(deleted.tolist()) == partnered and len(partnered) >= 3  # one round of the three
    for i in partnered:
        group = np.nonzero((bid == prio[i]) & (np.arange(n) != i))[0]
        assert np.all(claim[group] == i + 1) and claim[i] == i + 1
        assert m1[group].sum() == pytest.approx(m0[group].sum() + m0[i], rel=1e-5)


def test_split_slots_follow_the_particle_order():
    """Children take slots and ids in the order of their parents (the exclusive scan of the
    children asked for), not in the order threads run: parent i's children sit at slots
    n + offset_i ... and carry ids next_id + offset_i ..., and the count and next_id move past
    the last of them (Adaptivity.classify_and_split, the stage up to the merges)."""
    ad, solver, st = _setup(2, 30, seed=6)
    n = st.n
    next0 = int(st.next_id.numpy()[0])
    x0, h0 = st.numpy("x").copy(), st.numpy("h").copy()
    ad.classify_and_split(st)
    total = int(ad.children_total.numpy()[0])
    assert total > 20 and int(ad.counters.numpy()[3]) == 0  # none refused: every child is checked
    ns, off = st.n_split.numpy()[:n], st.scan.numpy()[:n]
    ids, x = st.id.numpy(), st.x.numpy()
    parents = np.nonzero(ns >= 2)[0]
    assert int(st.count.numpy()[0]) == n + total and int(st.next_id.numpy()[0]) == next0 + total
    for i in parents:
        kids = n + off[i] + np.arange(ns[i] - 1)
        assert np.array_equal(ids[kids], next0 + off[i] + np.arange(ns[i] - 1))
        # they are the parent's children: the pattern lies within its support radius
        assert np.all(np.linalg.norm(x[kids] - x0[i], axis=1) < h0[i])
    assert np.array_equal(np.sort(off[parents] + ns[parents] - 1), np.cumsum(ns[parents] - 1))


def test_blending_schedule():
    """SPEC 4: beta 0.5 after a split, 0.2 after a merge, minus 0.1 per step; no distribution while > 0."""
    ad, solver, st = _setup(2, 30, seed=5)
    seen = set()
    for _ in range(4):  # a particle splits after 3 steps in class L (SPEC 8)
        ad.distribute(solver, st)
        vals = {round(float(b), 5) for b in np.unique(st.numpy("beta"))}
        assert vals <= {0.0, 0.2, 0.5}, vals
        seen |= vals
    assert {0.2, 0.5} <= seen
    # advance the integrator's decay: beta drops by 0.1 per integration step
    dt = wp.array([0.0], dtype=float, device=DEVICE)
    st.v_adv.assign(st.v.numpy())
    st.a_p.zero_()
    b0 = st.numpy("beta").copy()
    m0 = st.numpy("m").copy()
    for k in range(1, 6):
        wp.launch(iisph.integrate_kernel, dim=st.n, inputs=[st.v_adv, st.a_p, dt, st.v_o, st.count], outputs=[st.beta, st.x, st.v, st.x_old], device=DEVICE)
        assert np.allclose(st.numpy("beta"), np.maximum(b0 - 0.1 * k, 0), atol=1e-6)
        assert np.array_equal(st.numpy("m"), m0)  # blending moves no mass
    # particles still blending take no part in the distribution: one pass after the split/merge
    st2_beta = st.numpy("beta")
    assert np.all(st2_beta == 0)


def test_blending_particles_are_excluded():
    ad, solver, st = _setup(2, 30, seed=7)
    ad.distribute(solver, st)
    blending = st.numpy("beta") > 0
    ids_blend = st.numpy("id")[blending]
    m_blend = st.numpy("m")[blending].copy()
    ad.distribute(solver, st)
    ids = st.numpy("id")
    m = st.numpy("m")
    pos = {int(i): k for k, i in enumerate(ids)}
    for i, mb in zip(ids_blend, m_blend):
        assert int(i) in pos, "a blending particle was merged away"
        assert m[pos[int(i)]] == pytest.approx(mb, rel=1e-6), "a blending particle exchanged mass"


def test_compaction_moves_every_persistent_field():
    """Compaction (permute with fewer survivors) moves every persistent field, in place (captured
    graphs point at the arrays: Solver.solve_graph), and zeroes the vacated slots (a split's
    children start from zero in the fields it does not set)."""
    st = ParticleArrays(12, DEVICE)
    n = 10
    rng = np.random.default_rng(0)
    data = {"x": rng.normal(size=(n, 3)), "v": rng.normal(size=(n, 3)), "m": rng.uniform(1, 2, n), "id": np.arange(n) + 100}
    for f in FIELDS:
        if f.persistent and f.name not in data:
            shape = (n, 3) if f.dtype is wp.vec3 else (n,)
            data[f.name] = rng.integers(0, 1000, size=shape) if f.dtype is wp.int32 else rng.normal(size=shape)
    st.set_from_numpy(data)
    before = {k: v.copy() for k, v in st.state_dict().items()}  # (on the CPU .numpy() is a view)
    ptrs = {f.name: getattr(st, f.name).ptr for f in FIELDS if f.persistent}
    keep = np.array([0, 2, 3, 7, 9], dtype=np.int32)
    st.permute(wp.array(keep, dtype=wp.int32, device=DEVICE), len(keep))
    after = st.state_dict()
    assert st.n == 5 and int(st.count.numpy()[0]) == 5
    for f in FIELDS:
        if f.persistent:
            assert np.array_equal(after[f.name], before[f.name][keep]), f.name
            assert getattr(st, f.name).ptr == ptrs[f.name], f.name
            assert not np.any(getattr(st, f.name).numpy()[5:]), f.name


def test_reordering_moves_every_persistent_field_and_keeps_the_buffers():
    """permute with all n particles (the spatial reordering, Solver.reorder_particles) gathers the persistent fields in groups of one
    dtype per launch (particles.GATHER_WIDTH): every field must move, none twice, and each array
    must keep its memory (captured graphs point at it)."""
    n = 13
    st = ParticleArrays(n + 3, DEVICE)
    rng = np.random.default_rng(1)
    data = {"id": np.arange(n) + 100}
    for f in FIELDS:
        if f.persistent and f.name not in data:
            shape = (n, 3) if f.dtype is wp.vec3 else (n,)
            data[f.name] = rng.integers(0, 1000, size=shape) if f.dtype is wp.int32 else rng.normal(size=shape)
    st.set_from_numpy(data)
    before = {k: v.copy() for k, v in st.state_dict().items()}  # (on the CPU .numpy() is a view)
    ptrs = {f.name: getattr(st, f.name).ptr for f in FIELDS if f.persistent}
    perm = rng.permutation(n).astype(np.int32)
    st.permute(wp.array(perm, dtype=wp.int32, device=DEVICE))
    after = st.state_dict()
    for f in FIELDS:
        if f.persistent:
            assert np.array_equal(after[f.name], before[f.name][perm]), f.name
            assert getattr(st, f.name).ptr == ptrs[f.name], f.name


def test_split_and_merge_wait_for_a_persistent_class():
    """SPEC 8: a particle must be L (or S) for several consecutive steps before it splits (merges)."""
    ad, solver, st = _setup(2, 30, seed=9, delay=3)
    c1 = ad.distribute(solver, st)
    c2 = ad.distribute(solver, st)
    assert c1.splits == c1.merges == c2.splits == c2.merges == 0
    c3 = ad.distribute(solver, st)
    assert c3.splits > 0 and c3.merges > 0


@pytest.mark.parametrize("offset", [0.95, 0.0])
def test_operations_leave_every_density_unchanged_with_the_offset(offset):
    """[adaptivity] density_offset (controller.Adaptivity._bias): a split, merge or redistribution
    changes no particle's solver density (the kernel sum minus the offset), mass and momentum
    stay; with the offset off the same operations do move the densities (the jumps it hides)."""
    # ratio 3: at 10 and 100 this stress setup's largest particles (h ~ 1.4 in a unit box) need more
    # neighbour entries than the lists may hold (neighbors.MAX_PAIR_FACTOR), and they are cut
    ad, solver, st = _setup(2, 30, seed=3, ratio=3.0)
    ad.params.beta_split = 0.0  # no SPEC 4 blending: the density is the offset-corrected kernel sum
    ad.params.beta_merge = 0.0
    ad.bias_decay = offset if offset > 0.0 else None
    ad.bias_max = 10.0  # no clamp: this stress test's random masses (0.2-3 m_opt) make jumps of 30 % and more
    solver.nl.overflow.zero_()
    solver.neighbours(st)
    solver.density(st)
    assert int(solver.nl.overflow.numpy()[0]) == 0
    before = dict(zip(st.numpy("id").tolist(), st.numpy("rho").astype(np.float64)))
    M0, P0, _ = _totals(st)
    c = ad.distribute(solver, st)
    assert c.splits + c.merges + c.redistributions > 50
    solver.density(st)
    ids = st.numpy("id")
    rho = st.numpy("rho").astype(np.float64)
    free = np.array([i in before for i in ids.tolist()])  # the survivors (split parents are child 0)
    ref = np.array([before[i] for i in ids[free].tolist()])
    jump = np.abs(rho[free] - ref) / 1000.0
    if offset > 0.0:
        assert jump.max() < 1e-4
    else:
        assert jump.max() > 1e-2
    M1, P1, _ = _totals(st)
    assert M1 == pytest.approx(M0, rel=1e-6)
    assert np.allclose(P1, P0, atol=1e-5 * np.abs(P0).sum() + 1e-9)
