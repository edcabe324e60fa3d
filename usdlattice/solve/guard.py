"""Plausibility before clearance: the result never keeps a broken pose.

The last stage of the default method. Where the result still bends a knee or elbow the
other way than its source (:meth:`usdlattice.solve.limits.Limits.reversed_hinges`),
turns a joint about its own bone by more than ``TWIST_LIMIT_DEG`` from the source
(:meth:`~usdlattice.solve.limits.Limits.twist_change`), leaves the clip's widened range
of motion by more than ``ROM_GUARD_DEG`` (``ROM_GUARD``), or pops (a one-frame joint
acceleration above ``GUARD_POP_RATIO`` times the source's largest), its change from the
source is scaled back toward the source:

- joint by joint for hinges, twist and range: a joint's own bend, twist and range depend
  on its own local rotation only, so scaling that joint's local offset
  (:mod:`usdlattice.solve.offsets`) removes them without touching the rest;
- the whole pose for a pop.

Each scale is the largest of ``GUARD_LEVELS`` that removes the defect, and it is faded in
and out over as long as the displacement it takes back needs at the performer's pace
(:func:`usdlattice.solve.timing.ramp_seconds`), so the fade adds no pop of its own. The
source has none of these defects (each is measured against it), so scaling all the way
back always removes them. What the obstacles lose is clearance; the caller measures the
penetration that remains and says so.

NumPy only; row-vector world matrices (F,J,4,4).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from usdlattice import constants as K
from .limits import local_rotations
from .depop import _gauss, around
from .ik import ancestors
from .measure import plant_spreads
from .offsets import apply_offsets, local_offsets
from .pose import matrix_to_quat
from .timing import fade_seconds, joint_kinematics, ramp_seconds


@dataclass
class Held:
    """What the guard took back.

    Attributes
    ----------
    frames : (F,) bool
        Frames whose pose was scaled back toward the source.
    hinge, twist, pop, rom : int
        Frames that had each defect before the guard (``rom``: a joint beyond the
        widened range of motion, ``ROM_GUARD``).
    slide : int
        Frames scaled back so that a planted foot does not slide (:func:`keep_plants`).
    joints : dict
        Joint index -> frames it was scaled back on.
    left : dict
        Defect frames that remain (``hinge``, ``twist``, ``pop``); zero unless the
        rounds ran out.
    """

    frames: np.ndarray
    hinge: int = 0
    twist: int = 0
    pop: int = 0
    rom: int = 0
    slide: int = 0
    joints: dict = field(default_factory=dict)
    left: dict = field(default_factory=dict)


#: A limited joint whose local rotation leaves the clip's range of motion widened by the
#: margin (:meth:`usdlattice.solve.limits.Limits.rom_excess`) by more than
#: ``ROM_GUARD_DEG`` is a joint defect too: the leg IK, holding a planted foot under a body
#: that moved, can take a hip or an ankle there after the limits' last clamp (up to that,
#: the result keeps it, and its notes say so beyond ``ROM_NOTE_DEG``).
ROM_GUARD = True


def _joint_defects(W, lim, skel_world, parents, twist_limit):
    """Per frame and joint: a reversed hinge, a twist beyond the limit or (``ROM_GUARD``)
    a rotation beyond the widened range of motion; and each of the three alone (reversed
    hinges, twists, rotations beyond the range); each ``(F,J)`` bool."""
    L, R = local_rotations(W, skel_world, parents)
    q = matrix_to_quat(R)
    tw = lim.twist_change(q) > twist_limit
    bad = tw.copy()
    rom = np.zeros_like(bad)
    if ROM_GUARD:
        rom = (lim.rom_excess(q) > np.radians(K.ROM_GUARD_DEG)) & lim.limited[None]
        bad |= rom
    rev = np.zeros_like(bad)
    if lim.hinges.size:
        rev[:, lim.hinges] = lim.reversed_hinges(L, R)
        bad |= rev
    return bad, rev, tw, rom


def _accel(P, secs):
    """One-frame acceleration of each joint at each frame, ``(F,J)`` (0 at the ends;
    :func:`usdlattice.solve.timing.joint_kinematics`)."""
    out = np.zeros(P.shape[:2])
    if P.shape[0] >= 3:
        out[1:-1] = joint_kinematics(P, secs)[1]
    return out


def _accel_ref(P, secs, floor):
    """The largest one-frame acceleration of a motion's joints ``P (F,J,3)``, at least
    ``floor`` (m/s^2): what pops are judged against."""
    return max(float(_accel(P, secs).max()), floor)


def _speed(P, secs):
    """One-frame speed of each joint at each frame, ``(F,J)``: the larger of the speeds
    into and out of the frame (:func:`usdlattice.solve.timing.joint_kinematics`)."""
    out = np.zeros(P.shape[:2])
    if P.shape[0] >= 2:
        v = joint_kinematics(P, secs)[0]
        out[:-1] = v
        out[1:] = np.maximum(out[1:], v)
    return out


def _limb(parents, n_kids, p):
    """The joints whose own offsets move joint ``p``'s position within its limb: its
    ancestors up to the first whose parent branches (``p`` itself for the root)."""
    out = []
    j = int(parents[p])
    if j < 0:
        return [p]
    while j >= 0:
        out.append(j)
        q = int(parents[j])
        if q < 0 or n_kids[q] > 1:
            break
        j = q
    return out


def _fade(r, secs, T):
    """``r`` (F,) in [0,1] widened and smoothed in time: at least ``r`` everywhere, zero
    beyond ``2 T`` of every nonzero frame, with fades of about ``2 T`` seconds (a running
    maximum over ``T`` each side, then a Hann window of the same half-width)."""
    F = len(r)
    if F < 3 or not np.any(r > 0):
        return r
    dt = float(np.median(np.diff(secs)))
    n = max(int(np.ceil(T / max(dt, 1e-12))), 1)
    pad = np.concatenate([np.zeros(n), r, np.zeros(n)])
    win = np.lib.stride_tricks.sliding_window_view(pad, 2 * n + 1)
    m = win.max(axis=1)
    k = 0.5 - 0.5 * np.cos(2 * np.pi * (np.arange(2 * n + 1) + 1) / (2 * n + 2))
    k /= k.sum()
    # beyond the clip's ends the widened input goes on as at its first and last frames:
    # a defect at an end is held to the end (zero padding would lower it there)
    pad = np.pad(m, n, mode="edge")
    out = np.convolve(pad, k, mode="valid")
    return np.clip(np.maximum(out, 0.0), 0.0, 1.0)


#: Where the guard takes back a planted leg, it takes back the hips and root above it too.
PLANTED_ROOT = True
#: A joint faster than ``speed_ratio`` of the source's fastest is a defect, as a pop is.
SPEED_GUARD = True


def _carry_cut_up(cut, parents, chains, plants):
    """In place: on each frame a leg's foot is planted, the joints above the leg's hip
    (up to the root) take the smallest scale of the leg's own joints."""
    for c, (h, k, a) in enumerate(chains):
        leg = [h, k, a]
        up_ = ancestors(parents, h)
        if not up_:
            continue
        m = cut[:, leg].min(axis=1)
        f = np.flatnonzero(plants[:, c] & (m < 1.0))
        if f.size:
            cut[np.ix_(f, up_)] = np.minimum(cut[np.ix_(f, up_)], m[f, None])


