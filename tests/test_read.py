"""Reading real-world UsdSkel faithfully (issue 3): skeletons, animations, time, units, obstacles.

Each case is checked against UsdSkel's own answers (``stagebuilder.usd_joint_world``) or
against an independent NumPy forward kinematics of the authored data, on the real assets
where one exists and on small generated stages otherwise.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import stagebuilder as sb
from usdlattice.usd import read, scene
from usdlattice.errors import AnimationError, ObstacleError, SkeletonError

CESIUM = ("usdskel", "CesiumMan.usdz")
RIGGED = ("usdskel", "RiggedFigure.usdz")
LBS = ("usdskel", "lbs.usda")


def _open(path):
    stage = read.open_stage(str(path))
    return stage, read.stage_info(stage, str(path))


def _read(path, skeleton=None):
    stage, info = _open(path)
    sel = read.select_skeletons(stage, str(path), [skeleton] if skeleton else None)
    assert len(sel) == 1
    return read.read_skeleton(stage, info, *sel[0]), info


def _fk_world(clip: sb.Clip, skel_to_world):
    """Independent joint world matrices (stage units): clip FK times ``(F,4,4)`` prim matrices."""
    return clip.skel_space() @ np.asarray(skel_to_world)[:, None]


def _xform(ops):
    """Row-vector matrix of a list of (kind, value) ops, in xformOpOrder (first op applied last)."""
    M = np.eye(4)
    for kind, v in ops:
        A = np.eye(4)
        if kind == "translate":
            A[3, :3] = v
        elif kind == "scale":
            A[:3, :3] = np.diag(v)
        elif kind in ("rotateX", "rotateY", "rotateZ"):
            ax = "XYZ".index(kind[-1])
            c, s = math.cos(math.radians(v)), math.sin(math.radians(v))
            R = np.eye(3)
            i, k = [(1, 2), (2, 0), (0, 1)][ax]
            R[i, i], R[i, k], R[k, i], R[k, k] = c, -s, s, c
            A[:3, :3] = R.T
        elif kind == "transform":
            A = np.asarray(v, float)
        M = A @ M
    return M


# --------------------------------------------------------------------------- animation binding
@sb.need_shared(*CESIUM)
def test_cesiumman_animation_outside_skelroot_and_z_up_skeleton_space():
    path = sb.shared(*CESIUM)
    sd, info = _read(path)
    m = sd.motion
    assert m.animation == "/CesiumMan/Animations/skelAnim_0"
    assert m.skeleton.endswith("/Skeleton") and "/Z_UP/" in m.skeleton
    assert info.up_axis == "Y" and m.up == 1 and info.meters_per_unit == 1.0
    assert len(m.times) == 48 and m.times[0] == 1.0
    W, times = sb.usd_joint_world(str(path), m.skeleton)
    np.testing.assert_array_equal(times, m.times)
    np.testing.assert_allclose(m.world, W, atol=1e-9)
    # the Z_UP xform really rotates the skeleton: the body stands along stage Y
    P = m.positions
    assert np.ptp(P[0, :, 1]) > 1.0 and P[0, :, 1].min() > -0.05
    assert not np.allclose(m.skel_world[0, :3, :3], np.eye(3))


@sb.need_shared(*CESIUM)
def test_cesiumman_independent_forward_kinematics():
    """Positions equal NumPy FK of the authored local components under the prim transforms."""
    from pxr import Usd, UsdGeom

    path = sb.shared(*CESIUM)
    sd, info = _read(path)
    m, a = sd.motion, sd.anim
    clip = sb.Clip(joints=m.joints, parents=m.parents, rest=sd.rest_local, times=m.times,
                   t=np.zeros((len(m.times), m.n_joints, 3)),
                   q=np.tile([1.0, 0, 0, 0], (len(m.times), m.n_joints, 1)),
                   s=np.ones((len(m.times), m.n_joints, 3)))
    clip.t[:, a.anim_to_skel] = a.translations
    clip.q[:, a.anim_to_skel] = a.rotations
    clip.s[:, a.anim_to_skel] = a.scales
    stage = Usd.Stage.Open(str(path))
    prim = stage.GetPrimAtPath(m.skeleton)
    S = np.stack([np.array(UsdGeom.XformCache(Usd.TimeCode(t)).GetLocalToWorldTransform(prim))
                  for t in m.times])
    np.testing.assert_allclose(m.positions, _fk_world(clip, S)[:, :, 3, :3], atol=1e-5)


def test_animation_source_on_skelroot_is_inherited(tmp_path):
    clip = sb.figure()
    stage = sb.new_stage(tmp_path / "s.usda")
    sp, ap = sb.character(stage, clip, anim="/Anims/Walk", bind_on="root")
    path = sb.save(stage, "/Character")
    sd, _ = _read(path)
    assert sd.motion.animation == "/Anims/Walk"
    np.testing.assert_allclose(sd.motion.positions, clip.positions_m(), atol=1e-6)


def test_skeleton_binding_beats_skelroot_binding(tmp_path):
    """skel:animationSource on the Skeleton wins over the SkelRoot's, as in UsdSkel."""
    clip = sb.figure()
    other = sb.convert_clip(clip, offset_m=(1.0, 0.0, 0.0))
    stage = sb.new_stage(tmp_path / "s.usda")
    sp, ap = sb.character(stage, clip)
    sb.add_animation(stage, "/Anims/Other", other)
    sb.bind(stage, "/Character", "/Anims/Other")
    path = sb.save(stage)
    sd, _ = _read(path)
    assert sd.motion.animation == ap
    W, _ = sb.usd_joint_world(str(path), sp)
    np.testing.assert_allclose(sd.motion.world, W, atol=1e-9)


