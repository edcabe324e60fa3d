"""The README's "Assets" table: every shared asset, motion and shot, measured.

    .venv/bin/python scripts/assets_table.py [--data ../shared/data] [--json FILE]

For each file under ``usdskel/``, ``motions/`` and ``shots/`` of the shared data, and for
the shot over the Blender export that ``write_blender_walk_shot`` writes (the sphere of
``shots/walk_still_sphere.usda``, in the export's Z-up meters), one row: metersPerUnit
(and whether it is authored), up axis, time codes per second and range, joints, the
SkelAnimation's value types and how far they compose from UsdSkel's own joint
transforms (relative, the reader's check), skinned meshes, sphere obstacles, and what ``usdlattice
apply`` does with it (the body's penetration before -> after, from its report: the
bound skin's where meshes are bound, else the capsules'). Nothing is edited
by hand.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = ROOT / ".." / "shared" / "data"
BLENDER_WALK = ("usdskel", "blender_walk.usda")
#: The sphere of shots/walk_still_sphere.usda: r 0.25 m at (0.38, 1.15, 0) m in that
#: shot's Y-up frame, i.e. (0.38, 0, 1.15) in the Blender export's Z-up frame.
BLENDER_WALK_SPHERE = ((0.38, 0.0, 1.15), 0.25)


def write_blender_walk_shot(out_dir, data=DATA) -> Path:
    """A shot over the shared Blender export: the walk sublayered untouched, plus the
    still sphere of the shared walk shot at the left shoulder's path (meters, Z-up)."""
    from usdlattice.usd import read, scene
    from samplegen import write_sphere_shot

    src = Path(data).joinpath(*BLENDER_WALK).resolve()
    stage = read.open_stage(str(src))
    info = read.stage_info(stage, str(src))
    centre, radius = BLENDER_WALK_SPHERE
    return write_sphere_shot(Path(out_dir) / "blender_walk_still_sphere.usda", src, info,
                             [centre], radius)


def describe(path) -> dict:
    """Layout, units, time and precision of one stage (no deformation)."""
    import numpy as np
    from pxr import Usd, UsdGeom, UsdSkel

    from usdlattice.usd import read, scene
    from usdlattice.solve.pose import compose
    from usdlattice.usd.precision import anim_mismatch

    path = str(path)
    stage = read.open_stage(path)
    info = read.stage_info(stage, path)
    row = {"file": path, "metersPerUnit": info.meters_per_unit,
           "metersPerUnit_authored": bool(stage.HasAuthoredMetadata("metersPerUnit")),
           "upAxis": info.up_axis, "timeCodesPerSecond": info.tcps}
    found = read.find_skeletons(stage)
    animated = [(s, a) for s, a in found if a is not None]
    row["skeletons"] = len(found)
    if not animated:
        return row
    skel_prim, anim_prim = animated[0]
    warnings = []
    sd = read.read_skeleton(stage, info, skel_prim, anim_prim, warn=warnings.append)
    # obstacles as apply finds them (a sphere skinned by the skeleton is not one)
    row["obstacles"] = len(scene.read_obstacles(stage, info, sd.motion.times[:1]).names)
    root = UsdSkel.Root.Find(skel_prim)
    above = []
    p = skel_prim.GetParent()
    while p and not p.IsPseudoRoot():
        x = UsdGeom.Xformable(p)
        ops = x.GetOrderedXformOps() if x else []
        if ops:
            above.append("time-sampled" if any(op.GetAttr().GetNumTimeSamples() for op in ops)
                         else "")
        p = p.GetParent()
    R = sd.motion.skel_world[:, :3, :3]
    row.update({"skeleton": str(skel_prim.GetPath()), "animation": str(anim_prim.GetPath()),
                "skel_root": bool(root),
                "anim_outside_root": bool(root) and not str(anim_prim.GetPath()).startswith(
                    str(root.GetPrim().GetPath()) + "/"),
                "xform_above": "time-sampled" if "time-sampled" in above else
                ("static" if above else ""),
                "skeleton_rotated": bool(np.abs(R / np.linalg.norm(R[:, 0], axis=-1)[:, None, None]
                                                - np.eye(3)).max() > 1e-6),
                "joints": len(sd.motion.joints), "frames": sd.motion.n_frames,
                "times": [float(sd.motion.times[0]), float(sd.motion.times[-1])],
                "types": sd.anim.type_names, "read_warnings": warnings})
    # how far the authored values compose from UsdSkel's joint transforms (the reader's check)
    cache, _ = read._skel_query(skel_prim)
    aq = cache.GetAnimQuery(UsdSkel.Animation(anim_prim))
    worst = 0.0
    for f, t in enumerate(sd.motion.times):
        L = np.array(aq.ComputeJointLocalTransforms(Usd.TimeCode(float(t))), float)
        a = sd.anim
        worst = max(worst, anim_mismatch(compose(a.translations[f], a.rotations[f], a.scales[f]),
                                         L.reshape(-1, 4, 4), a.translations[f], a.scales[f],
                                         a.type_names).rel)
    row["mismatch_rel"] = worst
    row["quat_norm_error"] = float(np.abs(np.linalg.norm(sd.anim.rotations, axis=-1) - 1).max())
    targets = set()
    if root:
        c = UsdSkel.Cache()
        c.Populate(root, Usd.PrimDefaultPredicate)
        for b in c.ComputeSkelBindings(root, Usd.PrimDefaultPredicate):
            targets.update(str(t.GetPrim().GetPath()) for t in b.GetSkinningTargets())
    row["skinned_meshes"] = len(targets)
    return row


