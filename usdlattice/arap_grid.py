"""Fast as-rigid-as-possible solver for a regular lattice (``solver="ours"``).

Same energy and iteration as libigl's default for tetrahedra
(``ARAP_ENERGY_TYPE_ELEMENTS``, cotangent weights, one rotation per tet)::

    E(U, R) = sum_t sum_(i,j) in t  c_ij ||(u_i - u_j) - R_t (v_i - v_j)||^2

with ``c_ij`` the ``igl.cotmatrix_entries`` weights. For a linear tet this is
``sum_t vol_t ||F_t - R_t||^2`` with ``F_t`` the deformation gradient, so

- the local step is the polar decomposition ``R_t = polar(F_t)``, done for all
  tets at once in single precision (like libigl's ``fit_rotations``): three
  scaled Newton steps on every tet, then a few more on the handful that have not
  converged, an SVD for flipped or degenerate ones;
- the global step solves ``L_ff U_f = b_f - L_fb bc`` with the cotangent
  Laplacian restricted to the free vertices, factored once.

The lattice structure is exploited throughout:

- when the tets are the Kuhn split of the grid (six tets per cube, one per
  monotone path from corner 0 to corner 7, as :meth:`usdlattice.lattice.Lattice.tets`
  makes them), each column of a tet's deformation gradient is the difference of
  the deformed positions along one cube edge, so the gradients of all tets are
  18 array differences on the grid and the right-hand side is their transpose:
  no sparse gradient operator, no per-tet geometry;
- the Laplacian is assembled as a grid stencil (per-direction edge weights);
- small lattices are factored as a band matrix (LAPACK ``pbtrf``, double
  precision, the longest axis outermost): one LAPACK call each way;
- larger ones with a multifrontal sparse Cholesky on a geometric
  nested-dissection ordering whose separator planes are themselves ordered
  recursively, which keeps every frontal update a handful of dense blocks
  (BLAS-3 only, no scalar Python loops). That factor is single precision: each
  global step solves for the correction ``x += L^-1 (b - A x)`` from the previous
  iterate with the residual in double precision (one step of iterative
  refinement), so the error left is that of the correction, ``~cond(A) eps_32``
  times the change of the iterate. On lattices long enough for that to matter
  the factor is checked once on a smooth vector and redone in double precision
  if it is too inaccurate.

Other meshes go through a sparse gradient operator and SuperLU.
"""
from __future__ import annotations

from contextlib import contextmanager
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from scipy.linalg import blas, lapack

from .constants import ARAP_ITERATIONS

# Tet edges in igl.cotmatrix_entries column order.
_EDGES = np.array([[1, 2], [2, 0], [0, 1], [3, 0], [3, 1], [3, 2]], dtype=np.int64)
# Relative size below which a cotangent weight is exactly zero (the Kuhn split
# of a cube has zero weights on its diagonals; dropping them halves the fill).
_ZERO_WEIGHT = 1e-12
# Polar decomposition: Newton steps on every matrix before the convergence test,
# largest number of steps, stopping tolerance (largest entry change of a step).
_POLAR_FIRST = 3
_POLAR_ITERS = 12
_POLAR_TOL32 = 3e-4
# det(F) / |F|^3 below this: left to the SVD (flipped, or too close to singular)
_POLAR_MIN_DET = 1e-5
# Matrices per chunk of the Newton steps (the working set stays in cache)
_POLAR_CHUNK = 12288
# BLAS threads inside the solver (oversubscribed OpenBLAS threads are very slow).
_BLAS_THREADS = 1
# Kuhn lattices whose band factor costs at most this many (free vertices x
# bandwidth^2) use a banded Cholesky instead of the nested dissection.
_BAND_FLOPS = 3e8
# Nested dissection: boxes with at most this many vertices are dense leaves.
_LEAF = 160
# A single-precision factor whose relative error on a smooth vector exceeds this
# (cond(A) eps_32 too large) is redone in double precision.
_REFINE_TOL = 1e-3
# ... checked on lattices with a longer side or more free vertices than this (or
# uneven spacings): cond(A) grows with the square of the extent (the relative
# error is ~1e-4 at 60 cells)
_CHECK_EXTENT = 64
_CHECK_ABOVE = 200_000

# Corners of a unit cube (as in usdlattice.lattice.CORNERS) and the six axis
# orders of the Kuhn split: tet p of a cell walks from corner 0 along the axes
# _PATHS[p][0], [1], [2] to corner 7.
_CORNERS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0],
                     [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]], dtype=np.int64)