# --------------------------------------------------------------------------- transforms
def test_animated_rotated_ancestors_and_time_sampled_skelroot(tmp_path):
    clip = sb.figure(times=np.arange(8.0))
    stage = sb.new_stage(tmp_path / "s.usda")
    top = [("translate", {0: (0, 0, 0), 7: (3, 0, 1)}), ("rotateY", {0: 0.0, 7: 90.0})]
    mid = [("rotateX", -90.0), ("scale", (2.0, 2.0, 2.0))]
    sb.add_xform(stage, "/World", top)
    sb.add_xform(stage, "/World/Zup", mid)
    root = "/World/Zup/Character"
    sb.character(stage, clip, root=root)
    sb.apply_ops(stage.GetPrimAtPath(root), [("translate", {0: (0, 0, 0), 3.5: (0, 1, 0),
                                                            7: (0, 0, 0)})])
    path = sb.save(stage)
    sd, _ = _read(path)
    W, _ = sb.usd_joint_world(str(path), root + "/Skel")
    np.testing.assert_allclose(sd.motion.world, W, atol=1e-9)
    # independent: interpolate the authored ops by hand
    S = []
    for t in clip.times:
        u = t / 7.0
        tt = [("translate", (3 * u, 0, u)), ("rotateY", 90.0 * u)]
        ry = (t / 3.5) if t <= 3.5 else (7 - t) / 3.5
        S.append(_xform([("translate", (0, ry, 0))]) @ _xform(mid) @ _xform(tt))
    np.testing.assert_allclose(sd.motion.world, _fk_world(clip, np.stack(S)), atol=1e-5)


def test_skeleton_inside_an_instance_gets_the_instance_transform(tmp_path):
    """UsdSkel's ComputeJointWorldTransforms works on the prototype; usdlattice must not."""
    clip = sb.figure()
    stage = sb.instanced_skeletons_stage(tmp_path / "s.usda", clip, (("A", 2.0), ("B", -2.0)))
    path = sb.save(stage)
    sd, _ = _read(path, "/World/A/Body/Skel")
    assert stage.GetPrimAtPath("/World/A/Body/Skel").IsInstanceProxy()
    expect = clip.positions_m() + np.array([2.0, 0, 0])
    np.testing.assert_allclose(sd.motion.positions, expect, atol=1e-6)


