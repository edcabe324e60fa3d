"""Writing real-world UsdSkel faithfully (issue 3): the override layer, round trips, units.

Round trip: STEM.deformed.usda read back with UsdSkel itself gives the solver's joint
positions (1e-4 m) and the source's exactly (1e-6 m) where the deformation did not touch.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

import stagebuilder as sb
from helpers import SHARED, requires_shared, sublayered_shot
from usdlattice import apply as apply_mod
from usdlattice.apply import Options
from usdlattice.errors import SkeletonError

CESIUM = ("usdskel", "CesiumMan.usdz")
CESIUM_SHOT = ("shots", "cesiumman_arm_sphere.usda")
FAST = dict(solver="igl", method="paper")
SAMPLES = Path(__file__).resolve().parents[1] / "samples"


# --------------------------------------------------------------------------- helpers
def run(monkeypatch, stage, out, warnings=None, **kw):
    """``apply.run`` that also returns, per skeleton, (motion, obstacles, deformation)."""
    deformed, motions = [], []
    orig = apply_mod.deform

    def capture(motion, obstacles, settings, anim_to_skel=None, progress=None):
        res = orig(motion, obstacles, settings, anim_to_skel, progress)
        motions.append(motion)              # the motion in stage axes, meters
        deformed.append((obstacles, res))
        return res

    monkeypatch.setattr(apply_mod, "deform", capture)
    opts = {**FAST, **kw}
    rep = apply_mod.run(Options(stage=str(stage), out=None if out is None else str(out), **opts),
                        warn=None if warnings is None else warnings.append)
    return rep, [(m, o, r) for m, (o, r) in zip(motions, deformed)]


def _untouched(motion, res, tol=1e-9):
    """(F,J) bool: the joint and all its ancestors have the source world transform."""
    d = np.abs(res.world - motion.world).max(axis=(2, 3)) <= tol
    out = d.copy()
    for j, p in enumerate(motion.parents):
        if p >= 0:
            out[:, j] &= out[:, p]
    return out


def round_trip(rep, captured, source):
    """Compare the deformed stage (via UsdSkel) with the solver and the source.

    Returns ``{skeleton: (max error vs solver, max error vs source where untouched,
    touched fraction)}`` in meters.
    """
    from pxr import Usd, UsdGeom

    root = rep["outputs"]["root"]
    mpu = float(UsdGeom.GetStageMetersPerUnit(Usd.Stage.Open(str(source))))
    out = {}
    for motion, _, res in captured:
        Wd, td = sb.usd_joint_world(root, motion.skeleton)
        np.testing.assert_array_equal(td, motion.times)
        Pd = Wd[:, :, 3, :3] * mpu
        err = float(np.abs(Pd - res.world[:, :, 3, :3]).max())
        # the source as UsdSkel draws it at the motion's times (its keys, and the frames
        # between keys farther apart than a frame)
        Ws, ts = sb.usd_joint_world(str(source), motion.skeleton, motion.times)
        u = _untouched(motion, res)
        err_u = float(np.abs(Pd - Ws[:, :, 3, :3] * mpu)[u].max()) if u.any() else 0.0
        out[motion.skeleton] = (err, err_u, 1.0 - float(u.mean()))
        assert err < 1e-4, f"{motion.skeleton}: deformed stage differs from the solver by {err} m"
        assert err_u <= 1e-6, f"{motion.skeleton}: untouched joints moved by {err_u} m"
    return out


def bone_lengths(P, parents):
    return np.stack([np.linalg.norm(P[:, j] - P[:, p], axis=-1)
                     for j, p in enumerate(parents) if p >= 0], axis=1)


def layer_prims(layer):
    specs = []
    layer.Traverse(layer.pseudoRoot.path,
                   lambda p: specs.append(p) if p.IsPrimPath() else None)
    return [layer.GetPrimAtPath(p) for p in specs]


# --------------------------------------------------------------------------- the override layer
def test_override_layer_holds_only_overs_in_animation_order_at_source_times(tmp_path,
                                                                             monkeypatch):
    """37 tcps vs 24 fps, uneven non-integer times, reversed joint order, animation outside
    the SkelRoot: overs only, all three arrays at the source's times, nothing rescaled."""
    from pxr import Sdf, Usd

    times = np.array([0.0, 1.0, 2.0, 2.5, 3.0, 4.25, 5.0, 6.0, 7.5, 8.0, 9.0, 11.0])
    clip = sb.figure(times=times)
    order = list(range(clip.n_joints))[::-1]
    stage = sb.new_stage(tmp_path / "src" / "shot.usda", tcps=37.0, fps=24.0, start=0, end=11)
    sb.character(stage, clip, anim="/Anims/Swing", order=order)
    sb.add_sphere(stage, "/Obstacles/S0", center=sb.hand_sphere_center(clip), radius=0.15)
    src = sb.save(stage, "/Character")
    rep, cap = run(monkeypatch, src, tmp_path / "out")
    assert rep["skeletons"][0]["penetration_m"]["before"]["max"] > 0.02
    anim = Sdf.Layer.FindOrOpen(rep["outputs"]["anim"])
    prims = layer_prims(anim)
    assert {str(p.path) for p in prims} == {"/Anims", "/Anims/Swing"}
    assert all(p.specifier == Sdf.SpecifierOver for p in prims)
    assert all(p.typeName == "" for p in prims)
    spec = anim.GetPrimAtPath("/Anims/Swing")
    assert sorted(spec.attributes.keys()) == ["rotations", "scales", "translations"]
    assert "joints" not in spec.attributes  # order comes from the source's own joints
    samples = sb.anim_samples(rep["outputs"]["anim"], "/Anims/Swing")
    for name in ("translations", "rotations", "scales"):
        assert list(samples[name]) == list(times), name
    # values in the ANIMATION's joint order: untouched joints equal the source values
    src_samples = sb.anim_samples(src, "/Anims/Swing")
    np.testing.assert_array_equal(np.stack(list(samples["scales"].values())),
                                  np.stack(list(src_samples["scales"].values())))
    motion, _, res = cap[0]
    untouched = _untouched(motion, res)
    a2s = np.array(order)
    for f, t in enumerate(times):
        for a, j in enumerate(a2s):
            if untouched[f, j]:
                np.testing.assert_array_equal(samples["translations"][t][a],
                                              src_samples["translations"][t][a])
                np.testing.assert_array_equal(samples["rotations"][t][a],
                                              src_samples["rotations"][t][a])
    # metadata of every written layer = the source stage's
    src_layer = Sdf.Layer.FindOrOpen(str(src))
    for key in ("anim", "lattice", "root"):
        lyr = Sdf.Layer.FindOrOpen(rep["outputs"][key])
        assert lyr.timeCodesPerSecond == 37.0 and lyr.framesPerSecond == 24.0, key
        assert lyr.startTimeCode == 0.0 and lyr.endTimeCode == 11.0, key
        assert lyr.defaultPrim == "Character", key
        assert lyr.pseudoRoot.GetInfo("metersPerUnit") == 1.0, key
        assert lyr.pseudoRoot.GetInfo("upAxis") == "Y", key
    assert src_layer.timeCodesPerSecond == 37.0
    # composed: the deformed stage samples at exactly the source times (no tcps rescale)
    d = Usd.Stage.Open(rep["outputs"]["root"])
    assert d.GetTimeCodesPerSecond() == 37.0
    attr = d.GetPrimAtPath("/Anims/Swing").GetAttribute("translations")
    assert attr.GetTimeSamples() == list(times)
    round_trip(rep, cap, src)


