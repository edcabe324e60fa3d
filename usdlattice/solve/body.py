"""Body stage: the capsules around rigid bones, and penetration into obstacles."""
from __future__ import annotations

import numpy as np

from usdlattice.constants import (CULL_DENSE, RIGID_ABS_TOL, RIGID_REL_TOL, STRETCH_DIR_DEG,
                                  STRETCH_LEN_REL, ZERO_BONE)


def _held(L, W, j, p) -> bool:
    """Bone ``p -> j`` (lengths ``L`` (F,) over the clip) hangs from its parent: its length
    is constant (``RIGID_REL_TOL``), or, with world matrices ``W`` (F,J,4,4), it only
    stretches (``STRETCH_LEN_REL``) along an offset whose direction in the parent's frame
    stays within ``STRETCH_DIR_DEG``."""
    mean = float(L.mean())
    spread = float(L.max() - L.min())
    if spread <= max(RIGID_REL_TOL * mean, RIGID_ABS_TOL):
        return True
    if W is None or spread > STRETCH_LEN_REL * mean:
        return False
    R = W[:, p, :3, :3]
    if not np.all(np.abs(np.linalg.det(R)) > 1e-12 * np.abs(R).max(axis=(1, 2)) ** 3):
        return False        # a parent scaled to nothing at some frame: no frame to judge in
    t = np.einsum("fi,fij->fj", W[:, j, 3, :3] - W[:, p, 3, :3], np.linalg.inv(R))
    n = np.linalg.norm(t, axis=-1)
    if np.any(n <= ZERO_BONE):
        return False
    u = t / n[:, None]
    m = u.mean(axis=0)
    m /= max(float(np.linalg.norm(m)), 1e-12)
    return float(np.min(u @ m)) >= np.cos(np.radians(STRETCH_DIR_DEG))


def rigid_bones(P: np.ndarray, parents: np.ndarray, world: np.ndarray | None = None):
    """Bones whose length stays constant over the clip (with ``world``: or that only
    stretch along their offset, ``STRETCH_LEN_REL``).

    Parameters
    ----------
    P : (F,J,3) float
        Joint positions (meters).
    parents : (J,) int
    world : (F,J,4,4) float, optional
        World matrices (``P`` their translations).

    Returns
    -------
    bones : (B,2) int
        (parent, child) joint pairs of rigid bones longer than ``ZERO_BONE``.
    nonrigid : list of (int, int, float, float)
        (parent, child, min length, max length) of bones left out because their length varies.
    """
    bones, nonrigid = [], []
    for j, p in enumerate(parents):
        if p < 0:
            continue
        L = np.linalg.norm(P[:, j] - P[:, p], axis=-1)
        mean = float(L.mean())
        if mean <= ZERO_BONE:
            continue
        if _held(L, world, j, p):
            bones.append((int(p), int(j)))
        else:
            nonrigid.append((int(p), int(j), float(L.min()), float(L.max())))
    return np.array(bones, dtype=np.int64).reshape(-1, 2), nonrigid


def joint_classes(P: np.ndarray, parents: np.ndarray, world: np.ndarray | None = None):
    """Classify joints for the pose refit (``world``: as :func:`rigid_bones`).

    Returns
    -------
    chained : (J,) bool
        Joint hangs from its parent by a rigid (possibly zero-length) bone: its
        position follows the parent's rotation.
    in_body : (J,) bool
        Joint is an end of a body capsule (or hangs rigidly from one).
    """
    J = len(parents)
    chained = np.zeros(J, bool)
    in_body = np.zeros(J, bool)
    zero = np.zeros(J, bool)  # sits on its parent (zero-length bone)
    for j, p in enumerate(parents):
        if p < 0:
            continue
        L = np.linalg.norm(P[:, j] - P[:, p], axis=-1)
        mean = float(L.mean())
        if mean <= ZERO_BONE or _held(L, world, j, p):
            chained[j] = True
            zero[j] = mean <= ZERO_BONE
            if mean > ZERO_BONE:
                in_body[j] = in_body[p] = True
    # zero-length chains hanging from body joints are body too
    for j, p in enumerate(parents):
        if p >= 0 and chained[j] and in_body[p]:
            in_body[j] = True
    # and so are the joints a body joint sits on through zero-length bones (CMU's
    # Hips -> LHipJoint -> LeftUpLeg: the thigh capsule starts at the Hips, so
    # moving it means moving the Hips)
    for j in range(J - 1, -1, -1):
        p = parents[j]
        if p >= 0 and in_body[j] and zero[j]:
            in_body[p] = True
    return chained, in_body


