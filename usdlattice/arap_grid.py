"""Fast as-rigid-as-possible solver for a regular lattice (``solver="ours"``).

Same energy and iteration as libigl's default for tetrahedra
(``ARAP_ENERGY_TYPE_ELEMENTS``, cotangent weights, one rotation per tet)::

    E(U, R) = sum_t sum_(i,j) in t  c_ij ||(u_i - u_j) - R_t (v_i - v_j)||^2

with ``c_ij`` the ``igl.cotmatrix_entries`` weights. For a linear tet this is
``sum_t vol_t ||F_t - R_t||^2`` with ``F_t`` the deformation gradient, so

- the local step is the polar decomposition ``R_t = polar(F_t)``, done for all
  tets at once with a vectorised Newton iteration (SVD fallback for flipped or
  degenerate tets);
- the global step solves ``L_ff U_f = b_f - L_fb bc`` with the cotangent
  Laplacian restricted to the free vertices, factored once.

The lattice structure is exploited twice: the geometry of the tets repeats from
cell to cell (six Kuhn tets per cube), so gradients and weights are computed for
one cell and broadcast; and the Laplacian is a grid stencil, so it is factored
with a sparse Cholesky on a geometric nested-dissection ordering whose
separator planes are themselves ordered recursively, which keeps every frontal
update a handful of dense blocks (BLAS-3 only, no scalar Python loops).
"""
from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import scipy.sparse as sp
from scipy.linalg import blas, lapack

from .constants import ARAP_ITERATIONS

# Tet edges in igl.cotmatrix_entries column order.
_EDGES = np.array([[1, 2], [2, 0], [0, 1], [3, 0], [3, 1], [3, 2]], dtype=np.int64)
# Relative size below which a cotangent weight is exactly zero (the Kuhn split
# of a cube has zero weights on its diagonals; dropping them halves the fill).
_ZERO_WEIGHT = 1e-12
# Polar decomposition: Newton iterations, stopping tolerance, chunk length.
_POLAR_ITERS = 12
# the single-precision phase stops when a step moves entries less than this
_POLAR_TOL32 = 3e-4
# det(F) / |F|^3 below this: left to the SVD (flipped, or too close to singular)
_POLAR_MIN_DET = 1e-5
_POLAR_CHUNK = 16384
# BLAS threads inside the solver (oversubscribed OpenBLAS threads are very slow).
_BLAS_THREADS = 1
# Nested dissection: boxes with at most this many vertices are dense leaves.
_LEAF = 96