def test_referenced_animation_with_offset_and_scale_lands_at_the_same_stage_times(
        tmp_path, monkeypatch):
    from pxr import Sdf, Usd, UsdSkel

    clip = sb.figure(times=np.arange(10.0))
    a = sb.new_stage(tmp_path / "lib" / "anim.usda", tcps=24.0)
    sb.add_animation(a, "/Anim", clip)
    sb.save(a, "/Anim")
    stage = sb.new_stage(tmp_path / "shot.usda", start=10, end=28)
    sb.add_skelroot(stage, "/Character")
    sb.add_skeleton(stage, "/Character/Skel", clip)
    prim = stage.DefinePrim("/Character/Anim")
    prim.GetReferences().AddReference("./lib/anim.usda", Sdf.LayerOffset(10.0, 2.0))
    sb.bind(stage, "/Character/Skel", "/Character/Anim")
    W0 = sb.usd_joint_world(stage, "/Character/Skel")[0]
    P0 = W0[:, :, 3, :3]
    center = P0[5, 4] + np.array([0, 0, 0.12])
    sb.add_sphere(stage, "/Obstacles/S0", center=center, radius=0.15)
    src = sb.save(stage, "/Character")
    rep, cap = run(monkeypatch, src, tmp_path / "out")
    # the keys land 2 time codes apart: the frame between each two is read and written too
    stage_times = list(np.arange(10.0, 10.0 + 2.0 * clip.times[-1] + 1.0))
    np.testing.assert_array_equal(cap[0][0].times, stage_times)
    # the override sits in a sublayer of the new root without offset: its times ARE stage times
    samples = sb.anim_samples(rep["outputs"]["anim"], "/Character/Anim")
    assert list(samples["translations"]) == stage_times
    d = Usd.Stage.Open(rep["outputs"]["root"])
    q = UsdSkel.Cache().GetAnimQuery(UsdSkel.Animation(d.GetPrimAtPath("/Character/Anim")))
    assert list(q.GetJointTransformTimeSamples()) == stage_times
    s = Usd.Stage.Open(str(src))
    qs = UsdSkel.Cache().GetAnimQuery(UsdSkel.Animation(s.GetPrimAtPath("/Character/Anim")))
    assert list(qs.GetJointTransformTimeSamples()) == list(10.0 + 2.0 * clip.times)   # keys
    # between samples the override interpolates like the source (same sample times)
    errs = round_trip(rep, cap, src)
    assert errs["/Character/Skel"][2] > 0  # something was deformed


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("case", ["reversed", "subset", "skelroot_binding", "ancestors",
                                  "units_cm", "units_inch_z"])
