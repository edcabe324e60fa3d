"""Foot stage: two-bone leg IK that puts planted feet back where the source had them.

Works on world matrices (meters, row-vector), vectorised over frames; loops are
over legs only. Rotations are applied to whole sub-trees about a joint, so bone
lengths and scales are kept exactly.
"""
from __future__ import annotations

import numpy as np

from usdlattice.constants import (FOOT_TWIST_DEG, HIP_SLACK, LEG_RESERVE, LONG_SWING_RAMPS,
                                  PLANT_PROJECTIONS, PLANT_SHIFT_MIN, ZERO_BONE)
from .limits import _unit, quat_exp, quat_mul, twist_angle
from .pose import matrix_to_quat, polar, quat_to_matrix, swing
from .timing import smoothstep


def subtree(parents: np.ndarray, j: int) -> np.ndarray:
    """Indices of ``j`` and all its descendants, ``(k,) int``."""
    inside = np.zeros(len(parents), bool)
    inside[j] = True
    for c in range(j + 1, len(parents)):
        p = parents[c]
        if p >= 0 and inside[p]:
            inside[c] = True
    return np.flatnonzero(inside)


def ancestors(parents: np.ndarray, j: int) -> list:
    """``j`` and its ancestors up to the root, nearest first."""
    out, p = [int(j)], int(parents[j])
    while p >= 0:
        out.append(p)
        p = int(parents[p])
    return out


def rotate_subtree(W: np.ndarray, joints: np.ndarray, R: np.ndarray, pivot: np.ndarray) -> None:
    """Rotate joints' world matrices in place about a pivot.

    Parameters
    ----------
    W : (F,J,4,4) float
    joints : (k,) int
    R : (F,3,3) float
        World rotations (column convention).
    pivot : (F,3) float
    """
    Rt = np.swapaxes(R, -1, -2)
    sub = W[:, joints]
    sub[:, :, :3, :3] = sub[:, :, :3, :3] @ Rt[:, None]
    p = sub[:, :, 3, :3] - pivot[:, None]
    sub[:, :, 3, :3] = np.einsum("fij,fkj->fki", R, p) + pivot[:, None]
    W[:, joints] = sub


