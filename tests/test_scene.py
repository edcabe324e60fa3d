"""usdlattice.usd.scene.read_sphere_set reads what the straightforward per-frame reading
read (issue 16: many spheres made cheap).

The reference below is the reader as it was before: every sphere's radius, world
transform (``ComputeLocalToWorldTransform``) and visibility at every time when anything
about it might vary, once otherwise. The fast reader must give the same names,
centres and radii (to 1e-9 relative), the same warnings and the same first error, on
random hierarchies with animated parents, radii, scales and visibility.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import stagebuilder as sb
from helpers import SHOTS, requires_shared
from usdlattice.errors import ObstacleError
from usdlattice.solve.broadphase import SphereSet
from usdlattice.usd import read, scene


def _reference_read(stage, info, times, roots=None, warn=None, skip_prims=()):
    """The per-frame reader before issue 16's speed-up (kept verbatim in spirit)."""
    from pxr import Sdf, Usd, UsdGeom

    from usdlattice.usd.read import _FAR, _predicate, _squash, _tf_detail
    from usdlattice.usd.settings import obstacle_settings

    warn = warn or (lambda msg: None)
    mpu = info.meters_per_unit
    if roots:
        for r in roots:
            p = stage.GetPrimAtPath(r) if Sdf.Path.IsValidPathString(r) else None
            if not p or not p.IsValid():
                raise ObstacleError(f"--obstacles {r}: no such prim on the stage")
    spheres = []
    skin_caches = {}
    for prim in stage.Traverse(_predicate()):
        if not prim.IsA(UsdGeom.Sphere):
            continue
        path = str(prim.GetPath())
        if roots and not any(path == r or path.startswith(r.rstrip("/") + "/") for r in roots):
            continue
        if any(path == s or path.startswith(s + "/") for s in skip_prims):
            continue
        if scene._is_skinned(prim, skin_caches):
            warn(f"{path}: skinned by a skeleton (part of a character), not an obstacle")
            continue
        enabled, padding = obstacle_settings(prim)
        if not enabled:
            continue
        spheres.append((prim, padding))
    F, S = len(times), len(spheres)
    still = np.ones(S, bool)
    still_c, still_r = np.zeros((S, 3)), np.zeros(S)
    moving = []
    vary_memo, vis_memo = {}, {}
    for s, (prim, padding) in enumerate(spheres):
        path = str(prim.GetPath())
        rattr = UsdGeom.Sphere(prim).GetRadiusAttr()
        varying = rattr.ValueMightBeTimeVarying() or scene._xform_might_vary(prim, vary_memo) \
            or scene._vis_might_vary(prim, vis_memo)
        sample_times = times if varying else times[:1]
        centers = np.zeros((len(sample_times), 3))
        radii = np.zeros(len(sample_times))
        warned = False
        for f, t in enumerate(sample_times):
            tc = Usd.TimeCode(t)
            r = rattr.Get(tc)
            try:
                r = 1.0 if r is None else float(r)
            except (TypeError, ValueError):
                raise ObstacleError(f"{path}: sphere radius {r!r} at time {t:g} is not a number; "
                                    "fix the radius or leave the sphere out with --obstacles") \
                    from None
            if not math.isfinite(r) or r < 0:   # (radius 0: not there at that time)
                raise ObstacleError(f"{path}: sphere radius {r:g} at time {t:g} must be zero "
                                    "(not there) or a positive finite number; fix the radius or "
                                    "leave the sphere out with --obstacles")
            try:
                M = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(tc), float)
            except Exception as exc:  # noqa: BLE001
                raise ObstacleError(f"{path}: USD cannot compute the sphere's transform at time "
                                    f"{t:g} ({_squash(_tf_detail(exc))}); fix its xformOps or "
                                    "leave the sphere out with --obstacles") from None
            if not np.isfinite(M).all():
                raise ObstacleError(f"{path}: non-finite (NaN or inf) transform at time {t:g}; fix "
                                    "its xformOps or leave the sphere out with --obstacles")
            smin, smax = scene._scale_range(M[:3, :3])
            if smin <= 1e-12 * max(smax, 1e-300):
                raise ObstacleError(f"{path}: degenerate (zero) scale at time {t:g}; fix its "
                                    "xformOps or leave the sphere out with --obstacles")
            if (smax - smin) > 1e-6 * smax and not warned:
                warn(f"{path}: non-uniform scale makes an ellipsoid; using its bounding sphere")
                warned = True
            visible = UsdGeom.Imageable(prim).ComputeVisibility(tc) != UsdGeom.Tokens.invisible
            c = M[3, :3] * mpu
            rad = (r * smax * mpu + padding) if visible and r > 0 else 0.0
            centers[f], radii[f] = c, rad
            cmax = max(abs(v) for v in c.tolist())
            if not (math.isfinite(cmax) and math.isfinite(rad)) or cmax > _FAR or rad > _FAR:
                raise ObstacleError(f"{path}: the sphere at time {t:g} is {radii[f]:.3g} m "
                                    f"wide at {np.abs(centers[f]).max():.3g} m from the "
                                    f"origin (metersPerUnit {mpu:g}); check metersPerUnit, the "
                                    "radius and the xformOps")
        if varying:
            still[s] = False
            moving.append((centers, radii))
        else:
            still_c[s], still_r[s] = centers[0], radii[0]
    mi = np.flatnonzero(~still)
    mc = np.stack([c for c, _ in moving], axis=1) if moving else np.zeros((F, 0, 3))
    mr = np.stack([r for _, r in moving], axis=1) if moving else np.zeros((F, 0))
    return SphereSet(names=[str(p.GetPath()) for p, _ in spheres], n_frames=F, still=still,
                     still_centers=still_c, still_radii=still_r, moving_index=mi,
                     moving_centers=mc, moving_radii=mr)


