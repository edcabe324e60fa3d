"""Long and crowded shots made from a short one, for the cost benchmarks and tests.

Everything is written to a folder you name (a temporary one in the benchmarks and
tests); the source shot and its motion are sublayered by absolute path, never
copied or written.

- :func:`write_far_spheres`: the shot, plus ``n`` small still spheres that never come
  within ``min_dist`` of the body (the broad phase's case).
- :func:`write_extra_sphere`: the shot plus one more (moving) sphere.
- :func:`write_repeated`: the shot's clip (or a frame range of it) played ``reps``
  times in a row, the character's root carried forward by the clip's own horizontal
  travel each time, and the shot's spheres repeated with it (still spheres moved by
  the same offset, moving ones shifted in time too).

Usage::

    .venv/bin/python scripts/longtake.py far SHOT OUT.usda [--n 5000] [--min-dist 3]
    .venv/bin/python scripts/longtake.py repeat SHOT OUT.usda --reps 16 [--frames 0 102]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def _open(shot):
    import usdlattice  # noqa: F401 - registers the schema before any stage opens
    from pxr import Usd

    stage = Usd.Stage.Open(str(shot))
    if stage is None:
        raise SystemExit(f"cannot open {shot}")
    return stage


def _header(stage, start, end):
    from pxr import UsdGeom

    return dict(metersPerUnit=UsdGeom.GetStageMetersPerUnit(stage),
                upAxis=str(UsdGeom.GetStageUpAxis(stage)),
                tcps=stage.GetTimeCodesPerSecond(), fps=stage.GetFramesPerSecond(),
                start=float(start), end=float(end),
                defaultPrim=stage.GetRootLayer().defaultPrim)


def _new_stage(path, sublayer, hdr):
    from pxr import Sdf, Usd, UsdGeom

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    layer = Sdf.Layer.CreateNew(str(path))
    layer.subLayerPaths.append(str(Path(sublayer).resolve()))
    stage = Usd.Stage.Open(layer)
    UsdGeom.SetStageMetersPerUnit(stage, hdr["metersPerUnit"])
    UsdGeom.SetStageUpAxis(stage, hdr["upAxis"])
    stage.SetTimeCodesPerSecond(hdr["tcps"])
    stage.SetFramesPerSecond(hdr["fps"])
    stage.SetStartTimeCode(hdr["start"])
    stage.SetEndTimeCode(hdr["end"])
    if hdr["defaultPrim"]:
        layer.defaultPrim = hdr["defaultPrim"]
    return stage


def _spheres(stage):
    from pxr import UsdGeom

    return [p for p in stage.Traverse() if p.IsA(UsdGeom.Sphere)]


def _sdf_prim(layer, path, type_name):
    from pxr import Sdf

    spec = Sdf.CreatePrimInLayer(layer, path)
    spec.specifier = Sdf.SpecifierDef
    spec.typeName = type_name
    return spec


def _sdf_sphere(layer, path, radius, centre=None):
    """A Sphere spec with a radius and (when ``centre`` is given) a still translate."""
    from pxr import Sdf

    spec = _sdf_prim(layer, path, "Sphere")
    Sdf.AttributeSpec(spec, "radius", Sdf.ValueTypeNames.Double).default = float(radius)
    tr = Sdf.AttributeSpec(spec, "xformOp:translate", Sdf.ValueTypeNames.Double3)
    if centre is not None:
        tr.default = centre
    order = Sdf.AttributeSpec(spec, "xformOpOrder", Sdf.ValueTypeNames.TokenArray,
                              variability=Sdf.VariabilityUniform)
    order.default = ["xformOp:translate"]
    return spec, tr


def write_far_spheres(shot, out, n: int = 5000, min_dist: float = 3.0, radius: float = 0.05,
                      seed: int = 0) -> Path:
    """The shot plus ``n`` still spheres (radius ``radius`` m) on a ring in the ground
    plane, each at least ``min_dist`` m from every joint of every frame.

    Returns
    -------
    Path
        ``out``.
    """
    from pxr import Gf, Sdf, UsdGeom, UsdSkel

    src = _open(shot)
    mpu = UsdGeom.GetStageMetersPerUnit(src)
    up = 1 if UsdGeom.GetStageUpAxis(src) == UsdGeom.Tokens.y else 2
    start, end = src.GetStartTimeCode(), src.GetEndTimeCode()
    pts = []
    cache = UsdSkel.Cache()
    for prim in src.Traverse():
        if prim.IsA(UsdSkel.Skeleton):
            q = cache.GetSkelQuery(UsdSkel.Skeleton(prim))
            xf = UsdGeom.Xformable(prim)
            for t in np.arange(start, end + 1):
                W = np.array(q.ComputeJointWorldTransforms(UsdGeom.XformCache(t)), float)
                pts.append(W[:, 3, :3] * mpu)
            del xf
    P = np.concatenate(pts)
    lo, hi = P.min(0), P.max(0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * float(np.linalg.norm(hi - lo))
    rng = np.random.default_rng(seed)
    h = [a for a in range(3) if a != up]
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = half + min_dist + radius + rng.uniform(0, 2.0, n)
    C = np.tile(centre, (n, 1))
    C[:, h[0]] += rad * np.cos(ang)
    C[:, h[1]] += rad * np.sin(ang)
    C[:, up] = lo[up] + rng.uniform(0, hi[up] - lo[up], n)
    stage = _new_stage(out, shot, _header(src, start, end))
    layer = stage.GetRootLayer()
    with Sdf.ChangeBlock():
        _sdf_prim(layer, "/FarObstacles", "Scope")
        for i, c in enumerate(C / mpu):
            _sdf_sphere(layer, f"/FarObstacles/F{i}", radius / mpu, Gf.Vec3d(*map(float, c)))
    stage.GetRootLayer().Save()
    return Path(out)


def write_repeated(shot, out, reps: int, frames=None) -> Path:
    """The shot's clip played ``reps`` times in a row (see the module docstring).

    Parameters
    ----------
    shot : path
        A shot with one animated skeleton and sphere obstacles.
    out : path
    reps : int
    frames : (int, int), optional
        Half-open range of the clip's frames to repeat (default: all).

    Returns
    -------
    Path
        ``out``.
    """
    from pxr import Gf, Sdf, UsdGeom, UsdSkel, Vt

    src = _open(shot)
    up = 1 if UsdGeom.GetStageUpAxis(src) == UsdGeom.Tokens.y else 2
    anim = next(p for p in src.Traverse() if p.IsA(UsdSkel.Animation))
    A = UsdSkel.Animation(anim)
    t_all = A.GetTranslationsAttr().GetTimeSamples()
    t0, t1 = (0, len(t_all)) if frames is None else frames
    times = np.asarray(t_all[t0:t1], float)
    n = len(times)
    step = float(np.median(np.diff(times))) if n > 1 else 1.0
    tr = np.array([np.array(A.GetTranslationsAttr().Get(t), float) for t in times])
    rot = [A.GetRotationsAttr().Get(t) for t in times]
    sc = [A.GetScalesAttr().Get(t) for t in times]
    # the body's horizontal travel over the clip (skeleton space: the joint that travels
    # farthest, usually the hips), plus one frame's step; added to the root joint
    skel = next(p for p in src.Traverse() if p.IsA(UsdSkel.Skeleton))
    q = UsdSkel.Cache().GetSkelQuery(UsdSkel.Skeleton(skel))
    S0, S1, S2 = (np.array(q.ComputeJointSkelTransforms(float(t)), float)[:, 3, :3]
                  for t in (times[0], times[-2] if n > 1 else times[-1], times[-1]))
    h = [a for a in range(3) if a != up]
    far = int(np.argmax(np.linalg.norm((S2 - S0)[:, h], axis=1)))
    travel = np.zeros(3)
    travel[h] = (S2 - S0 + (S2 - S1))[far, h]
    period = n * step
    new_end = times[0] + reps * period - step
    stage = _new_stage(out, shot, _header(src, times[0], new_end))
    over = stage.OverridePrim(anim.GetPath())
    sa = UsdSkel.Animation(over)
    ta, ra, sca = sa.CreateTranslationsAttr(), sa.CreateRotationsAttr(), sa.CreateScalesAttr()
    spheres = _spheres(src)
    with Sdf.ChangeBlock():
        for k in range(reps):
            off = k * travel
            for i, t in enumerate(times):
                tk = float(t + k * period)
                x = tr[i].copy()
                x[0] += off
                ta.Set(Vt.Vec3fArray.FromNumpy(x.astype(np.float32)), tk)
                ra.Set(rot[i], tk)
                sca.Set(sc[i], tk)
    for s in spheres:
        # deactivate the originals: their copies below replace them
        stage.OverridePrim(s.GetPath()).SetActive(False)
    layer = stage.GetRootLayer()
    shift = travel_world(travel, src, anim)
    xc = UsdGeom.XformCache()
    with Sdf.ChangeBlock():
        _sdf_prim(layer, "/Repeated", "Scope")
        for j, s in enumerate(spheres):
            moving = UsdGeom.Xformable(s).TransformMightBeTimeVarying()
            cs = []
            for t in (times if moving else times[:1]):
                xc.SetTime(float(t))
                cs.append(np.array(xc.GetLocalToWorldTransform(s))[3, :3])
            r = float(UsdGeom.Sphere(s).GetRadiusAttr().Get())
            for k in range(reps):
                _, op = _sdf_sphere(layer, f"/Repeated/R{k}_{j}", r,
                                    None if moving else Gf.Vec3d(*map(float, cs[0] + k * shift)))
                if moving:
                    for t, c in zip(times, cs):
                        layer.SetTimeSample(op.path, float(t + k * period),
                                            Gf.Vec3d(*map(float, c + k * shift)))
    stage.GetRootLayer().Save()
    return Path(out)


def write_extra_sphere(shot, out, centres, times, radius: float) -> Path:
    """The shot plus one more sphere ``/Extra/S0`` (radius ``radius`` m) moving through
    ``centres`` (meters, stage axes) at time codes ``times`` (linear in between).

    Returns
    -------
    Path
        ``out``.
    """
    from pxr import Gf, Sdf, UsdGeom

    src = _open(shot)
    mpu = UsdGeom.GetStageMetersPerUnit(src)
    stage = _new_stage(out, shot, _header(src, src.GetStartTimeCode(), src.GetEndTimeCode()))
    layer = stage.GetRootLayer()
    _sdf_prim(layer, "/Extra", "Scope")
    _, op = _sdf_sphere(layer, "/Extra/S0", radius / mpu)
    for t, c in zip(times, np.asarray(centres, float) / mpu):
        layer.SetTimeSample(op.path, float(t), Gf.Vec3d(*map(float, c)))
    layer.Save()
    return Path(out)


def travel_world(travel, stage, anim_prim):
    """The root joint's local travel in world (stage) units: through the Skeleton's
    local-to-world transform (rotation and scale only)."""
    from pxr import UsdGeom, UsdSkel

    skel = next(p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton))
    M = np.array(UsdGeom.Xformable(skel).ComputeLocalToWorldTransform(0.0), float)
    del anim_prim
    return np.asarray(travel) @ M[:3, :3]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    f = sub.add_parser("far")
    f.add_argument("shot")
    f.add_argument("out")
    f.add_argument("--n", type=int, default=5000)
    f.add_argument("--min-dist", type=float, default=3.0)
    r = sub.add_parser("repeat")
    r.add_argument("shot")
    r.add_argument("out")
    r.add_argument("--reps", type=int, required=True)
    r.add_argument("--frames", type=int, nargs=2)
    a = p.parse_args(argv)
    if a.cmd == "far":
        write_far_spheres(a.shot, a.out, a.n, a.min_dist)
    else:
        write_repeated(a.shot, a.out, a.reps, a.frames)
    return 0


if __name__ == "__main__":
    sys.exit(main())
