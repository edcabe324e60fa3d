"""Shots for the skin as the body (issue 15): a bound asset with one sphere beside its skin,
optionally with the meshes pushed out along their normals (a bulkier character).

``python scripts/skin_shots.py`` runs ``apply`` with both bodies on the shared CesiumMan
shot, RiggedFigure with a sphere and CesiumMan pushed out 10 cm, and prints the README's
table of skinned-mesh penetration (measured with UsdSkel's own skinning of the result).
"""
from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT / ".." / "shared" / "data"


def sphere_shot(asset, dest, push_out=0.0, depth=0.04):
    """A shot over ``asset`` with one sphere beside the outermost skin point of the middle
    frame, ``depth`` (m) into the skin; with ``push_out`` the meshes are pushed out along
    their vertex normals by that much (an ``over`` on their points)."""
    from pxr import Sdf, Usd, UsdGeom, Vt

    from usdlattice.solve.skin import skin_points
    from usdlattice.usd import read, skin

    src = Usd.Stage.Open(str(asset))
    layer = Sdf.Layer.CreateAnonymous(".usda")
    stage = Usd.Stage.Open(layer)
    stage.GetRootLayer().subLayerPaths.append(str(asset))
    for key in ("metersPerUnit", "upAxis", "timeCodesPerSecond", "framesPerSecond",
                "startTimeCode", "endTimeCode", "defaultPrim"):
        if src.HasAuthoredMetadata(key):
            stage.SetMetadata(key, src.GetMetadata(key))
    path = str(dest)
    stage.GetRootLayer().Export(path)
    stage = Usd.Stage.Open(path)
    info = read.stage_info(stage, path)
    (sp, ap), = read.select_skeletons(stage, path)[:1]
    if push_out:
        sk0 = skin.read_skin(sp, [], 1.0)  # (joints unused for the meshes' paths)
        for mp in (sk0.meshes if sk0 else []):
            mesh = UsdGeom.Mesh(stage.GetPrimAtPath(mp))
            P = np.asarray(mesh.GetPointsAttr().Get(Usd.TimeCode.EarliestTime()), float)
            cnt = np.asarray(mesh.GetFaceVertexCountsAttr().Get())
            idx = np.asarray(mesh.GetFaceVertexIndicesAttr().Get())
            N = np.zeros_like(P)
            start = 0
            for c in cnt:  # fan triangulation, area-weighted normals
                f = idx[start:start + c]
                for k in range(1, c - 1):
                    n = np.cross(P[f[k]] - P[f[0]], P[f[k + 1]] - P[f[0]])
                    N[f[[0, k, k + 1]]] += n
                start += c
            N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
            mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(
                (P + N * push_out / info.meters_per_unit).astype(np.float32)))
    sd = read.read_skeleton(stage, info, sp, ap)
    sk = skin.read_skin(sp, sd.motion.joints, info.meters_per_unit)
    f = sd.motion.n_frames // 2
    X = skin_points(sk, sd.motion.world[f:f + 1])[0]
    height = float(np.ptp(X[:, info.up]))
    r = 0.12 * height
    mid = X.mean(axis=0)
    horiz = [a for a in range(3) if a != info.up][0]
    v = X[np.argmax(X[:, horiz])]           # the outermost point along one side
    c = v.copy()
    c[horiz] += r - depth
    sph = UsdGeom.Sphere.Define(stage, "/Obstacles/Ball")
    sph.CreateRadiusAttr(r / info.meters_per_unit)
    sph.AddTranslateOp().Set(tuple(float(x) for x in c / info.meters_per_unit))
    stage.GetRootLayer().Save()
    assert np.linalg.norm(mid - c) > r  # the sphere is beside the body, not around it
    return dest


#: The bulky sample character: torso cross-section scaled by this (samplegen.body_mesh).
BULK = 1.7


