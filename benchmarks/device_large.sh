#!/bin/bash
# Device call for the large 3-D runs (carry .gpu/payload): 500 k on the CUDA-graph path; if that
# fails, the eager device loop with every launch checked (names the failing kernel) and, if that
# holds, the suite without graphs (WARP_ASPH_GRAPH=0).  Then the 3-D uniform suite from 500 k and
# the 3-D adaptive suite.  Returns the kernel cache ($OUT/wcache.tar.xz).
set -o pipefail
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/wcache WARP_ASPH_QUIET=1
t0=$(date +%s); el() { echo "== $1 at $(( $(date +%s) - t0 )) s"; }
f() { grep -v "release_now\|^Module\|^   \|^Warp 1\|Warning\|warn" | tail -${1:-14}; }
sh benchmarks/device_setup.sh 2>&1 | tail -1
[ -f .gpu/wcache.tar.xz ] && tar xJf .gpu/wcache.tar.xz -C /tmp
export PYTHONPATH=/tmp/site:$PWD
el graph500k
timeout 200 python3 benchmarks/debug_large.py --particles 500000 --mode graph --frames 2 2>&1 | f 8 | tee $OUT/debug.txt
if ! grep -q "^ok" $OUT/debug.txt; then
  el eager500k
  timeout 90 python3 benchmarks/debug_large.py --particles 500000 --mode eager --verify --frames 1 2>&1 | f 16 | tee -a $OUT/debug.txt
  grep -q "^ok" $OUT/debug.txt && export WARP_ASPH_GRAPH=0 && echo "suite without CUDA graphs"
fi
el suite
timeout ${SUITE_S:-230} python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_uniform_500k 3d_uniform_1000k 3d_uniform_2000k 3d_uniform_4000k \
  --out $OUT/suite_large.json --budget-s $(( ${SUITE_S:-230} - 75 )) --run-timeout 75 2>&1 | f 9
el adaptive
timeout ${ADAPT_S:-150} python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_adaptive --out $OUT/suite_adaptive.json \
  --budget-s $(( ${ADAPT_S:-150} - 50 )) --run-timeout 50 2>&1 | f 8
tar cJf $OUT/wcache.tar.xz -C /tmp wcache
el end