def _both(stage, info, times, **kw):
    """(result or error text, warnings) of the reference and of the fast reader."""
    out = []
    for fn in (_reference_read, scene.read_sphere_set):
        warns = []
        try:
            res = fn(stage, info, times, warn=warns.append, **kw)
        except ObstacleError as exc:
            res = str(exc)
        out.append((res, warns))
    return out


def _assert_same(stage, info, times, **kw):
    (ref, wr), (new, wn) = _both(stage, info, times, **kw)
    assert wn == wr
    if isinstance(ref, str) or isinstance(new, str):
        assert new == ref
        return
    assert new.names == ref.names
    np.testing.assert_array_equal(new.still, ref.still)
    np.testing.assert_array_equal(new.moving_index, ref.moving_index)
    a, b = ref.take(np.arange(ref.n_spheres)), new.take(np.arange(new.n_spheres))
    scale = max(1.0, float(np.abs(a.centers).max(initial=0.0)))
    np.testing.assert_allclose(b.centers, a.centers, rtol=1e-9, atol=1e-9 * scale)
    np.testing.assert_allclose(b.radii, a.radii, rtol=1e-9, atol=1e-12)
    return new


def _anim(rng, base, n_keys, scale):
    """A constant or a ``{time: value}`` around ``base``."""
    if rng.random() < 0.5:
        return tuple(base) if np.ndim(base) else float(base)
    keys = np.sort(rng.choice(np.arange(5.0), size=n_keys, replace=False))
    return {float(k): (tuple(np.asarray(base) + rng.normal(0, scale, np.shape(base)))
                       if np.ndim(base) else float(base + abs(rng.normal(0, scale))))
            for k in keys}


