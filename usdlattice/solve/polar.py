"""Polar decomposition of many 3x3 matrices at once: the ARAP local step's rotations.

Scaled Newton iterations in single precision over chunks, an SVD for flipped or
nearly singular matrices.
"""
from __future__ import annotations

import numpy as np

# Polar decomposition: Newton steps on every matrix before the convergence test,
# largest number of steps, stopping tolerance (largest entry change of a step).
_POLAR_FIRST = 3


_POLAR_ITERS = 12


_POLAR_TOL32 = 3e-4


# det(F) / |F|^3 below this: left to the SVD (flipped, or too close to singular)
_POLAR_MIN_DET = 1e-5


# Matrices per chunk of the Newton steps (the working set stays in cache)
POLAR_CHUNK = 12288


def polar(F):
    """Rotational polar factor of a batch of 3x3 matrices.

    For each ``F`` returns the rotation ``R`` (det +1) maximising
    ``trace(R^T F)``, i.e. ``U diag(1, 1, det(U V^T)) V^T`` from ``F = U S V^T``
    (the reflection-corrected factor used by ARAP). Newton's iteration with
    determinant scaling is used for matrices with positive determinant (single
    precision, then one double-precision step: rotations exact to ~1e-12,
    accurate to ~1e-7); flipped or nearly singular ones go through a batched SVD.

    Parameters
    ----------
    F : (m,3,3) float

    Returns
    -------
    R : (m,3,3) float
    """
    F = np.asarray(F, dtype=np.float64)
    P = np.ascontiguousarray(F.transpose(1, 2, 0))
    X = P.astype(np.float32)
    fail = polar32(X, polar_work(X.shape[2]), svd=False)
    # one double-precision step: orthogonal to double precision
    x = X.astype(np.float64)
    y = np.empty_like(x)
    with np.errstate(all="ignore"):
        _newton(x, y, np.empty_like(x), *np.empty((5, x.shape[2])))
    if fail.size:
        y[:, :, fail] = svd_rotation(P[:, :, fail].transpose(2, 0, 1)).transpose(1, 2, 0)
    return np.ascontiguousarray(y.transpose(2, 0, 1))


