"""Benchmark the lattice ARAP backends: ours (usdlattice.solve.arap_grid) against libigl.

Run ``python benchmarks/bench_arap.py`` (``--quick`` skips libigl on the large
lattice, which takes about a minute). Prints a markdown table: median wall time
of precompute and of one solve (10 local/global iterations), the speed-up, the
largest deviation from libigl as a fraction of the lattice diagonal, and the peak
RSS of a separate process that runs only our solver on the lattice.

``--reference FILE`` also times another version of ``usdlattice/solve/arap_grid.py``
(e.g. ``git show HEAD~1:usdlattice/solve/arap_grid.py > /tmp/old.py``) in the same run,
interleaved with ours, for a before/after comparison on a noisy machine.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from usdlattice.solve.arap import precompute  # noqa: E402
from usdlattice.solve.lattice import Lattice  # noqa: E402

ITERATIONS = 10
SHAPES = [(7, 29, 19), (10, 10, 18), (9, 14, 18), (30, 60, 40)]
#: Lattice used for the memory target (~100k vertices), ours only.
MEMORY_SHAPE = (40, 60, 42)
BIG = 20_000  # vertex count above which fewer repetitions are used


def setup(shape, n_pull=6, pull=0.2, seed=0):
    """Lattice with the bottom layer pinned and a few interior vertices pulled.

    Returns
    -------
    V : (n,3) float
    T : (m,4) int
    fixed : (k,) int
    bc : (k,3) float
    """
    lat = Lattice(origin=np.zeros(3), h=0.1, shape=tuple(shape), up=1)
    V = lat.vertices()
    T = lat.tets()
    rng = np.random.default_rng(seed)
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in lat.shape], indexing="ij"),
                   axis=-1).reshape(-1, 3)
    lo = np.asarray(lat.shape) // 4
    hi = np.asarray(lat.shape) - lo - 1
    inner = np.flatnonzero(np.all((ijk >= np.maximum(lo, 1)) & (ijk <= hi), axis=1))
    pulled = rng.choice(inner, n_pull, replace=False)
    d = rng.normal(size=(n_pull, 3))
    d *= pull / np.linalg.norm(d, axis=1)[:, None]
    bottom = lat.bottom()
    fixed = np.concatenate([bottom, pulled])
    bc = np.concatenate([V[bottom], V[pulled] + d])
    return V, T, fixed, bc


def _make(solver):
    """``(V, T, fixed) -> solver object``: "igl", "ours" or a loaded module."""
    if isinstance(solver, str):
        return lambda V, T, fixed: precompute(V, T, fixed, solver=solver, iterations=ITERATIONS)
    return lambda V, T, fixed: solver.GridArap(V, T, fixed, ITERATIONS)


def measure(solvers, shape, repeats):
    """Median precompute and solve times (s), the last result, and the total
    time of every run, per solver.

    Several solvers are run interleaved (one repetition of each in turn), so that
    the load of a shared machine affects them alike; :func:`paired_ratio` compares
    the runs of one round.
    """
    V, T, fixed, bc = setup(shape)
    make = {k: _make(v) for k, v in solvers.items()}
    pre = {k: [] for k in solvers}
    sol = {k: [] for k in solvers}
    U = {}
    for k in solvers:  # one unmeasured round: first-call costs (caches, BLAS set-up)
        make[k](V, T, fixed).solve(bc)
    for _ in range(repeats):
        for k in solvers:
            t0 = time.perf_counter()
            s = make[k](V, T, fixed)
            t1 = time.perf_counter()
            U[k] = s.solve(bc)
            t2 = time.perf_counter()
            pre[k].append(t1 - t0)
            sol[k].append(t2 - t1)
            del s
    return {k: (statistics.median(pre[k]), statistics.median(sol[k]), U[k],
                [p + q for p, q in zip(pre[k], sol[k])]) for k in solvers}, V


def paired_ratio(slow, fast):
    """Median and smallest of ``slow[i] / fast[i]`` over rounds (totals of one round)."""
    r = [a / b for a, b in zip(slow, fast)]
    return statistics.median(r), min(r)


def load_reference(path):
    """Import another version of ``usdlattice/solve/arap_grid.py`` as a module."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("usdlattice.solve._arap_grid_reference", path)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "usdlattice.solve"  # its relative imports: the current factor and polar modules
    spec.loader.exec_module(mod)
    return mod


