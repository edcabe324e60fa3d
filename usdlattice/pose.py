"""Pose stage: refit joint rotations to moved joint positions, root to leaf.

Conventions: USD row-vector matrices (``p' = p @ M``); a world matrix's upper 3x3
``M3`` equals ``A.T`` where ``A`` maps joint-local vectors to world vectors
(column convention). A world-space rotation ``R`` (column convention) applied to a
joint gives ``A' = R @ A``, i.e. ``M3' = M3 @ R.T``.

All loops are over joints; every operation is vectorised over frames.
"""
from __future__ import annotations

import numpy as np

from .constants import ZERO_BONE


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
    P = np.where(parents[None, :, None, None] >= 0, W[:, np.maximum(parents, 0)],
                 skel_world[:, None])
    return W @ np.linalg.inv(P)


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
    nu = np.sqrt(np.einsum("fi,fi->f", u, u))
    nw = np.sqrt(np.einsum("fi,fi->f", w, w))
    s = nu * nw
    c = np.einsum("fi,fi->f", u, w)
    v = np.cross(u, w)
    # half-way quaternion: q = (|u||w| + u.w, u x w), normalised
    q = np.empty((len(u), 4))
    q[:, 0] = s + c
    q[:, 1:] = v
    bad = (nu <= 1e-12) | (nw <= 1e-12)
    opp = ~bad & (q[:, 0] <= 1e-9 * np.maximum(s, 1e-300))
    if np.any(bad):
        q[bad] = (1.0, 0.0, 0.0, 0.0)
    if np.any(opp):
        # 180 degrees about an axis perpendicular to u
        a = u[opp] / nu[opp, None]
        ax = np.cross(a, np.array([1.0, 0, 0]))
        small = np.linalg.norm(ax, axis=-1) < 1e-6
        ax[small] = np.cross(a[small], np.array([0, 1.0, 0]))
        q[opp, 0] = 0.0
        q[opp, 1:] = ax
    return quat_to_matrix(q)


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
            ch = js[self.chained[js] & (self.parents[js] >= 0)]
            free = js[~(self.chained[js] & (self.parents[js] >= 0))]
            self.levels.append((ch, free, single, single_c, np.array(multi, np.int64), multi_c,
                                multi_w, inherit))

    def solve(self, world, Q):
        """Refit; see :func:`refit`."""
        F, J = world.shape[:2]
        P = world[:, :, 3, :3]
        par = np.where(self.parents >= 0, self.parents, J)   # slot J holds the identity
        dR = np.empty((F, J + 1, 3, 3))
        dR[:, J] = np.eye(3)
        newP = np.empty((F, J, 3))
        for ch, free, single, single_c, multi, multi_c, multi_w, inherit in self.levels:
            if ch.size:
                pp = par[ch]
                newP[:, ch] = newP[:, pp] + np.einsum("fnij,fnj->fni", dR[:, pp], P[:, ch] - P[:, pp])
            if free.size:
                newP[:, free] = Q[:, free]
            if inherit.size:
                dR[:, inherit] = dR[:, par[inherit]]
            if single.size:
                Rp = dR[:, par[single]]
                u = np.einsum("fnij,fnj->fni", Rp, P[:, single_c] - P[:, single])
                w = Q[:, single_c] - newP[:, single]
                Rs = swing(u.reshape(-1, 3), w.reshape(-1, 3)).reshape(F, len(single), 3, 3)
                dR[:, single] = Rs @ Rp
            if multi.size:
                Rp = dR[:, par[multi]]
                U = (P[:, multi_c] - P[:, multi][:, :, None]) @ np.swapaxes(Rp, -1, -2)
                Wv = Q[:, multi_c] - newP[:, multi][:, :, None]
                H = np.swapaxes(Wv * multi_w[None, :, :, None], -1, -2) @ U
                Rk, sv = polar(H, return_singular_values=True)
                degenerate = sv[..., 1] < 1e-6 * np.maximum(sv[..., 0], 1e-12)
                if np.any(degenerate):
                    n = len(multi)
                    Rs = swing((U * (multi_w > 0)[None, :, :, None]).sum(2).reshape(-1, 3),
                               (Wv * (multi_w > 0)[None, :, :, None]).sum(2).reshape(-1, 3))
                    Rk = np.where(degenerate[..., None, None], Rs.reshape(F, n, 3, 3), Rk)
                dR[:, multi] = Rk @ Rp
        W = world.copy()
        W[:, :, :3, :3] = world[:, :, :3, :3] @ np.swapaxes(dR[:, :J], -1, -2)
        W[:, :, 3, :3] = newP
        return W


def refit(world: np.ndarray, Q: np.ndarray, parents: np.ndarray, chained: np.ndarray,
          animated: np.ndarray | None = None, plan: RefitPlan | None = None) -> np.ndarray:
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
        See :func:`usdlattice.body.joint_classes`.
    animated : (J,) bool, optional
        Joints the animation drives; others keep their local rotation.
    plan : RefitPlan, optional
        Reuse a precomputed plan (same skeleton and source).

    Returns
    -------
    W : (F,J,4,4) float
    """
    if plan is None:
        plan = RefitPlan(world[:, :, 3, :3], parents, chained, animated)
    return plan.solve(world, Q)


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
