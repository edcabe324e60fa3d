"""The last stage of the default method (usdlattice.solve.guard): a broken pose is never
the output. On the synthetic leg of tests/test_plausibility.py, whose answers are known:
a reversed knee, a wrung knee and a pop are each taken back toward the source, by as
little as removes them, faded in and out, and frames away from them are kept bit for bit.
Also the leg IK's thigh turn (usdlattice.solve.ik.HINGE_IK)."""
from __future__ import annotations

import numpy as np

from usdlattice import constants as K
from usdlattice.solve import ik as IK
from usdlattice.solve.guard import _fade, guard
from usdlattice.solve.limits import Limits
from usdlattice.solve.timing import frame_kinematics

from test_plausibility import NAMES, PARENTS, _measure, _world

F = 180
SECS = np.arange(F) / 30.0
EYE = np.repeat(np.eye(4)[None], F, 0)
BODY = np.ones(len(PARENTS), bool)


def _knee():
    return 40 + 25 * np.sin(np.linspace(0, 8 * np.pi, F))   # 15-65 degrees, 0.75 Hz


def _limits(W):
    return Limits(W, EYE, PARENTS, PARENTS >= 0, NAMES)


def _run(W0, W1, **kw):
    v, a = frame_kinematics(W0[:, :, 3, :3], SECS)
    return guard(W0, W1, SECS, PARENTS, EYE, _limits(W0), BODY, speed=float(v.max()),
                 accel=float(a.max()), **kw)


def test_a_defect_free_result_is_returned_as_is():
    W0 = _world(_knee())
    W1 = _world(_knee() + 5.0)
    out, held = _run(W0, W1)
    assert out is W1 and not held.frames.any()


def test_a_reversed_knee_is_taken_back_and_far_frames_are_kept():
    W0 = _world(_knee())
    bend = _knee()
    bend[85:95] = -30.0                       # the knee bent the other way on 10 frames
    W1 = _world(bend)
    assert _measure(W0, W1)["hinge_reversal_frames"] == 10
    out, held = _run(W0, W1)
    m = _measure(W0, out)
    assert m["hinge_reversal_frames"] == 0
    assert held.hinge == 10 and held.left["joint"] == 0
    knee = NAMES.index("mid")
    # the knee's own offset was scaled (its bend is its own local rotation), and the
    # jump into the reversal (a pop too) was smoothed within the leg: the pelvis, spine
    # and other leg are untouched
    assert knee in held.joints
    assert not {NAMES.index(n) for n in ("pelvis", "spine", "hip_r")} & set(held.joints)
    # frames far from the defect keep the result exactly
    far = np.flatnonzero(~held.frames)
    assert far.size > 60 and np.array_equal(out[far], W1[far])
    # by as little as removes it: not the source where the result was already fine
    d_out = np.abs(out[:, knee + 1, 3, :3] - W0[:, knee + 1, 3, :3]).max()
    assert d_out > 1e-3


def test_a_wrung_knee_is_untwisted_to_the_limit():
    W0 = _world(_knee())
    tw = np.zeros(F)
    tw[75:105] = 80.0 * np.sin(np.linspace(0, np.pi, 30))   # up to 80 degrees about the shin
    W1 = _world(_knee(), twist_deg=tw)
    assert _measure(W0, W1)["twist_change_deg"]["max"] > 70
    out, held = _run(W0, W1)
    m = _measure(W0, out)
    assert m["twist_change_deg"]["max"] <= K.TWIST_LIMIT_DEG + 1e-6
    assert held.twist > 0
    # the fade adds no pop of its own
    assert m["peak_acceleration_ratio"] <= K.GUARD_POP_RATIO