def test_round_trip_generated(tmp_path, monkeypatch, case):
    clip = sb.figure(times=np.arange(12.0))
    units, up = 1.0, "Y"
    R = np.eye(3)
    if case == "units_cm":
        units = 0.01
    if case == "units_inch_z":
        units, up, R = 0.0254, "Z", sb.Y_TO_Z
    c = sb.convert_clip(clip, R=R, units=units, up=up)
    stage = sb.new_stage(tmp_path / "shot.usda", units=units, up=up)
    kw = {}
    if case == "reversed":
        kw["order"] = list(range(c.n_joints))[::-1]
    if case == "subset":
        kw["order"] = [0, 1, 3, 4, 7, 8, 9, 10]  # head and right arm take rest transforms
    root = "/Character"
    if case == "ancestors":
        sb.add_xform(stage, "/World", [("translate", {0: (0, 0, 0), 11: (2, 0, 0)}),
                                       ("rotateY", 30.0)])
        sb.add_xform(stage, "/World/Zup", [("rotateX", -90.0)])
        root = "/World/Zup/Character"
        c = sb.convert_clip(clip, R=sb.Y_TO_Z)  # Z-up skeleton space, as CesiumMan
    sb.character(stage, c, root=root, bind_on="root" if case == "skelroot_binding" else "skel",
                 anim="/Anims/A" if case == "skelroot_binding" else None, **kw)
    W = sb.usd_joint_world(stage, root + "/Skel")[0]
    P = W[:, :, 3, :3]
    sb.add_sphere(stage, "/Obstacles/S0", center=P[6, 4], radius=0.1 / units)  # on the hand
    src = sb.save(stage)
    rep, cap = run(monkeypatch, src, tmp_path / "out")
    assert rep["skeletons"][0]["penetration_m"]["before"]["max"] > 0.01
    errs = round_trip(rep, cap, src)
    (err, err_u, touched), = errs.values()
    assert touched > 0
    motion, _, res = cap[0]
    bl0 = bone_lengths(motion.positions, motion.parents)
    bl1 = bone_lengths(res.world[:, :, 3, :3], motion.parents)
    np.testing.assert_allclose(bl1, bl0, atol=1e-6)


def _run_without(tmp_path, monkeypatch, joint):
    """The figure with ``joint`` left out of its animation and a sphere at its hand's
    path, through ``run``: (rep, cap, src, warnings)."""
    clip = sb.figure(times=np.arange(12.0))
    order = [j for j in range(clip.n_joints) if j != joint]
    stage = sb.new_stage(tmp_path / "shot.usda")
    sb.character(stage, clip, order=order)
    sb.add_sphere(stage, "/Obstacles/S0", center=sb.hand_sphere_center(clip), radius=0.2)
    src = sb.save(stage)
    warnings = []
    rep, cap = run(monkeypatch, src, tmp_path / "out", warnings)
    return rep, cap, src, warnings


def test_undriven_root_joint_keeps_its_rest_transform(tmp_path, monkeypatch):
    """A joint the animation does not hold cannot be moved by an override: the refit keeps
    it at rest (no post-pass), so the solver's result is the file's."""
    # no hips: the root takes its rest transform
    rep, cap, src, warnings = _run_without(tmp_path, monkeypatch, 0)
    motion, _, res = cap[0]
    np.testing.assert_allclose(res.world[:, 0], motion.world[:, 0], atol=1e-12)
    assert any("hips" in w and "not in the animation" in w for w in warnings), warnings
    round_trip(rep, cap, src)


def test_sublayer_with_other_time_codes_per_second(tmp_path, monkeypatch):
    """A 37 tcps shot sublayering a 24 tcps motion: USD scales the sublayer's times by
    37/24; the override is written in (and lands at) the stage's times, not rescaled again."""
    from pxr import Usd

    clip = sb.figure(times=np.arange(0.0, 24.0, 2.0))
    m = sb.new_stage(tmp_path / "motion.usda", tcps=24.0, fps=24.0)
    sb.character(m, clip)
    sb.save(m, "/Character")
    stage = sb.new_stage(tmp_path / "shot.usda", tcps=37.0, fps=24.0)
    stage.GetRootLayer().subLayerPaths.append("./motion.usda")
    W = sb.usd_joint_world(stage, "/Character/Skel")[0]
    sb.add_sphere(stage, "/Obstacles/S0", center=W[6, 4, 3, :3], radius=0.1)
    src = sb.save(stage, "/Character")
    rep, cap = run(monkeypatch, src, tmp_path / "out")
    # the keys land 2 x 37/24 time codes apart at 24 frames per second: one frame between
    stage_times = list(np.arange(2 * len(clip.times) - 1) * 37.0 / 24.0)
    np.testing.assert_allclose(cap[0][0].times, stage_times)
    samples = sb.anim_samples(rep["outputs"]["anim"], "/Character/Skel/Anim")
    np.testing.assert_allclose(list(samples["rotations"]), stage_times)
    d = Usd.Stage.Open(rep["outputs"]["root"])
    got = d.GetPrimAtPath("/Character/Skel/Anim").GetAttribute("rotations").GetTimeSamples()
    np.testing.assert_allclose(got, stage_times)
    round_trip(rep, cap, src)


def _eyes_clip():
    """A head with two eyes mirrored by a negative joint scale (like OpenUSD's test rig)."""
    names = ["root", "neck", "head", "eye_L", "eye_R", "arm", "hand"]
    parents = np.array([-1, 0, 1, 2, 2, 1, 5])
    base = sb.figure(times=np.arange(10.0))
    F = len(base.times)
    rest_t = np.array([[0, 1.0, 0], [0, 0.45, 0], [0, 0.2, 0], [0.04, 0.06, 0.08],
                       [-0.04, 0.06, 0.08], [0.2, 0.0, 0], [0, -0.55, 0]])
    J = len(names)
    s = np.ones((F, J, 3))
    s[:, 4] = (-1.0, 1.0, 1.0)
    s[:, 3] = (1.0, 1.0, 1.0)
    q = np.zeros((F, J, 4))
    q[..., 0] = 1
    for f in range(F):
        q[f, 5] = sb.axis_quat([1, 0, 0], -0.9 * np.sin(np.pi * f / (F - 1)))
        q[f, 2] = sb.axis_quat([0, 1, 0], 0.5 * np.sin(np.pi * f / (F - 1)))
    t = np.repeat(rest_t[None], F, 0)
    rest = sb.local_matrices(rest_t, np.tile([1.0, 0, 0, 0], (J, 1)), s[0])
    return sb.Clip(joints=sb.joint_paths(parents, names), parents=parents, rest=rest,
                   times=base.times, t=t, q=q, s=s)


