"""Read the meshes bound to a Skeleton (UsdSkel skinning) as NumPy arrays.

Each bound point-based prim's rest points, joint influences (in the Skeleton's own
joint order, whatever ``skel:joints`` the binding authors), ``geomBindTransform`` and
skinning method are read through ``UsdSkel.Cache`` / ``UsdSkel.SkinningQuery``, so the
skin is the one usdview or a renderer draws. Blend shapes are left out (the rest
points are skinned as they are). :func:`usdskel_skinned_points` skins with UsdSkel's
own ``ComputeSkinnedPoints``: the ground truth the NumPy skinning is tested against.
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K

from usdlattice.types import Skin


def _bindings(skel_prim):
    """``(cache, skel_query, [skinning queries])`` of the meshes bound to ``skel_prim``.

    USD's diagnostics here (a dangling ``skel:skeleton``, say) repeat what opening the
    stage reported already, so they are kept out of the run's summary."""
    from .read import captured_diagnostics

    with captured_diagnostics([]):
        return _find_bindings(skel_prim)


def _find_bindings(skel_prim):
    from pxr import Usd, UsdSkel

    root = UsdSkel.Root.Find(skel_prim)
    if not root:
        return None, None, []
    pred = Usd.TraverseInstanceProxies(Usd.PrimIsActive & Usd.PrimIsDefined & Usd.PrimIsLoaded
                                       & ~Usd.PrimIsAbstract)
    cache = UsdSkel.Cache()
    cache.Populate(root, pred)
    targets = []
    for b in cache.ComputeSkelBindings(root, pred):
        if b.GetSkeleton().GetPrim().GetPath() != skel_prim.GetPath():
            continue
        targets.extend(q for q in b.GetSkinningTargets() if q.HasJointInfluences())
    return cache, cache.GetSkelQuery(UsdSkel.Skeleton(skel_prim)), targets


def _rest_points(prim):
    from pxr import Usd, UsdGeom

    pb = UsdGeom.PointBased(prim)
    if not pb:
        return None
    pts = pb.GetPointsAttr().Get(Usd.TimeCode.EarliestTime())
    if pts is None or len(pts) == 0:
        return None
    return np.asarray(pts, dtype=np.float64).reshape(-1, 3)


#: Samples of a mesh's animated points read to bound how far they move (evenly spaced).
POINT_SAMPLES = 64


def _points_motion(prim, rest) -> float:
    """How far (stage units) a point of ``prim`` moves from ``rest`` (its points at the
    first time) over its time samples of ``points``, at up to ``POINT_SAMPLES`` of them;
    0 when they are not animated."""
    from pxr import Usd, UsdGeom

    attr = UsdGeom.PointBased(prim).GetPointsAttr()
    times = attr.GetTimeSamples()
    if len(times) < 2:
        return 0.0
    pick = np.unique(np.linspace(0, len(times) - 1, min(len(times), POINT_SAMPLES)).astype(int))
    most = 0.0
    for i in pick:
        v = attr.Get(Usd.TimeCode(times[i]))
        if v is None or len(v) != len(rest):
            continue
        d = np.asarray(v, dtype=np.float64).reshape(-1, 3) - rest
        most = max(most, float(np.sqrt((d * d).sum(axis=1)).max()))
    return most


def _blend_shape_reach(prim) -> float:
    """The largest offset (stage units) of any point in any of ``prim``'s blend shapes
    (and their inbetweens), at weight 1."""
    from pxr import UsdSkel

    most = 0.0
    for path in UsdSkel.BindingAPI(prim).GetBlendShapeTargetsRel().GetTargets():
        shape = UsdSkel.BlendShape(prim.GetStage().GetPrimAtPath(path))
        if not shape:
            continue
        arrays = [shape.GetOffsetsAttr().Get()]
        arrays += [ib.GetOffsetsAttr().Get() for ib in shape.GetInbetweens()]
        for off in arrays:
            if off is not None and len(off):
                o = np.asarray(off, dtype=np.float64).reshape(-1, 3)
                most = max(most, float(np.sqrt((o * o).sum(axis=1)).max()))
    return most


