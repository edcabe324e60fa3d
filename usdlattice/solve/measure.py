"""Measures of a result against its source that the default method and the report share:
how far planted feet slide, how near the body comes to the obstacles, how hard the joints
accelerate. Pure NumPy (:mod:`usdlattice.qa.metrics` reports them).
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K
from .path import turn_matrices
from .timing import joint_kinematics


def foot_plants(P: np.ndarray, up: int, ground, secs: np.ndarray, joints=None):
    """The source's foot plants (:func:`usdlattice.solve.feet.planted`) from its sample
    times: ``(feet (J,) bool, plant (F,J) bool)``."""
    from .feet import planted

    F = len(secs)
    dt = np.diff(secs, prepend=secs[0] - (secs[1] - secs[0] if F > 1 else 1.0))
    return planted(P, up, ground, dt, joints)


def idle_frames(P: np.ndarray, bones, obstacles, body_radius, scale: float) -> np.ndarray:
    """Frames ``(F,)`` where the source body is farther than ``IDLE_DISTANCE`` (scaled)
    from every obstacle: the frames a result should leave alone."""
    return distance_to_obstacles(P, bones, obstacles, body_radius) > K.IDLE_DISTANCE * scale


def idle_pose_change(dvec: np.ndarray, in_body: np.ndarray, up: int) -> np.ndarray:
    """How far each body joint moves from the source beyond its frame's whole-body move
    in the ground plane (:func:`whole_body_shift`): what is left of a displacement once a
    moved stance or a bent path (which move the whole body sideways) is taken out, the
    pose's own change.

    Parameters
    ----------
    dvec : (F,J,3) float
        Displacement of every joint from the source.
    in_body : (J,) bool
    up : int

    Returns
    -------
    (F,B) float
        Per frame and body joint (m).
    """
    d = dvec[:, np.asarray(in_body, bool)]
    if d.shape[1] == 0:
        return np.zeros(d.shape[:2])
    return np.linalg.norm(d - whole_body_shift(dvec, in_body, up)[:, None, :], axis=-1)


def whole_body_shift(dvec: np.ndarray, in_body: np.ndarray, up: int) -> np.ndarray:
    """Each frame's whole-body move in the ground plane: the median, per axis, of the body
    joints' displacements, with no vertical part (a moved stance, a bent path; a limb
    moved alone is not one).

    Parameters
    ----------
    dvec : (F,J,3) float
        Displacement of every joint from the source.
    in_body : (J,) bool
    up : int

    Returns
    -------
    (F,3) float
    """
    d = dvec[:, np.asarray(in_body, bool)]
    if d.shape[1] == 0:
        return np.zeros((dvec.shape[0], 3))
    shift = np.median(d, axis=1)
    shift[:, up] = 0.0
    return shift


def plant_slide(dvec: np.ndarray, plant: np.ndarray, src: np.ndarray | None = None,
                up: int | None = None) -> np.ndarray:
    """How far each planted foot slides within its plant.

    For every run of consecutive planted frames of a joint, the largest distance
    between the joint's displacements (result minus source) at two frames of the
    run: zero when the plant is kept or moved as a whole, the length of the drift
    when the foot slides. With ``src`` and ``up``, a plant may also turn as a whole about
    the vertical (a path detour turns its plants with the path): the displacements are
    taken from the source turned by the one rotation about ``up`` (at most
    ``DETOUR_TURN_MAX_DEG``) that best fits the run, where that leaves less.

    Parameters
    ----------
    dvec : (F,J,3) float
        Displacement of every joint from the source.
    plant : (F,J) bool
    src : (F,J,3) float, optional
        Source joint positions.
    up : int, optional

    Returns
    -------
    (n,) float
        One value per planted sample (the slide of its run).
    """
    out = [np.full(len(run), spread) for run, spread in plant_spreads(dvec, plant, src, up)]
    return np.concatenate(out) if out else np.zeros(0)


def spread(d: np.ndarray) -> float:
    """Largest distance between two rows of ``d`` (n,3), ``SPREAD_ROWS`` rows at a time."""
    if len(d) < 2:
        return 0.0
    return max(float(np.linalg.norm(d[i:i + SPREAD_ROWS, None, :] - d[None, :, :], axis=-1).max())
               for i in range(0, len(d), SPREAD_ROWS))


def _turned_spread(S: np.ndarray, d: np.ndarray, up: int) -> float:
    """:func:`spread` of a run's displacements ``d`` (n,3) from its source ``S`` (n,3)
    turned about ``up`` by the rotation (within ``DETOUR_TURN_MAX_DEG``) that best fits
    the result ``S + d`` in the ground plane (least squares)."""
    i, k = (up + 1) % 3, (up + 2) % 3
    R = S + d
    a = S[:, [i, k]] - S[:, [i, k]].mean(axis=0)
    b = R[:, [i, k]] - R[:, [i, k]].mean(axis=0)
    th = float(np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]), np.sum(a * b)))
    lim = np.radians(K.DETOUR_TURN_MAX_DEG)
    th = float(np.clip(th, -lim, lim))
    return spread(R - S @ turn_matrices(th, up).T)


def plant_spreads(dvec: np.ndarray, plant: np.ndarray, src: np.ndarray | None = None,
                  up: int | None = None) -> list:
    """``(frames, spread)`` of every run of consecutive planted frames of every joint,
    joint by joint: the largest distance between the joint's displacements ``dvec``
    (F,J,3) at two frames of the run (0 for a one-frame run), or with ``src`` and ``up``
    the smaller of that and the same from the source turned as a whole
    (:func:`plant_slide`); :func:`plant_slide`'s runs."""
    out = []
    for j in np.flatnonzero(plant.any(axis=0)):
        idx = np.flatnonzero(plant[:, j])
        for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
            # all pairs, SPREAD_ROWS rows at a time (a standing foot's plant can span the
            # whole take: its n x n distances at once would grow with the take squared)
            s = spread(dvec[run, j])
            if src is not None and up is not None and s > 0.0 and len(run) > 2:
                s = min(s, _turned_spread(src[run, j], dvec[run, j], up))
            out.append((run, s))
    return out