_PATHS = ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))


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
        Local/global iterations per :meth:`solve` (libigl's ``max_iter``); may
        be changed between solves.

    Raises
    ------
    ValueError
        Repeated fixed indices or a degenerate rest tet.
    numpy.linalg.LinAlgError
        The constrained system is singular (e.g. nothing fixed).
    """

    def __init__(self, V, T, fixed, iterations=ARAP_ITERATIONS, grid=None):
        self.V = np.ascontiguousarray(V, dtype=np.float64)
        self.T = None if T is None else np.ascontiguousarray(T, dtype=np.int64)
        self.fixed = np.ascontiguousarray(np.asarray(fixed, dtype=np.int64).ravel())
        self.iterations = int(iterations)
        n = len(self.V)
        if grid is not None:
            shape, h = tuple(int(v) for v in grid[0]), np.asarray(grid[1], dtype=np.float64)
            m = 6 * int(np.prod(np.asarray(shape) - 1))
        elif self.T is None:
            raise ValueError("GridArap needs the tetrahedra or the grid")
        else:
            m = len(self.T)
        self.n, self.m = n, m
        if len(np.unique(self.fixed)) != len(self.fixed):
            raise ValueError("fixed vertex indices must be unique")
        if len(self.fixed) == 0:
            raise np.linalg.LinAlgError("ARAP system is singular: no fixed vertex")
        is_free = np.ones(n, dtype=bool)
        is_free[self.fixed] = False
        self.free = np.flatnonzero(is_free)
        with _blas_threads(_BLAS_THREADS):
            if grid is None:
                grid = _kuhn_grid(self.V, self.T)
            else:
                grid = shape, h
            if grid is not None:
                self._local = _KuhnLocal(*grid)
                self._setup_stencil(is_free)
            else:
                self._local = _SparseLocal(self.V, self.T)
                self._setup_sparse(is_free)

    # ------------------------------------------------------------------ setup
    @classmethod
    def on_lattice(cls, lat, fixed, iterations=ARAP_ITERATIONS):
        """The solver for a :class:`usdlattice.lattice.Lattice` and its Kuhn tets.

        Same as ``GridArap(lat.vertices(), lat.tets(), fixed, iterations)``
        without building the tetrahedra or recognising the grid in them.
        """
        return cls(lat.vertices(), None, fixed, iterations,
                   grid=(lat.shape, np.broadcast_to(np.asarray(lat.h, dtype=np.float64), (3,))))

    def _setup_stencil(self, is_free):
        """Kuhn lattice: stencil Laplacian straight into the solver's order.

        Small lattices (band factor cheaper than the nested dissection's Python
        overhead) use a banded Cholesky with the longest axis outermost; the rest
        the grid nested dissection.
        """
        loc = self._local
        n = self.n
        f = len(self.free)
        a, b, w = loc.edges()
        diag = np.bincount(a, w, minlength=n) + np.bincount(b, w, minlength=n)
        axes = sorted(range(3), key=lambda ax: -loc.shape[ax])  # outermost first
        inner = loc.shape[axes[1]] * loc.shape[axes[2]]
        banded = f * float(inner) ** 2 <= _BAND_FLOPS
        chol = None
        if banded:
            g = np.arange(n).reshape(loc.shape).transpose(axes).ravel()
            fv = g[is_free[g]]
        elif f:
            present = np.full(loc.shape, -1, dtype=np.int64)
            present.reshape(-1)[self.free] = np.arange(f)
            chol = _GridCholesky(present)
            fv = self.free[chol.perm]
        else:
            fv = self.free
        pos = np.full(n, -1, dtype=np.int64)
        pos[fv] = np.arange(f)
        fpos = np.full(n, -1, dtype=np.int64)
        fpos[self.fixed] = np.arange(len(self.fixed))
        pa, pb = pos[a], pos[b]
        ff = (pa >= 0) & (pb >= 0)
        fb1 = (pa >= 0) & (pb < 0)
        fb2 = (pb >= 0) & (pa < 0)
        self._A_fb = sp.csr_matrix(
            (np.concatenate([-w[fb1], -w[fb2]]),
             (np.concatenate([pa[fb1], pb[fb2]]), np.concatenate([fpos[b[fb1]], fpos[a[fb2]]]))),
            shape=(f, len(self.fixed)))
        self._fv = fv
        if not f:
            self._solver = None
            return
        if banded:
            self._solver = _Banded(pa[ff], pb[ff], -w[ff], diag[fv])
            return
        rows = np.concatenate([pa[ff], pb[ff], np.arange(f)])
        cols = np.concatenate([pb[ff], pa[ff], np.arange(f)])
        vals = np.concatenate([-w[ff], -w[ff], diag[fv]])
        A = sp.csr_matrix((vals, (rows, cols)), shape=(f, f))
        A.sum_duplicates()
        A.sort_indices()
        # lattices of cubic cells that are not large are well enough conditioned
        # for single precision
        check = (f > _CHECK_ABOVE or max(loc.shape) > _CHECK_EXTENT
                 or float(loc.h.max()) > 2.0 * float(loc.h.min()))
        self._solver = _Refined(chol, A, self.V[fv], check=check)

    def _setup_sparse(self, is_free):
        """Any tet mesh: Laplacian from the tet geometry; grid Cholesky when V is a grid."""
        loc = self._local
        L = _stiffness(self.T, loc.G, loc.vol, loc.pattern, self.n)
        Lf = L[self.free]
        self._A_fb = sp.csr_matrix(Lf[:, self.fixed])
        A_ff = sp.csr_matrix(Lf[:, self.free])
        f = len(self.free)
        chol = None
        grid = _grid_index(self.V) if f else None
        if grid is not None:
            ijk, shape = grid
            coo = L.tocoo()
            if np.all(np.abs(ijk[coo.row] - ijk[coo.col]) <= 1):
                present = np.full(shape, -1, dtype=np.int64)
                present[tuple(ijk[self.free].T)] = np.arange(f)
                chol = _GridCholesky(present)
        if chol is not None:
            A = A_ff[chol.perm][:, chol.perm].tocsr()
            A.sort_indices()
            self._fv = self.free[chol.perm]
            self._A_fb = self._A_fb[chol.perm]
            self._solver = _Refined(chol, A, self.V[self._fv])
        else:
            A = A_ff
            self._fv = self.free
            self._solver = _SuperLU(A) if f else None

    # ------------------------------------------------------------------ solve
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
        if len(self.free) == 0 or self.iterations <= 0:
            return U
        Ut = np.ascontiguousarray(U.T)  # (3,n): the local step works per coordinate
        fv = self._fv
        # free unknowns in elimination order, one column per coordinate
        x = np.asfortranarray(U[fv])
        rhs_fixed = np.asfortranarray(self._A_fb @ bc)
        b = np.empty_like(x)
        loc = self._local
        with _blas_threads(_BLAS_THREADS):
            for _ in range(self.iterations):
                rhs = loc.step(Ut)  # (3,n)
                np.subtract(rhs[:, fv].T, rhs_fixed, out=b)
                self._solver.update(x, b)
                Ut[:, fv] = x.T
        return np.ascontiguousarray(Ut.T)


# --------------------------------------------------------------------------- local steps


def _kuhn_grid(V, T):
    """Recognise a C-ordered regular grid split into Kuhn tets.

    Returns
    -------
    (shape, h) : ((3,) int tuple, (3,) float) or None
        Vertex counts and spacings when vertex ``(i*ny + j)*nz + k`` sits at
        ``V[0] + (i, j, k) * h`` and ``T`` holds exactly the six Kuhn tets of
        every cell (vertex order within a tet is free).
    """
    n = len(V)
    if n < 8 or len(T) == 0 or len(T) % 6:
        return None
    p0 = V[0]
    moved = np.flatnonzero(V[:, 0] != p0[0])
    nyz = int(moved[0]) if len(moved) else n
    moved = np.flatnonzero((V[:nyz, 1] != p0[1]))
    nz = int(moved[0]) if len(moved) else nyz
    if nz < 2 or nyz % nz or n % nyz:
        return None
    ny, nx = nyz // nz, n // nyz
    if nx < 2 or ny < 2:
        return None
    h = np.array([V[nyz, 0] - p0[0], V[nz, 1] - p0[1], V[1, 2] - p0[2]])
    if not np.all(h > 0):
        return None
    axes = [p0[a] + h[a] * np.arange(s) for a, s in enumerate((nx, ny, nz))]
    tol = 1e-9 * float(np.abs(h).max() * max(nx, ny, nz) + np.abs(p0).max())
    G = V.reshape(nx, ny, nz, 3)
    if (np.abs(G[..., 0] - axes[0][:, None, None]).max() > tol
            or np.abs(G[..., 1] - axes[1][None, :, None]).max() > tol
            or np.abs(G[..., 2] - axes[2][None, None, :]).max() > tol):
        return None
    # tets: the four vertices are corners of the cell at their smallest index and
    # form one of the six Kuhn paths from corner 0 to corner 7
    m = len(T)
    cells = (nx - 1) * (ny - 1) * (nz - 1)
    if m != 6 * cells:
        return None
    Tt = T.T  # (4,m): one vertex of every tet per row
    base = np.minimum(np.minimum(Tt[0], Tt[1]), np.minimum(Tt[2], Tt[3]))
    top = nyz + nz + 1
    corner_of = np.full(top + 2, 8, dtype=np.int64)  # 8: not a corner
    corner_of[_CORNERS @ np.array([nyz, nz, 1])] = np.arange(8)
    bits = np.zeros(m, dtype=np.int64)
    for q in range(4):
        o = Tt[q] - base
        np.minimum(o, top + 1, out=o)
        bits |= np.left_shift(1, corner_of[o])
    path_of = np.full(512, -1, dtype=np.int64)
    for p, path in enumerate(_PATHS):
        c = np.zeros(3, dtype=np.int64)
        mask = 1
        for a in path:
            c[a] = 1
            mask |= 1 << int(c[0] + 2 * c[1] + 4 * c[2])
        path_of[mask] = p
    path = path_of[bits]
    if np.any(path < 0):
        return None
    i, r = np.divmod(base, nyz)
    j, k = np.divmod(r, nz)
    if i.max() >= nx - 1 or j.max() >= ny - 1 or k.max() >= nz - 1:
        return None
    tid = ((i * (ny - 1) + j) * (nz - 1) + k) * 6 + path
    if np.bincount(tid, minlength=m).max() != 1:
        return None
    return (nx, ny, nz), h


class _KuhnLocal:
    """Local step and stencil of a Kuhn-split grid (see the module docstring).

    Rotations live in ``R[i, b, p*C + c]`` (float32): tet of path ``p`` in cell ``c``.
    """

    def __init__(self, shape, h):
        self.shape = tuple(int(s) for s in shape)
        self.h = np.asarray(h, dtype=np.float64)
        cs = tuple(s - 1 for s in self.shape)
        self.cells = cs
        C = cs[0] * cs[1] * cs[2]
        self.C = C
        self.m = 6 * C
        self.vol = float(np.prod(self.h)) / 6.0
        self.uniform = bool(np.all(self.h == self.h[0]))
        # (path p, step s): axis a and offset (in cells) of the edge it crosses
        self.steps = []
        for p, path in enumerate(_PATHS):
            off = np.zeros(3, dtype=np.int64)
            for a in path:
                self.steps.append((p, a, tuple(off)))
                off = off.copy()
                off[a] = 1
        self._R = None
        self._work = None

    def _slice(self, off):
        """Grid slice of the cells' vertices shifted by ``off``."""
        return (slice(None),) + tuple(slice(off[b], off[b] + self.cells[b]) for b in range(3))

    def step(self, Ut):
        """Rotations of the deformed grid ``Ut`` (3,n), then the right-hand side (3,n)."""
        nx, ny, nz = self.shape
        C = self.C
        if self._R is None:
            self._R = np.empty((3, 3, self.m), dtype=np.float32)
            self._work = _polar_work(self.m)
            self._rhs = np.empty((3, nx, ny, nz))
            # per axis, sums of the rotation columns over the tets crossing each edge
            self._edge = [np.empty((3,) + tuple(s - (b == a) for b, s in enumerate(self.shape)),
                                   dtype=np.float32) for a in range(3)]
            self._rhs_slices = []
            for a in range(3):
                lo = [slice(None)] * 4
                hi = [slice(None)] * 4
                lo[a + 1] = slice(0, self.shape[a] - 1)
                hi[a + 1] = slice(1, self.shape[a])
                w = self.vol / self.h[a]
                self._rhs_slices.append((tuple(lo), tuple(hi), w))
            # per axis, the edge vectors of the whole grid (float32): every
            # gradient column is a slice of one of them (a copy, not a subtract)
            self._diff = []
            for a in range(3):
                hi = [slice(None)] * 4
                lo = [slice(None)] * 4
                hi[a + 1] = slice(1, None)
                lo[a + 1] = slice(0, -1)
                D = np.empty(self._edge[a].shape, dtype=np.float32)
                self._diff.append((D, tuple(hi), tuple(lo)))
            cshape = (3,) + self.cells
            self._blocks = []
            for p, a, off in self.steps:
                blk = self._R[:, a, p * C:(p + 1) * C]
                blk.shape = cshape  # a view, never a copy
                lo = self._slice(off)
                self._blocks.append((blk, self._diff[a][0][lo], self._edge[a][lo]))
        R = self._R
        G = Ut.reshape(3, nx, ny, nz)
        for D, hi, lo in self._diff:
            np.subtract(G[hi], G[lo], out=D)
        for blk, src, _ in self._blocks:
            np.copyto(blk, src)
        if not self.uniform:
            for a in range(3):
                R[:, a] *= np.float32(1.0 / self.h[a])
        _polar32(R, self._work)
        # right-hand side: sum over edges of +-(vol / h_a) R[:, a]
        for a in range(3):
            self._edge[a].fill(0.0)
        for blk, _, dst in self._blocks:
            np.add(dst, blk, out=dst)
        rhs = self._rhs
        rhs.fill(0.0)
        for a, (lo, hi, w) in enumerate(self._rhs_slices):
            E = self._edge[a]
            if not self.uniform:
                E *= np.float32(w / self._rhs_slices[0][2])
            rhs[hi] += E
            rhs[lo] -= E
        rhs *= self._rhs_slices[0][2]
        return rhs.reshape(3, -1)

    def edges(self):
        """Stencil edges ``(a, b, w)``: vertex pairs and cotangent weights, each once."""
        nx, ny, nz = self.shape
        # one cell's six tets
        P = _CORNERS * self.h[None, :]
        corner = {tuple(c): q for q, c in enumerate(_CORNERS)}
        T = []
        for path in _PATHS:
            c = np.zeros(3, dtype=np.int64)
            tet = [corner[tuple(c)]]
            for a in path:
                c = c.copy()
                c[a] = 1
                tet.append(corner[tuple(c)])
            T.append(tet)
        T = np.array(T)
        G, vol, _ = _tet_geometry(P, T)
        Cw = -vol[:, None] * np.einsum("pek,pek->pe", G[:, _EDGES[:, 0]], G[:, _EDGES[:, 1]])
        Cw[np.abs(Cw) <= _ZERO_WEIGHT * np.abs(Cw).max()] = 0.0
        K = np.zeros((8, 8))
        for q in range(6):
            for e in range(6):
                i, j = T[q, _EDGES[e, 0]], T[q, _EDGES[e, 1]]
                K[i, j] += Cw[q, e]
                K[j, i] += Cw[q, e]
        # per direction d (first nonzero component positive), weight of the edge
        # from each vertex v to v + d, accumulated over the cells sharing it
        W = {}
        for i in range(8):
            for j in range(i + 1, 8):
                if K[i, j] == 0.0:
                    continue
                oi, oj = _CORNERS[i], _CORNERS[j]
                d = oj - oi
                if d[np.flatnonzero(d)[0]] < 0:
                    oi, d = oj, -d
                key = tuple(int(v) for v in d)
                if key not in W:
                    W[key] = np.zeros(self.shape)
                W[key][tuple(slice(oi[b], oi[b] + self.cells[b]) for b in range(3))] += K[i, j]
        stride = np.array([ny * nz, nz, 1])
        A, B, Wt = [], [], []
        for d, w in W.items():
            a = np.flatnonzero(w)
            A.append(a)
            B.append(a + int(np.dot(d, stride)))
            Wt.append(w.reshape(-1)[a])
        return np.concatenate(A), np.concatenate(B), np.concatenate(Wt)


class _SparseLocal:
    """Local step of any tet mesh through a sparse gradient operator."""

    def __init__(self, V, T):
        G, vol, pattern = _tet_geometry(V, T)
        self.G, self.vol, self.pattern = G, vol, pattern
        m, n = len(T), len(V)
        self.m = m
        Gt = G.transpose(2, 0, 1)  # (3,p,4): [b, shape, a] = d(phi_a)/dx_b
        vt = vol
        if pattern is not None:
            Gt, vt = Gt[:, pattern], vol[pattern]
        cols = np.broadcast_to(T[None, :, :], (3, m, 4)).ravel()
        indptr = np.arange(0, 12 * m + 1, 4, dtype=np.int64)
        # rows (b, t): (Gop @ u_i)[b*m + t] = F_t[i, b]
        self._Gop = sp.csr_matrix((Gt.ravel(), cols, indptr), shape=(3 * m, n))
        Gw = sp.csr_matrix(((Gt * vt[None, :, None]).ravel(), cols, indptr), shape=(3 * m, n))
        self._GwT = Gw.T.tocsr()
        self._R = np.empty((3, 3, m), dtype=np.float32)
        self._work = _polar_work(m)

    def step(self, Ut):
        m = self.m
        Fm = self._Gop @ Ut.T  # (3m, 3): [b*m + t, i]
        R = self._R
        R[...] = Fm.reshape(3, m, 3).transpose(2, 0, 1)
        _polar32(R, self._work)
        Rm = np.ascontiguousarray(R.transpose(1, 2, 0), dtype=np.float64).reshape(3 * m, 3)
        return (self._GwT @ Rm).T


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
        rows = T[:, _EDGES[:, 0]].ravel()
        cols = T[:, _EDGES[:, 1]].ravel()
        wts = C.ravel()
        keep = wts != 0
        rows, cols, wts = rows[keep], cols[keep], wts[keep]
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


# --------------------------------------------------------------------------- polar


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
    fail = _polar32(X, _polar_work(X.shape[2]), svd=False)
    # one double-precision step: orthogonal to double precision
    x = X.astype(np.float64)
    y = np.empty_like(x)
    with np.errstate(all="ignore"):
        _newton(x, y, np.empty_like(x), *np.empty((5, x.shape[2])))
    if fail.size:
        y[:, :, fail] = _svd_rotation(P[:, :, fail].transpose(2, 0, 1)).transpose(1, 2, 0)
    return np.ascontiguousarray(y.transpose(2, 0, 1))


def _polar_work(m):
    """Scratch buffers for :func:`_polar32` on ``m`` matrices (one chunk's worth)."""
    size = -(-m // max(1, -(-m // _POLAR_CHUNK)))  # balanced chunks
    return (np.empty((3, 3, size), np.float32), np.empty((3, 3, size), np.float32),
            np.empty((5, size), np.float32))


def _polar32(X, work, svd=True):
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
            X[:, :, bad_idx] = _svd_rotation(orig).transpose(1, 2, 0)
        else:
            fail.append(bad_idx)
    if slow is not None and slow.size:
        if svd:
            # Newton keeps the singular vectors: the iterate has the same polar factor
            Fs = X[:, :, slow].transpose(2, 0, 1).astype(np.float64)
            X[:, :, slow] = _svd_rotation(Fs).transpose(1, 2, 0)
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
    """Fallback factorisation for meshes that are not grids (double precision)."""

    def __init__(self, A):
        from scipy.sparse.linalg import splu

        self._lu = splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                        options={"SymmetricMode": True})

    def update(self, x, b):
        """``x <- A^-1 b`` (in place)."""
        x[...] = self._lu.solve(np.asarray(b, dtype=np.float64))


class _Banded:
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


class _Refined:
    """Single-precision grid Cholesky with double-precision residuals.

    ``update(x, b)`` replaces ``x`` by ``x + L^-T L^-1 (b - A x)``: one step of
    iterative refinement from the previous iterate. With ``check`` the factor is
    tried once on a smooth vector (the rest positions ``x0``): if its relative
    error exceeds :data:`_REFINE_TOL` (``cond(A) eps_32`` too large), it is redone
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
            if not float(np.abs(y - x0).max()) <= _REFINE_TOL * scale:
                self.dtype = np.dtype(np.float64)
                self.chol.factor(A, self.dtype)

    def update(self, x, b):
        """``x <- x + A^-1 (b - A x)`` in place."""
        r = b - self.A @ x
        y = np.array(r, dtype=self.dtype, order="C")
        self.chol.solve(y)
        x += y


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


@lru_cache(maxsize=8)
def _nd_order_cached(shape, leaf):
    """:func:`_nd_order`, remembered per grid shape (refactorisations of one lattice
    with another set of fixed vertices reuse it). Read-only results."""
    order, nodes = _nd_order(shape, leaf)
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


class _GridCholesky:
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
        order, nodes = _nd_order_cached(tuple(int(v) for v in present.shape), int(leaf))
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
                # _Refined absorbs the rest)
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
