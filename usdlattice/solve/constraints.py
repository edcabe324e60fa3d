"""Constraints stage: lattice vertex targets from body/obstacle overlaps.

Visits, per frame and per obstacle, only the lattice vertices inside the
obstacle's bounding box (rasterised onto the grid); never every vertex against
every bone. Memory stays O(vertices + bones) whatever the clip length.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .body import segment_distance
from .lattice import Lattice


@dataclass
class Targets:
    """Vertex targets.

    Attributes
    ----------
    index : (k,) int
        Lattice vertex indices, sorted.
    position : (k,3) float
        Target positions (meters).
    frame : (k,) int
        Frame that produced each target.
    """

    index: np.ndarray
    position: np.ndarray
    frame: np.ndarray

    @classmethod
    def empty(cls):
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64))


def box_vertices(lat: Lattice, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Flat indices of lattice vertices inside an axis-aligned box, ``(k,) int``."""
    a, b = (lo - lat.origin) / lat.step, (hi - lat.origin) / lat.step  # grid coordinates
    g0 = np.ceil(np.minimum(a, b) - 1e-9).astype(np.int64)
    g1 = np.floor(np.maximum(a, b) + 1e-9).astype(np.int64)
    shape = np.asarray(lat.shape)
    g0 = np.clip(g0, 0, shape - 1)
    g1 = np.clip(g1, 0, shape - 1)
    if np.any(g1 < g0):
        return np.zeros(0, np.int64)
    axes = [np.arange(g0[a], g1[a] + 1) for a in range(3)]
    ijk = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    return lat.index(ijk)


def _ray_exit(v, d, c, r):
    """Distance along unit rays ``v + t d`` to leave the sphere (c, r), ``(k,) float``."""
    m = v - c
    b = np.einsum("ki,ki->k", m, d)
    cc = np.einsum("ki,ki->k", m, m) - r * r
    disc = np.maximum(b * b - cc, 0.0)
    return -b + np.sqrt(disc)


def paper_targets(lat: Lattice, P: np.ndarray, bones: np.ndarray, centers: np.ndarray,
                  radii: np.ndarray, body_radius: float, center: np.ndarray,
                  progress=None) -> Targets:
    """The paper's constraints (§4.2).

    For each frame, the lattice vertices inside the body (within ``body_radius`` of
    a rigid bone) and inside a sphere move along ``d = c - v`` to the sphere's
    surface; over frames, the farthest target wins.

    Parameters
    ----------
    lat : Lattice
    P : (F,J,3) float
    bones : (B,2) int
    centers : (F,S,3) float
    radii : (F,S) float
    body_radius : float
    center : (3,) float
        The motion's centre (mean joint position over all frames).

    Returns
    -------
    Targets
    """
    V = lat.vertices()
    best_t = np.full(lat.n_vertices, -1.0)
    best_f = np.full(lat.n_vertices, -1, np.int64)
    F, S = radii.shape if radii.ndim == 2 else (P.shape[0], 0)
    if len(bones) == 0 or S == 0:
        return Targets.empty()
    for f in range(F):
        A, B = P[f, bones[:, 0]], P[f, bones[:, 1]]
        for s in range(S):
            r = radii[f, s]
            if r <= 0:
                continue
            c = centers[f, s]
            idx = box_vertices(lat, c - r, c + r)
            if idx.size == 0:
                continue
            v = V[idx]
            inside = np.linalg.norm(v - c, axis=1) < r
            idx, v = idx[inside], v[inside]
            if idx.size == 0:
                continue
            d, _ = segment_distance(v[:, None, :], A[None], B[None])
            body = d.min(axis=1) < body_radius
            idx, v = idx[body], v[body]
            if idx.size == 0:
                continue
            dirn = center[None, :] - v
            n = np.linalg.norm(dirn, axis=1, keepdims=True)
            dirn = dirn / np.where(n > 1e-12, n, 1.0)
            t = _ray_exit(v, dirn, c, r)
            better = t > best_t[idx]
            best_t[idx[better]] = t[better]
            best_f[idx[better]] = f
        if progress is not None:
            progress(f + 1)
    idx = np.flatnonzero(best_f >= 0)
    v = V[idx]
    dirn = center[None, :] - v
    n = np.linalg.norm(dirn, axis=1, keepdims=True)
    dirn = dirn / np.where(n > 1e-12, n, 1.0)
    return Targets(index=idx, position=v + best_t[idx, None] * dirn, frame=best_f[idx])
