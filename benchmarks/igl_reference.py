"""A straightforward libigl single pass of the paper's method, written the way a user
would write it: the reference the whole ``usdlattice apply`` is timed against.

Oshita (MiG 2017), one pass: a lattice over the bounding box of the motion's joints
(padded by the body radius, its bottom at the lowest joint), for every frame and
every sphere the lattice vertices inside the sphere and within the body radius of a
bone move along ``c - v`` to the sphere's surface (farthest wins), the bottom layer
pinned, ``igl.arap``, every frame's joints moved with their cells (trilinear), and a
per-frame refit of the rotations root to leaf (each joint swung to aim at its first
child). USD is read with ``pxr`` frame by frame and the rotations are written back
as an ``over`` of the SkelAnimation.

Nothing here is tuned (no caching beyond what the loops need, no vectorisation over
frames) nor hobbled (NumPy over lattice vertices and joints inside each frame, libigl
for the solve). It does not import usdlattice.

Usage::

    .venv/bin/python benchmarks/igl_reference.py SHOT.usda OUT.usda [--cell-size 0.1]
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np


def read(path):
    from pxr import Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(path)
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    up = 1 if UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y else 2
    cache = UsdSkel.Cache()
    skel = next(p for p in stage.Traverse() if p.IsA(UsdSkel.Skeleton))
    root = UsdSkel.Root.Find(skel)
    cache.Populate(root, Usd.TraverseInstanceProxies())
    q = cache.GetSkelQuery(UsdSkel.Skeleton(skel))
    anim = q.GetAnimQuery().GetPrim()
    times = UsdSkel.Animation(anim).GetTranslationsAttr().GetTimeSamples()
    parents = np.array(q.GetTopology().GetParentIndices())
    spheres = [p for p in stage.Traverse() if p.IsA(UsdGeom.Sphere)]
    P, C, R, M, SW = [], [], [], [], []
    for t in times:
        xf = UsdGeom.XformCache(t)
        SW.append(np.array(xf.GetLocalToWorldTransform(skel), float))
        W = np.array(q.ComputeJointWorldTransforms(xf), float)
        P.append(W[:, 3, :3] * mpu)
        M.append(np.array(q.ComputeJointSkelTransforms(t), float))
        cs, rs = [], []
        for s in spheres:
            m = np.array(xf.GetLocalToWorldTransform(s), float)
            cs.append(m[3, :3] * mpu)
            rs.append(UsdGeom.Sphere(s).GetRadiusAttr().Get(t) * np.linalg.norm(m[0, :3]) * mpu)
        C.append(cs)
        R.append(rs)
    return dict(stage=stage, anim=anim, times=times, parents=parents, P=np.array(P),
                C=np.array(C).reshape(len(times), -1, 3), R=np.array(R).reshape(len(times), -1),
                skel=np.array(M), skel_world=np.array(SW), mpu=mpu, up=up)


def lattice(lo, hi, h):
    n = np.maximum(np.ceil((hi - lo) / h).astype(int), 1) + 1
    g = np.stack(np.meshgrid(*[np.arange(k) for k in n], indexing="ij"), -1).reshape(-1, 3)
    V = lo + g * h
    idx = lambda i, j, k: (i * n[1] + j) * n[2] + k  # noqa: E731
    T = []
    kuhn = [(0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7)]
    for i in range(n[0] - 1):
        for j in range(n[1] - 1):
            for k in range(n[2] - 1):
                c = [idx(i + a, j + b, k + d) for a in (0, 1) for b in (0, 1) for d in (0, 1)]
                T += [[c[x] for x in tet] for tet in kuhn]
    return V, np.array(T, np.int64), n


def seg_dist(X, A, B):
    AB = B - A
    s = np.clip(((X[:, None] - A[None]) * AB[None]).sum(-1) / np.maximum((AB * AB).sum(-1), 1e-18),
                0, 1)
    return np.linalg.norm(X[:, None] - (A[None] + s[..., None] * AB[None]), axis=-1)


def trilinear(V, n, h, lo, U, X):
    g = np.clip((X - lo) / h, 0, n - 1 - 1e-9)
    i0 = np.floor(g).astype(int)
    f = g - i0
    out = np.zeros_like(X)
    for a in (0, 1):
        for b in (0, 1):
            for d in (0, 1):
                w = (f[:, 0] if a else 1 - f[:, 0]) * (f[:, 1] if b else 1 - f[:, 1]) * \
                    (f[:, 2] if d else 1 - f[:, 2])
                ii = ((i0[:, 0] + a) * n[1] + i0[:, 1] + b) * n[2] + i0[:, 2] + d
                out += w[:, None] * (U[ii] - V[ii])
    return X + out


def swing(a, b):
    """Rotation matrix (row-vector convention, ``a @ R ~ b``) taking direction a to b."""
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    v, c = np.cross(a, b), float(a @ b)
    if c < -1 + 1e-9:
        return -np.eye(3)
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    Rc = np.eye(3) + K + K @ K / (1 + c)  # column convention: Rc @ a = b
    return Rc.T


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("shot")
    ap.add_argument("out")
    ap.add_argument("--cell-size", type=float, default=0.1)
    ap.add_argument("--body-radius", type=float, default=0.08)
    a = ap.parse_args(argv)
    import igl
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

    t0 = time.perf_counter()
    d = read(a.shot)
    P, C, R, parents, up = d["P"], d["C"], d["R"], d["parents"], d["up"]
    F, J = P.shape[:2]
    rb, h = a.body_radius, a.cell_size
    # bones: parent-child pairs of constant length
    bones = []
    for j, p in enumerate(parents):
        if p >= 0:
            L = np.linalg.norm(P[:, j] - P[:, p], axis=-1)
            if L.mean() > 1e-4 and L.max() - L.min() < 1e-3 * L.mean():
                bones.append((p, j))
    bones = np.array(bones)
    lo = P.reshape(-1, 3).min(0) - rb
    hi = P.reshape(-1, 3).max(0) + rb
    lo[up] = P[..., up].min()
    V, T, n = lattice(lo, hi, h)
    center = P.reshape(-1, 3).mean(0)
    best = np.full(len(V), -1.0)
    for f in range(F):
        for s in range(C.shape[1]):
            inside = np.flatnonzero(np.linalg.norm(V - C[f, s], axis=1) < R[f, s])
            if inside.size == 0:
                continue
            v = V[inside]
            body = seg_dist(v, P[f, bones[:, 0]], P[f, bones[:, 1]]).min(1) < rb
            inside, v = inside[body], v[body]
            dirn = center - v
            dirn /= np.linalg.norm(dirn, axis=1, keepdims=True)
            m = v - C[f, s]
            b = (m * dirn).sum(1)
            t = -b + np.sqrt(np.maximum(b * b - ((m * m).sum(1) - R[f, s] ** 2), 0))
            best[inside] = np.maximum(best[inside], t)
    tgt = np.flatnonzero(best >= 0)
    bottom = np.flatnonzero(np.isclose(V[:, up], lo[up]))
    bottom = np.setdiff1d(bottom, tgt)
    dirn = center - V[tgt]
    dirn /= np.linalg.norm(dirn, axis=1, keepdims=True)
    b_pos = np.vstack([V[tgt] + best[tgt, None] * dirn, V[bottom]])
    fixed = np.concatenate([tgt, bottom]).astype(np.int64)
    data = igl.ARAPData()
    data.max_iter = 10
    igl.arap_precomputation(V, T, 3, fixed, data)
    U0 = V.copy()
    U0[fixed] = b_pos
    U = np.asarray(igl.arap_solve(b_pos, data, U0))
    # per frame: joints through the lattice, then rotations refit root to leaf
    children = [np.flatnonzero(parents == j) for j in range(J)]
    anim = UsdSkel.Animation(d["anim"])
    order = list(UsdSkel.Animation(d["anim"]).GetJointsAttr().Get())
    skel_order = [str(x) for x in UsdSkel.Skeleton(
        next(p for p in d["stage"].Traverse() if p.IsA(UsdSkel.Skeleton))).GetJointsAttr().Get()]
    a2s = [skel_order.index(str(x)) for x in order]
    layer = Sdf.Layer.CreateNew(a.out)
    layer.subLayerPaths.append(a.shot)
    out = Usd.Stage.Open(layer)
    src = d["stage"]
    UsdGeom.SetStageMetersPerUnit(out, d["mpu"])
    UsdGeom.SetStageUpAxis(out, UsdGeom.GetStageUpAxis(src))
    out.SetTimeCodesPerSecond(src.GetTimeCodesPerSecond())
    out.SetFramesPerSecond(src.GetFramesPerSecond())
    out.SetStartTimeCode(src.GetStartTimeCode())
    out.SetEndTimeCode(src.GetEndTimeCode())
    ov = UsdSkel.Animation(out.OverridePrim(d["anim"].GetPath()))
    rot_attr, tr_attr = ov.CreateRotationsAttr(), ov.CreateTranslationsAttr()
    for f, t in enumerate(d["times"]):
        Q = trilinear(V, n, h, lo, U, P[f])
        M = d["skel"][f]                           # (J,4,4) skeleton space, stage units
        Sw_inv = np.linalg.inv(d["skel_world"][f][:3, :3] * d["mpu"])  # world m -> skel
        T = d["skel_world"][f][3, :3] * d["mpu"]
        Rn = np.zeros((J, 3, 3))
        Pn = np.zeros((J, 3))
        for j in range(J):
            p = parents[j]
            Ro = M[j, :3, :3]
            if p < 0:
                Pn[j] = (Q[j] - T) @ Sw_inv
                base = Ro
            else:
                local = M[j] @ np.linalg.inv(M[p])
                Pn[j] = local[3, :3] @ Rn[p] + Pn[p]
                base = local[:3, :3] @ Rn[p]
            if len(children[j]):
                c = children[j][0]
                src = (M[c, 3, :3] - M[j, 3, :3]) @ np.linalg.inv(Ro) @ base  # with new parents
                dst = (Q[c] - T) @ Sw_inv - Pn[j]
                Rn[j] = base @ swing(src, dst) if np.linalg.norm(src) > 1e-9 else base
            else:
                Rn[j] = base
        rots, trs = [], []
        ref_tr = anim.GetTranslationsAttr().Get(t)
        for k, j in enumerate(a2s):
            p = parents[j]
            Lr = Rn[j] if p < 0 else Rn[j] @ np.linalg.inv(Rn[p])
            Lr = Lr / np.linalg.norm(Lr, axis=1, keepdims=True)
            q = Gf.Matrix4d(Gf.Matrix3d(*Lr.ravel().tolist()), Gf.Vec3d(0)).ExtractRotationQuat()
            rots.append(Gf.Quatf(q))
            trs.append(Gf.Vec3f(*map(float, Pn[j])) if p < 0 else ref_tr[k])
        rot_attr.Set(Vt.QuatfArray(rots), t)
        tr_attr.Set(Vt.Vec3fArray(trs), t)
    layer.Save()
    print(f"{F} frames, {len(V)} lattice vertices, {len(tgt)} targets: "
          f"{time.perf_counter() - t0:.2f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
