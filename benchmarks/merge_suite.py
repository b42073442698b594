"""Join gpu_suite.py JSON files (one per size, from benchmarks/device_large.sh) into one.

    python benchmarks/merge_suite.py OUT.json IN1.json IN2.json ...

The first file's header (device, settings) is kept; every file's runs are appended, in order;
compile_pass_s becomes the list of each file's.
"""
from __future__ import annotations

import json
import sys


def main(argv: list[str]) -> int:
    if len(argv) < 3:
        print("usage: merge_suite.py OUT.json IN.json [IN.json ...]", file=sys.stderr)
        return 2
    docs = [json.load(open(p)) for p in argv[2:]]
    out = dict(docs[0])
    out["runs"] = [r for d in docs for r in d.get("runs", [])]
    out["compile_pass_s"] = [d.get("compile_pass_s") for d in docs]
    out["merged_from"] = argv[2:]
    json.dump(out, open(argv[1], "w"), indent=1)
    print(f"{argv[1]}: {len(out['runs'])} runs from {len(docs)} files")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
