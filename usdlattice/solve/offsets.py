"""A pose as its source plus per-joint local offsets, and back.

A result's change from its source, read joint by joint in the joints' own frames: each
local rotation's change as a rotation vector and each local translation's change. In
this form a change can be low-passed in time (:mod:`usdlattice.solve.depop`) without
tearing the skeleton: forward kinematics rebuilds the pose, bone lengths and scales
exact.

Conventions: USD row-vector world matrices ``W`` (F,J,4,4). NumPy only.
"""
from __future__ import annotations

import numpy as np

from .limits import quat_exp, quat_log
from .pose import local_from_world, matrix_to_quat, quat_to_matrix, polar


def local_offsets(W_src: np.ndarray, W: np.ndarray, parents: np.ndarray,
                  skel_world: np.ndarray):
    """Each joint's change of local transform from ``W_src`` to ``W``.

    Parameters
    ----------
    W_src, W : (F,J,4,4) float
        World matrices; ``W`` keeps ``W_src``'s local scales (the pose stage does).
    parents : (J,) int
    skel_world : (F,4,4) float

    Returns
    -------
    rot : (F,J,3) float
        Rotation vectors (radians, the joint's own frame) of the local rotation change.
    trans : (F,J,3) float
        Change of the local translation.
    """
    L0 = local_from_world(W_src, skel_world, parents)
    L1 = local_from_world(W, skel_world, parents)
    F, J = W.shape[:2]
    rot = np.zeros((F, J, 3))
    A0, A1 = L0[..., :3, :3], L1[..., :3, :3]
    ch = np.any(np.abs(A1 - A0) > 0, axis=(-1, -2))
    if ch.any():
        D = polar(np.linalg.solve(A0[ch], A1[ch]))   # A1 = A0 @ D (row vectors)
        rot[ch] = quat_log(matrix_to_quat(np.swapaxes(D, -1, -2)))
    return rot, L1[..., 3, :3] - L0[..., 3, :3]


def apply_offsets(W_src: np.ndarray, rot: np.ndarray, trans: np.ndarray, parents: np.ndarray,
                  skel_world: np.ndarray) -> np.ndarray:
    """``W_src`` with each joint's local rotation turned by ``exp(rot)`` and its local
    translation moved by ``trans`` (:func:`local_offsets`' inverse), forward kinematics
    from the root. Joints with no offset on themselves or their ancestors keep ``W_src``
    bit for bit.

    Parameters
    ----------
    W_src : (F,J,4,4) float
    rot, trans : (F,J,3) float
    parents : (J,) int
        Parents come before children.
    skel_world : (F,4,4) float

    Returns
    -------
    (F,J,4,4) float
    """
    F, J = W_src.shape[:2]
    out = W_src.copy()
    L0 = local_from_world(W_src, skel_world, parents)
    moves = np.any(rot != 0, axis=-1) | np.any(trans != 0, axis=-1)
    changed = np.zeros((F, J), bool)
    for j in range(J):
        p = int(parents[j])
        pc = changed[:, p] if p >= 0 else np.zeros(F, bool)
        f = pc | moves[:, j]
        if not f.any():
            continue
        Lj = L0[f, j].copy()
        m = moves[f, j]
        if m.any():
            idx = np.flatnonzero(f)[m]
            Dn = np.swapaxes(quat_to_matrix(quat_exp(rot[idx, j])), -1, -2)
            Lm = Lj[m]
            Lm[:, :3, :3] = Lm[:, :3, :3] @ Dn
            Lm[:, 3, :3] += trans[idx, j]
            Lj[m] = Lm
        parentW = out[f, p] if p >= 0 else skel_world[f]
        out[f, j] = Lj @ parentW
        changed[f, j] = True
    return out


__all__ = ["local_offsets", "apply_offsets"]
