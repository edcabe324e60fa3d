"""The skin as the body: reading bound meshes through UsdSkel, NumPy skinning checked
against UsdSkel's own ComputeSkinnedPoints and Pixar's baked lbs result."""
from __future__ import annotations

import numpy as np
import pytest

from helpers import SHARED, SHOTS, requires_shared, sublayered_shot

USDSKEL = SHARED / "usdskel"
ROOT = __import__("pathlib").Path(__file__).resolve().parents[1]


def _read(path):
    from usdlattice.usd import read, skin

    st = read.open_stage(str(path), [])
    info = read.stage_info(st, str(path))
    (sp, ap), = read.select_skeletons(st, str(path))[:1]
    sd = read.read_skeleton(st, info, sp, ap)
    return st, info, sp, sd, skin.read_skin(sp, sd.motion.joints, info.meters_per_unit)


@requires_shared()
@pytest.mark.parametrize("name", ["shots/cesiumman_arm_sphere.usda", "usdskel/RiggedFigure.usdz",
                                  "usdskel/lbs.usda"])
def test_numpy_skinning_matches_usdskel(name):
    from usdlattice.solve.skin import skin_points
    from usdlattice.usd.skin import usdskel_skinned_points

    st, info, sp, sd, sk = _read(SHARED / name)
    assert sk is not None and sk.n_points > 0
    X = skin_points(sk, sd.motion.world)
    G = usdskel_skinned_points(st, sp, sd.motion.times, info.meters_per_unit)
    size = float(np.ptp(G.reshape(-1, 3), axis=0).max())
    assert X.shape == G.shape
    assert np.abs(X - G).max() <= 1e-5 * size
    # and the motion moves the skin (the check is not of a static pose)
    assert np.abs(G - G[:1]).max() > 1e-3 * size


@requires_shared()
def test_numpy_skinning_matches_pixar_baked_lbs():
    from pxr import Usd, UsdGeom

    from usdlattice.solve.skin import skin_points

    st, info, sp, sd, sk = _read(USDSKEL / "lbs.usda")
    X = skin_points(sk, sd.motion.world) / info.meters_per_unit   # stage units
    baked = Usd.Stage.Open(str(USDSKEL / "lbs.baked.usda"))
    start = 0
    checked = 0
    for path, n in zip(sk.meshes, sk.counts):
        prim = baked.GetPrimAtPath(path)
        pts_attr = UsdGeom.PointBased(prim).GetPointsAttr()
        for f, t in enumerate(sd.motion.times):
            tc = Usd.TimeCode(float(t))
            if not pts_attr.GetTimeSamples():
                break
            B = np.asarray(pts_attr.Get(tc), dtype=np.float64)
            M = np.array(UsdGeom.XformCache(tc).GetLocalToWorldTransform(prim))
            B = B @ M[:3, :3] + M[3, :3]
            assert np.abs(X[f, start:start + n] - B).max() <= 1e-5 * max(np.ptp(B, axis=0).max(), 1)
            checked += 1
        start += n
    assert checked >= len(sd.motion.times)


def _cesiumman_body():
    """The shared CesiumMan shot's motion, skin, rigid bones and fitted skin body."""
    from usdlattice.solve.body import rigid_bones
    from usdlattice.solve.skin import fit_skin

    _, _, _, sd, sk = _read(SHOTS / "cesiumman_arm_sphere.usda")
    m = sd.motion
    bones, _ = rigid_bones(m.positions, m.parents)
    return m, sk, bones, fit_skin(sk, m.world, bones)


@requires_shared()
def test_fitted_capsules_hold_the_skin():
    from usdlattice.solve.body import segment_distance
    from usdlattice.solve.skin import skin_points

    m, sk, bones, body = _cesiumman_body()
    assert np.all(body.vbone >= 0)
    X = skin_points(sk, m.world)
    P = m.positions
    vb = body.vbone
    d, _ = segment_distance(X, P[:, bones[vb, 0]], P[:, bones[vb, 1]])   # (F,V)
    # every point within its bone's broad-phase reach at every frame; the fitted radius
    # holds most of them and is a size of a limb, not of the body
    assert np.all(d <= body.reach[vb][None] + 1e-9)
    inside = (d <= body.radius[vb][None] + 1e-9).mean()
    assert inside >= 0.95
    height = float(np.ptp(P[..., m.up]))
    assert 0.0 < body.radius.max() < 0.5 * height


