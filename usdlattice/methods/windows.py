"""Time windows of the default method: where a long window splits.

A window is a run of frames the deformation touches (its blend weight > 0). Two
contacts closer in time than their ramps share one window; when the body gets
clear in between (farther than ``IDLE_DISTANCE`` from every obstacle at some frame),
the window splits there, so each contact gets its own lattice, its own iterations
and its own best-effort note. At such a frame every joint's nearness weight is 0
(no joint is within ``IDLE_DISTANCE`` of an obstacle), so neither window moves the
body there and the split adds no discontinuity.
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K


def split_where_clear(frames: np.ndarray, active: np.ndarray, gap: np.ndarray) -> list:
    """Split a window's frames between contacts where the body is clear.

    Parameters
    ----------
    frames : (n,) int
        Consecutive frame indices of one window.
    active : (F,) bool
        Frames that need clearance (body within the clearance of an obstacle).
    gap : (F,) float
        Source body-to-obstacle gap per frame (m, in units of a ``REFERENCE_HEIGHT``
        character: the caller divides by the length scale).

    Returns
    -------
    list of (m,) int
        The pieces, in order; ``[frames]`` when the body is never clear between two
        contacts. Each cut is at the clearest frame between two contacts, which
        starts the later piece.
    """
    frames = np.asarray(frames, dtype=np.int64)
    act = np.flatnonzero(active[frames])
    if act.size < 2:
        return [frames]
    cuts = []
    breaks = np.flatnonzero(np.diff(act) > 1)
    for b in breaks:
        lo, hi = act[b] + 1, act[b + 1]          # local indices strictly between contacts
        between = gap[frames[lo:hi]]
        k = int(np.argmax(between))
        if between[k] >= K.IDLE_DISTANCE:
            cuts.append(lo + k)
    return np.split(frames, cuts) if cuts else [frames]
