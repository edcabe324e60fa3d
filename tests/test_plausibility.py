"""Plausibility measures (usdlattice.qa.plausibility) and the joint limits behind them
(usdlattice.solve.limits), on small synthetic legs whose answers are known."""
from __future__ import annotations

import numpy as np
import pytest

from usdlattice import constants as K
from usdlattice.qa.plausibility import hips_joint, plausibility
from usdlattice.solve.limits import Limits, quat_mul
from usdlattice.solve.pose import quat_to_matrix

#: pelvis (root, free) -> hip -> knee ("mid", a hinge by its motion, not by its name) ->
#: ankle ("end") -> toe; and pelvis -> spine, pelvis -> other hip
PARENTS = np.array([-1, 0, 1, 2, 3, 0, 0])
NAMES = ["pelvis", "hip", "mid", "end", "toe", "spine", "hip_r"]
#: local translations (parent frame), meters; the leg hangs down -y
OFFS = np.array([[0, 1.0, 0], [0.1, 0, 0], [0, -0.45, 0], [0, -0.45, 0], [0, -0.05, 0.15],
                 [0, 0.3, 0], [-0.1, 0, 0]])


def _qaxis(axis, ang):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    ang = np.asarray(ang, float)
    return np.concatenate([np.cos(ang / 2)[..., None], np.sin(ang / 2)[..., None] * axis], -1)


def _world(knee_deg, twist_deg=0.0, thigh_deg=None):
    """World matrices (F,J,4,4) of the leg: the knee (joint 'mid', bending about x) at
    ``knee_deg`` per frame and twisted about its own bone (to the foot) by ``twist_deg``."""
    knee = np.radians(np.asarray(knee_deg, float))
    F = len(knee)
    q = np.zeros((F, len(PARENTS), 4))
    q[..., 0] = 1.0
    q[:, 1] = _qaxis([1, 0, 0], np.radians(thigh_deg) if thigh_deg is not None
                     else -0.5 * knee)             # the thigh swings forward
    shin_bone = OFFS[3] / np.linalg.norm(OFFS[3])  # the knee joint's own bone
    q[:, 2] = quat_mul(_qaxis([1, 0, 0], knee),    # the knee bends back...
                       _qaxis(shin_bone, np.radians(np.broadcast_to(twist_deg, (F,)))))
    W = np.zeros((F, len(PARENTS), 4, 4))
    for j, p in enumerate(PARENTS):
        L = np.zeros((F, 4, 4))
        L[:, :3, :3] = np.swapaxes(quat_to_matrix(q[:, j]), -1, -2)
        L[:, 3, :3] = OFFS[j]
        L[:, 3, 3] = 1
        if j == 0:
            L[:, 3, 2] = np.linspace(0, 1, F)   # walking forward, 1 m over the clip
            W[:, j] = L
        else:
            W[:, j] = L @ W[:, p]
    return W


def _measure(W_src, W_res, secs=None, **kw):
    F = W_src.shape[0]
    secs = np.arange(F) / 30.0 if secs is None else secs
    chained = PARENTS >= 0
    in_body = np.ones(len(PARENTS), bool)
    return plausibility(W_src, W_res, np.repeat(np.eye(4)[None], F, 0), PARENTS, chained,
                        in_body, secs, 1, 0.0, NAMES, **kw)


KNEE = 20 + 50 * (0.5 - 0.5 * np.cos(np.linspace(0, 4 * np.pi, 60)))  # 20-70 degrees


def test_knee_found_as_hinge_and_unchanged_result_is_clean():
    W = _world(KNEE)
    m = _measure(W, W)
    assert m["hinges"] == ["mid"]
    assert m["hinge_reversal_frames"] == 0
    assert m["twist_change_deg"]["max"] < 1e-6 and m["rom_excess_deg"]["max"] < 1e-6
    assert m["peak_acceleration_ratio"] == pytest.approx(1.0)
    assert m["peak_speed_ratio"] == pytest.approx(1.0)
    assert m["hips_drop_m"] == 0.0