def _random_stage(tmp_path, seed, n=40):
    from pxr import Sdf

    rng = np.random.default_rng(seed)
    clip = sb.figure(times=np.arange(5.0))
    stage = sb.new_stage(tmp_path / f"r{seed}.usda", units=0.01)
    sb.character(stage, sb.convert_clip(clip, units=0.01))
    groups = ["/Obstacles"]
    sb.add_xform(stage, "/Obstacles", [("translate", _anim(rng, (0.0, 0.0, 0.0), 2, 50.0))])
    for g in range(4):
        parent = groups[int(rng.integers(len(groups)))]
        path = f"{parent}/G{g}"
        ops = [("translate", _anim(rng, tuple(rng.uniform(-200, 200, 3)), 2, 30.0)),
               ("rotateY", _anim(rng, float(rng.uniform(0, 90)), 2, 20.0))]
        if rng.random() < 0.3:
            ops.append(("scale", _anim(rng, (1.0, 1.0 + 0.5 * rng.random(), 1.0), 2, 0.1)))
        if rng.random() < 0.2:
            stage.DefinePrim(path)  # a typeless group: not xformable, not imageable
        else:
            sb.add_xform(stage, path, ops)
            if rng.random() < 0.3:
                vis = {0.0: "inherited", 2.0: "invisible", 3.0: "inherited"} \
                    if rng.random() < 0.5 else "invisible"
                sb._set(stage.GetPrimAtPath(path).GetAttribute("visibility") or
                        _vis_attr(stage, path), vis, str)
        groups.append(path)
    for i in range(n):
        parent = groups[int(rng.integers(len(groups)))]
        ops = [("translate", _anim(rng, tuple(rng.uniform(-300, 300, 3)), 3, 40.0))]
        if rng.random() < 0.2:
            ops.append(("scale", _anim(rng, tuple(rng.uniform(0.5, 2.0, 3)), 2, 0.1)))
        elif rng.random() < 0.2:
            ops.append(("scale", (2.0, 2.0, 2.0)))
        vis = None
        if rng.random() < 0.15:
            vis = {0.0: "inherited", 1.0: "invisible", 4.0: "inherited"} \
                if rng.random() < 0.5 else "invisible"
        p = sb.add_sphere(stage, f"{parent}/S{i}", radius=_anim(rng, rng.uniform(3, 30), 2, 5.0),
                          ops=ops, visibility=vis)
        if rng.random() < 0.1:
            p.CreateAttribute("usdlattice:padding", Sdf.ValueTypeNames.Double).Set(
                float(rng.uniform(0, 0.1)))
        if rng.random() < 0.05:
            p.CreateAttribute("usdlattice:enabled", Sdf.ValueTypeNames.Bool).Set(False)
        if rng.random() < 0.05:
            p.GetAttribute("radius").Clear()  # the schema's radius 1
    path = sb.save(stage)
    st = read.open_stage(str(path))
    return st, read.stage_info(st, str(path)), clip.times


def _vis_attr(stage, path):
    from pxr import UsdGeom

    return UsdGeom.Imageable(stage.GetPrimAtPath(path)).CreateVisibilityAttr()


@pytest.mark.parametrize("seed", range(12))
def test_random_hierarchies_match_the_per_frame_reader(tmp_path, seed):
    st, info, times = _random_stage(tmp_path, seed)
    res = _assert_same(st, info, times)
    assert res is not None and res.n_spheres > 20
    _assert_same(st, info, times[2:4])
    _assert_same(st, info, times, roots=["/Obstacles/G0"])
    _assert_same(st, info, times, roots=["/Obstacles/G1", "/Obstacles/S3"],
                 skip_prims=["/Obstacles/G2"])


def test_the_random_stages_animate_what_they_should(tmp_path):
    """The random stages above do exercise every path: still and moving spheres, each of
    the three reasons to vary, invisible and non-uniform ones."""
    kinds = set()
    for seed in range(12):
        st, info, times = _random_stage(tmp_path, seed)
        sset = scene.read_sphere_set(st, info, times, warn=lambda m: kinds.add("nonuniform"))
        o = sset.take(np.arange(sset.n_spheres))
        kinds |= {"still"} if sset.still.any() else set()
        kinds |= {"moving"} if (~sset.still).any() else set()
        kinds |= {"invisible"} if (o.radii == 0).any() else set()
        kinds |= {"blinks"} if ((o.radii == 0).any(0) & (o.radii > 0).any(0)).any() else set()
    assert kinds == {"still", "moving", "invisible", "blinks", "nonuniform"}


