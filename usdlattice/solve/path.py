"""Step around what blocks the body: bend the travelling character's path sideways.

When an obstacle meets the trunk (pelvis, spine, chest, neck, head) of a character that
travels, deforming the body folds it under or around the obstacle; a person walks
around it instead. The same holds for an obstacle the legs walk into (``LEG_DETOUR``: a
ball at the knees on the path, where a planted leg cannot be pushed out without its foot
sliding). :func:`trunk_detour` gives the whole body a sideways shift in the
ground plane, across the direction of travel, just large enough for the upper body (and,
where the legs meet the obstacle, the legs) to clear,
faded in and out at the performer's own pace (:func:`usdlattice.solve.timing.ramp_seconds`:
a larger detour starts earlier and ends later). Contacts whose fades overlap are passed
on one side, the one needing the smaller detour (``DETOUR_ONE_SIDE``); where that does
not clear them, each on its own side, crossing between them over the ramp that carries
the change. The default method moves the body by it
before its first iteration; the foot plants it pushes move as whole plants
(:func:`usdlattice.solve.ik.plant_offsets`) and the swing feet carry them
(:func:`usdlattice.solve.ik.swing_offsets`), so no foot slides. This is the path
editing of Gleicher ("Motion Path Editing", I3D 2001) reduced to a lateral offset: the
facing is not turned with the path.

NumPy only.
"""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K
from .timing import fade_pace, fade_seconds, smoothstep


#: An obstacle the legs of a travelling character meet bends its path too (issue 14: a
#: ball at the knee on the path is stepped around; deformed, the planted leg stays in it).
LEG_DETOUR = True
#: A detour's fades last long enough that the path turns by at most
#: ``DETOUR_TURN_MAX_DEG`` from the source's heading (before, a 47 cm detour on a walk
#: at 1.3 m/s went sideways at up to 46 degrees off the heading: a sidestep at a run).
DETOUR_HEADING_RAMP = False
#: The body turns with the path (:func:`detour_turn`), its plants as whole plants.
DETOUR_TURN = False
#: Contacts whose fades overlap are passed on one side (the one needing the smaller
#: detour) where that clears them; else, and with this off, each on its own side, the
#: path crossing between them over the ramp that carries the change (it had jumped
#: across in one frame).
DETOUR_ONE_SIDE = True
#: A detour's shortest fade (``DETOUR_MIN_S``) is for a shift of ``DETOUR_MIN_SHIFT`` or
#: more; a smaller one fades over a shorter one, in proportion, down to
#: ``DETOUR_MIN_FRAC`` of it: a plant the fade crosses has that much less to take up (a
#: 10 cm sidestep round a knee had faded over half a second, moving far frames).
DETOUR_MIN_SCALES = True
#: Between two contacts on one side, the path stays aside where no frame between them is
#: far from the obstacles (``near``): there is no far frame to leave alone, and coming
#: back and going out again adds two fades.
DETOUR_NEAR_GAPS = True


def hips_joint(parents: np.ndarray, in_body: np.ndarray) -> int:
    """The pelvis: the body joint with three or more children and the largest subtree
    (else the body joint with the largest subtree)."""
    parents = np.asarray(parents)
    J = len(parents)
    n_child = np.bincount(parents[parents >= 0], minlength=J)
    size = np.ones(J, np.int64)
    for j in range(J - 1, -1, -1):
        if parents[j] >= 0:
            size[parents[j]] += size[j]
    cand = np.flatnonzero(in_body & (n_child >= 3))
    if cand.size == 0:
        cand = np.flatnonzero(in_body) if np.any(in_body) else np.arange(J)
    return int(cand[np.argmax(size[cand])])


def travels(P: np.ndarray, parents: np.ndarray, in_body: np.ndarray, up: int,
            scale: float = 1.0) -> bool:
    """Whether a character travels: its pelvis ends at least ``DETOUR_TRAVEL`` (scaled)
    from where it started, in the ground plane. A path detour is for one that does; a
    moved stance (:mod:`usdlattice.solve.stance`) for one that does not."""
    h = hips_joint(np.asarray(parents), np.asarray(in_body, bool))
    d = P[-1, h] - P[0, h]
    d[up] = 0.0
    return bool(np.linalg.norm(d) >= K.DETOUR_TRAVEL * scale)


