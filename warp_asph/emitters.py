"""Emitters (inflow) and outflow regions.

Emitter (``[[emitter]]``): fluid enters through a plane region, a box's upstream face
(``shape = "box"``, velocity along one axis) or a disc (``shape = "disc"``: centre,
radius, normal; in 2-D a segment of half-length radius), at the emitter's velocity v.
The region carries a lattice of spacing dx (the fluid's spacing).  Continuous inflow
puts the fluid that crossed the plane during [t - T, t], T = dx / (v . n), into a slab
of thickness dx; so layer j (j = 0, 1, ...) of the lattice is created once it has
fully entered, at t_j = start + (j + 1) T, at  x = p + v (t - start - (j + 1/2) T)
for each lattice point p (its exact position at the time of the step it is created
in).  The emitted volume after time t is therefore floor((t - start) / T) layers of
(lattice points x dx^d): area * (v . n) * t to within one layer, and the particles sit
on the rest lattice of the fluid (mass rho_0 dx^d / S, simulation.lattice_density_factor).

While the emitter is active, particles inside its held region (the box; for a disc a
cylinder of the disc's radius and 2 dx length downstream) have their velocity set to
v: the newest layers cannot be pushed back by the fluid in front of them (a layer
placed onto a slowed one would be compressed).  A layer is only created if the nearest
particle in front of it (over the emitter's footprint) is at least 3/4 dx away: an
emitter blocked by fluid or a wall stops emitting (its due layers are dropped, not
queued) instead of stacking particles onto each other.  In free flow the layer in
front is exactly dx away and nothing is dropped.

Outflow (``[[outflow]]``, a box): particles inside are removed by the compaction of
the adaptivity stage (flags, exclusive scan, gather of every persistent field).

Each step, after the solver's step (``Simulation.step``): hold velocities -> outflow
removal -> emission.  Slots for new particles follow the device count (capacity is
grown on the host first, never dropped), ids follow the device ``next_id``.  Emitted
and removed counts and masses (float64) are returned for the frame metrics: the total
mass then obeys  M(t) = M(0) + emitted mass - removed mass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from .launch import launch
from .adaptivity import operations as ops
from .boundary import inside_box
from .kernels import ETA
from .particles import FIELDS

#: length of a disc emitter's held region, in spacings
DISC_HOLD_SPACINGS = 2.0


class EmitterLayoutError(ValueError):
    def __init__(self, key: str, problem: str):
        super().__init__(problem)
        self.key = key


@dataclass
class EmitterLayout:
    """The lattice and held region of one emitter (host, float64)."""

    points: np.ndarray  # (k, 3) lattice points of the emitting plane
    origin: np.ndarray  # (3,) a point of the emitting plane (its centre)
    velocity: np.ndarray  # (3,)
    normal: np.ndarray  # (3,) unit
    period: float  # T = dx / (v . n)
    spacing: float
    dim: int
    #: lattice points x dx^(d-1) (the nominal area for a box; within a few % of pi r^2 for a disc)
    area: float
    #: 0 = box [hold_a, hold_b]; 1 = cylinder (centre hold_a, axis hold_b, hold_radius, hold_length)
    hold_kind: int
    hold_a: np.ndarray
    hold_b: np.ndarray
    hold_radius: float
    hold_length: float
    start: float
    end: float | None

    def layers_due(self, t: float) -> int:
        """Layers created by time t: those with t_j = start + (j + 1) T <= min(t, end)."""
        tt = t if self.end is None else min(t, self.end)
        if tt < self.start:
            return 0
        return int(math.floor((tt - self.start) / self.period + 1e-6))

    def sample_points(self) -> np.ndarray:
        """Points of the emitting lattice and of the held region, (k, d): for validation."""
        d = self.dim
        if self.hold_kind == 0:
            corners = np.array(np.meshgrid(*[[self.hold_a[k], self.hold_b[k]] for k in range(d)], indexing="ij")).reshape(d, -1).T
            far = self.points[:, :d] + (self.hold_b[:d] - self.hold_a[:d]) * np.abs(self.normal[:d])
            return np.concatenate([self.points[:, :d], far, corners])
        far = self.points + self.hold_length * self.normal
        return np.concatenate([self.points, far])[:, :d]


def _basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, a)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


def emitter_layout(e, dim: int, dx: float) -> EmitterLayout:
    """The layout of a scene.Emitter (raises EmitterLayoutError(key, problem))."""
    v = np.zeros(3)
    v[:dim] = e.velocity
    if e.shape == "box":
        lo = np.zeros(3)
        hi = np.zeros(3)
        lo[:dim], hi[:dim] = e.min, e.max
        axis = int(np.flatnonzero(v[:dim])[0])
        sgn = 1.0 if v[axis] > 0 else -1.0
        n = np.zeros(3)
        n[axis] = sgn
        axes = []
        for k in range(dim):
            if k == axis:
                axes.append(np.array([lo[k] if sgn > 0 else hi[k]]))
                continue
            cnt = int(math.floor((hi[k] - lo[k]) / dx + 1e-6))
            if cnt < 1:
                raise EmitterLayoutError("max", f"the box is narrower than one particle spacing ({dx}) across axis {k}")
            mid = 0.5 * (lo[k] + hi[k])
            axes.append(mid + (np.arange(cnt) - 0.5 * (cnt - 1)) * dx)
        pts = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
        p3 = np.zeros((len(pts), 3))
        p3[:, :dim] = pts
        origin = 0.5 * (lo + hi)
        origin[axis] = lo[axis] if sgn > 0 else hi[axis]
        hold = (0, lo, hi, 0.0, 0.0)
    else:
        c = np.zeros(3)
        c[:dim] = e.center
        if e.normal is not None:
            n = np.zeros(3)
            n[:dim] = e.normal
        else:
            n = v.copy()
        n /= np.linalg.norm(n)
        r = float(e.radius)
        if dim == 2:
            u = np.array([-n[1], n[0], 0.0])
            cnt = int(round(2.0 * r / dx))
            if cnt < 1:
                raise EmitterLayoutError("radius", f"the disc is shorter than one particle spacing ({dx}): 2 radius < spacing")
            p3 = c + np.outer((np.arange(cnt) - 0.5 * (cnt - 1)) * dx, u)
        else:
            u, w = _basis(n)
            K = int(math.ceil(r / dx)) + 1
            best = None
            # the lattice offset (0 or 1/2 spacing) whose point count best matches pi r^2 / dx^2
            for off in (0.0, 0.5):
                k = np.arange(-K, K + 1) + off
                A, B = np.meshgrid(k * dx, k * dx, indexing="ij")
                inside = A**2 + B**2 <= r * r * (1 + 1e-9)
                cand = c + np.outer(A[inside], u) + np.outer(B[inside], w)
                if best is None or abs(len(cand) * dx * dx - math.pi * r * r) < abs(len(best) * dx * dx - math.pi * r * r):
                    best = cand
            p3 = best
            if len(p3) < 1:
                raise EmitterLayoutError("radius", f"the disc holds no lattice point at spacing {dx}")
        origin = c
        hold = (1, c, n, r + 0.5 * dx, DISC_HOLD_SPACINGS * dx)
    vn = float(np.dot(v, n))
    if vn <= 0.0:
        raise EmitterLayoutError("velocity", "must have a positive component along the emitter's normal")
    if dim == 2:
        p3[:, 2] = 0.0
    return EmitterLayout(
        points=p3, origin=np.asarray(origin, float), velocity=v, normal=n, period=dx / vn, spacing=dx, dim=dim, area=len(p3) * dx ** (dim - 1),
        hold_kind=hold[0], hold_a=np.asarray(hold[1], float), hold_b=np.asarray(hold[2], float),
        hold_radius=float(hold[3]), hold_length=float(hold[4]), start=float(e.start), end=e.end,
    )  # fmt: skip


# ---------------------------------------------------------------------------
# kernels
# ---------------------------------------------------------------------------


@wp.kernel
def hold_kernel(
    x: wp.array(dtype=wp.vec3),
    kind: wp.array(dtype=wp.int32),
    a: wp.array(dtype=wp.vec3),
    b: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    length: wp.array(dtype=float),
    vel: wp.array(dtype=wp.vec3),
    active: wp.array(dtype=wp.int32),
    dim: int,
    v: wp.array(dtype=wp.vec3),
):
    """v_i = v_emitter inside the held region of an active emitter."""
    i = wp.tid()
    xi = x[i]
    for k in range(kind.shape[0]):
        if active[k] == 1:
            inside = int(0)
            if kind[k] == 0:
                inside = inside_box(xi, a[k], b[k], dim)
            else:
                d = xi - a[k]
                s = wp.dot(d, b[k])
                if s >= 0.0 and s <= length[k] and wp.length(d - s * b[k]) <= radius[k]:
                    inside = 1
            if inside == 1:
                v[i] = vel[k]


@wp.kernel
def front_kernel(
    x: wp.array(dtype=wp.vec3),
    kind: wp.array(dtype=wp.int32),
    a: wp.array(dtype=wp.vec3),
    b: wp.array(dtype=wp.vec3),
    radius: wp.array(dtype=float),
    origin: wp.array(dtype=wp.vec3),
    normal: wp.array(dtype=wp.vec3),
    behind: float,
    dim: int,
    front: wp.array(dtype=float),
):
    """front[k] = min over particles in emitter k's footprint of their distance in front of its plane (> -behind)."""
    i = wp.tid()
    xi = x[i]
    for k in range(kind.shape[0]):
        n = normal[k]
        s = wp.dot(xi - origin[k], n)
        if s > -behind:
            inside = int(1)
            if kind[k] == 0:
                for c in range(dim):
                    if wp.abs(n[c]) < 0.5 and (xi[c] < a[k][c] or xi[c] > b[k][c]):
                        inside = 0
            else:
                if wp.length(xi - origin[k] - s * n) > radius[k]:
                    inside = 0
            if inside == 1:
                wp.atomic_min(front, k, s)


