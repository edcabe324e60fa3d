"""The pose offsets (usdlattice.solve.offsets), the pop low-pass (usdlattice.solve.depop)
and the leg IK's knee side (usdlattice.solve.ik), on the synthetic leg of
tests/test_plausibility.py whose answers are known."""
from __future__ import annotations

import numpy as np

from usdlattice.solve.offsets import apply_offsets, local_offsets
from usdlattice.solve.depop import _accel, settle, smooth_pops
from usdlattice.solve.ik import foot_ik

from test_plausibility import NAMES, PARENTS, _measure, _world

F = 40
SECS = np.arange(F) / 30.0
EYE = np.repeat(np.eye(4)[None], F, 0)


def _bend():
    """A knee swinging at about 1.5 Hz, as a walk does (tens of m/s^2 at the ankle)."""
    return 40 + 30 * np.sin(np.linspace(0, 4 * np.pi, F))


def _src():
    return _world(_bend())


def test_offsets_round_trip():
    W0 = _src()
    W1 = _world(60 + 10 * np.cos(np.linspace(0, 2, F)), twist_deg=20.0)
    W1[:, :, 3, :3] += np.array([0.0, 0.0, 0.3])          # the whole leg moved too
    rot, trans = local_offsets(W0, W1, PARENTS, EYE)
    assert np.abs(apply_offsets(W0, rot, trans, PARENTS, EYE) - W1).max() < 1e-9
    # no offset: the source bit for bit
    assert np.array_equal(apply_offsets(W0, 0 * rot, 0 * trans, PARENTS, EYE), W0)


def test_a_pop_is_low_passed_and_frames_away_from_it_are_kept():
    W0 = _src()
    # the result: the knee bent 25 degrees more on frames 20-24 only, a two-frame jump
    bend = _bend()
    bend[20:25] += 12.0
    W1 = _world(bend)
    body = np.ones(len(PARENTS), bool)
    a_src = _accel(W0[:, :, 3, :3], SECS).max()
    assert _accel(W1[:, :, 3, :3], SECS).max() > 3 * max(a_src, 1.0)   # it does pop
    out, frames = smooth_pops(W0, W1, SECS, PARENTS, EYE, body, ratio=1.4)
    assert _accel(out[:, :, 3, :3], SECS).max() <= 1.4 * max(a_src, 1.0) + 1e-9
    assert 0 < frames < F
    # far from the pop the result is untouched; the detour is spread, not dropped: the
    # knee's offset summed over the clip stays (a Gaussian keeps the sum)
    assert np.array_equal(out[:8], W1[:8]) and np.array_equal(out[-5:], W1[-5:])
    knee = NAMES.index("end")
    before = np.linalg.norm(W1[:, knee, 3, :3] - W0[:, knee, 3, :3], axis=-1).sum()
    after = np.linalg.norm(out[:, knee, 3, :3] - W0[:, knee, 3, :3], axis=-1).sum()
    assert 0.5 * before < after < 1.5 * before
    # no pop: returned as is
    same, n = smooth_pops(W0, W0, SECS, PARENTS, EYE, body)
    assert same is W0 and n == 0


def test_settle_takes_the_jitter_out_of_a_change_and_leaves_far_frames_alone():
    W0 = _src()
    # the result: the knee bent 10 degrees more on frames 12-27, with a 1.5 degree
    # shiver from one sample to the next on top (as the iterations and the leg IK leave)
    bend = _bend()
    extra = np.zeros(F)
    extra[12:28] = 10.0 + 1.5 * (-1.0) ** np.arange(16)
    W1 = _world(bend + extra)
    foot = NAMES.index("end")

    def change(W):           # the foot's displacement from the source (F,3)
        return W[:, foot, 3, :3] - W0[:, foot, 3, :3]

    def shiver(W):           # its largest second difference, mid change (m)
        return np.linalg.norm(np.diff(change(W)[14:26], 2, axis=0), axis=-1).max()

    out = settle(W0, W1, PARENTS, EYE, samples=1.0)
    assert shiver(W1) > 0.01                          # it does shiver (a cm per sample)
    assert shiver(out) < 0.2 * shiver(W1)
    # what the change carries stays: the foot's mean displacement over the change
    m1, m0 = np.linalg.norm(change(W1)[14:26].mean(0)), np.linalg.norm(change(out)[14:26].mean(0))
    assert abs(m0 - m1) < 0.05 * m1
    # frames the result left as they were stay so, bit for bit (next to the change
    # too), and an unchanged result is returned as it is
    assert np.array_equal(out[:12], W0[:12]) and np.array_equal(out[28:], W0[28:])
    assert not np.array_equal(out[12:28], W1[12:28])
    assert settle(W0, W0, PARENTS, EYE) is W0


def test_leg_ik_keeps_the_knee_on_its_side_when_the_goal_crosses_the_leg():
    W0 = _src()
    # the result before the IK: the knee bent 35 degrees on the right side
    W = _world(np.full(F, 35.0))
    hip, knee, ankle = (NAMES.index(n) for n in ("hip", "mid", "end"))
    # goal: the ankle moved forward past the line through hip and knee
    off = np.zeros((F, 1, 3))
    off[:, 0, 2] = 0.35
    beta = np.ones((F, 1))
    out = foot_ik(W, W0, PARENTS, [(hip, knee, ankle)], beta, off)
    goal = W0[:, ankle, 3, :3] + off[:, 0]
    reach = np.linalg.norm(goal - out[:, hip, 3, :3], axis=-1) < 0.9 - 1e-3
    assert reach.any()
    err = np.linalg.norm(out[:, ankle, 3, :3] - goal, axis=-1)
    assert err[reach].max() < 1e-6
    m = _measure(W0, out)
    assert m["hinge_reversal_frames"] == 0, m["hinge_reversals"]
    assert m["twist_change_deg"]["max"] < 30.0
