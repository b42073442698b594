#!/bin/bash
# One device call of environment variants of this tree, interleaved (ABCABC...; carry .gpu/payload and
# .gpu/wcache.tar.xz): the CUDA tests of TESTS, benchmarks/reproducible.py (REPRO_S=0 skips), then
# REPS rounds of every variant of VARIANTS ("tag:ENV=VAL[,ENV=VAL]", "tag:" for none) on the gpu_suite
# runs of RUNS, each in its own process (SUITE_ARGS: more gpu_suite.py arguments, e.g. --t-end 1.5);
# joined into $OUT/var_TAG.json (at most 8 files come back).
set -o pipefail
. benchmarks/device_env.sh
nvidia-smi --query-gpu=name,clocks.max.sm,memory.total --format=csv,noheader
mkdir -p /tmp/var
if [ -n "$TESTS" ]; then echo "== tests $(date +%T)"
  WARP_ASPH_TEST_DEVICE=cuda:0 timeout ${TEST_S:-150} python3 -m pytest -q -p no:cacheprovider -rfEx $TESTS 2>&1 | tee $OUT/pytest_cuda.txt | tail -4; fi
[ "${REPRO_S:-0}" != 0 ] && echo "== reproducible $(date +%T)" && timeout $REPRO_S python3 benchmarks/reproducible.py --device cuda:0 --steps ${REPRO_STEPS:-40} --out $OUT/reproducible.json 2>&1 | grep "^{"
# joins every run of a variant so far into $OUT/var_TAG.json (after each run: a call cut short
# still brings back what it measured)
join() { python3 - "$1" <<'PY'
import glob, json, os, sys
tag = sys.argv[1]; runs = []; head = None
for f in sorted(glob.glob(f"/tmp/var/{tag}_*.json")):
    d = json.load(open(f)); head = head or d
    for r in d.get("runs", []):
        r["variant_file"] = os.path.basename(f); runs.append(r)
if head:
    head["runs"] = runs; json.dump(head, open(os.path.join(os.environ["OUT"], f"var_{tag}.json"), "w"), indent=1)
PY
}
for rep in $(seq ${REPS:-2}); do for v in $VARIANTS; do IFS=: read -r tag envs <<< "$v"; for name in ${RUNS:-3d_adaptive_1to10}; do
  echo "== $tag $name $rep $(date +%T)"
  env $(echo $envs | tr ',' ' ') timeout ${RUN_S:-60} python3 benchmarks/gpu_suite.py --device cuda:0 --only $name --warmup 3 --steps ${STEPS:-10} \
    --out /tmp/var/${tag}_${name}_$rep.json --budget-s ${BUDGET_S:-20} --run-timeout $(( ${RUN_S:-60} - 10 )) $SUITE_ARGS 2>&1 | grep -v "^Module\|^Warp\|^   " | tail -1
  join "$tag"
done; done; done
echo "== end $(date +%T)"