# --------------------------------------------------------------------------- joint order
@pytest.mark.parametrize("kind", ["reversed", "subset"])
def test_animation_joint_order_and_subset(tmp_path, kind):
    clip = sb.figure()
    J = clip.n_joints
    order = list(range(J))[::-1] if kind == "reversed" else [4, 0, 3, 1, 7]
    stage = sb.new_stage(tmp_path / "s.usda")
    sb.character(stage, clip, order=order)
    path = sb.save(stage)
    sd, _ = _read(path)
    assert sd.anim.joints == [clip.joints[i] for i in order]
    np.testing.assert_array_equal(sd.anim.anim_to_skel, order)
    np.testing.assert_allclose(sd.anim.translations, clip.t[:, order], atol=1e-6)
    # undriven joints take the Skeleton's rest transforms (UsdSkel.AnimMapper)
    ref = sb.Clip(**{**clip.__dict__})
    ref.t, ref.q, ref.s = clip.t.copy(), clip.q.copy(), clip.s.copy()
    from usdlattice.solve.pose import decompose

    rt, rq, rs = decompose(clip.rest)
    for j in set(range(J)) - set(order):
        ref.t[:, j], ref.q[:, j], ref.s[:, j] = rt[j], rq[j], rs[j]
    np.testing.assert_allclose(sd.motion.positions, ref.positions_m(), atol=1e-6)
    W, _ = sb.usd_joint_world(str(path), "/Character/Skel")
    np.testing.assert_allclose(sd.motion.world, W, atol=1e-9)


def test_animation_joint_not_in_skeleton_is_ignored(tmp_path):
    clip = sb.figure()
    stage = sb.new_stage(tmp_path / "s.usda")
    sb.character(stage, clip)
    anim = stage.GetPrimAtPath("/Character/Skel/Anim")
    from pxr import UsdSkel, Vt

    a = UsdSkel.Animation(anim)
    joints = list(a.GetJointsAttr().Get())
    joints[2] = "not/a/joint"
    a.GetJointsAttr().Set(Vt.TokenArray(joints))
    path = sb.save(stage)
    sd, _ = _read(path)
    assert sd.anim.anim_to_skel[2] == -1
    W, _ = sb.usd_joint_world(str(path), "/Character/Skel")
    np.testing.assert_allclose(sd.motion.world, W, atol=1e-9)


@pytest.mark.parametrize("missing", ["scales", "rotations"])
def test_incomplete_animation_is_refused(tmp_path, missing):
    """UsdSkel ignores an animation missing one of its three arrays; say so, do not guess."""
    clip = sb.figure()
    stage = sb.new_stage(tmp_path / "s.usda")
    sb.add_skelroot(stage, "/Character")
    sb.add_skeleton(stage, "/Character/Skel", clip)
    sb.add_animation(stage, "/Character/Skel/Anim", clip,
                     attrs={"translations", "rotations", "scales"} - {missing})
    sb.bind(stage, "/Character/Skel", "/Character/Skel/Anim")
    path = sb.save(stage)
    with pytest.raises(AnimationError, match=f"no {missing}.*rest pose"):
        _read(path)


def test_non_unit_quaternions_are_refused(tmp_path):
    clip = sb.figure()
    clip.q = clip.q * 1.5
    stage = sb.new_stage(tmp_path / "s.usda")
    sb.character(stage, clip)
    path = sb.save(stage)
    with pytest.raises(AnimationError, match="unit quaternions"):
        _read(path)


# --------------------------------------------------------------------------- time
def test_uneven_non_integer_times_and_37_tcps(tmp_path):
    times = np.array([0.0, 0.5, 1.25, 3.0, 3.1, 7.75])
    clip = sb.figure(times=times)
    stage = sb.new_stage(tmp_path / "s.usda", tcps=37.0, fps=24.0, start=0.0, end=7.75)
    sb.character(stage, clip)
    path = sb.save(stage)
    sd, info = _read(path)
    assert info.tcps == 37.0 and info.fps == 24.0
    # the keys, and the 4.65-wide gap (three frames of 37/24 time codes) cut in three
    np.testing.assert_allclose(sd.motion.times, [0.0, 0.5, 1.25, 3.0, 3.1, 3.1 + 4.65 / 3,
                                                 3.1 + 2 * 4.65 / 3, 7.75])
    keys = np.isin(sd.motion.times, times)
    assert keys.sum() == len(times)
    np.testing.assert_allclose(sd.motion.positions[keys], clip.positions_m(), atol=1e-6)
    W, _ = sb.usd_joint_world(str(path), sd.motion.skeleton, sd.motion.times)
    np.testing.assert_allclose(sd.motion.world, W, atol=1e-9)


@sb.need_shared(*RIGGED)
def test_rigged_figure_two_keyframes():
    path = sb.shared(*RIGGED)
    sd, _ = _read(path)
    # two keys, and the 29 frames between them that UsdSkel interpolates
    np.testing.assert_array_equal(sd.motion.times, np.arange(31.0))
    W, _ = sb.usd_joint_world(str(path), sd.motion.skeleton, sd.motion.times)
    np.testing.assert_allclose(sd.motion.world, W, atol=1e-9)


