"""Foot plants of a motion: which joints are feet, and when each is down.

Pure NumPy; thresholds are fractions of the body's height (``constants``).
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K


def body_height(P: np.ndarray, up: int, ground: float) -> float:
    """Tallest joint height above the ground over the clip (m)."""
    return float(max(np.max(P[..., up]) - ground, 1e-3))


def length_scale(P: np.ndarray, up: int, ground: float) -> float:
    """The character's size relative to ``REFERENCE_HEIGHT``: the factor on every length
    of the method marked "(scaled)" in :mod:`usdlattice.constants`.

    Parameters
    ----------
    P : (F,J,3) float
        Joint positions (m) of the body joints.
    up : int
    ground : float
    """
    return body_height(P, up, ground) / K.REFERENCE_HEIGHT


def planted(P: np.ndarray, up: int, ground: float, dt: np.ndarray, joints=None):
    """Foot plants of the source: near-ground, slow joints.

    Parameters
    ----------
    P : (F,J,3) float
    up : int
    ground : float or usdlattice.usd.scene.GroundMesh
    dt : (F,) float
        Seconds between samples (``dt[0]`` repeats ``dt[1]``).
    joints : (J,) bool, optional
        Candidate joints (default: all).

    Returns
    -------
    feet : (J,) bool
        Joints that ever come near the ground (feet and toes).
    plant : (F,J) bool
        Frames where each foot joint is planted.
    """
    F, J = P.shape[:2]
    if hasattr(ground, "height"):  # a ground mesh: heights under each joint
        base = ground.height(P.reshape(-1, 3)).reshape(F, J)
        H = body_height(P, up, float(base.min()))
    else:
        base = float(ground)
        H = body_height(P, up, base)
    h = P[..., up] - base
    cand = np.ones(J, bool) if joints is None else joints.copy()
    minh = h.min(axis=0)
    feet = cand & (minh < K.PLANT_HEIGHT_FRAC * H)
    if F < 2:
        return feet, np.zeros((F, J), bool) | feet[None]
    v = np.zeros((F, J))
    d = np.linalg.norm(np.diff(P, axis=0), axis=-1) / np.maximum(dt[1:, None], 1e-9)
    v[1:-1] = np.minimum(d[:-1], d[1:])
    v[0], v[-1] = d[0], d[-1]
    plant = feet[None] & (h - minh[None] < 0.5 * K.PLANT_HEIGHT_FRAC * H) & \
        (v < K.PLANT_SPEED_FRAC * H)
    return feet, plant
