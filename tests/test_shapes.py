"""Boxes, capsules and cylinders are obstacles when asked for (usd/cover.py, usd/scene.py).

A ``UsdGeom.Cube``, ``Capsule`` (and ``Capsule_1``) or ``Cylinder`` under ``--obstacles``,
or with ``usdlattice:enabled = true`` authored on it, is read as spheres whose union
holds it (elsewhere it is said in a warning and left out: floors and walls are boxes): every point inside the shape is inside a sphere, and the spheres
reach beyond it by no more than the cover says (and the warning prints). A walk into a
box then clears the box itself, measured here with the box's own distance field, not
with the spheres.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

import stagebuilder as sb
from helpers import run_cli
from usdlattice.usd import cover, read, scene

SAMPLES = sb.Path(__file__).resolve().parents[1] / "samples"


def _inside_union(p, C, R):
    return (np.linalg.norm(p[:, None] - C[None], axis=-1) <= R[None] + 1e-12).any(axis=1)


def _box_sdf(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0.0), axis=-1) + np.minimum(q.max(axis=-1), 0.0)


def _cyl_sdf(p, r, h, axis):
    across = [i for i in range(3) if i != axis]
    d = np.stack([np.linalg.norm(p[:, across], axis=1) - r, np.abs(p[:, axis]) - h], axis=1)
    return np.linalg.norm(np.maximum(d, 0.0), axis=1) + np.minimum(d.max(axis=1), 0.0)


def _cap_sdf(p, r, h, axis):
    q = np.zeros_like(p)      # the nearest point of the segment
    q[:, axis] = np.clip(p[:, axis], -h, h)
    return np.linalg.norm(p - q, axis=1) - r


def _surface(C, R, n=200, rng=None):
    """Points on every sphere's surface (to find how far the union reaches)."""
    rng = rng or np.random.default_rng(0)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return (C[:, None] + R[:, None, None] * u[None]).reshape(-1, 3)


@pytest.mark.parametrize("half", [(0.25, 0.25, 0.25), (1.0, 0.5, 0.05), (0.02, 0.3, 0.3)])
def test_a_box_cover_holds_the_box_and_reaches_little_beyond(half):
    half = np.array(half)
    C, R, beyond = cover.cover_box(half)
    rng = np.random.default_rng(1)
    p = rng.uniform(-half, half, (20000, 3))
    assert _inside_union(p, C, R).all()
    reach = float(_box_sdf(_surface(C, R), half).max())
    assert reach <= beyond + 1e-9
    # at most COVER_MAX_SPHERES spheres; the reach beyond, a fraction of the box's size
    assert len(R) <= 125
    assert beyond < 0.25 * float(np.linalg.norm(2 * half)), (beyond, half)


@pytest.mark.parametrize("r,h,axis", [(0.25, 0.25, 1), (0.1, 1.0, 2), (0.5, 0.05, 0)])
def test_a_cylinder_cover_holds_the_cylinder(r, h, axis):
    C, R, beyond = cover.cover_cylinder(r, h, axis)
    rng = np.random.default_rng(2)
    p = rng.uniform(-1, 1, (60000, 3)) * np.where(np.arange(3) == axis, h, r)
    p = p[_cyl_sdf(p, r, h, axis) <= 0]
    assert len(p) > 10000
    assert _inside_union(p, C, R).all()
    reach = float(_cyl_sdf(_surface(C, R), r, h, axis).max())
    assert reach <= beyond + 1e-9 and beyond < 0.5 * r + 0.2 * h, (reach, beyond)


@pytest.mark.parametrize("r,h,axis", [(0.15, 0.5, 1), (0.3, 0.0, 2), (0.05, 2.0, 0)])
def test_a_capsule_cover_holds_the_capsule_within_a_few_percent(r, h, axis):
    C, R, beyond = cover.cover_capsule(r, h, axis)
    rng = np.random.default_rng(3)
    p = rng.uniform(-1, 1, (60000, 3)) * np.where(np.arange(3) == axis, h + r, r)
    p = p[_cap_sdf(p, r, h, axis) <= 0]
    assert _inside_union(p, C, R).all()
    reach = float(_cap_sdf(_surface(C, R), r, h, axis).max())
    assert reach <= beyond + 1e-9 and beyond <= 0.035 * r, (reach, beyond)