def test_referenced_animation_with_layer_offset_reads_stage_time(tmp_path):
    """An animation in another layer, referenced with offset 10 and scale 2: stage time."""
    from pxr import Sdf

    clip = sb.figure(times=np.array([0.0, 1.0, 2.5, 4.0]))
    a = sb.new_stage(tmp_path / "anim.usda")
    sb.add_animation(a, "/Anim", clip)
    sb.save(a, "/Anim")
    stage = sb.new_stage(tmp_path / "shot.usda")
    sb.add_skelroot(stage, "/Character")
    sb.add_skeleton(stage, "/Character/Skel", clip)
    prim = stage.DefinePrim("/Character/Anim")
    prim.GetReferences().AddReference("./anim.usda", Sdf.LayerOffset(10.0, 2.0))
    sb.bind(stage, "/Character/Skel", "/Character/Anim")
    path = sb.save(stage)
    sd, _ = _read(path)
    # the keys at stage time, and the frames between them (one time code each)
    np.testing.assert_allclose(sd.motion.times, np.arange(10.0, 19.0))
    keys = np.isin(sd.motion.times, 10.0 + 2.0 * clip.times)
    assert keys.sum() == len(clip.times)
    np.testing.assert_allclose(sd.motion.positions[keys], clip.positions_m(), atol=1e-6)


# --------------------------------------------------------------------------- units and axes
@pytest.mark.parametrize("units", [0.01, 1.0, 0.0254, 0.056444])
@pytest.mark.parametrize("up", ["Y", "Z"])
def test_units_and_up_axis(tmp_path, units, up):
    base = sb.figure()
    R = np.eye(3) if up == "Y" else sb.Y_TO_Z
    clip = sb.convert_clip(base, R=R, units=units, up=up)
    stage = sb.new_stage(tmp_path / "s.usda", units=units, up=up)
    sb.character(stage, clip)
    sb.add_sphere(stage, "/Obstacles/S", center=np.array([0.1, 0.2, 0.3]) / units,
                  radius=0.25 / units)
    path = sb.save(stage)
    sd, info = _read(path)
    assert info.meters_per_unit == pytest.approx(units) and info.up_axis == up
    assert sd.motion.up == (1 if up == "Y" else 2)
    np.testing.assert_allclose(sd.motion.positions, base.positions_m() @ R.T, atol=1e-6)
    obst = scene.read_obstacles(stage, info, sd.motion.times)
    np.testing.assert_allclose(obst.centers[0, 0], [0.1, 0.2, 0.3], atol=1e-9)
    np.testing.assert_allclose(obst.radii[:, 0], 0.25, atol=1e-9)


def test_unauthored_meters_per_unit_falls_back_to_centimeters(tmp_path):
    clip = sb.convert_clip(sb.figure(), units=0.01)
    stage = sb.new_stage(tmp_path / "s.usda", author_units=False)
    sb.character(stage, clip)
    path = sb.save(stage)
    sd, info = _read(path)
    assert info.meters_per_unit == 0.01
    np.testing.assert_allclose(sd.motion.positions, sb.figure().positions_m(), atol=1e-6)


@sb.need_shared(*LBS)
def test_lbs_no_meters_per_unit_and_skinned_sphere_is_not_an_obstacle():
    path = sb.shared(*LBS)
    warnings = []
    stage, info = _open(path)
    assert info.meters_per_unit == 0.01
    assert "metersPerUnit" not in stage.GetRootLayer().pseudoRoot.ListInfoKeys()
    sd, _ = _read(path)
    W, _ = sb.usd_joint_world(str(path), "/Root/Skeleton")
    np.testing.assert_allclose(sd.motion.world[..., :3, :3], W[..., :3, :3], atol=1e-12)
    np.testing.assert_allclose(sd.motion.positions, W[:, :, 3, :3] * 0.01, atol=1e-12)
    # /Root/Sphere is rigidly skinned to joint1: part of the character, not an obstacle
    obst = scene.read_obstacles(stage, info, sd.motion.times, warn=warnings.append)
    assert "/Root/Sphere" not in obst.names
    assert any("/Root/Sphere" in w and "skinned" in w for w in warnings)