def test_negative_joint_scales_are_kept(tmp_path, monkeypatch):
    clip = _eyes_clip()
    stage = sb.new_stage(tmp_path / "eyes.usda")
    sb.character(stage, clip)
    W = sb.usd_joint_world(stage, "/Character/Skel")[0]
    P = W[:, :, 3, :3]
    # a sphere in front of the face and the swinging hand: both are deformed
    sb.add_sphere(stage, "/Obstacles/S0", center=P[5, 6] + np.array([0, 0, 0.1]), radius=0.15)
    sb.add_sphere(stage, "/Obstacles/S1", center=P[5, 2] + np.array([0, 0, 0.15]), radius=0.1)
    src = sb.save(stage)
    rep, cap = run(monkeypatch, src, tmp_path / "out")
    samples = sb.anim_samples(rep["outputs"]["anim"], "/Character/Skel/Anim")
    for t, v in samples["scales"].items():
        np.testing.assert_array_equal(v, clip.s[0])
    motion, _, res = cap[0]
    assert np.linalg.det(res.world[:, 4, :3, :3]).max() < 0  # the mirrored eye stays mirrored
    np.testing.assert_allclose(bone_lengths(res.world[:, :, 3, :3], motion.parents),
                               bone_lengths(motion.positions, motion.parents), atol=1e-6)
    errs = round_trip(rep, cap, src)
    assert list(errs.values())[0][2] > 0


# --------------------------------------------------------------------------- real shots
@pytest.mark.parametrize("shot", ["cmu_walk_still_sphere.usda", "walk_still_sphere.usda"])
def test_real_shots_with_non_body_joints(tmp_path, monkeypatch, shot):
    """CMU zero-length joints and Bandai's ground-projected root: no capsules, and the
    pose refit keeps every bone length."""
    src = sb.shared("shots", shot)
    if not src.exists():
        pytest.skip(f"real test data {src} not found (../shared/data)")
    rep, cap = run(monkeypatch, src, tmp_path / "out")
    motion, _, res = cap[0]
    P0 = motion.positions
    L = np.stack([np.linalg.norm(P0[:, j] - P0[:, p], axis=-1) if p >= 0 else np.zeros(len(P0))
                  for j, p in enumerate(motion.parents)], 1)
    zero = [j for j in range(motion.n_joints) if motion.parents[j] >= 0 and L[:, j].mean() < 1e-4]
    varying = [j for j in range(motion.n_joints) if motion.parents[j] >= 0 and
               np.ptp(L[:, j]) > 1e-3 * max(L[:, j].mean(), 1e-9) + 1e-4]
    if shot.startswith("cmu"):
        assert zero, "CMU has zero-length joints"
    else:
        assert varying, "Bandai's root -> hips distance varies"
    bones = {tuple(b) for b in res.bones.tolist()}
    for j in zero + varying:
        assert (int(motion.parents[j]), j) not in bones
    rigid = [j for j in range(motion.n_joints) if motion.parents[j] >= 0 and j not in varying]
    L1 = np.stack([np.linalg.norm(res.world[:, j, 3, :3] - res.world[:, motion.parents[j], 3, :3],
                                  axis=-1) for j in rigid], 1)
    np.testing.assert_allclose(L1, L[:, rigid], atol=1e-6)
    rep_sk = rep["skeletons"][0]
    assert rep_sk["penetration_m"]["after"]["max"] < rep_sk["penetration_m"]["before"]["max"]
    round_trip(rep, cap, src)


@sb.need_shared(*CESIUM_SHOT)
@pytest.mark.parametrize("method", ["paper", "default"])
def test_cesiumman_arm_sphere(tmp_path, monkeypatch, method):
    """Deforms the arm without moving the character as a whole; round trip; validators."""
    src = sb.shared(*CESIUM_SHOT)
    rep, cap = run(monkeypatch, src, tmp_path / method, method=method)
    motion, _, res = cap[0]
    pen = rep["skeletons"][0]["penetration_m"]
    assert pen["after"]["max"] < pen["before"]["max"]
    np.testing.assert_allclose(bone_lengths(res.world[:, :, 3, :3], motion.parents),
                               bone_lengths(motion.positions, motion.parents), atol=1e-6)
    round_trip(rep, cap, src)
    new = sb.validation_errors(rep["outputs"]["root"]) - sb.validation_errors(src)
    assert not new, new
    root_disp = np.linalg.norm(res.world[:, 0, 3, :3] - motion.world[:, 0, 3, :3], axis=-1)
    assert root_disp.max() < 0.03, (method, root_disp.max())


