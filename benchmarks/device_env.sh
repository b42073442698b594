# Sourced by the device-call scripts (device_large.sh, device_variants.sh), from the repository root:
# the slim Warp of .gpu/payload into /tmp/site (device_setup.sh), the kernels compiled ahead of
# time for sm_90 (benchmarks/aot_cache.py; carry .gpu/wcache.tar.xz: saves the ~100 s compile),
# and the environment every run of the call shares.
export PYTHONUNBUFFERED=1 WARP_CACHE_PATH=/tmp/wcache WARP_ASPH_QUIET=1
sh benchmarks/device_setup.sh 2>&1 | tail -1
[ -f .gpu/wcache.tar.xz ] && tar xJf .gpu/wcache.tar.xz -C /tmp && echo "kernel cache: $(ls /tmp/wcache/*/ | wc -l) modules"
export PYTHONPATH=/tmp/site:$PWD