# --------------------------------------------------------------------------- skeleton selection
def _two_characters(tmp_path, shared_anim=False):
    clip = sb.figure()
    other = sb.convert_clip(clip, offset_m=(1.5, 0.0, 0.0))
    stage = sb.new_stage(tmp_path / "two.usda")
    sb.character(stage, clip, root="/A")
    if shared_anim:
        sb.add_skelroot(stage, "/B")
        sb.add_skeleton(stage, "/B/Skel", other)
        sb.bind(stage, "/B/Skel", "/A/Skel/Anim")
    else:
        sb.character(stage, other, root="/B")
    sb.add_skelroot(stage, "/C")
    sb.add_skeleton(stage, "/C/Skel", clip)  # no animation
    return sb.save(stage), stage


def test_every_animated_skeleton_or_only_those_named(tmp_path):
    path, _ = _two_characters(tmp_path)
    stage, _ = _open(path)
    sel = read.select_skeletons(stage, str(path))
    assert [str(p.GetPath()) for p, _ in sel] == ["/A/Skel", "/B/Skel"]
    sel = read.select_skeletons(stage, str(path), ["/B/Skel"])
    assert [str(p.GetPath()) for p, _ in sel] == ["/B/Skel"]
    sel = read.select_skeletons(stage, str(path), exclude=["/B/Skel"])
    assert [str(p.GetPath()) for p, _ in sel] == ["/A/Skel"]


def test_unknown_skeleton_lists_those_found(tmp_path):
    path, _ = _two_characters(tmp_path)
    stage, _ = _open(path)
    with pytest.raises(SkeletonError) as exc:
        read.select_skeletons(stage, str(path), ["/Nope/Skel"])
    msg = str(exc.value)
    assert "/Nope/Skel" in msg and "/A/Skel" in msg and "/B/Skel" in msg and "/C/Skel" in msg
    assert "\n" not in msg
    with pytest.raises(SkeletonError, match="no bound SkelAnimation"):
        read.select_skeletons(stage, str(path), ["/C/Skel"])


def test_shared_animation_is_refused_naming_both(tmp_path):
    path, _ = _two_characters(tmp_path, shared_anim=True)
    stage, _ = _open(path)
    for wanted in (None, ["/A/Skel"], ["/B/Skel"]):
        with pytest.raises(SkeletonError) as exc:
            read.select_skeletons(stage, str(path), wanted)
        msg = str(exc.value)
        assert "/A/Skel" in msg and "/B/Skel" in msg and "/A/Skel/Anim" in msg


def test_skeleton_both_deformed_and_obstacle_is_refused(tmp_path):
    path, _ = _two_characters(tmp_path)
    stage, _ = _open(path)
    with pytest.raises(SkeletonError, match="both"):
        read.select_skeletons(stage, str(path), ["/A/Skel"], exclude=["/A/Skel"])


# --------------------------------------------------------------------------- packages, instances
@sb.need_shared(*CESIUM)
def test_usdz_package_and_the_shot_that_sublayers_it():
    sd1, i1 = _read(sb.shared(*CESIUM))
    sd2, i2 = _read(sb.shared("shots", "cesiumman_arm_sphere.usda"))
    np.testing.assert_allclose(sd1.motion.world, sd2.motion.world, atol=0)
    assert i1.default_prim == i2.default_prim == "CesiumMan"


def test_animation_inside_an_instance_is_refused(tmp_path):
    path = sb.instanced_animation_stage(tmp_path / "s.usda")
    st, info = _open(path)
    sel = read.select_skeletons(st, str(path))
    with pytest.raises(SkeletonError) as exc:
        read.read_skeleton(st, info, *sel[0])
    assert "/World/Inst/Character/Anim" in str(exc.value) and "instance" in str(exc.value)


# --------------------------------------------------------------------------- obstacles
def _obstacle_stage(tmp_path, build):
    clip = sb.figure(times=np.arange(5.0))
    stage = sb.new_stage(tmp_path / "o.usda", units=0.01)
    sb.character(stage, sb.convert_clip(clip, units=0.01))
    build(stage)
    path = sb.save(stage)
    st, info = _open(path)
    return st, info, clip.times


