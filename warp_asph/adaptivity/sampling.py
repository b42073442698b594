"""Adaptive initial sampling: seed the fluid close to the optimal mass m_opt(phi) of SPEC (2).

A uniform seeding at the finest spacing would make an adaptive scene spend its
first second merging; ``seed_adaptive`` samples every region at (about) the
particle size that SPEC (2) asks for at its depth instead.  Numpy only
(setup code, run once), vectorised over cells and particles; loops run over
refinement levels, candidate sub-lattices and shapes only.  Deterministic.

Free-surface distance ``phi`` (``FluidGeometry.phi``)
    distance from x to the boundary of the union of fluid shapes, without the
    parts of that boundary that lie on a domain wall or on an obstacle (walls
    are not a free surface, SPEC 2).  Per shape:

    * block: min over its faces of the distance to the face.  A face on a
      domain wall (within 1e-9 of the domain extent) is dropped.  The part of a
      face that an obstacle or another fluid block covers from outside
      (coincident face, or a box reaching across the face) is no free surface
      either: for a point whose projection lies in such a covered rectangle C
      the distance to the face is sqrt(d_plane^2 + e^2), e = distance within
      the face plane to the nearest side of C that is interior to the face
      (infinite when C covers the face: the face is dropped).  Several
      covering rectangles take the max of their e: exact when they do not
      abut, a lower bound when they do.
    * sphere: r - |x - c| (a sphere touches a wall at a point at most).
    * union: max over shapes of the per-shape inside distance.  Exact for one
      shape; for overlapping spheres or a sphere overlapping a block it is a
      lower bound (the true distance to the union's boundary is larger where one
      shape's surface lies inside another), i.e. such regions are seeded finer
      than needed, never coarser.
    A point farther than any free surface (a block filling the domain) gets
    ``phi_far`` = the domain diagonal instead of infinity.

Target size
    m_opt(phi) = m_base (min(phi, phi_max) / phi_max (1 - alpha) + alpha),
    m_fine = rho_0 dx^d / S (the mass of seed_fluid, S = lattice_density_factor),
    m_base = ratio m_fine, alpha = 1 / ratio; a particle of mass m stands for
    the volume m S / rho_0, so the target spacing is
    s(phi) = dx (m_opt / m_fine)^(1/d) = dx (1 + (ratio - 1) min(phi, phi_max) / phi_max)^(1/d).

Sampling (cell refinement with look-ahead)
    1. Base cells of edge ~ dx_base = dx ratio^(1/d) over the fluid's bounding
       box; every block, obstacle and domain face is a grid plane (each interval
       between consecutive planes is cut into round(L / dx_base) equal cells),
       so a cell is either inside or outside every box and only spheres cut
       cells.  With box faces on dx_base multiples of domain_min (the usual
       scene) this is the grid anchored at domain_min.  Root cells group 2 base
       cells per axis (BASE_GROUP).
    2. Leaf: a cell holding a K_1 x ... x K_d sub-lattice (a particle at every
       sub-cell centre, mass rho_0 * sub-cell volume / S; only points inside the
       fluid and outside obstacles are kept, seed_fluid's rules).  Candidates:
       K_i in {k_i, k_i + 1} per axis, k_i = max(1, floor(edge_i / s(ref))),
       plus the isotropic k - 1 (ref = the cell centre, or the centroid of the
       fluid part of a cell a sphere cuts).  Mixed K (1 x 2, 2 x 3, ...) and
       the 2-base-cell roots make the available masses dense: no two steps more
       than a factor 1.5 apart between m_base / 2^d and m_base, and 2 below, so
       every m_opt has a candidate within sqrt(2) (a plain k^d sub-lattice in
       dx_base cells jumps from m_base to m_base / 4 or / 8).  Sub-cells more
       than 2:1 anisotropic cost ANISOTROPY_PENALTY per particle.
    3. Cost of a leaf = sum over its kept particles of
       (ln(m / m_opt))^2 + [m / m_opt outside (0.7, 1.4)]
       + |kept volume - fluid volume in the cell| / s(ref)^d
       (the last term, non-zero only in cells a sphere cuts, counts the
       target-size particles missing or in excess there; the fluid volume is
       probed on a small lattice).  The cheapest candidate is the cell's leaf.
    4. Split: halving any non-empty subset of the axes (2^d - 1 options: a cell
       at a flat surface splits across it only and keeps its tangential
       extent, so that thin surface layers can hold wide particles).  A cell
       whose leaf keeps every m / m_opt in [0.8, 1.25] stays a leaf; otherwise
       the option whose children's best leaves cost least is taken if that is
       below 0.95 x the cell's own cost.  A cell that still has particles
       outside the band looks two levels deep (children may split again along
       the same axes or along all), and as a last resort takes an optimistic
       estimate (children that can still split are not charged for their too
       heavy particles).  Children never get smaller than dx.
       Why not "split while s varies by > 25 % across the cell": where the
       sizing field is steeper than particles can follow (|ds/dphi| =
       dx (ratio - 1) / (d phi_max) at the surface, ~5 for the 2-D dam break at
       ratio 100, phi_max = 0.1) that rule refines down to dx although a
       particle of spacing dx at depth dx / 2 already wants m_opt ~ 6 m_fine;
       the cost comparison stops where children would be too light.

Consequence for steep sizing fields: m_opt is evaluated at the particle's
centre, and the surface particles sit half their own spacing deep, so the
surface layer gets the self-consistent size s_0 = s(s_0 / 2), not dx; for
the dam break above s_0 ~ 5 dx (m = m_base / 2, 50 m_fine, at depth 0.05).
adaptivity/surface.py uses another convention: phi = 0 at the *centres* of the
surface particles.  Under it these surface particles want m_fine and would be
split at once (class L).  The two must agree: either surface.py starts surface
particles at phi = r_i / 2 (the geometric distance, as here), or the sampler
must put a layer exactly dx thick at the surface, which dyadic cells of
2 dx_base (20 dx in the dam break) cannot do; an experiment with that
convention here gave only 16-21 % of the particles in the band for steep
fields (99 % for phi_max = 0.4).

Cost: about 0.2-0.5 ms per seeded particle where spheres cut cells (a 3-D
sphere seeded with 46 k particles instead of 0.9 M uniform: 10 s), far less
for boxes (3-D block, 11 k particles instead of 2 M: 0.7 s).

ratio == 1 returns ``seed_fluid(scene)`` itself (same particles, same order)
with the analytic phi filled in.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np

from ..kernels import ETA
from ..scene import shape_velocity

__all__ = ["seed_adaptive", "FluidGeometry", "optimal_mass", "target_spacing", "adaptive_masses"]

#: m / m_opt band counted as "bad" in the cost (the class boundaries 0.5 / 2 of SPEC 3 are far wider)
BAD_LO, BAD_HI = 0.7, 1.4
#: a leaf whose particles all lie in this band is accepted without look-ahead
GOOD_LO, GOOD_HI = 0.8, 1.25
#: split only if the children's summed cost is below this fraction of the leaf's cost
SPLIT_GAIN = 0.95
#: cost of one sub-cell volume of fluid left empty (or of excess volume) in a cell a sphere cuts
COVERAGE_WEIGHT = 1.0
#: largest allowed sub-cell aspect ratio (edge max / edge min) of a leaf's sub-lattice
MAX_ANISOTROPY = 2.0
#: cost per particle of a sub-lattice more anisotropic than that
ANISOTROPY_PENALTY = 4.0
#: probes per axis that measure the fluid volume of a 1/2^d sub-cell of a cell a sphere cuts (base cells: twice that)
PROBES = {2: 6, 3: 4}
#: root cells span this many base cells (edge dx_base) per axis: coarse roots add the mass steps
#: between m_base and m_base / 2^d (a 2 x 2 root holds 2 x 3 sub-cells of 2/3 m_base)
BASE_GROUP = 2
#: look two levels deep for cells with particles outside the band that one level does not improve
LOOKAHEAD_DEEP = True
#: at most this many sub-lattice points are generated at once (memory bound)
CHUNK_POINTS = 2_000_000


def optimal_mass(phi, m_base: float, alpha: float, phi_max: float):
    """SPEC (2): m_base (min(|phi|, phi_max) / phi_max (1 - alpha) + alpha)."""
    q = np.minimum(np.abs(np.asarray(phi, dtype=np.float64)), phi_max) / phi_max
    return m_base * (q * (1.0 - alpha) + alpha)


def target_spacing(phi, dx_fine: float, ratio: float, phi_max: float, dim: int):
    """Lattice spacing whose particle mass is m_opt(phi): dx (1 + (ratio - 1) min(|phi|, phi_max) / phi_max)^(1/d)."""
    q = np.minimum(np.abs(np.asarray(phi, dtype=np.float64)), phi_max) / phi_max
    return dx_fine * (1.0 + (ratio - 1.0) * q) ** (1.0 / dim)


def adaptive_masses(scene) -> tuple[float, float, float]:
    """(m_fine, m_base, alpha) of a scene: m_fine = rho_0 dx^d / S (seed_fluid's mass), m_base = ratio m_fine."""
    from ..simulation import lattice_density_factor

    dim = scene.simulation.dimension
    s = lattice_density_factor(dim, ETA[dim])
    m_fine = scene.fluid.rest_density * scene.fluid.spacing**dim / s
    ratio = float(scene.adaptivity.ratio)
    return m_fine, m_fine * ratio, 1.0 / ratio


# ---------------------------------------------------------------------------
# geometry
# ---------------------------------------------------------------------------


class FluidGeometry:
    """Inside tests (seed_fluid's rules), first-shape velocity and the analytic free-surface distance."""

    def __init__(self, scene):
        sim, fluid = scene.simulation, scene.fluid
        self.dim = d = sim.dimension
        self.dx = float(fluid.spacing)
        self.dom_lo = np.array(sim.domain_min, dtype=np.float64)
        self.dom_hi = np.array(sim.domain_max, dtype=np.float64)
        self.tol = 1e-9 * float(np.max(self.dom_hi - self.dom_lo))
        self.phi_far = float(np.linalg.norm(self.dom_hi - self.dom_lo))
        self.blocks = [(np.array(b.min, float), np.array(b.max, float), b) for b in fluid.blocks]
        self.spheres = [(np.array(s.center, float), float(s.radius), s) for s in fluid.spheres]
        self.obstacles = [(np.array(o.min, float), np.array(o.max, float)) for o in scene.obstacles]
        # per block: list of faces (axis, side, plane, covers); covers = list of (clo, chi, lo_interior, hi_interior)
        # over the other axes; a face that is dropped entirely is left out
        self.block_faces = [self._faces(i) for i in range(len(self.blocks))]

    def _faces(self, i):
        d, tol = self.dim, self.tol
        lo, hi, _ = self.blocks[i]
        others = [(o_lo, o_hi) for o_lo, o_hi in self.obstacles]
        others += [(b_lo, b_hi) for j, (b_lo, b_hi, _) in enumerate(self.blocks) if j != i]
        faces = []
        for k in range(d):
            rest = [a for a in range(d) if a != k]
            for side in (0, 1):
                c = lo[k] if side == 0 else hi[k]
                wall = self.dom_lo[k] if side == 0 else self.dom_hi[k]
                if abs(c - wall) <= tol:
                    continue  # on a domain wall
                covers, dropped = [], False
                for b_lo, b_hi in others:
                    if side == 1:
                        reaches = b_lo[k] <= c + tol and b_hi[k] > c + tol
                    else:
                        reaches = b_hi[k] >= c - tol and b_lo[k] < c - tol
                    if not reaches:
                        continue
                    clo = np.array([max(lo[a], b_lo[a]) for a in rest])
                    chi = np.array([min(hi[a], b_hi[a]) for a in rest])
                    if np.any(chi - clo <= tol):
                        continue  # touches along an edge at most
                    lo_int = np.array([clo[n] > lo[a] + tol for n, a in enumerate(rest)])
                    hi_int = np.array([chi[n] < hi[a] - tol for n, a in enumerate(rest)])
                    if not lo_int.any() and not hi_int.any():
                        dropped = True  # the whole face is covered
                        break
                    covers.append((clo, chi, lo_int, hi_int))
                if not dropped:
                    faces.append((k, side, c, rest, covers))
        return faces

    # -- membership ---------------------------------------------------------
    def in_block(self, x, i):
        lo, hi, _ = self.blocks[i]
        e = 1e-9 * self.dx
        return np.all((x >= lo - e) & (x <= hi + e), axis=1)

    def in_sphere(self, x, i):
        c, r, _ = self.spheres[i]
        return np.sum((x - c) ** 2, axis=1) <= r * r * (1 + 1e-9)

    def inside(self, x):
        """seed_fluid's keep rule: in some fluid shape, strictly inside the domain, not strictly inside an obstacle."""
        ins = np.zeros(len(x), dtype=bool)
        for i in range(len(self.blocks)):
            ins |= self.in_block(x, i)
        for i in range(len(self.spheres)):
            ins |= self.in_sphere(x, i)
        ins &= np.all((x > self.dom_lo) & (x < self.dom_hi), axis=1)
        for o_lo, o_hi in self.obstacles:
            ins &= ~np.all((x > o_lo) & (x < o_hi), axis=1)
        return ins

    def velocity(self, x):
        """Velocity of the first shape (blocks, then spheres, in file order) that contains x."""
        v = np.zeros_like(x)
        done = np.zeros(len(x), dtype=bool)
        tests = [(self.in_block, i, b[2]) for i, b in enumerate(self.blocks)]
        tests += [(self.in_sphere, i, s[2]) for i, s in enumerate(self.spheres)]
        for fn, i, shape in tests:
            m = fn(x, i) & ~done
            v[m] = shape_velocity(shape, x[m])
            done |= m
        return v

    # -- free-surface distance --------------------------------------------
    def _block_distance(self, x, i):
        ins = self.in_block(x, i)
        dist = np.full(len(x), np.inf)
        for k, side, c, rest, covers in self.block_faces[i]:
            plane = (x[:, k] - c) if side == 0 else (c - x[:, k])
            e = np.zeros(len(x))
            for clo, chi, lo_int, hi_int in covers:
                y = x[:, rest]
                inc = np.all((y >= clo - self.tol) & (y <= chi + self.tol), axis=1)
                ex = np.full(len(x), np.inf)
                for n in range(len(rest)):
                    if lo_int[n]:
                        ex = np.minimum(ex, y[:, n] - clo[n])
                    if hi_int[n]:
                        ex = np.minimum(ex, chi[n] - y[:, n])
                e = np.maximum(e, np.where(inc, np.maximum(ex, 0.0), 0.0))
            dist = np.minimum(dist, np.sqrt(plane**2 + e**2))
        return np.where(ins, dist, -np.inf)

    def phi(self, x):
        """Analytic free-surface distance (>= 0 inside the fluid; <= 0 or -inf outside), capped at phi_far."""
        x = np.asarray(x, dtype=np.float64)
        out = np.full(len(x), -np.inf)
        for i in range(len(self.blocks)):
            out = np.maximum(out, self._block_distance(x, i))
        for c, r, _ in self.spheres:
            out = np.maximum(out, r - np.sqrt(np.sum((x - c) ** 2, axis=1)))
        return np.minimum(out, self.phi_far)

    def sphere_cut(self, lo, ext):
        """Cells (lo, ext) that some sphere's surface may cross."""
        cut = np.zeros(len(lo), dtype=bool)
        for c, r, _ in self.spheres:
            near = np.maximum(np.maximum(lo - c, 0.0), c - (lo + ext))  # per-axis gap to the sphere centre
            dmin = np.sqrt(np.sum(near**2, axis=1))
            far = np.maximum(np.abs(lo - c), np.abs(lo + ext - c))
            dmax = np.sqrt(np.sum(far**2, axis=1))
            cut |= (dmin < r) & (dmax > r)
        return cut

    def bounding_box(self):
        los = [b[0] for b in self.blocks] + [s[0] - s[1] for s in self.spheres]
        his = [b[1] for b in self.blocks] + [s[0] + s[1] for s in self.spheres]
        lo = np.maximum(np.min(los, axis=0), self.dom_lo)
        hi = np.minimum(np.max(his, axis=0), self.dom_hi)
        return lo, hi


# ---------------------------------------------------------------------------
# cells and sub-lattices
# ---------------------------------------------------------------------------


@functools.lru_cache(maxsize=4096)
def _unit_grid(K: tuple) -> np.ndarray:
    """Sub-cell centres of a K_1 x ... x K_d lattice in index units ((i + 0.5) per axis)."""
    return np.stack([q.ravel() for q in np.meshgrid(*[np.arange(k) + 0.5 for k in K], indexing="ij")], axis=1)


def _sublattice(lo, ext, K, cells=None):
    """Sub-cell centres of cells (lo, ext) with K (n, d) points per axis: (cell index, points).

    Cells are grouped by K (few distinct values) and each group is broadcast;
    the points come grouped by K, in cell order within a group.
    """
    if cells is None:
        cells = np.arange(len(lo))
    d = lo.shape[1]
    if len(cells) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros((0, d))
    Kc = K[cells]
    base = int(Kc.max()) + 1
    key = np.zeros(len(Kc), dtype=np.int64)
    for a in range(d):
        key = key * base + Kc[:, a]
    order = np.argsort(key, kind="stable")
    skey = key[order]
    starts = np.nonzero(np.concatenate([[True], skey[1:] != skey[:-1]]))[0]
    ends = np.concatenate([starts[1:], [len(skey)]])
    owners, points = [], []
    for a0, a1 in zip(starts, ends):
        sel = cells[order[a0:a1]]
        grid = _unit_grid(tuple(int(k) for k in Kc[order[a0]]))
        step = ext[sel] / Kc[order[a0]]
        points.append((lo[sel][:, None, :] + grid[None] * step[:, None, :]).reshape(-1, d))
        owners.append(np.repeat(sel, len(grid)))
    return np.concatenate(owners), np.concatenate(points)


def _chunks(cnt, limit=CHUNK_POINTS):
    """Split cell indices 0..n-1 into consecutive runs of at most ~limit points."""
    n = len(cnt)
    if n == 0:
        return []
    cum = np.cumsum(cnt)
    cuts = np.searchsorted(cum, np.arange(limit, cum[-1], limit), side="left")
    bounds = np.unique(np.concatenate([[0], cuts + 1, [n]]))
    bounds = bounds[bounds <= n]
    return [np.arange(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


class _Sampler:
    def __init__(self, scene, phi_max):
        from ..simulation import lattice_density_factor

        self.geo = FluidGeometry(scene)
        self.dim = d = scene.simulation.dimension
        self.dx = float(scene.fluid.spacing)
        self.rho0 = float(scene.fluid.rest_density)
        self.ratio = float(scene.adaptivity.ratio)
        self.phi_max = float(phi_max)
        self.S = lattice_density_factor(d, ETA[d])
        self.m_fine = self.rho0 * self.dx**d / self.S
        self.m_base = self.m_fine * self.ratio
        self.alpha = 1.0 / self.ratio
        self.dx_base = self.dx * self.ratio ** (1.0 / d)

    # -- sizing field ------------------------------------------------------
    def m_opt(self, phi):
        return optimal_mass(np.maximum(phi, 0.0), self.m_base, self.alpha, self.phi_max)

    def spacing(self, phi):
        return target_spacing(np.maximum(phi, 0.0), self.dx, self.ratio, self.phi_max, self.dim)

    # -- base grid ---------------------------------------------------------
    def base_cells(self):
        g, d = self.geo, self.dim
        lo, hi = g.bounding_box()
        merge = 0.1 * self.dx
        axes = []
        for k in range(d):
            planes = [lo[k], hi[k]]
            planes += [v for b in g.blocks for v in (b[0][k], b[1][k])]
            planes += [v for o in g.obstacles for v in (o[0][k], o[1][k])]
            planes = sorted(p for p in planes if lo[k] - g.tol <= p <= hi[k] + g.tol)
            kept = [lo[k]]
            for p in planes:
                if p - kept[-1] > merge:
                    kept.append(p)
            if len(kept) > 1 and hi[k] - kept[-1] <= merge:
                kept[-1] = hi[k]  # the last plane sits on the bounding box
            elif kept[-1] != hi[k]:
                kept.append(hi[k])
            # each interval between planes: round(L / dx_base) base cells, grouped BASE_GROUP at a time
            # into root cells (the last root of an interval may hold fewer base cells)
            lines = [kept[0]]
            for a, b in zip(kept[:-1], kept[1:]):
                n = max(1, int(round((b - a) / self.dx_base)))
                j = np.append(np.arange(BASE_GROUP, n, BASE_GROUP), n)
                lines += list(a + (b - a) * j / n)
            lines = np.array(lines)
            axes.append(lines)
        grids = np.meshgrid(*[np.arange(len(a) - 1) for a in axes], indexing="ij")
        idx = np.stack([q.ravel() for q in grids], axis=1)
        clo = np.stack([axes[k][idx[:, k]] for k in range(d)], axis=1)
        chi = np.stack([axes[k][idx[:, k] + 1] for k in range(d)], axis=1)
        ext = chi - clo
        c = clo + 0.5 * ext
        # drop cells outside the fluid: boxes are grid-aligned (centre test), spheres by overlap
        keep = np.zeros(len(c), dtype=bool)
        for i in range(len(g.blocks)):
            keep |= g.in_block(c, i)
        for sc, r, _ in g.spheres:
            near = np.maximum(np.maximum(clo - sc, 0.0), sc - chi)
            keep |= np.sum(near**2, axis=1) < r * r
        for o_lo, o_hi in g.obstacles:
            keep &= ~np.all((c > o_lo) & (c < o_hi), axis=1)
        return clo[keep], ext[keep]

    # -- fluid volume of cut cells -------------------------------------------
    def fluid_volume(self, lo, ext, P):
        """Fluid volume of each cell and a point to size it by: the centre, or in a cell a sphere cuts,
        the centroid of its fluid part (probed on a P^d lattice)."""
        ref = lo + 0.5 * ext
        # a cell no sphere surface crosses is all fluid or all not (box faces are grid planes)
        vol = np.prod(ext, axis=1) * self.geo.inside(ref)
        cut = np.nonzero(self.geo.sphere_cut(lo, ext))[0]
        if len(cut):
            K = np.full((len(lo), self.dim), P)
            for part in _chunks(np.full(len(cut), P**self.dim)):
                cells = cut[part]
                owner, pts = _sublattice(lo, ext, K, cells)
                ins = self.geo.inside(pts)
                nin = np.bincount(owner, weights=ins, minlength=len(lo))[cells]
                vol[cells] = np.prod(ext[cells], axis=1) * nin / P**self.dim
                for a in range(self.dim):
                    sa = np.bincount(owner, weights=ins * pts[:, a], minlength=len(lo))[cells]
                    ref[cells, a] = np.where(nin > 0, sa / np.maximum(nin, 1), ref[cells, a])
        return vol, ref

    # -- candidate evaluation --------------------------------------------------
    def evaluate(self, lo, ext, K, vfluid, vtarget):
        """Per cell: cost, number of kept points, max |ln(m / m_opt)| over kept points, and the part of
        the cost that comes from too heavy particles (m > m_opt: refining the cell can remove it)."""
        n = len(lo)
        cost = np.zeros(n)
        heavy = np.zeros(n)
        kept = np.zeros(n)
        dev = np.zeros(n)
        cnt = np.prod(K, axis=1)
        vsub = np.prod(ext, axis=1) / cnt
        for part in _chunks(cnt):
            owner, pts = _sublattice(lo, ext, K, part)
            ins = self.geo.inside(pts)
            owner, pts = owner[ins], pts[ins]
            r = self.rho0 * vsub[owner] / self.S / self.m_opt(self.geo.phi(pts))
            lr = np.log(r)
            pen = lr**2 + ((r < BAD_LO) | (r > BAD_HI))
            cost += np.bincount(owner, weights=pen, minlength=n)
            heavy += np.bincount(owner, weights=pen * (r > 1.0), minlength=n)
            kept += np.bincount(owner, minlength=n)
            np.maximum.at(dev, owner, np.abs(lr))
        cost += COVERAGE_WEIGHT * np.abs(kept * vsub - vfluid) / vtarget
        return cost, kept, dev, heavy

    def best_leaf(self, lo, ext, vol_ref=None):
        """Cheapest sub-lattice per cell: (K, cost, kept, dev, heavy) (see evaluate).

        Candidates whose sub-cells are more than MAX_ANISOTROPY : 1 anisotropic pay
        ANISOTROPY_PENALTY per particle (so a split into cells too thin for their
        target spacing is not taken).
        """
        n, d = lo.shape
        vfluid, ref = self.fluid_volume(lo, ext, 2 * PROBES[d]) if vol_ref is None else vol_ref
        s_c = self.spacing(self.geo.phi(ref))
        vtarget = s_c**d
        f = np.maximum(1, np.floor(ext / s_c[:, None] + 1e-9)).astype(np.int64)
        cands = [f + np.array(bits, dtype=np.int64) for bits in itertools.product((0, 1), repeat=d)]
        cands.append(np.maximum(f - 1, 1))
        best_K = cands[0].copy()
        best_cost = np.full(n, np.inf)
        best_kept = np.zeros(n)
        best_dev = np.zeros(n)
        best_heavy = np.zeros(n)
        for K in cands:
            cost, kept, dev, heavy = self.evaluate(lo, ext, K, vfluid, vtarget)
            sub = ext / K
            too_aniso = np.max(sub, axis=1) > MAX_ANISOTROPY * (1 + 1e-9) * np.min(sub, axis=1)
            cost = cost + ANISOTROPY_PENALTY * kept * too_aniso
            better = cost < best_cost - 1e-12
            best_K[better] = K[better]
            best_cost[better], best_kept[better] = cost[better], kept[better]
            best_dev[better], best_heavy[better] = dev[better], heavy[better]
        return best_K, best_cost, best_kept, best_dev, best_heavy

    # -- refinement ------------------------------------------------------------
    def _good(self, cost, kept, dev):
        """Leaves accepted without look-ahead: every m / m_opt in [GOOD_LO, GOOD_HI], little volume error."""
        lg = math.log(GOOD_HI)
        return (dev <= lg) & (dev <= -math.log(GOOD_LO)) & (cost <= kept * lg**2 + 0.5)

    def _splittable(self, ext):
        return ext / 2 >= self.dx * (1 - 1e-6)

    def _split(self, lo, ext, depth, subsets=None):
        """Best way to split each cell (halving a non-empty subset of its axes).

        Returns (cost, option, options): cost = summed cost of the children of the
        best option (inf where no option applies); each child costs its best leaf,
        or with depth 2 the cheaper of that and its own best split along the same
        axes or along all of them.  options[o] =
        (parent, c_lo, c_ext, K, cost, kept, dev, heavy) of option o's children
        (best-leaf data).
        """
        n, d = lo.shape
        splittable = self._splittable(ext)
        # fluid volume and centroid of the 2^d quarter cells, probed once; every option's children
        # are unions of them
        quarters = self.quarters
        nq = len(quarters)
        q_lo = (lo[:, None, :] + quarters[None] * ext[:, None, :] / 2).reshape(-1, d)
        q_vol, q_ref = self.fluid_volume(q_lo, np.repeat(ext / 2, nq, axis=0), PROBES[d])
        q_vol, q_mom = q_vol.reshape(-1, nq), (q_ref * q_vol[:, None]).reshape(-1, nq, d)
        best = np.full(n, np.inf)
        opt = np.full(n, -1)
        hope = np.full(n, np.inf)
        hope_opt = np.full(n, -1)
        options = []
        for o, sub in enumerate(self.subsets if subsets is None else subsets):
            ok = np.all(splittable[:, sub], axis=1)
            kids = [bits for bits in itertools.product((0, 1), repeat=d) if not np.any(np.array(bits)[~sub])]
            offs = np.array(kids, dtype=np.float64)
            nc = len(offs)
            half = np.where(sub, 0.5, 1.0)
            c_ext = np.repeat(ext[ok] * half, nc, axis=0)
            c_lo = (lo[ok][:, None, :] + offs[None] * (ext[ok] * half)[:, None, :]).reshape(-1, d)
            parent = np.repeat(np.nonzero(ok)[0], nc)
            member = np.array([[np.all(quarters[q][sub] == np.array(b)[sub]) for q in range(nq)] for b in kids], dtype=np.float64)
            c_vol = (q_vol[ok] @ member.T).reshape(-1)
            c_mom = np.einsum("nqa,cq->nca", q_mom[ok], member).reshape(-1, d)
            c_ref = np.where(c_vol[:, None] > 0, c_mom / np.maximum(c_vol, 1e-300)[:, None], c_lo + 0.5 * c_ext)
            res = self.best_leaf(c_lo, c_ext, (c_vol, c_ref))
            ccost = res[1]
            if depth > 1:
                deeper = ~self._good(res[1], res[2], res[3]) & np.any(self._splittable(c_ext), axis=1)
                if deeper.any():
                    ccost = ccost.copy()
                    # the children split again along the same axes, or along all
                    inner = [sub] if sub.all() else [sub, self.subsets[-1]]
                    ccost[deeper] = np.minimum(ccost[deeper], self._split(c_lo[deeper], c_ext[deeper], depth - 1, inner)[0])
            sc = np.full(n, np.inf)
            sc[ok] = np.bincount(parent, weights=ccost, minlength=n)[ok]
            better = sc < best - 1e-12
            best[better] = sc[better]
            opt[better] = o
            # optimistic: a child that can still split may shed the cost of its too heavy particles
            hc = np.full(n, np.inf)
            c_can = np.any(self._splittable(c_ext), axis=1)
            hc[ok] = np.bincount(parent, weights=np.minimum(ccost, res[1] - res[4] * c_can), minlength=n)[ok]
            better = hc < hope - 1e-12
            hope[better] = hc[better]
            hope_opt[better] = o
            options.append((parent, c_lo, c_ext) + res)
        return best, opt, hope, hope_opt, options

    def leaves(self):
        """Refine the root cells; return the leaves (lo, ext, K).

        Level by level: a cell that is not good splits by the option whose
        children cost least, if that is below SPLIT_GAIN x its leaf cost; a cell
        with particles outside the band that no split improves gets a second
        look two levels deep (LOOKAHEAD_DEEP).
        """
        d = self.dim
        self.subsets = [np.array(bits, dtype=bool) for bits in itertools.product((0, 1), repeat=d) if any(bits)]
        self.quarters = np.array(list(itertools.product((0, 1), repeat=d)), dtype=np.float64)
        lo, ext = self.base_cells()
        K, cost, kept, dev, _ = self.best_leaf(lo, ext)
        out = [[], [], []]
        bad_dev = min(math.log(BAD_HI), -math.log(BAD_LO))
        while len(lo):
            final = self._good(cost, kept, dev) | ~np.any(self._splittable(ext), axis=1)
            for lst, arr in zip(out, (lo, ext, K)):
                lst.append(arr[final])
            cand = np.nonzero(~final)[0]
            if len(cand) == 0:
                break
            best, opt, hope, hope_opt, options = self._split(lo[cand], ext[cand], 1)
            do = best < SPLIT_GAIN * cost[cand]
            groups = [(cand, do, opt, options)]
            stuck = np.nonzero(~do & (dev[cand] > bad_dev))[0]
            if LOOKAHEAD_DEEP and len(stuck):
                best2, opt2, hope2, hope_opt2, options2 = self._split(lo[cand[stuck]], ext[cand[stuck]], 2)
                do2 = best2 < SPLIT_GAIN * cost[cand[stuck]]
                # last resort: the optimistic estimate (too heavy children refine further)
                h2 = ~do2 & (hope2 < SPLIT_GAIN * cost[cand[stuck]])
                opt2[h2] = hope_opt2[h2]
                do2 |= h2
                do[stuck] = do2
                groups[0] = (cand, do & ~np.isin(np.arange(len(cand)), stuck), opt, options)
                groups.append((cand[stuck], do2, opt2, options2))
            stay = cand[~do]
            for lst, arr in zip(out, (lo, ext, K)):
                lst.append(arr[stay])
            nxt = [[] for _ in range(6)]
            for _, gdo, gopt, goptions in groups:
                for o, (parent, c_lo, c_ext, cK, ccost, ckept, cdev, _) in enumerate(goptions):
                    sel = gdo[parent] & (gopt[parent] == o)
                    for lst, arr in zip(nxt, (c_lo, c_ext, cK, ccost, ckept, cdev)):
                        lst.append(arr[sel])
            lo, ext, K, cost, kept, dev = (np.concatenate(v) for v in nxt)
        return tuple(np.concatenate(v) for v in out)

    def particles(self):
        """Positions (n, d) and masses of the particles of all leaves."""
        lo, ext, K = self.leaves()
        vsub = np.prod(ext, axis=1) / np.prod(K, axis=1)
        xs, ms = [], []
        for part in _chunks(np.prod(K, axis=1)):
            owner, pts = _sublattice(lo, ext, K, part)
            ins = self.geo.inside(pts)
            owner, pts = owner[ins], pts[ins]
            xs.append(pts)
            ms.append(self.rho0 * vsub[owner] / self.S)
        d = self.dim
        x = np.concatenate(xs) if xs else np.zeros((0, d))
        m = np.concatenate(ms) if ms else np.zeros(0)
        return x, m


def _pack(scene, x, m, phi, v) -> dict[str, np.ndarray]:
    d = scene.simulation.dimension
    rho0 = scene.fluid.rest_density
    n = len(x)
    x3 = np.zeros((n, 3))
    x3[:, :d] = x
    v3 = np.zeros((n, 3))
    v3[:, :d] = v
    return {
        "x": x3,
        "v": v3,
        "m": m.astype(np.float64),
        "h": ETA[d] * (m / rho0) ** (1.0 / d),
        "rho": np.full(n, rho0),
        "p": np.zeros(n),
        "omega": np.ones(n),
        "id": np.arange(n),
        "beta": np.zeros(n),
        "cls": np.full(n, 2),
        "phi": phi.astype(np.float64),
    }


def seed_adaptive(
    scene, phi_max: float, *, force_refinement: bool = False
) -> dict[str, np.ndarray]:
    """Seed the initial fluid with masses close to m_opt(phi) (SPEC 2); seed_fluid's dict layout.

    ``phi_max`` is SPEC (2)'s depth of the base mass [m].  The returned ``phi``
    is the analytic free-surface distance (``FluidGeometry.phi``), ``h`` follows
    SPEC (1) with rho_0, ids are 0..n-1, ``cls`` = 2 ("o"), ``beta`` = 0.  With
    ``scene.adaptivity.ratio == 1`` the particles are seed_fluid's (same order)
    unless ``force_refinement`` runs the general path (tests).

    phi convention: the returned phi and the sizing use the geometric distance
    (a surface particle has phi = half its spacing).  adaptivity/surface.py sets
    phi = 0 at the centres of surface particles instead; see the module
    docstring ("Consequence for steep sizing fields").
    """
    from ..simulation import seed_fluid

    if not (phi_max > 0 and math.isfinite(phi_max)):
        raise ValueError(f"phi_max must be > 0 and finite, got {phi_max!r}")
    dim = scene.simulation.dimension
    geo = FluidGeometry(scene)
    if float(scene.adaptivity.ratio) == 1.0 and not force_refinement:
        data = seed_fluid(scene)
        data["phi"] = np.maximum(geo.phi(data["x"][:, :dim]), 0.0)
        return data
    x, m = _Sampler(scene, phi_max).particles()
    return _pack(scene, x, m, np.maximum(geo.phi(x), 0.0), geo.velocity(x))
