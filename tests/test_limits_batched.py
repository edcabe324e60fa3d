"""The joint limits' and the skin's batched forms give the very bits of the straightforward
ones they replaced (joint by joint, root to leaf; every skinned point frame-major):
usdlattice.solve.limits.Limits.apply / rotate_locals / smooth_apply and
usdlattice.solve.skin.SkinBody.penetration against reference copies of the loops, on poses
that the clamp changes in every way (range of motion, twist, reversed hinge, re-aim,
free and not animated joints, a mirrored and a non-uniformly scaled joint)."""
from __future__ import annotations

import numpy as np
import pytest

from usdlattice import constants as K
import usdlattice.solve.limits as LM
from usdlattice.solve.limits import (Limits, _cross, _norm, local_rotations, quat_exp, quat_log,
                                     spread_in_time,
                                     quat_mul, twist_angle, _unit)
from usdlattice.solve.body import segment_distance
from usdlattice.solve.pose import local_from_world, matrix_to_quat, polar, quat_to_matrix, swing
from usdlattice.solve.skin import _chunk

from test_plausibility import KNEE, NAMES, PARENTS, _world


# ------------------------------------------------------------- the reference loops
def _ref_apply(lim, W, aim=None):
    L, R = local_rotations(W, lim.skel_world, lim.parents)
    q = matrix_to_quat(R)
    F, J = W.shape[:2]
    hinge_of = {int(j): i for i, j in enumerate(lim.hinges)}
    out = W.copy()
    changed = np.zeros((F, J), bool)
    sign = np.array([1.0, -1.0, -1.0, -1.0])
    aim_child = lim._aim_child() if aim is not None else None
    for j in range(J):
        p = int(lim.parents[j])
        if aim is not None and p >= 0 and lim.limited[j] and aim_child[j] >= 0 \
                and changed[:, p].any():
            f = changed[:, p]
            c = aim_child[j]
            Wh = L[f, j] @ out[f, p]                     # hung from the moved parent
            pos = Wh[:, 3, :3]
            u = np.einsum("fj,fji->fi", L[f, c, 3, :3], Wh[:, :3, :3])
            S = swing(u, aim[f, c] - pos)
            Wh[:, :3, :3] = Wh[:, :3, :3] @ np.swapaxes(S, -1, -2)
            L[f, j] = Wh @ np.linalg.inv(out[f, p])
            R[f, j] = polar(np.swapaxes(L[f, j, :3, :3], -1, -2))
            q[f, j] = matrix_to_quat(R[f, j])
        if p >= 0 and changed[:, p].any() and not lim.limited[j]:
            f = changed[:, p]
            if not lim.chained[j]:
                continue  # a free joint keeps its place
            out[f, j] = L[f, j] @ out[f, p]
            changed[f, j] = True
            continue
        if not lim.limited[j]:
            continue
        qj = q[:, j]
        qn = qj.copy()
        bad = np.zeros(F, bool)
        b = lim.axes[j]
        rows = np.arange(F)
        for _ in range(max(int(LM.CLAMP_ROUNDS), 1)):
            # range of motion
            r = quat_log(quat_mul(lim.q_mean[j] * sign, qn[rows]))
            rc = np.clip(r, lim.lo[j], lim.hi[j])
            out_r = np.any(rc != r, axis=-1)
            if out_r.any():
                qn[rows[out_r]] = quat_mul(lim.q_mean[j][None], quat_exp(rc[out_r]))
                bad[rows[out_r]] = True
            # twist about the bone
            if not np.any(b):
                break
            d = quat_mul(lim.q_src[rows, j] * sign, qn[rows])
            tw = twist_angle(d, b[None])
            over = np.abs(tw) > lim.twist_limit
            if not over.any():
                break
            fix = np.clip(tw[over], -lim.twist_limit, lim.twist_limit) - tw[over]
            qt = quat_exp(b[None] * fix[:, None])
            qn[rows[over]] = quat_mul(qn[rows[over]], qt)   # twist about b in the joint frame
            bad[rows[over]] = True
            rows = rows[over]
        Rn = R[:, j].copy()
        if bad.any():
            Rn[bad] = quat_to_matrix(qn[bad])
        # hinge side
        if j in hinge_of:
            i = hinge_of[j]
            t = _unit(L[:, j, 3, :3])
            s = Rn @ b
            nref = np.where((lim.src_bend[:, i] > np.radians(K.HINGE_BEND_DEG))[:, None],
                            lim.src_normal[:, i], lim.hinge_axis[i][None])
            m = _unit(np.cross(nref, t))
            sm = np.sum(s * m, axis=-1)
            eps = np.sin(np.radians(K.HINGE_EPS_DEG))
            rev = sm < eps
            # only a real flip (the bend beyond the plane), not a straight limb
            bend = np.arccos(np.clip(np.sum(s * t, axis=-1), -1, 1))
            rev &= bend > np.radians(K.HINGE_EPS_DEG)
            if rev.any():
                s2 = _unit(s[rev] + (eps - sm[rev])[:, None] * m[rev])
                Rn[rev] = swing(s[rev], s2) @ Rn[rev]
                bad |= rev
                # the swing may have moved the twist a little: clamp it again
                qr = matrix_to_quat(Rn[rev])
                d = quat_mul(lim.q_src[rev, j] * sign, qr)
                tw = twist_angle(d, b[None])
                over = np.abs(tw) > lim.twist_limit
                if over.any():
                    fix = np.clip(tw[over], -lim.twist_limit, lim.twist_limit) - tw[over]
                    qr[over] = quat_mul(qr[over], quat_exp(b[None] * fix[:, None]))
                    Rn[np.flatnonzero(rev)[over]] = quat_to_matrix(qr[over])
        pc = changed[:, p] if p >= 0 else np.zeros(F, bool)
        f = bad | pc
        if not f.any():
            continue
        L3 = L[f, j, :3, :3] @ R[f, j] @ np.swapaxes(Rn[f], -1, -2)
        Lj = L[f, j].copy()
        Lj[:, :3, :3] = L3
        parentW = out[f, p] if p >= 0 else lim.skel_world[f]
        out[f, j] = Lj @ parentW
        changed[f, j] = True
    return out


