"""How far two computations of the same joint transform may differ, from the precision
of the authored values.

A SkelAnimation's components are stored as USD value types (``float3[]`` translations,
``quatf[]`` rotations, ``half3[]`` scales: the only types UsdSkel composes). Two correct
compositions of them, ours in double and UsdSkel's in float, differ by roundoff, and
by the quaternions' distance from unit length (UsdSkel does not normalise them; we do).
So the tolerance is relative to the magnitude of the values (the scale of each row of
the rotation block, the length of the translation) and follows the precision of their
types (:data:`usdlattice.constants.PRECISION`): with half scales a row of the rotation
block is only known to 2^-10 ≈ 1e-3 of its scale, float translations to 2^-23 ≈ 1e-7.

NumPy only; no ``pxr``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdlattice.constants import ANIM_ARITHMETIC_ULPS, ANIM_VALUE_ULPS, ANIM_WARN_REL, PRECISION


def type_precision(type_name: str | None) -> float:
    """Unit roundoff of a USD value type name (``"half3[]"``, ``"quatf[]"``, ...).

    Unknown or missing names count as float (UsdSkel's schema types).
    """
    name = (type_name or "").lower()
    if name.startswith(("half", "quath")):
        return PRECISION["half"]
    if name.startswith(("double", "quatd", "matrix")):
        return PRECISION["double"]
    return PRECISION["float"]


@dataclass
class Mismatch:
    """The worst entry of one comparison.

    Attributes
    ----------
    ratio : float
        Mismatch over tolerance (at most 1: within the values' precision).
    rel : float
        Mismatch relative to the entry's magnitude.
    tol : float
        The relative tolerance at that entry.
    joint : int
        Index (in the compared arrays' order) of the joint.
    part : str
        ``"rotation/scale"`` or ``"translation"``.
    """

    ratio: float
    rel: float
    tol: float
    joint: int
    part: str

    @property
    def within_precision(self) -> bool:
        return self.ratio <= 1.0

    @property
    def plausible(self) -> bool:
        """Beyond the types' precision but small enough to be data precision (warn)."""
        return self.rel <= ANIM_WARN_REL


def relative_tolerances(type_names: dict | None) -> tuple[float, float]:
    """Relative tolerances of the rotation block's rows and of the translation row.

    Parameters
    ----------
    type_names : dict
        ``{"translations": "float3[]", "rotations": "quatf[]", "scales": "half3[]"}``.

    Returns
    -------
    rot, trans : float
    """
    tn = type_names or {}
    arith = ANIM_ARITHMETIC_ULPS * 2.0 * PRECISION["float"]
    rot = 2.0 * ANIM_VALUE_ULPS * (type_precision(tn.get("rotations"))
                                   + type_precision(tn.get("scales"))) + arith
    trans = 2.0 * ANIM_VALUE_ULPS * type_precision(tn.get("translations")) + arith
    return rot, trans


def anim_mismatch(M: np.ndarray, L: np.ndarray, t: np.ndarray, s: np.ndarray,
                  type_names: dict | None = None) -> Mismatch:
    """Compare local matrices composed from the components with UsdSkel's.

    Parameters
    ----------
    M, L : (A,4,4) float
        Row-vector local matrices: ours (``pose.compose``) and UsdSkel's.
    t, s : (A,3) float
        The translations and scales they were composed from (their magnitudes).
    type_names : dict, optional
        USD value type of each component (see :func:`relative_tolerances`).

    Returns
    -------
    Mismatch
    """
    M = np.asarray(M, np.float64)
    L = np.asarray(L, np.float64)
    if M.size == 0:
        return Mismatch(0.0, 0.0, 1.0, -1, "rotation/scale")
    rot_tol, trans_tol = relative_tolerances(type_names)
    tiny = np.finfo(np.float64).tiny
    d = np.abs(M - L)
    d = np.where(np.isnan(d), np.inf, d)
    # row i of the rotation block is scale_i times a rotation row; the last column is 0/1
    rot_mag = np.maximum(np.abs(np.asarray(s, np.float64)), tiny)[:, :, None]
    rot_rel = np.concatenate([d[:, :3, :3] / rot_mag, d[:, :3, 3:]], axis=2).max(axis=(1, 2))
    t_mag = np.maximum(np.abs(np.asarray(t, np.float64)).max(axis=1), tiny)
    trans_rel = np.maximum(d[:, 3, :3].max(axis=1) / t_mag, np.abs(d[:, 3, 3]))
    rot_ratio, trans_ratio = rot_rel / rot_tol, trans_rel / trans_tol
    jr, jt = int(np.argmax(rot_ratio)), int(np.argmax(trans_ratio))
    if rot_ratio[jr] >= trans_ratio[jt]:
        return Mismatch(float(rot_ratio[jr]), float(rot_rel[jr]), rot_tol, jr, "rotation/scale")
    return Mismatch(float(trans_ratio[jt]), float(trans_rel[jt]), trans_tol, jt, "translation")
