"""Build a regular lattice over a motion and locate points in it.

The lattice is an axis-aligned grid of cubes of edge ``h`` (meters). Vertices are
numbered in C order, ``index = (i * ny + j) * nz + k`` for grid coordinates
``(i, j, k)``; ``shape`` is the vertex count along each axis. Each cube is split
into six tetrahedra along its main diagonal in grid coordinates (the
Freudenthal/Kuhn split), which conforms across neighbouring cubes.

A split along one diagonal is not symmetric under a reflection, so the same motion
authored Y-up and Z-up would deform differently if the grid simply followed the
stage's axes. The grid coordinates therefore follow one frame for every up axis,
the right-handed ``(x, up, x × up)``: for a Y-up stage that is ``(x, y, z)``; for a
Z-up stage ``(x, z, -y)``, so its grid counts along y from the +y end
(``Lattice.mirror``). The tets, ARAP and trilinear weights then see the same grid
whichever way the stage is up; no stage is ever rotated.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdlattice.errors import SettingsError

# The 8 corners of a unit cube, as (di, dj, dk), in the order used by trilinear weights.
CORNERS = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0],
                    [0, 0, 1], [1, 0, 1], [0, 1, 1], [1, 1, 1]], dtype=np.int64)
# Six tets per cube sharing the diagonal corner 0 -> corner 7 (indices into CORNERS).
_KUHN = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7],
                  [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]], dtype=np.int64)


@dataclass(frozen=True)
class Lattice:
    """A regular grid.

    Attributes
    ----------
    origin : (3,) float
        Position of vertex (0, 0, 0), meters.
    h : float
        Cell edge, meters.
    shape : (3,) int
        Vertex count along x, y, z.
    up : int
        Index of the up axis (1 for Y-up, 2 for Z-up).
    mirror : int
        Axis whose grid coordinate counts from its high end down (-1: none); see the
        module docstring. ``origin`` is then the vertex at that axis's high end.
    """

    origin: np.ndarray
    h: float
    shape: tuple
    up: int
    mirror: int = -1

    @property
    def step(self) -> np.ndarray:
        """Signed spacing along each axis, ``(3,) float`` (``-h`` on the mirrored one)."""
        s = np.full(3, float(self.h))
        if self.mirror >= 0:
            s[self.mirror] = -s[self.mirror]
        return s

    @property
    def n_vertices(self) -> int:
        nx, ny, nz = self.shape
        return int(nx * ny * nz)

    @property
    def cell_shape(self) -> tuple:
        return tuple(int(s - 1) for s in self.shape)

    def vertices(self) -> np.ndarray:
        """Rest vertex positions.

        Returns
        -------
        V : (n,3) float
        """
        axes = [np.arange(s, dtype=float) for s in self.shape]
        g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        return self.origin[None, :] + self.step * g

    def index(self, ijk: np.ndarray) -> np.ndarray:
        """Flat vertex index of grid coordinates ``ijk`` ``(...,3) int``."""
        nx, ny, nz = self.shape
        ijk = np.asarray(ijk, dtype=np.int64)
        return (ijk[..., 0] * ny + ijk[..., 1]) * nz + ijk[..., 2]

    def hexes(self) -> np.ndarray:
        """Cells as 8 vertex indices in :data:`CORNERS` order.

        Returns
        -------
        H : (m,8) int
        """
        cx, cy, cz = self.cell_shape
        c = np.stack(np.meshgrid(np.arange(cx), np.arange(cy), np.arange(cz), indexing="ij"),
                     axis=-1).reshape(-1, 1, 3)
        return self.index(c + CORNERS[None, :, :])

    def tets(self) -> np.ndarray:
        """Six tetrahedra per cell, positively oriented.

        Returns
        -------
        T : (6m,4) int
        """
        H = self.hexes()
        T = H[:, _KUHN].reshape(-1, 4)
        V = self.vertices()
        a, b, c, d = (V[T[:, i]] for i in range(4))
        vol = np.einsum("ij,ij->i", np.cross(b - a, c - a), d - a)
        flip = vol < 0
        T[flip, 1], T[flip, 2] = T[flip, 2].copy(), T[flip, 1].copy()
        return T

    def bottom(self) -> np.ndarray:
        """Flat indices of the bottom layer (lowest along the up axis), ``(k,) int``."""
        ijk = np.stack(np.meshgrid(*[np.arange(s) for s in self.shape], indexing="ij"),
                       axis=-1).reshape(-1, 3)
        return np.flatnonzero(ijk[:, self.up] == 0)

    def locate(self, P: np.ndarray):
        """Cell and trilinear weights of points.

        Points outside the grid are assigned the nearest boundary cell with
        coordinates outside [0, 1] (trilinear extrapolation), so the map stays exact
        for an affine deformation.

        Parameters
        ----------
        P : (...,3) float

        Returns
        -------
        corners : (...,8) int
            Flat vertex indices of the cell corners.
        weights : (...,8) float
            Trilinear weights, summing to 1.
        """
        P = np.asarray(P, dtype=float)
        g = (P - self.origin) / self.step
        cells = np.asarray(self.cell_shape)
        c = np.clip(np.floor(g).astype(np.int64), 0, cells - 1)
        t = g - c
        corners = self.index(c[..., None, :] + CORNERS)
        w = np.ones(P.shape[:-1] + (8,))
        for axis in range(3):
            ta = t[..., axis:axis + 1]
            w = w * np.where(CORNERS[:, axis] == 1, ta, 1.0 - ta)
        return corners, w

    def grid_coords(self, P: np.ndarray) -> np.ndarray:
        """Continuous grid coordinates ``(...,3)`` of points (vertex units)."""
        return (np.asarray(P, dtype=float) - self.origin) / self.step


def build(lo: np.ndarray, hi: np.ndarray, h: float, up: int, ground: float,
          pad: float = 0.0, max_vertices: int | None = None) -> Lattice:
    """Regular lattice over an axis-aligned box, its bottom on the ground.

    Parameters
    ----------
    lo, hi : (3,) float
        Box of the motion (meters).
    h : float
        Cell edge (meters).
    up : int
        Up axis index.
    ground : float
        Ground height along ``up``; the bottom layer of vertices sits here.
    pad : float
        Extra margin on every side but the bottom (meters).
    max_vertices : int, optional
        Refuse lattices with more vertices.

    Returns
    -------
    Lattice
        On a Z-up stage its grid counts along y from the +y end (``mirror = 1``): the
        grid frame is ``(x, up, x × up)`` for every up axis (module docstring).
    """
    if not (np.isfinite(h) and h > 0):
        raise SettingsError(f"cell size must be a positive number of meters, got {h!r}")
    lo = np.asarray(lo, dtype=float) - pad
    hi = np.asarray(hi, dtype=float) + pad
    lo[up] = min(ground, lo[up] + pad)
    ext = np.maximum(hi - lo, h)
    n_f = np.ceil(ext / h - 1e-9) + 1
    if not (np.all(np.isfinite(n_f)) and np.isfinite(ground)):
        raise SettingsError("the motion's bounding box is not finite; check the stage's units "
                            "and the animation data")
    if max_vertices is not None and float(np.prod(n_f)) > max_vertices and \
            float(np.prod(n_f)) > 2.0 ** 62:  # too big to even count in integers
        raise SettingsError(
            f"the lattice would have {float(np.prod(n_f)):.3g} vertices, more than "
            f"--max-vertices {max_vertices}; the motion spans {float(np.max(hi - lo)):.3g} m: "
            "check the stage's units (metersPerUnit) or use a much larger --cell-size")
    n = n_f.astype(np.int64)
    # centre the grid on the box horizontally so rounding is symmetric
    origin = lo.copy()
    for a in range(3):
        if a != up:
            origin[a] -= 0.5 * ((n[a] - 1) * h - ext[a])
    count = int(np.prod(n))
    if max_vertices is not None and count > max_vertices:
        what = f"the lattice would have {count} vertices ({n[0]}x{n[1]}x{n[2]}), more than " \
               f"--max-vertices {max_vertices}"
        suggest = _fitting_cell_size(hi - lo, h, max_vertices)
        if suggest is None:
            raise SettingsError(f"{what}; a lattice needs at least 8 vertices, raise "
                                "--max-vertices")
        raise SettingsError(f"{what}; use --cell-size {suggest:g} or larger")
    mirror = -1
    if int(up) == 2:  # x × z = -y: the grid's third axis runs toward -y
        mirror = 1
        origin[1] += (n[1] - 1) * h
    return Lattice(origin=origin, h=float(h), shape=tuple(int(v) for v in n), up=int(up),
                   mirror=mirror)


def _fitting_cell_size(size: np.ndarray, h: float, max_vertices: int):
    """The smallest "round" cell size (3 significant digits, >= ``h``) whose lattice over a box
    of ``size`` has at most ``max_vertices`` vertices (None when no cell size can)."""
    if max_vertices < 8:
        return None
    size = np.maximum(np.asarray(size, dtype=float), 0.0)

    def count(c):
        return float(np.prod(np.ceil(np.maximum(size, c) / c - 1e-9) + 1))

    c = max(h, (float(np.prod(np.maximum(size, h))) / max_vertices) ** (1.0 / 3.0))
    for _ in range(2000):
        e = 10.0 ** (np.floor(np.log10(c)) - 2)
        r = float(np.ceil(c / e - 1e-9) * e)  # round up to 3 significant digits
        if count(r) <= max_vertices:
            return float(f"{r:.3g}")
        c *= 1.01
    return None


def deform_points(lat: Lattice, U: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Move points with the lattice: same cell, same trilinear coordinates.

    Parameters
    ----------
    lat : Lattice
    U : (n,3) float
        Deformed vertex positions.
    P : (...,3) float
        Rest-space points.

    Returns
    -------
    Q : (...,3) float
    """
    corners, w = lat.locate(P)
    return np.einsum("...k,...kd->...d", w, U[corners])