def _triangles(prim, n_points: int) -> np.ndarray:
    """A Mesh prim's faces as triangles (each face fanned from its first vertex),
    ``(T,3) int``; none for other prims or faces that index beyond the points."""
    from pxr import UsdGeom

    mesh = UsdGeom.Mesh(prim)
    if not mesh:
        return np.zeros((0, 3), np.int64)
    counts = mesh.GetFaceVertexCountsAttr().Get()
    idx = mesh.GetFaceVertexIndicesAttr().Get()
    if counts is None or idx is None or len(counts) == 0:
        return np.zeros((0, 3), np.int64)
    counts = np.asarray(counts, dtype=np.int64)
    idx = np.asarray(idx, dtype=np.int64)
    if counts.min() < 3 or counts.sum() != len(idx) or idx.min() < 0 or idx.max() >= n_points:
        return np.zeros((0, 3), np.int64)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    face = np.repeat(np.arange(len(counts)), counts - 2)             # one row per triangle
    k = np.arange(len(face)) - np.repeat(np.cumsum(counts - 2) - (counts - 2), counts - 2)
    s = start[face]
    return np.stack([idx[s], idx[s + k + 1], idx[s + k + 2]], axis=1)


def read_skin(skel_prim, joints: list, meters_per_unit: float, warn=None) -> Skin | None:
    """The skin of one Skeleton: every bound mesh, concatenated.

    Parameters
    ----------
    skel_prim : Usd.Prim
        The Skeleton.
    joints : list of str
        The Skeleton's joint tokens (its order is the order of ``Skin.joints``).
    meters_per_unit : float
    warn : callable(str), optional
        One line per mesh left out or approximated.

    Returns
    -------
    Skin or None
        None when no mesh with joint influences is bound to the Skeleton.
    """
    warn = warn or (lambda m: None)
    _, skel_query, queries = _bindings(skel_prim)
    if not queries or not skel_query:
        return None
    bind = np.array(skel_query.GetJointWorldBindTransforms(), dtype=np.float64).reshape(-1, 4, 4)
    if bind.shape[0] != len(joints):
        warn(f"{skel_prim.GetPath()}: bindTransforms do not match the joints; the skin is "
             "left out (capsules are the body)")
        return None
    bind[:, 3, :3] *= meters_per_unit
    inv_bind = np.linalg.inv(bind)
    index = {str(j): i for i, j in enumerate(joints)}
    pts_all, idx_all, w_all, names, counts, methods, tris = [], [], [], [], [], [], []
    unmodeled = []
    offset = 0
    kmax = max(int(q.GetNumInfluencesPerComponent()) for q in queries)
    for q in queries:
        prim = q.GetPrim()
        pts = _rest_points(prim)
        if pts is None:
            continue
        res = q.ComputeJointInfluences()
        if not res:
            continue
        ji, jw = res
        k = int(q.GetNumInfluencesPerComponent())
        ji = np.asarray(ji, dtype=np.int64).reshape(-1, k)
        jw = np.asarray(jw, dtype=np.float64).reshape(-1, k)
        if q.IsRigidlyDeformed():
            ji = np.repeat(ji[:1], len(pts), axis=0)
            jw = np.repeat(jw[:1], len(pts), axis=0)
        if len(ji) != len(pts):
            warn(f"{prim.GetPath()}: {len(ji)} joint influences for {len(pts)} points; left "
                 "out of the skin")
            continue
        order = q.GetJointOrder()
        if order:  # the binding's own skel:joints: map to the Skeleton's order
            remap = np.array([index.get(str(t), -1) for t in order], dtype=np.int64)
            ok = (ji >= 0) & (ji < len(remap))
            ji = np.where(ok, remap[np.clip(ji, 0, len(remap) - 1)], -1)
        bad = (ji < 0) | (ji >= len(joints))
        jw = np.where(bad, 0.0, jw)
        ji = np.where(bad, 0, ji)
        # the weights as authored: UsdSkel's skinning does not normalise them, so neither
        # does this (the mesh a renderer draws is the one measured); say where they do
        # not sum to 1
        s = jw.sum(axis=1)
        off = np.abs(s - 1.0) > K.SKIN_WEIGHT_SUM_TOL
        if off.any():
            warn(f"{prim.GetPath()}: jointWeights sum to {s[off].min():.3g}-{s[off].max():.3g}, "
                 f"not 1, on {int(off.sum())} of {len(s)} points; UsdSkel skins them as "
                 "authored (those points are drawn away from where the joints take them), and "
                 "so is the skin measured here; normalise the weights (UsdSkel.NormalizeWeights)")
        gbt = np.array(q.GetGeomBindTransform(), dtype=np.float64)
        p = pts @ gbt[:3, :3] + gbt[3, :3]
        method = str(q.GetSkinningMethod())
        if method != "classicLinear":
            warn(f"{prim.GetPath()}: skinning method {method} is approximated by linear blend "
                 "skinning")
        scale = float(np.abs(np.linalg.det(gbt[:3, :3]))) ** (1.0 / 3.0) * meters_per_unit
        # what the skin leaves out (the caller says what it may cost: unmodeled_note)
        if q.HasBlendShapes():
            unmodeled.append((str(prim.GetPath()), "blend shapes",
                              _blend_shape_reach(prim) * scale))
        moves = _points_motion(prim, pts) * scale
        if moves > 0:
            unmodeled.append((str(prim.GetPath()), "animated points", moves))
        if k < kmax:
            ji = np.pad(ji, ((0, 0), (0, kmax - k)))
            jw = np.pad(jw, ((0, 0), (0, kmax - k)))
        tris.append(_triangles(prim, len(p)) + offset)
        offset += len(p)
        pts_all.append(p * meters_per_unit)
        idx_all.append(ji)
        w_all.append(jw)
        names.append(str(prim.GetPath()))
        counts.append(len(p))
        methods.append(method)
    if not pts_all:
        return None
    return Skin(points=np.concatenate(pts_all), joints=np.concatenate(idx_all),
                weights=np.concatenate(w_all), inv_bind=inv_bind, meshes=names,
                counts=np.array(counts, dtype=np.int64), methods=methods,
                faces=np.concatenate(tris).astype(np.int64), unmodeled=unmodeled)