@requires_shared()
def test_shifted_depth_is_the_penetration_of_the_moved_skin():
    # the stance search's measure (skinned once, nearest points from a tree) gives each
    # frame's deepest point of penetration() for every shift within its reach
    m, _, _, body = _cesiumman_body()
    F = m.n_frames
    rng = np.random.default_rng(9)
    P = m.positions
    # three spheres: one at the arm, one grazing the body, one gone for half the clip
    C = np.stack([P[:, 12] + [0.05, 0.0, 0.0], P[:, 3] + [0.25, 0.1, 0.0],
                  P[:, 0] + [-0.1, 0.0, 0.3]], axis=1)
    R = np.tile([0.12, 0.2, 0.15], (F, 1))
    R[: F // 2, 2] = 0.0
    reach, margin = 0.3, 0.01
    depth_of = body.shifted_depth(m.world, C, R, margin, reach)
    hits = 0
    for _ in range(12):
        u = rng.normal(size=3)
        u[m.up] = 0.0
        s = u / np.linalg.norm(u) * rng.uniform(0.0, reach)
        want = body.penetration(m.world, C - s, R, margin)[0].max(axis=(1, 2))
        got = depth_of(s)
        assert np.allclose(got, want, rtol=0, atol=1e-12)
        hits += int(np.count_nonzero(want))
    assert hits > 0             # the shifts left some penetration to measure
# --------------------------------------------------------------------------- the skin clears

def _skin_after(shot, out, *extra):
    """Apply (default body), return the report entry and the skinned mesh measured on the
    written result: UsdSkel's own skinning of STEM.deformed.usda against the spheres."""
    import json

    from skin_shots import skinned_depth  # scripts/skin_shots.py: the README table's measure

    from usdlattice.cli import main

    rep = out / "report.json"
    assert main(["apply", str(shot), "--out", str(out), "--report", str(rep), "--quiet",
                 *extra]) == 0
    sk = json.loads(rep.read_text())["skeletons"][0]
    deformed = out / (shot.stem + ".deformed.usda")
    depths = {which: skinned_depth(path) for which, path in (("before", shot), ("after", deformed))}
    return sk, depths


def _plausible(sk):
    m = sk["metrics"]
    assert m["foot_slip_m"]["max"] <= 0.01
    assert m["idle_displacement_m"]["mean"] <= 0.005
    assert m["acceleration_ratio"] <= 1.25
    assert m["bone_length_change"]["max_relative"] <= 1e-4


from skin_shots import sphere_shot as _sphere_shot  # noqa: E402  (scripts/skin_shots.py)


@requires_shared()
def test_cesiumman_skin_clears_the_sphere(tmp_path):
    sk, d = _skin_after(SHOTS / "cesiumman_arm_sphere.usda", tmp_path)
    assert sk["body"]["kind"] == "skin" and sk["body"]["vertices"] > 1000
    sp = sk["metrics"]["skin_penetration_m"]
    assert d["before"] > 0.02 and sp["before"]["max"] == pytest.approx(d["before"], abs=1e-4)
    assert d["after"] <= 0.01 and sp["after"]["max"] <= 0.01
    # the body's measure is the skin's, where the capsules' stays above 1 cm
    assert sk["body_penetration_m"] == sp and sk["penetration_m"]["after"]["max"] > 0.01
    _plausible(sk)
    # the runs not kept never take less than nothing (the skin's stage overlaps the
    # others': taking their sum out of the whole had made it -0.07 s here)
    assert sk["timings_s"]["tries"] >= 0.0, sk["timings_s"]
    # `usdlattice evaluate` measures the skinned mesh the same way
    from usdlattice.qa.evaluate import evaluate_stages

    ev = evaluate_stages(str(SHOTS / "cesiumman_arm_sphere.usda"),
                         str(tmp_path / "cesiumman_arm_sphere.deformed.usda"))["skeletons"][0]
    for when in ("before", "after"):
        for k in ("max", "sum"):
            assert ev["skin_penetration_m"][when][k] == pytest.approx(sp[when][k], abs=1e-6)
        assert ev["skin_penetration_m"][when]["frames"] == sp[when]["frames"]


@requires_shared()
def test_riggedfigure_skin_clears_a_sphere(tmp_path):
    shot = _sphere_shot(USDSKEL / "RiggedFigure.usdz", tmp_path / "rigged_sphere.usda")
    sk, d = _skin_after(shot, tmp_path / "out")
    assert sk["body"]["kind"] == "skin"
    assert d["before"] > 0.02
    assert d["after"] <= 0.01
    _plausible(sk)


@requires_shared()
def test_bulky_skin_wider_than_the_body_radius_clears(tmp_path):
    shot = _sphere_shot(SHOTS / "cesiumman_arm_sphere.usda", tmp_path / "bulky.usda",
                        push_out=0.1, depth=0.06)
    sk, d = _skin_after(shot, tmp_path / "skin")
    assert d["before"] > 0.05
    assert d["after"] <= 0.01          # the skin as the body clears it
    assert sk["body"]["kind"] == "skin"
    # the limbs' fitted radii are wider than the default body radius (0.08 m)
    radii = sorted(sk["body"]["radius_m_by_bone"].values())
    assert radii[len(radii) // 2] > 0.08 + 0.02
    _plausible(sk)


def test_bulky_sample_torso_capsules_fail_the_skin_clears(tmp_path):
    """The sample character with a torso 1.7x an average adult's (18 cm half-depth at the
    chest) and a sphere 6 cm into its chest: 8 cm capsules around the bones never reach the
    sphere and leave the mesh in it; the skin as the body clears it to <= 1 cm."""
    from skin_shots import bulky_sample_shot

    shot = bulky_sample_shot(tmp_path / "bulky_sample.usda")
    cap, d_cap = _skin_after(shot, tmp_path / "capsules", "--body", "capsules")
    assert cap["body"]["kind"] == "capsules"
    assert cap["body_penetration_m"] == cap["penetration_m"]
    assert d_cap["before"] > 0.05
    assert d_cap["after"] > 0.01           # capsules leave the mesh in the sphere
    sk, d = _skin_after(shot, tmp_path / "skin")
    assert sk["body"]["kind"] == "skin"
    assert d["before"] == pytest.approx(d_cap["before"])
    assert d["after"] <= 0.01
    # the torso's fitted radii are far wider than the default body radius
    r = sk["body"]["radius_m_by_bone"]
    assert max(r["Chest"], r["Neck"]) > 0.08 + 0.05
    _plausible(sk)


def test_mesh_faces_read_as_triangles():
    """Skin.faces: every face of every bound Mesh fanned into triangles, indexing the
    concatenated points (the sample's body: quads along, triangles at the caps)."""
    from pxr import UsdGeom

    path = ROOT / "samples" / "walk_still_sphere.usda"
    st, info, sp, sd, sk = _read(path)
    n_tri = 0
    for m in sk.meshes:
        counts = np.asarray(UsdGeom.Mesh(st.GetPrimAtPath(m)).GetFaceVertexCountsAttr().Get())
        n_tri += int((counts - 2).sum())
    assert sk.faces.shape == (n_tri, 3)
    assert sk.faces.min() >= 0 and sk.faces.max() == sk.n_points - 1
    # no degenerate triangle
    assert all(len(set(f)) == 3 for f in sk.faces.tolist())


@requires_shared()
@pytest.mark.parametrize("what", ["blend shapes", "animated points"])
def test_what_the_skin_leaves_out_is_said(tmp_path, what):
    """CesiumMan's mesh swollen by 6 cm, by a blend shape at weight 1 or by time samples of
    its points: the skin (skinned from the points at the first time, without blend shapes)
    is measured clear where UsdSkel draws it up to 4 cm deep. The report's notes and
    ``evaluate``'s warnings say what is left out and by how much (6.0 cm); before, only a
    read warning named the blend shapes and nothing the animated points."""
    import json

    from pxr import Usd, UsdGeom, UsdSkel, Vt
    from usdlattice.cli import main
    from usdlattice.qa.evaluate import evaluate_stages

    root = "/CesiumMan/Geom/Z_UP/Armature/Skeleton_torso_joint_1_3"
    mesh_path, anim_path = root + "/Cesium_Man_2", "/CesiumMan/Animations/skelAnim_0"
    shot = tmp_path / "swollen.usda"
    st = Usd.Stage.CreateNew(str(shot))
    st.GetRootLayer().subLayerPaths.append(str(SHOTS / "cesiumman_arm_sphere.usda"))
    UsdGeom.SetStageMetersPerUnit(st, 1.0)       # the shot's own metadata
    UsdGeom.SetStageUpAxis(st, UsdGeom.Tokens.y)
    st.SetTimeCodesPerSecond(24.0)
    st.SetStartTimeCode(1.0)
    st.SetEndTimeCode(48.0)
    mesh = UsdGeom.Mesh(st.GetPrimAtPath(mesh_path))
    pts = np.array(mesh.GetPointsAttr().Get(), dtype=np.float64)
    out_dir = pts - pts.mean(axis=0)
    out_dir /= np.linalg.norm(out_dir, axis=1, keepdims=True)
    if what == "blend shapes":
        bs = UsdSkel.BlendShape.Define(st, mesh_path + "/Fat")
        bs.CreateOffsetsAttr(Vt.Vec3fArray.FromNumpy((0.06 * out_dir).astype(np.float32)))
        bs.CreatePointIndicesAttr(Vt.IntArray(list(range(len(pts)))))
        b = UsdSkel.BindingAPI(mesh.GetPrim())
        b.CreateBlendShapesAttr(Vt.TokenArray(["fat"]))
        b.CreateBlendShapeTargetsRel().SetTargets([bs.GetPath()])
        an = UsdSkel.Animation(st.GetPrimAtPath(anim_path))
        an.CreateBlendShapesAttr(Vt.TokenArray(["fat"]))
        an.CreateBlendShapeWeightsAttr(Vt.FloatArray([1.0]))
    else:
        for t in range(1, 49):
            mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(
                (pts + 0.06 * (t - 1) / 47 * out_dir).astype(np.float32)), Usd.TimeCode(t))
    st.GetRootLayer().Save()
    out, rep = tmp_path / "out", tmp_path / "r.json"
    assert main(["apply", str(shot), "--out", str(out), "--report", str(rep), "--quiet"]) == 0
    notes = [n for n in json.loads(rep.read_text())["skeletons"][0]["notes"]
             if n.startswith(mesh_path) and what in n]
    assert len(notes) == 1 and "up to 6.0 cm" in notes[0], notes
    ev = evaluate_stages(str(shot), str(out / "swollen.deformed.usda"))
    assert [w for w in ev["warnings"] if what in w and "up to 6.0 cm" in w], ev["warnings"]


@requires_shared()
def test_weights_that_do_not_sum_to_one_are_skinned_as_usdskel_does(tmp_path):
    """CesiumMan with the jointWeights of every other point scaled by 1.3 (an over in a
    stronger layer): UsdSkel skins them as authored, not normalised, and so does the skin
    here (to 1e-5 of the size, where normalising puts points centimetres off); one warning
    names the mesh and the sums."""
    import dataclasses

    from pxr import Usd, UsdSkel, Vt
    from usdlattice.solve.skin import skin_points
    from usdlattice.usd.skin import usdskel_skinned_points

    shot = sublayered_shot(tmp_path / "heavy.usda", SHARED / "shots" / "cesiumman_arm_sphere.usda")
    stage = Usd.Stage.Open(str(shot))
    stage.SetEditTarget(stage.GetRootLayer())
    mesh = next(p for p in stage.Traverse() if p.GetTypeName() == "Mesh"
                and p.HasAPI(UsdSkel.BindingAPI))
    pv = UsdSkel.BindingAPI(mesh).GetJointWeightsPrimvar()
    k = pv.GetElementSize()
    w = np.array(pv.Get(), dtype=np.float32).reshape(-1, k)
    w[::2] *= 1.3
    pv.Set(Vt.FloatArray.FromNumpy(w.ravel()))
    stage.GetRootLayer().Save()
    from usdlattice.usd import read, skin

    st = read.open_stage(str(shot), [])
    info = read.stage_info(st, str(shot))
    (sp, ap), = read.select_skeletons(st, str(shot))[:1]
    sd = read.read_skeleton(st, info, sp, ap)
    said = []
    sk = skin.read_skin(sp, sd.motion.joints, info.meters_per_unit, warn=said.append)
    X = skin_points(sk, sd.motion.world)
    G = usdskel_skinned_points(st, sp, sd.motion.times, info.meters_per_unit)
    size = float(np.ptp(G.reshape(-1, 3), axis=0).max())
    assert np.abs(X - G).max() <= 1e-5 * size
    # normalised weights would be far off what UsdSkel draws
    normed = dataclasses.replace(sk, weights=sk.weights / sk.weights.sum(axis=1, keepdims=True))
    assert np.abs(skin_points(normed, sd.motion.world) - G).max() > 0.01
    assert len(said) == 1 and "jointWeights sum to 1.3-1.3" in said[0], said
    assert str(mesh.GetPath()) in said[0] and f"on {len(w[::2])} of {len(w)} points" in said[0]