class GridArap:
    """ARAP deformation of a tetrahedralised regular lattice.

    Drop-in replacement for :class:`usdlattice.arap.IglArap`: same energy, same
    initial guess and the same number of local/global iterations, so the
    results agree with libigl up to its single-precision rotation fitting.

    Parameters
    ----------
    V : (n,3) float
        Rest vertices.
    T : (m,4) int
        Tetrahedra (e.g. :meth:`usdlattice.lattice.Lattice.tets`).
    fixed : (k,) int
        Indices of constrained vertices (hard constraints); at least one, so
        that the system is definite.
    iterations : int
        Local/global iterations per :meth:`solve` (libigl's ``max_iter``).

    Raises
    ------
    ValueError
        Repeated fixed indices or a degenerate rest tet.
    numpy.linalg.LinAlgError
        The constrained system is singular (e.g. nothing fixed).
    """

    def __init__(self, V, T, fixed, iterations=ARAP_ITERATIONS):
        self.V = np.ascontiguousarray(V, dtype=np.float64)
        self.T = np.ascontiguousarray(T, dtype=np.int64)
        self.fixed = np.ascontiguousarray(np.asarray(fixed, dtype=np.int64).ravel())
        self.iterations = int(iterations)
        n, m = len(self.V), len(self.T)
        self.n, self.m = n, m
        if len(np.unique(self.fixed)) != len(self.fixed):
            raise ValueError("fixed vertex indices must be unique")

        G, vol, pattern = _tet_geometry(self.V, self.T)
        # Gradient operator, rows ordered (b, t): (Gop @ u_i)[b*m + t] = F_t[i, b]
        # for the i-th coordinate column u_i of the deformed vertices.
        Gt = G.transpose(2, 0, 1)  # (3,p,4): [b, shape, a] = d(phi_a)/dx_b
        vt = vol
        if pattern is not None:
            Gt, vt = Gt[:, pattern], vol[pattern]
        cols = np.broadcast_to(self.T[None, :, :], (3, m, 4)).ravel()
        indptr = np.arange(0, 12 * m + 1, 4, dtype=np.int64)
        self._Gop = sp.csr_matrix((Gt.ravel(), cols, indptr), shape=(3 * m, n))
        # Volume-weighted transpose: b_i = GwT @ R[i, :, :].ravel().
        Gw = sp.csr_matrix(((Gt * vt[None, :, None]).ravel(), cols, indptr), shape=(3 * m, n))
        self._GwT = Gw.T.tocsr()
        del Gt, Gw, cols
        L = _stiffness(self.T, G, vol, pattern, n)
        is_free = np.ones(n, dtype=bool)
        is_free[self.fixed] = False
        self.free = np.flatnonzero(is_free)
        Lf = L[self.free]
        self._A_fb = sp.csr_matrix(Lf[:, self.fixed])
        A_ff = sp.csr_matrix(Lf[:, self.free])
        with _blas_threads(_BLAS_THREADS):
            self._factor = _factor(A_ff, self.V, self.free, L)

    def solve(self, bc, U0=None):
        """Deform.

        Parameters
        ----------
        bc : (k,3) float
            Positions of the fixed vertices.
        U0 : (n,3) float, optional
            Initial guess (defaults to the rest pose); the fixed rows are
            replaced by ``bc`` first, as libigl's wrapper does.

        Returns
        -------
        U : (n,3) float
            All vertex positions after ``iterations`` local/global steps.
        """
        bc = np.ascontiguousarray(bc, dtype=np.float64).reshape(len(self.fixed), 3)
        U = self.V.copy() if U0 is None else np.array(U0, dtype=np.float64, copy=True)
        U[self.fixed] = bc
        if len(self.free) == 0:
            return U
        rhs_fixed = self._A_fb @ bc
        m = self.m
        U = np.asfortranarray(U)
        F = np.empty((3, 3, m))
        rhs = np.empty((self.n, 3), order="F")
        with _blas_threads(_BLAS_THREADS):
            for _ in range(self.iterations):
                for i in range(3):
                    F[i].reshape(-1)[:] = self._Gop @ U[:, i]
                _polar_soa(F)  # F[i, b, t] becomes R_t[i, b]
                for i in range(3):
                    rhs[:, i] = self._GwT @ F[i].reshape(-1)
                U[self.free] = self._factor.solve(rhs[self.free] - rhs_fixed)
        return np.ascontiguousarray(U)


