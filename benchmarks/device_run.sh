#!/bin/bash
# One device call of issue 4's measurements (~9.5 min on an H100).  Carry .gpu/payload,
# .whl/pysplishsplash-2.18.1-*.whl and .whl/sphlibs (61 of the 64 MiB a call may carry):
#   bandwidth; the 3-D uniform suite with the kernel profile; SPlisHSPlasH against warp_asph
#   on the GPU (same scene and tolerance); the ordered-segments variant A/B at 1 M
#   (benchmarks/variants); the physics tests on CUDA.  Results under $OUT.
# Then, on the warm machine (within its 30 s), carrying .whl/warp-clang.so.xz (Warp's CPU
# compiler, which does not fit this call): PART=2 bash benchmarks/device_run.sh
#   warp_asph on the same CPU for the CPU ratio, and the 3-D adaptive suite.
# Time limits per part: SUITE_S, CMP_S, AB_S, TEST_S, ADAPT_S (seconds).
set -o pipefail
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/wcache WARP_ASPH_QUIET=1
t0=$(date +%s)
el() { echo "== $1 at $(( $(date +%s) - t0 )) s"; }
sh benchmarks/device_setup.sh 2>&1 | tail -4
export PYTHONPATH=/tmp/site:$PWD
python3 -c "import warp" || { echo "no Warp on this machine (carry .gpu/payload)"; exit 3; }
cmp() {  # engines..., output
  timeout "${CMP_S:-120}" python3 benchmarks/splishsplash_compare.py --engines "$@" --particles 100000 \
      --gl-libs .whl/sphlibs --engine-timeout 100 --cpu-timeout 150 --cpu-steps 3 2>&1 | tail -12
}
if [ "${PART:-1}" = 2 ]; then
  el compare_cpu
  cmp warp:cpu --out "$OUT/compare_cpu.json"
  el adaptive
  timeout "${ADAPT_S:-200}" python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_adaptive --out "$OUT/suite_adaptive.json" \
      --budget-s $(( ${ADAPT_S:-200} - 45 )) --run-timeout 60 2>&1 | tail -8
  el end
  exit 0
fi
nvidia-smi --query-gpu=name,memory.total,clocks.max.sm,driver_version --format=csv,noheader
timeout 30 python3 benchmarks/bandwidth.py --device cuda:0 --repeat 20 2>&1 | tee "$OUT/bw.txt" | tail -2
el suite
timeout "${SUITE_S:-170}" python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_uniform --out "$OUT/suite.json" \
    --budget-s $(( ${SUITE_S:-170} - 50 )) --run-timeout 50 2>&1 | tail -9
el compare
cmp splishsplash warp:cuda:0 --out "$OUT/compare.json"
el ab
rm -rf /tmp/variant && mkdir -p /tmp/variant && cp -r warp_asph /tmp/variant/ && patch -s -d /tmp/variant -p0 < benchmarks/variants/ordered_segments.patch
for v in main variant; do
  pp=/tmp/site:$PWD; [ $v = variant ] && pp=/tmp/site:/tmp/variant
  PYTHONPATH=$pp timeout "${AB_S:-50}" python3 benchmarks/step_time.py --device cuda:0 --particles 1000000 --warmup 3 --steps 10 2>&1 \
      | sed "s/^/$v /" | tee -a "$OUT/ab.txt" | grep -v Warning
done
el tests
WARP_ASPH_TEST_DEVICE=cuda:0 timeout "${TEST_S:-140}" python3 -m pytest -q -p no:cacheprovider --timeout 100 -rfEx \
    tests/test_pressure_forces.py tests/test_hydrostatic.py tests/test_dam_break.py tests/test_adaptive_physics.py \
    tests/test_adaptivity_operations.py tests/test_neighbors.py 2>&1 | tee "$OUT/pytest_cuda.txt" | tail -15
el end
