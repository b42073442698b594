"""Particle storage: struct-of-arrays ``wp.array``s with a capacity and a device-side count.

Every per-particle field is declared once in ``FIELDS``; ``permute`` and
``compact`` act on all persistent fields together, so a reordering can never
silently miss one (a hand-kept list of fields to reorder is how that happens).
"""

from __future__ import annotations

from dataclasses import dataclass

from typing import Any

import numpy as np
import warp as wp

from .launch import launch


@dataclass(frozen=True)
class Field:
    name: str
    dtype: object
    doc: str
    #: persistent fields are the state (reordered, checkpointed); the others are per-step scratch
    persistent: bool = True


#: the registry of per-particle fields (SI units)
FIELDS: tuple[Field, ...] = (
    Field("x", wp.vec3, "position [m] (z = 0 in 2-D)"),
    Field("v", wp.vec3, "velocity [m/s]"),
    Field("m", float, "mass [kg] (per unit length in 2-D: kg/m)"),
    Field("h", float, "support radius [m], SPEC (1)"),
    Field("rho", float, "density [kg/m^d]"),
    Field("p", float, "pressure [Pa], kept for the IISPH warm start"),
    Field("omega", float, "grad-h factor Omega, SPEC (7)"),
    Field("id", wp.int32, "persistent unique id"),
    Field("beta", float, "blending weight of SPEC (4, 5); 0 = not blending"),
    Field("cls", wp.int32, "mass class of the previous step (SPEC 3): 0 S, 1 s, 2 o, 3 l, 4 L"),
    Field("phi", float, "distance to the free surface [m] (SPEC 2)"),
    Field("rho_o", float, "blending target density rho_o of SPEC (4)"),
    Field("v_o", wp.vec3, "blending target velocity v_o of SPEC (5)"),
    Field("split_wait", wp.int32, "consecutive steps in the current class (SPEC 8: split / merge only when persistent)"),
    Field("rho_bias", float, "density offset [kg/m^d] the adaptivity operations made at unchanged matter (adaptivity.controller; subtracted from the kernel sum, decays)"),
    # scratch
    Field("x_old", wp.vec3, "position at the start of the step", persistent=False),
    Field("v_adv", wp.vec3, "advected velocity v + dt a_nonpressure", persistent=False),
    Field("a_p", wp.vec3, "pressure acceleration", persistent=False),
    Field("gw", wp.vec3, "rho_0 grad lambda: the walls' sum_j m_j grad W_ij (boundary.py)", persistent=False),
    Field("lam", float, "lambda_i: the walls' share of the kernel (boundary.py)", persistent=False),
    Field("grad_lam", wp.vec3, "grad lambda_i [1/m] (iisph.density_walls_kernel)", persistent=False),
    Field("wall_dh", float, "d lambda_i / dh [1/m] for Omega (iisph.density_walls_kernel)", persistent=False),
    Field("want_dh", wp.int32, "1 where density_walls_kernel computed d lambda_i / dh (mesh_boundary.density_mesh_walls_kernel)", persistent=False),
    Field("size_grad", wp.vec3, "gradient of the optimal support near a wall (iisph.density_pairs_kernel)", persistent=False),
    Field("rho_adv", float, "density predicted from v_adv (IISPH source term)", persistent=False),
    Field("a_ii", float, "IISPH diagonal", persistent=False),
    Field("p_prev", float, "the pressure iterate the last Jacobi sweep measured [Pa]", persistent=False),
    Field("p_best", float, "the pressure solve's best iterate so far [Pa] (iisph.keep_best_kernel)", persistent=False),
    Field("pw", float, "pressure term P_i = p_i / (rho_i^2 Omega_i) of SPEC (8), read by the neighbours", persistent=False),
    Field("xp", wp.vec4, "(x, P): position and pressure term in one 16-byte record for the packed pressure sweeps (iisph.pressure_accel_packed)", persistent=False),
    Field("vm", wp.vec4, "(v, m): velocity and mass as one 16-byte record for advect_kernel's gathers (gather.py)", persistent=False),
    Field("vm_adv", wp.vec4, "(v_adv, m): advected velocity and mass as one record for iisph_setup's gathers", persistent=False),
    Field("ap4", wp.vec4, "(a_p, 0): the pressure acceleration padded to 16 bytes for the packed sweeps", persistent=False),
    Field("m_opt", float, "optimal mass of SPEC (2)", persistent=False),
    Field("n_split", wp.int32, "children requested by a split", persistent=False),
    Field("claim", wp.int32, "one-operation-per-step claim word (0 = free, else the owner + 1)", persistent=False),
    Field("bid", wp.int32, "smallest donor priority bidding for the particle (operations.merge_bid_kernel)", persistent=False),
    Field("donor", wp.int32, "1 = a donor of this round of merges (operations.merge_select_kernel)", persistent=False),
    Field("deleted", wp.int32, "1 = merged away, removed by compaction", persistent=False),
    Field("keep", wp.int32, "compaction: 1 - deleted", persistent=False),
    Field("scan", wp.int32, "compaction: exclusive scan of keep", persistent=False),
    Field("perm", wp.int32, "compaction / reordering: new index -> old index", persistent=False),
)