def test_a_pop_is_smoothed_away():
    W0 = _world(_knee())
    bend = _knee()
    bend[90:] += 20.0                          # a jump of the knee between two frames
    W1 = _world(bend)
    assert _measure(W0, W1)["peak_acceleration_ratio"] > 3.0
    out, held = _run(W0, W1)
    m = _measure(W0, out)
    assert m["peak_acceleration_ratio"] <= K.GUARD_POP_RATIO + 1e-9
    assert held.pop > 0 and held.left["pop"] == 0
    # the deformation is spread, not dropped: most of the step is still there at the end
    toe = NAMES.index("toe")
    late = np.linalg.norm(out[-1, toe, 3, :3] - W0[-1, toe, 3, :3])
    assert late > 0.5 * np.linalg.norm(W1[-1, toe, 3, :3] - W0[-1, toe, 3, :3])


def test_the_fade_covers_its_input_and_grows_with_its_width():
    r = np.zeros(F)
    r[89:92] = 0.8
    narrow, wide = _fade(r, SECS, 0.1), _fade(r, SECS, 0.4)
    assert np.all(narrow >= r - 1e-12) and np.all(wide >= r - 1e-12)
    assert (wide > 0).sum() > (narrow > 0).sum()
    # smooth: the fade's largest one-frame step is well below the input's jump
    assert np.abs(np.diff(wide)).max() < 0.25 * 0.8


def test_leg_ik_bends_the_knee_about_its_source_normal():
    """The goal moved sideways: the shortest swing of the thigh leaves the knee bending
    about a normal turned away from its source's (read in the thigh's frame); the thigh's
    turn about the hinge keeps it."""
    W0 = _world(_knee())
    hip, knee, ankle = (NAMES.index(n) for n in ("hip", "mid", "end"))
    off = np.zeros((F, 1, 3))
    off[:, 0, 0] = 0.25                        # 25 cm sideways
    beta = np.ones((F, 1))

    def normal_error(W):
        n0 = IK._knee_axis(W0, hip, knee, ankle)
        n1 = IK._knee_axis(W, hip, knee, ankle)
        return np.degrees(np.arccos(np.clip(np.sum(n0 * n1, axis=-1), -1, 1))).max()

    old = IK.HINGE_IK
    try:
        IK.HINGE_IK = False
        swing_only = IK.foot_ik(W0, W0, PARENTS, [(hip, knee, ankle)], beta, off)
        IK.HINGE_IK = True
        turned = IK.foot_ik(W0, W0, PARENTS, [(hip, knee, ankle)], beta, off)
    finally:
        IK.HINGE_IK = old
    goal = W0[:, ankle, 3, :3] + off[:, 0]
    reach = np.linalg.norm(goal - turned[:, hip, 3, :3], axis=-1) < 0.9 - 1e-3
    assert reach.sum() > F // 2
    assert np.linalg.norm(turned[:, ankle, 3, :3] - goal, axis=-1)[reach].max() < 1e-6
    assert normal_error(swing_only) > 10.0
    assert normal_error(turned) < 1.0


def test_a_joint_faster_than_the_performer_is_taken_back(monkeypatch):
    """The whole leg carried sideways by a smooth ramp: no one-frame acceleration over
    1.5x the source's largest, but every joint 2.5x faster than the source's fastest. The
    guard (``SPEED_GUARD``) slows it to within 1.5x, leaving the first frames as they
    were; without it the result is returned as it is."""
    from usdlattice.solve import guard as G
    from usdlattice.solve.timing import peak_kinematics
    W0 = _world(_knee())
    v, a = peak_kinematics(W0[:, :, 3, :3], SECS)
    T = 8 * v / a                      # long enough that 6A/T^2 stays under 1.5 a
    u = np.clip((SECS - 3.0 + T / 2) / T, 0, 1)
    W1 = W0.copy()
    W1[:, :, 3, 0] += (1.5 * v * T * u * u * (3 - 2 * u))[:, None]
    v1, a1 = peak_kinematics(W1[:, :, 3, :3], SECS)
    assert v1 / v > 2.0 and a1 / a < 1.5
    out, held = _run(W0, W1)
    vo, ao = peak_kinematics(out[:, :, 3, :3], SECS)
    assert vo / v <= 1.5 + 1e-6 and ao / a <= 1.5 and held.pop > 0
    assert np.array_equal(out[:10], W1[:10])
    monkeypatch.setattr(G, "SPEED_GUARD", False)
    out, held = _run(W0, W1)
    assert out is W1 and not held.frames.any()


