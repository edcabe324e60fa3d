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
            "deformed": out / f"{shot.stem}.deformed.usda"}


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
            f"{r['wall']:.2f} | {ratio} | {r['total']:.2f} | {1000 * r['total'] / frames:.2f} | "
            f"{r['rss']:.0f} | {100 * pen['before']['max']:.1f} → {100 * pen['after']['max']:.2f} |")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true",
                    help="frames rows up to 8x only, no dense take, reference on two shots")
    a = ap.parse_args(argv)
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
              "ratio = wall over the first row of its group; per frame = in-process total "
              "over frames.\n")
        print("| shot | frames | windows | iterations | wall (s) | ratio | in-process (s) "
              "| per frame (ms) | peak RSS (MB) | pen. max before → after (cm) |")
        print("|---|---|---|---|---|---|---|---|---|---|")
        reps = (1, 2, 4, 8) if a.quick else (1, 2, 4, 8, 16)
        base = None
        for k in reps:
            shot = write_repeated(walk, tmp / f"walk_x{k}.usda", k)
            r = apply(shot, tmp / f"o_walk{k}")
            print(_row(f"walk ×{k}", r["sk"]["frames"], r, base), flush=True)
            base = base or r
        if not a.quick:
            single = write_repeated(walk, tmp / "dense_x1.usda", 1, (46, 148))
            dense = write_repeated(walk, tmp / "dense_x32.usda", 32, (46, 148))
            r1 = apply(single, tmp / "o_d1")
            print(_row("walk 46–148 ×1", r1["sk"]["frames"], r1), flush=True)
            r32 = apply(dense, tmp / "o_d32")
            print(_row("walk 46–148 ×32", r32["sk"]["frames"], r32, r1), flush=True)
        far = write_far_spheres(kick, tmp / "kick_far.usda", n=5000, min_dist=3.0)
        r2 = apply(kick, tmp / "o_k2")
        print(_row("kick, 2 spheres", r2["sk"]["frames"], r2), flush=True)
        rf = apply(far, tmp / "o_kf")
        print(_row("kick, 2 + 5000 far spheres", rf["sk"]["frames"], rf, r2), flush=True)
        dev = float(np.abs(joints(r2["deformed"]) - joints(rf["deformed"])).max())
        print(f"\nkick with 5000 far spheres vs its 2-sphere twin: joints differ by {dev:.1e} m "
              "at most.\n")

        print("## Whole `apply` against a straightforward libigl single pass\n")
        print("`benchmarks/igl_reference.py`: the paper's pass as a user would write it (pxr "
              "reads per frame, per-frame constraint loops, `igl.arap`, a per-frame refit, "
              "the rotations written back); both in fresh processes, same run.\n")
        print("| shot | reference (s) | reference pen. after (cm) | `apply` (s) "
              "| `apply` pen. after (cm) | ratio |")
        print("|---|---|---|---|---|---|")
        shots = sorted(SHOTS.glob("*.usda"))
        if a.quick:
            shots = [walk, kick]
        for shot in shots:
            ref_out = tmp / f"ref_{shot.stem}.usda"
            t_ref, _ = run_rss([sys.executable, str(ROOT / "benchmarks" / "igl_reference.py"),
                                str(shot), str(ref_out)])
            ev = subprocess.run([sys.executable, "-m", "usdlattice", "evaluate", str(shot),
                                 str(ref_out), "--json"], capture_output=True, text=True)
            ref_pen = json.loads(ev.stdout)["skeletons"][0]["penetration_m"]["after"]["max"] \
                if ev.returncode == 0 else float("nan")
            r = apply(shot, tmp / f"o_{shot.stem}")
            print(f"| {shot.stem} | {t_ref:.2f} | {100 * ref_pen:.1f} | {r['wall']:.2f} | "
                  f"{100 * r['sk']['penetration_m']['after']['max']:.2f} | "
                  f"{r['wall'] / t_ref:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