def test_sphere_under_animated_parent_with_op_stacks(tmp_path):
    M = np.eye(4)
    M[3, :3] = (10, 20, 30)

    def build(stage):
        sb.add_xform(stage, "/Obstacles", [("translate", {0: (0, 0, 0), 4: (400, 0, 0)})])
        sb.add_xform(stage, "/Obstacles/Rot", [("rotateZ", 90.0)])
        sb.add_sphere(stage, "/Obstacles/Rot/A", ops=[("translate", (100, 0, 0)),
                                                       ("scale", (2, 2, 2))], radius=5)
        sb.add_sphere(stage, "/Obstacles/B", ops=[("transform", M)], radius={0: 10, 4: 30})

    st, info, times = _obstacle_stage(tmp_path, build)
    warnings = []
    obst = scene.read_obstacles(st, info, times, warn=warnings.append)
    assert obst.names == ["/Obstacles/Rot/A", "/Obstacles/B"]
    dx = times * 1.0  # 400 cm over 4 time codes -> 1 m per code
    np.testing.assert_allclose(obst.centers[:, 0], np.stack([dx, np.ones(5), np.zeros(5)], 1),
                               atol=1e-9)
    np.testing.assert_allclose(obst.radii[:, 0], 0.10, atol=1e-12)
    np.testing.assert_allclose(obst.centers[:, 1], np.stack([dx + 0.1, np.full(5, 0.2),
                                                             np.full(5, 0.3)], 1), atol=1e-9)
    np.testing.assert_allclose(obst.radii[:, 1], 0.10 + 0.05 * times, atol=1e-12)
    assert not warnings


def test_non_uniform_scale_gives_bounding_sphere_and_warns_once(tmp_path):
    def build(stage):
        sb.add_xform(stage, "/Obstacles", [("scale", (1, 3, 1))])
        sb.add_sphere(stage, "/Obstacles/E", ops=[("translate", {0: (0, 0, 0), 4: (0, 0, 40)}),
                                                  ("rotateZ", 45.0), ("scale", (2, 1, 1))],
                      radius=10)

    st, info, times = _obstacle_stage(tmp_path, build)
    warnings = []
    obst = scene.read_obstacles(st, info, times, warn=warnings.append)
    M = _xform([("rotateZ", 45.0), ("scale", (2, 1, 1))]) @ _xform([("scale", (1, 3, 1))])
    r = 0.10 * np.linalg.svd(M[:3, :3], compute_uv=False).max()
    assert r > 0.10 * 3 * math.sqrt(0.5) + 0.01  # more than the largest row norm
    np.testing.assert_allclose(obst.radii[:, 0], r, atol=1e-9)
    assert len([w for w in warnings if "non-uniform" in w]) == 1


def test_invisible_sphere_is_no_obstacle_at_that_time(tmp_path):
    def build(stage):
        sb.add_sphere(stage, "/Obstacles/V", center=(0, 100, 0), radius=10,
                      visibility={0: "inherited", 2: "invisible", 3: "inherited"})
        sb.add_xform(stage, "/Hidden")
        sb.add_sphere(stage, "/Hidden/H", center=(0, 100, 0), radius=10)
        stage.GetPrimAtPath("/Hidden").CreateAttribute(
            "visibility", __import__("pxr").Sdf.ValueTypeNames.Token).Set("invisible")

    st, info, times = _obstacle_stage(tmp_path, build)
    obst = scene.read_obstacles(st, info, times)
    np.testing.assert_allclose(obst.radii[:, obst.names.index("/Obstacles/V")],
                               [0.1, 0.1, 0.0, 0.1, 0.1])
    np.testing.assert_array_equal(obst.radii[:, obst.names.index("/Hidden/H")], 0.0)


def test_spheres_from_referenced_and_sublayered_layers(tmp_path):
    from pxr import Sdf

    lib = sb.new_stage(tmp_path / "lib.usda", units=0.01)
    sb.add_xform(lib, "/Prop", [("translate", {0: (0, 0, 0), 4: (0, 40, 0)})])
    sb.add_sphere(lib, "/Prop/Ball", center=(10, 0, 0), radius=5)
    sb.save(lib, "/Prop")
    sub = sb.new_stage(tmp_path / "sub.usda", units=0.01)
    sb.add_sphere(sub, "/Set/Rock", center=(0, 0, 50), radius=20)
    sb.save(sub)

    def build(stage):
        stage.GetRootLayer().subLayerPaths.append("./sub.usda")
        sb.add_xform(stage, "/Props", [("translate", (100, 0, 0))])
        p = stage.DefinePrim("/Props/Ball1")
        p.GetReferences().AddReference("./lib.usda", Sdf.LayerOffset(0.0, 0.5))

    st, info, times = _obstacle_stage(tmp_path, build)
    obst = scene.read_obstacles(st, info, times)
    b = obst.names.index("/Props/Ball1/Ball")
    r = obst.names.index("/Set/Rock")
    # scale 0.5: the reference's 4 codes of motion take 2 stage codes
    y = np.minimum(times / 2.0, 1.0) * 0.4
    np.testing.assert_allclose(obst.centers[:, b], np.stack([np.full(5, 1.1), y, np.zeros(5)], 1),
                               atol=1e-9)
    np.testing.assert_allclose(obst.centers[:, r], np.tile([0, 0, 0.5], (5, 1)), atol=1e-9)
    np.testing.assert_allclose(obst.radii[:, r], 0.2)