def _ref_rotate_locals(lim, W, D, LR=None):
    L, R = local_rotations(W, lim.skel_world, lim.parents) if LR is None else LR
    F, J = W.shape[:2]
    out = W.copy()
    changed = np.zeros((F, J), bool)
    turn = np.linalg.norm(D, axis=-1) > 0
    for j in range(J):
        p = int(lim.parents[j])
        pc = changed[:, p] if p >= 0 else np.zeros(F, bool)
        if not lim.chained[j] or p < 0:
            continue
        tj = turn[:, j] & lim.limited[j]
        f = pc | tj
        if not f.any():
            continue
        Lj = L[f, j].copy()
        if tj.any():
            Rn = R[f, j] @ quat_to_matrix(quat_exp(D[f, j]))
            Lj[:, :3, :3] = Lj[:, :3, :3] @ R[f, j] @ np.swapaxes(Rn, -1, -2)
        out[f, j] = Lj @ out[f, p]
        changed[f, j] = True
    return out


def _ref_smooth_apply(lim, W, secs, sigma_s=K.LIMIT_SMOOTH_S, passes=K.LIMIT_PASSES):
    aim = W[:, :, 3, :3]
    out = _ref_apply(lim, W, aim=aim)
    if W.shape[0] < 3 or sigma_s <= 0:
        return out
    LR = local_rotations(W, lim.skel_world, lim.parents)
    qW = matrix_to_quat(LR[1])
    conj = np.array([1.0, -1.0, -1.0, -1.0])
    D = np.zeros(W.shape[:2] + (3,))
    for _ in range(max(int(passes), 0)):
        # the clamp's remaining correction: from the input's local rotations (W's turned
        # by D) to the clamped pose's
        _, Ro = local_rotations(out, lim.skel_world, lim.parents)
        d = quat_log(quat_mul(quat_mul(qW, quat_exp(D)) * conj, matrix_to_quat(Ro)))
        d[:, ~lim.limited] = 0.0
        if not np.any(np.abs(d) > 1e-12):
            break
        D = D + spread_in_time(d, secs, sigma_s)
        out = _ref_apply(lim, _ref_rotate_locals(lim, W, D, LR), aim=aim)
    return out