# --------------------------------------------------------------------------- usdz
@sb.need_shared(*CESIUM)
def test_usdz_source_writes_to_out(tmp_path, monkeypatch):
    src = sb.shared(*CESIUM)
    stage_dir = tmp_path / "pkg"
    stage_dir.mkdir()
    shutil.copyfile(src, stage_dir / "CesiumMan.usdz")
    from pxr import Usd

    # a shot next to the copy that sublayers it and adds the shared shot's sphere
    shot = tmp_path / "pkg" / "shot.usda"
    s = sb.new_stage(shot, units=1.0, start=1, end=48)
    s.GetRootLayer().subLayerPaths.append("./CesiumMan.usdz")
    sb.add_sphere(s, "/Obstacles/Still0", center=(0.3, 0.8, 0.25), radius=0.15)
    sb.save(s, "/CesiumMan")
    before = sb_digest(stage_dir / "CesiumMan.usdz")
    # 1. the package directly, with --out
    rep, cap = run(monkeypatch, stage_dir / "CesiumMan.usdz", tmp_path / "out1")
    assert os.path.dirname(rep["outputs"]["root"]) == str(tmp_path / "out1")
    round_trip(rep, cap, stage_dir / "CesiumMan.usdz")
    d = Usd.Stage.Open(rep["outputs"]["root"])
    assert d.GetRootLayer().subLayerPaths[-1].endswith("CesiumMan.usdz")
    monkeypatch.undo()
    # 2. the package directly, no --out: outputs next to the package, never inside it
    rep, cap = run(monkeypatch, stage_dir / "CesiumMan.usdz", None)
    for p in rep["outputs"].values():
        assert os.path.dirname(p) == str(stage_dir), p
        assert ".usdz" not in os.path.dirname(p)
    monkeypatch.undo()
    # 3. the shot that sublayers the package
    rep, cap = run(monkeypatch, shot, tmp_path / "out3")
    assert rep["skeletons"][0]["penetration_m"]["before"]["max"] > 0.02
    round_trip(rep, cap, shot)
    assert sb_digest(stage_dir / "CesiumMan.usdz") == before


def sb_digest(path):
    import hashlib

    return hashlib.sha256(open(path, "rb").read()).hexdigest()


@sb.need_shared(*CESIUM)
def test_out_inside_a_usdz_is_refused(tmp_path):
    from usdlattice.errors import OutputError

    src = tmp_path / "CesiumMan.usdz"
    shutil.copyfile(sb.shared(*CESIUM), src)
    with pytest.raises(OutputError, match="usdz"):
        apply_mod.run(Options(stage=str(src), out=str(src) + "/inside", **FAST))


# --------------------------------------------------------------------------- instancing
def test_animation_in_an_instance_is_refused_naming_it(tmp_path):
    src = sb.instanced_animation_stage(tmp_path / "s.usda")
    with pytest.raises(SkeletonError) as exc:
        apply_mod.run(Options(stage=str(src), out=str(tmp_path / "out"), **FAST))
    msg = str(exc.value)
    assert "/World/Inst/Character/Anim" in msg and "instance" in msg and "\n" not in msg
    assert not (tmp_path / "out").exists() or not os.listdir(tmp_path / "out")


def test_animation_in_an_instance_refused_by_the_writer_too():
    """write.build_anim_layer itself refuses an instance-proxy animation."""
    from usdlattice.usd import write

    class SD:
        instance_proxy = True

        class anim:
            path = "/World/Inst/Anim"

    info = type("I", (), dict(meters_per_unit=1.0, up_axis="Y", tcps=24.0, fps=24.0, start=None,
                              end=None, default_prim=""))()
    with pytest.raises(SkeletonError, match="/World/Inst/Anim"):
        write.build_anim_layer(info, [SD()], [None], {})


def test_skeleton_in_an_instance_with_animation_outside(tmp_path, monkeypatch):
    """The Skeleton is an instance proxy (no over possible or needed); its animation is an
    ordinary prim outside the instance: deformed, and only that animation is overridden."""
    from pxr import Sdf

    clip = sb.figure(times=np.arange(12.0))
    stage = sb.instanced_skeletons_stage(tmp_path / "s.usda", clip, (("A", 0.0), ("B", 3.0)))
    sb.add_sphere(stage, "/Obstacles/S0", center=sb.hand_sphere_center(clip), radius=0.15)
    src = sb.save(stage)
    rep, cap = run(monkeypatch, src, tmp_path / "out", skeletons=["/World/A/Body/Skel"])
    anim = Sdf.Layer.FindOrOpen(rep["outputs"]["anim"])
    assert {str(p.path) for p in layer_prims(anim)} == {"/Anims", "/Anims/A"}
    round_trip(rep, cap, src)
    # B is untouched
    Wb0 = sb.usd_joint_world(str(src), "/World/B/Body/Skel")[0]
    Wb1 = sb.usd_joint_world(rep["outputs"]["root"], "/World/B/Body/Skel")[0]
    np.testing.assert_array_equal(Wb0, Wb1)


# --------------------------------------------------------------------------- several skeletons
def _two_character_stage(tmp_path):
    """A swings its arm into B's path; B walks past, still (its arm hangs)."""
    a = sb.figure(times=np.arange(12.0))
    b = sb.convert_clip(sb.figure(times=np.arange(12.0), swing=0.0), offset_m=(0.1, 0.0, 0.45))
    stage = sb.new_stage(tmp_path / "two.usda")
    sb.character(stage, a, root="/A")
    sb.character(stage, b, root="/B")
    return sb.save(stage)


@pytest.mark.parametrize("which", ["sample", "generated"])
def test_obstacle_skeleton_only_the_avoiding_character_is_deformed(tmp_path, monkeypatch, which):
    from pxr import Sdf

    path = SAMPLES / "attack_two_characters.usda"
    if which == "sample":  # the project's sample: the defender avoids the attacker
        if not path.exists():
            pytest.skip(f"{path} not generated yet")
        avoid, other = "/Defender/Skel", "/Attacker/Skel"
    else:
        path = _two_character_stage(tmp_path)
        avoid, other = "/A/Skel", "/B/Skel"
    rep, cap = run(monkeypatch, path, tmp_path / "out", obstacle_skeletons=[other])
    assert [m.skeleton for m, _, _ in cap] == [avoid]
    obst = cap[0][1]
    assert obst.n_capsules > 0
    anim = Sdf.Layer.FindOrOpen(rep["outputs"]["anim"])
    overs = {str(p.path) for p in layer_prims(anim)}
    assert cap[0][0].animation in overs
    from pxr import Usd, UsdSkel

    st = Usd.Stage.Open(str(path))
    bound = UsdSkel.BindingAPI(st.GetPrimAtPath(other)).GetInheritedAnimationSource()
    assert str(bound.GetPath()) not in overs
    pen = rep["skeletons"][0]["penetration_m"]
    assert pen["before"]["max"] > 0
    round_trip(rep, cap, path)
    W0 = sb.usd_joint_world(str(path), other)[0]
    W1 = sb.usd_joint_world(rep["outputs"]["root"], other)[0]
    np.testing.assert_array_equal(W0, W1)