def hips_drop(P_src: np.ndarray, P_res: np.ndarray, parents: np.ndarray, in_body: np.ndarray,
              up: int):
    """The hips (:func:`hips_joint`) and their largest drop below the source's height (m,
    0 when they never come lower)."""
    hj = hips_joint(np.asarray(parents), np.asarray(in_body, bool))
    if not len(P_src):
        return hj, 0.0
    return hj, float(max((P_src[:, hj, up] - P_res[:, hj, up]).max(), 0.0))


def trunk_joints(P: np.ndarray, parents: np.ndarray, in_body: np.ndarray, up: int) -> np.ndarray:
    """The pelvis and the joints from it up to the head (the body joint highest on
    average over the clip), ``(J,)`` bool."""
    J = len(parents)
    out = np.zeros(J, bool)
    body = np.asarray(in_body, bool)
    if not body.any():
        return out
    hips = hips_joint(parents, body)
    out[hips] = True
    cand = np.flatnonzero(body)
    top = int(cand[np.argmax(P[:, cand, up].mean(axis=0))])
    path, j = [], top
    while j >= 0 and j != hips:
        path.append(j)
        j = int(parents[j])
    if j == hips:
        out[path] = True
    return out


def _heading_mean(x: np.ndarray, secs: np.ndarray, half_s: float = K.DETOUR_HEADING_S):
    """``x`` (F,...) averaged over +-``half_s`` around each frame: how a heading, and what
    a detour adds to it, are smoothed."""
    F = len(x)
    k = max(int(round(half_s / max(float(np.median(np.diff(secs))), 1e-9))), 1)
    return np.array([x[max(f - k, 0):f + k + 1].mean(axis=0) for f in range(F)])


def heading(P, hips, up, secs, half_s: float = K.DETOUR_HEADING_S) -> np.ndarray:
    """The heading: the pelvis' (joint ``hips``) horizontal velocity averaged over
    +-``half_s``, ``(F,3)`` (m/s), from positions ``P`` (F,J,3)."""
    flat = P[:, hips].copy()
    flat[:, up] = 0.0
    return _heading_mean(np.gradient(flat, secs, axis=0), secs, half_s)


