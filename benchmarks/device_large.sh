#!/bin/bash
# Device call for the 3-D suite at every size (carry .gpu/payload, .whl/pysplishsplash-2.18.1-*.whl,
# .whl/sphlibs): 500 k on the CUDA-graph path first (2 frames; if it fails, the eager device loop
# with every launch checked, which names a failing kernel, and the suite without graphs); the
# 3-D uniform suite 100 k - 4 M with the kernel profile; SPlisHSPlasH against warp_asph on the GPU;
# the 3-D adaptive suite.  DEBUG=0, CMP_S=0, ADAPT_S=0 skip parts.  Returns the kernel cache ($OUT/wcache.tar.xz) for later calls.
set -o pipefail
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/wcache WARP_ASPH_QUIET=1
t0=$(date +%s); el() { echo "== $1 at $(( $(date +%s) - t0 )) s"; }
f() { grep -v "release_now\|^Module\|^   \|^Warp 1\|Warning\|warn" | tail -${1:-14}; }
sh benchmarks/device_setup.sh 2>&1 | tail -1
[ -f .gpu/wcache.tar.xz ] && tar xJf .gpu/wcache.tar.xz -C /tmp
export PYTHONPATH=/tmp/site:$PWD
if [ "${DEBUG:-1}" = 1 ]; then
el graph500k
timeout 120 python3 benchmarks/debug_large.py --particles 500000 --mode graph --frames 2 2>&1 | f 6 | tee $OUT/debug.txt
if ! grep -q "^ok" $OUT/debug.txt; then
  el eager500k
  timeout 70 python3 benchmarks/debug_large.py --particles 500000 --mode eager --verify --frames 1 2>&1 | f 16 | tee -a $OUT/debug.txt
  grep -q "^ok" $OUT/debug.txt && export WARP_ASPH_GRAPH=0 && echo "suite without CUDA graphs"
fi
fi
el suite
timeout ${SUITE_S:-200} python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_uniform --warmup 3 --steps 12 \
  --out $OUT/suite_uniform.json --budget-s $(( ${SUITE_S:-200} - 70 )) --run-timeout 60 2>&1 | f 9
if [ "${CMP_S:-50}" != 0 ]; then
el compare
timeout ${CMP_S:-50} python3 benchmarks/splishsplash_compare.py --engines splishsplash warp:cuda:0 --particles 100000 \
  --gl-libs .whl/sphlibs --engine-timeout 50 --out $OUT/compare.json 2>&1 | tail -4
fi
if [ "${ADAPT_S:-90}" != 0 ]; then
el adaptive
timeout ${ADAPT_S:-90} python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_adaptive --warmup 3 --steps 10 --out $OUT/suite_adaptive.json \
  --budget-s $(( ${ADAPT_S:-90} - 40 )) --run-timeout 40 2>&1 | f 7
fi
[ "${TAR:-1}" = 1 ] && tar cJf $OUT/wcache.tar.xz -C /tmp wcache
el end
