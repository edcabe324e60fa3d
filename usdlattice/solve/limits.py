"""Joint limits learnt from the clip itself: hinges, twist about the bone, range of motion.

A *hinge* (knee, elbow) is a joint with one child bone whose bend, seen in its parent's
frame (the upper bone's own frame), stays on one side of one plane over the source clip,
or one with the usual names. Its bend direction must not flip. Every chained joint's
*twist* (the swing-twist split, about its own bone, of its local rotation's change from
the source) stays within ``TWIST_LIMIT_DEG``; its local rotation stays within the clip's
own per-axis range (rotation vectors about the joint's mean source rotation) widened by a
margin. Free joints (roots, the Hips of a skeleton whose root stays put) are the path's
and facing's to change and are not limited.

Conventions: USD row-vector world matrices ``W`` (F,J,4,4); local rotations are
returned in column convention (``v_parent = R v_local``). NumPy only.
"""
from __future__ import annotations

import re

import numpy as np

from usdlattice import constants as K
from .pose import _cross, local_from_world, matrix_to_quat, polar, quat_to_matrix, swing

#: Rounds of the clamp's range of motion and twist, alternated (1: each once).
CLAMP_ROUNDS = 3

#: Name fragments (lower case) of knee and elbow joints, besides the geometric test.
HINGE_NAMES = re.compile(r"knee|elbow|lowerleg|lowerarm|forearm|shin|calf|(left|right)leg$")


def local_rotations(W: np.ndarray, skel_world: np.ndarray, parents: np.ndarray):
    """Local matrices and their rotations.

    Returns
    -------
    L : (F,J,4,4) float
        Row-vector local matrices (``W[j] = L[j] @ W[parent]``).
    R : (F,J,3,3) float
        Their rotations (column convention, reflection and scale removed).
    """
    L = local_from_world(W, skel_world, parents)
    R = _rotations(np.swapaxes(L[..., :3, :3], -1, -2))
    return L, R


def _rotations(M: np.ndarray) -> np.ndarray:
    """:func:`usdlattice.solve.pose.polar` of ``(...,3,3)`` matrices that are mostly a
    rotation times a positive per-axis scale (``R @ diag(s)``): those are read off by
    normalising their columns; the SVD is left for the others (shear, mirrors)."""
    n = np.linalg.norm(M, axis=-2, keepdims=True)
    R = M / np.maximum(n, 1e-300)
    G = np.swapaxes(R, -1, -2) @ R
    e = np.abs(G - np.eye(3)).max(axis=(-1, -2))
    # two Bjorck steps to the nearest rotation (float32 data is off by 1e-7)
    R = R @ (1.5 * np.eye(3) - 0.5 * G)
    G = np.swapaxes(R, -1, -2) @ R
    R = R @ (1.5 * np.eye(3) - 0.5 * G)
    det = np.linalg.det(R)
    bad = (e > 1e-3) | (det < 0.5) | (n.min(axis=(-1, -2)) < 1e-12)
    if np.any(bad):
        R[bad] = polar(M[bad])
    return R


def _norm(v, keepdims=False):
    """``np.linalg.norm(v, axis=-1)`` of a float array, without its checks: the same
    square root of the same reduction (bit for bit)."""
    return np.sqrt(np.add.reduce(v * v, axis=-1, keepdims=keepdims))


def _unit(v, eps=1e-12):
    n = _norm(v, keepdims=True)
    return v / np.maximum(n, eps)


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of (w, x, y, z) quaternions, ``(...,4)``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, av = a[..., :1], a[..., 1:]
    bw, bv = b[..., :1], b[..., 1:]
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    np.subtract(aw * bw, np.sum(av * bv, axis=-1, keepdims=True), out=out[..., :1])
    v = out[..., 1:]
    np.multiply(aw, bv, out=v)
    v += bw * av
    v += _cross(av, bv)   # the same products and differences as np.cross
    return out


