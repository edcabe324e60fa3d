"""The skin as the body: linear blend skinning in NumPy, capsules fitted to it, and
the depth of the skinned vertices inside the obstacles.

:func:`skin_points` is UsdSkel's linear blend skinning (``UsdSkelSkinPointsLBS``)
from the solver's joint world transforms, vectorised over frames x points x
influences (blended matrices, frames in chunks of bounded memory).
:class:`SkinBody` assigns every point to a rigid bone (the nearest bone starting at the
joint that drives it most, or ending at it for a leaf joint), fits a capsule radius per bone, and measures penetration
on the true skinned points, frame by frame; the fitted capsules are only a broad phase
(frames where no capsule reaching over its points comes near an obstacle are not
skinned).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from usdlattice import constants as K
from usdlattice.types import Skin

from .body import segment_distance, sphere_gaps


def _chunk(skin: Skin, cap: int | None = None) -> int:
    """Frames per skinning chunk so that one chunk's arrays stay within SKIN_CHUNK_BYTES
    (and ``cap`` bytes)."""
    per_frame = max(skin.n_points, 1) * 8 * 16
    budget = K.SKIN_CHUNK_BYTES if cap is None else min(K.SKIN_CHUNK_BYTES, cap)
    return int(max(1, budget // per_frame))


#: Bytes of one chunk of :meth:`SkinBody.penetration`: smaller chunks keep its arrays in
#: cache (20 frames of the 6414-point stage instead of 81: about 20 % faster); every value
#: is per point and frame, so the result is the same bits for any chunk.
PENETRATION_CHUNK_BYTES = 16 * 2**20


def blend_matrix(skin: Skin):
    """The skin's weights times its homogeneous rest points as one sparse matrix.

    Returns
    -------
    scipy.sparse.csr_matrix, shape (V, 4J)
        Entry ``(v, 4 j + c)`` is ``sum_i [joints[v, i] = j] weights[v, i] * [points[v], 1][c]``,
        so that skinned points are this matrix times the stacked skinning matrices.
    """
    cached = getattr(skin, "_blend", None)
    if cached is not None:
        return cached
    from scipy.sparse import csr_matrix

    V, k = skin.joints.shape
    J = skin.inv_bind.shape[0]
    ph = np.concatenate([skin.points, np.ones((V, 1))], axis=1)             # (V,4)
    rows = np.repeat(np.arange(V), k * 4)
    cols = (4 * skin.joints[:, :, None] + np.arange(4)[None, None, :]).ravel()
    vals = (skin.weights[:, :, None] * ph[:, None, :]).ravel()
    A = csr_matrix((vals, (rows, cols)), shape=(V, 4 * J))  # duplicates are summed
    A.sum_duplicates()
    skin._blend = A
    return A


def skin_points(skin: Skin, world: np.ndarray) -> np.ndarray:
    """Linear blend skinning (UsdSkel's ``classicLinear``).

    ``x_v = sum_i w_vi [p_v, 1] @ inv_bind[j_vi] @ world[j_vi]``, for every frame at
    once: one sparse (V, 4J) by dense (4J, 3F) product.

    Parameters
    ----------
    skin : Skin
    world : (F,J,4,4) float
        Joint world transforms (meters, row vectors).

    Returns
    -------
    (F,V,3) float
        Skinned point positions, meters.
    """
    world = np.asarray(world, dtype=np.float64)
    F, J = world.shape[:2]
    S = np.matmul(skin.inv_bind[None], world)[:, :, :, :3]                # (F,J,4,3)
    rhs = np.ascontiguousarray(S.transpose(1, 2, 0, 3)).reshape(4 * J, 3 * F)
    out = blend_matrix(skin) @ rhs                                          # (V,3F)
    return np.ascontiguousarray(out.reshape(-1, F, 3).transpose(1, 0, 2))


def dominant_joints(skin: Skin) -> np.ndarray:
    """The joint that weighs most on each point, ``(V,) int``."""
    return skin.joints[np.arange(skin.n_points), np.argmax(skin.weights, axis=1)]


def assign_bones(skin: Skin, X: np.ndarray, P: np.ndarray, bones: np.ndarray) -> np.ndarray:
    """The bone each point belongs to: the nearest of the bones that start at its
    dominant joint (the bones that joint's own transform carries); for a joint that
    starts none (a leaf: a hand, the head) the nearest bone ending at it; the nearest
    bone of all when neither exists.

    Parameters
    ----------
    skin : Skin
    X : (V,3) float
        Skinned points at one frame.
    P : (J,3) float
        Joint positions at that frame.
    bones : (B,2) int
        (parent, child) joint pairs.

    Returns
    -------
    (V,) int
        Bone index per point (-1 without bones).
    """
    V = skin.n_points
    if len(bones) == 0:
        return np.full(V, -1, np.int64)
    d, _ = segment_distance(X[:, None, :], P[bones[:, 0]][None], P[bones[:, 1]][None])  # (V,B)
    dom = dominant_joints(skin)
    own = bones[None, :, 0] == dom[:, None]                                 # (V,B)
    ends = bones[None, :, 1] == dom[:, None]
    pick = np.where(own.any(axis=1)[:, None], own, ends)
    has = pick.any(axis=1)
    return np.where(has, np.argmin(np.where(pick, d, np.inf), axis=1),
                    np.argmin(d, axis=1)).astype(np.int64)


@dataclass
class SkinBody:
    """A skin fitted to the rigid bones of one motion.

    Attributes
    ----------
    skin : Skin
    bones : (B,2) int
    vbone : (V,) int
        Bone of each point.
    radius : (B,) float
        Fitted capsule radius per bone: the ``SKIN_RADIUS_PERCENTILE`` percentile of its
        points' distances to it over the source frames (0 for a bone without points).
    reach : (B,) float
        The farthest of its points from it over the source frames, times
        ``SKIN_REACH_FACTOR``: a capsule of this radius holds all of the bone's skin (the
        broad phase).
    seconds : float
        Time spent skinning so far.
    """

    skin: Skin
    bones: np.ndarray
    vbone: np.ndarray
    radius: np.ndarray
    reach: np.ndarray
    seconds: float = 0.0
    points_skinned: int = 0
    _order: np.ndarray = field(default=None, repr=False)
    _starts: np.ndarray = field(default=None, repr=False)
    _has: np.ndarray = field(default=None, repr=False)

    def __post_init__(self):
        keep = np.flatnonzero(self.vbone >= 0)
        self._order = keep[np.argsort(self.vbone[keep], kind="stable")]
        vb = self.vbone[self._order]
        B = len(self.bones)
        self._has = np.bincount(vb, minlength=B) > 0 if B else np.zeros(0, bool)
        self._starts = np.searchsorted(vb, np.arange(B))

    def points(self, world: np.ndarray) -> np.ndarray:
        """Skinned points, ``(F,V,3)`` (timed in ``seconds``)."""
        t0 = time.perf_counter()
        X = skin_points(self.skin, world)
        self.seconds += time.perf_counter() - t0
        self.points_skinned += X.shape[0] * X.shape[1]
        return X

    def _points_by_bone(self, world: np.ndarray) -> np.ndarray:
        """The skinned points of the bones, bone by bone (``_order``), coordinate-major:
        ``(V',3,F)``. Each is the same sparse row times the same columns as in
        :func:`skin_points`, so the same bits; only the layout differs (no transposed
        copy, contiguous coordinates). Timed like :meth:`points`."""
        t0 = time.perf_counter()
        world = np.asarray(world, dtype=np.float64)
        F, J = world.shape[:2]
        if getattr(self, "_blend_ord", None) is None:
            self._blend_ord = blend_matrix(self.skin)[self._order]
        S = np.matmul(self.skin.inv_bind[None], world)[:, :, :, :3]           # (F,J,4,3)
        rhs = np.ascontiguousarray(S.transpose(1, 2, 3, 0)).reshape(4 * J, 3 * F)
        X = (self._blend_ord @ rhs).reshape(-1, 3, F)                           # (V',3,F)
        self.seconds += time.perf_counter() - t0
        self.points_skinned += F * self.skin.n_points
        return X

    def _per_bone_max(self, val: np.ndarray) -> np.ndarray:
        """Max over each bone's points: ``(F,V,...)`` -> ``(F,B,...)`` (-inf without points)."""
        B = len(self.bones)
        if B == 0 or self._order.size == 0:
            return np.full((val.shape[0], B) + val.shape[2:], -np.inf)
        v = val[:, self._order]
        starts = np.minimum(self._starts, v.shape[1] - 1)
        m = np.maximum.reduceat(v, starts, axis=1)
        m[:, ~self._has] = -np.inf
        return m

    def near_frames(self, P: np.ndarray, centers: np.ndarray, radii: np.ndarray,
                    margin: float) -> np.ndarray:
        """Frames where some bone's reach capsule comes within ``margin`` of a sphere, ``(F,) bool``."""
        g = sphere_gaps(P, self.bones, centers, radii, self.reach[:, None])
        return (g.min(axis=(1, 2)) < margin) if g.size else np.zeros(P.shape[0], bool)

    def penetration(self, world: np.ndarray, centers: np.ndarray, radii: np.ndarray,
                    margin: float):
        """Depth of the skin inside every sphere (plus ``margin``), per bone.

        Parameters
        ----------
        world : (F,J,4,4) float
        centers : (F,S,3) float
        radii : (F,S) float
            0 where a sphere is absent.
        margin : float

        Returns
        -------
        depth : (F,B,S) float
            ``max(0, r_s + margin - |x - c_s|)`` over the bone's skinned points ``x``.
        closest : (F,B,S) float
            Parameter along the bone of the deepest point's projection.
        """
        P = world[:, :, 3, :3]
        F, B, S = P.shape[0], len(self.bones), centers.shape[1]
        depth = np.zeros((F, B, S))
        par = np.zeros((F, B, S))
        if B == 0 or S == 0:
            return depth, par
        fr = np.flatnonzero(self.near_frames(P, centers, radii, margin))
        if self._order.size == 0:
            return depth, par
        step = _chunk(self.skin, PENETRATION_CHUNK_BYTES)
        starts = np.minimum(self._starts, self._order.size - 1)
        pad = self._padded_pos()                                              # (B,n_max)
        for k in range(0, len(fr), step):
            f = fr[k:k + step]
            # the bones' points in bone order, point-major (V',...) throughout; the
            # distance is np.linalg.norm's: the squares summed x, y, z in that order
            X = self._points_by_bone(world[f])                                # (V',3,n)
            c = centers[f].transpose(2, 0, 1)                                 # (3,n,S)
            dx = X[:, 0, :, None] - c[0][None]                                # (V',n,S)
            d2 = dx * dx
            dx = X[:, 1, :, None] - c[1][None]
            d2 += dx * dx
            dx = X[:, 2, :, None] - c[2][None]
            d2 += dx * dx
            dv = np.sqrt(d2, out=d2)
            r = radii[f][None]                                                # (1,n,S)
            np.subtract(r + margin, dv, out=dv)
            off = r <= 0
            if off.any():
                dv[:, off[0]] = -np.inf
            m = np.maximum.reduceat(dv, starts, axis=0)                      # (B,n,S)
            m[~self._has] = -np.inf
            m = np.maximum(np.moveaxis(m, 0, 1), 0.0)
            depth[f] = m
            ii, bb, ss = np.nonzero(m > 0)
            if len(ii):       # the deepest point of each (frame, bone, sphere) in contact
                vals = dv[np.maximum(pad[bb], 0), ii[:, None], ss[:, None]]
                vals = np.where(pad[bb] >= 0, vals, -np.inf)
                v = pad[bb, np.argmax(vals, axis=1)]
                A = P[f[ii], self.bones[bb, 0]]
                Bp = P[f[ii], self.bones[bb, 1]]
                _, s_par = segment_distance(X[v, :, ii], A, Bp)
                par[f[ii], bb, ss] = s_par
        return depth, par

    def shifted_depth(self, world: np.ndarray, centers: np.ndarray, radii: np.ndarray,
                      margin: float, reach: float):
        """Each frame's deepest skin inside the spheres moved by ``-s``, as a function of
        ``s``: what a moved stance leaves (:func:`usdlattice.solve.stance.stance_shift`
        tries hundreds of ``s``).

        The skin is skinned once, and only its points within ``reach`` of some sphere's
        clearance (radius plus ``margin``) are kept: for any ``s`` no longer than
        ``reach`` the others cannot be inside. Each kept point's depth is computed as in
        :meth:`penetration`, so the result is its ``depth.max(axis=(1, 2))`` to the bit.

        Parameters
        ----------
        world : (F,J,4,4) float
        centers : (F,S,3) float
        radii : (F,S) float
        margin, reach : float

        Returns
        -------
        callable
            ``depth_of(s)``, ``s`` (3,) float, ``|s| <= reach``: ``(F,)`` float.
        """
        F, S = world.shape[0], centers.shape[1]
        if len(self.bones) == 0 or S == 0 or self._order.size == 0:
            return lambda s: np.zeros(F)
        keep_f, keep_x = [], []
        step = _chunk(self.skin, PENETRATION_CHUNK_BYTES)
        for k in range(0, F, step):
            f = np.arange(k, min(k + step, F))
            X = self._points_by_bone(world[f])                                # (V',3,n)
            c = centers[f].transpose(2, 0, 1)                                 # (3,n,S)
            d2 = np.zeros((X.shape[0], len(f), S))
            for a in range(3):
                dx = X[:, a, :, None] - c[a][None]
                d2 += dx * dx
            r = radii[f]
            near = (np.sqrt(d2) < (r + margin + reach)[None]) & (r > 0)[None]
            v, i = np.nonzero(near.any(axis=2))
            keep_f.append(f[i])
            keep_x.append(X[v, :, i])                                           # (N,3)
        fi = np.concatenate(keep_f)
        X = np.concatenate(keep_x)
        if not fi.size:
            return lambda s: np.zeros(F)
        from scipy.spatial import cKDTree

        # one tree over every frame's points, each frame apart along a fourth axis (more
        # than the points' and the spheres' whole extent), so a query finds its own
        # frame's nearest point; that point's distance is then computed as above
        lo = min(float(X.min()), float(centers.min()))
        hi = max(float(X.max()), float(centers.max()))
        gap = 4.0 * (hi - lo + reach + 1.0)
        tree = cKDTree(np.column_stack([X, fi * gap]))
        ff = np.repeat(np.arange(F), S)
        r = radii.reshape(-1)
        off = r <= 0

        def depth_of(s):
            q = (centers - s).reshape(-1, 3)                                   # (F*S,3)
            _, i = tree.query(np.column_stack([q, ff * gap]))
            x = X[i]
            dx = x[:, 0] - q[:, 0]
            d2 = dx * dx
            dx = x[:, 1] - q[:, 1]
            d2 += dx * dx
            dx = x[:, 2] - q[:, 2]
            d2 += dx * dx
            dv = np.subtract(r + margin, np.sqrt(d2))
            # a frame without kept points (its nearest is another frame's) is clear
            dv[off | (fi[i] != ff)] = -np.inf
            return np.maximum(dv.reshape(F, S).max(axis=1), 0.0)

        return depth_of

    def _padded_pos(self) -> np.ndarray:
        """:meth:`_padded` as positions in ``_order`` (bone order), ``(B, n_max) int``."""
        if getattr(self, "_pad_pos", None) is None:
            pad = self._padded()
            pos = np.full(pad.shape, -1, np.int64)
            B = len(self.bones)
            n = np.bincount(self.vbone[self._order], minlength=B) if B else np.zeros(0, np.int64)
            col = np.arange(pad.shape[1])[None, :]
            ok = col < n[:, None]
            pos[ok] = (self._starts[:, None] + col)[ok]
            self._pad_pos = pos
        return self._pad_pos

    def _padded(self) -> np.ndarray:
        """Point indices of each bone, padded with -1, ``(B, n_max) int``."""
        if getattr(self, "_pad", None) is None:
            B = len(self.bones)
            vb = self.vbone[self._order]
            n = np.bincount(vb, minlength=B) if B else np.zeros(0, np.int64)
            pad = np.full((B, max(int(n.max()) if B else 0, 1)), -1, np.int64)
            col = np.arange(len(vb)) - self._starts[vb]
            pad[vb, col] = self._order
            self._pad = pad
        return self._pad

    def frame_penetration(self, world: np.ndarray, obstacles) -> np.ndarray:
        """Deepest skinned point inside each obstacle per frame, ``(F,S+C)`` meters.

        Exact on every frame the broad phase keeps (the others are 0); capsule obstacles
        (other characters' bones) by point-to-segment distance.
        """
        depth, _ = self.penetration(world, obstacles.centers, obstacles.radii, 0.0)
        out = [depth.max(axis=1) if depth.size else np.zeros((world.shape[0], obstacles.n_spheres))]
        if obstacles.n_capsules:
            F = world.shape[0]
            cd = np.zeros((F, obstacles.n_capsules))
            step = _chunk(self.skin)
            for f0 in range(0, F, step):
                X = self.points(world[f0:f0 + step])
                caps = obstacles.capsules[f0:f0 + step]
                d, _ = segment_distance(X[:, :, None, :], caps[:, None, :, 0], caps[:, None, :, 1])
                cd[f0:f0 + step] = np.maximum(0.0, obstacles.capsule_radii[None, :] -
                                              d.min(axis=1))
            out.append(cd)
        return np.concatenate(out, axis=1)

    def report(self, joints: list) -> dict:
        """The report's ``body`` entry (fitted radii by the bone's child joint name)."""
        names = [str(joints[c]).split("/")[-1] for _, c in self.bones]
        return {"kind": "skin", "meshes": len(self.skin.meshes), "vertices": self.skin.n_points,
                "skinning_methods": sorted(set(self.skin.methods)),
                "blend_shapes": "left out",
                "radius_m_by_bone": {n: round(float(r), 5) for n, r in zip(names, self.radius)
                                     if r > 0},
                "points_skinned": int(self.points_skinned),
                "skinning_s": round(self.seconds, 4)}


def fit_skin(skin: Skin, world: np.ndarray, bones: np.ndarray) -> SkinBody:
    """Fit a :class:`SkinBody` to a motion's rigid bones.

    Parameters
    ----------
    skin : Skin
    world : (F,J,4,4) float
        The source motion's joint world transforms.
    bones : (B,2) int

    Returns
    -------
    SkinBody
    """
    t0 = time.perf_counter()
    bones = np.asarray(bones, dtype=np.int64).reshape(-1, 2)
    P = world[:, :, 3, :3]
    B = len(bones)
    F = world.shape[0]
    sample = np.unique(np.linspace(0, F - 1, min(F, K.SKIN_FIT_FRAMES)).round().astype(np.int64))
    X = skin_points(skin, world[sample])
    vbone = assign_bones(skin, X[0], P[sample[0]], bones)
    radius = np.zeros(B)
    reach = np.zeros(B)
    if B:
        A = P[sample][:, bones[:, 0]]
        Bp = P[sample][:, bones[:, 1]]
        ok = vbone >= 0
        vb = np.where(ok, vbone, 0)
        d, _ = segment_distance(X, A[:, vb], Bp[:, vb])                      # (n,V)
        for b in range(B):
            sel = d[:, ok & (vbone == b)]
            if sel.size:
                radius[b] = float(np.percentile(sel, K.SKIN_RADIUS_PERCENTILE))
                reach[b] = float(sel.max()) * K.SKIN_REACH_FACTOR
    body = SkinBody(skin=skin, bones=bones, vbone=vbone, radius=radius, reach=reach)
    body.seconds = time.perf_counter() - t0
    body.points_skinned = X.shape[0] * X.shape[1]
    return body


__all__ = ["skin_points", "assign_bones", "dominant_joints", "SkinBody", "fit_skin"]


def joint_reach(body: SkinBody, n_joints: int) -> np.ndarray:
    """Body radius at each joint: the largest reach of the bones it ends, ``(J,) float``
    (the largest reach of all for joints that end no bone)."""
    r = np.zeros(n_joints)
    for (a, b), x in zip(body.bones, body.reach):
        r[a] = max(r[a], x)
        r[b] = max(r[b], x)
    if len(body.reach):
        r[r == 0] = float(body.reach.max())
    return r


def skin_penetration(body: SkinBody, world_before: np.ndarray, world_after: np.ndarray,
                     obstacles, before: np.ndarray | None = None,
                     eps: float = K.PEN_FRAME_EPS) -> dict:
    """The skinned mesh's penetration before and after, as in the report.

    Parameters
    ----------
    body : SkinBody
    world_before, world_after : (F,J,4,4) float
    obstacles : usdlattice.types.Obstacles
    before : (F,S+C) float, optional
        ``body.frame_penetration(world_before, obstacles)`` when already known (the
        method measured it), so that it is not skinned again.
    eps : float
        The depth (m) beyond which a frame counts (``PEN_FRAME_EPS`` for the character's
        size: :func:`usdlattice.qa.metrics.frame_eps`, as the capsules' count).

    Returns
    -------
    dict
        ``{"before": {"sum", "max", "frames"}, "after": {...}, "vertices": V}``: per frame and
        obstacle the deepest skinned point (m), summed; the deepest; frames deeper than
        ``eps``.
    """
    from .body import summarize

    if before is None:
        before = body.frame_penetration(world_before, obstacles)
    return {"before": summarize(before, eps),
            "after": summarize(body.frame_penetration(world_after, obstacles), eps),
            "vertices": body.skin.n_points}