def test_still_sphere_is_read_once_moving_sphere_every_sample(tmp_path, monkeypatch):
    """Cost grows with what is animated: a still sphere's transform is computed once, a
    moving one's at every sample (through one ``UsdGeom.XformCache`` per time), and only
    the sphere whose transform varies asks for it again."""
    from pxr import UsdGeom

    def build(stage):
        sb.add_sphere(stage, "/Obstacles/Still", center=(0, 100, 0), radius=10)
        sb.add_sphere(stage, "/Obstacles/Moving", center={0: (0, 0, 0), 4: (0, 0, 100)},
                      radius=10)
        sb.add_sphere(stage, "/Obstacles/Growing", center=(0, 0, 300), radius={0: 10, 4: 20})

    st, info, times = _obstacle_stage(tmp_path, build)
    calls = {}
    real_cache, real_xf = UsdGeom.XformCache, UsdGeom.Xformable

    class CountingCache:
        def __init__(self, *a):
            self._c = real_cache(*a)

        def GetLocalToWorldTransform(self, prim):
            p = str(prim.GetPath())
            calls[p] = calls.get(p, 0) + 1
            return self._c.GetLocalToWorldTransform(prim)

        def __getattr__(self, name):
            return getattr(self._c, name)

    class CountingXformable:  # the per-prim path must not be taken for spheres
        def __init__(self, prim):
            self._x = real_xf(prim)
            self._p = str(prim.GetPath())

        def ComputeLocalToWorldTransform(self, tc):
            calls[self._p] = calls.get(self._p, 0) + 1
            return self._x.ComputeLocalToWorldTransform(tc)

        def __getattr__(self, name):
            return getattr(self._x, name)

        def __bool__(self):
            return bool(self._x)

    monkeypatch.setattr(UsdGeom, "XformCache", CountingCache)
    monkeypatch.setattr(UsdGeom, "Xformable", CountingXformable)
    try:
        obst = scene.read_obstacles(st, info, times)
    finally:
        monkeypatch.setattr(UsdGeom, "XformCache", real_cache)
        monkeypatch.setattr(UsdGeom, "Xformable", real_xf)
    assert calls == {"/Obstacles/Still": 1, "/Obstacles/Moving": len(times),
                     "/Obstacles/Growing": 1}
    s = obst.names.index("/Obstacles/Still")
    np.testing.assert_allclose(obst.centers[:, s], np.tile([0, 1.0, 0], (5, 1)))
    g = obst.names.index("/Obstacles/Growing")
    np.testing.assert_allclose(obst.centers[:, g], np.tile([0, 0, 3.0], (5, 1)))
    np.testing.assert_allclose(obst.radii[:, g], 0.1 + 0.1 * times / 4)


def test_bad_radius_is_refused(tmp_path):
    def build(stage):
        sb.add_sphere(stage, "/Obstacles/Bad", center=(0, 0, 0), radius={0: 10, 2: -1})

    st, info, times = _obstacle_stage(tmp_path, build)
    with pytest.raises(ObstacleError, match="/Obstacles/Bad"):
        scene.read_obstacles(st, info, times)