def quat_log(q: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis times angle, radians, angle in [0, pi]) of quaternions, ``(...,3)``."""
    q = np.where(q[..., :1] < 0, -q, q)
    s = _norm(q[..., 1:])
    ang = 2.0 * np.arctan2(s, q[..., 0])
    k = np.where(s > 1e-12, ang / np.maximum(s, 1e-12), 2.0)
    return q[..., 1:] * k[..., None]


def quat_exp(r: np.ndarray) -> np.ndarray:
    """Unit quaternions of rotation vectors, ``(...,4)``."""
    ang = _norm(r)
    h = 0.5 * ang
    k = np.where(ang > 1e-12, np.sin(h) / np.maximum(ang, 1e-12), 0.5)
    return np.concatenate([np.cos(h)[..., None], r * k[..., None]], axis=-1)


def twist_angle(q: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Signed twist (radians, in (-pi, pi]) of rotations about unit axes (swing-twist split).

    Parameters
    ----------
    q : (...,4) float
        Rotations (w, x, y, z).
    axis : (...,3) float
        Unit twist axes, in the frame the rotation acts in.
    """
    along = np.sum(q[..., 1:] * axis, axis=-1)
    ang = 2.0 * np.arctan2(along, q[..., 0])
    return (ang + np.pi) % (2 * np.pi) - np.pi