def run_apply(path, out_dir) -> dict:
    """``usdlattice apply`` on the stage: exit status, penetration before/after."""
    from usdlattice.cli import main as cli

    report = Path(out_dir) / f"{Path(path).stem}.report.json"
    rc = cli(["apply", str(path), "--out", str(out_dir), "--report", str(report), "--quiet"])
    out = {"exit": rc}
    if rc == 0 and report.exists():
        sk = json.loads(report.read_text())["skeletons"][0]
        # the body's penetration: the bound skin's where it is the body, else the capsules'
        body = sk.get("body", {}).get("kind", "capsules")
        pen = sk["metrics"]["skin_penetration_m"] if body == "skin" else sk["penetration_m"]
        out.update({"body": body, "pen_before_m": pen["before"]["max"],
                    "pen_after_m": pen["after"]["max"],
                    "foot_slip_m": sk["metrics"]["foot_slip_m"]["max"]})
    return out


def rows(data=DATA, work=None):
    data = Path(data)
    files = [p for sub in ("usdskel", "motions", "shots")
             for p in sorted((data / sub).glob("*.usd*"))]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(work or tmp)
        files.append(write_blender_walk_shot(work, data))
        out = []
        for i, p in enumerate(files):
            r = describe(p)
            r["name"] = p.name if p.parent == work else f"{p.parent.name}/{p.name}"
            if "animation" in r:
                r["apply"] = run_apply(p, work / f"out{i}")
            out.append(r)
    return out


def _layout(r):
    if "animation" not in r:
        return f"no animated Skeleton ({r['skeletons']} Skeleton(s))"
    parts = ["SkelRoot" if r["skel_root"] else "no SkelRoot"]
    if r["anim_outside_root"]:
        parts.append("SkelAnimation outside it")
    if r["xform_above"]:
        parts.append(f"{r['xform_above']} xformOps above the Skeleton".replace("static ", ""))
    if r["skeleton_rotated"]:
        parts.append("Skeleton rotated into the stage's axes")
    return ", ".join(parts)


def markdown(rs) -> str:
    lines = ["| file | layout | metersPerUnit | up | time codes | joints | values | "
             "composed vs UsdSkel | skinned meshes | obstacles | `usdlattice apply` |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rs:
        mpu = f"{r['metersPerUnit']:g}" + ("" if r["metersPerUnit_authored"] else
                                            " (not authored)")
        if "animation" not in r:
            lines.append(f"| {r['name']} | {_layout(r)} | {mpu} | {r['upAxis']} | "
                         f"@{r['timeCodesPerSecond']:g}/s | | | | | | nothing to deform |")
            continue
        t = r["types"]
        ty = f"{t['translations']} {t['rotations']} {t['scales']}".replace("[]", "")
        a = r["apply"]
        if a["exit"] != 0:
            res = f"exit {a['exit']}"
        elif r["obstacles"] == 0:
            res = "runs (no obstacles: unchanged)"
        else:
            res = (f"runs: {a['pen_before_m'] * 100:.1f} -> {a['pen_after_m'] * 100:.1f} cm"
                   f"{' (skin)' if a['body'] == 'skin' else ''}, "
                   f"slip {a['foot_slip_m'] * 1000:.1f} mm")
        lines.append(f"| {r['name']} | {_layout(r)} | {mpu} | {r['upAxis']} | "
                     f"{r['times'][0]:g}-{r['times'][1]:g} @{r['timeCodesPerSecond']:g}/s "
                     f"({r['frames']}) | {r['joints']} | {ty} | {r['mismatch_rel']:.1e} | "
                     f"{r['skinned_meshes']} | {r['obstacles']} | {res} |")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=str(DATA))
    p.add_argument("--json")
    a = p.parse_args(argv)
    if not Path(a.data).is_dir():
        print(f"assets_table: error: {a.data} not found", file=sys.stderr)
        return 1
    rs = rows(a.data)
    print(markdown(rs))
    if a.json:
        Path(a.json).write_text(json.dumps(rs, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