def test_obstacle_skeleton_capsules(tmp_path):
    path, _ = _two_characters(tmp_path)
    stage, info = _open(path)
    times = np.arange(12.0)
    caps, names = scene.read_capsule_obstacles(stage, info, times, ["/B/Skel"], 0.08)
    W, _ = sb.usd_joint_world(str(path), "/B/Skel", times)
    P = W[:, :, 3, :3]
    assert caps.shape[:2] == (12, len(names)) and len(names) == 10
    for c, n in enumerate(names):
        a, b = map(int, n.split(":")[-1].split("-"))
        np.testing.assert_allclose(caps[:, c, 0], P[:, a], atol=1e-9)
        np.testing.assert_allclose(caps[:, c, 1], P[:, b], atol=1e-9)
    with pytest.raises(SkeletonError, match="/A/Skel"):
        scene.read_capsule_obstacles(stage, info, times, ["/Nope"], 0.08)


def test_frame_times_cut_each_gap_evenly():
    """The frames between keys: a gap of at least one and a half frames is cut into as many
    equal parts as it holds frames (rounded), so keys on twos at 30 time codes a second,
    with framesPerSecond left at USD's 24 (a frame is 1.25 time codes), get the odd time
    codes between them, not a 1.25 grid; keys denser than whole time codes are left as they
    are. Keys off whole time codes and no denser (retimed 24 -> 30 fps: 1.25 apart; a
    half-frame offset) give the whole time codes between the first and the last key, with
    those two, leaving to them a whole time code within a quarter of them."""
    ft = read.frame_times
    np.testing.assert_allclose(ft(np.arange(0.0, 10.0, 2.0), 30.0 / 24.0), np.arange(9.0))
    np.testing.assert_allclose(ft(np.array([0.0, 30.0]), 1.0), np.arange(31.0))
    for dense in (np.arange(0.0, 3.0, 0.5), np.arange(10.0), np.arange(0.0, 8.0, 0.8),
                  np.arange(0.0, 3.0, 0.25) + 0.1):
        np.testing.assert_array_equal(ft(dense, 1.0), dense)
    np.testing.assert_array_equal(ft(np.array([0.0, 1.4, 2.8]), 1.0), [0.0, 1.0, 2.0, 2.8])
    np.testing.assert_array_equal(ft(1001.0 + 1.25 * np.arange(9), 1.0),
                                  np.arange(1001.0, 1012.0))        # the last key is 1011
    np.testing.assert_array_equal(ft(np.arange(6.0) + 0.5, 1.0), [0.5, 1, 2, 3, 4, 5, 5.5])
    np.testing.assert_array_equal(ft(np.array([0.1, 1.2, 2.4, 3.9]), 1.0), [0.1, 1, 2, 3, 3.9])
    t = ft(np.array([0.0, 1.0, 9.0]), 1.0)
    np.testing.assert_allclose(t, np.arange(10.0))


def test_drawn_between_keys_denser_than_whole_time_codes():
    """The whole time codes a renderer draws between frames: none where the frames are
    whole time codes (or hold them all), those that are no frame where the keys are denser
    than whole time codes and off them (a retime by 0.8), none where a frame spans two
    time codes or more."""
    from usdlattice.usd.read import drawn_between, frame_times

    whole = np.arange(0.0, 20.0)
    assert drawn_between(frame_times(whole, 1.0), 1.0).size == 0
    retimed = frame_times(np.arange(16) * 1.25, 1.0)    # 24 fps keys in a 30 fps shot
    assert drawn_between(retimed, 1.0).size == 0
    dense = frame_times(np.arange(26) * 0.8, 1.0)       # kept as they are
    np.testing.assert_array_equal(dense, np.arange(26) * 0.8)
    got = drawn_between(dense, 1.0)
    expect = [t for t in range(0, 21) if np.min(np.abs(dense - t)) > 1e-4]
    np.testing.assert_array_equal(got, expect)
    assert 4.0 not in got and 3.0 in got                # 4.0 is a key (5 x 0.8)
    assert drawn_between(np.arange(10) * 0.8, 2.0).size == 0


def test_between_keys_note_only_where_deeper_than_the_keys():
    from usdlattice.qa.evaluate import between_keys_note

    deep = {"times": 214, "after": {"frames": 3, "max": 0.019, "sum": 0.04}}
    note = between_keys_note(deep, 0.0)
    assert "3 of the 214 whole time codes" in note and "1.9 cm" in note and "0.0 cm" in note
    assert between_keys_note(deep, 0.02) == ""           # no deeper than at the keys
    shallow = {"times": 214, "after": {"frames": 0, "max": 0.0033, "sum": 0.0033}}
    assert between_keys_note(shallow, 0.0) == ""         # under the depth that counts