def bone_axes(L: np.ndarray, parents: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Each joint's own bone direction in its local frame: the mean direction of its child
    bones that have length (zero where it has none), ``(J,3)``."""
    J = len(parents)
    out = np.zeros((J, 3))
    for c, p in enumerate(parents):
        if p < 0:
            continue
        if np.linalg.norm(P[:, c] - P[:, p], axis=-1).mean() <= K.ZERO_BONE:
            continue
        out[p] += _unit(L[:, c, 3, :3].mean(axis=0))
    n = np.linalg.norm(out, axis=-1)
    return np.where(n[:, None] > 1e-9, out / np.maximum(n, 1e-12)[:, None], 0.0)


def bends(L: np.ndarray, R: np.ndarray, axes: np.ndarray, joints: np.ndarray):
    """Bend of each joint seen in its parent's frame (the upper bone's frame).

    Parameters
    ----------
    L : (F,J,4,4) float
    R : (F,J,3,3) float
    axes : (J,3) float
        Bone directions (:func:`bone_axes`).
    joints : (h,) int

    Returns
    -------
    angle : (F,h) float
        Angle between the upper bone (parent -> joint) and the lower one, radians.
    normal : (F,h,3) float
        Unit bend normal ``upper x lower`` in the parent's frame.
    """
    t = _unit(L[:, joints, 3, :3])                           # upper bone, parent frame
    s = np.einsum("fhij,hj->fhi", R[:, joints], axes[joints])  # lower bone, parent frame
    n = np.cross(t, s)
    ang = np.arctan2(np.linalg.norm(n, axis=-1), np.sum(t * s, axis=-1))
    return ang, _unit(n)


def find_hinges(L, R, parents, P, names=None, min_bend_deg=None):
    """Knees and elbows: one child bone, a parent bone with length, and a bend that stays
    in one plane of the parent's frame over the source (95 % of the bent frames' normals
    within ``acos(HINGE_PLANE_COS)`` of their mean), from nearly straight
    (``HINGE_STRAIGHT_DEG``) to flexed (``HINGE_FLEX_DEG``); or a hinge's name.

    Returns
    -------
    hinges : (h,) int
    axis : (h,3) float
        Mean unit bend normal of each hinge in its parent's frame.
    """
    min_bend = np.radians(K.HINGE_BEND_DEG if min_bend_deg is None else min_bend_deg)
    axes = bone_axes(L, parents, P)
    J = len(parents)
    n_child = np.zeros(J, np.int64)
    for c, p in enumerate(parents):
        if p >= 0 and np.linalg.norm(P[:, c] - P[:, p], axis=-1).mean() > K.ZERO_BONE:
            n_child[p] += 1
    cand = [j for j in range(J) if parents[j] >= 0 and n_child[j] == 1
            and np.linalg.norm(P[:, j] - P[:, parents[j]], axis=-1).mean() > K.ZERO_BONE]
    cand = np.array(cand, np.int64)
    if cand.size == 0:
        return cand, np.zeros((0, 3))
    ang, nrm = bends(L, R, axes, cand)
    out, out_axis = [], []
    for i, j in enumerate(cand):
        bent = ang[:, i] > min_bend
        w = np.sin(ang[:, i])[:, None] * nrm[:, i]
        mean = w.sum(axis=0)
        axis = _unit(mean)
        named = names is not None and bool(HINGE_NAMES.search(names[j].split("/")[-1].lower()))
        a = np.degrees(ang[:, i])
        planar = bool(bent.any()) and bent.mean() >= K.HINGE_MIN_FRACTION and \
            np.percentile(nrm[bent, i] @ axis, 5) >= K.HINGE_PLANE_COS and \
            a.min() <= K.HINGE_STRAIGHT_DEG and a.max() >= K.HINGE_FLEX_DEG
        if named or planar:
            out.append(j)
            out_axis.append(axis)
    return np.array(out, np.int64), np.array(out_axis).reshape(-1, 3)


class Limits:
    """The clip's own joint limits, and a pass that makes a pose obey them.

    Parameters
    ----------
    W_src : (F,J,4,4) float
        Source world matrices.
    skel_world : (F,4,4) float
    parents : (J,) int
    chained : (J,) bool
        Joints that hang rigidly from their parent (others are free and not limited).
    names : list of str, optional
        Joint names (for :data:`HINGE_NAMES`).
    rom_margin_deg : float
        Widening of the clip's range of motion, degrees.
    animated : (J,) bool, optional
        Joints the animation drives (others are left alone).
    """

    def __init__(self, W_src, skel_world, parents, chained, names=None,
                 rom_margin_deg=K.ROM_MARGIN_DEG, animated=None):
        self.parents = np.asarray(parents)
        self.skel_world = skel_world
        P = W_src[:, :, 3, :3]
        L, R = local_rotations(W_src, skel_world, self.parents)
        self.R_src = R
        self.q_src = matrix_to_quat(R)
        J = len(parents)
        animated = np.ones(J, bool) if animated is None else np.asarray(animated, bool)
        self.chained = np.asarray(chained, bool)
        self.limited = self.chained & (self.parents >= 0) & animated
        self.axes = bone_axes(L, self.parents, P)
        self.bone_len = np.zeros(J)
        has = self.parents >= 0
        self.bone_len[has] = np.linalg.norm(P[:, has] - P[:, self.parents[has]], axis=-1).mean(0)
        self._aim = None
        self.hinges, self.hinge_axis = find_hinges(L, R, self.parents, P, names)
        self.src_bend, self.src_normal = bends(L, R, self.axes, self.hinges)
        # range of motion: per-axis box of rotation vectors about the mean rotation
        q = self.q_src
        q = np.where(np.sum(q * q[:1], axis=-1, keepdims=True) < 0, -q, q)
        mean = q.mean(axis=0)
        self.q_mean = mean / np.maximum(np.linalg.norm(mean, axis=-1, keepdims=True), 1e-12)
        r = self._rel(self.q_src)
        m = np.radians(rom_margin_deg)
        self.lo = r.min(axis=0) - m
        self.hi = r.max(axis=0) + m
        # clamped a little inside the bound, so that the measure (and round-off) keeps it
        self.twist_limit = np.radians(K.TWIST_LIMIT_DEG - K.LIMIT_SLACK_DEG)

    def take(self, frames: np.ndarray) -> "Limits":
        """The same limits on a subset of the frames (per-frame arrays sliced)."""
        out = object.__new__(Limits)
        out.__dict__.update(self.__dict__)
        for k in ("skel_world", "R_src", "q_src", "src_normal", "src_bend"):
            setattr(out, k, getattr(self, k)[frames])
        return out

    def _rel(self, q):
        """Rotation vectors of local rotations about each joint's mean, ``(F,J,3)``."""
        inv = self.q_mean * np.array([1.0, -1.0, -1.0, -1.0])
        return quat_log(quat_mul(inv[None], q))

    def rom_excess(self, q):
        """Largest per-axis excess over the widened range, radians, ``(F,J)``."""
        r = self._rel(q)
        ex = np.maximum(r - self.hi, self.lo - r).max(axis=-1)
        return np.maximum(ex, 0.0)

    def reversed_hinges(self, L: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Frames where each hinge bends the other way than the source at that frame,
        judged in the upper bone's frame, both bends over ``HINGE_BEND_DEG``, ``(F,h)`` bool.

        Parameters
        ----------
        L : (F,J,4,4) float
        R : (F,J,3,3) float
            Local matrices and rotations of the pose (:func:`local_rotations`).
        """
        if not self.hinges.size:
            return np.zeros((L.shape[0], 0), bool)
        ang, nrm = bends(L, R, self.axes, self.hinges)
        thr = np.radians(K.HINGE_BEND_DEG)
        return (ang > thr) & (self.src_bend > thr) & (np.sum(nrm * self.src_normal, axis=-1) < 0)

    def twist_change(self, q: np.ndarray) -> np.ndarray:
        """Each limited joint's twist about its own bone (swing-twist split of its local
        rotation's change from the source), radians, ``(F,J)`` (0 on other joints).

        Parameters
        ----------
        q : (F,J,4) float
            Local rotations of the pose.
        """
        F, J = q.shape[:2]
        tw = np.zeros((F, J))
        sel = np.flatnonzero(self.limited & np.any(self.axes != 0, axis=1))
        if sel.size:
            d = quat_mul(self.q_src[:, sel] * np.array([1.0, -1.0, -1.0, -1.0]), q[:, sel])
            tw[:, sel] = np.abs(twist_angle(d, self.axes[sel][None]))
        return tw

    def _aim_child(self):
        """Each joint's one child bone with length that it aims (-1: none or several), ``(J,)``."""
        if getattr(self, "_aim", None) is None:
            J = len(self.parents)
            kids = [[] for _ in range(J)]
            for c, p in enumerate(self.parents):
                if p >= 0 and self.chained[c] and self.bone_len[c] > K.ZERO_BONE:
                    kids[p].append(c)
            self._aim = np.array([k[0] if len(k) == 1 else -1 for k in kids], np.int64)
        return self._aim

    def _levels(self):
        """The joints by tree depth, root first (joints of one level are independent)."""
        if getattr(self, "_lev", None) is None:
            J = len(self.parents)
            depth = np.zeros(J, np.int64)
            for j, p in enumerate(self.parents):
                depth[j] = depth[p] + 1 if p >= 0 else 0
            self._lev = [np.flatnonzero(depth == d) for d in range(int(depth.max()) + 1)] \
                if J else []
        return self._lev

    def _clamp(self, ff, jj, q, R, t):
        """The per-frame clamp of limited joints ``jj`` at frames ``ff`` (flat pairs): range
        of motion, twist about the bone, hinge side. Every step is row by row, so a pair
        gives the same bits whatever else is in the batch.

        Parameters
        ----------
        ff, jj : (N,) int
        q : (N,4) float
            Local rotations.
        R : (N,3,3) float
            The same as matrices.
        t : (N,3) float
            Local translations (the upper bone, parent frame).

        Returns
        -------
        bad : (N,) bool
            Pairs the clamp changes.
        Rn : (N,3,3) float
            Clamped rotations (``R``'s rows where not ``bad``).
        """
        sign = np.array([1.0, -1.0, -1.0, -1.0])
        b = self.axes[jj]
        has = np.any(b != 0, axis=-1)
        qn = q.copy()
        bad = np.zeros(len(jj), bool)
        # range of motion, then the twist about the bone; the twist's fix can take the
        # rotation out of its range again, so the two alternate (CLAMP_ROUNDS), each round
        # only on the pairs the one before changed
        rows = np.arange(len(jj))
        for _ in range(max(int(CLAMP_ROUNDS), 1)):
            jr = jj[rows]
            r = quat_log(quat_mul(self.q_mean[jr] * sign, qn[rows]))
            rc = np.clip(r, self.lo[jr], self.hi[jr])
            out_r = np.any(rc != r, axis=-1)
            if out_r.any():
                rr = rows[out_r]
                qn[rr] = quat_mul(self.q_mean[jj[rr]], quat_exp(rc[out_r]))
                bad[rr] = True
            tw_rows = rows[has[rows]]
            if not tw_rows.size:
                break
            d = quat_mul(self.q_src[ff[tw_rows], jj[tw_rows]] * sign, qn[tw_rows])
            tw = twist_angle(d, b[tw_rows])
            over = np.abs(tw) > self.twist_limit
            if not over.any():
                break
            ro = tw_rows[over]
            fix = np.clip(tw[over], -self.twist_limit, self.twist_limit) - tw[over]
            qt = quat_exp(b[ro] * fix[:, None])
            qn[ro] = quat_mul(qn[ro], qt)   # twist about b in the joint frame
            bad[ro] = True
            rows = ro
        Rn = R.copy()
        if bad.any():
            Rn[bad] = quat_to_matrix(qn[bad])
        # hinge side
        if self.hinges.size:
            if getattr(self, "_hidx", None) is None:
                self._hidx = np.full(len(self.parents), -1, np.int64)
                self._hidx[self.hinges] = np.arange(self.hinges.size)
            hi = self._hidx[jj]
            rows = np.flatnonzero(hi >= 0)
            if rows.size:
                i = hi[rows]
                fr = ff[rows]
                bh = b[rows]
                tt = _unit(t[rows])
                s = np.matmul(Rn[rows], bh[..., None])[..., 0]
                nref = np.where((self.src_bend[fr, i] > np.radians(K.HINGE_BEND_DEG))[:, None],
                                self.src_normal[fr, i], self.hinge_axis[i])
                m = _unit(_cross(nref, tt))
                sm = np.sum(s * m, axis=-1)
                eps = np.sin(np.radians(K.HINGE_EPS_DEG))
                rev = sm < eps
                # only a real flip (the bend beyond the plane), not a straight limb
                bend = np.arccos(np.clip(np.sum(s * tt, axis=-1), -1, 1))
                rev &= bend > np.radians(K.HINGE_EPS_DEG)
                if rev.any():
                    rr = rows[rev]
                    s2 = _unit(s[rev] + (eps - sm[rev])[:, None] * m[rev])
                    Rn[rr] = swing(s[rev], s2) @ Rn[rr]
                    bad[rr] = True
                    # the swing may have moved the twist a little: clamp it again
                    qr = matrix_to_quat(Rn[rr])
                    d = quat_mul(self.q_src[ff[rr], jj[rr]] * sign, qr)
                    tw = twist_angle(d, bh[rev])
                    over = np.abs(tw) > self.twist_limit
                    if over.any():
                        fix = np.clip(tw[over], -self.twist_limit, self.twist_limit) - tw[over]
                        qr[over] = quat_mul(qr[over], quat_exp(bh[rev][over] * fix[:, None]))
                        Rn[rr[over]] = quat_to_matrix(qr[over])
        return bad, Rn

    def apply(self, W: np.ndarray, aim: np.ndarray | None = None) -> np.ndarray:
        """The pose nearest ``W`` (joint by joint, root to leaf) that obeys the limits.

        Each limited joint's local rotation is clamped into the range of motion, its twist
        change to ``TWIST_LIMIT_DEG``, and a hinge whose bend flips side is straightened
        onto its hinge plane; the subtree hangs from the clamped joint with its own local
        transforms, so a target the limits keep out of reach is left short. With ``aim``,
        a limited joint whose parent the limits moved first turns (the minimal swing) to
        aim its one child bone back at that child's position in ``aim``, and is then
        clamped itself: the chain below a clamped joint re-aims at what it reached, level
        by level. Frames and joints that obey already are returned bit for bit.

        The clamp runs on every limited joint of every frame at once, then again only on
        the (frame, joint) pairs a re-aim turned; the joints of one tree level are
        handled together. Each pair's arithmetic is the same as joint by joint.

        Parameters
        ----------
        W : (F,J,4,4) float
        aim : (F,J,3) float, optional
            Positions the children re-aim at (usually ``W``'s own joints).

        Returns
        -------
        (F,J,4,4) float
        """
        return self._apply(W, aim)[0]

    def _state(self, W, prev=None, moved=None, clamp=True):
        """What :meth:`apply` reads off a pose: local matrices ``L``, rotations ``R`` and
        their quaternions ``q`` (:func:`local_rotations`), and the clamp of every limited
        joint (``bad``, ``Rn``: :meth:`_clamp`).

        With ``prev``, the state of a pose that ``W`` equals except on the (frame, joint)
        pairs ``moved`` (F,J), only the pairs whose joint or parent moved are computed
        again: every value is a function of its pair's own matrices, so the others are
        the same bits. ``clamp=False`` leaves ``bad`` and ``Rn`` out (``None``).
        """
        par = self.parents
        if prev is None:
            L, R = local_rotations(W, self.skel_world, par)
            q = matrix_to_quat(R)
            if not clamp:
                return L, R, q, None, None
            F, J = W.shape[:2]
            bad = np.zeros((F, J), bool)
            Rn = R.copy()
            lim = np.flatnonzero(self.limited)
            if lim.size:
                ff = np.repeat(np.arange(F), lim.size)
                jj = np.tile(lim, F)
                bad[ff, jj], Rn[ff, jj] = self._clamp(ff, jj, q[ff, jj], R[ff, jj],
                                                       L[ff, jj, 3, :3])
            return L, R, q, bad, Rn
        L, R, q = (a.copy() for a in prev[:3])
        redo = moved.copy()
        has = par >= 0
        redo[:, has] |= moved[:, par[has]]
        f, j = np.nonzero(redo)
        if f.size:
            p = par[j]
            P = np.where((p >= 0)[:, None, None], W[f, np.maximum(p, 0)], self.skel_world[f])
            Lp = W[f, j] @ np.linalg.inv(P)
            L[f, j] = Lp
            R[f, j] = Rp = _rotations(np.swapaxes(Lp[..., :3, :3], -1, -2))
            q[f, j] = matrix_to_quat(Rp)
        if not clamp:
            return L, R, q, None, None
        bad, Rn = prev[3].copy(), prev[4].copy()
        if f.size:
            Rn[f, j] = R[f, j]
            bad[f, j] = False
            k = self.limited[j]
            if k.any():
                fk, jk = f[k], j[k]
                bad[fk, jk], Rn[fk, jk] = self._clamp(fk, jk, q[fk, jk], R[fk, jk],
                                                       L[fk, jk, 3, :3])
        return L, R, q, bad, Rn

    def _apply(self, W, aim=None, state=None):
        """:meth:`apply`, and the (frame, joint) pairs it changed ``(F,J)``; ``state``:
        :meth:`_state` of ``W`` when known (not changed here)."""
        L, R, q, bad, Rn = (a.copy() for a in (self._state(W) if state is None else state))
        F, J = W.shape[:2]
        out = W.copy()
        changed = np.zeros((F, J), bool)
        par = self.parents
        aim_child = self._aim_child() if aim is not None else None
        for js in self._levels():
            js = js[par[js] >= 0]
            if not js.size or not changed[:, par[js]].any():
                # only the clamp itself can move this level
                js = js[self.limited[js]]
                if not js.size or not bad[:, js].any():
                    continue
            pj = par[js]
            limj = self.limited[js]
            if aim is not None:
                sel = limj & (aim_child[js] >= 0)
                f, k = np.nonzero(changed[:, pj[sel]])
                if f.size:
                    j = js[sel][k]
                    p = par[j]
                    c = aim_child[j]
                    Wh = L[f, j] @ out[f, p]                     # hung from the moved parent
                    pos = Wh[:, 3, :3]
                    u = np.einsum("fj,fji->fi", L[f, c, 3, :3], Wh[:, :3, :3])
                    S = swing(u, aim[f, c] - pos)
                    Wh[:, :3, :3] = Wh[:, :3, :3] @ np.swapaxes(S, -1, -2)
                    L[f, j] = Wh @ np.linalg.inv(out[f, p])
                    R[f, j] = polar(np.swapaxes(L[f, j, :3, :3], -1, -2))
                    q[f, j] = matrix_to_quat(R[f, j])
                    b, r = self._clamp(f, j, q[f, j], R[f, j], L[f, j, 3, :3])
                    bad[f, j] = b
                    Rn[f, j] = r
            # a chained joint the limits leave alone hangs from its moved parent; a free
            # one keeps its place
            sel = ~limj & self.chained[js]
            f, k = np.nonzero(changed[:, pj[sel]])
            if f.size:
                j = js[sel][k]
                out[f, j] = L[f, j] @ out[f, par[j]]
                changed[f, j] = True
            f, k = np.nonzero(bad[:, js[limj]] | changed[:, pj[limj]])
            if f.size:
                j = js[limj][k]
                L3 = L[f, j, :3, :3] @ R[f, j] @ np.swapaxes(Rn[f, j], -1, -2)
                Lj = L[f, j].copy()
                Lj[:, :3, :3] = L3
                out[f, j] = Lj @ out[f, par[j]]
                changed[f, j] = True
        return out, changed

    def local_deltas(self, W_from: np.ndarray, W_to: np.ndarray) -> np.ndarray:
        """Rotation vectors (joint frame) taking each joint's local rotation in ``W_from``
        to that in ``W_to``, ``(F,J,3)`` (radians; zero where equal)."""
        _, R0 = local_rotations(W_from, self.skel_world, self.parents)
        _, R1 = local_rotations(W_to, self.skel_world, self.parents)
        q0, q1 = matrix_to_quat(R0), matrix_to_quat(R1)
        d = quat_log(quat_mul(q0 * np.array([1.0, -1.0, -1.0, -1.0]), q1))
        d[:, ~self.limited] = 0.0
        return d

    def rotate_locals(self, W: np.ndarray, D: np.ndarray, LR=None) -> np.ndarray:
        """``W`` with each limited joint's local rotation turned by ``exp(D)`` (joint frame),
        children hanging with their own local transforms (free joints keep their place).

        Parameters
        ----------
        W : (F,J,4,4) float
        D : (F,J,3) float
            Rotation vectors, radians.
        LR : tuple, optional
            ``local_rotations(W, ...)`` when known.

        Returns
        -------
        (F,J,4,4) float
        """
        return self._rotate(W, D, LR)[0]

    def _rotate(self, W, D, LR=None):
        """:meth:`rotate_locals`, and the (frame, joint) pairs it changed ``(F,J)``."""
        L, R = local_rotations(W, self.skel_world, self.parents) if LR is None else LR
        F, J = W.shape[:2]
        par = self.parents
        out = W.copy()
        changed = np.zeros((F, J), bool)
        turn = (_norm(D) > 0) & self.limited[None]
        jturn = turn.any(axis=0)  # (the joint-by-joint form turned every frame it touched)
        # the turns' matrices of every frame of those joints, row by row
        tj = np.flatnonzero(jturn)
        E = np.zeros((F, J, 3, 3))
        if tj.size:
            E[:, tj] = quat_to_matrix(quat_exp(D[:, tj]))
        for js in self._levels():
            js = js[(par[js] >= 0) & self.chained[js]]
            if not js.size:
                continue
            f, k = np.nonzero(changed[:, par[js]] | turn[:, js])
            if not f.size:
                continue
            j = js[k]
            Lj = L[f, j].copy()
            t = jturn[j]
            if t.any():
                ft, jt = f[t], j[t]
                Rn = R[ft, jt] @ E[ft, jt]
                Lj[t, :3, :3] = Lj[t, :3, :3] @ R[ft, jt] @ np.swapaxes(Rn, -1, -2)
            out[f, j] = Lj @ out[f, par[j]]
            changed[f, j] = True
        return out, changed

    def smooth_apply(self, W: np.ndarray, secs: np.ndarray, sigma_s: float = K.LIMIT_SMOOTH_S,
                     passes: int = K.LIMIT_PASSES) -> np.ndarray:
        """The limits enforced smoothly in time.

        The per-frame clamp (:meth:`apply`, children re-aiming at ``W``'s joints) starts and
        stops abruptly, which pops. Its correction of each joint's local rotation is spread
        in time instead (:func:`spread_in_time`, a Gaussian of ``sigma_s``); the result is
        clamped again, and what that re-clamp still changes is spread the same way and
        added, ``passes`` times: the correction grows toward the clamp's while staying
        smooth. The last per-frame clamp makes the bounds hold exactly; it has little left
        to do.

        Parameters
        ----------
        W : (F,J,4,4) float
        secs : (F,) float
            Sample times, seconds.
        sigma_s : float
            Seconds.
        passes : int

        Returns
        -------
        (F,J,4,4) float
        """
        aim = W[:, :, 3, :3]
        st0 = self._state(W)
        out0, ch0 = self._apply(W, aim, st0)
        if W.shape[0] < 3 or sigma_s <= 0:
            return out0
        if not ch0.any():
            return out0  # nothing clamped: the correction below is exactly zero
        # Each pass re-clamps only the frames that D turns, and reads again only the joints
        # a turn or a clamp moved: the clamp works frame by frame and a joint's local
        # rotation depends on its own and its parent's matrices, so the rest keeps the
        # first clamp's values bit for bit.
        qW = st0[2]
        Ro0 = self._state(out0, st0, ch0, clamp=False)[1]
        Ro = Ro0
        out = out0
        conj = np.array([1.0, -1.0, -1.0, -1.0])
        D = np.zeros(W.shape[:2] + (3,))
        lim = np.flatnonzero(self.limited)
        for _ in range(max(int(passes), 0)):
            # the clamp's remaining correction: from the input's local rotations (W's turned
            # by D) to the clamped pose's
            d = np.zeros_like(D)
            d[:, lim] = quat_log(quat_mul(quat_mul(qW[:, lim], quat_exp(D[:, lim])) * conj,
                                          matrix_to_quat(Ro[:, lim])))
            if not np.any(np.abs(d) > 1e-12):
                break
            D = D + spread_in_time(d, secs, sigma_s)
            act = np.any((_norm(D) > 0) & self.limited[None], axis=1)
            sub = self if act.all() else self.take(act)
            sta = tuple(a[act] for a in st0)
            Wa, cha = sub._rotate(W[act], D[act], sta[:2])
            stw = sub._state(Wa, sta, cha)
            oa, cho = sub._apply(Wa, aim[act], stw)
            out = out0.copy()
            out[act] = oa
            Ro = Ro0.copy()
            Ro[act] = sub._state(oa, stw, cho, clamp=False)[1]
        return out


def spread_in_time(d: np.ndarray, secs: np.ndarray, sigma_s: float) -> np.ndarray:
    """Spread per-frame corrections over their neighbours: a Gaussian low-pass of
    ``sigma_s`` (truncated at 3 sigma, zero-padded); frames farther than 3 sigma from any
    correction stay exactly zero. (Taking each frame's largest neighbouring correction
    first, to keep peaks, made pops: the chosen neighbour jumps.)

    Parameters
    ----------
    d : (F,J,3) float
    secs : (F,) float
    sigma_s : float
        Seconds.

    Returns
    -------
    (F,J,3) float
    """
    F = d.shape[0]
    dt = float(np.median(np.diff(secs))) if F > 1 else 1.0
    sig = sigma_s / max(dt, 1e-9)
    if F < 3 or sig < 0.3:
        return d
    radius = int(3.0 * sig + 0.5)
    taps = np.arange(-radius, radius + 1)
    kern = np.exp(-0.5 * (taps / sig) ** 2)
    kern /= kern.sum()
    pad = np.zeros((radius,) + d.shape[1:])
    ext = np.concatenate([pad, d, pad])
    out = np.zeros_like(d)
    for k, wk in zip(taps, kern):
        out += wk * ext[radius + k:radius + k + F]
    return out


__all__ = ["Limits", "spread_in_time", "local_rotations", "find_hinges", "bends", "bone_axes", "twist_angle",
           "quat_log", "quat_exp", "quat_mul"]
