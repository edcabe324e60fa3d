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


def polar(M: np.ndarray) -> np.ndarray:
    """Nearest rotation to each 3x3 matrix (SVD, reflection removed), ``(...,3,3)``."""
    U, _, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    U = U.copy()
    U[..., :, 2] *= d[..., None]
    return U @ Vt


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
    nu = np.linalg.norm(u, axis=-1, keepdims=True)
    nw = np.linalg.norm(w, axis=-1, keepdims=True)
    ok = (nu[:, 0] > 1e-12) & (nw[:, 0] > 1e-12)
    a = u / np.where(nu > 1e-12, nu, 1.0)
    b = w / np.where(nw > 1e-12, nw, 1.0)
    v = np.cross(a, b)
    c = np.einsum("fi,fi->f", a, b)
    R = np.broadcast_to(np.eye(3), (len(u), 3, 3)).copy()
    # Rodrigues in the stable form R = I + [v]x + [v]x^2 / (1 + c), for c > -1 + eps
    near_opp = c < -1 + 1e-9
    K = np.zeros((len(u), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = v[:, 2], -v[:, 1], v[:, 0]
    denom = np.where(near_opp, 1.0, 1.0 + c)
    Rr = np.eye(3) + K + (K @ K) / denom[:, None, None]
    if np.any(near_opp):
        # 180 degrees about any axis perpendicular to a
        ax = np.cross(a, np.array([1.0, 0, 0]))
        small = np.linalg.norm(ax, axis=-1) < 1e-6
        ax[small] = np.cross(a[small], np.array([0, 1.0, 0]))
        ax /= np.linalg.norm(ax, axis=-1, keepdims=True)
        Rflip = 2 * ax[:, :, None] * ax[:, None, :] - np.eye(3)
        Rr = np.where(near_opp[:, None, None], Rflip, Rr)
    R[ok] = Rr[ok]
    return R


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


def refit(world: np.ndarray, Q: np.ndarray, parents: np.ndarray, chained: np.ndarray,
          animated: np.ndarray | None = None) -> np.ndarray:
    """Refit world joint transforms to moved joint positions.

    Root to leaf: a free joint (a root, or a joint whose distance to its parent
    varies) goes to its moved position; a chained joint hangs from its refit parent
    with its source bone vector, so bone lengths stay exact. Each joint is then
    rotated so its child bones aim at the moved children: the minimal swing on top
    of the parent's rotation for one child (eq. 3), a best-fit rotation for several
    (eq. 4-6). Scales, including negative ones, are kept.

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

    Returns
    -------
    W : (F,J,4,4) float
    """
    F, J = world.shape[:2]
    P = world[:, :, 3, :3]
    if animated is None:
        animated = np.ones(J, bool)
    children = [[] for _ in range(J)]
    for j, p in enumerate(parents):
        if p >= 0:
            children[p].append(j)
    dR = np.empty((F, J, 3, 3))
    newP = np.empty((F, J, 3))
    eye = np.broadcast_to(np.eye(3), (F, 3, 3))
    for j in range(J):
        p = parents[j]
        Rp = dR[:, p] if p >= 0 else eye
        if p >= 0 and chained[j]:
            newP[:, j] = newP[:, p] + np.einsum("fij,fj->fi", Rp, P[:, j] - P[:, p])
        else:
            newP[:, j] = Q[:, j]
        aims = [c for c in children[j] if chained[c]
                and np.linalg.norm(P[:, c] - P[:, j], axis=-1).mean() > ZERO_BONE]
        if not animated[j] or not aims:
            dR[:, j] = Rp
            continue
        Uv = np.stack([P[:, c] - P[:, j] for c in aims], axis=1)        # (F,n,3)
        Wv = np.stack([Q[:, c] - newP[:, j] for c in aims], axis=1)
        Uvp = np.einsum("fij,fnj->fni", Rp, Uv)
        if len(aims) == 1:
            dR[:, j] = swing(Uvp[:, 0], Wv[:, 0]) @ Rp
        else:
            # best fit; fall back to a swing of the summed direction when the child
            # bones are (nearly) collinear and the fit is ill-posed
            lengths = np.linalg.norm(Uv, axis=-1).mean(axis=0)
            R = kabsch(Uvp, Wv, 1.0 / np.maximum(lengths, ZERO_BONE))
            H = np.einsum("fni,fnj->fij", Wv, Uvp)
            sv = np.linalg.svd(H, compute_uv=False)
            degenerate = sv[:, 1] < 1e-6 * np.maximum(sv[:, 0], 1e-12)
            if np.any(degenerate):
                Rs = swing(Uvp.sum(axis=1), Wv.sum(axis=1))
                R = np.where(degenerate[:, None, None], Rs, R)
            dR[:, j] = R @ Rp
    W = world.copy()
    W[:, :, :3, :3] = world[:, :, :3, :3] @ np.swapaxes(dR, -1, -2)
    W[:, :, 3, :3] = newP
    return W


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