def scale_rotation(R: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """``R ** beta`` per frame (slerp from the identity), ``(F,3,3)``.

    The rotation angle (in [0, pi], about the rotation's own axis) is scaled by
    ``beta``: quaternion power ``q^beta`` of the shortest unit quaternion.
    """
    q = matrix_to_quat(R)
    q = np.where(q[:, :1] < 0, -q, q)  # shortest arc: angle in [0, pi]
    s = np.linalg.norm(q[:, 1:], axis=1)  # sin(angle / 2)
    half = np.arctan2(s, q[:, 0])
    b = np.asarray(beta, dtype=float)
    # sin(beta half) / sin(half), -> beta as the angle vanishes
    ratio = np.where(s > 1e-12, np.sin(b * half) / np.where(s > 1e-12, s, 1.0), b)
    out = np.empty_like(q)
    out[:, 0] = np.cos(b * half)
    out[:, 1:] = q[:, 1:] * ratio[:, None]
    return quat_to_matrix(out)


def leg_chains(parents: np.ndarray, P: np.ndarray, feet: np.ndarray,
               animated: np.ndarray | None = None):
    """Two-bone chains (hip, knee, ankle) ending at the topmost foot joint of each leg.

    Parameters
    ----------
    parents : (J,) int
    P : (F,J,3) float
    feet : (J,) bool
        Joints that come near the ground.
    animated : (J,) bool, optional
        Joints the animation drives. A leg whose hip, knee or ankle (or a zero-length
        joint between them) it does not drive has no chain: the IK could not move it.

    Returns
    -------
    list of (hip, knee, ankle) int triples
    """
    def up_nonzero(j):
        # parent of j through zero-length bones (so the bone above j has length)
        p = parents[j]
        while p >= 0 and np.linalg.norm(P[:, j] - P[:, p], axis=-1).mean() <= ZERO_BONE:
            p = parents[p]
        return p

    chains = []
    for a in np.flatnonzero(feet):
        p = parents[a]
        if p >= 0 and feet[p]:
            continue  # not the topmost foot joint of its chain
        k = up_nonzero(a)
        if k < 0:
            continue
        h = up_nonzero(k)
        if h < 0:
            continue
        if animated is not None:
            path, j = [], a
            while j != h:
                path.append(j)
                j = parents[j]
            if not np.all(np.asarray(animated)[path + [h]]):
                continue
        # both bones must be rigid
        L1 = np.linalg.norm(P[:, k] - P[:, h], axis=-1)
        L2 = np.linalg.norm(P[:, a] - P[:, k], axis=-1)
        if np.ptp(L1) > 1e-3 * L1.mean() or np.ptp(L2) > 1e-3 * L2.mean():
            continue
        chains.append((int(h), int(k), int(a)))
    return chains


def _worst(c_h, r, o):
    """How far (m) the hip is out of reach of a foot offset by ``o`` at its worst frame."""
    return float(np.max(np.linalg.norm(c_h - o, axis=-1) - r))


def _minimax_offset(c_h, r, o, steps=200, start=None):
    """The offset (3,) in the ground plane whose worst frame leaves the hip least out of
    reach, ``max_f |c_h[f] - o| - r[f]`` smallest, by steps toward the worst frame's
    hip that halve when they no longer help; and that worst shortfall (m). ``start``:
    ``_worst(c_h, r, o)`` when the caller has it already."""
    best, bw = o.copy(), (_worst(c_h, r, o) if start is None else float(start))
    step = bw
    cur = o.copy()
    for _ in range(steps):
        g = c_h - cur
        dist = np.linalg.norm(g, axis=-1)
        f = int(np.argmax(dist - r))
        if dist[f] <= 0 or step <= 1e-12:
            break
        cand = cur + g[f] / dist[f] * step
        w = _worst(c_h, r, cand)
        if w < bw:
            best, bw, cur = cand, w, cand
        else:
            step *= 0.5
    return best, bw


def plant_offsets(W: np.ndarray, W_src: np.ndarray, push: np.ndarray, chains,
                  plants: np.ndarray, up: int, beta: np.ndarray | None = None,
                  shortfall: np.ndarray | None = None, cap: float | None = None,
                  min_shift: float = PLANT_SHIFT_MIN, secs: np.ndarray | None = None,
                  jump_speed: float | None = None, minimax: bool = False,
                  mean: bool = False, drop: float = 0.0) -> np.ndarray:
    """Where each foot plant goes: one horizontal offset per plant, never a slide.

    A planted foot is put back where the source planted it (:func:`foot_ik`),
    unless the deformation pushes it (an obstacle at the foot: ``push`` at the
    ankle) or moves its hip out of the leg's reach (an obstacle at the hips or
    thigh). Then the whole plant moves by one constant offset in the ground
    plane: the step lands
    elsewhere but the foot does not slide while it is down. The offset is the
    deformation's largest push of the ankle during the plant, then lengthened
    toward the hip until the hip reaches it at every frame of the plant without
    stretching the leg more than the source did, or beyond
    ``(1 - LEG_RESERVE)`` of its length where the source was more bent. Where
    no such place exists, clearance comes first: the plant takes the push
    alone and the IK stretches the leg as far as it goes (the foot then slides
    by what is out of reach; the report's ``foot_slip_m`` shows it).

    Parameters
    ----------
    W : (F,J,4,4) float
        Refit world matrices (before the leg IK).
    W_src : (F,J,4,4) float
        Source world matrices.
    push : (F,J,3) float
        What the deformation asks of each joint (its target minus the source),
        before the refit adds the effects of moving its parents.
    chains : list of (hip, knee, ankle)
    plants : (F,C) bool
        Planted frames of each chain (its foot sub-tree).
    up : int
    beta : (F,C) float, optional
        The IK blend weights: frames with a weight outside any plant (the blends
        around it) take the offset of the nearest plant.
    shortfall : (F,C,3) float, optional
        Filled with what each pushed plant lacks because its hip cannot reach
        farther (along the push: the push minus the offset given), on the
        plant's frames; zero elsewhere.
    cap : float, optional
        Longest push taken (m).
    min_shift : float, optional
        Offsets shorter than this (m) are dropped: the plant stays exactly
        (``PLANT_SHIFT_MIN``, scaled with the character by the caller).
    secs : (F,) float, optional
    jump_speed : float, optional
        With ``secs``: two plants of a foot whose offsets differ by more than this speed
        (m/s) covers in the gap between them (a foot lifted for a few frames) take one
        offset, computed over both.
    minimax : bool, optional
        Where no place lets the hip reach the foot on every frame of a plant, the plant
        goes to the place that leaves the hip least out of reach at its worst frame (when
        that beats the push alone) instead of taking the push alone.
    mean : bool, optional
        A plant starts from its mean push instead of its largest: on a path detour, a
        plant the detour's fade crosses then goes where the hip is in the middle of it
        rather than at its end, and the swing into it, often far from the obstacles,
        carries less (``default.MEAN_PLANTS``).
    drop : float, optional
        How far the hips may drop to reach a plant, as a fraction of the leg's length
        (:func:`hip_hold` with the same ``drop`` lowers them): a plant lengthens toward
        its hip only where the hip, that much lower, still does not reach it.

    Returns
    -------
    offsets : (F,C,3) float
        Zero where the plant stays.
    """
    F = W.shape[0]
    out = np.zeros((F, len(chains), 3))
    for c, (h, k, a) in enumerate(chains):
        idx = np.flatnonzero(plants[:, c])
        if idx.size == 0:
            continue
        l1 = np.linalg.norm(W_src[:, k, 3, :3] - W_src[:, h, 3, :3], axis=-1).mean()
        l2 = np.linalg.norm(W_src[:, a, 3, :3] - W_src[:, k, 3, :3], axis=-1).mean()
        # the leg may stretch as far as the source stretched it, and at least to
        # (1 - LEG_RESERVE) of its length
        src_ext = np.linalg.norm(W_src[:, a, 3, :3] - W_src[:, h, 3, :3], axis=-1)
        reach_all = np.maximum(src_ext, (l1 + l2) * (1.0 - LEG_RESERVE))
        reach_all = np.minimum(reach_all, (l1 + l2) * (1.0 - 1e-6))
        runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)

        def solve_run(run):
            A_src = W_src[run, a, 3, :3]
            pa = push[run, a].copy()
            pa[:, up] = 0.0
            n = np.linalg.norm(pa, axis=-1)
            if n.max() <= min_shift:
                o = np.zeros(3)
            else:
                o = pa.mean(axis=0) if mean else pa[int(np.argmax(n))].copy()
            if cap is not None and np.linalg.norm(o) > cap:
                o *= cap / np.linalg.norm(o)
            H = W[run, h, 3, :3]
            # in the ground plane: the hip reaches the foot at frame f when the foot
            # lies in a disc around the hip's foot point, of radius given by the
            # height between them; the offset goes to the intersection of the discs
            # (the worst frame is satisfied, repeatedly: alternating projections)
            dz = H[:, up] - A_src[:, up]
            if drop > 0:
                dz = np.maximum(dz - drop * (l1 + l2), 0.0)
            r = np.sqrt(np.maximum(reach_all[run] ** 2 - dz ** 2, 0.0))
            c_h = H - A_src
            c_h[:, up] = 0.0
            o0 = o.copy()
            over = 0.0
            tol = 1e-7 * (l1 + l2)  # of the leg's length: any size of character
            for _ in range(PLANT_PROJECTIONS):
                g = c_h - o
                dist = np.linalg.norm(g, axis=-1)
                f = int(np.argmax(dist - r))
                over = dist[f] - r[f]
                if over <= tol:
                    break
                o = o + g[f] / dist[f] * (over * (1.0 + 1e-6))
            if over > 10.0 * tol:
                # no single place lets the hip reach the foot all through the plant
                # (a near-straight stance leg pushed sideways): the plant takes the
                # deformation's push alone, and the IK stretches the leg as far as it
                # goes; the foot slides by what is out of reach (the report shows it)
                o = o0
                if minimax:
                    # unless a place leaves the hip less out of reach at its worst frame
                    # than the push does: the plant goes there, and the foot slides by
                    # what is out of reach from it, less than from the push
                    w0 = _worst(c_h, r, o0)
                    om, worst = _minimax_offset(c_h, r, o0, start=w0)
                    if worst < w0 - 10.0 * tol:
                        o = om
            sf = None
            if over <= 10.0 * tol and np.linalg.norm(o0) > min_shift:
                # only what the foot's own push lacks, along that push: a plant
                # held back by a hip pushed away from it never pulls the hip back
                u0 = o0 / np.linalg.norm(o0)
                sf = max(float((o0 - o) @ u0), 0.0) * u0
            return (o if np.linalg.norm(o) > min_shift else np.zeros(3)), sf

        got = [solve_run(run) for run in runs]
        if jump_speed is not None and secs is not None:
            # two plants of the foot whose offsets differ by more than the performer's
            # fastest joint covers in the gap between them take one offset together
            i = 0
            while i < len(runs) - 1:
                gap = float(secs[runs[i + 1][0]] - secs[runs[i][-1]])
                if np.linalg.norm(got[i + 1][0] - got[i][0]) > jump_speed * gap:
                    runs[i:i + 2] = [np.concatenate(runs[i:i + 2])]
                    got[i:i + 2] = [solve_run(runs[i])]
                else:
                    i += 1
        for run, (o, sf) in zip(runs, got):
            if sf is not None and shortfall is not None:
                shortfall[run, c] = sf
            out[run, c] = o
        if beta is not None:
            # the blends around plants carry the nearest plant's offset
            blend = np.flatnonzero((beta[:, c] > 0) & ~plants[:, c])
            if blend.size:
                out[blend, c] = out[nearest_planted(idx, blend), c]
    return out