def test_reversed_knee_counted_only_where_both_bends_exceed_the_threshold():
    src = _world(KNEE)
    bent = -KNEE.copy()
    bent[:30] = KNEE[:30]                       # reversed on the second half only
    bent[50:] = -np.minimum(KNEE[50:], 10.0)    # ...but these bend under 15 degrees
    m = _measure(src, _world(bent))
    expect = int(np.sum((np.arange(60) >= 30) & (np.arange(60) < 50)))
    assert m["hinge_reversal_frames"] == expect
    assert m["hinge_reversals"] == {"mid": expect}
    assert m["frames"]["hinge"] == list(range(30, 50))


def test_twist_about_the_bone_and_range_of_motion_excess():
    src = _world(KNEE)
    res = _world(KNEE, twist_deg=np.linspace(0, 60, 60))
    m = _measure(src, res)
    assert m["twist_change_deg"]["max"] == pytest.approx(60.0, abs=0.1)
    assert m["twist_change_deg"]["by_joint"]["mid"] == pytest.approx(60.0, abs=0.1)
    # the source never twists the knee: 60 degrees is about 30 beyond the 30-degree margin
    # (the box is on rotation vectors, where the twist and the bend do not add exactly)
    assert m["rom_excess_deg"]["max"] == pytest.approx(30.0, abs=1.5)
    assert _measure(src, res, rom_margin_deg=50.0)["rom_excess_deg"]["max"] == \
        pytest.approx(10.0, abs=1.5)


def test_pop_and_haste_ratios_and_hips_drop():
    src = _world(KNEE)
    res = src.copy()
    res[40, 4, 3, 0] += 0.12          # the foot jumps 12 cm for one frame
    m = _measure(src, res)
    assert m["peak_acceleration_ratio"] > 10
    assert m["peak_speed_ratio"] > 2
    assert 40 in m["frames"]["pop"]
    drop = np.zeros(60)
    drop[20:40] = 0.25
    m = _measure(src, _drop(src, drop))
    assert m["hips"] == "pelvis"
    assert m["hips_drop_m"] == pytest.approx(0.25)


def _drop(W, d):
    out = W.copy()
    out[:, :, 3, 1] -= d[:, None]
    return out


def test_hips_joint_is_the_pelvis():
    assert hips_joint(PARENTS, np.ones(len(PARENTS), bool)) == 0


def test_limits_straighten_a_reversed_knee_and_keep_a_good_pose():
    src = _world(KNEE)
    lim = Limits(src, np.repeat(np.eye(4)[None], 60, 0), PARENTS, PARENTS >= 0, NAMES)
    assert np.array_equal(lim.apply(src), src)          # obeys already: bit for bit
    res = _world(-KNEE)
    fixed = lim.apply(res)
    m = _measure(src, fixed)
    assert m["hinge_reversal_frames"] == 0
    assert m["twist_change_deg"]["max"] <= K.TWIST_LIMIT_DEG + 1e-6
    # bone lengths kept
    for j, p in enumerate(PARENTS):
        if p >= 0:
            L0 = np.linalg.norm(src[:, j, 3, :3] - src[:, p, 3, :3], axis=-1)
            L1 = np.linalg.norm(fixed[:, j, 3, :3] - fixed[:, p, 3, :3], axis=-1)
            assert np.abs(L1 - L0).max() < 1e-9
    twisted = lim.apply(_world(KNEE, twist_deg=80.0))
    assert _measure(src, twisted)["twist_change_deg"]["max"] == pytest.approx(
        K.TWIST_LIMIT_DEG - K.LIMIT_SLACK_DEG, abs=0.1)


def test_refit_refuses_a_reversed_knee_and_leaves_the_target_short():
    """Targets that would bend the knee the other way: the plain refit follows them; with
    the clip's limits it straightens the knee instead and the ankle stays short."""
    from usdlattice.solve.pose import refit

    src = _world(KNEE)
    F = src.shape[0]
    eye = np.repeat(np.eye(4)[None], F, 0)
    Q = _world(-KNEE)[:, :, 3, :3]
    chained = PARENTS >= 0
    free = refit(src, Q, PARENTS, chained)
    assert _measure(src, free)["hinge_reversal_frames"] > 40      # it did reverse
    lim = Limits(src, eye, PARENTS, chained, NAMES)
    kept = refit(src, Q, PARENTS, chained, limits=lim)
    m = _measure(src, kept)
    assert m["hinge_reversal_frames"] == 0
    short = np.linalg.norm(kept[:, 3, 3, :3] - Q[:, 3], axis=-1)
    reached = np.linalg.norm(free[:, 3, 3, :3] - Q[:, 3], axis=-1)
    assert reached.max() < 1e-9 and short.max() > 0.1   # left short, and by how much is known


