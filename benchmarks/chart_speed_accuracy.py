"""Speed against accuracy, from a benchmarks/gpu_suite.py JSON (issue 4, item 2).

    python benchmarks/chart_speed_accuracy.py results.json --out docs/speed_accuracy.png

x: wall seconds per simulated second (log).  Panel 1: the 2-D dam break's worst
surge-front error against Martin & Moyce over 0.8 <= T <= 2.5 (the test suite's
measure), one point per configuration, uniform coarse to fine joined by a line,
each adaptive ratio a labelled point.  Panel 2: the same fronts against the finest uniform
2-D run instead of the experiment (the largest difference over 0.8 <= T <= 2.5): the
experiment's front is slower than the converged solution (the worst error against it grows
from 1.7 % at 20 mm to 6.2 % at 2.5 mm), so panel 1 alone would reward coarse runs; panel 2
measures how close a run is to the best-resolved answer.  Panel 3: the average density error over
the run (2-D) or over the timed steps (3-D).  A configuration left of and below
another buys more accuracy per second.  The device is named in the title.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.ticker  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402


def device_label(doc: dict) -> str:
    if doc.get("device", "").startswith("cpu"):
        return f"CPU, {doc.get('cpu_cores', '?')} cores (Warp's CPU kernels run on one)"
    return doc.get("device_name") or doc.get("device", "?")


def count(n: int) -> str:
    return f"{n / 1e6:.3g}M" if n >= 1e6 else f"{n / 1000:.3g}k"


def label(r: dict) -> str:
    if r["ratio"] == 1:
        return f"dx {r['spacing'] * 1000:.3g} mm ({count(r['particles'])})" if r["dim"] == 2 else count(r["particles"])
    return f"1:{r['ratio']:,} ({count(r['particles'])})"


def difference_from(r: dict, ref: dict, lo: float = 0.8, hi: float = 2.5) -> float | None:
    """Largest |Z_r / Z_ref - 1| over the tabulated T in [lo, hi] that both runs reached (each
    run's fronts are stored as errors against the same Martin & Moyce table)."""
    a = {round(t, 3): e for t, e in zip(r["front_T"], r["front_error"])}
    b = {round(t, 3): e for t, e in zip(ref["front_T"], ref["front_error"])}
    d = [abs((1.0 + a[t]) / (1.0 + b[t]) - 1.0) for t in a if t in b and lo <= t <= hi]
    return max(d) if d else None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", help="JSON of benchmarks/gpu_suite.py")
    ap.add_argument("--out", default="docs/speed_accuracy.png")
    ap.add_argument("--title", default=None)
    ap.add_argument("--variant", metavar="JSON:LABEL", action="append", default=[],
                    help="runs of another suite (e.g. WARP_ASPH_BENCH_SOLVER='{\"chebyshev\": 0.9}'), drawn hollow and dashed as LABEL")
    args = ap.parse_args(argv)
    doc = json.loads(Path(args.results).read_text())
    runs = [r for r in doc["runs"] if r.get("status") == "ok"]
    for spec in args.variant:
        path, _, tag = spec.partition(":")
        for r in json.loads(Path(path).read_text())["runs"]:
            if r.get("status") == "ok":
                runs.append(dict(r, kind=r["kind"] + "+" + (tag or Path(path).stem)))
    fig, (ax1, ax3, ax2) = plt.subplots(1, 3, figsize=(18, 5.2))
    uni2 = [r for r in runs if r["kind"] == "2d_uniform" and r.get("front_T")]
    ref = min(uni2, key=lambda r: r["spacing"]) if uni2 else None
    style = {
        "2d_uniform": dict(color="#1f77b4", marker="o", ls="-"),
        "2d_adaptive": dict(color="#d62728", marker="s", ls="none"),
        "3d_uniform": dict(color="#2ca02c", marker="^", ls="-"),
        "3d_adaptive": dict(color="#9467bd", marker="D", ls="none"),
    }
    names = {"2d_uniform": "2-D uniform", "2d_adaptive": "2-D adaptive", "3d_uniform": "3-D uniform", "3d_adaptive": "3-D adaptive"}
    for kind in sorted({r["kind"] for r in runs if "+" in r["kind"]}):
        base, tag = kind.split("+", 1)
        style[kind] = dict(style[base], mfc="none", ls="--" if style[base]["ls"] == "-" else "none")
        names[kind] = f"{names[base]}, {tag}"
    for kind, st in style.items():
        rs = sorted((r for r in runs if r["kind"] == kind), key=lambda r: r["wall_s_per_sim_s"])
        if not rs:
            continue
        x = [r["wall_s_per_sim_s"] for r in rs]
        if kind.startswith("2d"):
            y = [100 * r["front_error_worst_08_25"] for r in rs]
            ax1.plot(x, y, label=names[kind], ms=7, **st)
            for r, xi, yi in zip(rs, x, y) if "+" not in kind else ():  # a variant's points: unlabelled
                ax1.annotate(label(r), (xi, yi), textcoords="offset points", xytext=(5, 4), fontsize=7)
            if ref is not None:
                pts = [(xi, 100 * d, r) for r, xi in zip(rs, x) if r is not ref and (d := difference_from(r, ref)) is not None]
                if pts:
                    ax3.plot([p[0] for p in pts], [p[1] for p in pts], label=names[kind], ms=7, **st)
                    for xi, yi, r in pts if "+" not in kind else ():
                        ax3.annotate(label(r), (xi, yi), textcoords="offset points", xytext=(5, 4), fontsize=7)
        y2 = [100 * r["avg_density_error"] for r in rs]
        ax2.plot(x, y2, label=names[kind], ms=7, **st)
        for r, xi, yi in zip(rs, x, y2) if kind.startswith("3d") and "+" not in kind else ():  # 2-D points: labelled in panel 1
            ax2.annotate(label(r), (xi, yi), textcoords="offset points", xytext=(5, 4), fontsize=7)
    for ax in (ax1, ax3, ax2):
        ax.set_xscale("log")
        ax.set_xlabel("wall seconds per simulated second")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    ax1.set_ylabel("worst surge-front error vs Martin & Moyce, 0.8 <= T <= 2.5 [%]")
    ax1.set_title("2-D dam break: accuracy of the front", fontsize=10)
    if ref is not None:
        ax3.set_ylabel(f"largest front difference from uniform dx {ref['spacing'] * 1000:.3g} mm [%]")
        ax3.set_xlim(ax1.get_xlim())
        ax3.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax3.set_title("2-D dam break: front against the finest uniform run, 0.8 <= T <= 2.5", fontsize=10)
    ax2.set_ylabel("average density error [%]")
    ax2.set_title(f"average density error (tolerance {100 * doc.get('tolerance', 0.001):g} %; 3-D: over the timed steps)", fontsize=10)
    quick = " (--quick sizes)" if doc.get("quick") else ""
    fig.suptitle(args.title or f"Speed against accuracy, warp_asph dam breaks on {device_label(doc)}{quick}", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    print(out)


if __name__ == "__main__":
    main()
