#!/bin/bash
# One device call of A/B runs at one size (carry .gpu/payload and .gpu/wcache.tar.xz):
#   the default 1 M, then each tagged variant of AB ("tag:ENV=VAL[,ENV=VAL]" ...), the CUDA tests of
#   TESTS, then the sizes of LATE (default and each LATE_AB variant). Each run's JSON goes to
#   $OUT/d/TAG.json as soon as it ends, so a call cut short keeps what finished.
set -o pipefail
mkdir -p $OUT/d
r() { local tag=$1; shift; rm -rf /tmp/u; mkdir -p /tmp/o_$tag; echo "== $tag $(date +%T)"  # TESTS is this script's, not each run's
  env -u TESTS "$@" STEPS=${STEPS:-20} ADAPT_S=0 CMP_S=0 TWOD_S=0 DEBUG=0 OUT=/tmp/o_$tag bash benchmarks/device_large.sh 2>&1 \
    | grep -v "^==" | tail -${TAIL:-3}
  cp /tmp/o_$tag/suite_uniform.json $OUT/d/$tag.json 2>/dev/null; }
ab() { local size=$1 run=$2; shift 2; for v in "$@"; do IFS=: read -r tag envs <<< "$v"
  r ${tag}_${size}k $(echo $envs | tr ',' ' ') SIZES=$size RUN_S=$run; done; }
TAIL=6 r default_${SIZE:-1000}k SIZES=${SIZE:-1000} RUN_S=${RUN_S:-50}
ab ${SIZE:-1000} ${RUN_S:-50} $AB
if [ -n "$TESTS" ]; then echo "== tests $(date +%T)"; export WARP_CACHE_PATH=/tmp/wcache PYTHONPATH=/tmp/site:$PWD
  WARP_ASPH_TEST_DEVICE=cuda:0 timeout ${TEST_S:-90} python3 -m pytest -q -p no:cacheprovider -rfEx $TESTS 2>&1 | tee $OUT/pytest_cuda.txt | tail -4; fi
for s in $LATE; do r default_${s}k SIZES=$s RUN_S=${LATE_S:-90}; ab $s ${LATE_S:-90} $LATE_AB; done
echo "== end $(date +%T)"
