"""Print the runs of device_variants.sh's var_*.json files (python benchmarks/show_variants.py DIR)."""
import json, glob, os, sys
for f in sorted(glob.glob(os.path.join(sys.argv[1], "var_*.json"))):
    d = json.load(open(f))
    for r in d["runs"]:
        top = r.get("profile_top_ms_per_step") or {}
        lv = {k.split()[-1][:18]: round(x, 2) for k, x in top.items() if "pass" in k or k == "graph"}
        print(os.path.basename(f)[4:-5], r["variant_file"][-6:-5], r["name"][12:], r.get("particles"), round(r.get("ms_per_step_mean") or 0, 2), r.get("iterations_mean"), round(r.get("candidates_per_neighbour_build") or 0, 2), r.get("splits"), r.get("merges"), r.get("status"), round(r.get("profile_device_ms_per_step") or 0, 2), lv)
