"""Stress the default method beyond the shared shots: spheres beside every body part.

    .venv/bin/python scripts/stress.py [--motions DIR] [--depth 0.06 0.12] [--radius 0.2]
                                       [--parts hand head chest hips knee foot] [--json FILE]

For each shared motion (``../shared/data/motions``) and each body part, a still
sphere is placed beside the part at the middle frame of the clip: on the side
away from the body's centre (horizontally), so close that the joint's capsule
(r = 0.08 m) penetrates it by ``depth``. A moving case brings the sphere in from
0.6 m farther out to that spot and takes it away again, over one second.

Each case is a small stage in a temporary folder that sublayers the motion
untouched (as the shared shots do); ``usdlattice apply --report`` runs on it and
the table lists what the report measured: penetration before/after, foot slip,
idle displacement, acceleration ratio and iterations. Nothing is edited by hand;
the cases are deterministic.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from usdlattice.cli import main as cli  # noqa: E402
from samplegen import write_sphere_shot  # noqa: E402

MOTIONS = ROOT / ".." / "shared" / "data" / "motions"
#: Body part -> name fragments (lower case) of the joint, first match wins.
PARTS = {
    "hand": ["hand_l", "lefthand", "arm_joint_l__2_"],
    "elbow": ["lowerarm_l", "leftforearm", "arm_joint_l__3_"],
    "head": ["head", "neck_joint_2"],
    "chest": ["chest", "spine1", "torso_joint_3"],
    "hips": ["hips", "torso_joint_1"],
    "knee": ["lowerleg_l", "leftleg", "leg_joint_l_2"],
    "foot": ["foot_l", "leftfoot", "leg_joint_l_3"],
}
BODY_R = 0.08


def _motion(path):
    from usdlattice.usd import read

    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    (sk, an), = read.select_skeletons(st, str(path))
    sd = read.read_skeleton(st, info, sk, an)
    return sd, info


def _joint(names, part):
    low = [n.split("/")[-1].lower() for n in names]
    for frag in PARTS[part]:
        for j, n in enumerate(low):
            if n == frag or n.endswith(frag):
                return j
    return None


def _stage(motion_path, info, out, name, centres, times, radius_m):
    """Write a shot stage: the motion sublayered, one sphere (meters -> stage units)."""
    return write_sphere_shot(out / f"{name}.usda", motion_path, info, centres, radius_m, times)


def cases(motions, parts, depths, radius):
    paths = sorted(p for p in Path(motions).iterdir() if p.suffix in (".usda", ".usdc", ".usdz"))
    for mp in paths:
        try:
            sd, info = _motion(mp)
        except Exception:  # noqa: BLE001 - not a single-skeleton clip: not a stress source
            continue
        m = sd.motion
        if m.n_frames < 10:
            continue
        P = m.positions  # (F,J,3) meters, stage axes
        up = m.up
        F = P.shape[0]
        f = F // 2
        centre = P[f].mean(axis=0)
        for part in parts:
            j = _joint(m.joints, part)
            if j is None:
                continue
            x = P[f, j]
            side = x - centre
            side[up] = 0.0
            if np.linalg.norm(side) < 1e-6:
                side = np.zeros(3)
                side[(up + 1) % 3] = 1.0
            side /= np.linalg.norm(side)
            for depth in depths:
                c = x + side * (radius + BODY_R - depth)
                yield (mp, info, f"{mp.stem}_{part}_d{int(round(depth * 100))}_still",
                       [c], None)
                # moving: the sphere comes in from 0.6 m further out and leaves again
                secs = m.times / float(m.tcps)
                t0 = secs[f]
                ts, cs = [], []
                for dt in (-0.5, -0.25, 0.0, 0.25, 0.5):
                    k = int(np.argmin(np.abs(secs - (t0 + dt))))
                    ts.append(float(m.times[k]))
                    cs.append(c + side * 0.6 * abs(dt) / 0.5)
                yield (mp, info, f"{mp.stem}_{part}_d{int(round(depth * 100))}_moving", cs, ts)


def run(stage, out):
    report = out / (stage.stem + ".json")
    rc = cli(["apply", str(stage), "--out", str(out / stage.stem), "--report", str(report),
              "--quiet", "--force"])
    if rc != 0:
        return None
    return json.loads(report.read_text())["skeletons"][0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", default=str(MOTIONS))
    ap.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    ap.add_argument("--depth", nargs="+", type=float, default=[0.06, 0.12])
    ap.add_argument("--radius", type=float, default=0.2)
    ap.add_argument("--json", help="also write the rows as JSON")
    a = ap.parse_args(argv)
    rows = []
    print("| case | pen. max before → after (cm) | foot slip max (cm) | idle disp. max (mm) "
          "| accel. ratio | iterations | notes |")
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for mp, info, name, cs, ts in cases(a.motions, a.parts, a.depth, a.radius):
            stage = _stage(mp, info, tmp, name, cs, ts, a.radius)
            sk = run(stage, tmp)
            if sk is None:
                print(f"| {name} | error | | | | | |")
                continue
            pm = sk["penetration_m"]
            me = sk["metrics"]
            row = {"case": name, "pen_before_cm": 100 * pm["before"]["max"],
                   "pen_after_cm": 100 * pm["after"]["max"],
                   "foot_slip_cm": 100 * me["foot_slip_m"]["max"],
                   "idle_mm": 1000 * me["idle_displacement_m"]["max"],
                   "accel": me["acceleration_ratio"], "iterations": sk["iterations"],
                   "notes": len(sk["notes"])}
            rows.append(row)
            print(f"| {name} | {row['pen_before_cm']:.1f} → {row['pen_after_cm']:.1f} "
                  f"| {row['foot_slip_cm']:.2f} | {row['idle_mm']:.2f} | {row['accel']:.3f} "
                  f"| {row['iterations']} | {'best effort' if row['notes'] else ''} |", flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