def trunk_detour(P, parents, in_body, up, centers, radii, reach, margin, secs, scale,
                 speed, accel, brisk=False, brisker=False, near=None):
    """Sideways shift of the whole body, per frame, that takes the upper body (the
    pelvis and all above it) clear of the obstacles that meet the trunk of a travelling
    character, and with ``LEG_DETOUR`` the legs too, clear of those that meet the trunk
    or the legs (zeros when it does not travel or nothing meets them).

    Parameters
    ----------
    P : (F,J,3) float
        Source joint positions (m).
    parents : (J,) int
    in_body : (J,) bool
    up : int
    centers : (F,S,3) float
    radii : (F,S) float
        Obstacle spheres (radius 0: absent at that frame).
    reach : (J,) float or float
        Body radius at each joint (m).
    margin : float
        Clearance beyond the body (m).
    secs : (F,) float
    scale : float
        The character's size over ``REFERENCE_HEIGHT``.
    speed, accel : float
        The source's fastest joint (m/s) and largest joint acceleration (m/s^2): the
        ramps add at most their share of these (``RAMP_SPEED_FRAC``, ``RAMP_ACCEL_FRAC``),
        and last at least ``DETOUR_MIN_S``.
    brisk : bool
        Fade as fast as the bounds allow instead: ``BRISK_SPEED_FRAC`` and
        ``BRISK_ACCEL_FRAC`` of ``speed`` and ``accel``, at least ``BRISK_DETOUR_MIN_S``
        (the detour starts later and ends sooner, moving fewer far frames);
        ``brisker`` with it: the acceleration's share ``BRISKER_ACCEL_FRAC``.
    near : (F,) bool, optional
        The frames the body is near the obstacles (within ``IDLE_DISTANCE``): with
        ``DETOUR_NEAR_GAPS``, between two contacts on one side whose every frame between
        is near, the path stays aside.

    Returns
    -------
    shift : (F,3) float
        Zero along ``up``.
    trunk : (J,) bool
    """
    F, J = P.shape[:2]
    shift = np.zeros((F, 3))
    trunk = trunk_joints(P, parents, in_body, up)
    if F < 3 or centers.shape[1] == 0 or not trunk.any():
        return shift, trunk
    if not travels(P, parents, in_body, up, scale):
        return shift, trunk
    hips = hips_joint(parents, np.asarray(in_body, bool))
    # heading: the pelvis' smoothed horizontal velocity; across it, in the ground plane
    head = heading(P, hips, up, secs)
    upv = np.eye(3)[up]
    side = np.cross(upv, head)
    ns = np.linalg.norm(side, axis=-1, keepdims=True)
    side = np.where(ns > 1e-9, side / np.maximum(ns, 1e-12), 0.0)
    # the upper body keeps clear: the pelvis and everything above it (arms, head)
    upper = trunk.copy()
    first = [j for j in np.flatnonzero(trunk) if parents[j] == hips]
    if first:
        for j in range(first[0], J):
            p = int(parents[j])
            if j == first[0] or (p >= 0 and upper[p] and p != hips):
                upper[j] = True
    upper &= np.asarray(in_body, bool) | trunk
    # what an obstacle must meet for the path to bend: the trunk; with LEG_DETOUR the legs
    # too (the body joints below the pelvis: a ball at the knee on the path is stepped
    # around, not walked into), and then the legs must clear it as well
    touch_set = trunk.copy()
    clear = upper.copy()
    if LEG_DETOUR:
        legs = np.asarray(in_body, bool) & ~upper
        touch_set |= legs
        clear |= legs
    tj = np.flatnonzero(clear)
    r_j = np.broadcast_to(np.asarray(reach, float).reshape(-1), (J,))[tj]
    d = P[:, tj, None, :] - centers[:, None, :, :]                    # (F,T,S,3)
    dz = d[..., up]
    h = d.copy()
    h[..., up] = 0.0
    R = radii[:, None, :] + r_j[None, :, None] + margin
    inside = (np.linalg.norm(d, axis=-1) < R) & (radii[:, None, :] > 0)
    tr_sel = np.isin(tj, np.flatnonzero(touch_set))
    met = inside[:, tr_sel].any(axis=1)      # (F,S): the obstacles the trunk (or legs) meet
    inside &= met[:, None, :]
    if not inside.any():
        return shift, trunk
    need_h = np.sqrt(np.maximum(R * R - dz * dz, 0.0))               # horizontal distance
    a = np.einsum("ftsi,fi->fts", h, side)                           # across the heading
    b2 = np.maximum(np.sum(h * h, axis=-1) - a * a, 0.0)
    # the side: the one the trunk (or the legs) is on, across the heading, from the
    # obstacles it meets most deeply (left on a tie); every joint it clears then goes that way
    depth = np.where(inside[:, tr_sel], R[:, tr_sel] - np.linalg.norm(d[:, tr_sel], axis=-1), 0.0)
    lean = np.sum(depth * a[:, tr_sel], axis=(1, 2))
    # one side per contact (a run of frames where the trunk meets an obstacle): a detour
    # that changes sides between frames would swing the body across the obstacle
    touch = inside[:, tr_sel].any(axis=(1, 2))
    sgn = np.ones(F)
    idx = np.flatnonzero(touch)
    runs = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if idx.size else []
    for run in runs:
        sgn[run] = 1.0 if lean[run].sum() >= 0 else -1.0
    # per frame, the shift each side of the heading needs (+1: along ``side``)
    root = np.sqrt(np.maximum(need_h ** 2 - b2, 0.0))
    need_side = {sg: np.where(inside, np.maximum(root - sg * a, 0.0), 0.0).reshape(F, -1)
                 .max(axis=1) for sg in (1.0, -1.0)}

    def need_for(sg):       # the need of each frame on its side ``sg`` (F,)
        return np.where(sg > 0, need_side[1.0], need_side[-1.0])

    # the pace across the heading: a smoothstep of length T carrying n has a largest slope
    # of 1.5 n / T, which must stay within tan(DETOUR_TURN_MAX_DEG) of the travel speed
    v_travel = float(np.median(np.linalg.norm(head, axis=-1)))
    turn_rate = np.tan(np.radians(K.DETOUR_TURN_MAX_DEG)) * v_travel

    fracs, min_s = fade_pace(brisk, brisker)

    def ramp(n):
        shortest = min_s
        if DETOUR_MIN_SCALES:
            shortest *= float(np.clip(float(n) / (K.DETOUR_MIN_SHIFT * scale),
                                      K.DETOUR_MIN_FRAC, 1.0))
        if DETOUR_HEADING_RAMP and turn_rate > 0:
            shortest = max(shortest, 1.5 * float(n) / turn_rate)
        return fade_seconds(float(n), speed, accel, shortest, fracs=fracs)

    def profile(sg):
        """The signed shift across the heading for these sides, ``(F,)``: each frame's
        need faded in and out at the pace (the largest wins); where the side changes
        between two contacts, it passes from one to the other by a smoothstep as long as
        the ramp that carries the change (centred on the gap between them) instead of
        jumping across where one fade overtakes the other."""
        need = need_for(sg)
        amount = np.zeros(F)
        signed = np.zeros(F)
        for f in np.flatnonzero(need > 0):
            w = smoothstep(1.0 - np.abs(secs - secs[f]) / max(ramp(need[f]), 1e-9), need[f])
            better = w > amount
            amount[better] = w[better]
            signed[better] = sg[f]
        nz = np.flatnonzero(need > 0)
        if DETOUR_NEAR_GAPS and near is not None:
            # a dip between two needs on one side, every frame of it near: stays aside
            for e, b in zip(nz[:-1], nz[1:]):
                if b > e + 1 and sg[e] == sg[b] and np.all(near[e:b + 1]):
                    lo = min(amount[e], amount[b])
                    dip = amount[e + 1:b] < lo
                    amount[e + 1:b][dip] = lo
                    signed[e + 1:b][dip] = sg[e]
        x = amount * signed
        for e, b in zip(nz[:-1], nz[1:]):
            if sg[e] == sg[b] or np.any(amount[e:b + 1] == 0.0):
                continue    # one side, or the fades part before the other side's begins
            # the crossing lasts at least the ramp that carries it, centred on the gap
            mid = 0.5 * (secs[e] + secs[b])
            half = 0.5 * max(secs[b] - secs[e], ramp(abs(x[b] - x[e])))
            lo = int(np.searchsorted(secs, mid - half, side="right")) - 1
            hi = int(np.searchsorted(secs, mid + half, side="left"))
            lo, hi = max(lo, 0), min(hi, F - 1)
            if hi - lo < 2:
                continue
            t = (secs[lo + 1:hi] - secs[lo]) / max(secs[hi] - secs[lo], 1e-12)
            x[lo + 1:hi] = x[lo] + smoothstep(t, x[hi] - x[lo])
        return x

    # keep the detour only where it does what it is for: the joints it clears, moved, must go
    # at most half as deep into the obstacles as it did (a sphere sweeping across the
    # path can meet the body on the side it steps to)
    def deep(off):
        dd = np.linalg.norm(P[:, tj, None, :] + off[:, None, None, :] - centers[:, None], axis=-1)
        return float(np.sum(np.where(radii[:, None, :] > 0, np.maximum(R - dd, 0.0), 0.0)))

    sides = [sgn]
    if DETOUR_ONE_SIDE and idx.size:
        # contacts whose ramps overlap pass on one side, the one that needs the smaller
        # detour, where that does what a detour is for: sides that change between them
        # swing the body across (seed 14's Blender walk between two sweeping spheres
        # jumped from -30 to +30 cm in one frame)
        need = need_for(sgn)
        groups = [[runs[0]]]
        for r in runs[1:]:
            prev = groups[-1][-1]
            gap = secs[r[0]] - secs[prev[-1]]
            if gap < ramp(need[prev].max()) + ramp(need[r].max()):
                groups[-1].append(r)
            else:
                groups.append([r])
        one = sgn.copy()
        for g in groups:
            fr = np.concatenate(g)
            if len(g) > 1 and len(np.unique(sgn[fr])) > 1:
                one[fr] = min((1.0, -1.0), key=lambda sg: float(need_side[sg][fr].max()))
        if np.any(one != sgn):
            sides = [one, sgn]
    base = deep(np.zeros((F, 3)))
    for sg in sides:
        shift = profile(sg)[:, None] * side
        if deep(shift) <= K.DETOUR_KEEP * base:
            return shift, trunk
    return np.zeros((F, 3)), trunk


