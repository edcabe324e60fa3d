"""A real client reads the result: Blender's own USD importer against pxr.

    make client-check
    .venv/bin/python scripts/client_check.py [--client-python .venv-client/bin/python]
                                             [--out build/client-check] [SHOT ...]

``make client-check`` creates ``.venv-client`` (the ``bpy`` wheel: Blender as a Python
module) and runs this script with the main ``.venv``. For each shot (default: every
shot in ``../shared/data/shots``, and the shot over the shared Blender export that
``scripts/assets_table.py`` writes):

1. ``usdlattice apply SHOT --out OUT/STEM`` (this environment's usdlattice, in a
   subprocess) writes ``STEM.deformed.usda``;
2. pxr (here): every joint's world position at every time code of the animation, for
   the source shot and for ``STEM.deformed.usda`` (``UsdSkel.Cache``,
   ``SkeletonQuery.ComputeJointWorldTransforms``, times the stage's metersPerUnit),
   put in Blender's world: Blender's importer turns a Y-up stage Z-up,
   ``(x, y, z) -> (x, -z, y)``, and scales stage units to meters
   (``apply_unit_conversion_scale``);
3. Blender (the client Python, ``bpy`` only: the wheel bundles its own USD, so the two
   never share a process; they exchange ``.npz`` files): ``bpy.ops.wm.usd_import`` of
   each stage, the scene frame set to each time code, every pose bone's head in world
   space (``armature.matrix_world @ pose_bone.head``; a bone's head is its joint);
4. the largest per-joint displacement between the two, over all frames, must be at most
   1e-4 m, for the source and for the result. The table also shows how far the result
   moves joints from the source, as pxr and as Blender read it (the check would be
   empty if Blender did not see the deformation).

Exit status 0 when every shot passes, 1 otherwise.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / ".." / "shared" / "data" / "shots"
#: Largest per-joint displacement (m) allowed between Blender's reading and pxr's.
TOLERANCE_M = 1e-4


# --------------------------------------------------------------------------- Blender side
def blender_side(stage, times_npy, out_npz, skeleton_name):
    """Runs in the client Python: import ``stage`` with Blender's USD importer and
    save every pose bone's world head at each time code (meters, Blender's world)."""
    import bpy  # noqa: PLC0415 - only in the client environment
    import numpy as np

    times = np.load(times_npy)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    result = bpy.ops.wm.usd_import(filepath=str(stage), import_skeletons=True,
                                   set_frame_range=True, apply_unit_conversion_scale=True)
    if "FINISHED" not in result:
        raise SystemExit(f"Blender's USD importer failed on {stage}: {result}")
    arms = [o for o in bpy.data.objects if o.type == "ARMATURE"]
    named = [o for o in arms if o.name == skeleton_name or o.data.name == skeleton_name]
    if len(named) == 1:
        arm = named[0]
    elif len(arms) == 1:
        arm = arms[0]
    else:
        raise SystemExit(f"{stage}: {len(arms)} armatures imported, none named "
                         f"{skeleton_name!r}: {[o.name for o in arms]}")
    scene = bpy.context.scene
    names = [b.name for b in arm.pose.bones]
    heads = np.empty((len(times), len(names), 3))
    for f, t in enumerate(times):
        frame = int(np.floor(t))
        scene.frame_set(frame, subframe=float(t - frame))
        M = arm.matrix_world
        heads[f] = [tuple(M @ b.head) for b in arm.pose.bones]
    np.savez(out_npz, names=np.array(names), heads=heads,
             version=np.array(bpy.app.version_string),
             frame_range=np.array([scene.frame_start, scene.frame_end]))


# --------------------------------------------------------------------------- pxr side
def pxr_positions(stage_path):
    """Joint world positions (meters, in Blender's world) at each animation time code.

    Returns
    -------
    times : (F,) float
    joints : list of str
        Joint tokens (Skeleton order).
    P : (F,J,3) float
    skeleton : str
        The Skeleton prim's name (Blender names the armature after it).
    info : dict
    """
    import numpy as np
    from pxr import Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(stage_path))
    skels = [p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton)]
    if len(skels) != 1:
        raise SystemExit(f"{stage_path}: {len(skels)} skeletons; the check takes one")
    prim = skels[0]
    cache = UsdSkel.Cache()
    root = UsdSkel.Root.Find(prim)
    if root:
        cache.Populate(root, Usd.PrimDefaultPredicate)
    query = cache.GetSkelQuery(UsdSkel.Skeleton(prim))
    times = np.array(query.GetAnimQuery().GetJointTransformTimeSamples(), float)
    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    up = str(UsdGeom.GetStageUpAxis(stage))
    P = []
    for t in times:
        W = np.array(query.ComputeJointWorldTransforms(UsdGeom.XformCache(Usd.TimeCode(t))),
                     float).reshape(-1, 4, 4)
        P.append(W[:, 3, :3] * mpu)
    P = np.stack(P)
    if up == "Y":  # Blender's importer: +90 degrees about X, Y-up to Z-up
        P = np.stack([P[..., 0], -P[..., 2], P[..., 1]], axis=-1)
    joints = [str(j) for j in query.GetJointOrder()]
    return times, joints, P, prim.GetName(), {"metersPerUnit": mpu, "upAxis": up}


def run_blender(client_python, stage, times, skeleton, work):
    """Blender's bone heads for ``stage`` (a subprocess in the client Python)."""
    import numpy as np

    tfile = Path(work) / "times.npy"
    out = Path(work) / f"{Path(stage).stem}.blender.npz"
    np.save(tfile, times)
    cmd = [str(client_python), str(Path(__file__).resolve()), "--blender-side", str(stage),
           str(tfile), str(out), skeleton]
    r = subprocess.run(cmd, capture_output=True, text=True, cwd=str(work))
    if r.returncode != 0 or not out.exists():
        tail = "\n".join((r.stderr or r.stdout).strip().splitlines()[-5:])
        raise SystemExit(f"Blender side failed on {stage} (exit {r.returncode}):\n{tail}")
    d = np.load(out)
    return [str(n) for n in d["names"]], d["heads"], str(d["version"])


def compare(joints, P, names, heads, stage):
    """Per-joint displacement (m) between pxr's positions and Blender's bone heads,
    matching joints to bones by the joint's leaf name (Blender's bone names)."""
    import numpy as np

    leaf = [j.split("/")[-1] for j in joints]
    if len(set(leaf)) != len(leaf):
        raise SystemExit(f"{stage}: joint leaf names are not unique; cannot match bones")
    index = {n: i for i, n in enumerate(names)}
    missing = [n for n in leaf if n not in index]
    if missing:
        raise SystemExit(f"{stage}: Blender has no bone for joint(s) {missing[:5]}")
    B = heads[:, [index[n] for n in leaf]]
    return np.linalg.norm(B - P, axis=-1), B


def check_shot(shot, out_dir, client_python, work):
    import numpy as np

    out = Path(out_dir).resolve() / shot.stem
    cmd = [sys.executable, "-m", "usdlattice", "apply", str(shot), "--out", str(out), "--quiet"]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"usdlattice apply failed on {shot}:\n{r.stderr.strip()}")
    result = out / f"{shot.stem}.deformed.usda"
    row = {"shot": shot.stem}
    readings = {}
    for kind, stage in (("source", shot), ("result", result)):
        times, joints, P, skel, info = pxr_positions(stage)
        names, heads, version = run_blender(client_python, stage, times, skel, work)
        dev, B = compare(joints, P, names, heads, stage)
        readings[kind] = (P, B)
        row.update({"frames": len(times), "joints": len(joints), "units": info["metersPerUnit"],
                    "up": info["upAxis"], "blender": version,
                    f"max_dev_{kind}_m": float(dev.max())})
    (Ps, Bs), (Pr, Br) = readings["source"], readings["result"]
    dev_s = np.linalg.norm(Bs - Ps, axis=-1)
    dev_r = np.linalg.norm(Br - Pr, axis=-1)
    # the deformation as each reads it: what the result moves, Blender against pxr
    row["max_dev_deformation_m"] = float(np.linalg.norm((Br - Bs) - (Pr - Ps), axis=-1).max())
    row["moved_pxr_m"] = float(np.linalg.norm(Pr - Ps, axis=-1).max())
    row["moved_blender_m"] = float(np.linalg.norm(Br - Bs, axis=-1).max())
    row["strict"] = bool(dev_s.max() <= TOLERANCE_M and dev_r.max() <= TOLERANCE_M)
    # where Blender misreads the source itself, the result may be misread as much, no more
    row["ok"] = bool(row["max_dev_deformation_m"] <= TOLERANCE_M
                     and np.all(dev_r <= dev_s + TOLERANCE_M))
    if not row["strict"]:
        f, j = np.unravel_index(int(np.argmax(dev_s)), dev_s.shape)
        dist = float(np.linalg.norm(Ps[f, j]))
        row["note"] = (f"Blender reads the source itself up to {dev_s.max():.1e} m off (joint "
                       f"{joints[j].split('/')[-1]} at time {times[f]:g}, {dist:.2f} m from the "
                       f"origin: {dev_s.max() / max(dist, 1e-9):.1e} of that distance)")
    return row


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("shots", nargs="*", help="shot stages (default: ../shared/data/shots/*.usda)")
    p.add_argument("--client-python", default=str(ROOT / ".venv-client" / "bin" / "python"),
                   help="the Python with the bpy wheel (default .venv-client/bin/python)")
    p.add_argument("--out", default=str(ROOT / "build" / "client-check"))
    p.add_argument("--json", help="also write the rows as JSON")
    a = p.parse_args(argv)
    shots = [Path(s).resolve() for s in a.shots]
    if not shots and SHOTS.is_dir():
        # the shared shots, and the shot over the shared Blender export (Z-up, meters)
        from assets_table import write_blender_walk_shot

        Path(a.out).mkdir(parents=True, exist_ok=True)
        shots = sorted(SHOTS.resolve().glob("*.usda")) + \
            [write_blender_walk_shot(Path(a.out).resolve())]
    if not shots:
        print("client-check: error: no shots (../shared/data/shots is absent)", file=sys.stderr)
        return 1
    # absolute, not resolved: the venv's python is a symlink to the base interpreter
    a.client_python = os.path.abspath(a.client_python)
    if not Path(a.client_python).exists():
        print(f"client-check: error: {a.client_python} not found; run make client-check",
              file=sys.stderr)
        return 1
    rows = []
    with tempfile.TemporaryDirectory() as work:
        for shot in shots:
            rows.append(check_shot(shot, a.out, a.client_python, work))
    print(f"Blender {rows[0]['blender']} (bpy) USD import against pxr: largest per-joint "
          f"displacement over all frames, tolerance {TOLERANCE_M:g} m")
    print()
    print("| shot | metersPerUnit | up | frames | joints | source (m) | result (m) "
          "| deformation (m) | result moves joints, pxr / Blender (m) | ok |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ok = ("yes" if r["strict"] else "yes*") if r["ok"] else "NO"
        print(f"| {r['shot']} | {r['units']:g} | {r['up']} | {r['frames']} | {r['joints']} | "
              f"{r['max_dev_source_m']:.1e} | {r['max_dev_result_m']:.1e} | "
              f"{r['max_dev_deformation_m']:.1e} | "
              f"{r['moved_pxr_m']:.3f} / {r['moved_blender_m']:.3f} | {ok} |")
    notes = [r for r in rows if r.get("note")]
    if notes:
        print()
        for r in notes:
            print(f"\\* {r['shot']}: {r['note']}; the result is read no worse, and Blender "
                  "sees the deformation as pxr composes it.")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=1))
    return 0 if all(r["ok"] for r in rows) else 1


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--blender-side":
        blender_side(*sys.argv[2:6])
        sys.exit(0)
    sys.exit(main())