def _enable(prim, on=True):
    from pxr import Sdf

    prim.CreateAttribute("usdlattice:enabled", Sdf.ValueTypeNames.Bool).Set(on)


def _stage_with(tmp_path, kind, size_m=0.5, ops=None, enabled=True):
    """The figure stage with, instead of its sphere, a ``kind`` of that sphere's size at
    its place (ops: extra xformOps after the translate), ``usdlattice:enabled = true``
    authored on it unless ``enabled`` is None."""
    from pxr import Gf, UsdGeom

    path, clip, sp, ap = sb.figure_stage(tmp_path / f"{kind}.usda", sphere=False)
    stage = read.open_stage(str(path))
    c = sb.hand_sphere_center(clip)
    if kind == "Cube":
        g = UsdGeom.Cube.Define(stage, "/Obstacles/Box")
        g.CreateSizeAttr(size_m)
    elif kind == "Capsule_1":
        g = UsdGeom.Capsule_1.Define(stage, "/Obstacles/Post")
        g.CreateRadiusTopAttr(0.5 * size_m)
        g.CreateRadiusBottomAttr(0.25 * size_m)
        g.CreateHeightAttr(size_m)
    else:
        g = getattr(UsdGeom, kind).Define(stage, f"/Obstacles/{kind}")
        g.CreateRadiusAttr(0.5 * size_m)
        g.CreateHeightAttr(size_m)
    x = UsdGeom.Xformable(g)
    x.AddTranslateOp().Set(Gf.Vec3d(*c))
    for op, v in (ops or []):
        getattr(x, op)().Set(v)
    if enabled is not None:
        _enable(g.GetPrim(), enabled)
    stage.GetRootLayer().Save()
    return path, clip


@pytest.mark.parametrize("kind", ["Cube", "Capsule", "Capsule_1", "Cylinder"])
def test_shapes_on_the_stage_are_read_as_covering_spheres(tmp_path, kind):
    """Each shape becomes its cover's spheres, named by its path, placed by its transform
    (rotated and scaled unevenly here: the cover follows the scale, so no sphere is an
    ellipsoid), and one warning says how many and how far beyond the shapes they reach."""
    from pxr import Gf, UsdGeom

    path, clip = _stage_with(tmp_path, kind, ops=[("AddRotateYOp", 30.0),
                                                  ("AddScaleOp", Gf.Vec3f(1.5, 1.0, 0.6))])
    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    said = []
    ss = scene.read_sphere_set(st, info, clip.times, None, said.append)
    ob = ss.take(np.arange(ss.n_spheres))
    assert ss.n_spheres > 1 and len(set(ob.names)) == 1 and ob.names[0].startswith("/Obstacles/")
    cov = [w for w in said if "covering spheres" in w]
    assert len(cov) == 1 and not any("ellipsoid" in w for w in said), said
    # every point of the shape (its own frame, through its world transform) is covered
    prim = st.GetPrimAtPath(ob.names[0])
    M = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(0.0)).reshape(4, 4)
    rng = np.random.default_rng(4)
    if kind == "Cube":
        q = rng.uniform(-0.25, 0.25, (20000, 3))
    else:
        a = 2  # the schema's axis (Z)
        lim = np.array([0.25, 0.25, 0.25 + (0.25 if kind.startswith("Capsule") else 0.0)])
        q = rng.uniform(-lim, lim, (40000, 3))
        sdf = _cap_sdf(q, 0.25, 0.25, a) if kind.startswith("Capsule") else \
            _cyl_sdf(q, 0.25, 0.25, a)
        q = q[sdf <= 0]
    w = (np.c_[q, np.ones(len(q))] @ M)[:, :3] * info.meters_per_unit
    assert _inside_union(w, ob.centers[0], ob.radii[0]).all()