def heading_change(P_src, P_res, parents, in_body, up, secs, scale=1.0):
    """The largest change of a travelling character's heading, and where.

    Parameters
    ----------
    P_src, P_res : (F,J,3) float
        Joint positions (m).
    parents : (J,) int
    in_body : (J,) bool
    up : int
    secs : (F,) float
    scale : float
        The character's size over ``REFERENCE_HEIGHT`` (whether it travels).

    Returns
    -------
    angle : float or None
        Degrees between the pelvis' horizontal velocities of the result and the source,
        each averaged over +-``HEADING_CHANGE_S``, at the frame where it is largest, among
        the frames where the source's goes at least ``HEADING_SPEED_FRAC`` of its median
        speed; ``None`` where the character does not travel
        (:func:`usdlattice.solve.path.travels`).
    frame : int or None
    """
    in_body = np.asarray(in_body, bool)
    F = P_src.shape[0]
    if F < 3 or not travels(P_src, parents, in_body, up, scale):
        return None, None
    h = hips_joint(np.asarray(parents), in_body)
    vs, vr = (heading(P, h, up, secs, K.HEADING_CHANGE_S) for P in (P_src, P_res))
    sp = np.linalg.norm(vs, axis=-1)
    ok = sp >= K.HEADING_SPEED_FRAC * float(np.median(sp))
    upv = np.eye(3)[up]
    ang = np.degrees(np.abs(np.arctan2(np.cross(vs, vr) @ upv, np.einsum("fi,fi->f", vs, vr))))
    ang = np.where(ok, ang, 0.0)
    f = int(np.argmax(ang))
    return float(ang[f]), f