def test_every_animated_skeleton_is_processed(tmp_path, monkeypatch):
    path = _two_character_stage(tmp_path)
    rep, cap = run(monkeypatch, path, tmp_path / "out")
    assert [m.skeleton for m, _, _ in cap] == ["/A/Skel", "/B/Skel"]
    round_trip(rep, cap, path)
    monkeypatch.undo()
    rep, cap = run(monkeypatch, path, tmp_path / "out2", skeletons=["/B/Skel"])
    assert [m.skeleton for m, _, _ in cap] == ["/B/Skel"]
    with pytest.raises(SkeletonError, match="/A/Skel.*/B/Skel|/B/Skel.*/A/Skel"):
        apply_mod.run(Options(stage=str(path), out=str(tmp_path / "o3"), skeletons=["/X"],
                              **FAST))


# --------------------------------------------------------------------------- units and axes
def _punch_clip():
    src = sb.shared("motions", "bandai_punch_left.usda")
    shot = sb.shared("shots", "punch_moving_sphere.usda")
    if not (src.exists() and shot.exists()):
        pytest.skip("real test data ../shared/data/motions/bandai_punch_left.usda not found")
    from pxr import Usd, UsdGeom

    clip = sb.load_clip(src)
    st = Usd.Stage.Open(str(shot))
    sph = UsdGeom.Sphere(st.GetPrimAtPath("/Obstacles/Moving0"))
    mpu = UsdGeom.GetStageMetersPerUnit(st)
    centers = np.stack([np.array(sph.ComputeLocalToWorldTransform(Usd.TimeCode(t)))[3, :3]
                        for t in clip.times]) * mpu
    return clip, centers, float(sph.GetRadiusAttr().Get()) * mpu


@pytest.mark.parametrize("solver", ["ours", "igl"])
@pytest.mark.parametrize("method", ["paper", "default"])
def test_same_motion_in_cm_y_up_and_m_z_up_deforms_the_same(tmp_path, monkeypatch, method,
                                                             solver):
    """REQUIRED: Bandai's punch authored in cm/Y-up and, rotated +90 degrees about X and
    scaled, in m/Z-up, with the shot's moving sphere at the matching place in each."""
    clip, centers, radius = _punch_clip()
    assert clip.units == 0.01 and clip.up == "Y"
    out, lattices = {}, {}
    for tag, units, up, R in (("cmY", 0.01, "Y", np.eye(3)), ("mZ", 1.0, "Z", sb.Y_TO_Z)):
        c = sb.convert_clip(clip, R=R, units=units, up=up)
        stage = sb.new_stage(tmp_path / tag / "punch.usda", units=units, up=up, tcps=30, fps=30,
                             start=float(c.times[0]), end=float(c.times[-1]))
        sb.character(stage, c)
        sb.add_sphere(stage, "/Obstacles/Moving0",
                      center={float(t): centers[f] @ R.T / units for f, t in enumerate(c.times)},
                      radius=radius / units)
        src = sb.save(stage, "/Character")
        rep, cap = run(monkeypatch, src, tmp_path / tag / "out", method=method, solver=solver)
        round_trip(rep, cap, src)
        motion, _, res = cap[0]
        # map into the cm/Y-up frame (meters)
        P = res.world[:, :, 3, :3] @ R
        out[tag] = (motion.positions @ R, P, rep["skeletons"][0]["penetration_m"])
        lattices[tag] = _lattice_points(rep["outputs"]["lattice"], units, R)
        monkeypatch.undo()
    src_y, def_y, pen_y = out["cmY"]
    src_z, def_z, pen_z = out["mZ"]
    np.testing.assert_allclose(src_z, src_y, atol=1e-5)
    assert np.abs(def_y - src_y).max() > 0.02  # it was deformed
    err = float(np.abs(def_z - def_y).max())
    assert err < 0.002, f"cm/Y-up and m/Z-up results differ by {err * 1000:.2f} mm"
    assert pen_y["before"]["max"] == pytest.approx(pen_z["before"]["max"], abs=1e-5)
    # the lattice layers show the same grid, in each stage's own axes and units
    for mesh in lattices["cmY"]:
        a, b = lattices["cmY"][mesh], lattices["mZ"][mesh]
        assert a.shape == b.shape
        np.testing.assert_allclose(a, b, atol=2e-3 if mesh.endswith("Deformed") else 1e-5)


def _lattice_points(path, units, R):
    """Points of the lattice layer's meshes in meters, in the cm/Y-up frame, sorted."""
    from pxr import Usd, UsdGeom

    st = Usd.Stage.Open(str(path))
    pts = {}
    for prim in st.Traverse():
        if prim.IsA(UsdGeom.Mesh):
            pts[str(prim.GetPath())] = \
                np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(), float) * units @ R
    out = {}
    for p, V in pts.items():
        if p.endswith("/Rest"):
            order = np.lexsort(np.round(V, 3).T[::-1])  # one order for rest and deformed
            out[p] = V[order]
            out[p[:-len("Rest")] + "Deformed"] = pts[p[:-len("Rest")] + "Deformed"][order]
    assert out
    return out