def polar_work(m):
    """Scratch buffers for :func:`polar32` on ``m`` matrices (one chunk's worth)."""
    size = -(-m // max(1, -(-m // POLAR_CHUNK)))  # balanced chunks
    return (np.empty((3, 3, size), np.float32), np.empty((3, 3, size), np.float32),
            np.empty((5, size), np.float32))


def polar32(X, work, svd=True):
    """In-place polar factor of ``X`` (3,3,m) float32 (matrix ``t`` is ``X[:, :, t]``).

    Scaled Newton ``X <- (g X + X^-T / g) / 2``, ``g = det(X)^(-1/3)``: the first
    :data:`_POLAR_FIRST` steps on every matrix, further steps (up to
    :data:`_POLAR_ITERS`) on those whose last step still moved an entry by more
    than :data:`_POLAR_TOL32`. Accurate to single precision (~1e-7), like
    libigl's ``fit_rotations(..., single_precision=true)``; an exact rotation or
    the identity is reproduced exactly. Flipped or nearly singular matrices and
    any that do not converge are done by the SVD when ``svd``; otherwise their
    indices are returned (their entries are then undefined).
    """
    m = X.shape[2]
    Yb, cofb, sbb = work
    size = Yb.shape[2]
    bad_all, orig_all, act_all = [], [], []
    with np.errstate(all="ignore"):
        # chunks small enough for the caches
        for c0 in range(0, m, size):
            c1 = min(m, c0 + size)
            Xc = X[:, :, c0:c1]
            n = c1 - c0
            src, dst = Xc, Yb[:, :, :n]
            cof, sb = cofb[:, :, :n], sbb[:, :n]
            for k in range(_POLAR_FIRST):
                det = _newton(src, dst, cof, *sb)
                if k == 0:
                    n2 = np.einsum("ijt,ijt->t", src, src)
                    n2 *= np.sqrt(n2)
                    n2 *= _POLAR_MIN_DET
                    bad = ~(det > n2)  # flipped, (nearly) singular or NaN
                    if bad.any():
                        idx = np.flatnonzero(bad)
                        bad_all.append(idx + c0)
                        if svd:
                            orig_all.append(src[:, :, idx].transpose(2, 0, 1))
                        # identity keeps them finite and converged
                        dst[:, :, idx] = np.eye(3, dtype=np.float32)[:, :, None]
                src, dst = dst, src
            # largest change of the last step, per matrix
            np.subtract(src, dst, out=cof)
            np.abs(cof, out=cof)
            ch = cof.max(axis=(0, 1))
            if src is not Xc:
                Xc[...] = src
            act_all.append(np.flatnonzero(~(ch <= _POLAR_TOL32)) + c0)
        bad_idx = np.concatenate(bad_all) if bad_all else None
        orig = np.concatenate(orig_all) if orig_all else None
        act = np.concatenate(act_all)
        slow = None
        if act.size:
            Xa, late = _newton_small(X[:, :, act], _POLAR_ITERS - _POLAR_FIRST)
            X[:, :, act] = Xa
            if late is not None:
                slow = act[late]
    fail = []
    if bad_idx is not None:
        if svd:
            X[:, :, bad_idx] = svd_rotation(orig).transpose(1, 2, 0)
        else:
            fail.append(bad_idx)
    if slow is not None and slow.size:
        if svd:
            # Newton keeps the singular vectors: the iterate has the same polar factor
            Fs = X[:, :, slow].transpose(2, 0, 1).astype(np.float64)
            X[:, :, slow] = svd_rotation(Fs).transpose(1, 2, 0)
        else:
            fail.append(slow)
    return np.unique(np.concatenate(fail)) if fail else np.zeros(0, dtype=np.int64)


def _newton(x, y, cof, t1, t2, det, s1, s2):
    """One scaled Newton polar step ``y = (g x + x^-T / g) / 2`` on (3,3,c) arrays.

    ``cof``, ``t1`` ... are scratch buffers of matching shape; returns ``det(x)``
    (the ``det`` buffer).
    """
    a, b, c = x[0]
    d, e, f = x[1]
    g, h, i = x[2]
    for out, p, q, r, s in ((cof[0, 0], e, i, f, h), (cof[0, 1], f, g, d, i),
                            (cof[0, 2], d, h, e, g), (cof[1, 0], c, h, b, i),
                            (cof[1, 1], a, i, c, g), (cof[1, 2], b, g, a, h),
                            (cof[2, 0], b, f, c, e), (cof[2, 1], c, d, a, f),
                            (cof[2, 2], a, e, b, d)):
        np.multiply(p, q, out=t1)
        np.multiply(r, s, out=t2)
        np.subtract(t1, t2, out=out)
    np.multiply(a, cof[0, 0], out=det)
    np.multiply(b, cof[0, 1], out=t1)
    det += t1
    np.multiply(c, cof[0, 2], out=t1)
    det += t1
    np.cbrt(det, out=t2)       # 1/g
    np.divide(0.5, t2, out=s1)  # g/2
    np.divide(s1, t2, out=s2)   # g^2/2 = 1/(2 g det)
    np.multiply(x, s1, out=y)
    cof *= s2
    y += cof
    return det


def _newton_small(X, steps):
    """Newton steps on a few matrices ``X`` (3,3,k) until all have converged.

    Works on a periodically extended copy (``E[r, c] = X[r % 3, c % 3]``) so that
    a step is a dozen whole-array operations. Returns ``(R, late)``: the
    iterates (3,3,k) and a mask of the ones still moving (None if none).
    """
    k = X.shape[2]
    dt = X.dtype
    E = np.empty((5, 5, k), dt)
    Y = np.empty((5, 5, k), dt)
    c1 = np.empty((3, 3, k), dt)
    c2 = np.empty((3, 3, k), dt)
    det, g, s1, s2 = np.empty((4, k), dt)
    E[:3, :3] = X
    E[3:5, :3] = E[0:2, :3]
    E[:, 3:5] = E[:, 0:2]
    chk = None
    for _ in range(steps):
        np.multiply(E[1:4, 1:4], E[2:5, 2:5], out=c1)
        np.multiply(E[1:4, 2:5], E[2:5, 1:4], out=c2)
        c1 -= c2  # cofactors
        np.multiply(E[0, :3], c1[0], out=c2[0])
        np.sum(c2[0], axis=0, out=det)
        np.cbrt(det, out=g)
        np.divide(0.5, g, out=s1)
        np.divide(s1, g, out=s2)
        np.multiply(E[:3, :3], s1, out=Y[:3, :3])
        c1 *= s2
        Y[:3, :3] += c1
        Y[3:5, :3] = Y[0:2, :3]
        Y[:, 3:5] = Y[:, 0:2]
        np.subtract(Y[:3, :3], E[:3, :3], out=c2)
        np.abs(c2, out=c2)
        chk = c2.max(axis=(0, 1))
        E, Y = Y, E
        if not float(chk.max()) > _POLAR_TOL32:
            return E[:3, :3], None
    return E[:3, :3], ~(chk <= _POLAR_TOL32)


def svd_rotation(F):
    """Reflection-corrected rotation of ``F`` (k,3,3) through the SVD."""
    U, _, Vt = np.linalg.svd(F)
    s = np.sign(np.linalg.det(U @ Vt))
    s[s == 0] = 1.0
    U[:, :, 2] *= s[:, None]
    return U @ Vt
