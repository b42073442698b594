#!/bin/bash
# One device call of issue 4's measurements (carry .gpu; ~8 min on an H100):
#   bandwidth, the 3-D uniform suite with the kernel profile, the ordered-segments variant
#   A/B at 1 M (benchmarks/variants), the physics tests on CUDA.  Results under $OUT.
# Then, within the machine's 30 s warm window and carrying .whl instead (the two do not fit
# one call's 64 MiB): benchmarks/splishsplash_compare.py --engines splishsplash warp:cuda:0
#   warp:cpu --particles 100000 --gl-libs .whl/sphlibs --out $OUT/compare.json
# Time limits per part: SUITE_S, AB_S, TEST_S (seconds).
set -o pipefail
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/wcache WARP_ASPH_QUIET=1
t0=$(date +%s)
el() { echo "== $1 at $(( $(date +%s) - t0 )) s"; }
sh benchmarks/device_setup.sh 2>&1 | tail -2
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,driver_version --format=csv,noheader
export PYTHONPATH=/tmp/site:$PWD
timeout 30 python3 benchmarks/bandwidth.py --device cuda:0 --repeat 20 2>&1 | tee "$OUT/bw.txt" | tail -2
el suite
timeout "${SUITE_S:-160}" python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_uniform --out "$OUT/suite.json" \
    --budget-s $(( ${SUITE_S:-160} - 45 )) --run-timeout 45 2>&1 | tail -9
el ab
rm -rf /tmp/variant && mkdir -p /tmp/variant && cp -r warp_asph /tmp/variant/ && patch -s -d /tmp/variant -p0 < benchmarks/variants/ordered_segments.patch
for v in main variant; do
  pp=/tmp/site:$PWD; [ $v = variant ] && pp=/tmp/site:/tmp/variant
  PYTHONPATH=$pp timeout "${AB_S:-60}" python3 benchmarks/step_time.py --device cuda:0 --particles 1000000 --warmup 3 --steps 10 2>&1 \
      | sed "s/^/$v /" | tee -a "$OUT/ab.txt" | grep -v Warning
done
el tests
WARP_ASPH_TEST_DEVICE=cuda:0 timeout "${TEST_S:-180}" python3 -m pytest -q -p no:cacheprovider --timeout 120 -rfEx \
    tests/test_pressure_forces.py tests/test_hydrostatic.py tests/test_dam_break.py tests/test_adaptive_physics.py \
    tests/test_adaptivity_operations.py tests/test_neighbors.py 2>&1 | tee "$OUT/pytest_cuda.txt" | tail -15
el end