@pytest.mark.parametrize("case", ["neg_radius", "late_neg_radius", "op_order",
                                  "zero_scale", "nan", "far", "order"])
def test_errors_match_the_per_frame_reader(tmp_path, case):
    from pxr import Vt

    def build(stage):
        sb.add_sphere(stage, "/Obstacles/A", center=(0, 0, 50), radius=10,
                      ops=[("translate", (0, 0, 50)), ("scale", (1, 2, 1))])  # warns first
        sb.add_sphere(stage, "/Obstacles/B", center={0: (0, 0, 0), 4: (0, 0, 100)}, radius=10)
        sb.add_sphere(stage, "/Obstacles/C", center=(10, 0, 0), radius=10)
        sb.add_sphere(stage, "/Obstacles/D", center=(20, 0, 0), radius=10,
                      ops=[("translate", (20, 0, 0)), ("scale", {0: (1, 1, 1), 4: (1, 3, 1)})])
        b, c = stage.GetPrimAtPath("/Obstacles/B"), stage.GetPrimAtPath("/Obstacles/C")
        if case == "neg_radius":
            c.GetAttribute("radius").Set(-1.0)
        elif case == "late_neg_radius":
            b.GetAttribute("radius").Set(10.0, 0.0)
            b.GetAttribute("radius").Set(-1.0, 3.0)
        elif case == "op_order":
            c.GetAttribute("xformOpOrder").Set(Vt.TokenArray(["Character"]))
        elif case == "zero_scale":
            sb.apply_ops(b, [("scale", {0: (1, 1, 1), 3: (0, 0, 0)})])
        elif case == "nan":
            c.GetAttribute("xformOp:translate").Set((float("nan"), 0, 0))
        elif case == "far":
            b.GetAttribute("xformOp:translate").Set((0, 0, 1e12), 2.0)
        elif case == "order":  # D fails at time 4, C (read earlier) at time 0: C's error
            c.GetAttribute("radius").Set(-0.5)
            stage.GetPrimAtPath("/Obstacles/D").GetAttribute("radius").Set(-2.0, 4.0)

    clip = sb.figure(times=np.arange(5.0))
    stage = sb.new_stage(tmp_path / "e.usda", units=0.01)
    sb.character(stage, sb.convert_clip(clip, units=0.01))
    build(stage)
    path = sb.save(stage)
    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    (ref, wr), (new, wn) = _both(st, info, clip.times)
    assert isinstance(ref, str), ref
    assert (new, wn) == (ref, wr)


def test_instances_and_references_match_the_per_frame_reader(tmp_path):
    clip = sb.figure(times=np.arange(5.0))
    lib = sb.new_stage(tmp_path / "lib.usda", units=0.01)
    sb.add_xform(lib, "/Prop", [("translate", (0, 10, 0))])
    sb.add_xform(lib, "/Prop/Arm", [("translate", {0: (0, 0, 0), 4: (0, 40, 0)})])
    sb.add_sphere(lib, "/Prop/Arm/Ball", center=(10, 0, 0), radius=5)
    sb.add_sphere(lib, "/Prop/Still", center=(-10, 0, 0), radius=5)
    sb.save(lib, "/Prop")
    stage = sb.new_stage(tmp_path / "i.usda", units=0.01)
    sb.character(stage, sb.convert_clip(clip, units=0.01))
    for k in range(3):
        sb.add_xform(stage, f"/Props{k}", [("translate", (100 * k, 0, 0))])
        p = stage.DefinePrim(f"/Props{k}/Ball")
        p.GetReferences().AddReference("./lib.usda")
        p.SetInstanceable(k > 0)
    path = sb.save(stage)
    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    res = _assert_same(st, info, clip.times)
    assert res.n_spheres == 6 and res.still.sum() == 3


