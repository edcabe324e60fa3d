"""Pose stage: refit joint rotations to moved joint positions, root to leaf.

Conventions: USD row-vector matrices (``p' = p @ M``); a world matrix's upper 3x3
``M3`` equals ``A.T`` where ``A`` maps joint-local vectors to world vectors
(column convention). A world-space rotation ``R`` (column convention) applied to a
joint gives ``A' = R @ A``, i.e. ``M3' = M3 @ R.T``.

All loops are over joints; every operation is vectorised over frames.
"""
from __future__ import annotations

import numpy as np

from usdlattice.constants import ZERO_BONE

#: Several children are aimed about the joint's own moved position (not where it landed).
AIM_FROM_TARGET = True


# --------------------------------------------------------------------------- quaternions
def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (column convention) of unit quaternions.

    Parameters
    ----------
    q : (...,4) float
        (w, x, y, z); normalised here.

    Returns
    -------
    R : (...,3,3) float
    """
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) of rotation matrices (column convention), ``(...,4)``."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    q = np.empty(R.shape[:-2] + (4,))
    cands = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cands, axis=-1)
    # case tr largest
    s = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2
    q0 = np.stack([0.25 * s, (R[..., 2, 1] - R[..., 1, 2]) / s, (R[..., 0, 2] - R[..., 2, 0]) / s,
                   (R[..., 1, 0] - R[..., 0, 1]) / s], -1)
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2
    q1 = np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s, 0.25 * s, (R[..., 0, 1] + R[..., 1, 0]) / s,
                   (R[..., 0, 2] + R[..., 2, 0]) / s], -1)
    s = np.sqrt(np.maximum(1.0 + m11 - m00 - m22, 1e-300)) * 2
    q2 = np.stack([(R[..., 0, 2] - R[..., 2, 0]) / s, (R[..., 0, 1] + R[..., 1, 0]) / s, 0.25 * s,
                   (R[..., 1, 2] + R[..., 2, 1]) / s], -1)
    s = np.sqrt(np.maximum(1.0 + m22 - m00 - m11, 1e-300)) * 2
    q3 = np.stack([(R[..., 1, 0] - R[..., 0, 1]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s,
                   (R[..., 1, 2] + R[..., 2, 1]) / s, 0.25 * s], -1)
    q = np.choose(k[..., None], [q0, q1, q2, q3])
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    return q


# --------------------------------------------------------------------------- transforms
def compose(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Row-vector local matrices from translation, rotation and scale (scale, rotate, translate).

    Parameters
    ----------
    t : (...,3) float
    q : (...,4) float
        (w, x, y, z)
    s : (...,3) float

    Returns
    -------
    M : (...,4,4) float
    """
    M = np.zeros(t.shape[:-1] + (4, 4))
    M[..., :3, :3] = s[..., :, None] * np.swapaxes(quat_to_matrix(q), -1, -2)
    M[..., 3, :3] = t
    M[..., 3, 3] = 1.0
    return M


