#!/bin/sh
# Set up the device machine's site folder from the carried ignored folders (run from the repository root):
#   .gpu/payload            the slim Warp (GPU; no CPU compiler)            -> $SITE/warp
#   .whl/warp-clang.so.xz   Warp's CPU compiler, dropped from the payload   -> $SITE/warp/bin/warp-clang.so
#   .whl/pysplishsplash-*   SPlisHSPlasH 2.18.1 (SPH_VERSION=2.19.0 for that one where the CPU has AVX-512, which its
#                           Python 3.12 wheel needs; with the comparison's scene 2.19.0 keeps dt at its 1e-4 s floor,
#                           docs/performance.md session 22)
# Each part is skipped when its folder was not carried or it is installed already ($SITE survives
# between calls while the machine stays warm).  Then: export PYTHONPATH=$SITE
set -e
site=${SITE:-/tmp/site}
if [ -f .gpu/payload/install.sh ] && [ ! -f "$site/warp/bin/warp.so" ]; then
    sh .gpu/payload/install.sh "$site"
fi
if [ ! -f "$site/warp/bin/warp.so" ]; then
    echo "device_setup: no Warp in $site (carry .gpu, or the machine went cold since the call that did)" >&2
fi
if [ -f .whl/warp-clang.so.xz ] && [ -d "$site/warp/bin" ] && [ ! -f "$site/warp/bin/warp-clang.so" ]; then
    python3 -c "import lzma, shutil, sys; shutil.copyfileobj(lzma.open(sys.argv[1]), open(sys.argv[2], 'wb'), 1 << 24)" \
        .whl/warp-clang.so.xz "$site/warp/bin/warp-clang.so"
    echo "device_setup: warp-clang.so installed (Warp CPU device)"
fi
# .whl/sphlibs.tar.xz: the GL stub and X libraries for SPlisHSPlasH (splishsplash_compare.py --gl-libs .whl/sphlibs),
# carried packed so that the wheel, the payload and the tree fit the 64 MiB carry limit together
if [ -f .whl/sphlibs.tar.xz ] && [ ! -d .whl/sphlibs ]; then
    tar xJf .whl/sphlibs.tar.xz -C .whl && echo "device_setup: .whl/sphlibs unpacked"
fi
if ls .whl/pysplishsplash-*.whl >/dev/null 2>&1 && [ ! -d "$site/pySPlisHSPlasH" ]; then
    pat=${SPH_VERSION:-2.18.1}
    if [ "$pat" = 2.19.0 ] && ! grep -q avx512bw /proc/cpuinfo; then pat='2.18.1'; fi
    whl=$(ls .whl/pysplishsplash-"$pat"-*.whl 2>/dev/null | head -n 1)
    [ -n "$whl" ] || whl=$(ls .whl/pysplishsplash-2.18.1-*.whl | head -n 1)
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target "$site" "$whl"
    echo "device_setup: $(basename "$whl") installed"
fi
grep -m 1 "model name" /proc/cpuinfo || true
echo "device_setup: $(nproc) cores, avx512bw: $(grep -q avx512bw /proc/cpuinfo && echo yes || echo no)"
