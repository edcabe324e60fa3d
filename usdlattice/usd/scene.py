"""Obstacles stage: the scene's spheres, other characters' capsules and the ground mesh.

All arrays are in meters, in the stage's axes, sampled at the motion's time codes.
"""
from __future__ import annotations

import math

import numpy as np

from usdlattice.errors import ObstacleError, SkeletonError
from usdlattice.solve.broadphase import SphereSet
from usdlattice.types import Obstacles

from .read import _FAR, StageInfo, _parents, _predicate, _sample_world, _squash, _tf_detail, find_skeletons


def read_obstacles(stage, info: StageInfo, times: np.ndarray, roots=None, warn=None,
                   skip_prims=()) -> Obstacles:
    """Sphere obstacles sampled at ``times`` (every sphere; see :func:`read_sphere_set`)."""
    sset = read_sphere_set(stage, info, times, roots, warn, skip_prims)
    return sset.take(np.arange(sset.n_spheres))


def read_sphere_set(stage, info: StageInfo, times: np.ndarray, roots=None, warn=None,
                    skip_prims=()) -> SphereSet:
    """Sphere obstacles sampled at ``times``, still ones read and stored once.

    Parameters
    ----------
    times : (F,) float
        Stage time codes.
    roots : list of str, optional
        Only spheres under these paths (``--obstacles``).
    warn : callable, optional
        Receives one-line warnings.
    skip_prims : iterable of str
        Paths to leave out (e.g. the character's own geometry).

    Returns
    -------
    SphereSet
        Cull it to the spheres near a body with :meth:`SphereSet.near` and
        :meth:`SphereSet.take` before building dense arrays.
    """
    from pxr import Sdf, Usd, UsdGeom

    try:
        from .settings import obstacle_settings
    except ImportError:  # pragma: no cover - settings module not built yet
        def obstacle_settings(prim):
            return True, 0.0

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
        if _is_skinned(prim, skin_caches):
            warn(f"{path}: skinned by a skeleton (part of a character), not an obstacle")
            continue
        enabled, padding = obstacle_settings(prim)
        if not enabled:
            continue
        spheres.append((prim, padding))
    F, S = len(times), len(spheres)
    still = np.ones(S, bool)
    still_c, still_r = np.zeros((S, 3)), np.zeros(S)
    moving = []  # ((F,3) centres, (F,) radii) of each varying sphere
    vary_memo, vis_memo = {}, {}  # per ancestor path: siblings share their parents' answer
    for s, (prim, padding) in enumerate(spheres):
        path = str(prim.GetPath())
        sphere = UsdGeom.Sphere(prim)
        rattr = sphere.GetRadiusAttr()
        varying = rattr.ValueMightBeTimeVarying() or _xform_might_vary(prim, vary_memo) or \
            _vis_might_vary(prim, vis_memo)
        sample_times = times if varying else times[:1]
        centers = np.zeros((len(sample_times), 1, 3))
        radii = np.zeros((len(sample_times), 1))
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
            if not math.isfinite(r) or r <= 0:
                raise ObstacleError(f"{path}: sphere radius {r:g} at time {t:g} must be a positive "
                                    "finite number; fix the radius or leave the sphere out with "
                                    "--obstacles")
            try:
                M = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(tc),
                             dtype=np.float64)
            except Exception as exc:  # noqa: BLE001 - Tf.ErrorException: e.g. a bad xformOpOrder
                raise ObstacleError(f"{path}: USD cannot compute the sphere's transform at time "
                                    f"{t:g} ({_squash(_tf_detail(exc))}); fix its xformOps or "
                                    "leave the sphere out with --obstacles") from None
            if not np.isfinite(M).all():
                raise ObstacleError(f"{path}: non-finite (NaN or inf) transform at time {t:g}; fix "
                                    "its xformOps or leave the sphere out with --obstacles")
            # singular values: the ellipsoid's semi-axes per unit radius, also under shear
            # (a non-uniform parent scale of a rotated sphere)
            smin, smax = _scale_range(M[:3, :3])
            if smin <= 1e-12 * max(smax, 1e-300):
                raise ObstacleError(f"{path}: degenerate (zero) scale at time {t:g}; fix its "
                                    "xformOps or leave the sphere out with --obstacles")
            if (smax - smin) > 1e-6 * smax and not warned:
                warn(f"{path}: non-uniform scale makes an ellipsoid; using its bounding sphere")
                warned = True
            visible = UsdGeom.Imageable(prim).ComputeVisibility(tc) != UsdGeom.Tokens.invisible
            c = M[3, :3] * mpu
            rad = (r * smax * mpu + padding) if visible else 0.0
            centers[f, 0], radii[f, 0] = c, rad
            cmax = max(abs(v) for v in c.tolist())
            if not (math.isfinite(cmax) and math.isfinite(rad)) or cmax > _FAR or rad > _FAR:
                raise ObstacleError(f"{path}: the sphere at time {t:g} is {radii[f, 0]:.3g} m "
                                    f"wide at {np.abs(centers[f, 0]).max():.3g} m from the "
                                    f"origin (metersPerUnit {mpu:g}); check metersPerUnit, the "
                                    "radius and the xformOps")
        if varying:
            still[s] = False
            moving.append((centers[:, 0], radii[:, 0]))
        else:
            still_c[s], still_r[s] = centers[0, 0], radii[0, 0]
    mi = np.flatnonzero(~still)
    mc = np.stack([c for c, _ in moving], axis=1) if moving else np.zeros((F, 0, 3))
    mr = np.stack([r for _, r in moving], axis=1) if moving else np.zeros((F, 0))
    return SphereSet(names=[str(p.GetPath()) for p, _ in spheres], n_frames=F, still=still,
                     still_centers=still_c, still_radii=still_r, moving_index=mi,
                     moving_centers=mc, moving_radii=mr)


