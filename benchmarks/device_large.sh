#!/bin/bash
# Device call for issue 4 (carry .gpu/payload, .whl/pysplishsplash-2.18.1-*.whl, .whl/sphlibs):
#   1. the 3-D uniform dam break at 1 M, 100 k, 4 M, 500 k, 2 M, each size in its own process
#      (a CUDA fault kills the context: one size's failure must not lose the others); 1 M and
#      100 k also with WARP_ASPH_PAIR_GRAD=0 (nothing kept per pair: the sweeps evaluate the kernel again);
#   2. the 3-D adaptive suite (1:10, 1:100, 1:1000 at the 1 M finest spacing; its first ~40 s
#      compile the adaptivity kernels);
#   3. SPlisHSPlasH against warp_asph on the GPU (100 k, same scene and tolerance);
#   4. the 2-D dam break variants (front error against Martin & Moyce: the chart's points);
#   OLD=DIR runs 1 M (OLD_SIZES) with an older package copy (the same-card baseline); OVERHEAD=N times
#   a frame's phases (benchmarks/step_overhead.py); STEPS sets the timed steps (default 12);
#   5. only if a 3-D size failed: 500 k on the eager device loop with every launch checked
#      (names the failing kernel).
# CMP_CPU=SECONDS adds warp_asph on the machine's CPU to the comparison (carry .whl/warp-clang.so.xz);
# OLD_ADAPT=NAME runs that adaptive configuration with the OLD package too.
# MAP_S=SECONDS runs the stability map on the GPU (MAP_JOBS processes, MAP_SPACING).
# CMP_S=0, ADAPT_S=0, TWOD_S=0 skip parts; ADAPT_ONLY picks adaptive runs (e.g. 3d_adaptive_1to1000); SIZES overrides the sizes (in thousands), SIZES2 adds
# sizes run after the comparison and the adaptive suite.
# benchmarks/merge_suite.py joins the per-size JSON files afterwards.
set -o pipefail
t0=$(date +%s); el() { echo "== $1 at $(( $(date +%s) - t0 )) s"; }
f() { grep -v "release_now\|^Module\|^   \|^Warp 1\|Warning\|warn" | tail -${1:-14}; }
. benchmarks/device_env.sh
nvidia-smi --query-gpu=name,clocks.max.sm,memory.total --format=csv,noheader
python3 -c "import warp as wp; wp.config.log_level = 20; wp.init(); import warp_asph.iisph as m; wp.load_module(m, device='cuda:0')" 2>&1 | grep "warp_asph.iisph"  # (cached) or (compiled)
mkdir -p /tmp/u; failed=0; extra=100  # the first process compiles every kernel (~80 s on a cold machine)
# SIZE[:MODE[:KEEP]]: WARP_ASPH_PAIR_GRAD=MODE for that run (default 2, the scalar pair coefficients;
# 0 the sweeps re-evaluate the kernel gradient; mode 1, the vec3 pair gradients, is gone since session 8);
# KEEP=0: WARP_ASPH_KEEP_LISTS=0, the list build queries the grid twice (session 7's A/B);
# SLICE: WARP_ASPH_LIST_SLICE, the lists' slice width (default 32; 1 = plain CSR, before session 7);
# CELL: WARP_ASPH_GRID_CELL, the hash grid's cell over h_max (default 1.0), e.g. 1000:2:1:32:0.5
sizes() {
for e in "$@"; do
  IFS=: read -r k pg kp sl gc <<< "$e"; pg=${pg:-2}; kp=${kp:-1}; sl=${sl:-32}; gc=${gc:-1.0}
  tag=${k}k; [ "$pg" = 0 ] && tag=${tag}_nopairs; [ "$kp" = 0 ] && tag=${tag}_nokeep; [ "$sl" != 32 ] && tag=${tag}_w$sl
  [ "$gc" != 1.0 ] && tag=${tag}_cell$gc
  el "uniform $tag"
  WARP_ASPH_GRID_CELL=$gc WARP_ASPH_LIST_SLICE=$sl WARP_ASPH_KEEP_LISTS=$kp WARP_ASPH_PAIR_GRAD=$pg timeout $(( ${RUN_S:-75} + extra )) python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_uniform_${k}k --warmup 3 --steps ${STEPS:-12} \
    --out /tmp/u/u$tag.json --run-timeout $(( ${RUN_S:-75} - 5 )) 2>&1 | f 3 || failed=1
  grep -q '"status": "ok"' /tmp/u/u$tag.json 2>/dev/null || failed=1
  python3 benchmarks/merge_suite.py $OUT/suite_uniform.json $(ls -tr /tmp/u/*.json) >/dev/null  # at most 8 files come back
  extra=0
done
}
sizes ${SIZES:-1000 1000:0 100 100:0 4000 500 2000}
if [ -n "$OLD" ]; then  # OLD=DIR: a copy of an older warp_asph package (its parent on PYTHONPATH), the baseline on this card
  for k in ${OLD_SIZES:-1000}; do
    el "uniform ${k}k, old package $OLD"
    PYTHONPATH=/tmp/site:$PWD/$OLD timeout $(( ${RUN_S:-75} + 10 )) python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_uniform_${k}k --warmup 3 --steps ${STEPS:-12} \
      --out /tmp/u/u${k}k_old.json --run-timeout $(( ${RUN_S:-75} - 5 )) 2>&1 | f 3
    python3 benchmarks/merge_suite.py $OUT/suite_uniform.json $(ls -tr /tmp/u/*.json) >/dev/null
  done
fi
if [ -n "$OLD" ] && [ -n "$OLD_ADAPT" ]; then  # OLD_ADAPT="3d_adaptive_1to10": the adaptive run with the older package
  el "adaptive $OLD_ADAPT, old package $OLD"
  PYTHONPATH=/tmp/site:$PWD/$OLD timeout ${OLD_ADAPT_S:-50} python3 benchmarks/gpu_suite.py --device cuda:0 --only $OLD_ADAPT --warmup 3 --steps 10 --out $OUT/adaptive_old.json \
    --budget-s $(( ${OLD_ADAPT_S:-50} - 30 )) --run-timeout 40 2>&1 | f 3
fi
if [ -n "$OVERHEAD" ]; then  # OVERHEAD="1000000": where a device-loop frame's wall time goes (benchmarks/step_overhead.py)
  for n in $OVERHEAD; do
    el "overhead $n"
    timeout ${OVERHEAD_S:-60} python3 benchmarks/step_overhead.py --particles $n --frames ${OVERHEAD_FRAMES:-8} --out $OUT/overhead_$n.json 2>&1 | grep -v "^Module\|^Warp" | tail -${OVERHEAD_FRAMES:-8}
  done
fi
if [ -n "$TESTS" ]; then  # physics tests on CUDA, e.g. TESTS="tests/test_surface_distance.py tests/test_pair_gradients.py"
el tests
WARP_ASPH_TEST_DEVICE=cuda:0 timeout ${TEST_S:-60} python3 -m pytest -q -p no:cacheprovider -rfEx $TESTS 2>&1 | tee $OUT/pytest_cuda.txt | tail -4
fi
if [ "${ADAPT_S:-120}" != 0 ]; then
el adaptive
timeout ${ADAPT_S:-120} python3 benchmarks/gpu_suite.py --device cuda:0 --only ${ADAPT_ONLY:-3d_adaptive} --warmup 3 --steps 10 --out $OUT/adaptive.json \
  --budget-s $(( ${ADAPT_S:-120} - 40 )) --run-timeout 40 2>&1 | f 5
fi
if [ -n "$ADAPT_CELL" ]; then  # ADAPT_CELL=0.5: 3d_adaptive_1to10 again with WARP_ASPH_GRID_CELL (the list build's A/B)
el "adaptive 1:10, grid cell $ADAPT_CELL h_max"
WARP_ASPH_GRID_CELL=$ADAPT_CELL timeout ${ADAPT_CELL_S:-40} python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_adaptive_1to10 --warmup 3 --steps 10 --out $OUT/adaptive_cell.json \
  --budget-s 5 --run-timeout 35 2>&1 | f 3
fi
if [ -n "$ADAPT_GRAPH" ]; then  # ADAPT_GRAPH=1: 3d_adaptive_1to10 again with the eager pressure solve (the replayed solve graph is the default since session 18)
el "adaptive 1:10, eager solve"
WARP_ASPH_HOST_SOLVE_GRAPH=0 timeout ${ADAPT_GRAPH_S:-40} python3 benchmarks/gpu_suite.py --device cuda:0 --only 3d_adaptive_1to10 --warmup 3 --steps 10 --out /tmp/u/adaptive_graph.json \
  --budget-s 5 --run-timeout 35 2>&1 | f 3
[ -f $OUT/adaptive_cell.json ] && python3 benchmarks/merge_suite.py $OUT/adaptive_ab.json $OUT/adaptive_cell.json /tmp/u/adaptive_graph.json >/dev/null && rm -f $OUT/adaptive_cell.json
[ -f $OUT/adaptive_ab.json ] || cp /tmp/u/adaptive_graph.json $OUT/adaptive_ab.json
fi
if [ "${MAP_S:-0}" != 0 ]; then  # MAP_S=SECONDS: the stability map on the GPU (benchmarks/stability_map.py; JSON after every cell)
el "stability map"
timeout $MAP_S python3 benchmarks/stability_map.py --device cuda:0 --jobs ${MAP_JOBS:-8} --spacing ${MAP_SPACING:-0.01} --cell-timeout ${MAP_CELL_S:-60} \
  --out $OUT/stability_map_gpu.json 2>&1 | grep -v "^Module\|^Warp" | tail -4
fi
if [ "${CMP_S:-50}" != 0 ]; then
el compare
timeout ${CMP_S:-50} python3 benchmarks/splishsplash_compare.py --engines splishsplash warp:cuda:0 ${CMP_CPU:+warp:cpu} --particles 100000 --cpu-timeout ${CMP_CPU:-60} \
  --gl-libs .whl/sphlibs --engine-timeout 50 --out $OUT/compare.json 2>&1 | tail -4
fi
if [ "${TWOD_S:-100}" != 0 ]; then
el 2d
timeout ${TWOD_S:-100} python3 benchmarks/gpu_suite.py --device cuda:0 --only 2d_ --out $OUT/suite_2d.json \
  --budget-s $(( ${TWOD_S:-100} - 25 )) --run-timeout 30 2>&1 | f 12
fi
[ -n "$SIZES2" ] && sizes $SIZES2  # sizes after the comparison and the adaptive suite
if [ "$failed" = 1 ] && [ "${DEBUG:-1}" = 1 ]; then
el eager500k
timeout ${DEBUG_S:-70} python3 benchmarks/debug_large.py --particles 500000 --mode eager --verify --frames 1 2>&1 | f 16 | tee $OUT/debug.txt
fi
el end