def nearest_planted(idx: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """The planted frame nearest each of ``frames`` (the later one on a tie), from the
    sorted planted frames ``idx`` (non-empty): where a plant's blends take its values."""
    pos = np.searchsorted(idx, frames)
    nxt = idx[np.clip(pos, 0, len(idx) - 1)]
    prev = idx[np.clip(pos - 1, 0, len(idx) - 1)]
    return np.where(np.abs(prev - frames) < np.abs(nxt - frames), prev, nxt)


def hip_hold(W: np.ndarray, W_src: np.ndarray, chains, beta: np.ndarray, up: int,
             offsets: np.ndarray | None = None, slack: float = HIP_SLACK,
             rounds: int = 4, drop: float = 0.0) -> np.ndarray:
    """How far the hips must move so that every planted leg reaches its plant.

    A planted foot slides where the deformation carries its hip farther from the plant
    than the leg reaches (an obstacle at the arm or trunk pushing the whole body), or
    moves the plant farther than the hip follows. Plausibility before clearance: the
    hips come within reach, at each frame as far from the plant as the source's leg was
    stretched there plus ``slack`` of the leg's length (never beyond
    ``1 - LEG_RESERVE`` of it, unless the source was); the body above them bends
    instead. The hips move in the ground plane (they keep their height) unless they are
    higher above the plant than the leg reaches, and never farther than the hips' own
    move plus the plant's.

    Parameters
    ----------
    W : (F,J,4,4) float
        The pose (refit, before the leg IK).
    W_src : (F,J,4,4) float
    chains : list of (hip, knee, ankle)
    beta : (F,C) float
        The IK's plant weights: the hold is weighted by them, so it blends in and out
        with the plants.
    up : int
    offsets : (F,C,3) float, optional
        Where each plant goes (:func:`plant_offsets`).
    slack : float
        Extension allowed beyond the source's at the same frame, as a fraction of the
        leg's length.
    rounds : int
        Projections when both legs are planted.
    drop : float, optional
        How far the hips may drop (the knees bend), as a fraction of the leg's length,
        before they move in the ground plane: a hip out of reach first comes down, by
        at most that much over every leg, then moves toward the plant for what is left.

    Returns
    -------
    delta : (F,3) float
        To add to the hips (zero where every plant is reached).
    """
    F = W.shape[0]
    delta = np.zeros((F, 3))
    if not chains:
        return delta
    hips = [h for h, _, _ in chains]
    bound = np.linalg.norm(W[:, hips, 3, :3] - W_src[:, hips, 3, :3], axis=-1).max(axis=1)
    if offsets is not None:
        bound = bound + np.linalg.norm(offsets, axis=-1).max(axis=1)
    legs = []
    dmax = 0.0
    for c, (h, k, a) in enumerate(chains):
        b = beta[:, c]
        if not np.any(b > 0):
            continue
        L = (np.linalg.norm(W_src[:, k, 3, :3] - W_src[:, h, 3, :3], axis=-1) +
             np.linalg.norm(W_src[:, a, 3, :3] - W_src[:, k, 3, :3], axis=-1))
        ext = np.linalg.norm(W_src[:, a, 3, :3] - W_src[:, h, 3, :3], axis=-1)
        reach = np.maximum(np.minimum(ext + slack * L, (1.0 - LEG_RESERVE) * L), ext)
        goal = W_src[:, a, 3, :3] if offsets is None else W_src[:, a, 3, :3] + offsets[:, c]
        legs.append((b, W[:, h, 3, :3] - goal, reach))
        dmax = max(dmax, drop * float(L.mean()))    # the allowance: the longest leg's
    for _ in range(max(int(rounds), 1)):
        worst = 0.0
        for b, g0, reach in legs:
            g = g0 + delta
            d = np.linalg.norm(g, axis=-1)
            over = np.where(b > 0, d - reach, 0.0)
            m = over > 0
            if not np.any(m):
                continue
            worst = max(worst, float((over[m] / reach[m]).max()))
            # in the ground plane: into the disc the leg reaches at the hip's height
            # above the plant; straight toward the plant where it is higher than that
            gm = g[m]
            dz = gm[:, up].copy()
            gh = gm.copy()
            gh[:, up] = 0.0
            rh = np.sqrt(np.maximum(reach[m] ** 2 - dz ** 2, 0.0))
            dh = np.linalg.norm(gh, axis=-1)
            fix = -(np.maximum(dh - rh, 0.0) / np.maximum(dh, 1e-12))[:, None] * gh
            if dmax > 0:
                # the hips come down first (the knees bend), by what is left of the
                # allowance at this frame, then move toward the plant for the rest
                left = np.maximum(dmax + delta[m, up], 0.0)
                dz2 = np.sqrt(np.maximum(reach[m] ** 2 - dh ** 2, 0.0))
                need = np.where(dh < reach[m], dz - dz2, np.inf)
                out_h = (dh > rh) & (dz > 0)
                low = out_h & (need <= left)
                fix[low] = 0.0
                fix[low, up] = -need[low]
                rest = out_h & ~low
                if np.any(rest):
                    dl = np.minimum(left[rest], dz[rest])
                    rh2 = np.sqrt(np.maximum(reach[m][rest] ** 2 - (dz[rest] - dl) ** 2, 0.0))
                    fx = -(np.maximum(dh[rest] - rh2, 0.0) /
                           np.maximum(dh[rest], 1e-12))[:, None] * gh[rest]
                    fx[:, up] = -dl
                    fix[rest] = fx
            high = np.abs(dz) > reach[m]
            if np.any(high):
                fix[high] = -(over[m][high] / np.maximum(d[m][high], 1e-12))[:, None] * gm[high]
            delta[m] += b[m][:, None] * fix
        if dmax > 0:    # over every leg and round, no deeper than the allowance
            delta[:, up] = np.maximum(delta[:, up], -dmax)
        n = np.linalg.norm(delta, axis=-1)
        delta *= np.minimum(1.0, bound / np.maximum(n, 1e-12))[:, None]
        if worst < 1e-6:
            break
    return delta


def _keep_foot_twist(Ws: np.ndarray, Wsrc: np.ndarray, parents: np.ndarray, k: int, a: int) -> None:
    """Undo, in place, the ankle's twist about its own foot bone beyond ``FOOT_TWIST_DEG``.

    Turning a foot back to its source orientation on a shin that swung or twisted
    (a moved plant, a hip pushed aside) wrings the ankle about the foot: its local
    rotation's twist about the foot bone changes by the shin's roll. That part of the
    turn is taken back, about the foot bone's own axis, so the toes stay where they were.

    Parameters
    ----------
    Ws, Wsrc : (F,J,4,4) float
        Result (modified) and source world matrices of the same frames.
    parents : (J,) int
    k, a : int
        Knee and ankle.
    """
    kids = [c for c in range(len(parents)) if parents[c] == a and
            np.linalg.norm(Wsrc[:, c, 3, :3] - Wsrc[:, a, 3, :3], axis=-1).mean() > ZERO_BONE]
    if not kids or parents[a] != k:
        return
    v = np.mean([Wsrc[:, c, 3, :3] - Wsrc[:, a, 3, :3] for c in kids], axis=0)     # (F,3) world
    b = np.einsum("fj,fji->fi", v, np.linalg.inv(Wsrc[:, a, :3, :3]))               # ankle frame
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-12)

    def local_q(W):
        Lm = W[:, a, :3, :3] @ np.linalg.inv(W[:, k, :3, :3])
        return matrix_to_quat(polar(np.swapaxes(Lm, -1, -2)))

    d = quat_mul(local_q(Wsrc) * np.array([1.0, -1.0, -1.0, -1.0]), local_q(Ws))
    tw = twist_angle(d, b)
    lim = np.radians(FOOT_TWIST_DEG)
    excess = tw - np.clip(tw, -lim, lim)
    if not np.any(excess):
        return
    bw = np.einsum("fj,fji->fi", b, Ws[:, a, :3, :3])
    bw = bw / np.maximum(np.linalg.norm(bw, axis=-1, keepdims=True), 1e-12)
    R = quat_to_matrix(quat_exp(-excess[:, None] * bw))
    rotate_subtree(Ws, subtree(parents, a), R, Ws[:, a, 3, :3].copy())


