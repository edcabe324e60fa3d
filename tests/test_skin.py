"""The skin as the body: reading bound meshes through UsdSkel, NumPy skinning checked
against UsdSkel's own ComputeSkinnedPoints and Pixar's baked lbs result."""
from __future__ import annotations

import numpy as np
import pytest

from helpers import SHARED, SHOTS, requires_shared

USDSKEL = SHARED / "usdskel"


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


@requires_shared()
def test_fitted_capsules_hold_the_skin():
    from usdlattice.solve.body import rigid_bones, segment_distance
    from usdlattice.solve.skin import fit_skin, skin_points

    _, _, _, sd, sk = _read(SHOTS / "cesiumman_arm_sphere.usda")
    m = sd.motion
    bones, _ = rigid_bones(m.positions, m.parents)
    body = fit_skin(sk, m.world, bones)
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