#: Rows of a plant's pairwise distances computed at once (:func:`plant_spreads`).
SPREAD_ROWS = 512


def distance_to_obstacles(P, bones, obstacles, body_radius) -> np.ndarray:
    """Gap between the body surface and the nearest obstacle surface per frame, ``(F,)`` m
    (negative when penetrating; +inf without obstacles)."""
    F = P.shape[0]
    gap = np.full(F, np.inf)
    if len(bones) and obstacles.n_spheres:
        from usdlattice.solve.body import min_sphere_gap

        gap = np.minimum(gap, min_sphere_gap(P, bones, obstacles.centers, obstacles.radii,
                                             body_radius))
    if len(bones) and obstacles.n_capsules:
        from usdlattice.solve.body import segment_segment_distance

        A0 = P[:, bones[:, 0]][:, :, None, :]
        A1 = P[:, bones[:, 1]][:, :, None, :]
        d = segment_segment_distance(A0, A1, obstacles.capsules[:, None, :, 0],
                                     obstacles.capsules[:, None, :, 1])
        g = d - obstacles.capsule_radii[None, None, :] - body_radius
        gap = np.minimum(gap, g.min(axis=(1, 2)))
    return gap


def mean_acceleration(P: np.ndarray, secs: np.ndarray) -> float:
    """Mean joint acceleration magnitude (m/s^2) by central differences on uneven samples
    (:func:`usdlattice.solve.timing.joint_kinematics`)."""
    if P.shape[0] < 3:
        return 0.0
    return float(joint_kinematics(P, secs)[1].mean())


def acceleration_ratio(src: np.ndarray, res: np.ndarray, secs: np.ndarray,
                       floor: float = K.ACCEL_FLOOR) -> float:
    """Mean joint acceleration of the result over the source's (1 = unchanged).

    The source's mean is floored at ``floor`` (m/s^2; ``ACCEL_FLOOR`` scaled with the
    character) so that a character standing still (a defender, an idle) does not make
    the ratio meaningless.
    """
    if src.shape[0] < 3:
        return 1.0
    a_s = mean_acceleration(src, secs)
    a_r = mean_acceleration(res, secs)
    return float(a_r / max(a_s, floor))


__all__ = ["foot_plants", "idle_frames", "idle_pose_change", "whole_body_shift", "plant_slide", "plant_spreads", "distance_to_obstacles", "mean_acceleration",
           "acceleration_ratio"]