#: With a fade, the carry before a foot's first plant and after its last lasts one long
#: swing's carry at most (swing_offsets).
LONG_SWING_EDGES = True


def _long_swing_knot(t0: float, t1: float, a: np.ndarray, b: np.ndarray, span):
    """Where a swing from offset ``a`` (its plant ends at ``t0``) to ``b`` (the next plant
    starts at ``t1``) holds one of them: where the gap is longer than the carry of the
    change (``span(b - a)`` seconds), the carry lasts that long, next to the plant whose
    offset is larger, and the other offset (the nearer the source) holds over the rest of
    the gap.

    Returns
    -------
    (float, (3,) float) or None
        The knot (time, offset) that ends or starts the held stretch; ``None`` where the
        carry spans the whole gap.
    """
    T = span(b - a)
    if t1 - t0 <= T:
        return None
    return (t0 + T, b) if np.linalg.norm(a) >= np.linalg.norm(b) else (t1 - T, a)


def swing_offsets(offsets: np.ndarray, plants: np.ndarray, secs: np.ndarray,
                  fade=None) -> np.ndarray:
    """Where the swing foot carries each moved plant's offset: from one plant's offset to
    the next one's over the swing between them (a smoothstep in time), and in and out over
    one swing's length before the first and after the last plant. Without it a moved
    plant's foot jumps to its new place over the short blend around the plant: a pop.

    With ``fade``, a gap between two plants longer than ``LONG_SWING_RAMPS`` times the
    fade that carries the change at the performer's pace (a foot lifted longer than a
    step) carries it over that many fades only, next to the plant moved farther:
    the foot follows its source path, unmoved, over the rest of the gap (frames often far
    from the obstacles) instead of drifting across all of it. The carries in before the
    first plant and out after the last then last that long at most too, not a whole
    swing (``LONG_SWING_EDGES``).

    Parameters
    ----------
    offsets : (F,C,3) float
        Plant offsets (:func:`plant_offsets`; constant within each plant).
    plants : (F,C) bool
    secs : (F,) float
    fade : callable(float) -> float, optional
        Seconds a fade carrying a displacement (m) lasts
        (:func:`usdlattice.solve.timing.fade_seconds` at the run's pace).

    Returns
    -------
    (F,C,3) float
        Zero on planted frames (the plant's own offset holds there) and wherever no moved
        plant is near.
    """
    F, C = plants.shape
    out = np.zeros((F, C, 3))
    # how long a long swing carries an offset change (s): LONG_SWING_RAMPS fades of it
    span = (lambda d: LONG_SWING_RAMPS * fade(float(np.linalg.norm(d)))) \
        if fade is not None and LONG_SWING_RAMPS > 0 else None
    for c in range(C):
        idx = np.flatnonzero(plants[:, c])
        if idx.size == 0 or not np.any(offsets[idx, c]):
            continue
        starts = idx[np.r_[True, np.diff(idx) > 1]]
        ends = idx[np.r_[np.diff(idx) > 1, True]]
        gaps = secs[starts[1:]] - secs[ends[:-1]]
        swing_s = float(np.median(gaps)) if gaps.size else 0.4
        first_s = last_s = swing_s
        if span is not None and LONG_SWING_EDGES:
            # before the first plant and after the last, as long as a long swing's carry
            # at most: one fade of the plant's offset at the pace
            first_s = min(swing_s, span(offsets[starts[0], c]))
            last_s = min(swing_s, span(offsets[ends[-1], c]))
        # (time, offset) knots: each plant's ends, and zero one swing before/after
        kt = [secs[starts[0]] - first_s]
        ko = [np.zeros(3)]
        for i, (s, e) in enumerate(zip(starts, ends)):
            if i and span is not None:
                knot = _long_swing_knot(secs[ends[i - 1]], secs[s], offsets[ends[i - 1], c],
                                       offsets[s, c], span)
                if knot is not None:
                    kt.append(knot[0])
                    ko.append(knot[1])
            kt += [secs[s], secs[e]]
            ko += [offsets[s, c], offsets[e, c]]
        kt.append(secs[ends[-1]] + last_s)
        ko.append(np.zeros(3))
        kt, ko = np.array(kt), np.array(ko)
        k = np.clip(np.searchsorted(kt, secs, side="right") - 1, 0, len(kt) - 2)
        u = smoothstep((secs - kt[k]) / np.maximum(kt[k + 1] - kt[k], 1e-12))
        o = (1 - u)[:, None] * ko[k] + u[:, None] * ko[k + 1]
        o[(secs < kt[0]) | (secs > kt[-1])] = 0.0
        o[idx] = 0.0
        out[:, c] = o
    return out


