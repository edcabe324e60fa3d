"""As-rigid-as-possible deformation of the lattice.

``precompute(V, T, fixed, solver=...)`` factors the problem for one set of fixed
vertices (``precompute_lattice(lat, fixed, ...)`` for the Kuhn tets of a
:class:`usdlattice.solve.lattice.Lattice`); ``.solve(bc, U0)`` deforms. Two backends:

- ``"igl"``: libigl's ``arap_precomputation`` / ``arap_solve`` on the tetrahedra
  (the reference).
- ``"ours"``: :class:`usdlattice.solve.arap_grid.GridArap`, the same energy on the regular
  lattice (grid-stencil gradients, vectorised polar step, one cached Cholesky).
"""
from __future__ import annotations

import numpy as np

from usdlattice.constants import ARAP_ITERATIONS


class IglArap:
    """libigl reference backend.

    Parameters
    ----------
    V : (n,3) float
        Rest vertices.
    T : (m,4) int
        Tetrahedra.
    fixed : (k,) int
        Indices of constrained vertices.
    iterations : int
    """

    def __init__(self, V, T, fixed, iterations=ARAP_ITERATIONS):
        import igl

        self.V = np.ascontiguousarray(V, dtype=np.float64)
        self.T = np.ascontiguousarray(T, dtype=np.int64)
        self.fixed = np.ascontiguousarray(np.asarray(fixed, dtype=np.int64))
        self.data = igl.ARAPData()
        self.data.max_iter = int(iterations)
        igl.arap_precomputation(self.V, self.T, 3, self.fixed, self.data)

    @property
    def iterations(self) -> int:
        """Local/global iterations per :meth:`solve` (libigl's ``max_iter``)."""
        return int(self.data.max_iter)

    @iterations.setter
    def iterations(self, n: int) -> None:
        self.data.max_iter = int(n)

    def solve(self, bc, U0=None):
        """Deform.

        Parameters
        ----------
        bc : (k,3) float
            Positions of the fixed vertices.
        U0 : (n,3) float, optional
            Initial guess (defaults to the rest pose with ``bc`` applied).

        Returns
        -------
        U : (n,3) float
        """
        import igl

        U = self.V.copy() if U0 is None else np.array(U0, dtype=np.float64, copy=True)
        bc = np.ascontiguousarray(bc, dtype=np.float64)
        U[self.fixed] = bc
        return np.asarray(igl.arap_solve(bc, self.data, U))


def precompute(V, T, fixed, solver="igl", iterations=ARAP_ITERATIONS):
    """Factor an ARAP problem for one set of fixed vertices.

    Parameters
    ----------
    V : (n,3) float
    T : (m,4) int
    fixed : (k,) int
    solver : {"igl", "ours"}
    iterations : int

    Returns
    -------
    An object with ``solve(bc, U0=None) -> (n,3) float`` and a settable ``iterations``.
    """
    if solver == "igl":
        return IglArap(V, T, fixed, iterations)
    if solver == "ours":
        from .arap_grid import GridArap  # noqa: WPS433

        return GridArap(V, T, fixed, iterations)
    raise ValueError(f"unknown ARAP solver {solver!r}")


def precompute_lattice(lat, fixed, solver="igl", iterations=ARAP_ITERATIONS):
    """:func:`precompute` on the Kuhn tetrahedra of a regular lattice.

    Our backend works on the grid directly, so the tetrahedra are only built
    for libigl.

    Parameters
    ----------
    lat : usdlattice.solve.lattice.Lattice
    fixed : (k,) int
    solver : {"igl", "ours"}
    iterations : int
    """
    if solver == "ours":
        from .arap_grid import GridArap  # noqa: WPS433

        return GridArap.on_lattice(lat, fixed, iterations)
    return precompute(lat.vertices(), lat.tets(), fixed, solver=solver, iterations=iterations)