#: Passes that even out the fades within each plant of a leg the guard takes back.
PLANT_FADE_PASSES = 2


def _plant_runs(parents, chains, plants):
    """``(joints, frames)`` per plant run of each leg: the leg's hip, knee and ankle and
    the joints above its hip, and the run's frames."""
    out = []
    for c, (h, k, a) in enumerate(chains):
        legup = sorted(set([h, k, a] + ancestors(parents, h)))
        idx = np.flatnonzero(plants[:, c])
        for run in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1):
            if run.size:
                out.append((legup, run))
    return out


def guard(W_src: np.ndarray, W: np.ndarray, secs: np.ndarray, parents: np.ndarray,
          skel_world: np.ndarray, limits, body: np.ndarray, *,
          twist_limit_deg: float = K.TWIST_LIMIT_DEG, pop_ratio: float = K.GUARD_POP_RATIO,
          speed_ratio: float = K.PEAK_SPEED_RATIO_MAX,
          a_floor: float = K.ACCEL_FLOOR, speed: float = 0.0, accel: float = 0.0,
          levels=K.GUARD_LEVELS, sigmas=K.DEPOP_SIGMAS_S, rounds: int = K.GUARD_ROUNDS,
          base: np.ndarray | None = None, plants=None, fracs=None):
    """The result scaled back toward its source wherever it keeps a broken pose.

    Parameters
    ----------
    W_src, W : (F,J,4,4) float
        Source and result world matrices (meters).
    secs : (F,) float
        Sample times, seconds.
    parents : (J,) int
    skel_world : (F,4,4) float
    limits : usdlattice.solve.limits.Limits
        The source's hinges, bone axes and rotations.
    body : (J,) bool
        Joints whose accelerations count.
    twist_limit_deg : float
    pop_ratio : float
        Largest one-frame acceleration kept, over the source's largest.
    speed_ratio : float
        With ``SPEED_GUARD``, the largest one-frame joint speed kept, over the source's
        fastest joint: a joint faster is taken back as a pop is.
    a_floor : float
        Floor of the source's largest acceleration (m/s^2), as in the metrics.
    speed, accel : float
        The source's fastest joint (m/s) and largest acceleration (m/s^2): the pace the
        fades keep (:func:`usdlattice.solve.timing.ramp_seconds`).
    fracs : (2,) float, optional
        The shares of ``speed`` and ``accel`` a fade may add (default ``RAMP_SPEED_FRAC``,
        ``RAMP_ACCEL_FRAC``; ``ramp_seconds``).
    levels : sequence of float
        Scales tried, largest first, ending at 0 (the source).
    sigmas : sequence of float
        Widths (s) of the low-pass of a pop's limb, one per round, before it is scaled.
    rounds : int
        The last one takes whatever still pops back to the source.
    base : (F,J,4,4) float, optional
        A pose free of these defects to scale back toward instead of the source (a
        guarded result before a last touch such as the leg IK); defects are still judged
        against the source.
    plants : (chains, (F,C) bool), optional
        The legs ``(hip, knee, ankle)`` and the frames their feet are planted on. Where the
        guard scales back a planted leg, it scales back the joints above the leg's hip
        (the hips and the root) as far: a leg taken back under hips left where the
        deformation carried them would drag its foot off the plant.

    Returns
    -------
    W : (F,J,4,4) float
        ``W`` itself where nothing is broken.
    held : Held
    """
    F, J = W.shape[:2]
    parents = np.asarray(parents)
    body = np.asarray(body, bool)
    if not body.any():
        body = np.ones(J, bool)
    tl = np.radians(twist_limit_deg)
    Pb = W_src[:, body, 3, :3]
    a_ref = _accel_ref(Pb, secs, a_floor)
    bj = np.flatnonzero(body)
    n_kids = np.bincount(parents[parents >= 0], minlength=J)
    held = Held(frames=np.zeros(F, bool))

    v_ref = float(_speed(Pb, secs).max()) if SPEED_GUARD else 0.0

    def defects(X):
        jd, rev, tw, rom = _joint_defects(X, limits, skel_world, parents, tl)
        pop = _accel(X[:, body, 3, :3], secs) > pop_ratio * a_ref   # (F,Jb)
        if v_ref > 0:
            # a joint faster than speed_ratio of the performer's fastest: as a pop
            pop |= _speed(X[:, body, 3, :3], secs) > speed_ratio * v_ref
        return jd, pop, rev, tw, rom

    jd, pop, hin, tw, rom = defects(W)
    held.hinge = int(hin.any(axis=1).sum())
    held.twist = int((tw & ~hin).any(axis=1).sum())
    held.rom = int(rom.any(axis=1).sum())
    held.pop = int(pop.any(axis=1).sum())
    if not jd.any() and not pop.any():
        return W, held
    B = W_src if base is None else base
    rot, trans = local_offsets(B, W, parents, skel_world)
    # how far each joint's offset carries its subtree: its rotation times the longest
    # reach below it (m per radian), for the fades' length
    P = W_src[:, :, 3, :3]
    reach = np.zeros(J)
    for c in range(J - 1, -1, -1):
        p = parents[c]
        if p >= 0:
            d = float(np.linalg.norm(P[:, c] - P[:, p], axis=-1).max())
            reach[p] = max(reach[p], reach[c] + d)
    rot0, trans0 = rot.copy(), trans.copy()
    mag = np.linalg.norm(rot, axis=-1) * reach[None] + np.linalg.norm(trans, axis=-1)
    dt = float(np.median(np.diff(secs))) if F > 1 else 1.0
    out = W
    lv = [float(x) for x in levels if x < 1.0]
    sig = tuple(sigmas)
    n_rounds = max(int(rounds), 1)
    # a planted leg is taken back by one scale per plant (PLANTED_ROOT)
    runs = _plant_runs(parents, *plants) if (PLANTED_ROOT and plants is not None) else []
    for rnd in range(n_rounds):
        if not jd.any() and not pop.any():
            break
        last = rnd == n_rounds - 1
        # per joint: the largest level that removes its own defect at each frame
        cut = np.ones((F, J))
        todo = jd.copy()
        for lev in lv:
            if not todo.any():
                break
            k = np.where(todo, lev, 1.0)[..., None]
            Xl = apply_offsets(B, rot * k, trans * k, parents, skel_world)
            ok = todo & ~_joint_defects(Xl, limits, skel_world, parents, tl)[0]
            cut[ok] = lev
            todo &= ~ok
        cut[todo] = 0.0
        smooth = np.zeros((F, J), bool)
        if pop.any():
            # a pop: the joints that move the popping joint within its limb (from the
            # third round: all its ancestors) low-pass their offsets around it, wider each
            # round; when the widths run out, they are scaled back (halved, or at the
            # last round taken back to the source)
            for f, i in zip(*np.nonzero(pop)):
                p = int(bj[i])
                chain = _limb(parents, n_kids, p) if rnd < 2 else ancestors(parents, p)
                lo, hi = max(f - 1, 0), min(f + 2, F)
                if rnd < len(sig):
                    smooth[lo:hi, chain] = True
                else:
                    cut[lo:hi, chain] = np.minimum(cut[lo:hi, chain], 0.0 if last else 0.5)
        if smooth.any():
            sg = sig[rnd] / max(dt, 1e-12)
            for j in np.flatnonzero(smooth.any(axis=0)):
                m = around(smooth[:, j], sg)[:, None]
                rot[:, j] = (1 - m) * rot[:, j] + m * _gauss(rot[:, j], sg)
                trans[:, j] = (1 - m) * trans[:, j] + m * _gauss(trans[:, j], sg)
        if runs:
            _carry_cut_up(cut, parents, *plants)
        r = 1.0 - cut
        for legup, run in runs:     # a planted leg is taken back by one scale per plant
            r[np.ix_(run, legup)] = r[np.ix_(run, legup)].max(axis=0)
        Tj = {j: 0.5 * fade_seconds(float((r[:, j] * mag[:, j]).max()), speed, accel, dt,
                                    fracs=fracs)
              for j in np.flatnonzero(r.max(axis=0) > 0)}
        R = np.zeros_like(r)
        for j, T in Tj.items():
            R[:, j] = _fade(r[:, j], secs, T)
        for _ in range(PLANT_FADE_PASSES if runs else 0):
            # the fades may reach into a plant unevenly: the plant takes their largest
            for legup, run in runs:
                R[np.ix_(run, legup)] = R[np.ix_(run, legup)].max(axis=0)
            for j, T in Tj.items():
                R[:, j] = _fade(R[:, j], secs, T)
        for j in Tj:
            rot[:, j] *= (1.0 - R[:, j])[:, None]
            trans[:, j] *= (1.0 - R[:, j])[:, None]
        out = apply_offsets(B, rot, trans, parents, skel_world)
        jd, pop, _, _, _ = defects(out)
    moved = np.any(rot != rot0, axis=-1) | np.any(trans != trans0, axis=-1)
    held.frames = moved.any(axis=1)
    held.joints = {int(j): int(moved[:, j].sum()) for j in range(J) if moved[:, j].any()}
    held.left = {"joint": int(jd.any(axis=1).sum()), "pop": int(pop.any(axis=1).sum())}
    return out, held


