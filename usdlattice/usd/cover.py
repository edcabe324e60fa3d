"""Cover a box, a capsule or a cylinder with spheres: the obstacles the method avoids.

Everything downstream of the reader (the broad phase, the lattice's targets, the
measures) takes spheres. A ``UsdGeom.Cube``, ``Capsule`` or ``Cylinder`` is read as the
spheres of :func:`shape_cover`, whose union holds the whole shape (a conservative cover:
the body is kept out of all of it, and out of a thin skin around it, at most
``COVER_CELL_FRAC`` of its thinnest extent thick for a box, about 3 % of the radius for
a capsule).

NumPy only; lengths in the shape's own (scaled) frame, stage units.
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K


def _grid(half: np.ndarray, cell_frac: float, max_spheres: int):
    """Cell centres ``(N,3)`` and the cell size ``(3,)`` of a grid over the box of half
    extents ``half``: cells about ``cell_frac`` of the thinnest extent, coarser where
    that would pass ``max_spheres`` cells, at least one across each extent."""
    ext = 2.0 * np.maximum(half, 0.0)
    thin = float(ext.min())
    vol = float(np.prod(ext))
    c = max(cell_frac * thin, (vol / max(max_spheres, 1)) ** (1.0 / 3.0), 1e-300)
    n = np.maximum(np.ceil(ext / c - 1e-9), 1).astype(int)
    while int(np.prod(n)) > max_spheres and np.any(n > 1):
        c *= 1.1
        n = np.maximum(np.ceil(ext / c - 1e-9), 1).astype(int)
    size = ext / n
    axes = [(-half[i] + size[i] * (np.arange(n[i]) + 0.5)) for i in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return g, size


def cover_box(half, cell_frac: float = K.COVER_CELL_FRAC,
              max_spheres: int = K.COVER_MAX_SPHERES):
    """Spheres whose union holds the box ``[-half, half]``: one per cell of a grid, each
    through its cell's corners.

    Parameters
    ----------
    half : (3,) float
        Half extents.

    Returns
    -------
    centers : (K,3) float
    radii : (K,) float
    protrusion : float
        How far the union reaches beyond the box at most.
    """
    half = np.asarray(half, float)
    g, size = _grid(half, cell_frac, max_spheres)
    rho = 0.5 * float(np.linalg.norm(size))
    return g, np.full(len(g), rho), rho - 0.5 * float(size.min())


def cover_cylinder(radius: float, half_height: float, axis: int,
                   cell_frac: float = K.COVER_CELL_FRAC,
                   max_spheres: int = K.COVER_MAX_SPHERES):
    """Spheres whose union holds the cylinder of ``radius`` about ``axis`` from
    ``-half_height`` to ``half_height``: one per cell of a grid over its bounding box
    that meets it, each round the part of its cell inside the cylinder (read off 9 x 9 x 9
    points of the cell, the sphere widened by their spacing, so that nothing between them
    is missed).

    Returns
    -------
    centers : (K,3) float
    radii : (K,) float
    protrusion : float
        How far the union reaches beyond the cylinder at most.
    """
    r, h = float(radius), float(half_height)
    half = np.full(3, r)
    half[axis] = h
    g, size = _grid(half, cell_frac, max_spheres)
    across = [i for i in range(3) if i != axis]
    u = (np.arange(9) / 8.0 - 0.5)
    local = np.stack(np.meshgrid(u, u, u, indexing="ij"), axis=-1).reshape(-1, 3) * size
    pad = 0.5 * float(np.linalg.norm(size / 8.0))
    centers, radii = [], []
    for c in g:
        pts = c + local
        inside = pts[np.linalg.norm(pts[:, across], axis=1) <= r]
        if not len(inside):
            continue
        mid = 0.5 * (inside.min(axis=0) + inside.max(axis=0))
        centers.append(mid)
        radii.append(float(np.linalg.norm(inside - mid, axis=1).max()) + pad)
    C, R = np.array(centers).reshape(-1, 3), np.array(radii)
    beyond = max(float(np.max(np.linalg.norm(C[:, across], axis=1) + R - r)),
                 float(np.max(np.abs(C[:, axis]) + R - h)))
    return C, R, beyond


def cover_capsule(radius: float, half_height: float, axis: int,
                  step_frac: float = K.COVER_CAPSULE_STEP):
    """Spheres whose union holds the capsule of ``radius`` about the segment from
    ``-half_height`` to ``half_height`` along ``axis``: centres on the segment at most
    ``step_frac * radius`` apart, each of radius ``sqrt(radius^2 + (step / 2)^2)`` (a
    point within ``radius`` of the segment is within that of the nearest centre).

    Returns
    -------
    centers : (K,3) float
    radii : (K,) float
    protrusion : float
        How far the union reaches beyond the capsule at most.
    """
    r, h = float(radius), max(float(half_height), 0.0)
    n = max(int(np.ceil(2.0 * h / max(step_frac * r, 1e-300) - 1e-9)), 0) + 1
    t = np.linspace(-h, h, n) if n > 1 else np.zeros(1)
    step = 2.0 * h / (n - 1) if n > 1 else 0.0
    c = np.zeros((n, 3))
    c[:, axis] = t
    rho = float(np.hypot(r, 0.5 * step))
    return c, np.full(n, rho), rho - r


def shape_cover(kind: str, dims: dict, scale: np.ndarray):
    """The cover of one shape prim in its own frame, scaled.

    Parameters
    ----------
    kind : str
        ``"Cube"``, ``"Capsule"`` or ``"Cylinder"``.
    dims : dict
        ``size`` (Cube), or ``radius``, ``height`` and ``axis`` (0, 1 or 2).
    scale : (3,) float
        The length of each of the prim's local axes in the world (its transform's scale).

    Returns
    -------
    centers : (K,3) float
        In the prim's local axes, scaled (divide by ``scale`` for its own coordinates).
    radii : (K,) float
        Stage units.
    protrusion : float
        How far the union reaches beyond the shape at most (stage units).
    """
    s = np.asarray(scale, float)
    if kind == "Cube":
        return cover_box(0.5 * float(dims["size"]) * s)
    a = int(dims["axis"])
    across = [i for i in range(3) if i != a]
    h = 0.5 * float(dims["height"]) * float(s[a])
    if kind == "Capsule":
        # scaled unevenly, the section is an ellipse and the caps half ellipsoids: their bound
        return cover_capsule(float(dims["radius"]) * float(s.max()), h, a)
    return cover_cylinder(float(dims["radius"]) * float(s[across].max()), h, a)


__all__ = ["shape_cover", "cover_box", "cover_capsule", "cover_cylinder"]