def _np_dtype(dtype):
    if dtype is wp.vec3:
        return np.float32, (3,)
    if dtype is wp.vec4:
        return np.float32, (4,)
    if dtype is wp.int32:
        return np.int32, ()
    return np.float32, ()


class ParticleArrays:
    """All per-particle arrays of one simulation, ``capacity`` long, ``n`` in use.

    ``count`` is the device-side count (a 1-element int32 array) that kernels
    which create or delete particles update; ``n`` is its host mirror, refreshed
    by ``sync_count`` where a host synchronisation is allowed (frames, growth).
    """

    def __init__(self, capacity: int, device):
        self.device = device
        self.capacity = int(capacity)
        self.n = 0
        self.count = wp.zeros(1, dtype=wp.int32, device=device)
        self.next_id = wp.zeros(1, dtype=wp.int32, device=device)
        #: permute's scratch arrays, by (dtype, slot)
        self._scratch: dict = {}
        for f in FIELDS:
            setattr(self, f.name, wp.zeros(self.capacity, dtype=f.dtype, device=device))

    # ------------------------------------------------------------------
    def set_from_numpy(self, data: dict[str, np.ndarray]) -> None:
        """Fill the first n particles from host arrays (setup only)."""
        n = len(data["x"])
        if n > self.capacity:
            self.grow(n)
        for f in FIELDS:
            if f.name in data:
                dt, shape = _np_dtype(f.dtype)
                host = np.zeros((self.capacity, *shape), dtype=dt)
                host[:n] = np.asarray(data[f.name], dtype=dt).reshape((n, *shape))
                getattr(self, f.name).assign(host)
        self.n = n
        self.count.assign(np.array([n], dtype=np.int32))
        self.next_id.assign(np.array([int(np.max(data["id"])) + 1 if n else 0], dtype=np.int32))

    def numpy(self, name: str) -> np.ndarray:
        return getattr(self, name).numpy()[: self.n]

    def sync_count(self) -> int:
        self.n = int(self.count.numpy()[0])
        return self.n

    # ------------------------------------------------------------------
    def grow(self, new_capacity: int) -> None:
        """Reallocate every field with a larger capacity, keeping the contents."""
        new_capacity = int(new_capacity)
        if new_capacity <= self.capacity:
            return
        for f in FIELDS:
            old = getattr(self, f.name)
            new = wp.zeros(new_capacity, dtype=f.dtype, device=self.device)
            wp.copy(new, old, count=self.capacity)
            setattr(self, f.name, new)
        self.capacity = new_capacity

    def permute(self, perm: wp.array, n_new: int | None = None) -> None:
        """x_new[k] = x_old[perm[k]] for every persistent field, k < n_new (default n), in place;
        the slots from n_new to the old n are zeroed (a split's children start from zero in the
        fields it does not set, as every slot past n is).

        Reordering (n_new = n, Solver.reorder_particles) and compaction (n_new < n, perm listing
        the survivors) are the same gather over the one registry of fields, GATHER_WIDTH fields
        of one dtype per launch (_gather4) into scratch arrays, then copied back (_copy4, which
        also zeroes the vacated slots): 10 launches for the 15 persistent fields, where one per
        field were 30 (at small sizes a launch's host cost exceeds its kernel, docs/performance.md
        session 16).  In place, so that captured CUDA graphs keep pointing at the same buffers:
        Solver.advance_to reorders between replays, and the host step's replayed pressure solve
        (Solver.solve_graph) was captured again after every compaction while compaction made new
        arrays (454 times in 1,603 steps of a 2-D adaptive run on the H200, session 18).
        """
        n_old = self.n
        n = n_old if n_new is None else int(n_new)
        self.count.fill_(n)
        self._permute(perm, n, max(n_old, n))
        self.n = n

    def permute_over_capacity(self, perm: wp.array) -> None:
        """permute for a count on the device only (a captured adaptive step): x_new[k] = x_old[perm[k]]
        for k < count[0], every slot from there to the capacity zeroed.  The new count is already
        in self.count (ops.compaction_index wrote it; a reordering keeps it); the host's n is set
        where the count is read (Adaptivity.after_read)."""
        self._permute(perm, self.capacity, self.capacity)

    def _permute(self, perm: wp.array, n_gather: int, n_copy: int) -> None:
        """permute's launches: the gather over n_gather slots and the copy back over n_copy, both
        bounded by the device-side count (the new one)."""
        groups: dict = {}
        for f in FIELDS:
            if f.persistent:
                groups.setdefault(f.dtype, []).append(f.name)
        for dtype, names in groups.items():
            for k0 in range(0, len(names), GATHER_WIDTH):
                chunk = names[k0 : k0 + GATHER_WIDTH]
                used = len(chunk)
                srcs = [getattr(self, name) for name in chunk]
                tmps = [self._scratch_of(dtype, q) for q in range(used)]
                # unused slots repeat the first array: the kernels never write them (``used``)
                srcs += [srcs[0]] * (GATHER_WIDTH - used)
                tmps += [tmps[0]] * (GATHER_WIDTH - used)
                launch(_GATHER4[dtype], dim=n_gather, inputs=[perm, used, self.count] + srcs, outputs=tmps, device=self.device)
                launch(_COPY4[dtype], dim=n_copy, inputs=[used, self.count] + tmps, outputs=srcs, device=self.device)

    def reserve_scratch(self) -> None:
        """permute's scratch arrays for the capacity (outside a graph capture, which may not allocate)."""
        per_dtype: dict = {}
        for f in FIELDS:
            if f.persistent:
                per_dtype[f.dtype] = per_dtype.get(f.dtype, 0) + 1
        for dtype, k in per_dtype.items():
            for q in range(min(k, GATHER_WIDTH)):
                self._scratch_of(dtype, q)

    def _scratch_of(self, dtype, q: int) -> wp.array:
        """permute's scratch array of one dtype and slot of a launch group, reused by every group."""
        tmp = self._scratch.get((dtype, q))
        if tmp is None or tmp.shape[0] < self.capacity:
            tmp = wp.empty(self.capacity, dtype=dtype, device=self.device)
            self._scratch[(dtype, q)] = tmp
        return tmp

    def state_dict(self) -> dict[str, np.ndarray]:
        return {f.name: self.numpy(f.name) for f in FIELDS if f.persistent}