def _ref_penetration(body, world, centers, radii, margin):
    P = world[:, :, 3, :3]
    F, B, S = P.shape[0], len(body.bones), centers.shape[1]
    depth = np.zeros((F, B, S))
    par = np.zeros((F, B, S))
    if B == 0 or S == 0:
        return depth, par
    fr = np.flatnonzero(body.near_frames(P, centers, radii, margin))
    step = _chunk(body.skin)
    for k in range(0, len(fr), step):
        f = fr[k:k + step]
        X = body.points(world[f])                                         # (n,V,3)
        d = np.linalg.norm(X[:, :, None, :] - centers[f][:, None, :, :], axis=-1)  # (n,V,S)
        dv = np.where(radii[f][:, None, :] > 0, radii[f][:, None, :] + margin - d, -np.inf)
        m = np.maximum(body._per_bone_max(dv), 0.0)
        depth[f] = m
        ii, bb, ss = np.nonzero(m > 0)
        if len(ii):       # the deepest point of each (frame, bone, sphere) in contact
            pad = body._padded()                                          # (B,n_max)
            vals = dv[ii[:, None], np.maximum(pad[bb], 0), ss[:, None]]
            vals = np.where(pad[bb] >= 0, vals, -np.inf)
            v = pad[bb, np.argmax(vals, axis=1)]
            A = P[f[ii], body.bones[bb, 0]]
            Bp = P[f[ii], body.bones[bb, 1]]
            _, s_par = segment_distance(X[ii, v], A, Bp)
            par[f[ii], bb, ss] = s_par
    return depth, par


def _skel_world(F):
    return np.repeat(np.eye(4)[None], F, 0)


def _perturbed(W, seed, deg=60.0, animated=None, scale_joint=None):
    """``W`` with every joint's local rotation turned at random (up to ``deg``), children
    hanging, and optionally one joint scaled non-uniformly."""
    rng = np.random.default_rng(seed)
    F, J = W.shape[:2]
    L = local_from_world(W, _skel_world(F), PARENTS)
    R = np.swapaxes(L[..., :3, :3], -1, -2)
    turn = quat_to_matrix(quat_exp(np.radians(deg) * rng.uniform(-1, 1, (F, J, 3)) / np.sqrt(3)))
    L = L.copy()
    L[..., :3, :3] = np.swapaxes(R @ turn, -1, -2)
    if scale_joint is not None:
        L[:, scale_joint, :3, :3] *= np.array([1.3, 0.8, 1.1])[:, None]
    out = np.empty_like(W)
    for j, p in enumerate(PARENTS):
        out[:, j] = L[:, j] @ (out[:, p] if p >= 0 else _skel_world(F))
    return out


def _limits(W_src, chained=None, animated=None):
    chained = PARENTS >= 0 if chained is None else chained
    return Limits(W_src, _skel_world(W_src.shape[0]), PARENTS, chained, NAMES, animated=animated)


CASES = [dict(), dict(animated=np.array([1, 1, 1, 1, 0, 1, 1], bool)),
         dict(chained=np.array([0, 1, 1, 1, 1, 0, 1], bool)), dict(scale_joint=1)]


@pytest.mark.parametrize("case", range(len(CASES)))
@pytest.mark.parametrize("seed", [0, 1])
def test_apply_and_rotate_locals_bit_for_bit(case, seed):
    kw = dict(CASES[case])
    scale_joint = kw.pop("scale_joint", None)
    W_src = _world(KNEE)
    lim = _limits(W_src, **kw)
    W = _perturbed(W_src, seed, scale_joint=scale_joint)
    got, want = lim.apply(W), _ref_apply(lim, W)
    assert not np.array_equal(want, W)           # the clamp has work to do
    assert np.array_equal(got, want)
    aim = W[:, :, 3, :3]
    assert np.array_equal(lim.apply(W, aim=aim), _ref_apply(lim, W, aim=aim))
    D = np.radians(20.0) * np.random.default_rng(seed + 7).uniform(-1, 1, W.shape[:2] + (3,))
    D[::3] = 0.0                                  # frames with no turn at all
    D[:, 2] = 0.0                                 # a joint with none
    assert np.array_equal(lim.rotate_locals(W, D), _ref_rotate_locals(lim, W, D))


@pytest.mark.parametrize("case", range(len(CASES)))
def test_smooth_apply_bit_for_bit(case):
    kw = dict(CASES[case])
    scale_joint = kw.pop("scale_joint", None)
    W_src = _world(KNEE)
    lim = _limits(W_src, **kw)
    W = W_src.copy()
    # a stretch of frames bent the wrong way and twisted, the rest untouched
    W[20:35] = _perturbed(W_src, 3, deg=90.0, scale_joint=scale_joint)[20:35]
    secs = np.arange(len(W)) / 30.0
    got, want = lim.smooth_apply(W, secs), _ref_smooth_apply(lim, W, secs)
    assert not np.array_equal(want, W)
    assert np.array_equal(got, want)
    fr = np.arange(10, 50)                        # as the default method calls it
    assert np.array_equal(lim.take(fr).smooth_apply(W[fr], secs[fr]),
                          _ref_smooth_apply(lim.take(fr), W[fr], secs[fr]))
    # a pose the limits leave alone comes back bit for bit
    assert np.array_equal(lim.smooth_apply(W_src, secs), W_src)