def keep_plants(W_src: np.ndarray, W: np.ndarray, secs: np.ndarray, parents: np.ndarray,
                skel_world: np.ndarray, plant: np.ndarray, *, slide: float, broken: float,
                speed: float = 0.0, accel: float = 0.0, rounds: int = K.KEEP_PLANT_ROUNDS,
                body: np.ndarray | None = None, a_floor: float = K.ACCEL_FLOOR,
                pop_ratio: float = K.GUARD_POP_RATIO, up: int | None = None, fracs=None):
    """The result scaled back toward its source wherever a planted foot slides.

    A foot that slides more than ``broken`` within one of the source's plants is a motion
    no TD keeps, however clear of the obstacles. Over such a plant the whole pose's
    change from the source (every joint's local offset, :mod:`usdlattice.solve.offsets`)
    is scaled by one factor, chosen so that the slide comes down to ``slide``, and faded
    in and out at the performer's pace (:func:`usdlattice.solve.timing.ramp_seconds`) as
    the guard's scales are. A fade that makes another plant slide beyond ``broken`` is
    taken up in the next round; from the last round on, what still slides goes back to
    the source, where no foot slides, until no fade slides another plant. What the
    obstacles lose is clearance; the caller measures the penetration that remains and
    says so.

    Parameters
    ----------
    W_src, W : (F,J,4,4) float
        Source and result world matrices.
    secs : (F,) float
    parents : (J,) int
    skel_world : (F,4,4) float
    plant : (F,J) bool
        The source's planted joints (:func:`usdlattice.solve.measure.foot_plants`).
    slide, broken : float
        The slide (m) a plant is brought down to, and the slide beyond which it is.
    speed, accel : float
        The source's fastest joint (m/s) and largest acceleration (m/s^2).
    fracs : (2,) float, optional
        As :func:`guard`'s.
    rounds : int
    body : (J,) bool, optional
        Joints whose accelerations count (default all).
    a_floor, pop_ratio : float
        As the guard's: a fade whose one-frame acceleration exceeds ``pop_ratio`` times
        the source's largest (at least ``a_floor``, m/s^2), and the result's own, is
        lengthened (doubled, up to ``KEEP_PLANT_FADE_GROWTH`` times).
    up : int, optional
        With it, a plant turned as a whole about the vertical does not slide
        (:func:`usdlattice.solve.measure.plant_slide`).

    Returns
    -------
    W : (F,J,4,4) float
        ``W`` itself where no plant slides beyond ``broken``.
    frames : (F,) bool
        Frames scaled back.
    """
    F = W.shape[0]
    none = np.zeros(F, bool)
    P0 = W_src[:, :, 3, :3]
    if F < 2 or not plant.any() or \
            not any(s > broken for _, s in plant_spreads(W[:, :, 3, :3] - P0, plant, P0, up)):
        return W, none
    body = np.ones(W.shape[1], bool) if body is None or not np.any(body) else \
        np.asarray(body, bool)
    a_ref = _accel_ref(P0[:, body], secs, a_floor)
    a_lim = max(pop_ratio * a_ref, float(_accel(W[:, body, 3, :3], secs).max()))
    rot, trans = local_offsets(W_src, W, parents, skel_world)
    mag = np.linalg.norm(W[:, :, 3, :3] - P0, axis=-1).max(axis=1)
    dt = float(np.median(np.diff(secs)))
    r = np.zeros(F)
    R = np.zeros(F)
    out = W
    rounds = max(int(rounds), 1)
    # runs of consecutive planted frames, all joints together (their starts)
    n_runs = int(np.count_nonzero(plant[0])) + int(np.count_nonzero(plant[1:] & ~plant[:-1]))
    # after `rounds`, whatever still slides goes back to the source, round after round
    # until the fades slide no other plant (each round takes at least one more plant
    # all the way back, so this ends; with every plant back, nothing slides)
    for rnd in range(rounds + n_runs):
        bad = [(run, s) for run, s in plant_spreads(out[:, :, 3, :3] - P0, plant, P0, up)
               if s > broken]
        if not bad:
            break
        last = rnd >= rounds - 1
        for run, s in bad:
            # the slide shrinks with the pose's scale (1 - R): bring it down to `slide`
            keep = 0.0 if last else (1.0 - float(R[run].max())) * slide / s
            r[run] = np.maximum(r[run], 1.0 - keep)
        T = max(ramp_seconds(float((r * mag).max()), speed, accel, fracs), dt)
        for grow in range(K.KEEP_PLANT_FADE_GROWTH + 1):
            # the fade scales a changing displacement: where that pops more than the
            # result did (or than pop_ratio of the source), the fade is made longer
            R = _fade(r, secs, 0.5 * min(T * 2.0 ** grow, 2.0 * K.RAMP_MAX_S))
            k = (1.0 - R)[:, None, None]
            out = apply_offsets(W_src, rot * k, trans * k, parents, skel_world)
            out[R == 0] = W[R == 0]      # frames the fades do not reach: bit for bit
            if float(_accel(out[:, body, 3, :3], secs).max()) <= a_lim:
                break
    return out, R > 0


__all__ = ["guard", "Held", "keep_plants"]