def test_knee_axis_turns_smoothly_where_the_source_leg_straightens(monkeypatch):
    """A source leg straightening (bend 30 -> 0 -> 30 degrees) about one axis, then bending
    again about another 60 degrees from it: the axis the leg IK bends the knee about turns
    by at most a few degrees a frame. Switched at ``POLE_BEND_DEG`` from the frame's own
    normal to the clip's mean it turned by tens of degrees in one frame: the planted knee
    of the CMU walk jumped there (38x the source's largest acceleration)."""
    n = 180
    bend = np.radians(np.abs(np.linspace(-30.0, 30.0, n)))
    turn = np.where(np.arange(n) < n // 2, 0.0, np.radians(60.0))
    axis = np.stack([np.cos(turn), np.zeros(n), np.sin(turn)], axis=-1)   # (n,3)
    W = np.repeat(np.eye(4)[None, None], n, 0).repeat(3, 1)
    W[:, 1, 3, :3] = [0, -0.45, 0]
    shin = np.array([0, -0.45, 0])
    # Rodrigues: the shin turned about each frame's axis by its bend
    c, s_ = np.cos(bend)[:, None], np.sin(bend)[:, None]
    rot = shin * c + np.cross(axis, shin) * s_ + axis * (axis @ shin)[:, None] * (1 - c)
    W[:, 2, 3, :3] = W[:, 1, 3, :3] + rot

    def worst_step(W):
        ax = IK._knee_axis(W, 0, 1, 2)
        return np.degrees(np.arccos(np.clip(np.sum(ax[1:] * ax[:-1], axis=-1), -1, 1))).max()

    assert worst_step(W) < 5.0
    monkeypatch.setattr(IK, "KNEE_AXIS_BLEND", (1.0, 1.0))
    assert worst_step(W) > 20.0


def _sliding(W0, cm, lo=60, hi=100):
    """``W0`` with the whole body carried sideways (x) by ``cm`` over frames lo..hi (and
    held there after): a planted foot on those frames slides by that much."""
    W1 = W0.copy()
    u = np.clip((np.arange(F) - lo) / (hi - lo), 0.0, 1.0)
    W1[:, :, 3, 0] += 0.01 * cm * (u * u * (3 - 2 * u))[:, None]
    return W1


def _keep(W0, W1, plant):
    from usdlattice.solve.guard import keep_plants
    v, a = frame_kinematics(W0[:, :, 3, :3], SECS)
    return keep_plants(W0, W1, SECS, PARENTS, EYE, plant, slide=0.01, broken=0.03,
                       speed=float(v.max()), accel=float(a.max()))


def test_a_foot_sliding_within_its_plant_is_taken_back_to_the_slide_allowed():
    from usdlattice.solve.measure import plant_slide
    W0 = _world(_knee())
    plant = np.zeros((F, len(PARENTS)), bool)
    plant[60:101, NAMES.index("end")] = True
    W1 = _sliding(W0, 12.0)
    before = plant_slide(W1[:, :, 3, :3] - W0[:, :, 3, :3], plant).max()
    assert before > 0.11
    out, frames = _keep(W0, W1, plant)
    after = plant_slide(out[:, :, 3, :3] - W0[:, :, 3, :3], plant).max()
    assert after <= 0.01 + 1e-3, after
    # by as little as that needs: the plant keeps part of the move, and frames far
    # before the plant keep the result bit for bit
    assert after > 0.005
    far = np.flatnonzero(~frames)
    assert far.size > 20 and np.array_equal(out[far], W1[far])
    # the fade adds no pop
    assert _measure(W0, out)["peak_acceleration_ratio"] <= K.GUARD_POP_RATIO


def test_a_slide_below_the_broken_one_is_kept_and_a_plant_moved_whole_is_no_slide():
    W0 = _world(_knee())
    plant = np.zeros((F, len(PARENTS)), bool)
    plant[60:101, NAMES.index("end")] = True
    W1 = _sliding(W0, 2.0)
    out, frames = _keep(W0, W1, plant)
    assert out is W1 and not frames.any()
    W2 = _sliding(W0, 20.0, lo=20, hi=50)      # moved before the plant, whole across it
    out, frames = _keep(W0, W2, plant)
    assert out is W2 and not frames.any()


def test_the_guard_takes_back_the_hips_above_a_planted_leg_it_takes_back():
    from usdlattice.solve.guard import _carry_cut_up
    cut = np.ones((F, len(PARENTS)))
    cut[70:80, NAMES.index("mid")] = 0.25     # the knee scaled back on 10 frames
    plants = np.zeros((F, 1), bool)
    plants[75:120, 0] = True
    chains = [(NAMES.index("hip"), NAMES.index("mid"), NAMES.index("end"))]
    _carry_cut_up(cut, PARENTS, chains, plants)
    pelvis = NAMES.index("pelvis")
    # planted frames: the pelvis goes back as far as the leg; swing frames are left
    assert np.all(cut[75:80, pelvis] == 0.25) and np.all(cut[70:75, pelvis] == 1.0)
    assert np.all(cut[:, NAMES.index("spine")] == 1.0)


def _lock(W0, W1, plant_frames):
    """The default method's plant lock (methods/default.py _lock_plants) on the leg, with a
    plant of its foot (ankle and toe) on ``plant_frames``."""
    from types import SimpleNamespace

    from usdlattice.methods.default import _lock_plants
    plant = np.zeros((F, len(PARENTS)), bool)
    plant[plant_frames, NAMES.index("end")] = True
    plant[plant_frames, NAMES.index("toe")] = True
    chains = [tuple(NAMES.index(n) for n in ("hip", "mid", "end"))]
    plants = plant[:, [NAMES.index("end")]]
    v, a = frame_kinematics(W0[:, :, 3, :3], SECS)
    out, n = _lock_plants(W1, SimpleNamespace(world=W0, parents=PARENTS), chains, plants,
                          plant, SECS, float(v.max()), float(a.max()), 0.01)
    return out, n, plant


def test_a_foot_still_sliding_is_held_in_place_by_its_leg():
    """A slide below the broken one (2 cm: keep_plants keeps it) is held by the leg IK
    after the guard: the ankle and toe stay put within the plant, the knee bends its own
    way, the correction fades in and out over the swing without a pop, and frames before
    it keep the result bit for bit. A slide within the bound is left as it is."""
    from usdlattice.solve.measure import plant_slide
    W0 = _world(_knee())
    W1 = _sliding(W0, 2.0)                 # the hips carried 2 cm sideways over the plant
    out, n, plant = _lock(W0, W1, np.arange(60, 101))
    before = plant_slide(W1[:, :, 3, :3] - W0[:, :, 3, :3], plant).max()
    after = plant_slide(out[:, :, 3, :3] - W0[:, :, 3, :3], plant).max()
    assert n == 1 and before > 0.019
    assert after < 1e-4, after
    m = _measure(W0, out)
    assert m["hinge_reversal_frames"] == 0
    assert m["peak_acceleration_ratio"] <= K.PEAK_ACCEL_RATIO_MAX, m["peak_acceleration_ratio"]
    changed = np.flatnonzero(np.any(out != W1, axis=(1, 2, 3)))
    assert changed.min() >= 40 and changed.max() <= 120, (changed.min(), changed.max())
    # only the leg turns: the body above it keeps the result's, the hip joint its place
    rest = [NAMES.index(n) for n in ("pelvis", "spine", "hip_r")]
    assert np.array_equal(out[:, rest], W1[:, rest])
    assert np.array_equal(out[:, 1, 3], W1[:, 1, 3])
    W2 = _sliding(W0, 0.8)
    out2, n2, _ = _lock(W0, W2, np.arange(60, 101))
    assert out2 is W2 and n2 == 0