def test_limits_clamp_keeps_both_the_range_and_the_twist(monkeypatch):
    """The clamp's twist fix can take a rotation out of its range of motion again; the
    two alternate (``limits.CLAMP_ROUNDS``) so that both hold after one ``apply``: the hip
    of the synthetic leg turned at random by 60-150 degrees ends within its range and
    its twist limit, where with a single round some frames stay over 1 degree out."""
    import usdlattice.solve.limits as LM
    from usdlattice.solve.ik import rotate_subtree, subtree

    src = _world(KNEE)
    F = src.shape[0]
    lim = Limits(src, np.repeat(np.eye(4)[None], F, 0), PARENTS, PARENTS >= 0, NAMES)
    rng = np.random.default_rng(3)
    ax = rng.normal(size=(F, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    ang = np.radians(rng.uniform(60, 150, F))
    R = quat_to_matrix(np.concatenate([np.cos(ang / 2)[:, None], np.sin(ang / 2)[:, None] * ax], 1))
    res = src.copy()
    rotate_subtree(res, subtree(PARENTS, 1), R, res[:, 1, 3, :3].copy())

    def measured(W):
        m = _measure(src, W)
        return m["rom_excess_deg"]["max"], m["twist_change_deg"]["max"]

    for aim in (None, res[:, :, 3, :3]):
        rom, twist = measured(lim.apply(res, aim))
        assert rom < 1e-3
        assert twist <= K.TWIST_LIMIT_DEG
    monkeypatch.setattr(LM, "CLAMP_ROUNDS", 1)
    rom, twist = measured(lim.apply(res))
    assert rom > 1.0 and twist <= K.TWIST_LIMIT_DEG


def test_heading_change_is_how_sharply_the_path_turns():
    """A walk 1.5 m along +z at 1.5 m/s (90 frames at 90 fps) stepped 0.4 m aside along x
    by a smoothstep: the heading turns by the angle whose tangent is the sideways speed
    over the walking speed, so a step aside twice as fast turns more; an unchanged walk
    turns by nothing, and a character standing in place has no heading (None)."""
    from usdlattice.qa.plausibility import heading_change

    F = 90
    secs = np.arange(F) / 90.0
    P = np.zeros((F, len(PARENTS), 3))
    P[:, :, 1] = 1.0
    P[:, :, 2] = 1.5 * secs[:, None]
    in_body = np.ones(len(PARENTS), bool)

    def aside(T):
        t = np.clip((secs - 0.5 + T / 2) / T, 0, 1)
        R = P.copy()
        R[:, :, 0] += (0.4 * t * t * (3 - 2 * t))[:, None]
        return R

    ang, f = heading_change(P, P, PARENTS, in_body, 1, secs)
    assert ang == pytest.approx(0.0, abs=1e-9)
    slow, f_slow = heading_change(P, aside(0.6), PARENTS, in_body, 1, secs)
    fast, _ = heading_change(P, aside(0.3), PARENTS, in_body, 1, secs)
    # the smoothstep's largest slope is 1.5 n / T; the +-0.1 s average takes a little off
    assert np.degrees(np.arctan(1.5 * 0.4 / 0.6 / 1.5)) * 0.9 < slow <= \
        np.degrees(np.arctan(1.5 * 0.4 / 0.6 / 1.5)) + 1e-6
    assert fast > slow + 10.0
    assert abs(secs[f_slow] - 0.5) < 0.05          # in the middle of the step aside
    still = np.repeat(P[:1], F, axis=0)
    assert heading_change(still, still + 0.01, PARENTS, in_body, 1, secs) == (None, None)
    m = _measure(_world(KNEE), _world(KNEE))
    assert set(m["heading_change_deg"]) == {"max", "frame"}
