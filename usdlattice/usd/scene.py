"""Obstacles stage: the scene's spheres, other characters' capsules and the ground mesh.

All arrays are in meters, in the stage's axes, sampled at the motion's time codes.
"""
from __future__ import annotations

import numpy as np

from usdlattice.errors import ObstacleError, SkeletonError
from usdlattice.types import Obstacles

from .read import _FAR, StageInfo, _parents, _predicate, _sample_world, _squash, _tf_detail, find_skeletons


def read_obstacles(stage, info: StageInfo, times: np.ndarray, roots=None, warn=None,
                   skip_prims=()) -> Obstacles:
    """Sphere obstacles sampled at ``times``.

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
    Obstacles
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
    centers = np.zeros((F, S, 3))
    radii = np.zeros((F, S))
    for s, (prim, padding) in enumerate(spheres):
        path = str(prim.GetPath())
        sphere = UsdGeom.Sphere(prim)
        rattr = sphere.GetRadiusAttr()
        varying = rattr.ValueMightBeTimeVarying() or _xform_might_vary(prim) or _vis_might_vary(prim)
        sample_times = times if varying else times[:1]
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
            if not np.isfinite(r) or r <= 0:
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
            if not np.all(np.isfinite(M)):
                raise ObstacleError(f"{path}: non-finite (NaN or inf) transform at time {t:g}; fix "
                                    "its xformOps or leave the sphere out with --obstacles")
            # singular values: the ellipsoid's semi-axes per unit radius, also under shear
            # (a non-uniform parent scale of a rotated sphere)
            scales = np.linalg.svd(M[:3, :3], compute_uv=False)
            if np.min(scales) <= 1e-12 * max(float(np.max(scales)), 1e-300):
                raise ObstacleError(f"{path}: degenerate (zero) scale at time {t:g}; fix its "
                                    "xformOps or leave the sphere out with --obstacles")
            if (np.max(scales) - np.min(scales)) > 1e-6 * np.max(scales) and not warned:
                warn(f"{path}: non-uniform scale makes an ellipsoid; using its bounding sphere")
                warned = True
            visible = UsdGeom.Imageable(prim).ComputeVisibility(tc) != UsdGeom.Tokens.invisible
            centers[f, s] = M[3, :3] * mpu
            radii[f, s] = (r * float(np.max(scales)) * mpu + padding) if visible else 0.0
            if not (np.all(np.isfinite(centers[f, s])) and np.isfinite(radii[f, s])) \
                    or np.abs(centers[f, s]).max() > _FAR or radii[f, s] > _FAR:
                raise ObstacleError(f"{path}: the sphere at time {t:g} is {radii[f, s]:.3g} m "
                                    f"wide at {np.abs(centers[f, s]).max():.3g} m from the "
                                    f"origin (metersPerUnit {mpu:g}); check metersPerUnit, the "
                                    "radius and the xformOps")
        if not varying:
            centers[:, s] = centers[0, s]
            radii[:, s] = radii[0, s]
    return Obstacles(names=[str(p.GetPath()) for p, _ in spheres], centers=centers, radii=radii)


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


def _xform_might_vary(prim) -> bool:
    from pxr import UsdGeom

    p = prim
    while p and not p.IsPseudoRoot():
        x = UsdGeom.Xformable(p)
        if x and x.TransformMightBeTimeVarying():
            return True
        p = p.GetParent()
    return False


def _vis_might_vary(prim) -> bool:
    from pxr import UsdGeom

    p = prim
    while p and not p.IsPseudoRoot():
        img = UsdGeom.Imageable(p)
        if img:
            a = img.GetVisibilityAttr()
            if a and a.ValueMightBeTimeVarying():
                return True
        p = p.GetParent()
    return False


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