def bulky_sample_shot(dest, depth=0.06, bulk=BULK):
    """The sample character standing (its idle clip) with a torso ``bulk`` times an
    average adult's (half-depth 18 cm at the chest, far beyond the default 8 cm body
    radius) and a still sphere (r 0.2 m) ``depth`` (m) into the front of its chest at
    frame 0: capsules around the bones never reach it, the skin does."""
    sys.path.insert(0, str(ROOT / "scripts"))
    import samplegen as sg

    c = sg.clip("idle", 30.0)
    pts, *_ = sg.body_mesh(c, bulk)
    P = c.world_positions()[0]
    chest = P[list(c.joints).index("Hips/Spine/Chest")]
    band = np.abs(pts[:, 1] - (chest[1] + 0.1)) < 0.06
    front = float(pts[band, 2].max())     # the chest's front at rest (facing +Z)
    r = 0.2
    center = np.array([chest[0], chest[1] + 0.1, front + r - depth])
    sg.write_clip_stage(dest, c, meters_per_unit=1.0, up_axis="Y",
                        obstacles=[sg.Sphere("Ball", r, center)], skin={"bulk": bulk})
    return Path(dest)


def skinned_depth(path) -> float:
    """Deepest point of the bound meshes inside a sphere over the clip (m), skinned by UsdSkel."""
    from usdlattice.usd import read, scene
    from usdlattice.usd.skin import usdskel_skinned_points

    st = read.open_stage(str(path), [])
    info = read.stage_info(st, str(path))
    (sp, ap), = read.select_skeletons(st, str(path))[:1]
    sd = read.read_skeleton(st, info, sp, ap)
    X = usdskel_skinned_points(st, sp, sd.motion.times, info.meters_per_unit)
    ob = scene.read_obstacles(st, info, sd.motion.times, None)
    d = np.linalg.norm(X[:, :, None] - ob.centers[:, None], axis=-1)
    return float(np.max(np.where(ob.radii[:, None] > 0, ob.radii[:, None] - d, -np.inf)))


def main():
    import usdlattice  # noqa: F401
    from usdlattice.cli import main as cli

    tmp = Path(tempfile.mkdtemp(prefix="skin_shots."))
    cases = [("CesiumMan, shared arm sphere", SHARED / "shots" / "cesiumman_arm_sphere.usda"),
             ("RiggedFigure, sphere at its side",
              sphere_shot(SHARED / "usdskel" / "RiggedFigure.usdz", tmp / "rigged_sphere.usda")),
             ("CesiumMan pushed out 10 cm, two spheres",
              sphere_shot(SHARED / "shots" / "cesiumman_arm_sphere.usda", tmp / "bulky.usda",
                          push_out=0.1, depth=0.06)),
             (f"sample character, torso x{BULK}, sphere at its chest",
              bulky_sample_shot(tmp / "bulky_sample.usda"))]
    print("| stage | body | mesh deepest vertex before → after (cm) | skin frames > 5 mm after "
          "| idle disp. (mm) | accel. ratio | foot slip (cm) | apply (s) | skinning (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, shot in cases:
        for body in ("capsules", "skin"):
            out = tmp / f"{shot.stem}.{body}"
            rep = out / "r.json"
            t0 = time.perf_counter()
            rc = cli(["apply", str(shot), "--out", str(out), "--report", str(rep), "--quiet",
                      "--body", body])
            wall = time.perf_counter() - t0
            if rc:
                sys.exit(f"apply failed on {shot}")
            sk = json.loads(rep.read_text())["skeletons"][0]
            m = sk["metrics"]
            before = max(skinned_depth(shot), 0.0)
            after = max(skinned_depth(out / f"{shot.stem}.deformed.usda"), 0.0)
            print(f"| {name} | {body} | {before * 100:.1f} → {after * 100:.1f} | "
                  f"{m['skin_penetration_m']['after']['frames']} | "
                  f"{m['idle_displacement_m']['mean'] * 1000:.2f} | {m['acceleration_ratio']:.3f} | "
                  f"{m['foot_slip_m']['max'] * 100:.2f} | {wall:.2f} | "
                  f"{sk['timings_s'].get('skin', 0.0):.2f} |")


if __name__ == "__main__":
    main()