@wp.kernel
def outflow_kernel(
    x: wp.array(dtype=wp.vec3),
    m: wp.array(dtype=float),
    lo: wp.array(dtype=wp.vec3),
    hi: wp.array(dtype=wp.vec3),
    dim: int,
    deleted: wp.array(dtype=wp.int32),
    removed: wp.array(dtype=wp.int32),
    removed_mass: wp.array(dtype=wp.float64),
):
    """Flag particles inside an outflow box for removal; count them and their mass (float64)."""
    i = wp.tid()
    xi = x[i]
    flag = int(0)
    for k in range(lo.shape[0]):
        if inside_box(xi, lo[k], hi[k], dim) == 1:
            flag = 1
    deleted[i] = flag
    if flag == 1:
        wp.atomic_add(removed, 0, 1)
        wp.atomic_add(removed_mass, 0, wp.float64(m[i]))


@wp.kernel
def emit_kernel(
    points: wp.array(dtype=wp.vec3),
    age0: float,
    period: float,
    vel: wp.array(dtype=wp.vec3),
    emitter: int,
    mass: float,
    support: float,
    rest_density: float,
    count: wp.array(dtype=wp.int32),
    next_id: wp.array(dtype=wp.int32),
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
):
    """Particle tid = layer * n_points + point: slot count + tid, id next_id + tid (finish_emit_kernel adds them).

    age0: time since the oldest new layer's centre crossed the plane, t - start - (j0 + 1/2) T.
    """
    tid = wp.tid()
    npts = points.shape[0]
    layer = tid / npts
    k = tid - layer * npts
    ve = vel[emitter]
    j = count[0] + tid
    x[j] = points[k] + (age0 - float(layer) * period) * ve
    v[j] = ve
    m[j] = mass
    h[j] = support
    rho[j] = rest_density
    p[j] = 0.0
    omega[j] = 1.0
    pid[j] = next_id[0] + tid
    beta[j] = 0.0
    cls[j] = 2  # class o (SPEC 3): fine
    phi[j] = 0.0
    rho_o[j] = rest_density
    v_o[j] = ve
    split_wait[j] = 0


