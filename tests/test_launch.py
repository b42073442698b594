"""warp_asph.launch: a replayed launch gives the kernel exactly what wp.launch would have, when
scalars, arrays (new objects or views), struct fields and the launch size change between calls."""

from conftest import DEVICE
import numpy as np
import warp as wp

from warp_asph.launch import launch


@wp.struct
class _Params:
    scale: float
    shift: wp.vec3


@wp.kernel
def _affine(a: wp.array(dtype=wp.vec3), s: float, k: int, p: _Params, out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = a[i] * (s * p.scale) + p.shift + wp.vec3(float(k), 0.0, 0.0)


def _want(a, s, k, scale, shift):
    return a * (s * scale) + np.asarray(shift) + np.array([k, 0.0, 0.0])


def test_replayed_launch_sees_every_change():
    rng = np.random.default_rng(0)
    a0 = rng.normal(size=(64, 3)).astype(np.float32)
    a1 = rng.normal(size=(64, 3)).astype(np.float32)
    A0, A1 = wp.array(a0, dtype=wp.vec3, device=DEVICE), wp.array(a1, dtype=wp.vec3, device=DEVICE)
    out = wp.zeros(64, dtype=wp.vec3, device=DEVICE)
    p = _Params()
    p.scale, p.shift = 1.0, wp.vec3(0.0, 0.0, 0.0)
    cases = []
    # the same arguments; a scalar changed; an int changed; another array; a struct field set in place;
    # a view (a new array object each call) with a smaller launch
    for arr, host, s, k, scale, shift, n in (
        (A0, a0, 1.0, 0, 1.0, (0.0, 0.0, 0.0), 64),
        (A0, a0, 1.0, 0, 1.0, (0.0, 0.0, 0.0), 64),
        (A0, a0, 2.5, 0, 1.0, (0.0, 0.0, 0.0), 64),
        (A0, a0, 2.5, 3, 1.0, (0.0, 0.0, 0.0), 64),
        (A1, a1, 2.5, 3, 1.0, (0.0, 0.0, 0.0), 64),
        (A1, a1, 2.5, 3, -2.0, (1.0, 2.0, 3.0), 64),
        (A0, a0, 0.5, 1, -2.0, (1.0, 2.0, 3.0), 40),
    ):
        p.scale, p.shift = scale, wp.vec3(*shift)
        out.zero_()
        src = arr if n == 64 else arr[:n]
        launch(_affine, dim=n, inputs=[src, s, k, p], outputs=[out], device=DEVICE)
        got = out.numpy()
        cases.append(np.allclose(got[:n], _want(host[:n], s, k, scale, shift), atol=1e-5) and not np.any(got[n:]))
    assert all(cases), cases


def test_empty_launch_does_nothing():
    """A launch of size 0 (an emitter with nothing to emit) is skipped, as wp.launch skips it,
    before and after the kernel has a recorded launch."""
    out = wp.zeros(4, dtype=wp.vec3, device=DEVICE)
    a = wp.ones(4, dtype=wp.vec3, device=DEVICE)
    p = _Params()
    p.scale, p.shift = 1.0, wp.vec3(0.0, 0.0, 0.0)
    launch(_affine, dim=0, inputs=[a, 1.0, 0, p], outputs=[out], device=DEVICE)
    assert not np.any(out.numpy())
    launch(_affine, dim=4, inputs=[a, 1.0, 0, p], outputs=[out], device=DEVICE)
    out.zero_()
    launch(_affine, dim=0, inputs=[a, 1.0, 0, p], outputs=[out], device=DEVICE)
    assert not np.any(out.numpy())


def test_alternating_call_sites_and_struct_objects():
    """Two call sites of one kernel alternating with their own arrays and struct objects (the
    recorded launch is shared): each launch gets its own arguments."""
    rng = np.random.default_rng(1)
    hosts = [rng.normal(size=(32, 3)).astype(np.float32) for _ in range(2)]
    ins = [wp.array(h, dtype=wp.vec3, device=DEVICE) for h in hosts]
    outs = [wp.zeros(32, dtype=wp.vec3, device=DEVICE) for _ in range(2)]
    ps = [_Params(), _Params()]
    ps[0].scale, ps[0].shift = 2.0, wp.vec3(1.0, 0.0, 0.0)
    ps[1].scale, ps[1].shift = -1.0, wp.vec3(0.0, 0.0, 5.0)
    for rep in range(3):
        for c in (0, 1):
            launch(_affine, dim=32, inputs=[ins[c], 1.5, c, ps[c]], outputs=[outs[c]], device=DEVICE)
        for c in (0, 1):
            shift = (1.0, 0.0, 0.0) if c == 0 else (0.0, 0.0, 5.0)
            assert np.allclose(outs[c].numpy(), _want(hosts[c], 1.5, c, ps[c].scale, shift), atol=1e-5), (rep, c)
