"""Factorisations of the ARAP global step's matrix (the cotangent Laplacian on free vertices).

A band Cholesky for small lattices (LAPACK ``pbtrf``), a multifrontal Cholesky on a
geometric nested dissection in single precision with one step of iterative refinement
for large ones, SuperLU for meshes that are not grids; OpenBLAS thread control.
Each factor: ``solve(b) -> x`` for ``(n,3)`` right-hand sides.
"""
from __future__ import annotations

from contextlib import contextmanager
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from scipy.linalg import blas, lapack

# BLAS threads inside the solver (oversubscribed OpenBLAS threads are very slow).
BLAS_THREADS = 1


# Nested dissection: boxes with at most this many vertices are dense leaves.
_LEAF = 160


# A single-precision factor whose relative error on a smooth vector exceeds this
# (cond(A) eps_32 too large) is redone in double precision.
REFINE_TOL = 1e-3


# ... checked on lattices with a longer side or more free vertices than this (or
# uneven spacings): cond(A) grows with the square of the extent (the relative
# error is ~1e-4 at 60 cells)
CHECK_EXTENT = 64


CHECK_ABOVE = 200_000


@contextmanager

def blas_threads(k):
    """Temporarily limit the OpenBLAS copies bundled with NumPy and SciPy to ``k`` threads.

    A no-op where they cannot be found (other BLAS builds).
    """
    libs = _openblas()
    old = []
    for get, set_ in libs:
        try:
            old.append((set_, int(get())))
            set_(int(k))
        except Exception:  # noqa: BLE001 - best effort only
            pass
    try:
        yield
    finally:
        for set_, n in old:
            set_(n)


_OPENBLAS = []


def _openblas():
    """(get_num_threads, set_num_threads) of the bundled OpenBLAS libraries."""
    if not _OPENBLAS:
        found = []
        try:
            import ctypes
            import glob
            import os

            import scipy

            base = os.path.dirname(os.path.dirname(scipy.__file__))
            names = [("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
                     ("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_")]
            for pattern in ("scipy.libs", "numpy.libs"):
                for path in glob.glob(os.path.join(base, pattern, "libscipy_openblas*.so*")):
                    lib = ctypes.CDLL(path)
                    for g, st in names:
                        if hasattr(lib, g) and hasattr(lib, st):
                            found.append((getattr(lib, g), getattr(lib, st)))
                            break
        except (OSError, ImportError):
            pass
        _OPENBLAS.append(found)
    return _OPENBLAS[0]


class SuperLU:
    """Fallback factorisation for meshes that are not grids (double precision)."""

    def __init__(self, A):
        from scipy.sparse.linalg import splu

        self._lu = splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                        options={"SymmetricMode": True})

    def update(self, x, b):
        """``x <- A^-1 b`` (in place)."""
        x[...] = self._lu.solve(np.asarray(b, dtype=np.float64))


class Banded:
    """Banded Cholesky (LAPACK ``pbtrf``, double precision) of a small stencil matrix.

    Parameters
    ----------
    i, j : (e,) int
        Off-diagonal entries ``A[i, j] = A[j, i] = v`` (each pair once).
    v : (e,) float
    d : (f,) float
        Diagonal.
    """

    def __init__(self, i, j, v, d):
        lo, hi = np.minimum(i, j), np.maximum(i, j)
        kd = int((hi - lo).max()) if len(lo) else 0
        ab = np.zeros((kd + 1, len(d)), order="F")
        ab[0] = d
        ab[hi - lo, lo] = v
        self._c, info = lapack.dpbtrf(ab, lower=1, overwrite_ab=1)
        if info != 0:
            raise np.linalg.LinAlgError("ARAP system is not positive definite")

    def update(self, x, b):
        """``x <- A^-1 b`` (in place; no copy when ``x`` is Fortran-ordered)."""
        np.copyto(x, b)
        y, info = lapack.dpbtrs(self._c, x, lower=1, overwrite_b=1)
        if y is not x:
            x[...] = y


class Refined:
    """Single-precision grid Cholesky with double-precision residuals.

    ``update(x, b)`` replaces ``x`` by ``x + L^-T L^-1 (b - A x)``: one step of
    iterative refinement from the previous iterate. With ``check`` the factor is
    tried once on a smooth vector (the rest positions ``x0``): if its relative
    error exceeds :data:`REFINE_TOL` (``cond(A) eps_32`` too large), it is redone
    in double precision.
    """

    def __init__(self, chol, A, x0, dtype=np.float32, check=True):
        self.chol, self.A = chol, A
        self.dtype = np.dtype(dtype)
        self.chol.factor(A, self.dtype)
        if self.dtype != np.float64 and check:
            x0 = x0 - x0.mean(axis=0)
            y = np.array(A @ x0, dtype=self.dtype)
            self.chol.solve(y)
            scale = float(np.abs(x0).max())
            if not float(np.abs(y - x0).max()) <= REFINE_TOL * scale:
                self.dtype = np.dtype(np.float64)
                self.chol.factor(A, self.dtype)

    def update(self, x, b):
        """``x <- x + A^-1 (b - A x)`` in place."""
        r = b - self.A @ x
        y = np.array(r, dtype=self.dtype, order="C")
        self.chol.solve(y)
        x += y