def polar(M: np.ndarray, return_singular_values: bool = False):
    """Nearest rotation to each 3x3 matrix (SVD, reflection removed), ``(...,3,3)``.

    With ``return_singular_values`` also returns the singular values ``(...,3)``.
    """
    U, S, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U) * np.linalg.det(Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    R = U @ Vt
    return (R, S) if return_singular_values else R


def rotation_from_local(M: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Rotation quaternion of local matrices with known scales.

    Parameters
    ----------
    M : (...,4,4) float
        Row-vector local matrices ``diag(s) @ R.T`` in the upper 3x3.
    s : (...,3) float
        Scales (may be negative).

    Returns
    -------
    q : (...,4) float
    """
    Rt = M[..., :3, :3] / np.where(np.abs(s) > 1e-12, s, 1.0)[..., :, None]
    R = polar(np.swapaxes(Rt, -1, -2))
    return matrix_to_quat(R)


def local_from_world(W: np.ndarray, skel_world: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Joint-local matrices from world matrices.

    Parameters
    ----------
    W : (F,J,4,4) float
    skel_world : (F,4,4) float
    parents : (J,) int

    Returns
    -------
    L : (F,J,4,4) float
        ``W[j] = L[j] @ W[parent]`` (``skel_world`` for roots).
    """
    parents = np.asarray(parents)
    # each parent's inverse once (joints that share a parent share it)
    up, idx = np.unique(parents, return_inverse=True)
    P = np.where(up[None, :, None, None] >= 0, W[:, np.maximum(up, 0)], skel_world[:, None])
    return W @ np.linalg.inv(P)[:, idx.reshape(-1)]


# --------------------------------------------------------------------------- rotations
def swing(u: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Minimal rotations taking directions ``u`` to ``w`` (column convention).

    Parameters
    ----------
    u, w : (F,3) float
        Need not be unit; zero vectors give the identity.

    Returns
    -------
    R : (F,3,3) float
    """
    return _quat_matrix(*_swing_quat(u, w))


def _swing_quat(u, w):
    """Quaternions ``(a, v)`` (not normalised) of :func:`swing`."""
    u = np.asarray(u, dtype=float)
    w = np.asarray(w, dtype=float)
    uu = np.einsum("fi,fi->f", u, u)
    ww = np.einsum("fi,fi->f", w, w)
    s = np.sqrt(uu * ww)
    # half-way quaternion q = (|u||w| + u.w, u x w), not normalised
    a = s + np.einsum("fi,fi->f", u, w)
    v = _cross(u, w)
    bad = (uu <= 1e-24) | (ww <= 1e-24)
    opp = a <= 1e-9 * s
    if np.any(bad) or np.any(opp):
        opp &= ~bad
        a = a.copy()
        a[bad] = 1.0
        v[bad] = 0.0
        if np.any(opp):
            # 180 degrees about an axis perpendicular to u
            ua = u[opp] / np.sqrt(uu[opp])[:, None]
            ax = np.cross(ua, np.array([1.0, 0, 0]))
            small = np.linalg.norm(ax, axis=-1) < 1e-6
            ax[small] = np.cross(ua[small], np.array([0, 1.0, 0]))
            a[opp] = 0.0
            v[opp] = ax
    return a, v


def _cross(u, w):
    """Row-wise cross product of (N,3) arrays (faster than ``np.cross`` for small N)."""
    out = np.empty(np.broadcast_shapes(u.shape, w.shape))
    np.multiply(u[..., 1], w[..., 2], out=out[..., 0])
    out[..., 0] -= u[..., 2] * w[..., 1]
    np.multiply(u[..., 2], w[..., 0], out=out[..., 1])
    out[..., 1] -= u[..., 0] * w[..., 2]
    np.multiply(u[..., 0], w[..., 1], out=out[..., 2])
    out[..., 2] -= u[..., 1] * w[..., 0]
    return out


def _quat_matrix(a, v):
    """Rotation matrices of quaternions ``(a, v)`` (scalar, vector part), not normalised.

    ``R = I + k (a [v]x + [v]x^2)`` with ``k = 2 / |q|^2``, entry by entry.
    """
    x, y, z = v[:, 0], v[:, 1], v[:, 2]
    k = 2.0 / (a * a + x * x + y * y + z * z)
    kx, ky, kz = k * x, k * y, k * z
    xx, yy, zz = kx * x, ky * y, kz * z
    xy, xz, yz = kx * y, kx * z, ky * z
    ax, ay, az = kx * a, ky * a, kz * a
    R = np.empty((len(a), 3, 3))
    R[:, 0, 0] = 1.0 - (yy + zz)
    R[:, 1, 1] = 1.0 - (xx + zz)
    R[:, 2, 2] = 1.0 - (xx + yy)
    np.subtract(xy, az, out=R[:, 0, 1])
    np.add(xy, az, out=R[:, 1, 0])
    np.add(xz, ay, out=R[:, 0, 2])
    np.subtract(xz, ay, out=R[:, 2, 0])
    np.subtract(yz, ax, out=R[:, 1, 2])
    np.add(yz, ax, out=R[:, 2, 1])
    return R


def _best_rotation(H):
    """Rotations ``R`` maximising ``trace(R^T H)``; see :func:`_best_quat`.

    Returns
    -------
    R : (N,3,3) float
    degenerate : (N,) bool
    """
    a, v, degenerate = _best_quat(H)
    return _quat_matrix(a, v), degenerate


def _best_quat(H):
    """Rotations maximising ``trace(R^T H)`` for a batch of 3x3 ``H`` (rank >= 2),
    as quaternions ``(a, v)`` (scalar and vector part, not normalised).

    Horn's quaternion method: ``R`` is the rotation of the unit quaternion that
    is the dominant eigenvector of the symmetric, trace-free 4x4 matrix ``K(H)``
    (eigenvalues ``s1 + s2 + s3`` ... in the singular values). The eigenvalue
    comes from Halley's iteration on the characteristic polynomial from an upper
    bound, the eigenvector from the polynomial's cofactor ``g(K)``. Same result
    as :func:`polar` (reflection removed), without a batched SVD.

    Returns
    -------
    a : (N,) float
    v : (N,3) float
    degenerate : (N,) bool
        Rank below 2 (second singular value below about 1e-6 of the first):
        the rotation is then not unique.
    """
    N = len(H)
    h = H.reshape(N, 9)
    tr = h[:, 0] + h[:, 4] + h[:, 8]
    K = np.empty((N, 4, 4))
    K[:, 0, 0] = tr
    K[:, 0, 1] = K[:, 1, 0] = h[:, 7] - h[:, 5]
    K[:, 0, 2] = K[:, 2, 0] = h[:, 2] - h[:, 6]
    K[:, 0, 3] = K[:, 3, 0] = h[:, 3] - h[:, 1]
    np.add(H, np.swapaxes(H, -1, -2), out=K[:, 1:, 1:])
    Kd = K.reshape(N, 16)[:, ::5]  # diagonal view
    Kd[:, 1:] -= tr[:, None]
    K2 = K @ K
    K3 = K2 @ K
    # power sums of the eigenvalues (K symmetric) and, by Newton's identities,
    # P(l) = det(l I - K) = l^4 + e2 l^2 - e3 l + e4
    p2 = np.einsum("nij,nij->n", K, K)
    p3 = np.einsum("nij,nij->n", K2, K)
    p4 = np.einsum("nij,nij->n", K2, K2)
    e2 = -0.5 * p2
    e3 = p3 / 3.0
    e4 = 0.25 * (0.5 * p2 * p2 - p4)
    # |H|_F^2 = p2 / 4; |cof H|_F^2 = e2(s^2) = (p4 - p2^2 / 4) / 16 ~ s1^2 s2^2
    n2 = 0.25 * p2
    degenerate = ~(p4 - 0.25 * p2 * p2 > 16e-12 * n2 * n2)
    lam = np.sqrt(3.0 * n2)  # >= s1 + s2 + s3 >= largest eigenvalue
    for _ in range(30):
        l2 = lam * lam
        f0 = (l2 + e2) * l2 - e3 * lam + e4
        f1 = (4.0 * l2 + 2.0 * e2) * lam - e3
        f2 = 12.0 * l2 + 2.0 * e2
        den = 2.0 * f1 * f1 - f0 * f2
        step = np.divide(2.0 * f0 * f1, den, out=np.zeros(N), where=den > 0)
        lam -= step
        if not float(np.abs(step).max()) > 1e-15 * float(lam.max()):
            break
    # g(K) = P(K) / (K - lam I) = K^3 + lam K^2 + (lam^2 + e2) K + (lam^3 + e2 lam - e3) I
    # is a multiple of q q^T
    G = K3
    G += lam[:, None, None] * K2
    G += (lam * lam + e2)[:, None, None] * K
    Gd = G.reshape(N, 16)[:, ::5]
    Gd += (lam * (lam * lam + e2) - e3)[:, None]
    j = np.argmax(np.abs(Gd), axis=1)
    q = G[np.arange(N), :, j]
    return q[:, 0], q[:, 1:], degenerate


def kabsch(U: np.ndarray, W: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Best-fit rotations taking vector sets ``U`` to ``W`` (column convention).

    Parameters
    ----------
    U, W : (F,n,3) float
    weights : (n,) float, optional

    Returns
    -------
    R : (F,3,3) float
        Minimises ``sum_i w_i |R u_i - w_i|^2``; the orthonormalised form of the
        paper's eq. 4-6.
    """
    wts = np.ones(U.shape[1]) if weights is None else weights
    H = np.einsum("n,fni,fnj->fij", wts, W, U)
    return polar(H)


class RefitPlan:
    """Precomputed structure of the refit for one skeleton (joint levels, aims).

    Parameters
    ----------
    P : (F,J,3) float
        Source joint positions.
    parents : (J,) int
        Parents come before children.
    chained : (J,) bool
    animated : (J,) bool, optional
    """

    def __init__(self, P, parents, chained, animated=None):
        J = len(parents)
        self.parents = np.asarray(parents)
        self.chained = np.asarray(chained, bool)
        self.animated = np.ones(J, bool) if animated is None else np.asarray(animated, bool)
        depth = np.zeros(J, np.int64)
        for j, p in enumerate(parents):
            depth[j] = depth[p] + 1 if p >= 0 else 0
        children = [[] for _ in range(J)]
        for j, p in enumerate(parents):
            if p >= 0:
                children[p].append(j)
        self.levels = []
        for d in range(int(depth.max()) + 1 if J else 0):
            js = np.flatnonzero(depth == d)
            aims = {j: [c for c in children[j] if self.chained[c]
                        and np.linalg.norm(P[:, c] - P[:, j], axis=-1).mean() > ZERO_BONE]
                    for j in js}
            single = np.array([j for j in js if self.animated[j] and len(aims[j]) == 1], np.int64)
            single_c = np.array([aims[j][0] for j in single], np.int64)
            multi = [j for j in js if self.animated[j] and len(aims[j]) > 1]
            inherit = np.array([j for j in js if not (self.animated[j] and aims[j])], np.int64)
            n = max((len(aims[j]) for j in multi), default=0)
            multi_c = np.zeros((len(multi), n), np.int64)
            multi_w = np.zeros((len(multi), n))
            for i, j in enumerate(multi):
                cs = aims[j]
                multi_c[i, :len(cs)] = cs
                L = np.array([np.linalg.norm(P[:, c] - P[:, j], axis=-1).mean() for c in cs])
                multi_w[i, :len(cs)] = 1.0 / np.maximum(L, ZERO_BONE)
            # a joint the animation does not drive keeps its source local transform (an
            # override cannot change it): it hangs from its parent like a rigid child, or
            # stays where it was at the root
            hang = (self.chained[js] | ~self.animated[js]) & (self.parents[js] >= 0)
            ch, free = js[hang], js[~hang]
            keep = free[~self.animated[free]]
            self.levels.append((ch, free, single, single_c, np.array(multi, np.int64), multi_c,
                                multi_w, inherit, keep))

    def solve(self, world, Q):
        """Refit; see :func:`refit`.

        Works joint-major (``[joint, frame, ...]``) so that gathering the joints
        of a level copies contiguous blocks, and keeps the transposed world-space
        rotations ``T = dR^T`` (row-vector form, ``dR v = v T``) so that every
        batched 3x3 product has contiguous operands (numpy's small-matrix
        ``matmul`` is several times slower on transposed views).
        """
        F, J = world.shape[:2]
        Pj = np.ascontiguousarray(world[:, :, 3, :3].transpose(1, 0, 2))  # (J,F,3)
        Qj = np.ascontiguousarray(np.asarray(Q, dtype=float).transpose(1, 0, 2))
        par = np.where(self.parents >= 0, self.parents, J)   # slot J holds the identity
        D = Pj - Pj[np.maximum(self.parents, 0)]             # bone vectors (0 at roots)
        T = np.empty((J + 1, F, 3, 3))
        T[J] = np.eye(3)
        newP = np.empty((J, F, 3))
        for ch, free, single, single_c, multi, multi_c, multi_w, inherit, keep in self.levels:
            if ch.size:
                pp = par[ch]
                newP[ch] = newP[pp] + np.einsum("nfj,nfji->nfi", D[ch], T[pp])
            if free.size:
                newP[free] = Qj[free]
            if keep.size:
                newP[keep] = Pj[keep]
            if inherit.size:
                T[inherit] = T[par[inherit]]
            if single.size:
                Tp = T[par[single]]
                u = np.einsum("nfj,nfji->nfi", D[single_c], Tp)
                w = Qj[single_c] - newP[single]
                a, v = _swing_quat(u.reshape(-1, 3), w.reshape(-1, 3))
                T[single] = Tp @ _quat_matrix(-a, v).reshape(Tp.shape)  # (Rs dR)^T
            if multi.size:
                Tp = T[par[multi]]                                   # (n,F,3,3)
                U = np.einsum("cnfj,nfji->nfci", D[multi_c.T], Tp)  # (n,F,k,3)
                # the moved bones about the joint's own target: the joint's drift from it
                # is not the field's turn
                Wv = Qj[multi_c.T] - (Qj[multi] if AIM_FROM_TARGET else newP[multi])[None]
                Wv = Wv.transpose(1, 2, 0, 3) * multi_w[:, None, :, None]
                H = np.swapaxes(Wv, -1, -2) @ U                     # (n,F,3,3)
                a, v, degenerate = _best_quat(H.reshape(-1, 3, 3))
                if np.any(degenerate):
                    on = (multi_w > 0)[:, None, :, None]
                    a2, v2 = _swing_quat((U * on).sum(2).reshape(-1, 3),
                                         (Wv * on).sum(2).reshape(-1, 3))
                    a = np.where(degenerate, a2, a)
                    v = np.where(degenerate[:, None], v2, v)
                T[multi] = Tp @ _quat_matrix(-a, v).reshape(Tp.shape)
        W = np.empty_like(world)
        W[:, :, :, 3] = world[:, :, :, 3]
        np.matmul(world[:, :, :3, :3], T[:J].transpose(1, 0, 2, 3), out=W[:, :, :3, :3])
        W[:, :, 3, :3] = newP.transpose(1, 0, 2)
        return W


def refit(world: np.ndarray, Q: np.ndarray, parents: np.ndarray, chained: np.ndarray,
          animated: np.ndarray | None = None, plan: RefitPlan | None = None,
          limits=None) -> np.ndarray:
    """Refit world joint transforms to moved joint positions.

    Root to leaf: a free joint (a root, or a joint whose distance to its parent
    varies) goes to its moved position; a chained joint hangs from its refit parent
    with its source bone vector, so bone lengths stay exact. Each joint is then
    rotated so its child bones aim at the moved children: the minimal swing on top
    of the parent's rotation for one child (eq. 3), a best-fit rotation for several
    (eq. 4-6, orthonormalised by SVD). Scales, including negative ones, are kept.
    Joints the animation does not drive keep their local rotation. Work is
    vectorised over frames and over the joints of one tree level.

    Parameters
    ----------
    world : (F,J,4,4) float
        Source world matrices (meters).
    Q : (F,J,3) float
        Moved joint positions.
    parents : (J,) int
        Parents come before children.
    chained : (J,) bool
        See :func:`usdlattice.solve.body.joint_classes`.
    animated : (J,) bool, optional
        Joints the animation drives; the others keep their source local transform
        (rotation and translation: an override of the animation cannot change them).
    plan : RefitPlan, optional
        Reuse a precomputed plan (same skeleton and source).
    limits : usdlattice.solve.limits.Limits, optional
        Joint limits the refit pose must obey (hinge side, twist, range of motion): a
        target out of reach within them is left short.

    Returns
    -------
    W : (F,J,4,4) float
    """
    if plan is None:
        plan = RefitPlan(world[:, :, 3, :3], parents, chained, animated)
    W = plan.solve(world, Q)
    return W if limits is None else limits.apply(W)


def decompose(M: np.ndarray):
    """Translation, rotation and scale of row-vector matrices with positive-determinant
    rotation; the sign of a reflection goes to the first scale axis.

    Returns
    -------
    t : (...,3) float
    q : (...,4) float
    s : (...,3) float
    """
    M = np.asarray(M, dtype=float)
    t = M[..., 3, :3].copy()
    L = M[..., :3, :3]
    s = np.linalg.norm(L, axis=-1)
    det = np.linalg.det(L)
    s[..., 0] *= np.where(det < 0, -1.0, 1.0)
    q = rotation_from_local(M, s)
    return t, q, s