def require_body(motion) -> None:
    """Refuse a skeleton with no bone to build the body from (one joint, or joints that are
    all roots, or whose offsets all turn in their parents' frames): nothing can be deformed.

    Parameters
    ----------
    motion : usdlattice.types.Motion

    Raises
    ------
    usdlattice.errors.SkeletonError
    """
    from usdlattice.errors import SkeletonError

    _, in_body = joint_classes(motion.positions, motion.parents, motion.world)
    if not in_body.any():
        n = len(motion.parents)
        raise SkeletonError(
            f"{motion.skeleton}: no bone to build the body from ({n} joint{'s' * (n != 1)}; "
            "a bone is a joint at a distance from its parent, in a direction it keeps in "
            "the parent's frame); nothing to deform")


def body_points(P: np.ndarray, in_body: np.ndarray) -> np.ndarray:
    """Positions of the body joints, ``(F,k,3)`` (all joints when none is body)."""
    return P[:, in_body] if np.any(in_body) else P


def body_extent(P: np.ndarray, parents: np.ndarray, world: np.ndarray | None = None) -> np.ndarray:
    """The body's largest extent at one frame along each axis, ``(3,)`` (m): its height
    standing, its length lying down. Body joints only (:func:`joint_classes`), all
    joints where fewer than two are; zeros for an empty clip.

    Parameters
    ----------
    P : (F,J,3) float
    parents : (J,) int
    world : (F,J,4,4) float, optional
        As :func:`joint_classes`'s.
    """
    if P.size == 0:
        return np.zeros(3)
    _, in_body = joint_classes(P, parents, world)
    sel = P[:, in_body] if np.count_nonzero(in_body) >= 2 else P
    return (sel.max(axis=1) - sel.min(axis=1)).max(axis=0)


def segment_distance(X: np.ndarray, A: np.ndarray, B: np.ndarray):
    """Distance from points to segments, and the closest parameter.

    Parameters
    ----------
    X : (...,3) float
    A, B : (...,3) float
        Segment ends (broadcast against X).

    Returns
    -------
    d : (...) float
    s : (...) float
        Parameter of the closest point in [0, 1].
    """
    AB = B - A
    denom = np.maximum(np.einsum("...i,...i->...", AB, AB), 1e-18)
    s = np.clip(np.einsum("...i,...i->...", X - A, AB) / denom, 0.0, 1.0)
    C = A + s[..., None] * AB
    return np.linalg.norm(X - C, axis=-1), s


def sphere_gaps(P: np.ndarray, bones: np.ndarray, centers: np.ndarray, radii: np.ndarray,
                body_radius: float) -> np.ndarray:
    """Signed gap between every bone capsule and every sphere.

    Parameters
    ----------
    P : (F,J,3) float
    bones : (B,2) int
    centers : (F,S,3) float
    radii : (F,S) float
        0 where a sphere is absent (invisible): its gap is ``+inf``.
    body_radius : float

    Returns
    -------
    gap : (F,B,S) float
        ``dist(bone, centre) - r_s - body_radius``; negative is a penetration that deep.
    """
    P = np.asarray(P, dtype=float)
    bones = np.asarray(bones, dtype=np.int64).reshape(-1, 2)
    centers = np.asarray(centers, dtype=float)
    radii = np.asarray(radii, dtype=float)
    F = P.shape[0]
    S = radii.shape[1] if radii.ndim == 2 else 0
    if len(bones) == 0 or S == 0:
        return np.full((F, len(bones), S), np.inf)
    d, _ = _bone_sphere_distance(P, bones, centers)
    return np.where(radii[:, None, :] > 0, d - radii[:, None, :] - body_radius, np.inf)