def peak_rss_mb():
    """Peak resident set of this process (MB).

    ``VmHWM`` from /proc (a fresh count after exec); ``ru_maxrss`` elsewhere,
    which on Linux can include the parent's size at fork time.
    """
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child(shape):
    """Run ours once on ``shape`` and print timings and peak RSS (JSON)."""
    V, T, fixed, bc = setup(shape)
    base = peak_rss_mb()
    t0 = time.perf_counter()
    s = precompute(V, T, fixed, solver="ours", iterations=ITERATIONS)
    t1 = time.perf_counter()
    s.solve(bc)
    t2 = time.perf_counter()
    print(json.dumps({"pre": t1 - t0, "solve": t2 - t1, "rss_mb": peak_rss_mb(),
                      "rss_before_mb": base}))


def isolated(shape):
    """Peak RSS (MB) of a fresh process running ours on ``shape``."""
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--child",
                          "x".join(map(str, shape))], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def fmt(x, digits=3):
    return "-" if x is None else f"{x:.{digits}f}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip libigl on 30x60x40")
    ap.add_argument("--repeats", type=int, default=9, help="runs per small case")
    ap.add_argument("--shapes", help="only these lattices, e.g. 10x10x18,7x29x19")
    ap.add_argument("--reference", metavar="FILE",
                    help="another arap_grid.py to time in the same run (before/after)")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(tuple(int(v) for v in args.child.split("x")))
        return 0
    ref = load_reference(args.reference) if args.reference else None

    rows = []
    shapes = SHAPES if not args.shapes else [tuple(int(v) for v in x.split("x"))
                                             for x in args.shapes.split(",")]
    for shape in shapes:
        n = int(np.prod(shape))
        big = n > BIG
        solvers = {"ours": "ours"}
        if ref is not None:
            solvers["ref"] = ref
        if not big:
            solvers["igl"] = "igl"  # interleaved with ours, round by round
        res, V = measure(solvers, shape, 3 if big else args.repeats)
        if big and not args.quick:
            res.update(measure({"igl": "igl"}, shape, 1)[0])
        po, so, Uo, to = res["ours"]
        pr = res["ref"][0] + res["ref"][1] if ref is not None else None
        pi = si = dev = ratio = None
        if "igl" in res:
            pi, si, Ui, ti = res["igl"]
            dev = float(np.linalg.norm(Uo - Ui, axis=1).max()
                        / np.linalg.norm(V.max(0) - V.min(0)))
            # small lattices: median and worst of the per-round ratios; the big
            # one: libigl once against the median of ours
            ratio = paired_ratio(ti, to) if not big else ((pi + si) / (po + so),) * 2
        rss = isolated(shape)["rss_mb"] if big else None
        rows.append((shape, n, po, so, pi, si, ratio, dev, rss, pr))
        print(f"done {shape}", file=sys.stderr, flush=True)
    mem = isolated(MEMORY_SHAPE)

    print(f"ARAP, {ITERATIONS} iterations, bottom layer pinned + 6 interior vertices "
          f"pulled 0.2 m; h = 0.1 m; median wall seconds; {os.cpu_count()} cores")
    print()
    ref_cols = " | reference total | ours vs reference" if ref is not None else ""
    print("| lattice | vertices | ours pre | ours solve | ours total | igl pre | igl solve "
          "| igl total | speed-up (median) | speed-up (worst round) | max dev / diag "
          "| ours peak RSS MB" + ref_cols + " |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---" + ("|---|---" if ref else "") + "|")
    for shape, n, po, so, pi, si, ratio, dev, rss, pr in rows:
        it = None if pi is None else pi + si
        r_med, r_min = ratio if ratio is not None else (None, None)
        extra = f" | {fmt(pr)} | {fmt(pr / (po + so), 1)}" if ref is not None else ""
        print(f"| {'x'.join(map(str, shape))} | {n} | {fmt(po)} | {fmt(so)} | {fmt(po + so)} "
              f"| {fmt(pi)} | {fmt(si)} | {fmt(it)} | {fmt(r_med, 1)} | {fmt(r_min, 1)} "
              f"| {'-' if dev is None else f'{dev:.1e}'} | {fmt(rss, 0)}{extra} |")
    print(f"| {'x'.join(map(str, MEMORY_SHAPE))} | {int(np.prod(MEMORY_SHAPE))} "
          f"| {fmt(mem['pre'])} | {fmt(mem['solve'])} | {fmt(mem['pre'] + mem['solve'])} "
          f"| - | - | - | - | - | - | {fmt(mem['rss_mb'], 0)}" + (" | - | -" if ref else "") + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
