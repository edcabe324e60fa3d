"""Broad phase: which obstacles come near the body at all.

Every later stage (gaps, penetration, constraints, time windows, metrics, QA)
compares each bone with each sphere at each frame. A sphere that never comes
within reach of the body's swept bounds cannot change any of them, so it is
dropped before they run: their cost then grows with the *near* obstacles, not with
all of them.

The body's motion is cut into chunks of ``BROADPHASE_CHUNK`` frames; each chunk's
bounds are the box of all joints over its frames. Still spheres (one centre for the
whole clip, the common case) sit in a :class:`scipy.spatial.cKDTree` queried once
per chunk (up to :data:`DIRECT_PAIRS` sphere-chunk pairs they are tested against
every chunk box directly, the same test without the tree); moving spheres are tested chunk by chunk against their own swept boxes.
Memory is ``O(frames x joints + still spheres + frames x moving spheres)``, and the
dense ``(F,S,3)`` arrays are built for the near spheres only (:meth:`SphereSet.take`).

The test is conservative: a joint box contains every bone capsule's axis, so a
sphere whose distance to the box exceeds its radius plus ``reach`` is farther than
``reach`` from every capsule surface (with ``reach`` counting the body radius).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usdlattice import constants as K
from usdlattice.types import Obstacles


@dataclass
class SphereSet:
    """Sphere obstacles, still ones stored once.

    Attributes
    ----------
    names : list of str
        Prim path per sphere, in reading order (the order of every result).
    n_frames : int
    still : (S,) bool
        The sphere's centre and radius are the same at every frame.
    still_centers : (S,3) float
        Centre of each still sphere (meters; unused rows for moving ones).
    still_radii : (S,) float
        Radius of each still sphere (0: invisible).
    moving_index : (M,) int
        Sphere index of each moving sphere.
    moving_centers : (F,M,3) float
    moving_radii : (F,M) float
    """

    names: list
    n_frames: int
    still: np.ndarray
    still_centers: np.ndarray
    still_radii: np.ndarray
    moving_index: np.ndarray
    moving_centers: np.ndarray
    moving_radii: np.ndarray

    def never_there(self) -> np.ndarray:
        """Spheres of radius 0 (invisible) at every frame, ``(S,)`` bool."""
        out = self.still & ~(self.still_radii > 0)
        if self.moving_index.size:
            out[self.moving_index] = ~np.any(self.moving_radii > 0, axis=0)
        return out

    @property
    def n_spheres(self) -> int:
        return len(self.names)

    @classmethod
    def from_obstacles(cls, obst: Obstacles) -> "SphereSet":
        """Split dense ``(F,S,3)`` spheres into still and moving ones."""
        C, R = np.asarray(obst.centers, float), np.asarray(obst.radii, float)
        F, S = R.shape if R.ndim == 2 else (C.shape[0], 0)
        if S == 0 or F == 0:
            still = np.ones(S, bool)
        else:
            still = np.all(C == C[:1], axis=(0, 2)) & np.all(R == R[:1], axis=0)
        mi = np.flatnonzero(~still)
        return cls(names=list(obst.names), n_frames=F, still=still,
                   still_centers=C[0].copy() if F else np.zeros((S, 3)),
                   still_radii=R[0].copy() if F else np.zeros(S),
                   moving_index=mi, moving_centers=C[:, mi], moving_radii=R[:, mi])

    def near(self, P: np.ndarray, reach: float) -> np.ndarray:
        """Spheres that come within ``reach`` of the joints' swept bounds at some frame.

        Parameters
        ----------
        P : (F,J,3) float
            Joint positions (meters) at the spheres' frames.
        reach : float
            Distance (m) from the joint bounds to a sphere's surface within which it
            is kept; include the body radius.

        Returns
        -------
        (k,) int
            Sorted sphere indices.
        """
        P = np.asarray(P, float)
        if self.n_spheres == 0 or P.size == 0:
            return np.zeros(0, np.int64)
        lo, hi = chunk_bounds(P, K.BROADPHASE_CHUNK)
        keep = np.zeros(self.n_spheres, bool)
        si = np.flatnonzero(self.still & (self.still_radii > 0))
        if si.size:
            keep[si[_near_still(self.still_centers[si], self.still_radii[si], lo, hi, reach)]] = True
        if self.moving_index.size:
            keep[self.moving_index[_near_moving(self.moving_centers, self.moving_radii, lo, hi,
                                                reach)]] = True
        return np.flatnonzero(keep)

    def take(self, ids) -> Obstacles:
        """The spheres ``ids`` (sorted) as dense :class:`Obstacles`."""
        ids = np.asarray(ids, np.int64)
        F = self.n_frames
        C = np.empty((F, ids.size, 3))
        R = np.empty((F, ids.size))
        st = self.still[ids]
        C[:, st] = self.still_centers[ids[st]][None]
        R[:, st] = self.still_radii[ids[st]][None]
        if np.any(~st):
            pos = np.searchsorted(self.moving_index, ids[~st])
            C[:, ~st] = self.moving_centers[:, pos]
            R[:, ~st] = self.moving_radii[:, pos]
        return Obstacles(names=[self.names[i] for i in ids], centers=C, radii=R)


def chunk_bounds(P: np.ndarray, chunk: int):
    """Box of all joints over each run of ``chunk`` frames.

    Parameters
    ----------
    P : (F,J,3) float
    chunk : int

    Returns
    -------
    lo, hi : (C,3) float
        ``C = ceil(F / chunk)``; chunk ``c`` covers frames ``[c*chunk, (c+1)*chunk)``.
    """
    F = P.shape[0]
    starts = np.arange(0, F, max(int(chunk), 1))
    flat_lo = P.min(axis=1)
    flat_hi = P.max(axis=1)
    return np.minimum.reduceat(flat_lo, starts, axis=0), np.maximum.reduceat(flat_hi, starts, axis=0)


def _box_distance(c, lo, hi):
    """Distance from points to boxes (broadcast), ``(...) float``."""
    return np.linalg.norm(np.maximum(np.maximum(lo - c, c - hi), 0.0), axis=-1)


#: Up to this many (sphere, chunk) pairs the still spheres are tested against every chunk
#: box directly (blocks of NumPy, the same test): no KD-tree to build, and no
#: ``scipy.spatial`` to import (60-100 ms of a fresh process).
DIRECT_PAIRS = 1_000_000


def _near_still(C, R, lo, hi, reach):
    """Indices into ``C`` of still spheres within ``reach`` of any chunk box."""
    if len(C) * len(lo) <= DIRECT_PAIRS:
        hit = np.zeros(len(C), bool)
        step = max(1, 65536 // max(len(lo), 1))
        for s0 in range(0, len(C), step):  # bounded temporaries
            c = C[s0:s0 + step, None, :]
            d = _box_distance(c, lo[None], hi[None])
            hit[s0:s0 + step] = (d - R[s0:s0 + step, None] <= reach).any(axis=1)
        return np.flatnonzero(hit)
    from scipy.spatial import cKDTree

    tree = cKDTree(C)
    mid = 0.5 * (lo + hi)
    half = 0.5 * np.linalg.norm(hi - lo, axis=1)
    cand = tree.query_ball_point(mid, half + reach + float(R.max()))
    hit = np.zeros(len(C), bool)
    for c, idx in enumerate(cand):
        if not idx:
            continue
        idx = np.asarray(idx, np.int64)
        idx = idx[~hit[idx]]
        if idx.size:
            d = _box_distance(C[idx], lo[c], hi[c])
            hit[idx[d - R[idx] <= reach]] = True
    return np.flatnonzero(hit)


def _near_moving(C, R, lo, hi, reach):
    """Indices (into the moving spheres) of those within ``reach`` of their frame's chunk box.

    ``C`` is ``(F,M,3)``, ``R`` is ``(F,M)``; chunks as in :func:`chunk_bounds`.
    """
    F = C.shape[0]
    chunk = max(int(K.BROADPHASE_CHUNK), 1)
    frame_chunk = np.arange(F) // chunk
    hit = np.zeros(C.shape[1], bool)
    for f0 in range(0, F, 256):  # bounded temporaries whatever the clip length
        f1 = min(F, f0 + 256)
        ck = frame_chunk[f0:f1]
        d = _box_distance(C[f0:f1], lo[ck][:, None, :], hi[ck][:, None, :])
        ok = (R[f0:f1] > 0) & (d - R[f0:f1] <= reach)
        hit |= ok.any(axis=0)
    return np.flatnonzero(hit)


def reach_for(P: np.ndarray, up: int, body_radius: float, margin: float) -> float:
    """How near (m) a sphere must come to the joints' bounds to matter.

    The body radius and margin, ``IDLE_DISTANCE`` scaled with the character (the farthest any stage looks:
    time-window ramps, nearness, idle frames), and room for the deformation itself
    to bring the body nearer: ``BROADPHASE_MOTION_FRAC`` of the body's height.

    Parameters
    ----------
    P : (F,J,3) float
    up : int
    body_radius, margin : float
    """
    height = float(np.ptp(P[..., up])) if P.size else 0.0
    # IDLE_DISTANCE is a length of a REFERENCE_HEIGHT character (constants): scaled here
    idle = K.IDLE_DISTANCE * max(height, 1e-3) / K.REFERENCE_HEIGHT
    return float(body_radius + margin + idle + K.BROADPHASE_MOTION_FRAC * height)


def near_in_frames(P: np.ndarray, centers: np.ndarray, radii: np.ndarray, reach: float):
    """Indices of the dense spheres ``(F,S)`` that come within ``reach`` of ``P``'s bounds.

    Parameters
    ----------
    P : (F,J,3) float
    centers : (F,S,3) float
    radii : (F,S) float
    reach : float

    Returns
    -------
    (k,) int
    """
    return SphereSet.from_obstacles(Obstacles(names=[""] * radii.shape[1], centers=centers,
                                              radii=radii)).near(P, reach)


def enclosing(obstacles: Obstacles, P: np.ndarray, body_radius: float,
              min_radius: float = 0.0) -> np.ndarray:
    """Spheres that hold the whole body inside them on every frame they are there, and are
    at least ``min_radius`` large: a dome, a sky or a set's enclosure, not an obstacle to
    step out of (a ball over a character is one: the method moves it out).

    Parameters
    ----------
    obstacles : Obstacles
        Dense spheres ``(F,S)`` (radius 0 where a sphere is not there).
    P : (F,J,3) float
        Joint positions (m).
    body_radius : float
        Every joint, this far around it, must be inside.
    min_radius : float
        Smaller spheres are obstacles whatever they hold.

    Returns
    -------
    (S,) bool
        Present on some frame, at least ``min_radius`` on each, and on each every joint
        lies deeper inside than ``body_radius``.
    """
    C, R = np.asarray(obstacles.centers, float), np.asarray(obstacles.radii, float)
    S = R.shape[1] if R.ndim == 2 else 0
    out = np.zeros(S, bool)
    P = np.asarray(P, float)
    if S == 0 or P.size == 0:
        return out
    for s in range(S):
        on = R[:, s] > 0
        if not on.any():
            continue
        far = np.linalg.norm(P[on] - C[on, s][:, None, :], axis=-1).max(axis=1)
        out[s] = bool(np.all(far + body_radius < R[on, s]) and R[on, s].min() >= min_radius)
    return out


def near_obstacles(sset: SphereSet, poses, reach: float, body_radius: float, up: int):
    """The spheres that come within ``reach`` of any of ``poses``, less those that hold
    the first pose's whole body on every frame and are ``ENCLOSURE_HEIGHTS`` times its
    height or more (:func:`enclosing`).

    Parameters
    ----------
    sset : SphereSet
    poses : list of (F,J,3) float
        The source's joints first (it decides the enclosures), then any result's.
    reach, body_radius : float
    up : int

    Returns
    -------
    obstacles : Obstacles
        The near spheres, dense.
    ids : (k,) int
        Their indices in ``sset``.
    enclosed : (e,) int
        The indices left out as enclosures.
    """
    ids = sset.near(poses[0], reach)
    for Q in poses[1:]:
        ids = np.union1d(ids, sset.near(Q, reach))
    P = poses[0]
    height = float(np.ptp(P[..., up])) if P.size else 0.0
    enc = enclosing(sset.take(ids), P, body_radius, K.ENCLOSURE_HEIGHTS * height)
    enclosed, ids = ids[enc], ids[~enc]
    return sset.take(ids), ids, enclosed


def enclosure_note(sset: SphereSet, enclosed) -> str:
    """The one line that says which spheres :func:`near_obstacles` left out as enclosures
    ("" for none)."""
    enclosed = np.asarray(enclosed, np.int64)
    if not enclosed.size:
        return ""
    dome = sset.take(enclosed[:1])
    return (f"{enclosed.size} sphere(s) hold the whole body inside them on every frame (the "
            f"first, {dome.names[0]}, radius {float(dome.radii.max()):.3g} m): taken for a dome "
            "or an enclosure, not an obstacle, and left out")


def cull(obstacles: Obstacles, P: np.ndarray, reach: float):
    """The obstacles with only the spheres near the body (capsule obstacles kept).

    Parameters
    ----------
    obstacles : Obstacles or SphereSet
    P : (F,J,3) float
    reach : float

    Returns
    -------
    near : Obstacles
    ids : (k,) int
        The kept spheres' indices.
    """
    sset = obstacles if isinstance(obstacles, SphereSet) else SphereSet.from_obstacles(obstacles)
    ids = sset.near(P, reach)
    out = sset.take(ids)
    if isinstance(obstacles, Obstacles):
        out.capsules, out.capsule_radii = obstacles.capsules, obstacles.capsule_radii
        out.capsule_names = obstacles.capsule_names
    return out, ids
