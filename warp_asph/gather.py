"""16-byte records gathered in one load: the pair loops' neighbour reads.

A Warp vec3 / vec4 is a struct of floats aligned to 4 bytes, so the generated code loads a
gathered ``x[j]`` as three 4-byte loads (PTX ``ld.global.f32`` x 3), and a pair loop that reads
x_j and h_j of a neighbour issues four, each touching tens of cache lines per warp.  Packed
into one ``vec4`` record and read by ``gather16`` the same 16 bytes come in one 128-bit
read-only load (``ld.global.nc.v4.f32``; docs/performance.md, session 17).  On the CPU the
function is a plain read, so results do not depend on it.
"""

from __future__ import annotations

import warp as wp

_GATHER16 = """
#if defined(__CUDA_ARCH__)
    // wp.array data is 256-byte aligned and the elements are 16 bytes: each is 16-byte aligned
    const float4 v = __ldg(reinterpret_cast<const float4*>(a.data) + j);
    return wp::vec4(v.x, v.y, v.z, v.w);
#else
    return a.data[j];
#endif
"""


@wp.func_native(_GATHER16)
def gather16(a: wp.array(dtype=wp.vec4), j: int) -> wp.vec4:
    """a[j] in one 128-bit load through the read-only cache on CUDA.  ``a`` must not change
    during the kernel, except in components no gathering thread uses."""
    ...


@wp.func
def xyz(v: wp.vec4):
    """The first three components (a record's position)."""
    return wp.vec3(v[0], v[1], v[2])


@wp.kernel
def pack_vec3_float_kernel(a: wp.array(dtype=wp.vec3), b: wp.array(dtype=float), count: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec4)):
    """out = (a, b): a record of a position and one scalar (x and h, x and P), for i < count[0]
    (launched over n, or over the capacity in a captured adaptive step)."""
    i = wp.tid()
    if i >= count[0]:
        return
    ai = a[i]
    out[i] = wp.vec4(ai[0], ai[1], ai[2], b[i])