def _bone_sphere_distance(P, bones, centers):
    """Distance from every sphere centre to every bone segment, and the parameter
    of the closest point along the bone: ``(F,B,S)`` each."""
    A = P[:, bones[:, 0]][:, :, None, :]
    B = P[:, bones[:, 1]][:, :, None, :]
    return segment_distance(centers[:, None, :, :], A, B)


def capsule_penetration(P: np.ndarray, bones: np.ndarray, centers: np.ndarray, radii: np.ndarray,
                        body_radius: float):
    """Penetration depth of every body capsule into every sphere.

    Parameters
    ----------
    P : (F,J,3) float
    bones : (B,2) int
    centers : (F,S,3) float
    radii : (F,S) float
        0 means the sphere is absent at that frame.
    body_radius : float

    Returns
    -------
    depth : (F,B,S) float
        ``max(0, r_s + r_b - dist(centre, bone))``.
    closest : (F,B,S) float
        Parameter along each bone of the closest point.
    """
    F = P.shape[0]
    B, S = len(bones), centers.shape[1]
    if B == 0 or S == 0:
        return np.zeros((F, B, S)), np.zeros((F, B, S))
    near = near_pairs(P, bones, centers, radii, body_radius)
    if near.mean() > CULL_DENSE:
        d, s = _bone_sphere_distance(P, bones, centers)
        depth = np.where(radii[:, None, :] > 0,
                         np.maximum(0.0, radii[:, None, :] + body_radius - d), 0.0)
        return depth, s
    # only the (frame, sphere) pairs whose sphere reaches the frame's body box: every
    # other pair is at least its box distance away, so its depth is exactly 0
    depth, s = np.zeros((F, B, S)), np.zeros((F, B, S))
    ff, ss = np.nonzero(near)
    if ff.size:
        A = P[ff][:, bones[:, 0]]
        Bn = P[ff][:, bones[:, 1]]
        d, t = segment_distance(centers[ff, ss][:, None, :], A, Bn)
        rb = np.broadcast_to(np.asarray(body_radius, float), (B, S))[:, ss].T
        depth[ff, :, ss] = np.maximum(0.0, radii[ff, ss][:, None] + rb - d)
        s[ff, :, ss] = t
    return depth, s


def min_sphere_gap(P: np.ndarray, bones: np.ndarray, centers: np.ndarray, radii: np.ndarray,
                   body_radius) -> np.ndarray:
    """The smallest :func:`sphere_gaps` of every frame, ``(F,)`` float, without all pairs.

    Each frame's gap is first bounded from above by the sphere nearest its body box, then
    computed exactly for the spheres whose box distance could beat that bound: the same
    values as ``sphere_gaps(...).min(axis=(1, 2))`` (``+inf`` where no sphere is present).
    """
    F = P.shape[0]
    bones = np.asarray(bones, np.int64).reshape(-1, 2)
    S = radii.shape[1] if np.ndim(radii) == 2 else 0
    if len(bones) == 0 or S == 0:
        return np.full(F, np.inf)
    rb = np.broadcast_to(np.asarray(body_radius, float), (len(bones), S))
    box = _box_distance(P, bones, centers)
    present = radii > 0
    lb = np.where(present, box - radii - rb.max(axis=0)[None], np.inf)     # (F,S) lower bounds

    def exact(ff, ss):
        d, _ = segment_distance(centers[ff, ss][:, None, :], P[ff][:, bones[:, 0]],
                                P[ff][:, bones[:, 1]])
        return (d - radii[ff, ss][:, None] - rb[:, ss].T).min(axis=1)

    out = np.full(F, np.inf)
    has = np.flatnonzero(present.any(axis=1))
    if has.size == 0:
        return out
    first = np.argmin(lb[has], axis=1)
    out[has] = exact(has, first)
    ff, ss = np.nonzero(present & (lb <= out[:, None] * (1.0 + 1e-9) + 1e-12))
    if ff.size:
        np.minimum.at(out, ff, exact(ff, ss))
    return out