def _scale_range(A: np.ndarray):
    """Smallest and largest singular value of a ``(3,3)`` matrix.

    A rotation times a uniform scale (``A Aᵀ = s² I`` to 1e-12, the common case) is
    answered without an SVD.
    """
    r0, r1, r2 = A.tolist()  # plain floats: far cheaper than NumPy on 3x3

    def dot(u, v):
        return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]

    d = (dot(r0, r0), dot(r1, r1), dot(r2, r2))
    top = max(d)
    off = max(abs(dot(r0, r1)), abs(dot(r0, r2)), abs(dot(r1, r2)))
    if top > 0 and off <= 1e-12 * top and min(d) >= top * (1 - 1e-12):
        s = math.sqrt(top)
        return s, s
    sv = np.linalg.svd(A, compute_uv=False)
    return float(sv.min()), float(sv.max())


def _is_skinned(prim, caches: dict) -> bool:
    """A gprim UsdSkel skins (moves with a skeleton), as UsdSkel's own skinning query says."""
    from pxr import UsdSkel

    root = UsdSkel.Root.Find(prim)
    if not root:
        return False
    key = str(root.GetPrim().GetPath())
    if key not in caches:
        cache = UsdSkel.Cache()
        cache.Populate(root, _predicate())
        caches[key] = cache
    q = caches[key].GetSkinningQuery(prim)
    return bool(q) and bool(q.HasJointInfluences())


def _xform_might_vary(prim, memo=None) -> bool:
    """The prim's or an ancestor's transform may vary in time (``memo``: path -> answer)."""
    from pxr import UsdGeom

    def own(p):
        x = UsdGeom.Xformable(p)
        return bool(x and x.TransformMightBeTimeVarying())

    return _up_the_tree(prim, own, {} if memo is None else memo)


def _vis_might_vary(prim, memo=None) -> bool:
    """The prim's or an ancestor's visibility may vary in time (``memo``: path -> answer)."""
    from pxr import UsdGeom

    def own(p):
        img = UsdGeom.Imageable(p)
        a = img.GetVisibilityAttr() if img else None
        return bool(a and a.ValueMightBeTimeVarying())

    return _up_the_tree(prim, own, {} if memo is None else memo)


def _up_the_tree(prim, own, memo) -> bool:
    """``own(p)`` for the prim or any ancestor below the pseudo-root, memoised by path."""
    chain = []
    p = prim
    ans = False
    while p and not p.IsPseudoRoot():
        key = p.GetPath()
        if key in memo:
            ans = memo[key]
            break
        if own(p):
            ans = True
            break
        chain.append(key)
        p = p.GetParent()
    if ans and p and not p.IsPseudoRoot():
        memo.setdefault(p.GetPath(), True)
    for key in chain:
        memo[key] = ans
    return ans


def read_capsule_obstacles(stage, info: StageInfo, times: np.ndarray, skel_paths, radius: float,
                           warn=None):
    """Another character's rigid bones as moving capsule obstacles.

    Returns
    -------
    capsules : (F,C,2,3) float
    names : list of str
    """
    from usdlattice.solve.body import rigid_bones

    segs, names = [], []
    found = {str(p.GetPath()): (p, a) for p, a in find_skeletons(stage)}
    for sp in skel_paths:
        if sp not in found:
            raise SkeletonError(f"--obstacle-skeleton {sp}: no such Skeleton; skeletons found: "
                                f"{', '.join(sorted(found)) or 'none'}")
        prim, anim = found[sp]
        W = _sample_world(stage, info, prim, times)
        P = W[:, :, 3, :3]
        parents = _parents(prim)
        bones, _ = rigid_bones(P, parents)
        for a, b in bones:
            segs.append(np.stack([P[:, a], P[:, b]], axis=1))
            names.append(f"{sp}:{a}-{b}")
    caps = np.stack(segs, axis=1) if segs else np.zeros((len(times), 0, 2, 3))
    return caps, names


