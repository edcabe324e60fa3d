"""Run both methods on every shared shot and print a markdown table (README figures).

    .venv/bin/python scripts/compare_methods.py [--shots DIR] [--solver ours|igl]

Each row comes from ``usdlattice apply --report`` on one shot, with
``--body-radius 0.08``; nothing is edited by hand.
"""
import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from usdlattice.cli import main as cli

ROOT = Path(__file__).resolve().parents[1]


def run(shot, method, solver, out):
    report = out / f"{shot.stem}.{method}.json"
    t0 = time.perf_counter()
    rc = cli(["apply", str(shot), "--out", str(out / method), "--report", str(report), "--quiet",
              "--method", method, "--solver", solver, "--body-radius", "0.08", "--body", "capsules"])
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"apply failed on {shot}")
    return json.loads(report.read_text())["skeletons"][0], wall


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--shots", default=str(ROOT / ".." / "shared" / "data" / "shots"))
    p.add_argument("--solver", default="ours")
    a = p.parse_args(argv)
    shots = sorted(Path(a.shots).glob("*.usda"))
    if not shots:
        print(f"no shots under {a.shots}", file=sys.stderr)
        return 1
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for shot in shots:
            for method in ("paper", "default"):
                sk, wall = run(shot, method, a.solver, out)
                m = sk["metrics"]
                pen = sk["penetration_m"]
                removed = 1 - pen["after"]["sum"] / pen["before"]["sum"] if pen["before"]["sum"] else 0
                rows.append((shot.stem, method, pen["before"]["sum"], pen["after"]["sum"], removed,
                             pen["before"]["max"], pen["after"]["max"], pen["after"]["frames"],
                             m["foot_slip_m"]["max"], m["idle_displacement_m"]["mean"],
                             m["acceleration_ratio"], m["bone_length_change"]["max_relative"],
                             sk["iterations"], wall, m["plant_shift_m"]["max"]))
    print("| shot | method | pen. sum before → after (m) | removed | pen. max before → after (cm) "
          "| frames > 5 mm after | foot slip max (cm) | plant shift max (cm) | idle disp. (mm) "
          "| accel. ratio | bone Δ (rel) | iterations | wall (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]:.3f} → {r[3]:.3f} | {100 * r[4]:.0f} % | "
              f"{100 * r[5]:.1f} → {100 * r[6]:.1f} | {r[7]} | {100 * r[8]:.2f} | "
              f"{100 * r[14]:.2f} | {1000 * r[9]:.2f} | "
              f"{r[10]:.3f} | {r[11]:.1e} | {r[12]} | {r[13]:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