def detour_turn(P, parents, in_body, up, shift, secs) -> np.ndarray:
    """How far the body turns with a bent path: the angle, about ``up``, from the
    source's heading to the detoured path's (the pelvis' smoothed horizontal velocity,
    without and with the shift's), per frame; faded out where the pelvis nearly stops,
    and within ``DETOUR_TURN_MAX_DEG``.

    Parameters
    ----------
    P : (F,J,3) float
        Source joint positions (m).
    parents : (J,) int
    in_body : (J,) bool
    up : int
    shift : (F,3) float
        The detour (:func:`trunk_detour`), zero along ``up``.
    secs : (F,) float

    Returns
    -------
    (F,) float
        Radians, counter-clockwise about ``up`` (right-handed); zeros without a shift.
    """
    F = len(P)
    if F < 3 or not np.any(shift):
        return np.zeros(F)
    hips = hips_joint(parents, np.asarray(in_body, bool))
    v = heading(P, hips, up, secs)
    w = v + _heading_mean(np.gradient(shift, secs, axis=0), secs)
    upv = np.eye(3)[up]
    ang = np.arctan2(np.cross(v, w) @ upv, np.einsum("fi,fi->f", v, w))
    # where the pelvis nearly stops the heading means nothing: fade the turn out
    sp = np.linalg.norm(v, axis=-1)
    ref = float(np.median(sp))
    fade = np.clip(sp / max(0.5 * ref, 1e-12), 0.0, 1.0) if ref > 0 else np.zeros(F)
    lim = np.radians(K.DETOUR_TURN_MAX_DEG)
    return np.clip(ang * fade, -lim, lim)


def turn_matrices(angle: np.ndarray, up: int) -> np.ndarray:
    """Rotations about the ``up`` axis (column-vector, ``x' = R x``), ``(F,3,3)``."""
    a = np.asarray(angle, float)
    c, s = np.cos(a), np.sin(a)
    i, j = (up + 1) % 3, (up + 2) % 3
    R = np.zeros(a.shape + (3, 3))
    R[..., up, up] = 1.0
    R[..., i, i] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    R[..., j, j] = c
    return R


__all__ = ["trunk_detour", "detour_turn", "turn_matrices", "trunk_joints", "hips_joint", "heading",
           "heading_change"]