def nd_order(shape, leaf):
    """Nested-dissection order of a 3-D grid.

    Boxes are split through the middle of their longest axis; the separator
    plane comes after both halves. Every separator plane (and every line of
    it) is itself ordered by the same rule in its own dimensions, which makes
    the part of it bordering any later box one contiguous range.

    Returns
    -------
    order : (N,) int
        Flat grid indices in elimination order.
    nodes : list of (start, stop, children)
        Elimination tree in post-order; a node eliminates ``order[start:stop]``.
    """
    shape = tuple(int(s) for s in shape)
    flat = np.arange(int(np.prod(shape))).reshape(shape)
    out, nodes = [], []
    count = [0]

    def emit(block):
        block = block.ravel()
        out.append(block)
        count[0] += len(block)

    def slab(lo, hi, axes):
        """Recursive order of a box whose non-``axes`` extents are 1."""
        ext = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]]
        if min(ext) <= 0:
            return
        sl = (slice(lo[0], hi[0]), slice(lo[1], hi[1]), slice(lo[2], hi[2]))
        if ext[0] * ext[1] * ext[2] <= 8 or not axes:
            emit(flat[sl])
            return
        a = max(axes, key=lambda ax: (ext[ax], -ax))
        if ext[a] < 3:
            emit(flat[sl])
            return
        mid = (lo[a] + hi[a]) // 2
        h1 = list(hi); h1[a] = mid
        l2 = list(lo); l2[a] = mid + 1
        slab(lo, h1, axes)
        slab(l2, hi, axes)
        ls = list(lo); hs = list(hi); ls[a] = mid; hs[a] = mid + 1
        slab(ls, hs, [ax for ax in axes if ax != a])

    def box(lo, hi):
        ext = [hi[a] - lo[a] for a in range(3)]
        if min(ext) <= 0:
            return None
        start = count[0]
        if int(np.prod(ext)) <= leaf or max(ext) < 3:
            emit(flat[tuple(slice(lo[a], hi[a]) for a in range(3))])
            children = []
        else:
            a = int(np.argmax(ext))
            mid = (lo[a] + hi[a]) // 2
            h1 = list(hi); h1[a] = mid
            l2 = list(lo); l2[a] = mid + 1
            children = [c for c in (box(lo, h1), box(l2, hi)) if c is not None]
            start = count[0]
            ls = list(lo); hs = list(hi); ls[a] = mid; hs[a] = mid + 1
            slab(ls, hs, [ax for ax in range(3) if ax != a])
        nodes.append((start, count[0], children))
        return len(nodes) - 1

    box([0, 0, 0], list(shape))
    return np.concatenate(out), nodes


@lru_cache(maxsize=8)

def nd_order_cached(shape, leaf):
    """:func:`nd_order`, remembered per grid shape (refactorisations of one lattice
    with another set of fixed vertices reuse it). Read-only results."""
    order, nodes = nd_order(shape, leaf)
    order.flags.writeable = False
    return order, nodes


def _runs(x, cut=0):
    """Split an increasing int array into maximal runs of consecutive values.

    A run is also broken before position ``cut``.

    Returns
    -------
    list of (start, stop)
        Positions into ``x`` of each run.
    """
    n = len(x)
    if n == 0:
        return []
    br = np.diff(x) != 1
    if 0 < cut < n:
        br[cut - 1] = True
    br = (np.flatnonzero(br) + 1).tolist()
    return list(zip([0] + br, br + [n]))


