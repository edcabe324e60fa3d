"""Stress the default method beyond the shared shots, as a new user would.

    .venv/bin/python scripts/stress.py [--quick] [--seed 14] [--cases N] [--motions DIR ...]
                                       [--json FILE]
    .venv/bin/python scripts/stress.py --compare BEFORE.json NOW.json

Every shared motion (``../shared/data/motions``, plus the Blender 5 export and CesiumMan
from ``../shared/data/usdskel``) gets, from one seeded random generator (deterministic):

- ``N`` single spheres (r 0.15-0.3 m) beside a random body part at a random frame, on a
  random horizontal side of it, 4-12 cm into its capsule (r 0.08 m); still, or
  sweeping through that spot at 1-2 m/s;
- a ball (r 0.2 m) at chest height on the walking path, for a character that travels
  (its hips move more than 1 m over the clip): where the chest is at a random frame;
- three of the single spheres at once.

Each case is a small stage in a temporary folder that sublayers the motion untouched
(penetration is the skinned mesh's where meshes are bound, as the report measures it);
``usdlattice apply --report`` runs on it and one row per case lists what the report
measured, and the seconds it took in the process. The summary counts the cases that meet
each bound of issue 14, and gives the cost per case; ``--quick`` runs
two motions, two cases each. ``--size K`` makes every case a toy or a giant: the shot's
``metersPerUnit`` is the motion's times ``K`` (the same numbers, a character ``K`` times
the size, and spheres with it), ``apply`` runs with no options (its defaults follow the
size), and the rows give lengths divided by ``K``, in the character's own terms.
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
sys.path.insert(0, str(ROOT / "scripts"))

from usdlattice.cli import main as cli  # noqa: E402
from samplegen import write_spheres_shot  # noqa: E402

DATA = ROOT / ".." / "shared" / "data"
MOTIONS = [DATA / "motions", DATA / "usdskel" / "blender_walk.usda",
           DATA / "usdskel" / "CesiumMan.usdz"]
#: Body part -> name fragments (lower case) of the joint, first match wins.
PARTS = {
    "hand": ["hand_l", "lefthand", "arm_joint_l__2_"],
    "elbow": ["lowerarm_l", "leftforearm", "arm_joint_l__3_"],
    "head": ["head", "neck_joint_2"],
    "chest": ["chest", "spine1", "torso_joint_3"],
    "hips": ["hips", "torso_joint_1"],
    "knee": ["lowerleg_l", "leftleg", "leg_joint_l_2"],
    "foot": ["foot_l", "leftfoot", "leg_joint_l_3"],
    "hand_r": ["hand_r", "righthand", "arm_joint_r__3_"],
    "knee_r": ["lowerleg_r", "rightleg", "leg_joint_r_2"],
}
BODY_R = 0.08
#: The bounds of issue 14: (row key, limit, "le" or "eq").
BOUNDS = {"penetration ≤ 1 cm": ("pen_after_cm", 1.0), "foot slide ≤ 1 cm": ("slip_cm", 1.0),
          "idle ≤ 5 mm": ("idle_mm", 5.0), "mean accel. ≤ 1.25×": ("accel", 1.25),
          "peak accel. ≤ 1.5×": ("peak_accel", 1.5), "fastest joint ≤ 1.5×": ("peak_speed", 1.5),
          "hinge reversals 0": ("hinge_frames", 0), "twist ≤ 30°": ("twist_deg", 30.0),
          "hips drop ≤ 10 cm": ("hips_drop_cm", 10.0)}
#: Issue 14's item 1 beyond the bounds it must show: every joint below the root within the
#: clip's own range of motion widened by --rom-margin (excess over 1 degree counted).
ALSO = {"range of motion + margin (excess ≤ 1°)": ("rom_deg", 1.0)}
#: Defects no TD would keep, in any case.
NEVER = {"reversed hinge": ("hinge_frames", 0), "pop > 2×": ("peak_accel", 2.0),
         "twist > 90°": ("twist_deg", 90.0), "stretched bone": ("bone_rel", 1e-4)}


def _motion(path):
    from usdlattice.usd import read

    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    (sk, an), = read.select_skeletons(st, str(path))
    return read.read_skeleton(st, info, sk, an), info


def _joint(names, part):
    low = [n.split("/")[-1].lower() for n in names]
    for frag in PARTS[part]:
        for j, n in enumerate(low):
            if n == frag or n.endswith(frag):
                return j
    return None


def _motion_paths(sources):
    out = []
    for s in map(Path, sources):
        if s.is_dir():
            out += sorted(p for p in s.iterdir() if p.suffix in (".usda", ".usdc", ".usdz"))
        elif s.exists():
            out.append(s)
    return out


def _horizontal(rng, up):
    a = rng.uniform(0, 2 * np.pi)
    d = np.zeros(3)
    h = [i for i in range(3) if i != up]
    d[h[0]], d[h[1]] = np.cos(a), np.sin(a)
    return d


def _single(rng, m, secs):
    """One random sphere beside a random part: (label, (centres, times, radius))."""
    P, up, F = m.positions, m.up, m.n_frames
    parts = [p for p in PARTS if _joint(m.joints, p) is not None]
    part = parts[int(rng.integers(len(parts)))]
    j = _joint(m.joints, part)
    f = int(rng.integers(int(0.1 * F), max(int(0.9 * F), int(0.1 * F) + 1)))
    side = _horizontal(rng, up)
    radius = float(rng.uniform(0.15, 0.3))
    depth = float(rng.uniform(0.04, 0.12))
    c = P[f, j] + side * (radius + BODY_R - depth)
    if rng.random() < 0.5:
        return f"{part}@{f}_d{depth * 100:.0f}_still", ([c], None, radius)
    speed = float(rng.uniform(1.0, 2.0))
    d = _horizontal(rng, up)
    ts, cs = [], []
    for dt in np.linspace(-0.5, 0.5, 5):
        k = int(np.argmin(np.abs(secs - (secs[f] + dt))))
        ts.append(float(m.times[k]))
        cs.append(c + d * speed * (secs[k] - secs[f]))
    return f"{part}@{f}_d{depth * 100:.0f}_sweep", (cs, ts, radius)


def cases(sources, n_single=4, seed=14, max_motions=None):
    """Yield ``(motion path, info, name, spheres)`` for every case, deterministically."""
    paths = _motion_paths(sources)[:max_motions]
    for mp in paths:
        try:
            sd, info = _motion(mp)
        except Exception:  # noqa: BLE001 - not a single-skeleton clip: not a stress source
            continue
        m = sd.motion
        if m.n_frames < 10:
            continue
        rng = np.random.default_rng([seed, sum(map(ord, mp.name))])
        secs = m.times / float(m.tcps)
        singles = [_single(rng, m, secs) for _ in range(n_single + 3)]
        for label, sph in singles[:n_single]:
            yield mp, info, f"{mp.stem}_{label}", [sph]
        chest = _joint(m.joints, "chest")
        hips = _joint(m.joints, "hips")
        if chest is not None and hips is not None:
            travel = m.positions[:, hips].copy()
            travel[:, m.up] = 0
            if np.linalg.norm(travel[-1] - travel[0]) > 1.0:
                f = int(rng.integers(int(0.3 * m.n_frames), int(0.7 * m.n_frames)))
                yield mp, info, f"{mp.stem}_ball_on_path@{f}", \
                    [([m.positions[f, chest]], None, 0.2)]
        yield mp, info, f"{mp.stem}_three_spheres", [s for _, s in singles[n_single:]]


def run(stage, out):
    report = out / (stage.stem + ".json")
    rc = cli(["apply", str(stage), "--out", str(out / stage.stem), "--report", str(report),
              "--quiet", "--force"])
    if rc != 0:
        return None
    return json.loads(report.read_text())["skeletons"][0]


def sized(info, spheres, k=1.0):
    """``(info, spheres)`` of a case ``k`` times the size: the shot's metersPerUnit times
    ``k`` over the same motion (its numbers read as ``k`` times the meters), and the
    spheres' centres and radii (meters) times ``k``, so the shot's numbers are unchanged."""
    if k == 1.0:
        return info, spheres
    from dataclasses import replace

    out = [([np.asarray(c, float) * k for c in cs], ts, r * k) for cs, ts, r in spheres]
    return replace(info, meters_per_unit=info.meters_per_unit * k), out


LENGTH_KEYS = ("pen_before_cm", "pen_after_cm", "slip_cm", "idle_mm", "idle_pose_mm", "hips_drop_cm")


def row_of(name, sk, k=1.0) -> dict:
    """One case's row; penetration is the skinned mesh's where meshes are bound (what a
    renderer draws), else the capsules' of the report. Lengths are divided by ``k`` (a
    case :func:`sized` by ``k``)."""
    me = sk["metrics"]
    pm = me.get("skin_penetration_m", sk["penetration_m"])
    pl = me["plausibility"]
    row = {"case": name, "pen_before_cm": 100 * pm["before"]["max"],
           "pen_after_cm": 100 * pm["after"]["max"], "slip_cm": 100 * me["foot_slip_m"]["max"],
           "idle_mm": 1000 * me["idle_displacement_m"]["mean"],
           "idle_pose_mm": 1000 * me["idle_displacement_m"]["pose_mean"],
           "accel": me["acceleration_ratio"],
           "peak_accel": pl["peak_acceleration_ratio"], "peak_speed": pl["peak_speed_ratio"],
           "hinge_frames": pl["hinge_reversal_frames"], "twist_deg": pl["twist_change_deg"]["max"],
           "rom_deg": pl["rom_excess_deg"]["max"], "hips_drop_cm": 100 * pl["hips_drop_m"],
           "bone_rel": me["bone_length_change"]["max_relative"], "iterations": sk["iterations"],
           "notes": len(sk["notes"]), "frames": sk["frames"],
           "heading_deg": pl.get("heading_change_deg", {}).get("max"),
           "kept": sk.get("edits", {}).get("kept", "as_it_stands"),
           "seconds": float(sum(sk["timings_s"].values()))}
    for key in LENGTH_KEYS:
        row[key] /= k
    return row


def summary(rows) -> list:
    """Lines: how many cases meet each bound, all of them, and the defects never allowed."""
    n = len(rows)
    lines = ["| bound | cases met |", "|---|---|"]
    ok_all = np.ones(n, bool)
    for label, (key, lim) in BOUNDS.items():
        ok = np.array([r[key] <= lim for r in rows], bool)
        ok_all &= ok
        lines.append(f"| {label} | {ok.sum()}/{n} ({100 * ok.mean():.0f} %) |")
    lines.append(f"| **all bounds** | {ok_all.sum()}/{n} ({100 * ok_all.mean():.0f} %) |")
    for label, (key, lim) in ALSO.items():
        ok = np.array([r.get(key, 0.0) <= lim for r in rows], bool)
        lines.append(f"| also: {label} | {ok.sum()}/{n} ({100 * ok.mean():.0f} %) |")
    for label, (key, lim) in NEVER.items():
        bad = sum(r[key] > lim for r in rows)
        lines.append(f"| never: {label} | {bad} case(s) |")
    return lines


def cost(rows) -> str:
    """One line: the seconds a case took in the process (its skeleton's stages, the runs
    the method tried included: the report's ``timings_s``), median and slowest, and per
    100 frames; rows of earlier ``--json`` files without them give an empty string."""
    t = np.array([r["seconds"] for r in rows if "seconds" in r])
    if not t.size:
        return ""
    f = np.array([r["frames"] for r in rows if "seconds" in r], float)
    per = 100.0 * t / np.maximum(f, 1.0)
    slow = rows[int(np.argmax([r.get("seconds", -1.0) for r in rows]))]
    return (f"cost per case in the process: median {np.median(t):.1f} s, 90th percentile "
            f"{np.percentile(t, 90):.1f} s, slowest {t.max():.1f} s ({slow['case']}, "
            f"{slow['frames']} frames, {slow['iterations']} iterations); per 100 frames: "
            f"median {np.median(per):.2f} s, slowest {per.max():.2f} s")


def turns(rows) -> str:
    """One line: how far the travelling cases' results turn the pelvis' heading
    (the report's ``heading_change_deg``; no bound of issue 14), median and largest; rows
    without it give an empty string."""
    t = [(r["heading_deg"], r["case"]) for r in rows if r.get("heading_deg") is not None]
    if not t:
        return ""
    a = np.array([x for x, _ in t])
    big = max(t)
    return (f"heading change of the {len(t)} travelling cases (pelvis, +-0.1 s): median "
            f"{np.median(a):.0f} deg, over 30 deg in {int((a > 30).sum())}, over 45 deg in "
            f"{int((a > 45).sum())}, largest {big[0]:.0f} deg ({big[1]})")


#: Short labels of the bounds in the per-case comparison.
SHORT = {"pen_after_cm": "pen.", "slip_cm": "slide", "idle_mm": "idle", "accel": "mean acc.",
         "peak_accel": "peak acc.", "peak_speed": "fastest", "hinge_frames": "hinge",
         "twist_deg": "twist", "hips_drop_cm": "hips"}


def _missed(r) -> str:
    bad = [f"{SHORT[k]} {r[k]:.3g}" for _, (k, lim) in BOUNDS.items() if r[k] > lim]
    return ", ".join(bad) if bad else "— (all met)"


def compare(before, now) -> list:
    """Lines: the summary of two runs side by side, then every case with the bounds it
    misses in each (rows as :func:`row_of` gives them, e.g. from ``--json`` files)."""
    a, b = summary(before), summary(now)
    lines = ["| bound | cases met, before | cases met, now |", "|---|---|---|"]
    for la, lb in zip(a[2:], b[2:]):
        ca, cb = la.strip("|").split("|"), lb.strip("|").split("|")
        lines.append(f"|{ca[0]}|{ca[1]}|{cb[1]}|")
    old = {r["case"]: r for r in before}
    lines += ["", "| case | bounds missed now | before |", "|---|---|---|"]
    for r in now:
        o = old.get(r["case"])
        lines.append(f"| {r['case']} | {_missed(r)} | {_missed(o) if o else 'not run'} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--motions", nargs="+", default=[str(p) for p in MOTIONS])
    ap.add_argument("--cases", type=int, default=4, help="single-sphere cases per motion")
    ap.add_argument("--seed", type=int, default=14)
    ap.add_argument("--quick", action="store_true", help="two motions, two cases each")
    ap.add_argument("--json", help="also write the rows as JSON")
    ap.add_argument("--size", type=float, default=1.0, metavar="K",
                    help="every case K times the size (metersPerUnit times K); rows in the "
                         "character's own terms (lengths over K)")
    ap.add_argument("--compare", nargs=2, metavar=("BEFORE", "NOW"),
                    help="run nothing: print two --json files' summaries side by side and "
                         "every case's missed bounds in each")
    a = ap.parse_args(argv)
    if a.compare:
        before, now = (json.loads(Path(f).read_text()) for f in a.compare)
        print("\n".join(compare(before, now)))
        return 0
    n, mm = (2, 2) if a.quick else (a.cases, None)
    rows = []
    print("| case | pen. max before → after (cm) | foot slide (cm) | idle (mm) | idle pose (mm) "
          "| mean accel. × "
          "| peak accel. × | fastest × | hinge rev. frames | twist max (°) | ROM excess (°) "
          "| hips drop (cm) | turn (°) | kept | iterations | seconds | notes |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        gen = cases(a.motions, n, a.seed, mm)
        for i, (mp, info, name, spheres) in enumerate(gen):
            stage = write_spheres_shot(tmp / f"case{i}.usda", mp, *sized(info, spheres, a.size))
            sk = run(stage, tmp)
            if sk is None:
                print(f"| {name} | error | | | | | | | | | | | | | | | |")
                continue
            r = row_of(name, sk, a.size)
            rows.append(r)
            turn = "—" if r["heading_deg"] is None else f"{r['heading_deg']:.0f}"
            print(f"| {name} | {r['pen_before_cm']:.1f} → {r['pen_after_cm']:.1f} "
                  f"| {r['slip_cm']:.2f} | {r['idle_mm']:.2f} | {r['idle_pose_mm']:.2f} "
                  f"| {r['accel']:.2f} "
                  f"| {r['peak_accel']:.2f} | {r['peak_speed']:.2f} | {r['hinge_frames']} "
                  f"| {r['twist_deg']:.0f} | {r['rom_deg']:.0f} | {r['hips_drop_cm']:.1f} "
                  f"| {turn} "
                  f"| {r['kept']} | {r['iterations']} | {r['seconds']:.1f} "
                  f"| {'best effort' if r['notes'] else ''} |", flush=True)
    print()
    print("\n".join(summary(rows)))
    print()
    print(cost(rows))
    print(turns(rows))
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