@wp.kernel
def finish_emit_kernel(n_new: int, count: wp.array(dtype=wp.int32), next_id: wp.array(dtype=wp.int32)):
    count[0] = count[0] + n_new
    next_id[0] = next_id[0] + n_new


#: persistent fields emit_kernel sets; any other persistent field is zeroed for new particles
_EMIT_SETS = {"x", "v", "m", "h", "rho", "p", "omega", "id", "beta", "cls", "phi", "rho_o", "v_o", "split_wait"}


def compact_deleted(state) -> int:
    """Remove particles with deleted = 1 (exclusive scan of keep flags, gather of every persistent field)."""
    ops.compaction_index(state)
    new_n = int(state.count.numpy()[0])
    state.permute(state.perm, new_n)
    return new_n


@dataclass
class SourceStats:
    emitted: int = 0
    removed: int = 0
    emitted_mass: float = 0.0
    removed_mass: float = 0.0


class Sources:
    """The emitters and outflow regions of a scene on one device; ``apply`` once per step."""

    def __init__(self, scene, device, lattice_factor: float):
        self.device = device
        dim = self.dim = scene.dimension
        dx = scene.fluid.spacing
        rho0 = scene.fluid.rest_density
        self.rest_density = rho0
        self.spacing = dx
        self.layouts = [emitter_layout(e, dim, dx) for e in scene.emitters]
        #: float32 mass and support of an emitted particle (the seeding's, simulation.seed_fluid)
        self.mass = float(np.float32(rho0 * dx**dim / lattice_factor))
        self.support = float(np.float32(ETA[dim] * (self.mass / rho0) ** (1.0 / dim)))
        #: next layer index of each emitter (checkpointed by Simulation.state_dict)
        self.next_layer = np.zeros(len(self.layouts), dtype=np.int64)
        f3 = lambda a: wp.array(np.asarray(a, dtype=np.float32).reshape(-1, 3), dtype=wp.vec3, device=device)  # noqa: E731
        L = self.layouts
        self.points = [f3(l.points) for l in L]
        self.hold_kind = wp.array(np.array([l.hold_kind for l in L], dtype=np.int32), dtype=wp.int32, device=device)
        self.hold_a = f3([l.hold_a for l in L])
        self.hold_b = f3([l.hold_b for l in L])
        self.hold_radius = wp.array(np.array([l.hold_radius for l in L], dtype=np.float32), dtype=float, device=device)
        self.hold_length = wp.array(np.array([l.hold_length for l in L], dtype=np.float32), dtype=float, device=device)
        self.velocity = f3([l.velocity for l in L])
        self.origin = f3([l.origin for l in L])
        self.normal = f3([l.normal for l in L])
        self.front = wp.zeros(len(L), dtype=float, device=device)
        #: layers not created because fluid or a wall blocked the emitter (module docstring)
        self.blocked_layers = np.zeros(len(L), dtype=np.int64)
        self.active = wp.zeros(len(L), dtype=wp.int32, device=device)
        self._active_host = np.zeros(len(L), dtype=np.int32)
        self.out_lo = f3([list(o.min) + [-1.0] * (3 - dim) for o in scene.outflows])
        self.out_hi = f3([list(o.max) + [1.0] * (3 - dim) for o in scene.outflows])
        self.removed = wp.zeros(1, dtype=wp.int32, device=device)
        self.removed_mass = wp.zeros(1, dtype=wp.float64, device=device)
        self.zero_fields = [f.name for f in FIELDS if f.persistent and f.name not in _EMIT_SETS]

    @property
    def max_support(self) -> float:
        return self.support if self.layouts else 0.0

    # ------------------------------------------------------------------
    def apply(self, state, t: float) -> SourceStats:
        """Hold, remove, emit at simulated time t (after the step); returns the counts and masses."""
        st = SourceStats()
        if self.layouts and state.n:
            act = np.array([1 if (t >= l.start and (l.end is None or t <= l.end)) else 0 for l in self.layouts], dtype=np.int32)
            if not np.array_equal(act, self._active_host):
                self.active.assign(act)
                self._active_host = act
            if np.any(act):
                launch(
                    hold_kernel, dim=state.n,
                    inputs=[state.x, self.hold_kind, self.hold_a, self.hold_b, self.hold_radius, self.hold_length, self.velocity, self.active, self.dim],
                    outputs=[state.v], device=self.device,
                )  # fmt: skip
        if self.out_lo.shape[0] and state.n:
            self.removed.zero_()
            self.removed_mass.zero_()
            launch(
                outflow_kernel, dim=state.n, inputs=[state.x, state.m, self.out_lo, self.out_hi, self.dim],
                outputs=[state.deleted, self.removed, self.removed_mass], device=self.device,
            )  # fmt: skip
            st.removed = int(self.removed.numpy()[0])
            if st.removed:
                st.removed_mass = float(self.removed_mass.numpy()[0])
                compact_deleted(state)
        due = [lay.layers_due(t) for lay in self.layouts]
        if any(d > int(j) for d, j in zip(due, self.next_layer)):
            # room in front of the new layers: nearest particle over each footprint
            self.front.fill_(1.0e30)
            if state.n:
                launch(
                    front_kernel, dim=state.n,
                    inputs=[state.x, self.hold_kind, self.hold_a, self.hold_b, self.hold_radius, self.origin, self.normal, 0.5 * self.spacing, self.dim],
                    outputs=[self.front], device=self.device,
                )  # fmt: skip
            front = self.front.numpy()
        for e, lay in enumerate(self.layouts):
            j0 = int(self.next_layer[e])
            if due[e] <= j0:
                continue
            self.next_layer[e] = due[e]
            # layer j's centre crossed the plane (j + 1/2) T after start (module docstring); the
            # oldest layers lie farthest in front: create those with 3/4 dx of room ahead
            vn = float(np.dot(lay.velocity, lay.normal))
            j_fit = j0
            while j_fit < due[e] and vn * (t - lay.start - (j_fit + 0.5) * lay.period) > front[e] - 0.75 * self.spacing:
                j_fit += 1
            self.blocked_layers[e] += j_fit - j0
            layers = due[e] - j_fit
            if layers <= 0:
                continue
            npts = len(lay.points)
            n_new = layers * npts
            n = state.n
            if n + n_new > state.capacity:
                state.grow(max(int(1.5 * (n + n_new)), 2 * state.capacity))
            for name in self.zero_fields:
                getattr(state, name)[n : n + n_new].zero_()
            age0 = t - lay.start - (j_fit + 0.5) * lay.period
            launch(
                emit_kernel, dim=n_new,
                inputs=[self.points[e], float(age0), float(lay.period), self.velocity, e, self.mass, self.support, self.rest_density, state.count, state.next_id],
                outputs=[state.x, state.v, state.m, state.h, state.rho, state.p, state.omega, state.id, state.beta, state.cls,
                         state.phi, state.rho_o, state.v_o, state.split_wait],
                device=self.device,
            )  # fmt: skip
            launch(finish_emit_kernel, dim=1, inputs=[n_new], outputs=[state.count, state.next_id], device=self.device)
            state.n = n + n_new
            st.emitted += n_new
            st.emitted_mass += n_new * self.mass
        return st
