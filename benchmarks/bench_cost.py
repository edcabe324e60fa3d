"""Cost that grows with the work (issue 16): long takes, crowds of far spheres, and
the whole ``apply`` against a straightforward libigl single pass.

Every shot here is generated in a temporary folder from a shared one
(``scripts/longtake.py``); nothing is written to the repository or to the shared
data. Every row runs ``usdlattice apply`` (or the reference) in a fresh process;
peak RSS is that process's own (``os.wait4``).

Run alone: ``.venv/bin/python benchmarks/bench_cost.py`` (``--quick``: fewer rows);
``make bench`` runs it after the other tables.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / ".." / "shared" / "data" / "shots"
sys.path.insert(0, str(ROOT / "scripts"))


def run_rss(cmd):
    """Wall time (s) and peak RSS (MB) of one fresh process (reaped with ``os.wait4``, so
    the RSS is its own); raises on failure."""
    t0 = time.perf_counter()
    with open(os.devnull, "w") as null:
        p = subprocess.Popen(cmd, stdout=null, stderr=subprocess.PIPE)
        _, status, ru = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        err = p.stderr.read().decode(errors="replace")
        p.returncode = os.waitstatus_to_exitcode(status)
    if p.returncode:
        raise RuntimeError(f"{' '.join(map(str, cmd))}: {err.strip()[-400:]}")
    return wall, ru.ru_maxrss / 1024.0


def apply(shot: Path, out: Path, extra=()):
    """One fresh-process ``usdlattice apply``: wall, peak RSS and its report's skeleton."""
    rep = out / f"{shot.stem}.json"
    cmd = [sys.executable, "-m", "usdlattice", "apply", str(shot), "--out", str(out),
           "--report", str(rep), "--quiet", "--force", "--jobs", "1"]
    wall, rss = run_rss(cmd)
    r = json.loads(rep.read_text())
    return {"wall": wall, "rss": rss, "sk": r["skeletons"][0], "total": r["timings_s"]["total"],
            "open": r["timings_s"].get("open", 0.0),
            "deformed": out / f"{shot.stem}.deformed.usda"}


def runs_of(shots_outs, runs: int):
    """``runs`` fresh-process applies of every ``(shot, out, extra)``, interleaved round by
    round (so a slow spell of the shared machine hits every row alike), after one
    unmeasured apply of each (the first process on a newly written shot ran 30-45 % slower
    in process than the next ones). Returns, per shot, the median-wall run's dict plus
    ``walls``/``totals`` (every run)."""
    for shot, out, extra in shots_outs:
        apply(shot, out, extra)
    got = [[] for _ in shots_outs]
    for _ in range(runs):
        for k, (shot, out, extra) in enumerate(shots_outs):
            got[k].append(apply(shot, out, extra))
    return [_median_run(rs) for rs in got]