#: Below this bend (degrees) a knee's own bend plane is not trusted: the source's is used.
POLE_BEND_DEG = 10.0
#: The knee's own side is taken in full where it lies within acos(POLE_BLEND_COS) of the
#: bend normal's side, and blended toward that side below (down to 90 degrees apart).
POLE_BLEND_COS = 0.5


def _knee_pole(Wsrc, W, h, k, a, e):
    """Unit directions ``(F,3)``, perpendicular to the hip-to-goal axis ``e``, toward which
    the two-bone IK bends each knee: so that the leg bends about the same normal as before
    the IK (``W``: the limits have put its knee on the source's side), or, where that leg
    is nearly straight, about the source's normal carried by the thigh's turn. Taking the
    knee's current position as the pole flips the knee whenever the goal crosses the line
    through hip and knee (a knee bent backwards and a thigh turned half round): it is
    kept only where it lies on the normal's side.
    """
    def normal(Wx):
        t = Wx[:, k, 3, :3] - Wx[:, h, 3, :3]
        s = Wx[:, a, 3, :3] - Wx[:, k, 3, :3]
        n = np.cross(t, s)
        sin = np.linalg.norm(n, axis=-1) / np.maximum(
            np.linalg.norm(t, axis=-1) * np.linalg.norm(s, axis=-1), 1e-300)
        return _unit(n), sin

    n_cur, sin_cur = normal(W)
    n_src, _ = normal(Wsrc)
    # the source's normal, in the thigh's frame, carried to the current thigh
    loc = np.einsum("fj,fji->fi", n_src, np.linalg.inv(Wsrc[:, h, :3, :3]))
    n_map = _unit(np.einsum("fj,fji->fi", loc, W[:, h, :3, :3]))
    n = np.where((sin_cur > np.sin(np.radians(POLE_BEND_DEG)))[:, None], n_cur, n_map)
    pole = np.cross(e, n)
    pn = np.linalg.norm(pole, axis=-1, keepdims=True)
    side = pole / np.maximum(pn, 1e-12)
    # the knee's own side of the hip-to-goal axis, where that bends the leg about the
    # same normal (the usual case: the knee stays where it points); the normal's side
    # where the goal has crossed the line through hip and knee
    cur = W[:, k, 3, :3] - W[:, h, 3, :3]
    cur = cur - np.einsum("fi,fi->f", cur, e)[:, None] * e
    cn = np.linalg.norm(cur, axis=-1, keepdims=True)
    cur = cur / np.maximum(cn, 1e-12)
    # from one to the other smoothly (a switch between frames would snap the knee across)
    w = np.where(pn[:, 0] > 1e-6, smoothstep(np.sum(cur * side, axis=-1) / POLE_BLEND_COS), 1.0)
    w = np.where(cn[:, 0] > 1e-6, w, 0.0)
    pole = w[:, None] * cur + (1 - w)[:, None] * side
    return _unit(np.where(np.linalg.norm(pole, axis=-1, keepdims=True) > 1e-9, pole, side))


