#!/bin/bash
# One device call for the deterministic topology (session 20; carry .gpu/payload, .gpu/wcache.tar.xz
# and OLD, a copy of the package before it, e.g. .gpu/prev6):
#   the CUDA tests of TESTS; benchmarks/reproducible.py (two runs of the adaptive geyser, by id);
#   the adaptive runs of AB_RUNS with this tree and with OLD, alternating (ABAB), each in its own process,
#   joined into $OUT/ab_new.json and $OUT/ab_old.json (REPRO_S=0 skips the reproducibility runs).
#   OLD_ENV="VAR=VALUE ...": the old runs get these variables (with OLD unset: this tree with a knob,
#   e.g. OLD_ENV=WARP_ASPH_STAGE_GRAPH=0).
set -o pipefail
. benchmarks/device_env.sh
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
mkdir -p /tmp/ab
if [ -n "$TESTS" ]; then echo "== tests $(date +%T)"
  WARP_ASPH_TEST_DEVICE=cuda:0 timeout ${TEST_S:-150} python3 -m pytest -q -p no:cacheprovider -rfEx $TESTS 2>&1 | tee $OUT/pytest_cuda.txt | tail -6; fi
[ "${REPRO_S:-90}" != 0 ] && echo "== reproducible $(date +%T)" && timeout ${REPRO_S:-90} python3 benchmarks/reproducible.py --device cuda:0 --steps ${REPRO_STEPS:-60} --out $OUT/reproducible.json 2>&1 | grep "^{" 
for rep in 1 2; do for v in new old; do for name in ${AB_RUNS:-2d_adaptive_1to100 3d_adaptive_1to10}; do
  pp=$PWD; ev=""; [ $v = old ] && { [ -n "$OLD" ] && pp=$PWD/$OLD; ev="$OLD_ENV"; }
  echo "== $name $v $rep $(date +%T)"
  env $ev PYTHONPATH=/tmp/site:$pp timeout ${RUN_S:-60} python3 benchmarks/gpu_suite.py --device cuda:0 --only $name --warmup 3 --steps 10 \
    --out /tmp/ab/${name}_${v}_$rep.json --budget-s ${BUDGET_S:-5} --run-timeout $(( ${RUN_S:-60} - 10 )) 2>&1 | grep -v "^Module\|^Warp\|^   " | tail -1
done; done; done
# one file per variant (at most 8 files come back from a call): the runs in the order run, each
# tagged with its rep
for v in new old; do python3 - "$v" <<'PY'
import glob, json, os, sys
v = sys.argv[1]; runs = []; head = None
for f in sorted(glob.glob(f"/tmp/ab/*_{v}_*.json")):
    d = json.load(open(f)); head = head or d
    for r in d.get("runs", []):
        r["ab_file"] = os.path.basename(f); runs.append(r)
if head:
    head["runs"] = runs; json.dump(head, open(os.path.join(os.environ["OUT"], f"ab_{v}.json"), "w"), indent=1)
PY
done
echo "== end $(date +%T)"
