"""The default cell size and body radius for a character's own size.

``constants.CELL_SIZE`` and ``BODY_RADIUS`` (and the margin, an eighth of the body radius)
are lengths for a person of about ``REFERENCE_HEIGHT``. A character within
``DEFAULT_SIZE_BAND`` of that size keeps them as they are; a 12 cm toy or a 15 m giant
gets them in proportion to its size, so that ``usdlattice apply toy.usda`` without
options treats it as it treats a person. Between the two, the factor blends
geometrically, so that it never jumps. NumPy only.
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K
from .body import body_extent


def default_scale(P: np.ndarray, parents: np.ndarray, world: np.ndarray | None = None) -> float:
    """The factor on the default cell size, body radius and margin for a character.

    The character's size is the largest extent of its body joints along any axis at any
    one frame (:func:`usdlattice.solve.body.body_extent`: its height standing, its length
    lying down), over ``REFERENCE_HEIGHT``: ``s``. With the band ``(lo, hi)``, the factor
    is 1 for ``lo <= s <= hi``, ``s`` itself for ``s <= lo**2`` and ``s >= hi**2``, and
    ``(s / hi)**2`` (``(s / lo)**2``) between: continuous and increasing in ``s``.

    Parameters
    ----------
    P : (F,J,3) float
        Joint positions (m).
    parents : (J,) int
    world : (F,J,4,4) float, optional
        World matrices: bones that only stretch count as body
        (:func:`usdlattice.solve.body.joint_classes`).

    Returns
    -------
    float
        1.0 for an empty or degenerate clip.
    """
    P = np.asarray(P, float)
    if P.ndim != 3 or P.shape[0] == 0 or P.shape[1] == 0:
        return 1.0
    ext = float(body_extent(P, np.asarray(parents), world).max())
    if not (np.isfinite(ext) and ext > 0):
        return 1.0
    return _band_factor(ext / K.REFERENCE_HEIGHT)


def _band_factor(s: float, band=None) -> float:
    """The factor of :func:`default_scale` for a size ratio ``s`` (> 0)."""
    lo, hi = K.DEFAULT_SIZE_BAND if band is None else band
    s = float(s)
    if s > hi:
        return s if s >= hi * hi else (s / hi) ** 2
    if s < lo:
        return s if s <= lo * lo else (s / lo) ** 2
    return 1.0


__all__ = ["default_scale"]
