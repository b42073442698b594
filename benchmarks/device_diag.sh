#!/bin/bash
# Device call for the two GPU-only failures of session 10 (carry .gpu/payload, .gpu/wcache.tar.xz):
#   1. the 2-D dam break at 2.5 mm (exploded on the GPU, holds on the CPU): frame_trace.py to
#      END2 s in 0.01 s frames, graph, eager and host loops, each its own JSONL file;
#   2. the 3-D uniform dam break at 4 M (illegal address in the list build of its second
#      advance): frame_trace.py, FRAMES4 frames, the neighbours module in Warp's debug mode
#      (bounds-checked arrays: names the array and index; ARGS4 replaces that, e.g. "--verify").
# ARGS2: more frame_trace.py arguments for the 2-D runs (e.g. --dump-at 0.08 --dump-dir $OUT/dump).
# Then, with ADAPT_S > 0, the 3-D adaptive suite (benchmarks/gpu_suite.py).
set -o pipefail
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/wcache WARP_ASPH_QUIET=1
t0=$(date +%s); el() { echo "== $1 at $(( $(date +%s) - t0 )) s"; }
sh benchmarks/device_setup.sh 2>&1 | tail -1
[ -f .gpu/wcache.tar.xz ] && [ ! -d /tmp/wcache ] && tar xJf .gpu/wcache.tar.xz -C /tmp && echo "kernel cache: $(ls /tmp/wcache/*/ | wc -l) modules"
export PYTHONPATH=/tmp/site:$PWD
nvidia-smi --query-gpu=name,clocks.max.sm,memory.total --format=csv,noheader
short() { cut -c1-${1:-400}; }
for mode in ${MODES2:-graph eager host}; do
  el "2d 2.5 mm $mode"
  timeout ${T2_S:-60} python3 benchmarks/frame_trace.py --dim 2 --spacing ${DX2:-0.0025} --end ${END2:-0.15} --device cuda:0 --mode $mode \
    --out $OUT/trace2d_$mode.jsonl $ARGS2 2>&1 | grep -v "^Module\|^Warp 1" | tail -3 | short 300
done
if [ "${FRAMES4:-3}" != 0 ]; then
  el "4M debug lists"
  timeout ${T4_S:-120} python3 benchmarks/frame_trace.py --particles ${N4:-4000000} --frame 0.01 --end $(python3 -c "print(0.01*${FRAMES4:-3})") \
    --device cuda:0 --mode ${MODE4:-graph} ${ARGS4---debug-module neighbors} --out $OUT/trace4m_${MODE4:-graph}.jsonl 2>&1 | grep -v "^Module\|^Warp 1" | tail -8 | short 600 | tee $OUT/trace4m_${MODE4:-graph}.txt
fi
if [ "${ADAPT_S:-0}" != 0 ]; then
  el adaptive
  timeout ${ADAPT_S} python3 benchmarks/gpu_suite.py --device cuda:0 --only ${ADAPT_ONLY:-3d_adaptive} --warmup 3 --steps 10 --out $OUT/adaptive.json \
    --budget-s $(( ADAPT_S - 30 )) --run-timeout 40 2>&1 | grep -v "release_now\|^Module\|^   \|^Warp 1\|Warning\|warn" | tail -6
fi
el end