def _median_run(rs):
    walls = [r["wall"] for r in rs]
    i = int(np.argsort(walls)[(len(walls) - 1) // 2])
    r = dict(rs[i])
    r["walls"], r["totals"] = walls, [x["total"] for x in rs]
    r["wall"], r["total"] = float(np.median(walls)), float(np.median(r["totals"]))
    r["work"] = float(np.median([x["total"] - x["open"] for x in rs]))
    r["opens"] = [x["open"] for x in rs]
    r["obstacles"] = [x["sk"]["timings_s"].get("obstacles", 0.0) for x in rs]
    r["rss"] = max(x["rss"] for x in rs)
    return r


def joints(path):
    from usdlattice.usd import read

    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    (sk, an), = read.select_skeletons(st, str(path))
    return read.read_skeleton(st, info, sk, an).motion.positions


def _row(name, frames, r, base=None):
    sk = r["sk"]
    pen = sk["penetration_m"]
    ratio = f"{r['wall'] / base['wall']:.2f}" if base else "1"
    return (f"| {name} | {frames} | {sk['lattice'].get('windows', 1)} | {sk['iterations']} | "
            f"{r['wall']:.2f} | {min(r['walls']):.2f}–{max(r['walls']):.2f} | {ratio} | "
            f"{r['total']:.2f} | {1000 * r['total'] / frames:.2f} | "
            f"{1000 * r['work'] / frames:.2f} | "
            f"{r['rss']:.0f} | {100 * pen['before']['max']:.1f} → {100 * pen['after']['max']:.2f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true",
                    help="frames rows up to 8x only, no dense take, reference on two shots, "
                         "one run per row unless --runs")
    ap.add_argument("--runs", type=int, default=None,
                    help="fresh-process runs per row, interleaved; medians (default 3, "
                         "--quick 1)")
    a = ap.parse_args(argv)
    runs = a.runs or (1 if a.quick else 3)
    from longtake import write_far_spheres, write_repeated

    walk = SHOTS / "walk_still_sphere.usda"
    kick = SHOTS / "kick_two_spheres.usda"
    if not walk.is_file():
        print("(../shared/data/shots absent: cost tables skipped)")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        print("## Cost with the work (fresh processes, `--jobs 1`)\n")
        print("Generated from the shared shots by `scripts/longtake.py` in a temporary folder; "
              f"one unmeasured run, then {runs} run(s) per row, interleaved round by round; "
              "wall and in-process total "
              "are medians; ratio = median wall over the first row's of its group; per frame "
              "= median in-process total over frames; peak RSS the largest of the runs.\n")
        print("| shot | frames | windows | iterations | wall (s) | wall range (s) | ratio "
              "| in-process (s) | per frame (ms) | per frame without `open` (ms) "
              "| peak RSS (MB) | pen. max before → after (cm) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        reps = (1, 2, 4, 8) if a.quick else (1, 2, 4, 8, 16)
        shots = [(write_repeated(walk, tmp / f"walk_x{k}.usda", k), tmp / f"o_walk{k}", ())
                 for k in reps]
        rows = runs_of(shots, runs)
        for k, r in zip(reps, rows):
            print(_row(f"walk ×{k}", r["sk"]["frames"], r, rows[0] if k > 1 else None),
                  flush=True)
        per_frame = [1000 * r["total"] / r["sk"]["frames"] for r in rows]
        per_work = [1000 * r["work"] / r["sk"]["frames"] for r in rows]
        if not a.quick:
            single = write_repeated(walk, tmp / "dense_x1.usda", 1, (46, 148))
            dense = write_repeated(walk, tmp / "dense_x32.usda", 32, (46, 148))
            r1, r32 = runs_of([(single, tmp / "o_d1", ()), (dense, tmp / "o_d32", ())], runs)
            print(_row("walk 46–148 ×1", r1["sk"]["frames"], r1), flush=True)
            print(_row("walk 46–148 ×32", r32["sk"]["frames"], r32, r1), flush=True)
        far = write_far_spheres(kick, tmp / "kick_far.usda", n=5000, min_dist=3.0)
        # the pair whose ratio is a goal: at least 5 rounds (7 s each), the shared machine's
        # noise is as large as the difference
        n_kick = runs if a.quick else max(runs, 5)
        r2, rf = runs_of([(kick, tmp / "o_k2", ()), (far, tmp / "o_kf", ())], n_kick)
        print(_row("kick, 2 spheres", r2["sk"]["frames"], r2), flush=True)
        print(_row("kick, 2 + 5000 far spheres", rf["sk"]["frames"], rf, r2), flush=True)
        dev = float(np.abs(joints(r2["deformed"]) - joints(rf["deformed"])).max())
        rounds = [f / t for f, t in zip(rf["walls"], r2["walls"])]
        lo_f, hi_f = min(per_frame), max(per_frame)
        lo_w, hi_w = min(per_work), max(per_work)
        print(f"\nCost per frame, walk ×1 → ×{reps[-1]} ({rows[0]['sk']['frames']} → "
              f"{rows[-1]['sk']['frames']} frames, medians of {runs}): in-process total "
              f"{lo_f:.2f}–{hi_f:.2f} ms, largest over smallest {hi_f / lo_f:.2f}; without the "
              f"report's `open` stage (opening the stage, "
              f"{min(r['open'] for r in rows):.2f}–{max(r['open'] for r in rows):.2f} s) "
              f"{lo_w:.2f}–{hi_w:.2f} ms, largest over smallest {hi_w / lo_w:.2f} "
              "(goal: flat within 25 %).")
        ob2, obf = (float(np.median(r["obstacles"])) for r in (r2, rf))
        op2, opf = (float(np.median(r["opens"])) for r in (r2, rf))
        print(f"\nKick with 5000 far spheres vs its 2-sphere twin ({n_kick} rounds): "
              f"{rf['wall'] / r2['wall']:.2f}× (median walls; per round "
              f"{', '.join(f'{x:.2f}' for x in rounds)}; goal ≤ 1.3×); joints differ by "
              f"{dev:.1e} m at most (goal ≤ 1e-6 m). In-process, median: the obstacles stage "
              f"{ob2:.3f} → {obf:.3f} s, the stage open {op2:.3f} → {opf:.3f} s.\n")

        print("## Whole `apply` against a straightforward libigl single pass\n")
        print("`benchmarks/igl_reference.py`: the paper's pass as a user would write it (pxr "
              "reads per frame, per-frame constraint loops, `igl.arap`, a per-frame refit, "
              "the rotations written back); both in fresh processes (process start and "
              f"imports counted for both), one unmeasured run then {runs} run(s) each, "
              "reference and `apply` "
              "alternating; medians.\n")
        print("| shot | reference (s) | reference pen. after (cm) | `apply` (s) "
              "| `apply` pen. after (cm) | ratio | worst round |")
        print("|---|---|---|---|---|---|---|")
        shots = sorted(SHOTS.glob("*.usda"))
        if a.quick:
            shots = [walk, kick]
        for shot in shots:
            ref_out = tmp / f"ref_{shot.stem}.usda"
            ref_cmd = [sys.executable, str(ROOT / "benchmarks" / "igl_reference.py"), str(shot),
                       str(ref_out)]
            t_ref, ours = [], []
            run_rss(ref_cmd)                 # unmeasured, as for the rows above
            apply(shot, tmp / f"o_{shot.stem}")
            for _ in range(runs):
                t, _ = run_rss(ref_cmd)
                t_ref.append(t)
                ours.append(apply(shot, tmp / f"o_{shot.stem}"))
            ev = subprocess.run([sys.executable, "-m", "usdlattice", "evaluate", str(shot),
                                 str(ref_out), "--json"], capture_output=True, text=True)
            ref_pen = json.loads(ev.stdout)["skeletons"][0]["penetration_m"]["after"]["max"] \
                if ev.returncode == 0 else float("nan")
            r = _median_run(ours)
            ratios = [o["wall"] / t for o, t in zip(ours, t_ref)]
            print(f"| {shot.stem} | {np.median(t_ref):.2f} | {100 * ref_pen:.1f} | "
                  f"{r['wall']:.2f} | {100 * r['sk']['penetration_m']['after']['max']:.2f} | "
                  f"{r['wall'] / np.median(t_ref):.2f} | {max(ratios):.2f} |", flush=True)
        _startup_table(walk, tmp, runs)
    return 0


def _startup_table(shot: Path, tmp: Path, runs: int):
    """What a fresh process costs before any work: the interpreter, the libraries, and
    everything ``apply`` imports before its clock starts (``usdlattice.apply.preload``)."""
    pxr = "from pxr import Usd, UsdGeom, UsdSkel, Sdf, Gf, Vt"
    rows = {"python -c pass": "pass",
            "import numpy": "import numpy",
            "numpy + pxr (Usd, UsdGeom, UsdSkel, Sdf, Gf, Vt)": f"import numpy; {pxr}",
            "the reference's libraries: numpy + pxr + igl": f"import numpy, igl; {pxr}",
            "`apply`'s libraries: numpy + pxr + scipy.linalg + scipy.sparse":
                f"import numpy, scipy.linalg, scipy.sparse; {pxr}",
            "everything `apply` imports before its clock (usdlattice.cli, apply.preload())":
                "import usdlattice.cli, usdlattice.apply; usdlattice.apply.preload()"}
    n = max(runs, 3)
    got = {k: [] for k in rows}
    for _ in range(n):
        for k, code in rows.items():
            got[k].append(run_rss([sys.executable, "-c", code])[0])
    print(f"\nFresh-process floor on this machine (wall, median of {n}):\n")
    print("| process | wall (s) |")
    print("|---|---|")
    for k, v in got.items():
        print(f"| {k} | {np.median(v):.2f} |")
    print()


if __name__ == "__main__":
    sys.exit(main())