def _box_distance(P, bones, centers):
    """Distance from every sphere centre to the box around each frame's bone ends, ``(F,S)``:
    no bone of the frame is nearer."""
    ends = P[:, np.unique(np.asarray(bones, np.int64).ravel())]
    lo, hi = ends.min(axis=1), ends.max(axis=1)                     # (F,3)
    out = np.maximum(np.maximum(lo[:, None] - centers, centers - hi[:, None]), 0.0)
    return np.linalg.norm(out, axis=-1)


def near_pairs(P: np.ndarray, bones: np.ndarray, centers: np.ndarray, radii: np.ndarray,
               body_radius) -> np.ndarray:
    """The broad phase within a frame: which spheres can touch the body at all.

    Parameters
    ----------
    P : (F,J,3) float
    bones : (B,2) int
    centers : (F,S,3) float
    radii : (F,S) float
        0 where a sphere is absent.
    body_radius : float or (B,1) float

    Returns
    -------
    (F,S) bool
        False where the sphere, grown by the largest body radius, misses the box around
        the frame's bones (then no bone can be within ``r_s + body_radius`` of it).
    """
    box = _box_distance(P, bones, centers)
    reach = radii + float(np.max(body_radius))
    return (radii > 0) & (box <= reach * (1.0 + 1e-9) + 1e-12)


def segment_segment_distance(A0, A1, B0, B1):
    """Closest distance between segments (broadcast), ``(...) float``."""
    d1, d2, r = A1 - A0, B1 - B0, A0 - B0
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    denom = np.maximum(a * e - b * b, 1e-18)
    s = np.clip(np.where(a * e - b * b > 1e-12, (b * f - c * e) / denom, 0.0), 0, 1)
    t = (b * s + f) / np.maximum(e, 1e-18)
    t = np.clip(t, 0, 1)
    s = np.clip((b * t - c) / np.maximum(a, 1e-18), 0, 1)
    diff = (A0 + s[..., None] * d1) - (B0 + t[..., None] * d2)
    return np.linalg.norm(diff, axis=-1)


def frame_penetration(P, bones, obstacles, body_radius):
    """Deepest penetration per frame and per obstacle.

    Parameters
    ----------
    P : (F,J,3) float
    bones : (B,2) int
    obstacles : Obstacles
    body_radius : float

    Returns
    -------
    per_obstacle : (F,S+C) float
        Deepest bone penetration into each sphere, then each capsule obstacle.
    """
    depth, _ = capsule_penetration(P, bones, obstacles.centers, obstacles.radii, body_radius)
    out = [depth.max(axis=1) if depth.size else np.zeros((P.shape[0], obstacles.n_spheres))]
    if obstacles.n_capsules and len(bones):
        A0 = P[:, bones[:, 0]][:, :, None, :]
        A1 = P[:, bones[:, 1]][:, :, None, :]
        B0 = obstacles.capsules[:, None, :, 0, :]
        B1 = obstacles.capsules[:, None, :, 1, :]
        d = segment_segment_distance(A0, A1, B0, B1)
        cd = np.maximum(0.0, obstacles.capsule_radii[None, None, :] + body_radius - d)
        out.append(cd.max(axis=1))
    elif obstacles.n_capsules:
        out.append(np.zeros((P.shape[0], obstacles.n_capsules)))
    return np.concatenate(out, axis=1)


def summarize(per_obstacle: np.ndarray, eps: float) -> dict:
    """Penetration summary: sum over frames and obstacles of the deepest bone, max, frames > eps."""
    if per_obstacle.size == 0:
        return {"sum": 0.0, "max": 0.0, "frames": 0}
    per_frame = per_obstacle.max(axis=1)
    return {"sum": float(per_obstacle.sum()), "max": float(per_frame.max()),
            "frames": int(np.count_nonzero(per_frame > eps))}
