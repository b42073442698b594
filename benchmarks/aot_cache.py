"""Compile every warp_asph kernel module ahead of time for the GPU and pack the kernel cache.

The device machine compiles the modules with NVRTC at their first launch: about 80 s for
iisph alone on a cold machine, out of a 30-minute device budget.  NVRTC needs no GPU, so
the cubins can be built here (Warp's bundled NVRTC, the same release as the device's
payload) and carried; Warp then finds them under the same module hash and loads them.

    python benchmarks/aot_cache.py .gpu/wcache.tar.xz          # sm_90 (H100, H200)

The archive unpacks to wcache/<warp version>/... (benchmarks/device_large.sh extracts it into
/tmp and sets WARP_CACHE_PATH=/tmp/wcache).  Rebuild it after any kernel change: a stale
entry is harmless (a new hash compiles as before), it only stops saving time.
"""

from __future__ import annotations

import argparse
import importlib
import lzma
import os
import pkgutil
import sys
import tarfile
import tempfile
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("archive", help="output .tar.xz")
    ap.add_argument("--arch", type=int, default=90, help="CUDA architecture (90: Hopper)")
    ap.add_argument("--device", default=None, help="compile for this device instead (e.g. cpu: to check the hashes match a normal load)")
    ap.add_argument("--cache", default=None, help="cache directory to fill (default: a temporary one; a reused one compiles only what changed)")
    ap.add_argument("--keep-all", action="store_true", help="pack every module folder of the cache (e.g. after runs with other WARP_ASPH_LIST_SLICE values)")
    args = ap.parse_args(argv)

    cache = args.cache or tempfile.mkdtemp(prefix="wcache_")
    os.environ["WARP_CACHE_PATH"] = cache
    import warp as wp

    wp.config.log_level = 30
    wp.init()
    import warp_asph

    for m in pkgutil.walk_packages(warp_asph.__path__, "warp_asph."):
        importlib.import_module(m.name)
    from warp._src.context import user_modules

    t_all = time.perf_counter()
    keep = []  # the cache folders of the modules as they are now (a reused cache may hold stale ones)
    for mod in list(user_modules.values()):
        if not mod.name.startswith("warp_asph") or not mod.kernels:
            continue
        t = time.perf_counter()
        if args.device:
            wp.compile_aot_module(mod, device=args.device)
        else:
            wp.compile_aot_module(mod, arch=args.arch, use_ptx=False)
        block_dim = 1 if args.device and wp.get_device(args.device).is_cpu else None  # CPU launches use 1
        keep.append(f"wp_{mod.name}_{mod.get_module_hash(block_dim).hex()[:7]}")
        print(f"{mod.name}: {time.perf_counter() - t:.1f} s", flush=True)
    root = wp.config.kernel_cache_dir
    if args.keep_all:
        keep = sorted(d for d in os.listdir(root) if d.startswith("wp_warp_asph"))
    with lzma.open(args.archive, "wb", preset=9 | lzma.PRESET_EXTREME) as f, tarfile.open(fileobj=f, mode="w") as tar:
        for folder in keep:
            dirpath = os.path.join(root, folder)
            for name in sorted(os.listdir(dirpath)):
                if name.endswith((".cu", ".cpp")):  # sources: not needed to load
                    continue
                p = os.path.join(dirpath, name)
                tar.add(p, arcname=os.path.join("wcache", os.path.relpath(p, os.path.dirname(root))))
    print(f"{args.archive}: {os.path.getsize(args.archive) / 1e6:.2f} MB, {time.perf_counter() - t_all:.0f} s (cache {root})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