# --------------------------------------------------------------------------- validation
def test_validators_report_nothing_new(tmp_path, monkeypatch):
    clip = sb.figure(times=np.arange(12.0))
    stage = sb.new_stage(tmp_path / "shot.usda", start=0, end=11)
    sb.character(stage, clip)
    sb.add_sphere(stage, "/Obstacles/S0", center=sb.hand_sphere_center(clip), radius=0.15)
    src = sb.save(stage, "/Character")
    rep, cap = run(monkeypatch, src, tmp_path / "out")
    before = sb.validation_errors(src)
    for key in ("root", "anim"):
        new = sb.validation_errors(rep["outputs"][key]) - before
        assert not new, (key, new)
    # the lattice layer opened on its own: it carries the source's defaultPrim (as every
    # written layer does) but defines only /UsdLattice, which is all the validators mind
    new = sb.validation_errors(rep["outputs"]["lattice"]) - before
    assert {n for _, n, _ in new} <= {"MissingDefaultPrim"}, new


# --------------------------------------------------------------------------- one-line refusals
def _cli(capsys, argv):
    from usdlattice.cli import main

    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:
        code = exc.code
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    return code, err


@pytest.mark.parametrize("case", ["unknown", "shared", "instance", "both"])
def test_refusals_are_one_clear_line(tmp_path, capsys, case):
    clip = sb.figure()
    stage = sb.new_stage(tmp_path / "s.usda")
    extra = []
    if case == "instance":
        stage.CreateClassPrim("/Proto")
        sb.character(stage, clip, root="/Proto/Character")
        inst = stage.DefinePrim("/World/Inst")
        inst.GetInherits().AddInherit("/Proto")
        inst.SetInstanceable(True)
        expect = ["/World/Inst/Character/Skel/Anim", "instance"]
    else:
        sb.character(stage, clip, root="/A")
        sb.add_skelroot(stage, "/B")
        sb.add_skeleton(stage, "/B/Skel", clip)
        if case == "shared":
            sb.bind(stage, "/B/Skel", "/A/Skel/Anim")
            expect = ["/A/Skel", "/B/Skel", "share", "/A/Skel/Anim"]
        elif case == "unknown":
            extra = ["--skeleton", "/Nope"]
            expect = ["/Nope", "/A/Skel", "/B/Skel"]
        else:
            extra = ["--skeleton", "/A/Skel", "--obstacle-skeleton", "/A/Skel"]
            expect = ["/A/Skel", "--obstacle-skeleton"]
    src = sb.save(stage)
    code, err = _cli(capsys, ["apply", src, "--out", tmp_path / "out", "--solver", "igl",
                              "--quiet", *extra])
    assert code == 1, err
    assert len(err) == 1 and err[0].startswith("usdlattice: error: "), err
    for word in expect:
        assert word in err[0], (word, err[0])


@sb.need_shared(*("usdskel", "RiggedFigure.usdz"))
def test_rigged_figure_two_keyframes_round_trip(tmp_path, monkeypatch):
    """Only two keyframes (t = 0, 30): the override holds those two and the 29 frames
    between them that UsdSkel interpolates (and a renderer draws)."""
    from pxr import Usd

    pkg = tmp_path / "RiggedFigure.usdz"
    shutil.copyfile(sb.shared("usdskel", "RiggedFigure.usdz"), pkg)
    shot = tmp_path / "shot.usda"
    s = sb.new_stage(shot, start=0, end=30)
    s.GetRootLayer().subLayerPaths.append("./RiggedFigure.usdz")
    skel = "/RiggedFigure/Geom/Z_UP/Armature/torso_joint_1_2/Skeleton"
    W = sb.usd_joint_world(s, skel)[0]
    hand = int(np.argmax(np.linalg.norm(W[1, :, 3, :3] - W[0, :, 3, :3], axis=-1)))
    sb.add_sphere(s, "/Obstacles/S0", center=W[1, hand, 3, :3] + np.array([0, 0, 0.05]),
                  radius=0.08)
    sb.save(s, "/RiggedFigure")
    rep, cap = run(monkeypatch, shot, tmp_path / "out")
    assert rep["skeletons"][0]["penetration_m"]["before"]["max"] > 0.05
    samples = sb.anim_samples(rep["outputs"]["anim"], "/RiggedFigure/Animations/skelAnim_0")
    assert {k: list(v) for k, v in samples.items()} == {n: list(np.arange(31.0))
                                                        for n in samples}
    errs = round_trip(rep, cap, shot)
    assert list(errs.values())[0][2] > 0
    d = Usd.Stage.Open(rep["outputs"]["root"])
    assert d.GetPrimAtPath(skel).IsValid()


def test_out_folder_named_like_a_package_is_fine(tmp_path, monkeypatch):
    src, clip, sp, ap = sb.figure_stage(tmp_path / "shot.usda")
    out = tmp_path / "results.usdz"  # a folder, not a package
    rep, cap = run(monkeypatch, src, out)
    assert os.path.isdir(out) and os.path.dirname(rep["outputs"]["root"]) == str(out)