def _tet_geometry(V, T):
    """Shape-function gradients and volumes, shared by congruent cells.

    Returns
    -------
    G : (p,4,3) float
        Gradients of the four barycentric coordinates of each distinct tet.
    vol : (p,) float
        Unsigned volumes.
    pattern : (m,) int or None
        Which of the ``p`` shapes each tet is, or None when ``p == m``.
    """
    m = len(T)
    D = V[T[:, 1:]] - V[T[:, :1]]  # (m,3,3), rows are edges from vertex 0
    pattern = None
    period = 6
    if m >= period and m % period == 0:
        Dc = D.reshape(-1, period, 3, 3)
        scale = max(float(np.abs(D[:period]).max()), 1e-300)
        if float(np.abs(Dc - Dc[:1]).max()) <= 1e-9 * scale:
            D = D[:period]
            pattern = np.tile(np.arange(period), m // period)
    det = np.linalg.det(D)
    if np.any(np.abs(det) <= 1e-14 * np.abs(D).max(axis=(1, 2)) ** 3):
        raise ValueError("degenerate tetrahedron in the rest lattice")
    Dinv = np.linalg.inv(D)  # columns are gradients of barycentric coords 1..3
    G = np.empty((len(D), 4, 3))
    G[:, 1:, :] = Dinv.transpose(0, 2, 1)
    G[:, 0, :] = -G[:, 1:, :].sum(axis=1)
    return G, np.abs(det) / 6.0, pattern


def _stiffness(T, G, vol, pattern, n):
    """Positive semi-definite cotangent Laplacian ``-igl.cotmatrix``, ``(n,n)`` CSR.

    Weights ``c_ij = -vol g_i . g_j`` (equal to ``igl.cotmatrix_entries``);
    weights that vanish up to rounding are dropped.
    """
    C = -vol[:, None] * np.einsum("pek,pek->pe", G[:, _EDGES[:, 0]], G[:, _EDGES[:, 1]])  # (p,6)
    C[np.abs(C) <= _ZERO_WEIGHT * np.abs(C).max()] = 0.0
    if pattern is None:
        rows = [T[:, _EDGES[:, 0]].ravel()]
        cols = [T[:, _EDGES[:, 1]].ravel()]
        wts = [C.ravel()]
        keep = wts[0] != 0
        rows, cols, wts = rows[0][keep], cols[0][keep], wts[0][keep]
    else:
        p = len(C)
        Tp = T.reshape(-1, p, 4)
        rows, cols, wts = [], [], []
        for q in range(p):  # p == 6 shapes, each a vectorised block over cells
            for e in np.flatnonzero(C[q]):
                rows.append(Tp[:, q, _EDGES[e, 0]])
                cols.append(Tp[:, q, _EDGES[e, 1]])
                wts.append(np.full(len(Tp), C[q, e]))
        rows, cols, wts = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
    off = sp.coo_matrix((wts, (rows, cols)), shape=(n, n)).tocsr()
    off = off + off.T
    diag = np.asarray(off.sum(axis=1)).ravel()
    L = sp.diags(diag) - off
    L = sp.csr_matrix(L)
    L.sum_duplicates()
    L.sort_indices()
    return L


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
    _polar_soa(P)
    return np.ascontiguousarray(P.transpose(2, 0, 1))


def _polar_soa(P):
    """In-place :func:`polar` of matrices stored as ``P[r, c, t]`` (3,3,m)."""
    m = P.shape[2]
    nchunk = max(1, -(-m // _POLAR_CHUNK))
    size = -(-m // nchunk)
    buf32 = np.empty((2, 3, 3, size), dtype=np.float32)
    for s in range(0, m, size):
        e = min(m, s + size)
        _polar_chunk(P[:, :, s:e], buf32[:, :, :, :e - s])


def _polar_chunk(x, buf):
    """Polar factor of ``x`` (3,3,c) float64 in place; ``buf`` (2,3,3,c) float32 scratch.

    Newton's iteration ``X <- (g X + X^-T / g) / 2`` with determinant scaling
    ``g = det(X)^(-1/3)`` runs in single precision until it has converged, then
    one double-precision step makes the result orthogonal to double precision.
    The rotation itself is accurate to single precision (~1e-7), like libigl's
    ``fit_rotations(..., single_precision=true)``; an exact rotation or the
    identity is reproduced exactly. Flipped or nearly singular matrices, and any
    that do not converge, are left to the SVD (double precision).
    """
    det = (x[0, 0] * (x[1, 1] * x[2, 2] - x[1, 2] * x[2, 1])
           + x[0, 1] * (x[1, 2] * x[2, 0] - x[1, 0] * x[2, 2])
           + x[0, 2] * (x[1, 0] * x[2, 1] - x[1, 1] * x[2, 0]))
    norm = np.sqrt((x * x).sum(axis=(0, 1)))
    bad = ~(det > _POLAR_MIN_DET * norm ** 3)  # flipped, (nearly) singular or NaN
    orig = None
    if bad.any():
        idx = np.flatnonzero(bad)
        orig = x[:, :, idx].transpose(2, 0, 1).copy()
        x[:, :, idx] = np.eye(3)[:, :, None]
    src, dst = buf[0], buf[1]
    src[...] = x
    for it in range(_POLAR_ITERS):
        delta = _newton_step(src, dst, it >= 1)
        src, dst = dst, src
        if delta <= _POLAR_TOL32:
            break
    else:
        # not converged in single precision: find the culprits, SVD them below
        _newton_step(src, dst, False)
        slow = np.abs(dst - src).max(axis=(0, 1)) > _POLAR_TOL32
        if slow.any():
            idx = np.flatnonzero(slow & ~bad)
            orig = np.concatenate([orig, x[:, :, idx].transpose(2, 0, 1)]) if orig is not None \
                else x[:, :, idx].transpose(2, 0, 1).copy()
            bad = bad | slow
    y = np.empty_like(x)
    _newton_step(src.astype(np.float64), y, False)
    x[...] = y
    if orig is not None:
        x[:, :, np.flatnonzero(bad)] = _svd_rotation(orig).transpose(1, 2, 0)


def _newton_step(x, y, check):
    """One scaled Newton polar step ``y = (g x + x^-T / g) / 2`` on (3,3,c) arrays.

    Returns the largest entry change when ``check`` (else infinity).
    """
    a, b, c = x[0]
    d, e, f = x[1]
    g, h, i = x[2]
    c00 = e * i - f * h
    c01 = f * g - d * i
    c02 = d * h - e * g
    det = a * c00 + b * c01 + c * c02
    gam = np.cbrt(det)  # gamma = det^(-1/3)
    s1 = 0.5 / gam
    s2 = 0.5 * gam / det
    np.add(s1 * a, s2 * c00, out=y[0, 0])
    np.add(s1 * b, s2 * c01, out=y[0, 1])
    np.add(s1 * c, s2 * c02, out=y[0, 2])
    np.add(s1 * d, s2 * (c * h - b * i), out=y[1, 0])
    np.add(s1 * e, s2 * (a * i - c * g), out=y[1, 1])
    np.add(s1 * f, s2 * (b * g - a * h), out=y[1, 2])
    np.add(s1 * g, s2 * (b * f - c * e), out=y[2, 0])
    np.add(s1 * h, s2 * (c * d - a * f), out=y[2, 1])
    np.add(s1 * i, s2 * (a * e - b * d), out=y[2, 2])
    if not check:
        return np.inf
    return max(float(np.abs(y[0, 0] - a).max()), float(np.abs(y[1, 1] - e).max()),
               float(np.abs(y[2, 2] - i).max()), float(np.abs(y[0, 1] - b).max()),
               float(np.abs(y[1, 2] - f).max()), float(np.abs(y[2, 0] - g).max()))


def _svd_rotation(F):
    """Reflection-corrected rotation of ``F`` (k,3,3) through the SVD."""
    U, _, Vt = np.linalg.svd(F)
    s = np.sign(np.linalg.det(U @ Vt))
    s[s == 0] = 1.0
    U[:, :, 2] *= s[:, None]
    return U @ Vt


# --------------------------------------------------------------------------- linear solve


@contextmanager
def _blas_threads(k):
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


def _factor(A, V, free, L):
    """Factor the SPD free-vertex system ``A`` (f,f).

    Uses the grid nested-dissection Cholesky when the vertices sit on a regular
    grid and the stencil only links grid neighbours; SuperLU otherwise.
    """
    grid = _grid_index(V)
    if grid is not None:
        ijk, shape = grid
        coo = L.tocoo()
        if np.all(np.abs(ijk[coo.row] - ijk[coo.col]) <= 1):
            present = np.full(shape, -1, dtype=np.int64)
            present[tuple(ijk[free].T)] = np.arange(len(free))
            return _GridCholesky(A, present)
    return _SuperLU(A)


def _grid_index(V):
    """Integer grid coordinates of lattice vertices.

    Returns
    -------
    (ijk, shape) : ((n,3) int, (3,) tuple) or None when ``V`` is not a regular grid.
    """
    lo, hi = V.min(axis=0), V.max(axis=0)
    ijk = np.empty(V.shape, dtype=np.int64)
    shape = []
    for a in range(3):
        u = np.unique(V[:, a])
        if len(u) == 1:
            ijk[:, a] = 0
            shape.append(1)
            continue
        step = np.diff(u).min()
        cnt = int(round((hi[a] - lo[a]) / step)) + 1
        if cnt > len(V):
            return None
        q = (V[:, a] - lo[a]) / step
        ijk[:, a] = np.rint(q).astype(np.int64)
        if np.abs(q - ijk[:, a]).max() > 1e-6:
            return None
        shape.append(cnt)
    flat = (ijk[:, 0] * shape[1] + ijk[:, 1]) * shape[2] + ijk[:, 2]
    if len(np.unique(flat)) != len(V):
        return None
    return ijk, tuple(shape)


class _SuperLU:
    """Fallback factorisation for meshes that are not grids."""

    def __init__(self, A):
        from scipy.sparse.linalg import splu

        self._lu = splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                        options={"SymmetricMode": True})

    def solve(self, b):
        return self._lu.solve(np.asarray(b, dtype=np.float64))


def _nd_order(shape, leaf):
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


def _runs(x):
    """Split an increasing int array into maximal runs of consecutive values.

    Returns
    -------
    (r,2) int
        ``[start, stop)`` positions into ``x`` of each run.
    """
    if len(x) == 0:
        return np.empty((0, 2), dtype=np.int64)
    br = np.flatnonzero(np.diff(x) != 1) + 1
    starts = np.concatenate([[0], br])
    stops = np.concatenate([br, [len(x)]])
    return np.stack([starts, stops], axis=1)


class _GridCholesky:
    """Multifrontal sparse Cholesky ``A = L L^T`` on a grid nested dissection.

    Parameters
    ----------
    A : (f,f) sparse, symmetric positive definite
        Stencil matrix over the unknowns.
    present : (nx,ny,nz) int
        Unknown index at each grid vertex, -1 where there is none (fixed).
    leaf : int
        Largest box eliminated as one dense front.
    """

    def __init__(self, A, present, leaf=_LEAF):
        A = sp.csr_matrix(A)
        nu = A.shape[0]
        order, nodes = _nd_order(present.shape, leaf)
        unk = present.ravel()[order]
        keep = unk >= 0
        cum = np.concatenate([[0], np.cumsum(keep)])
        perm = unk[keep]
        self.perm = perm
        Ap = A[perm][:, perm].tocsr()
        Ap.sort_indices()
        indptr, indices, data = Ap.indptr, Ap.indices, Ap.data

        # symbolic pass: front structure of every node
        nn = len(nodes)
        rng = np.empty((nn, 2), dtype=np.int64)
        structs = [None] * nn
        for k, (g0, g1, children) in enumerate(nodes):
            s0, s1 = int(cum[g0]), int(cum[g1])
            rng[k] = s0, s1
            cols = indices[indptr[s0]:indptr[s1]]
            parts = [cols[cols >= s1]] + [structs[c] for c in children]
            B = np.unique(np.concatenate(parts))
            structs[k] = B[B >= s1]
        bsize = np.array([len(B) for B in structs], dtype=np.int64)
        # updates live on a stack (post-order): size it once
        top, peak = 0, 0
        for k, (_, _, children) in enumerate(nodes):
            top -= int(sum(bsize[c] ** 2 for c in children))
            top += int(bsize[k] ** 2)
            peak = max(peak, top)
        stack = np.empty(max(peak, 1))
        work = np.empty(max(int((bsize ** 2).max()), 1))

        loc = np.zeros(nu, dtype=np.int64)
        fac = []
        top = 0
        offsets = np.zeros(nn, dtype=np.int64)
        for k, (_, _, children) in enumerate(nodes):
            s0, s1 = int(rng[k, 0]), int(rng[k, 1])
            s = s1 - s0
            B = structs[k]
            b = len(B)
            loc[s0:s1] = np.arange(s)
            loc[B] = s + np.arange(b)
            SS = np.zeros((s, s), order="F")
            BS = np.zeros((b, s), order="F")
            BB = work[:b * b].reshape((b, b), order="F")
            BB.fill(0.0)
            if s:
                cols = indices[indptr[s0]:indptr[s1]]
                rows = np.repeat(np.arange(s), np.diff(indptr[s0:s1 + 1]))
                v = data[indptr[s0]:indptr[s1]]
                ins = (cols >= s0 + rows) & (cols < s1)
                SS[cols[ins] - s0, rows[ins]] = v[ins]
                out = cols >= s1
                BS[loc[cols[out]] - s, rows[out]] = v[out]
            for c in children:
                Bc = structs[c]
                bc_ = len(Bc)
                if bc_ == 0:
                    continue
                o = int(offsets[c])
                U = stack[o:o + bc_ * bc_].reshape((bc_, bc_), order="F")
                li = loc[Bc]
                runs = _runs(li)
                cut = int(np.searchsorted(li, s))
                if 0 < cut < bc_:
                    inside = np.flatnonzero((runs[:, 0] < cut) & (runs[:, 1] > cut))
                    if len(inside):
                        j = int(inside[0])
                        runs = np.insert(runs, j + 1, [cut, runs[j, 1]], axis=0)
                        runs[j, 1] = cut
                runs = runs.tolist()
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
            # pop the children, push this node's update
            top -= int(sum(bsize[c] ** 2 for c in children))
            if s:
                Lss, info = lapack.dpotrf(SS, lower=1, clean=0, overwrite_a=1)
                if info != 0:
                    raise np.linalg.LinAlgError("ARAP system is not positive definite")
                if b:
                    BS = blas.dtrsm(1.0, Lss, BS, side=1, lower=1, trans_a=1, overwrite_b=1)
                    BB = blas.dsyrk(-1.0, BS, beta=1.0, c=BB, trans=0, lower=1, overwrite_c=1)
                fac.append((s0, s1, Lss, BS, B))
            if b:
                offsets[k] = top
                stack[top:top + b * b] = BB.reshape(-1, order="F")
                top += b * b
        self._fac = fac

    def solve(self, b):
        """Solve ``A x = b`` for ``b`` (f,) or (f,r)."""
        b = np.asarray(b, dtype=np.float64)
        vec = b.ndim == 1
        y = np.asfortranarray(b[self.perm].reshape(len(self.perm), -1))
        for s0, s1, L, W, B in self._fac:
            ys = blas.dtrsm(1.0, L, y[s0:s1], lower=1)
            y[s0:s1] = ys
            if len(B):
                y[B] -= W @ ys
        for s0, s1, L, W, B in reversed(self._fac):
            r = y[s0:s1]
            if len(B):
                r = r - W.T @ y[B]
            y[s0:s1] = blas.dtrsm(1.0, L, r, lower=1, trans_a=1)
        x = np.empty_like(y)
        x[self.perm] = y
        return x[:, 0] if vec else x
