"""Plausibility before clearance: the result never keeps a broken pose.

The last stage of the default method. Where the result still bends a knee or elbow the
other way than its source (:meth:`usdlattice.solve.limits.Limits.reversed_hinges`),
turns a joint about its own bone by more than ``TWIST_LIMIT_DEG`` from the source
(:meth:`~usdlattice.solve.limits.Limits.twist_change`), or pops (a one-frame joint
acceleration above ``GUARD_POP_RATIO`` times the source's largest), its change from the
source is scaled back toward the source:

- joint by joint for hinges and twist: a joint's own bend and twist depend on its own
  local rotation only, so scaling that joint's local offset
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
from .offsets import apply_offsets, local_offsets
from .pose import matrix_to_quat
from .timing import joint_kinematics, ramp_seconds


@dataclass
class Held:
    """What the guard took back.

    Attributes
    ----------
    frames : (F,) bool
        Frames whose pose was scaled back toward the source.
    hinge, twist, pop : int
        Frames that had each defect before the guard.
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
    joints: dict = field(default_factory=dict)
    left: dict = field(default_factory=dict)


def _joint_defects(W, lim, skel_world, parents, twist_limit):
    """Per frame and joint: a reversed hinge or a twist beyond the limit, and the reversed
    hinges alone, both ``(F,J)`` bool."""
    L, R = local_rotations(W, skel_world, parents)
    bad = lim.twist_change(matrix_to_quat(R)) > twist_limit
    rev = np.zeros_like(bad)
    if lim.hinges.size:
        rev[:, lim.hinges] = lim.reversed_hinges(L, R)
        bad |= rev
    return bad, rev


def _accel(P, secs):
    """One-frame acceleration of each joint at each frame, ``(F,J)`` (0 at the ends;
    :func:`usdlattice.solve.timing.joint_kinematics`)."""
    out = np.zeros(P.shape[:2])
    if P.shape[0] >= 3:
        out[1:-1] = joint_kinematics(P, secs)[1]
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
    pad = np.concatenate([np.zeros(n), m, np.zeros(n)])
    out = np.convolve(pad, k, mode="valid")
    return np.clip(np.maximum(out, 0.0), 0.0, 1.0)


def guard(W_src: np.ndarray, W: np.ndarray, secs: np.ndarray, parents: np.ndarray,
          skel_world: np.ndarray, limits, body: np.ndarray, *,
          twist_limit_deg: float = K.TWIST_LIMIT_DEG, pop_ratio: float = K.GUARD_POP_RATIO,
          a_floor: float = K.ACCEL_FLOOR, speed: float = 0.0, accel: float = 0.0,
          levels=K.GUARD_LEVELS, sigmas=K.DEPOP_SIGMAS_S, rounds: int = K.GUARD_ROUNDS,
          base: np.ndarray | None = None):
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
    a_floor : float
        Floor of the source's largest acceleration (m/s^2), as in the metrics.
    speed, accel : float
        The source's fastest joint (m/s) and largest acceleration (m/s^2): the pace the
        fades keep (:func:`usdlattice.solve.timing.ramp_seconds`).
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
    a_ref = max(float(_accel(Pb, secs).max()), a_floor)
    bj = np.flatnonzero(body)
    n_kids = np.bincount(parents[parents >= 0], minlength=J)
    held = Held(frames=np.zeros(F, bool))

    def defects(X):
        jd, rev = _joint_defects(X, limits, skel_world, parents, tl)
        pop = _accel(X[:, body, 3, :3], secs) > pop_ratio * a_ref   # (F,Jb)
        return jd, pop, rev

    jd, pop, hin = defects(W)
    held.hinge = int(hin.any(axis=1).sum())
    held.twist = int((jd & ~hin).any(axis=1).sum())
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
        r = 1.0 - cut
        for j in np.flatnonzero(r.max(axis=0) > 0):
            T = max(ramp_seconds(float((r[:, j] * mag[:, j]).max()), speed, accel), dt)
            rj = _fade(r[:, j], secs, 0.5 * min(T, K.RAMP_MAX_S))
            rot[:, j] *= (1.0 - rj)[:, None]
            trans[:, j] *= (1.0 - rj)[:, None]
        out = apply_offsets(B, rot, trans, parents, skel_world)
        jd, pop, _ = defects(out)
    moved = np.any(rot != rot0, axis=-1) | np.any(trans != trans0, axis=-1)
    held.frames = moved.any(axis=1)
    held.joints = {int(j): int(moved[:, j].sum()) for j in range(J) if moved[:, j].any()}
    held.left = {"joint": int(jd.any(axis=1).sum()), "pop": int(pop.any(axis=1).sum())}
    return out, held


__all__ = ["guard", "Held"]
