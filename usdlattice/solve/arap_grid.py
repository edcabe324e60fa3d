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
  monotone path from corner 0 to corner 7, as :meth:`usdlattice.solve.lattice.Lattice.tets`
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

import numpy as np
import scipy.sparse as sp

from usdlattice.constants import ARAP_ITERATIONS

from .factor import (BLAS_THREADS, CHECK_ABOVE, CHECK_EXTENT, Banded, GridCholesky, Refined, SuperLU,
                     blas_threads)
from .polar import polar32, polar_work

# Tet edges in igl.cotmatrix_entries column order.
_EDGES = np.array([[1, 2], [2, 0], [0, 1], [3, 0], [3, 1], [3, 2]], dtype=np.int64)
# Relative size below which a cotangent weight is exactly zero (the Kuhn split
# of a cube has zero weights on its diagonals; dropping them halves the fill).
_ZERO_WEIGHT = 1e-12
# Kuhn lattices whose band factor costs at most this many (free vertices x
# bandwidth^2) use a banded Cholesky instead of the nested dissection.
BAND_FLOPS = 3e8

# Corners of a unit cube (as in usdlattice.solve.lattice.CORNERS) and the six axis
# orders of the Kuhn split: tet p of a cell walks from corner 0 along the axes
# _PATHS[p][0], [1], [2] to corner 7.
_CORNERS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0],
                     [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]], dtype=np.int64)
_PATHS = ((0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0))


class GridArap:
    """ARAP deformation of a tetrahedralised regular lattice.

    Drop-in replacement for :class:`usdlattice.solve.arap.IglArap`: same energy, same
    initial guess and the same number of local/global iterations, so the
    results agree with libigl up to its single-precision rotation fitting.

    Parameters
    ----------
    V : (n,3) float
        Rest vertices.
    T : (m,4) int
        Tetrahedra (e.g. :meth:`usdlattice.solve.lattice.Lattice.tets`).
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
        with blas_threads(BLAS_THREADS):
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
        """The solver for a :class:`usdlattice.solve.lattice.Lattice` and its Kuhn tets.

        Same as ``GridArap(lat.vertices(), lat.tets(), fixed, iterations)``
        without building the tetrahedra or recognising the grid in them.
        """
        return cls(lat.vertices(), None, fixed, iterations, grid=(lat.shape, lat.step))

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
        banded = f * float(inner) ** 2 <= BAND_FLOPS
        chol = None
        if banded:
            g = np.arange(n).reshape(loc.shape).transpose(axes).ravel()
            fv = g[is_free[g]]
        elif f:
            present = np.full(loc.shape, -1, dtype=np.int64)
            present.reshape(-1)[self.free] = np.arange(f)
            chol = GridCholesky(present)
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
            self._solver = Banded(pa[ff], pb[ff], -w[ff], diag[fv])
            return
        rows = np.concatenate([pa[ff], pb[ff], np.arange(f)])
        cols = np.concatenate([pb[ff], pa[ff], np.arange(f)])
        vals = np.concatenate([-w[ff], -w[ff], diag[fv]])
        A = sp.csr_matrix((vals, (rows, cols)), shape=(f, f))
        A.sum_duplicates()
        A.sort_indices()
        # lattices of cubic cells that are not large are well enough conditioned
        # for single precision
        check = (f > CHECK_ABOVE or max(loc.shape) > CHECK_EXTENT
                 or float(loc.h.max()) > 2.0 * float(loc.h.min()))
        self._solver = Refined(chol, A, self.V[fv], check=check)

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
                chol = GridCholesky(present)
        if chol is not None:
            A = A_ff[chol.perm][:, chol.perm].tocsr()
            A.sort_indices()
            self._fv = self.free[chol.perm]
            self._A_fb = self._A_fb[chol.perm]
            self._solver = Refined(chol, A, self.V[self._fv])
        else:
            A = A_ff
            self._fv = self.free
            self._solver = SuperLU(A) if f else None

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
        with blas_threads(BLAS_THREADS):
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
    if not np.all(h != 0):  # a mirrored lattice counts one axis down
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
        # signed spacings (a mirrored lattice counts one axis down): gradient columns
        # divide by them, volumes and weights are unsigned
        self.vol = abs(float(np.prod(self.h))) / 6.0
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
            self._work = polar_work(self.m)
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
        polar32(R, self._work)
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
        self._work = polar_work(m)

    def step(self, Ut):
        m = self.m
        Fm = self._Gop @ Ut.T  # (3m, 3): [b*m + t, i]
        R = self._R
        R[...] = Fm.reshape(3, m, 3).transpose(2, 0, 1)
        polar32(R, self._work)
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


# --------------------------------------------------------------------------- grids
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