def test_non_uniform_sphere_warns_once_for_several_skeletons(tmp_path, monkeypatch):
    a = sb.figure(times=np.arange(12.0))
    b = sb.convert_clip(a, offset_m=(2.0, 0.0, 0.0))
    stage = sb.new_stage(tmp_path / "two.usda")
    sb.character(stage, a, root="/A")
    sb.character(stage, b, root="/B")
    sb.add_sphere(stage, "/Obstacles/E", ops=[("translate", sb.hand_sphere_center(a)),
                                              ("scale", (1.0, 2.0, 1.0))], radius=0.08)
    src = sb.save(stage)
    warnings = []
    rep, cap = run(monkeypatch, src, tmp_path / "out", warnings)
    assert len(cap) == 2
    assert len([w for w in warnings if "non-uniform" in w]) == 1, warnings


def test_sparse_keys_are_deformed_on_every_frame_between(tmp_path, monkeypatch):
    """Keys eight frames apart, a sphere beside the swinging hand's path between two keys:
    the frames between keys (which UsdSkel interpolates and a renderer draws) are read,
    deformed and written, so the drawn motion clears there too. Before, only the keys
    were, and the hand went 5 cm into the sphere between them with the keys clear."""
    from usdlattice.solve.body import frame_penetration, rigid_bones

    clip = sb.figure(times=np.arange(0.0, 25.0, 8.0))
    stage = sb.new_stage(tmp_path / "shot.usda", start=0, end=24)
    sb.character(stage, clip)
    W = sb.usd_joint_world(stage, "/Character/Skel", [4.0])[0]
    center = W[0, 4, 3, :3] + np.array([0.09, 0, 0])
    sb.add_sphere(stage, "/Obstacles/S0", center=center, radius=0.06)
    src = sb.save(stage, "/Character")
    rep, cap = run(monkeypatch, src, tmp_path / "out", method="default")
    motion = cap[0][0]
    np.testing.assert_array_equal(motion.times, np.arange(25.0))
    samples = sb.anim_samples(rep["outputs"]["anim"], "/Character/Skel/Anim")
    assert sorted(samples) == ["rotations", "scales", "translations"]
    assert all(list(v) == list(np.arange(25.0)) for v in samples.values())
    round_trip(rep, cap, src)      # the written frames are the solver's, and UsdSkel draws them
    # the capsules of the drawn motion at every frame, source and result, against the sphere
    from usdlattice.types import Obstacles

    obst = Obstacles(names=["S0"], centers=np.tile(center, (25, 1, 1)),
                     radii=np.full((25, 1), 0.06))
    r = rep["skeletons"][0]["settings"]["body_radius_m"]
    keys = np.isin(motion.times, clip.times)
    bones, _ = rigid_bones(motion.positions, motion.parents, motion.world)
    before = frame_penetration(motion.positions, bones, obst, r).max(axis=1)
    Wd = sb.usd_joint_world(rep["outputs"]["root"], "/Character/Skel", motion.times)[0]
    after = frame_penetration(Wd[:, :, 3, :3], bones, obst, r).max(axis=1)
    assert before[~keys].max() > 0.03 and before[keys].max() <= 0.0, before
    assert after.max() <= 0.01, after


def test_an_undriven_leaf_is_not_warned_about(tmp_path, monkeypatch):
    """The hand the sphere pushes is left out of the animation: a leaf (a DCC's end joint)
    hangs from its turning parent, so no warning names it; the hips left out still are."""
    hand = 4
    assert hand not in sb.figure().parents
    rep, cap, src, warnings = _run_without(tmp_path, monkeypatch, hand)
    motion, _, res = cap[0]
    assert np.abs(res.Q[:, hand] - res.world[:, hand, 3, :3]).max() > 1e-3   # asked, not held
    assert not any("not in the animation" in w for w in warnings), warnings
    round_trip(rep, cap, src)


@requires_shared()
@pytest.mark.parametrize("scale", [(1.0, 1.3, 1.0), (1.3, 1.3, 1.3)])
def test_bone_lengths_changed_under_a_non_uniform_scale_are_explained(tmp_path, monkeypatch,
                                                                      scale):
    """The shared walk with its left upper arm scaled non-uniformly (an over): the forearm
    below is sheared, so its length depends on its direction, and the refit turns it out
    of the sphere without keeping that length. One note (and warning) gives the change, the
    bone and the joint with the scale; the same arm scaled uniformly keeps every length and
    says nothing."""
    from pxr import Gf, Usd, UsdSkel, Vt

    path = sublayered_shot(tmp_path / "scaled.usda", SHARED / "shots" / "walk_still_sphere.usda")
    stage = Usd.Stage.Open(str(path))
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/Character/Skel/Anim"))
    joints = [str(j) for j in anim.GetJointsAttr().Get()]
    sc = list(anim.GetScalesAttr().Get())
    sc[next(i for i, j in enumerate(joints) if j.endswith("/UpperArm_L"))] = Gf.Vec3h(*scale)
    anim.GetScalesAttr().Set(Vt.Vec3hArray(sc))
    stage.GetRootLayer().Save()
    said = []
    rep, cap = run(monkeypatch, path, tmp_path / "out", warnings=said, method="default",
                   solver="ours")
    sk = rep["skeletons"][0]
    assert sk["penetration_m"]["after"]["max"] <= 0.01
    change = sk["metrics"]["bone_length_change"]["max_relative"]
    notes = [n for n in sk["notes"] if n.startswith("bone lengths change")]
    if len(set(scale)) == 1:
        assert change < 1e-4 and not notes, (change, notes)
        return
    assert change > 1e-2
    assert len(notes) == 1, sk["notes"]
    assert f"by up to {change * 100:.2g} %" in notes[0]
    assert "LowerArm_L -> Hand_L" in notes[0] and "UpperArm_L above it has a non-uniform" \
        in notes[0]
    assert sum(notes[0] in w for w in said) == 1