class GroundMesh:
    """A ground given as a mesh: height along the up axis under horizontal points.

    Parameters
    ----------
    tris : (T,3,3) float
        World triangles, meters.
    up : int
    """

    def __init__(self, tris: np.ndarray, up: int):
        self.tris = tris
        self.up = up
        self.h_axes = [a for a in range(3) if a != up]
        self.min_height = float(tris[..., up].min())

    def height(self, X: np.ndarray) -> np.ndarray:
        """Highest ground height under each point (``min_height`` where no triangle is below).

        Parameters
        ----------
        X : (n,3) float

        Returns
        -------
        h : (n,) float
        """
        X = np.asarray(X, float).reshape(-1, 3)
        a0, a1 = self.h_axes
        T2 = self.tris[:, :, [a0, a1]]
        lo, hi = T2.min(axis=1), T2.max(axis=1)
        out = np.full(len(X), -np.inf)
        p = X[:, [a0, a1]]
        v0 = T2[:, 1] - T2[:, 0]
        v1 = T2[:, 2] - T2[:, 0]
        den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
        ok = np.abs(den) > 1e-15
        for s in range(0, len(X), 1024):
            q = p[s:s + 1024]
            inbox = (q[:, None, 0] >= lo[None, :, 0] - 1e-9) & (q[:, None, 0] <= hi[None, :, 0] + 1e-9) \
                & (q[:, None, 1] >= lo[None, :, 1] - 1e-9) & (q[:, None, 1] <= hi[None, :, 1] + 1e-9) \
                & ok[None, :]
            ii, tt = np.nonzero(inbox)
            if ii.size == 0:
                continue
            d = q[ii] - T2[tt, 0]
            u = (d[:, 0] * v1[tt, 1] - v1[tt, 0] * d[:, 1]) / den[tt]
            v = (v0[tt, 0] * d[:, 1] - d[:, 0] * v0[tt, 1]) / den[tt]
            hit = (u >= -1e-9) & (v >= -1e-9) & (u + v <= 1 + 1e-9)
            z = self.tris[tt, 0, self.up] + u * (self.tris[tt, 1, self.up] - self.tris[tt, 0, self.up]) \
                + v * (self.tris[tt, 2, self.up] - self.tris[tt, 0, self.up])
            z = np.where(hit, z, -np.inf)
            np.maximum.at(out, s + ii, z)
        return np.where(np.isfinite(out), out, self.min_height)


def read_ground(stage, info: StageInfo, path: str, times) -> GroundMesh:
    """The ``--ground`` mesh, triangulated in world space (meters) at the first sample time."""
    from pxr import Sdf, Usd, UsdGeom

    from usdlattice.errors import SettingsError

    prim = stage.GetPrimAtPath(path) if Sdf.Path.IsValidPathString(path) else None
    if not prim or not prim.IsValid():
        raise SettingsError(f"--ground {path}: no such prim on the stage")
    if not prim.IsA(UsdGeom.Mesh):
        raise SettingsError(f"--ground {path}: is a {prim.GetTypeName() or 'typeless prim'}, "
                            "not a UsdGeom.Mesh")
    tc = Usd.TimeCode(float(times[0]) if len(times) else Usd.TimeCode.Default())
    mesh = UsdGeom.Mesh(prim)
    pts = np.array(mesh.GetPointsAttr().Get(tc) or [], float).reshape(-1, 3)
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get(tc) or [], int)
    idx = np.array(mesh.GetFaceVertexIndicesAttr().Get(tc) or [], int)
    if len(pts) < 3 or counts.size == 0 or counts.sum() != idx.size or \
            (idx.size and (idx.min() < 0 or idx.max() >= len(pts))) or not np.all(np.isfinite(pts)):
        raise SettingsError(f"--ground {path}: the mesh has no valid faces")
    M = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(tc), float)
    W = (np.c_[pts, np.ones(len(pts))] @ M)[:, :3] * info.meters_per_unit
    tris = []
    start = 0
    for n in counts:
        face = idx[start:start + n]
        for k in range(1, n - 1):
            tris.append([face[0], face[k], face[k + 1]])
        start += n
    if not tris:
        raise SettingsError(f"--ground {path}: the mesh has no triangles")
    return GroundMesh(W[np.array(tris)], info.up)