class GridCholesky:
    """Multifrontal sparse Cholesky ``A = L L^T`` on a grid nested dissection.

    Parameters
    ----------
    present : (nx,ny,nz) int
        Unknown index at each grid vertex, -1 where there is none (fixed).
    leaf : int
        Largest box eliminated as one dense front.

    Attributes
    ----------
    perm : (f,) int
        Unknowns in elimination order; :meth:`factor` takes the matrix in this order.
    """

    def __init__(self, present, leaf=_LEAF):
        order, nodes = nd_order_cached(tuple(int(v) for v in present.shape), int(leaf))
        unk = present.ravel()[order]
        keep = unk >= 0
        self._cum = np.concatenate([[0], np.cumsum(keep)])
        self.perm = unk[keep]
        self._nodes = nodes
        self._structs = None

    def _symbolic(self, indptr, indices):
        """Front structure (rows below the diagonal block) of every node."""
        cum = self._cum
        nn = len(self._nodes)
        rng = np.empty((nn, 2), dtype=np.int64)
        structs = [None] * nn
        for k, (g0, g1, children) in enumerate(self._nodes):
            s0, s1 = int(cum[g0]), int(cum[g1])
            rng[k] = s0, s1
            cols = indices[indptr[s0]:indptr[s1]]
            B = np.concatenate([cols[cols >= s1]] + [structs[c] for c in children])
            B.sort()
            if len(B):
                keep = np.empty(len(B), dtype=bool)
                keep[0] = True
                np.not_equal(B[1:], B[:-1], out=keep[1:])
                B = B[keep]
            structs[k] = B[np.searchsorted(B, s1):]
        self._rng, self._structs = rng, structs

    def factor(self, A, dtype=np.float64):
        """Numeric factorisation of ``A`` (f,f) CSR in elimination order, sorted indices."""
        dtype = np.dtype(dtype)
        single = dtype == np.float32
        potrf = lapack.spotrf if single else lapack.dpotrf
        trsm = blas.strsm if single else blas.dtrsm
        syrk = blas.ssyrk if single else blas.dsyrk
        trtri = lapack.strtri if single else lapack.dtrtri
        nu = A.shape[0]
        indptr, indices, data = A.indptr, A.indices, A.data
        if self._structs is None:
            self._symbolic(indptr, indices)
        rng, structs = self._rng, self._structs
        loc = np.zeros(nu, dtype=np.int64)
        arow = np.repeat(np.arange(nu), np.diff(indptr))
        fac = []
        upd = {}
        for k, (_, _, children) in enumerate(self._nodes):
            s0, s1 = int(rng[k, 0]), int(rng[k, 1])
            s = s1 - s0
            B = structs[k]
            b = len(B)
            loc[s0:s1] = np.arange(s)
            loc[B] = s + np.arange(b)
            SS = np.zeros((s, s), dtype=dtype, order="F")
            BS = np.zeros((b, s), dtype=dtype, order="F")
            BB = np.zeros((b, b), dtype=dtype, order="F")
            if s:
                a0, a1 = indptr[s0], indptr[s1]
                cols = indices[a0:a1]
                rows = arow[a0:a1]
                v = data[a0:a1]
                ins = (cols >= rows) & (cols < s1)
                SS[cols[ins] - s0, rows[ins] - s0] = v[ins]
                out = cols >= s1
                BS[loc[cols[out]] - s, rows[out] - s0] = v[out]
            for c in children:
                U = upd.pop(c, None)
                if U is None:
                    continue
                Bc = structs[c]
                li = loc[Bc]
                runs = _runs(li, int(np.searchsorted(li, s)))
                for p, (p0, p1) in enumerate(runs):
                    d0 = int(li[p0])
                    for q0, q1 in runs[:p + 1]:
                        e0 = int(li[q0])
                        blk = U[p0:p1, q0:q1]
                        if d0 < s:
                            SS[d0:d0 + p1 - p0, e0:e0 + q1 - q0] += blk
                        elif e0 < s:
                            BS[d0 - s:d0 - s + p1 - p0, e0:e0 + q1 - q0] += blk
                        else:
                            BB[d0 - s:d0 - s + p1 - p0, e0 - s:e0 - s + q1 - q0] += blk
                del U
            if s:
                Lss, info = potrf(SS, lower=1, clean=0, overwrite_a=1)
                if info != 0:
                    raise np.linalg.LinAlgError("ARAP system is not positive definite")
                if b:
                    BS = trsm(1.0, Lss, BS, side=1, lower=1, trans_a=1, overwrite_b=1)
                    BB = syrk(-1.0, BS, beta=1.0, c=BB, trans=0, lower=1, overwrite_c=1)
                # every front keeps the inverse of its diagonal factor block: OpenBLAS's
                # trsm with 3 right-hand sides is several times slower than a product
                # with the explicit inverse (its cost, s^3/3, is potrf's), and single
                # precision loses nothing measurable by it (the residual correction of
                # Refined absorbs the rest)
                Lss, info = trtri(Lss, lower=1, overwrite_c=1)
                if info != 0:
                    raise np.linalg.LinAlgError("ARAP system is not positive definite")
                Lss = np.ascontiguousarray(np.tril(Lss))
                fac.append((s0, s1, Lss, BS if b else None, B if b else None))
                del Lss
            if b:
                upd[k] = BB
        self._fac = fac
        self.dtype = dtype

    def solve(self, y):
        """Solve ``A x = y`` in place; ``y`` (f,r) C-ordered, of the factor's dtype.

        Node blocks are ``(s0, s1, Dinv, W, B)``: ``Dinv`` the inverse of the
        diagonal block's Cholesky factor, ``W`` the block below it (rows ``B``).
        """
        for s0, s1, D, W, B in self._fac:
            ys = y[s0:s1]
            ys[...] = D @ ys
            if B is not None:
                y[B] -= W @ ys
        for s0, s1, D, W, B in reversed(self._fac):
            ys = y[s0:s1]
            if B is not None:
                ys -= W.T @ y[B]
            ys[...] = D.T @ ys
        return y