#: The hip turns the thigh so that the knee bends about its source's own bend normal (in
#: the thigh's frame) instead of by the shortest swing (which can leave the knee wrung
#: about the thigh: a knee read as bent backwards and a foot turned round on its shin).
HINGE_IK = True


#: The knee's own source normal is blended in from the clip's mean over this range of
#: bends, as a fraction of POLE_BEND_DEG: a switch between them where the source leg
#: straightens turned the knee about the hip-to-ankle axis in one frame (the CMU walk's
#: planted knee jumped there twice, at 38x the source's largest acceleration).
KNEE_AXIS_BLEND = (0.5, 1.5)


def _knee_axis(W_src, h, k, a):
    """The knee's source bend normal in the thigh's frame, ``(F,3)`` unit: per frame where
    the source bends it by more than ``KNEE_AXIS_BLEND[1] * POLE_BEND_DEG``, the clip's
    (bend-weighted) mean below ``KNEE_AXIS_BLEND[0]`` times it, blended smoothly between
    (the mean where the two nearly oppose). Perpendicular to the thigh bone by
    construction."""
    t = W_src[:, k, 3, :3] - W_src[:, h, 3, :3]
    s = W_src[:, a, 3, :3] - W_src[:, k, 3, :3]
    n = np.cross(t, s)
    loc = np.einsum("fj,fji->fi", n, np.linalg.inv(W_src[:, h, :3, :3]))
    sin = np.linalg.norm(n, axis=-1) / np.maximum(
        np.linalg.norm(t, axis=-1) * np.linalg.norm(s, axis=-1), 1e-300)
    tl = np.einsum("fj,fji->fi", t, np.linalg.inv(W_src[:, h, :3, :3]))
    mean = loc.sum(axis=0)          # |n| = |t||s| sin: weighted by the bend already
    mean = mean[None] - np.sum(mean * _unit(tl), axis=-1, keepdims=True) * _unit(tl)
    lo, hi = (np.sin(np.radians(POLE_BEND_DEG * x)) for x in KNEE_AXIS_BLEND)
    w = smoothstep((sin - lo) / max(hi - lo, 1e-12))[:, None]
    mix = w * _unit(loc) + (1 - w) * _unit(mean)
    ok = (np.linalg.norm(mix, axis=-1) > 0.5)[:, None]
    return _unit(np.where(ok, mix, mean))