@requires_shared()
def test_shared_shots_match_the_per_frame_reader():
    for name in ("kick_two_spheres", "punch_moving_sphere", "walk_still_sphere"):
        path = SHOTS / f"{name}.usda"
        st = read.open_stage(str(path))
        info = read.stage_info(st, str(path))
        (sk, an), = read.select_skeletons(st, str(path))
        times = read.read_skeleton(st, info, sk, an).motion.times
        _assert_same(st, info, times)


def _shapes_stage(tmp_path, enabled_false=False):
    """A figure with its hand sphere, and beside it a cone, a cube, a capsule and a mesh
    under /Obstacles (the cone disabled with ``enabled_false``). The cube and the capsule
    are obstacles (tests/test_shapes.py), the cone and the mesh are not."""
    from pxr import Sdf, UsdGeom

    path, clip, sp, ap = sb.figure_stage(tmp_path / "shapes.usda")
    stage = read.open_stage(str(path))
    cone = UsdGeom.Cone.Define(stage, "/Obstacles/Cone")
    if enabled_false:
        cone.GetPrim().CreateAttribute("usdlattice:enabled",
                                       Sdf.ValueTypeNames.Bool).Set(False)
    UsdGeom.Cube.Define(stage, "/Obstacles/Box").CreateSizeAttr(0.3)
    UsdGeom.Xformable(stage.GetPrimAtPath("/Obstacles/Box")).AddTranslateOp().Set((5, 0, 0))
    UsdGeom.Capsule.Define(stage, "/Obstacles/Post")
    UsdGeom.Xformable(stage.GetPrimAtPath("/Obstacles/Post")).AddTranslateOp().Set((-5, 0, 0))
    mesh = UsdGeom.Mesh.Define(stage, "/Obstacles/Wall")
    mesh.CreatePointsAttr([(0, 0, 0), (1, 0, 0), (0, 1, 0)])
    mesh.CreateFaceVertexCountsAttr([3])
    mesh.CreateFaceVertexIndicesAttr([0, 1, 2])
    stage.GetRootLayer().Save()
    return path, clip


@pytest.mark.parametrize("roots", [None, ["/Obstacles"]])
def test_shapes_that_are_not_spheres_are_said_once(tmp_path, roots):
    """A cone a TD placed as an obstacle is no obstacle (spheres are, and boxes, capsules
    and cylinders when asked for: under --obstacles, or with usdlattice:enabled = true):
    one warning names how many and the first, and how to make a box one, so the body
    passing through it is no surprise; a mesh is named only inside --obstacles (a stage has
    meshes that are not meant as obstacles). The sphere beside them is read as before;
    under --obstacles the cube's and the capsule's covering spheres after it."""
    path, clip = _shapes_stage(tmp_path)
    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    said = []
    res = scene.read_sphere_set(st, info, clip.times, roots, said.append)
    assert res.names[0] == "/Obstacles/S0"
    want_names = {"/Obstacles/S0", "/Obstacles/Box", "/Obstacles/Post"} if roots else \
        {"/Obstacles/S0"}
    assert set(res.names) == want_names
    shapes = [w for w in said if "are not obstacles" in w]
    assert len(shapes) == 1, said
    want = "2 Cone/Mesh" if roots else "3 Capsule/Cone/Cube"
    first = "/Obstacles/Cone, a Cone"
    assert shapes[0].startswith(want) and first in shapes[0], shapes[0]
    assert ("usdlattice:enabled = true" in shapes[0]) == (not roots), shapes[0]


