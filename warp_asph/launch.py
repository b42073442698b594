"""``wp.launch`` with the argument packing reused between launches of the same kernel.

At small and medium sizes the host-stepped loop (adaptivity, emitters) is bound by the host's
cost per launch, not by the kernels: about 70 launches per 2-D adaptive step at 30-45 us each
on the H200 machines, most of it ``wp.launch`` type-checking and packing 10-25 arguments into
ctypes (docs/performance.md, session 17).  ``launch`` keeps one recorded ``wp.Launch`` per
(kernel, device, block size) and, on the next launch of that kernel, repacks only the arguments
that changed: an array that is not the same object as last time (a view made per call is a new
object), a scalar of another value, and every struct (a struct's fields may have been set in
place since).  Then it replays the launch.  The kernel sees exactly the arguments ``wp.launch``
would have given it.  Launches from other threads, or of generic kernels, go through
``wp.launch`` itself.

The recorded launch holds the arguments it was last given (``wp.Launch`` keeps them), so an
array replaced since stays allocated until that kernel is launched again or ``clear`` is called
(``solver.Solver`` does when it is made).
"""

from __future__ import annotations

import operator
import os
import threading

import warp as wp

#: WARP_ASPH_REPLAY_LAUNCHES=0: every launch through wp.launch itself (the A/B knob; results are the
#: same either way.  H200: 2-D adaptive 1:10 3.30 / 4.01 -> 2.66 / 2.35 ms per step with the
#: replay, docs/performance.md session 18)
REPLAY = os.environ.get("WARP_ASPH_REPLAY_LAUNCHES", "1") != "0"

#: scalar argument types compared by value (anything else that is not the same object, structs
#: and vectors included, is repacked)
_SCALARS = (int, float, bool)

_cache: dict = {}
_devices: dict = {}
_main = threading.main_thread()


def launch(kernel, dim, inputs=(), outputs=(), device=None, block_dim=None) -> None:
    """As ``wp.launch(kernel, dim, inputs, outputs, device=device, block_dim=block_dim)``; a tiled
    kernel as ``wp.launch_tiled`` launches it: ``dim`` with the block size as its last entry."""
    if not REPLAY or kernel.is_generic or threading.current_thread() is not _main:
        wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device, block_dim=block_dim)
        return
    if _empty(dim):
        # wp.launch returns without launching (and without a Launch to record)
        return
    dev = _devices.get(device) if isinstance(device, str) or device is None else None
    if dev is None:
        dev = wp.get_device(device)
        if isinstance(device, str) or device is None:
            _devices[device] = dev
    args = (*inputs, *outputs)
    key = (kernel, dev.alias, block_dim)
    entry = _cache.get(key)
    if entry is None or len(entry[1]) != len(args):
        cmd = wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=dev, block_dim=block_dim, record_cmd=True)
        # the arguments that are neither arrays nor plain scalars (structs, vectors): repacked always
        always = tuple(i for i, a in enumerate(args) if not (isinstance(a, wp.array) or type(a) in _SCALARS))
        _cache[key] = (cmd, list(args), always)
    else:
        cmd, prev, always = entry
        cmd.set_dim(dim)
        # fast path: every argument the very object of last time
        if not all(map(operator.is_, args, prev)):
            for i, a in enumerate(args):
                p = prev[i]
                if a is p or (type(a) in _SCALARS and type(p) is type(a) and p == a):
                    continue
                cmd.set_param_at_index(i, a)
                prev[i] = a
        # a struct may have been changed in place since (or be another one of the same type)
        for i in always:
            cmd.set_param_at_index(i, args[i])
            prev[i] = args[i]
    cmd.launch()


def _empty(dim) -> bool:
    if isinstance(dim, int):
        return dim <= 0
    return any(int(d) <= 0 for d in dim)


def clear() -> None:
    """Forget the recorded launches (each holds its module's executable and the arguments it was
    last given; solver.Solver clears them when a new solver is made)."""
    _cache.clear()