def test_a_bad_shape_size_is_a_one_line_error(tmp_path, capsys):
    path, _ = _stage_with(tmp_path, "Cube", size_m=-0.5)
    src = path.read_bytes()
    out = tmp_path / "out"
    r = run_cli(capsys, ["apply", str(path), "--out", str(out), "--quiet"])
    assert r.code == 1 and "Traceback" not in r.err
    lines = [ln for ln in r.err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "/Obstacles/Box" in lines[0] and "size" in lines[0], r.err
    assert path.read_bytes() == src and not out.exists()


def _bone_points(P, parents, n=12):
    t = np.linspace(0.0, 1.0, n)
    segs = [(j, p) for j, p in enumerate(parents) if p >= 0]
    a = P[:, [p for _, p in segs]]
    b = P[:, [j for j, _ in segs]]
    return a[:, :, None] + (b - a)[:, :, None] * t[None, None, :, None]


def test_a_walk_into_a_box_clears_the_box_itself(tmp_path, capsys):
    """The bundled walk sample with a 50 cm box where its ball was: the capsule body goes
    over 3 cm into the box (its own distance field); after ``apply``, at most 1 cm. The
    report's penetration (the spheres') is cleared too and is never below the box's."""
    from pxr import Sdf, Usd, UsdGeom, UsdSkel

    src = SAMPLES / "walk_still_sphere.usda"
    stage = Usd.Stage.Open(str(src))
    ball = [p for p in stage.Traverse() if p.IsA(UsdGeom.Sphere)][0]
    r = float(ball.GetAttribute("radius").Get())
    c = np.array(ball.GetAttribute("xformOp:translate").Get(), float)
    shot = tmp_path / "walk_box.usda"
    layer = Sdf.Layer.CreateNew(str(shot))
    layer.TransferContent(stage.GetRootLayer())
    st = Usd.Stage.Open(layer)
    st.GetPrimAtPath(ball.GetPath()).SetActive(False)
    box = UsdGeom.Cube.Define(st, ball.GetPath().GetParentPath().AppendChild("Box"))
    box.CreateSizeAttr(2 * r)
    UsdGeom.Xformable(box).AddTranslateOp().Set(tuple(c))
    layer.Save()
    # not asked for, the box is no obstacle: the motion is left as it is, and said
    res = run_cli(capsys, ["apply", str(shot), "--out", str(tmp_path / "unasked"), "--quiet"])
    assert res.code == 0 and "no obstacle touches the body" in res.err, res.err
    assert "are not obstacles" in res.err and "usdlattice:enabled = true" in res.err, res.err
    _enable(st.GetPrimAtPath(box.GetPath()))
    layer.Save()
    out, rep = tmp_path / "out", tmp_path / "r.json"
    res = run_cli(capsys, ["apply", str(shot), "--out", str(out), "--report", str(rep),
                           "--quiet", "--body", "capsules"])
    assert res.code == 0, res.err
    sk = json.loads(rep.read_text())["skeletons"][0]
    mpu = float(UsdGeom.GetStageMetersPerUnit(st))
    body_r = sk["settings"]["body_radius_m"]
    half = np.full(3, r * mpu)

    def box_depth(stage_path):
        P, _ = sb.usd_positions_m(stage_path, sk["skeleton"])
        s = Usd.Stage.Open(str(stage_path))
        topo = UsdSkel.Topology(UsdSkel.Skeleton(s.GetPrimAtPath(sk["skeleton"]))
                                .GetJointsAttr().Get())
        parents = np.array(topo.GetParentIndices())
        pts = _bone_points(P, parents) - c * mpu
        return float(np.max(body_r - _box_sdf(pts.reshape(-1, 3), half)))

    before = box_depth(shot)
    after = box_depth(out / "walk_box.deformed.usda")
    assert before > 0.03, before
    assert after <= 0.01, after
    pen = sk["penetration_m"]
    assert pen["after"]["max"] <= 0.01 and pen["before"]["max"] >= before - 1e-6


def test_a_moving_box_s_spheres_move_with_it_and_a_disabled_one_is_none(tmp_path):
    """A box translated over the clip: every covering sphere moves by its translation;
    with ``usdlattice:enabled = false`` it is no obstacle at all."""
    from pxr import Gf, Sdf, UsdGeom

    path, clip, sp, ap = sb.figure_stage(tmp_path / "moving.usda", sphere=False)
    stage = read.open_stage(str(path))
    box = UsdGeom.Cube.Define(stage, "/Obstacles/Box")
    box.CreateSizeAttr(0.4)
    _enable(box.GetPrim())
    op = UsdGeom.Xformable(box).AddTranslateOp()
    t0, t1 = float(clip.times[0]), float(clip.times[-1])
    op.Set(Gf.Vec3d(0, 1, 0), t0)
    op.Set(Gf.Vec3d(2, 1, 0), t1)
    stage.GetRootLayer().Save()
    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    ss = scene.read_sphere_set(st, info, np.array([t0, t1]), None)
    ob = ss.take(np.arange(ss.n_spheres))
    assert ss.n_spheres > 1 and not ss.still.any()
    d = ob.centers[1] - ob.centers[0]
    np.testing.assert_allclose(d, np.broadcast_to([2.0 * info.meters_per_unit, 0, 0], d.shape),
                               atol=1e-9)
    np.testing.assert_allclose(ob.radii[1], ob.radii[0])
    st.GetPrimAtPath("/Obstacles/Box").CreateAttribute(
        "usdlattice:enabled", Sdf.ValueTypeNames.Bool).Set(False)
    assert scene.read_sphere_set(st, info, np.array([t0, t1]), None).n_spheres == 0


def test_a_box_under_a_sheared_parent_is_still_covered(tmp_path):
    """Scaled unevenly above a rotation (a sheared box in the world), the cover's spheres
    are ellipsoids: each is read as its bounding sphere (one warning), and the box is
    still covered."""
    from pxr import Gf, UsdGeom

    path, clip, sp, ap = sb.figure_stage(tmp_path / "sheared.usda", sphere=False)
    stage = read.open_stage(str(path))
    par = UsdGeom.Xform.Define(stage, "/Obstacles/Group")
    UsdGeom.Xformable(par).AddScaleOp().Set(Gf.Vec3f(2.0, 1.0, 0.5))
    box = UsdGeom.Cube.Define(stage, "/Obstacles/Group/Box")
    box.CreateSizeAttr(0.4)
    UsdGeom.Xformable(box).AddRotateZOp().Set(35.0)
    stage.GetRootLayer().Save()
    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    said = []
    ss = scene.read_sphere_set(st, info, clip.times[:1], ["/Obstacles"], said.append)
    ob = ss.take(np.arange(ss.n_spheres))
    assert sum("ellipsoid" in w for w in said) == 1, said
    M = np.array(UsdGeom.Xformable(st.GetPrimAtPath("/Obstacles/Group/Box"))
                 .ComputeLocalToWorldTransform(float(clip.times[0]))).reshape(4, 4)
    q = np.random.default_rng(5).uniform(-0.2, 0.2, (20000, 3))
    w = (np.c_[q, np.ones(len(q))] @ M)[:, :3] * info.meters_per_unit
    assert _inside_union(w, ob.centers[0], ob.radii[0]).all()


def test_a_box_s_spheres_are_one_obstacle_on_the_contact_sheet():
    """The QA pictures show a box as one obstacle: its spheres share one group (by prim
    path, in order of first appearance), and their near-the-body runs on the penetration
    plot are merged into one per obstacle."""
    from usdlattice.qa.plot import _by_obstacle
    from usdlattice.types import QAData

    g = QAData.groups_of(["/S", "/Box", "/Box", "/Post", "/Box"])
    assert g.tolist() == [0, 1, 1, 2, 1]
    runs = [[(0, 3)], [(10, 12)], [(12, 20), (30, 31)], [], [(5, 9)]]
    assert _by_obstacle(runs, g) == [[(0, 3)], [(5, 20), (30, 31)], []]
    # one sphere per obstacle: as before
    assert _by_obstacle(runs, np.arange(5)) is runs


@pytest.mark.parametrize("how", ["unasked", "disabled", "roots", "enabled"])
def test_a_box_is_an_obstacle_only_when_asked_for(tmp_path, how):
    """A floor or a wall is often a box: a Cube is an obstacle under --obstacles or with
    usdlattice:enabled = true; otherwise, one warning says how to make it one (none where
    usdlattice:enabled = false is authored)."""
    path, clip = _stage_with(tmp_path, "Cube", enabled={"unasked": None, "disabled": False,
                                                       "roots": None, "enabled": True}[how])
    st = read.open_stage(str(path))
    info = read.stage_info(st, str(path))
    said = []
    roots = ["/Obstacles"] if how == "roots" else None
    ss = scene.read_sphere_set(st, info, clip.times, roots, said.append)
    assert (ss.n_spheres > 1) == (how in ("roots", "enabled"))
    told = [w for w in said if "are not obstacles" in w]
    assert len(told) == (1 if how == "unasked" else 0), said
