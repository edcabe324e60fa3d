"""A character standing in place that stays in an obstacle: move the whole stance, once.

A still sphere beside a spinning kick or a punch meets the body again and again: the
lattice pushes the body out frame by frame, the plants move, the legs cannot follow, and
the feet slide or the joints break. A person standing next to something that is in the
way stands a little farther from it. Here, when the body of a character that does not
travel (its pelvis ends less than ``DETOUR_TRAVEL`` from where it started) is within the
clearance of an obstacle on more than ``STANCE_CONTACT_FRAC`` of the clip's frames (0: on
any frame), the
whole motion is moved by one constant offset in the ground plane: the one, among
``STANCE_DIRECTIONS`` directions and lengths in steps of ``1 / STANCE_STEPS`` of the
deepest clearance missing, up to ``STANCE_REACH`` times that clearance, that leaves the
least penetration summed over the frames (shorter offsets first among equals: the
shortest move that clears). It is kept only when it removes at least
``1 - STANCE_KEEP`` of that sum. Moving the whole clip rigidly adds no pop, no slide and
no turn; what it costs is frames far from the obstacle moving too, and a bigger edit than
bending an arm: the default method tries the deformation first and keeps the moved
stance only where it gives the more plausible result
(:func:`usdlattice.methods.default.deform_default`).

NumPy only.
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K
from .path import travels


def stance_shift(P: np.ndarray, bones: np.ndarray, parents: np.ndarray, in_body: np.ndarray,
                 up: int, depth, scale: float = 1.0, search: bool = True, shifted=None):
    """The one offset that moves a standing character's whole stance out of its obstacles.

    Parameters
    ----------
    P : (F,J,3) float
        Joint positions (m).
    bones : (B,2) int
    parents : (J,) int
    in_body : (J,) bool
    up : int
    depth : callable
        ``depth(shift)``: with the whole body moved by ``shift`` (3,), how deep each bone's
        body (capsules or skin) is inside each obstacle, the margin included, ``(F,B,S)``
        (0 where clear).
    scale : float
        The character's height over ``REFERENCE_HEIGHT`` (lengths of the method scale
        with it).
    search : bool
        ``False``: only whether the stance may move (``info["eligible"]``), no search.
    shifted : callable, optional
        ``shifted(reach)`` gives ``depth_of(shift)``, each frame's largest ``depth(shift)``
        ``(F,)`` for shifts up to ``reach`` long, at less cost (the skin's
        :meth:`usdlattice.solve.skin.SkinBody.shifted_depth`): the search's candidates are
        measured with it.

    Returns
    -------
    shift : (3,) float
        Zero when the character travels, the contact is short, or no offset helps enough.
    info : dict
        ``eligible``, ``contact_frac``, ``before_m`` and ``after_m`` (the depth summed
        over the frames) of the choice; where the body was measured, ``contact`` (F,)
        bool, the frames it is in an obstacle, and ``met`` (S,) bool, the obstacles it
        is in at some frame (as it stands).
    """
    F = P.shape[0]
    zero = np.zeros(3)
    info = {"eligible": False, "contact_frac": 0.0, "before_m": 0.0, "after_m": 0.0}
    bones = np.asarray(bones, np.int64).reshape(-1, 2)
    if F < 2 or len(bones) == 0:
        return zero, info
    d = depth(zero)
    if d.size == 0:
        return zero, info
    d0 = d.max(axis=(1, 2))
    contact = d0 > 0
    info["contact"], info["met"] = contact, d.max(axis=(0, 1)) > 0
    info["contact_frac"] = float(contact.mean())
    info["before_m"] = float(d0.sum())
    if contact.mean() <= K.STANCE_CONTACT_FRAC:
        return zero, info
    if travels(P, parents, in_body, up, scale):
        return zero, info
    info["eligible"] = True
    if not search:
        return zero, info
    t_max = float(d0.max())
    axes = [a for a in range(3) if a != up]
    tried = []
    if shifted is None:
        def frame_depth(sh):
            return depth(sh).max(axis=(1, 2))
    else:
        frame_depth = shifted(t_max * K.STANCE_REACH)
    for k in range(K.STANCE_DIRECTIONS):
        ang = 2 * np.pi * k / K.STANCE_DIRECTIONS
        u = np.zeros(3)
        u[axes[0]], u[axes[1]] = np.cos(ang), np.sin(ang)
        for i in range(1, int(round(K.STANCE_STEPS * K.STANCE_REACH)) + 1):
            sh = u * t_max * i / K.STANCE_STEPS
            tried.append((float(frame_depth(sh).sum()), i, k, sh))
    low = min(t[0] for t in tried)
    # the least penetration; the shortest offset among those (nearly) as good
    best_sum, _, _, best = min((t for t in tried if t[0] <= low * (1 + 1e-3) + 1e-12),
                               key=lambda t: (t[1], t[2]))
    info["after_m"] = best_sum
    if best_sum > K.STANCE_KEEP * info["before_m"]:
        return zero, info
    return best, info


__all__ = ["stance_shift"]
