#!/usr/bin/env python
"""Generate optimised split patterns (Winchenbach & Kolb 2021) -> assets/split_patterns.json.

For d = 2, 3 and n = 2..nmax children, minimise

    E = E_neighbour + E_child

(definitions in ``warp_asph/adaptivity/patterns.py``) for a parent of volume 1 at the
origin of a unit-spacing lattice, by Adam on the analytic gradient from several random
restarts (plus the two naive patterns, slightly jittered, as extra starts).  The centre
of mass is projected out of every step (the solver conserves it exactly), so every
pattern has its centre of mass at the parent; likewise children closer than MIN_SEP
(0.5) child spacings are pushed apart after every step, so that no two children merge.  The restart with the lowest *exact* E
(re-evaluated with ``pattern_energy`` on a neighbourhood that covers every child's
support) is kept.  Deterministic for a given --seed (each (d, n) has its own stream).

Positions are written in units of the parent support radius h_o, as 3-vectors
(z = 0 in 2-D), rounded to 6 digits (and re-centred before rounding).

    python scripts/make_split_patterns.py [--dims 2 3] [--nmax 32] [--restarts 12]
                                          [--iters 1000] [--seed 0] [--out PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from warp_asph.adaptivity.patterns import (  # noqa: E402
    ETA,
    EnergyModel,
    naive_pattern,
    neighbour_count,
    parent_density,
    pattern_energy,
    total_from_rms,
)

# children are started inside the ball that holds the parent's volume (area / volume 1)
BALL_RADIUS = {2: 1.0 / math.sqrt(math.pi), 3: (3.0 / (4.0 * math.pi)) ** (1.0 / 3.0)}
# lattice block used *during* optimisation: child supports reaching up to this far from
# the origin are exact (the final choice is re-evaluated exactly anyway)
REACH_MARGIN = 1.0
# children closer than MIN_SEP child spacings ((V_o / n)^(1/d)) are pushed apart after
# every step (a projection, like the centre-of-mass one).  Without it the energy happily
# merges children (two particles on one spot behave like one of double volume, which
# lowers E for some n) -- useless for a solver.  See separate() / the tests.
MIN_SEP = 0.5


def random_rotation(rng, d: int) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(d, d)))
    return q * np.sign(np.diag(r))


def random_start(rng, k: int, n: int, d: int) -> np.ndarray:
    """k random starts, cycling through three families:
    uniform clouds in a ball of radius 0.6..1.1 x BALL_RADIUS; the naive ring/shell at a
    random radius (0.25..0.7 lattice spacings); the naive child lattice.  The latter two
    are randomly rotated and jittered by 10 % of the child spacing."""
    eta = ETA[d]
    ring = naive_pattern(d, n, "ring")[:, :d] * eta / 0.5  # unit radius
    lat = naive_pattern(d, n, "lattice")[:, :d] * eta
    spacing = n ** (-1.0 / d)
    out = np.empty((k, n, d))
    for i in range(k):
        fam = i % 3
        if fam == 0:
            v = rng.normal(size=(n, d))
            v /= np.linalg.norm(v, axis=-1, keepdims=True)
            rad = rng.uniform(size=(n, 1)) ** (1.0 / d)
            out[i] = v * rad * BALL_RADIUS[d] * rng.uniform(0.6, 1.1)
            continue
        base = ring * rng.uniform(0.25, 0.7) if fam == 1 else lat
        out[i] = base @ random_rotation(rng, d).T + 0.1 * spacing * rng.normal(size=(n, d))
    return out


def separate(X: np.ndarray, rmin: float, sweeps: int = 4) -> np.ndarray:
    """Push pairs closer than rmin apart, symmetrically (keeps the centre of mass)."""
    n = X.shape[1]
    if n < 2:
        return X
    eye = np.eye(n, dtype=bool)
    for _ in range(sweeps):
        C = X[:, :, None, :] - X[:, None, :, :]
        r = np.sqrt((C * C).sum(-1))
        over = np.where(eye, 0.0, np.maximum(rmin - r, 0.0))
        if not over.any():
            break
        u = C / np.where(r > 1e-12, r, 1.0)[..., None]
        # coincident points: separate along a fixed, index-dependent direction
        dup = (r <= 1e-12) & ~eye
        if dup.any():
            dirs = np.sign(np.arange(n)[:, None] - np.arange(n)[None, :])[None, :, :, None]
            u = np.where(dup[..., None], dirs * np.eye(X.shape[2])[0], u)
        X = X + 0.5 * (over[..., None] * u).sum(axis=2)
    return X


def optimise(d: int, n: int, restarts: int, iters: int, seed: int, lr0: float = 0.05,
             min_sep: float = MIN_SEP):
    rng = np.random.default_rng([seed, d, n])
    eta = ETA[d]
    starts = [random_start(rng, restarts, n, d)]
    for kind in ("ring", "lattice"):  # naive patterns as extra starts, jittered off symmetry
        p = naive_pattern(d, n, kind)[:, :d] * eta
        starts.append((p + 1e-3 * rng.normal(size=p.shape))[None])
    X = np.concatenate(starts, axis=0)
    X -= X.mean(axis=1, keepdims=True)

    hjs = 0.5 * eta * (1.0 + n ** (-1.0 / d))
    model = EnergyModel(d, n, max(eta, hjs + REACH_MARGIN))
    rmin = min_sep * n ** (-1.0 / d)

    # Adam, cosine-decayed step (lattice units), centre of mass projected out
    lr1 = 2e-4
    b1, b2, eps = 0.9, 0.999, 1e-16
    m = np.zeros_like(X)
    v = np.zeros_like(X)
    for t in range(1, iters + 1):
        _, _, g = model(X)
        g -= g.mean(axis=1, keepdims=True)
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        mh = m / (1 - b1**t)
        vh = v / (1 - b2**t)
        lr = lr1 + 0.5 * (lr0 - lr1) * (1 + math.cos(math.pi * (t - 1) / max(iters - 1, 1)))
        X -= lr * mh / (np.sqrt(vh) + eps)
        X = separate(X, rmin)
        X -= X.mean(axis=1, keepdims=True)
    X = separate(X, rmin, sweeps=100)
    X -= X.mean(axis=1, keepdims=True)

    # exact re-evaluation, keep the best restart
    best = None
    for k in range(X.shape[0]):
        p = np.zeros((n, 3))
        p[:, :d] = X[k] / eta
        nb, ch = pattern_energy(d, p)
        e = total_from_rms(d, n, nb, ch)
        if best is None or e < best[0]:
            best = (e, p, nb, ch, k)
    return best


def round_pattern(p: np.ndarray, d: int) -> np.ndarray:
    p = p.copy()
    p[:, :d] -= p[:, :d].mean(axis=0)
    p = np.round(p, 6)
    p[:, d:] = 0.0
    return p + 0.0  # no negative zeros


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dims", type=int, nargs="+", default=[2, 3], choices=[2, 3])
    ap.add_argument("--nmax", type=int, default=32)
    ap.add_argument("--restarts", type=int, default=12, help="random restarts per (d, n) (+2 naive starts)")
    ap.add_argument("--iters", type=int, default=1000, help="Adam iterations")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=REPO / "assets" / "split_patterns.json")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    patterns, errors = {}, {}
    for d in args.dims:
        patterns[str(d)], errors[str(d)] = {}, {}
        rows = []
        rho, n_nbr = parent_density(d), neighbour_count(d)
        for n in range(2, args.nmax + 1):
            _, p, _, _, k = optimise(d, n, args.restarts, args.iters, args.seed)
            p = round_pattern(p, d)
            nb, ch = pattern_energy(d, p)  # of the stored (rounded) pattern
            nv = {}
            for kk in ("ring", "lattice"):
                nv[kk] = pattern_energy(d, naive_pattern(d, n, kk))
            kind = min(nv, key=lambda kk: total_from_rms(d, n, *nv[kk]))
            patterns[str(d)][str(n)] = p.tolist()
            raw = {}
            for key, (a, b) in (("", (nb, ch)), ("naive_", nv[kind])):
                raw[key + "E_neighbour"] = float(f"{(a * rho) ** 2 * n_nbr:.6e}")
                raw[key + "E_child"] = float(f"{(b * rho) ** 2 * n:.6e}")
            errors[str(d)][str(n)] = {
                "neighbour_rms": round(nb, 8),
                "child_rms": round(ch, 8),
                "naive_neighbour_rms": round(nv[kind][0], 8),
                "naive_child_rms": round(nv[kind][1], 8),
                "naive_kind": kind,
                "best_start": "random" if k < args.restarts else ("ring", "lattice")[k - args.restarts],
                **raw,
            }
            rows.append((n, nb, ch, nv[kind][0], nv[kind][1], kind))
        print(f"\nd = {d}  (RMS relative density error, 0.01 = 1 %; h = {ETA[d]} V^(1/{d}))")
        print(f"{'n':>3} | {'neighbour':>10} | {'child':>10} | {'naive nbr':>10} | {'naive child':>11} | naive")
        for n, nb, ch, nnb, nch, kind in rows:
            print(f"{n:>3} | {nb:10.3e} | {ch:10.3e} | {nnb:10.3e} | {nch:11.3e} | {kind}")
        sys.stdout.flush()

    out = {
        "format": 1,
        "eta": {"2": ETA[2], "3": ETA[3]},
        "kernel": "cubic_bspline_compact_support",
        "units": "parent support radius",
        "error_measure": "*_rms: RMS relative density error, sqrt(E_neighbour/|N(o)|)/(rho_o/rho_0) and "
        "sqrt(E_child/n)/(rho_o/rho_0); E_*: the raw sums of squares (V_o = 1, unit lattice)",
        "min_separation": f"{MIN_SEP} child spacings (V_o/n)^(1/d)",
        "generator": {"script": "scripts/make_split_patterns.py", "seed": args.seed,
                      "restarts": args.restarts, "iters": args.iters},
        "patterns": patterns,
        "errors": errors,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(out, f, separators=(",", ":"))
        f.write("\n")
    print(f"\nwrote {args.out} ({args.out.stat().st_size / 1024:.0f} KiB) in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