def test_helpers_are_numpys_own_arithmetic():
    rng = np.random.default_rng(4)
    v = rng.normal(size=(300, 7, 3)) * rng.choice([1e-9, 1.0, 1e9], size=(300, 7, 3))
    assert np.array_equal(_norm(v), np.linalg.norm(v, axis=-1))
    assert np.array_equal(_norm(v, keepdims=True), np.linalg.norm(v, axis=-1, keepdims=True))
    w = rng.normal(size=(300, 7, 3))
    assert np.array_equal(_cross(v, w), np.cross(v, w))
    assert np.array_equal(_cross(v[0, 0], w), np.cross(v[0, 0], w))
    a, b = rng.normal(size=(300, 4)), rng.normal(size=(300, 4))
    ref = np.concatenate([a[:, :1] * b[:, :1] - np.sum(a[:, 1:] * b[:, 1:], -1, keepdims=True),
                          a[:, :1] * b[:, 1:] + b[:, :1] * a[:, 1:] + np.cross(a[:, 1:], b[:, 1:])], -1)
    assert np.array_equal(quat_mul(a, b), ref)
    assert np.array_equal(quat_mul(a[0], b), quat_mul(np.broadcast_to(a[0], b.shape), b))
    W = _perturbed(_world(KNEE), 5, scale_joint=1)
    P = np.where(PARENTS[None, :, None, None] >= 0, W[:, np.maximum(PARENTS, 0)],
                 _skel_world(len(W))[:, None])
    assert np.array_equal(local_from_world(W, _skel_world(len(W)), PARENTS), W @ np.linalg.inv(P))


def _skin_body(W):
    """A skin of 600 points around the leg's bones, up to three influences each."""
    from usdlattice.solve.body import rigid_bones
    from usdlattice.solve.skin import fit_skin
    from usdlattice.types import Skin

    rng = np.random.default_rng(8)
    P0 = W[0, :, 3, :3]
    bones = np.array([[p, c] for c, p in enumerate(PARENTS) if p >= 0])
    b = rng.integers(0, len(bones), 600)
    t = rng.uniform(0, 1, 600)[:, None]
    pts = P0[bones[b, 0]] + t * (P0[bones[b, 1]] - P0[bones[b, 0]]) + rng.normal(0, 0.06, (600, 3))
    joints = np.stack([bones[b, 0], bones[b, 1], rng.integers(0, len(PARENTS), 600)], 1)
    w = rng.uniform(0.1, 1, (600, 3))
    w[rng.uniform(size=600) < 0.3, 2] = 0.0
    w /= w.sum(1, keepdims=True)
    inv_bind = np.linalg.inv(W[0])
    sk = Skin(points=pts, joints=joints, weights=w, inv_bind=inv_bind, meshes=["/a", "/b"],
              counts=np.array([300, 300]), methods=["classicLinear"] * 2)
    return fit_skin(sk, W, bones)


@pytest.mark.parametrize("chunk_bytes", [None, 200000])
def test_skin_penetration_bit_for_bit(chunk_bytes, monkeypatch):
    if chunk_bytes:                               # several chunks of frames
        monkeypatch.setattr(K, "SKIN_CHUNK_BYTES", chunk_bytes)
    W = _world(KNEE)
    body = _skin_body(W)
    F = len(W)
    rng = np.random.default_rng(9)
    # three spheres on the leg's path, one absent on some frames (radius 0)
    centers = W[:, [2, 3, 5], 3, :3] + rng.normal(0, 0.05, (F, 3, 3))
    radii = np.tile([0.12, 0.2, 0.08], (F, 1))
    radii[::4, 1] = 0.0
    for margin in (0.0, 0.01):
        got = body.penetration(W, centers, radii, margin)
        want = _ref_penetration(body, W, centers, radii, margin)
        assert want[0].max() > 0                  # in contact somewhere
        assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
    n = body.points_skinned
    body.penetration(W, centers, radii, 0.0)
    near = body.near_frames(W[:, :, 3, :3], centers, radii, 0.0).sum()
    assert body.points_skinned - n == near * body.skin.n_points  # counted as before