#: persistent fields of one dtype per launch of _gather_fields' kernels
GATHER_WIDTH = 4


@wp.func
def _move4(i: int, j: int, used: int, s0: wp.array(dtype=Any), s1: wp.array(dtype=Any), s2: wp.array(dtype=Any), s3: wp.array(dtype=Any),
           d0: wp.array(dtype=Any), d1: wp.array(dtype=Any), d2: wp.array(dtype=Any), d3: wp.array(dtype=Any)):  # fmt: skip
    """d_q[i] = s_q[j] for the first ``used`` of GATHER_WIDTH arrays of one dtype."""
    d0[i] = s0[j]
    if used > 1:
        d1[i] = s1[j]
    if used > 2:
        d2[i] = s2[j]
    if used > 3:
        d3[i] = s3[j]


@wp.func
def _clear4(i: int, used: int, d0: wp.array(dtype=Any), d1: wp.array(dtype=Any), d2: wp.array(dtype=Any), d3: wp.array(dtype=Any)):
    """d_q[i] = 0 for the first ``used`` of GATHER_WIDTH arrays (a compaction's vacated slots)."""
    d0[i] = type(d0[i])(0)
    if used > 1:
        d1[i] = type(d1[i])(0)
    if used > 2:
        d2[i] = type(d2[i])(0)
    if used > 3:
        d3[i] = type(d3[i])(0)


def _permute_kernels(T, name: str):
    """The gather and the copy back of one persistent dtype T, as two concrete kernels over the
    generic funcs above: _gather4_<name>, d_q[i] = s_q[perm[i]] for i < count[0]; _copy4_<name>,
    d_q[i] = s_q[i] for i < count[0] (the new count), zero beyond.

    Concrete kernels, not overloads of one generic kernel: a launch of the generic kernel resolves
    its overload each time (137 us against 47 us for a concrete kernel, H200 machine,
    docs/performance.md session 17), and Warp's CPU graphs replayed a gather and copy through two
    generic kernels' overloads wrongly (session 28), where they are the CPU's test of the captured
    step.  The annotations are set as objects: this module's are strings (``from __future__ import
    annotations``), which Warp would evaluate without T."""
    arr, cnt = wp.array(dtype=T), wp.array(dtype=wp.int32)

    def gather(perm, used, count, s0, s1, s2, s3, d0, d1, d2, d3):
        i = wp.tid()
        if i < count[0]:
            _move4(i, perm[i], used, s0, s1, s2, s3, d0, d1, d2, d3)

    def copy(used, count, s0, s1, s2, s3, d0, d1, d2, d3):
        i = wp.tid()
        if i < count[0]:
            _move4(i, i, used, s0, s1, s2, s3, d0, d1, d2, d3)
        else:
            _clear4(i, used, d0, d1, d2, d3)

    q = ("s0", "s1", "s2", "s3", "d0", "d1", "d2", "d3")
    gather.__annotations__ = {"perm": cnt, "used": int, "count": cnt, **{k: arr for k in q}}
    copy.__annotations__ = {"used": int, "count": cnt, **{k: arr for k in q}}
    module = wp.get_module(__name__)
    return wp.Kernel(gather, key=f"_gather4_{name}", module=module), wp.Kernel(copy, key=f"_copy4_{name}", module=module)


_GATHER4: dict = {}
_COPY4: dict = {}
for _T, _name in ((wp.vec3, "vec3"), (float, "float"), (wp.int32, "int")):
    _GATHER4[_T], _COPY4[_T] = _permute_kernels(_T, _name)
del _T, _name



