"""More pinned vertices on an existing ARAP factor (a low-rank update, no re-factorisation).

The default method's residual corrections sometimes pin lattice vertices that were
free (a bone newly in contact). Re-factorising the global step's matrix for the
new fixed set costs a factorisation per change; instead, the newly pinned vertices
``N`` are eliminated through a Schur complement on the factor that exists:

    A x = b + E mu,   E^T x = p       (E selects the rows of N)
    x = A^-1 b + Z S^-1 (p - E^T A^-1 b),   Z = A^-1 E,  S = E^T Z   (k x k)

which is exactly the minimiser over the remaining free vertices with ``x_N = p``
(the Lagrange multipliers ``mu`` absorb the rows of ``N``). ``Z`` costs ``k``
solves with the existing factor, once per fixed set; every global step then costs
one solve and a ``(f,k) @ (k,3)`` product.
"""
from __future__ import annotations

import numpy as np

from .factor import BLAS_THREADS, blas_threads

#: Refinement sweeps for the columns of ``Z`` with a single-precision factor (each
#: gains about cond(A) eps_32); a double-precision factor is exact in one.
Z_SWEEPS = 2
#: Pin sets larger than this share of the free vertices are re-factorised instead.
MAX_SHARE = 0.05


class MorePinned:
    """A :class:`usdlattice.solve.arap_grid.GridArap` with extra fixed vertices.

    Parameters
    ----------
    base : GridArap
        The solver whose factor is reused; its fixed set must be a subset of ``fixed``.
    fixed : (k,) int
        The new fixed set, in the order of the ``bc`` rows given to :meth:`solve`.

    Attributes
    ----------
    iterations : int
        Local/global steps per :meth:`solve`.
    """

    def __init__(self, base, fixed):
        self.base = base
        self.V = base.V
        self.fixed = np.ascontiguousarray(np.asarray(fixed, dtype=np.int64).ravel())
        self.iterations = int(base.iterations)
        n = base.n
        where = np.full(n, -1, dtype=np.int64)
        where[self.fixed] = np.arange(len(self.fixed))
        self._old = where[base.fixed]
        if np.any(self._old < 0):
            raise ValueError("the base solver's fixed vertices must stay fixed")
        extra = np.setdiff1d(self.fixed, base.fixed)
        self._extra = where[extra]
        pos = np.full(n, -1, dtype=np.int64)
        pos[base._fv] = np.arange(len(base._fv))
        self._rows = pos[extra]
        f, k = len(base._fv), len(extra)
        Z = np.zeros((f, k), order="F")
        E = np.zeros((f, k), order="F")
        E[self._rows, np.arange(k)] = 1.0
        with blas_threads(BLAS_THREADS):
            for c0 in range(0, k, 64):  # bounded temporaries
                c1 = min(k, c0 + 64)
                z = np.zeros((f, c1 - c0), order="F")
                for _ in range(Z_SWEEPS if hasattr(base._solver, "chol") else 1):
                    base._solver.update(z, E[:, c0:c1])
                Z[:, c0:c1] = z
        self._Z = Z
        S = Z[self._rows]
        S = 0.5 * (S + S.T)
        self._S_inv = np.linalg.inv(S) if k else np.zeros((0, 0))

    @staticmethod
    def applies(base, fixed) -> bool:
        """Whether ``fixed`` keeps ``base``'s fixed vertices and adds few (or none: the
        same set in another order, a pinned vertex that became a target)."""
        if not hasattr(base, "_fv") or getattr(base, "_solver", None) is None:
            return False
        extra = np.setdiff1d(fixed, base.fixed)
        return bool(np.all(np.isin(base.fixed, fixed))) and \
            len(extra) <= MAX_SHARE * len(base._fv)

    def solve(self, bc, U0=None):
        """Deform (as :meth:`GridArap.solve`, with the extra vertices pinned).

        Parameters
        ----------
        bc : (k,3) float
            Positions of ``fixed``, in its order.
        U0 : (n,3) float, optional

        Returns
        -------
        U : (n,3) float
        """
        base = self.base
        bc = np.ascontiguousarray(bc, dtype=np.float64).reshape(len(self.fixed), 3)
        U = self.V.copy() if U0 is None else np.array(U0, dtype=np.float64, copy=True)
        U[self.fixed] = bc
        if self.iterations <= 0 or len(base._fv) == 0:
            return U
        Ut = np.ascontiguousarray(U.T)
        fv, rows = base._fv, self._rows
        p = bc[self._extra]
        x = np.asfortranarray(U[fv])
        rhs_fixed = np.asfortranarray(base._A_fb @ bc[self._old])
        b = np.empty_like(x)
        with blas_threads(BLAS_THREADS):
            for _ in range(self.iterations):
                rhs = base._local.step(Ut)
                np.subtract(rhs[:, fv].T, rhs_fixed, out=b)
                base._solver.update(x, b)
                x += self._Z @ (self._S_inv @ (p - x[rows]))
                Ut[:, fv] = x.T
        return np.ascontiguousarray(Ut.T)
