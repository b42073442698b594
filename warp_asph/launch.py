"""``wp.launch`` with the argument packing reused between launches of the same kernel.

At small and medium sizes the host-stepped loop (adaptivity, emitters) is bound by the host's
cost per launch, not by the kernels: about 70 launches per 2-D adaptive step at 30-45 us each
on the H200 machines, most of it ``wp.launch`` type-checking and packing 10-25 arguments into
ctypes (docs/performance.md, session 17).  ``launch`` keeps one recorded ``wp.Launch`` per
(kernel, device, block size) and, on the next launch of that kernel, repacks only the arguments
that changed: an array that is not the same object as last time (a view made per call is a new
object), a scalar of another value, and every struct (a struct's fields may have been set in
place since).  Then it replays the launch.  The kernel sees exactly the arguments ``wp.launch``
would have given it.  Launches from other threads, of generic kernels, or with
``record_cmd=True`` go through ``wp.launch`` itself.
"""

from __future__ import annotations

import os
import threading
import weakref

import warp as wp

#: WARP_ASPH_REPLAY_LAUNCHES=0: every launch through wp.launch itself (the A/B of the next device
#: call, docs/performance.md session 17; results are the same either way)
REPLAY = os.environ.get("WARP_ASPH_REPLAY_LAUNCHES", "1") != "0"

#: scalar argument types compared by value (anything else, structs and vectors included, is
#: repacked at every launch)
_SCALARS = (int, float, bool)

_cache: dict = {}
_main = threading.main_thread()


def launch(kernel, dim, inputs=(), outputs=(), device=None, block_dim=None, record_cmd: bool = False):
    """As ``wp.launch(kernel, dim, inputs, outputs, device=device, block_dim=block_dim)``."""
    if record_cmd or not REPLAY or getattr(kernel, "is_generic", False) or threading.current_thread() is not _main:
        return wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=device, block_dim=block_dim, record_cmd=record_cmd)
    if _empty(dim):
        # wp.launch returns without launching (and without a Launch to record)
        return None
    dev = wp.get_device(device)
    args = (*inputs, *outputs)
    key = (kernel, dev.alias, block_dim)
    entry = _cache.get(key)
    if entry is None or len(entry[1]) != len(args):
        cmd = wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=dev, block_dim=block_dim, record_cmd=True)
        entry = (cmd, [_mark(a) for a in args])
        _cache[key] = entry
    else:
        cmd, seen = entry
        cmd.set_dim(dim)
        for i, a in enumerate(args):
            s = seen[i]
            if isinstance(a, wp.array):
                if s is not None and type(s) is weakref.ReferenceType and s() is a:
                    continue
            elif type(a) in _SCALARS:
                if type(s) is tuple and s[0] is type(a) and s[1] == a:
                    continue
            cmd.set_param_at_index(i, a)
            seen[i] = _mark(a)
    cmd.launch()
    return None


def _empty(dim) -> bool:
    if isinstance(dim, int):
        return dim <= 0
    return any(int(d) <= 0 for d in dim)


def _mark(a):
    """What the next launch compares an argument with: a weak reference to an array (it may be
    freed meanwhile), (type, value) of a scalar, None (always repacked) for anything else."""
    if isinstance(a, wp.array):
        return weakref.ref(a)
    if type(a) in _SCALARS:
        return (type(a), a)
    return None


def clear() -> None:
    """Forget the recorded launches (each holds its module's executable and the arrays it was
    last given; solver.Solver clears them when a new solver is made)."""
    _cache.clear()