def test_a_disabled_shape_is_not_said(tmp_path):
    path, clip = _shapes_stage(tmp_path, enabled_false=True)
    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    said = []
    scene.read_sphere_set(st, info, clip.times, None, said.append)
    assert [w for w in said if "are not obstacles" in w] == \
        [w for w in said if w.startswith("2 Capsule/Cube prim(s)")], said
    assert len(said) == 1


def test_the_report_holds_every_warning(tmp_path, capsys):
    """The --report JSON's ``warnings`` are the lines the run printed as warnings."""
    import json

    from helpers import run_cli

    path, _ = _shapes_stage(tmp_path)
    rep = tmp_path / "r.json"
    r = run_cli(capsys, ["apply", str(path), "--out", str(tmp_path / "out"), "--report",
                         str(rep), "--quiet"])
    assert r.code == 0
    printed = [ln[len("usdlattice: warning: "):] for ln in r.err.splitlines()
               if ln.startswith("usdlattice: warning: ")]
    warnings = json.loads(rep.read_text())["warnings"]
    assert warnings == printed and any("are not obstacles" in w for w in warnings), (warnings, r.err)


def _held_ball_stage(path, enabled=True):
    """The stick figure (``helpers.stick_figure``, 24 frames) holding a 10 cm ball rigidly
    bound to its hand (constant joint influence, the hand's bind transform as the
    ball's geomBindTransform), ``usdlattice:enabled`` authored when ``enabled``."""
    from helpers import stick_figure, world_positions, write_stage
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

    ch = stick_figure(times=np.arange(24.0))
    write_stage(path, ch)
    st = Usd.Stage.Open(str(path))
    ball = UsdGeom.Sphere.Define(st, "/Character/Ball")
    ball.CreateRadiusAttr(0.1)
    b = UsdSkel.BindingAPI.Apply(ball.GetPrim())
    b.CreateSkeletonRel().SetTargets([Sdf.Path("/Character/Skel")])
    b.CreateJointIndicesPrimvar(True, 1).Set(Vt.IntArray([4]))
    b.CreateJointWeightsPrimvar(True, 1).Set(Vt.FloatArray([1.0]))
    bind = UsdSkel.Skeleton(st.GetPrimAtPath("/Character/Skel")).GetBindTransformsAttr().Get()
    b.CreateGeomBindTransformAttr(Gf.Matrix4d(bind[4]))
    if enabled:
        ball.GetPrim().CreateAttribute("usdlattice:enabled", Sdf.ValueTypeNames.Bool).Set(True)
    st.GetRootLayer().Save()
    return world_positions(ch)[:, 4]


@pytest.mark.parametrize("enabled", [True, False])
def test_a_prop_held_by_another_character_moves_with_its_hand(tmp_path, enabled):
    """A ball rigidly skinned to a hand: for a character that is not the one holding it,
    and asked for (``usdlattice:enabled``), it is an obstacle that moves as UsdSkel skins
    it, with the hand; for the character holding it, or not asked for, it is part of that
    character and not an obstacle (said in one warning). A prop another character held was
    never an obstacle, even asked for by name."""
    path = tmp_path / "held.usda"
    hand = _held_ball_stage(path, enabled)
    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    times = np.arange(24.0)
    said = []
    other = scene.read_sphere_set(st, info, times, warn=said.append, own=["/Other/Skel"])
    own = scene.read_sphere_set(st, info, times, own=["/Character/Skel"])
    assert own.n_spheres == 0
    if not enabled:
        assert other.n_spheres == 0 and len(said) == 1 and "usdlattice:enabled" in said[0]
        return
    assert other.names == ["/Character/Ball"] and not other.still[0]
    c = other.moving_centers[:, 0]
    assert np.abs(c - hand).max() < 1e-6, np.abs(c - hand).max()   # meters (mpu 1)
    assert np.ptp(c, axis=0).max() > 0.1                            # and it does move
    np.testing.assert_allclose(other.moving_radii[:, 0], 0.1, rtol=1e-6)