def unmodeled_notes(skin, least: float) -> list:
    """One line per mesh whose blend shapes or animated points (left out of ``skin``:
    it is skinned from its points at the first time) move a point by more than ``least``
    (m): the skin UsdSkel draws may be that much deeper in the obstacles than measured."""
    out = []
    for mesh, what, most in (skin.unmodeled if skin is not None else []):
        if most > least:
            how = ("are left out of the skin" if what == "blend shapes" else
                   "are skinned as at the first time")
            out.append(f"{mesh}: its {what} {how} and move its points by up to "
                       f"{most * 100:.1f} cm: the skin drawn may be that much deeper in the "
                       "obstacles than measured")
    return out


def usdskel_skinned_points(stage, skel_prim, times, meters_per_unit: float) -> np.ndarray:
    """World positions (meters) of every bound mesh's points skinned by UsdSkel itself.

    ``SkinningQuery.ComputeSkinnedPoints`` with the Skeleton's skinning transforms, then
    the Skeleton's local-to-world; meshes in the order of :func:`read_skin`.

    Returns
    -------
    (F,V,3) float
    """
    from pxr import Usd, UsdGeom, Vt

    _, skel_query, queries = _bindings(skel_prim)
    out = []
    for t in times:
        tc = Usd.TimeCode(float(t))
        xf = skel_query.ComputeSkinningTransforms(tc)
        S = np.array(UsdGeom.XformCache(tc).GetLocalToWorldTransform(skel_prim), dtype=np.float64)
        frame = []
        for q in queries:
            pts = _rest_points(q.GetPrim())
            if pts is None or not q.ComputeJointInfluences():
                continue
            arr = Vt.Vec3fArray.FromNumpy(pts.astype(np.float32))
            q.ComputeSkinnedPoints(xf, arr, tc)
            p = np.asarray(arr, dtype=np.float64)
            frame.append((p @ S[:3, :3] + S[3, :3]) * meters_per_unit)
        out.append(np.concatenate(frame))
    return np.stack(out)