def _align(t0, n0, t1, n1):
    """Rotations (column convention) taking each frame ``(t0, n0)`` to ``(t1, n1)``: the
    directions ``t`` exactly, the ``n`` (made perpendicular to them) as closely as that
    allows, ``(F,3,3)``. Falls back to the shortest swing where an ``n`` is along its ``t``."""
    def basis(t, n):
        t = _unit(t)
        n = n - np.sum(n * t, axis=-1, keepdims=True) * t
        ok = np.linalg.norm(n, axis=-1) > 1e-9
        n = _unit(n)
        return np.stack([t, n, np.cross(t, n)], axis=-1), ok
    B0, ok0 = basis(t0, n0)
    B1, ok1 = basis(t1, n1)
    R = B1 @ np.swapaxes(B0, -1, -2)
    ok = ok0 & ok1
    if not ok.all():
        R[~ok] = swing(t0[~ok], t1[~ok])
    return R


def foot_ik(W: np.ndarray, W_src: np.ndarray, parents: np.ndarray, chains, beta: np.ndarray,
            offsets: np.ndarray | None = None, limits=None, carry: np.ndarray | None = None,
            turn: np.ndarray | None = None, spin: np.ndarray | None = None):
    """Pull ankles (and the feet below them) back to the source on planted frames.

    Parameters
    ----------
    W : (F,J,4,4) float
        Refit world matrices (modified copy returned).
    W_src : (F,J,4,4) float
        Source world matrices.
    parents : (J,) int
    chains : list of (hip, knee, ankle)
    beta : (F,C) float
        Blend weight per frame and chain: 1 = foot exactly at the source, 0 = untouched.
    offsets : (F,C,3) float, optional
        Where each plant goes relative to the source (:func:`plant_offsets`).
    limits : usdlattice.solve.limits.Limits, optional
        Joint limits the legs must obey; a plant out of reach within them is left short.
    carry : (F,C,3) float, optional
        Offsets the swing foot carries off its plants (:func:`swing_offsets`): where the
        blend is below one, the ankle goes to where the pose put it plus this.
    turn : (F,C) float, optional
        Blend of the foot's world orientation back to the source's (default ``beta``);
        frames where it is positive are solved even where ``beta`` is 0.
    spin : (F,C,3,3) float, optional
        A turn (column-vector rotation, ``x' = R x``) of the source's foot orientation the
        ankle blends to instead: a plant turned with a path detour, as a whole.

    Returns
    -------
    W : (F,J,4,4) float
    """
    W = W.copy()
    for c, (h, k, a) in enumerate(chains):
        b = beta[:, c]
        cr = None if carry is None else carry[:, c]
        tb = b if turn is None else turn[:, c]
        act = (b > 0) | (tb > 0)
        sel = np.flatnonzero(act if cr is None else act | np.any(cr != 0, axis=1))
        if sel.size == 0:
            continue
        Ws = W[sel]
        bs = b[sel]
        H = Ws[:, h, 3, :3]
        Kc = Ws[:, k, 3, :3]
        Ac = Ws[:, a, 3, :3]
        goal = W_src[sel, a, 3, :3] if offsets is None else W_src[sel, a, 3, :3] + offsets[sel, c]
        if cr is not None:
            Ac = Ac + cr[sel]
        T = (1 - bs)[:, None] * Ac + bs[:, None] * goal
        l1 = np.linalg.norm(W_src[sel, k, 3, :3] - W_src[sel, h, 3, :3], axis=-1)
        l2 = np.linalg.norm(W_src[sel, a, 3, :3] - W_src[sel, k, 3, :3], axis=-1)
        d_vec = T - H
        d = np.linalg.norm(d_vec, axis=-1)
        eps = 1e-6 * (l1 + l2)  # keep off the straight and folded limits, at any size
        d = np.clip(d, np.abs(l1 - l2) + eps, l1 + l2 - eps)
        e = d_vec / np.maximum(np.linalg.norm(d_vec, axis=-1, keepdims=True), 1e-12)
        if HINGE_IK:
            # the knee bends about its source normal carried by the thigh: toward
            # e x normal (perpendicular to the hip-to-goal axis)
            n_loc = _knee_axis(W_src, h, k, a)[sel]
            n_cur = np.einsum("fj,fji->fi", n_loc, Ws[:, h, :3, :3])
            pole = np.cross(e, n_cur)
            bad = np.linalg.norm(pole, axis=-1) < 1e-9
            pole = _unit(pole)
            if bad.any():
                pole[bad] = _knee_pole(W_src[sel], Ws, h, k, a, e)[bad]
        else:
            pole = _knee_pole(W_src[sel], Ws, h, k, a, e)
        cos_a = np.clip((l1 ** 2 + d ** 2 - l2 ** 2) / (2 * l1 * d), -1, 1)
        sin_a = np.sqrt(1 - cos_a ** 2)
        Knew = H + l1[:, None] * (cos_a[:, None] * e + sin_a[:, None] * pole)
        # hip: aim the thigh at the new knee, turned so that the knee bends about its
        # source normal (the bend normal of hip, new knee and target is pole x e)
        if HINGE_IK:
            R1 = _align(Kc - H, n_cur, Knew - H, np.cross(pole, e))
        else:
            R1 = swing(Kc - H, Knew - H)
        rotate_subtree(Ws, subtree(parents, h), R1, H)
        # knee: aim the shin at the target
        Ac = Ws[:, a, 3, :3]
        R2 = swing(Ac - Knew, T - Knew)
        rotate_subtree(Ws, subtree(parents, k), R2, Knew)
        # ankle: blend the world orientation back to the source
        A_cur = np.swapaxes(Ws[:, a, :3, :3], -1, -2)
        A_src = np.swapaxes(W_src[sel, a, :3, :3], -1, -2)
        if spin is not None:
            A_src = spin[sel, c] @ A_src
        R3 = polar(A_src @ np.linalg.inv(A_cur))
        R3 = scale_rotation(R3, tb[sel])
        rotate_subtree(Ws, subtree(parents, a), R3, Ws[:, a, 3, :3].copy())
        _keep_foot_twist(Ws, W_src[sel], parents, k, a)
        W[sel] = Ws
    return W if limits is None else limits.apply(W)
