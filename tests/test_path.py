"""The sideways detour around obstacles at the trunk or the legs (usdlattice.solve.path) and the swing
foot carrying a moved plant (usdlattice.solve.ik.swing_offsets), on synthetic motions."""
from __future__ import annotations

import numpy as np
import pytest

from usdlattice.solve.ik import swing_offsets
from usdlattice.solve.path import trunk_detour, trunk_joints

#: pelvis, spine, chest, head; two legs (hip, knee, ankle); one arm (shoulder, hand)
PARENTS = np.array([-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 2, 10])
OFFS = np.array([[0, 1.0, 0], [0, 0.2, 0], [0, 0.25, 0], [0, 0.3, 0],
                 [0.1, 0, 0], [0, -0.45, 0], [0, -0.45, 0],
                 [-0.1, 0, 0], [0, -0.45, 0], [0, -0.45, 0],
                 [0.2, 0.1, 0], [0.05, -0.5, 0]])
F = 90
SECS = np.arange(F) / 30.0


def _walk(speed=1.2):
    """Joint positions (F,J,3): the rigid pose translated along +z (Y up)."""
    P = np.zeros((F, len(PARENTS), 3))
    for j, p in enumerate(PARENTS):
        P[:, j] = OFFS[j] + (P[:, p] if p >= 0 else 0.0)
    P[:, :, 2] += speed * SECS[:, None]
    return P


def _detour(P, center, r=0.2):
    C = np.repeat(np.asarray(center, float)[None, None], F, 0)
    R = np.full((F, 1), r)
    body = np.ones(len(PARENTS), bool)
    return trunk_detour(P, PARENTS, body, 1, C, R, 0.08, 0.01, SECS, 1.0, 3.0, 60.0), C, R


def test_trunk_is_pelvis_to_head():
    tr = trunk_joints(_walk(), PARENTS, np.ones(len(PARENTS), bool), 1)
    assert np.flatnonzero(tr).tolist() == [0, 1, 2, 3]


def test_ball_on_the_path_is_walked_around_at_the_hips_height():
    P = _walk()
    f = 45
    (shift, _), C, R = _detour(P, P[f, 2] + [0.03, 0, 0])   # on the chest, a bit to +x
    assert np.all(shift[:, 1] == 0)                         # in the ground plane only
    Ps = P + shift[:, None]
    upper = [0, 1, 2, 3, 10, 11]
    gap = np.linalg.norm(Ps[:, upper] - C, axis=-1) - R - 0.08
    assert gap.min() > -1e-6                                # the upper body clears
    # across the heading (z), toward the side the trunk is on (-x: the ball is at +x)
    assert np.abs(shift[:, 2]).max() < 1e-9 and shift[f, 0] < -0.1
    # faded in and out: zero far from the ball, no jump between frames
    assert np.all(shift[:5] == 0) and np.all(shift[-5:] == 0)
    assert np.abs(np.diff(shift[:, 0])).max() < 0.05


def test_ball_at_the_knees_on_the_path_is_walked_around(monkeypatch):
    """A ball at knee height on the path meets only the legs: the path bends round it and
    the whole body, legs too, clears it; with LEG_DETOUR off nothing bends (the planted
    leg would stay in the ball)."""
    from usdlattice.solve import path
    P = _walk()
    f = 45
    (shift, _), C, R = _detour(P, P[f, 5] + [0.02, 0, 0], r=0.15)   # at the +x knee
    assert np.all(shift[:, 1] == 0) and np.abs(shift[:, 2]).max() < 1e-9
    Ps = P + shift[:, None]
    gap = np.linalg.norm(Ps - C, axis=-1) - R - 0.08
    assert gap.min() > -1e-6                                # every joint clears
    assert shift[f, 0] < -0.2                               # away from the ball's side
    assert np.all(shift[:5] == 0) and np.all(shift[-5:] == 0)
    monkeypatch.setattr(path, "LEG_DETOUR", False)
    (shift, _), _, _ = _detour(P, P[f, 5] + [0.02, 0, 0], r=0.15)
    assert not np.any(shift)


def _heading_change(P, shift):
    """The detoured path's largest turn from the source's heading (degrees)."""
    v = np.gradient(P[:, 0], SECS, axis=0)
    w = v + np.gradient(shift, SECS, axis=0)
    return float(np.degrees(np.arctan2(np.abs(np.cross(v, w)[:, 1]),
                                       np.einsum("fi,fi->f", v, w))).max())


def test_a_detour_turns_no_faster_than_a_walk_does(monkeypatch):
    """A ball on the chest in a walk at 1.2 m/s: with DETOUR_HEADING_RAMP (off by default:
    README, Methods item 12) the detour's fades last long enough that the path turns by
    at most DETOUR_TURN_MAX_DEG off the heading. With the fades set by the performer's
    speed and acceleration alone (the default) the same detour goes sideways at over 30
    degrees."""
    from usdlattice import constants as K
    from usdlattice.solve import path
    P = _walk()
    c = P[45, 2] + [0.03, 0, 0]
    monkeypatch.setattr(path, "DETOUR_HEADING_RAMP", True)
    (shift, _), _, _ = _detour(P, c)
    assert np.abs(shift[:, 0]).max() > 0.25
    assert _heading_change(P, shift) <= K.DETOUR_TURN_MAX_DEG + 0.5
    monkeypatch.setattr(path, "DETOUR_HEADING_RAMP", False)
    (short, _), _, _ = _detour(P, c)
    assert np.abs(short[:, 0]).max() == pytest.approx(np.abs(shift[:, 0]).max())
    assert _heading_change(P, short) > 30.0


def test_the_body_turns_with_the_path(monkeypatch):
    """detour_turn: the angle from the source's heading to the detoured path's, about
    the up axis (counter-clockwise positive), zero without a shift."""
    from usdlattice.solve import path
    from usdlattice.solve.path import detour_turn, turn_matrices
    monkeypatch.setattr(path, "DETOUR_HEADING_RAMP", True)     # a turn within the cap
    P = _walk()
    (shift, _), _, _ = _detour(P, P[45, 2] + [0.03, 0, 0])
    body = np.ones(len(PARENTS), bool)
    ang = detour_turn(P, PARENTS, body, 1, shift, SECS)
    assert np.degrees(np.abs(ang).max()) > 10.0
    # the turn is the path's own: tan(angle) = sideways speed / walking speed (1.2 m/s)
    side = np.gradient(shift[:, 0], SECS)
    f = int(np.argmax(np.abs(ang)))
    assert np.tan(np.abs(ang[f])) == pytest.approx(np.abs(side).max() / 1.2, rel=0.15)
    # walking +z, moving toward -x first: the heading turns toward -x, then back
    R = turn_matrices(ang, 1)
    fwd = R @ np.array([0.0, 0.0, 1.0])
    first = int(np.argmax(np.abs(ang[:45])))
    assert fwd[first, 0] < -0.15 and ang[first] < 0
    assert np.allclose(np.linalg.norm(fwd, axis=-1), 1.0)
    assert not np.any(detour_turn(P, PARENTS, body, 1, np.zeros_like(shift), SECS))


def test_standing_character_and_far_obstacle_get_no_detour():
    P = _walk(speed=0.0)
    (shift, _), _, _ = _detour(P, P[45, 2])
    assert not np.any(shift)
    P = _walk()
    (shift, _), _, _ = _detour(P, P[45, 2] + [2.0, 0, 0])
    assert not np.any(shift)


def test_swing_foot_carries_the_offset_between_plants():
    plants = np.zeros((F, 1), bool)
    plants[10:30] = plants[50:70] = True
    off = np.zeros((F, 1, 3))
    off[50:70, 0] = [0.2, 0, 0]          # the second plant moved 20 cm
    carry = swing_offsets(off, plants, SECS)
    assert np.all(carry[plants[:, 0]] == 0)                # the plant holds its own
    sw = carry[30:50, 0, 0]
    assert np.all(np.diff(sw) >= -1e-12)                   # rises toward the next plant
    assert sw[0] < 0.01 and sw[-1] > 0.19
    assert 0.0 < carry[75, 0, 0] < 0.2 and carry[89, 0, 0] < 0.01   # and fades out after it
    assert not np.any(swing_offsets(np.zeros_like(off), plants, SECS))


def test_long_swing_carries_the_offset_next_to_the_moved_plant(monkeypatch):
    """A foot lifted for two seconds after a plant moved 20 cm: with a pace, it carries
    the offset back over LONG_SWING_RAMPS fades right after that plant and follows its
    source path for the rest of the gap; without one, it drifts across the whole gap.
    Before a moved plant the carry comes late, just before it; after a foot's last plant
    it fades out within one fade as well."""
    from usdlattice.solve import ik

    plants = np.zeros((F, 1), bool)
    plants[5:20] = plants[80:88] = True          # a 2 s gap (frames 20-80)
    off = np.zeros((F, 1, 3))
    off[5:20, 0] = [0.2, 0, 0]
    fade_s = 0.25
    span = ik.LONG_SWING_RAMPS * fade_s
    assert span < SECS[80] - SECS[19]
    slow = swing_offsets(off, plants, SECS)
    fast = swing_offsets(off, plants, SECS, fade=lambda d: fade_s)
    back = 19 + int(np.ceil(span * 30))          # the carry's end
    assert np.all(fast[back + 1:80, 0] == 0.0)
    assert np.all(np.diff(fast[20:back + 1, 0, 0]) <= 1e-12)   # falls monotonically
    assert slow[50, 0, 0] > 0.05                 # the old carry still drifts mid-gap
    # the moved plant later: the foot holds its source path until the carry starts
    off2 = np.zeros((F, 1, 3))
    off2[80:88, 0] = [0.2, 0, 0]
    late = swing_offsets(off2, plants, SECS, fade=lambda d: fade_s)
    start = 80 - int(np.ceil(span * 30))
    assert np.all(late[20:start, 0] == 0.0)
    assert late[79, 0, 0] > 0.19
    # and after the last plant it fades out within one fade too (LONG_SWING_EDGES), where
    # it took one swing (the median gap, 1 s here)
    plants4 = np.zeros((F, 1), bool)
    plants4[5:20] = plants4[50:58] = True
    off4 = np.zeros((F, 1, 3))
    off4[50:58, 0] = [0.2, 0, 0]
    end = 57 + int(np.ceil(span * 30))
    edge = swing_offsets(off4, plants4, SECS, fade=lambda d: fade_s)
    assert np.all(edge[end + 1:, 0] == 0.0) and edge[58, 0, 0] > 0.1
    assert swing_offsets(off4, plants4, SECS)[end + 1, 0, 0] > 0.1
    monkeypatch.setattr(ik, "LONG_SWING_EDGES", False)
    assert swing_offsets(off4, plants4, SECS, fade=lambda d: fade_s)[end + 1, 0, 0] > 0.1
    # a short gap is carried across all of it, as without a pace
    plants3 = np.zeros((F, 1), bool)
    plants3[10:30] = plants3[35:60] = True        # a gap shorter than one fade
    off3 = np.zeros((F, 1, 3))
    off3[35:60, 0] = [0.2, 0, 0]
    assert np.array_equal(swing_offsets(off3, plants3, SECS, fade=lambda d: fade_s),
                          swing_offsets(off3, plants3, SECS))


def test_two_balls_close_in_time_are_passed_on_one_side(monkeypatch):
    """Two balls on the chest's path 0.67 s apart, one a little to +x (alone: passed on
    -x), the other a little to -x (alone: passed on +x). Their fades overlap: each on its
    own side, the path jumped from one side to the other in one frame. Passed on one
    side (``DETOUR_ONE_SIDE``, the side needing the smaller detour), the shift keeps its
    sign, has no jump, and the upper body clears both. Without it, each ball is passed on
    its own side and the path crosses between them over a ramp at the pace, not in one
    frame (-24 to +22 cm between two frames before the crossing)."""
    from usdlattice.solve import path

    P = _walk()
    f1, f2 = 35, 55
    C = np.repeat(np.stack([P[f1, 2] + [0.03, 0, 0], P[f2, 2] + [-0.03, 0, 0]])[None], F, 0)
    R = np.full((F, 2), 0.2)
    body = np.ones(len(PARENTS), bool)

    def run():
        s, _ = trunk_detour(P, PARENTS, body, 1, C, R, 0.08, 0.01, SECS, 1.0, 3.0, 60.0)
        return s[:, 0]

    x = run()
    assert np.all(x >= -1e-12) or np.all(x <= 1e-12)
    assert np.abs(np.diff(x)).max() < 0.05
    upper = [0, 1, 2, 3, 10, 11]
    Ps = P.copy()
    Ps[..., 0] += x[:, None]
    gap = np.linalg.norm(Ps[:, upper, None] - C[:, None], axis=-1) - R[:, None] - 0.08
    assert gap.min() > -1e-6
    monkeypatch.setattr(path, "DETOUR_ONE_SIDE", False)
    x0 = run()
    assert x0.min() < -0.1 and x0.max() > 0.1            # each ball on its own side
    assert np.abs(np.diff(x0)).max() < 0.1               # crossing at the pace


def test_a_detour_stays_aside_between_two_balls_with_no_far_frame_between(monkeypatch):
    """``DETOUR_NEAR_GAPS``: two balls on the chest's path 2 s apart, both a little to +x
    (a performer whose fastest joint goes 10 m/s: fades of half a second): the path bends
    round the first, comes back and bends round the second. Where every
    frame between them is near the obstacles (``near``), it stays aside between them
    instead (at the detour of the contacts' inner edges); one far frame in the gap, or the rule off,
    brings the dip back. The upper body clears both either way."""
    from usdlattice.solve import path

    P = _walk()
    f1, f2 = 15, 75
    C = np.repeat(np.stack([P[f1, 2] + [0.03, 0, 0], P[f2, 2] + [0.03, 0, 0]])[None], F, 0)
    R = np.full((F, 2), 0.2)
    body = np.ones(len(PARENTS), bool)

    def run(near=None):
        s, _ = trunk_detour(P, PARENTS, body, 1, C, R, 0.08, 0.01, SECS, 1.0, 10.0, 60.0,
                            near=near)
        return s[:, 0]

    x = run()
    mid = slice(40, 50)
    assert x[f1] < -0.1 and x[f2] < -0.1 and np.abs(x[mid]).min() < 1e-9   # dips to 0
    near = np.ones(F, bool)
    xs = run(near)
    assert np.all(xs[f1:f2 + 1] < -0.3)                   # aside all the way between
    assert np.abs(np.diff(xs)).max() < 0.05
    upper = [0, 1, 2, 3, 10, 11]
    for sh in (x, xs):
        Ps = P.copy()
        Ps[..., 0] += sh[:, None]
        gap = np.linalg.norm(Ps[:, upper, None] - C[:, None], axis=-1) - R[:, None] - 0.08
        assert gap.min() > -1e-6
    near[(f1 + f2) // 2] = False
    assert np.abs(run(near)[mid]).min() < 1e-9
    monkeypatch.setattr(path, "DETOUR_NEAR_GAPS", False)
    assert np.abs(run(np.ones(F, bool))[mid]).min() < 1e-9


def test_a_small_detour_fades_over_a_shorter_time(monkeypatch):
    """A ball grazing the trunk's side needs a shift of a few cm: it fades in and out over
    a share of ``DETOUR_MIN_S`` in proportion to the shift (at least ``DETOUR_MIN_FRAC``
    of it), where with ``DETOUR_MIN_SCALES`` off it takes the whole half second each way;
    the body clears either way. A detour of ``DETOUR_MIN_SHIFT`` or more is the same."""
    from usdlattice import constants as K
    from usdlattice.solve import path
    P = _walk()
    f = 45
    graze = P[f, 2] + [-0.22, 0, 0]                         # beside the chest, no arm there
    (on, _), C, R = _detour(P, graze)
    monkeypatch.setattr(path, "DETOUR_MIN_SCALES", False)
    (off, _), _, _ = _detour(P, graze)
    assert 0.03 < np.abs(on[:, 0]).max() < 0.1              # a few cm
    for shift in (on, off):
        gap = np.linalg.norm(P[:, [0, 1, 2, 3]] + shift[:, None] - C, axis=-1) - R - 0.08
        assert gap.min() > -1e-6                            # the trunk clears
        assert np.abs(np.diff(shift[:, 0])).max() < 0.03
    n_on, n_off = int(np.count_nonzero(on[:, 0])), int(np.count_nonzero(off[:, 0]))
    # each fade (0.5 - 0.25) s = 7.5 frames shorter at 30 fps
    short = 2 * (1 - K.DETOUR_MIN_FRAC) * K.DETOUR_MIN_S * 30
    assert n_on <= n_off - 0.8 * short, (n_on, n_off)
    # a ball on the chest needs more than DETOUR_MIN_SHIFT: the same detour either way
    (big_off, _), _, _ = _detour(P, P[f, 2] + [0.03, 0, 0])
    monkeypatch.setattr(path, "DETOUR_MIN_SCALES", True)
    (big_on, _), _, _ = _detour(P, P[f, 2] + [0.03, 0, 0])
    assert np.abs(big_on).max() > K.DETOUR_MIN_SHIFT and np.array_equal(big_on, big_off)


def test_a_brisk_detour_starts_later_and_ends_sooner_at_the_bounds_pace():
    """The brisk detour (the default method's last try, ``BRISK_DETOUR``) clears the same
    ball with the same largest shift, over fewer frames (it moves fewer far frames), and
    adds no more than ``BRISK_SPEED_FRAC`` of the fastest joint's speed and
    ``BRISK_ACCEL_FRAC`` of the largest acceleration (here 3 m/s and 60 m/s^2)."""
    from usdlattice import constants as K
    from usdlattice.solve.timing import joint_kinematics
    P = _walk()
    f = 45
    C = np.repeat((P[f, 2] + [0.03, 0, 0])[None, None], F, 0)
    R = np.full((F, 1), 0.2)
    body = np.ones(len(PARENTS), bool)
    gentle, _ = trunk_detour(P, PARENTS, body, 1, C, R, 0.08, 0.01, SECS, 1.0, 3.0, 60.0)
    brisk, _ = trunk_detour(P, PARENTS, body, 1, C, R, 0.08, 0.01, SECS, 1.0, 3.0, 60.0,
                            brisk=True)
    upper = [0, 1, 2, 3, 10, 11]
    for shift in (gentle, brisk):
        gap = np.linalg.norm(P[:, upper] + shift[:, None] - C, axis=-1) - R - 0.08
        assert gap.min() > -1e-6
    assert np.abs(brisk).max() == pytest.approx(np.abs(gentle).max(), rel=1e-9)
    n_g, n_b = int(np.count_nonzero(gentle[:, 0])), int(np.count_nonzero(brisk[:, 0]))
    assert n_b < 0.8 * n_g, (n_b, n_g)
    v, a = joint_kinematics(brisk[:, None, :], SECS)
    assert v.max() <= K.BRISK_SPEED_FRAC * 3.0 * 1.02
    assert a.max() <= K.BRISK_ACCEL_FRAC * 60.0 * 1.1
    vg, _ = joint_kinematics(gentle[:, None, :], SECS)
    assert vg.max() < v.max()               # the default one is gentler


def test_a_detour_taken_back_is_said_as_taken_back(tmp_path, monkeypatch):
    """The note says what the result does. The walk sample under a 1.2 m ball bends its
    path by about 1.2 m and says so; where keeping the motion plausible takes the edit
    back (here the guard, made to return the source wherever it runs, and the detour run
    made the one kept), the note says the path was to bend, and how far the body moves
    aside in the result (none)."""
    import json
    from pathlib import Path

    import usdlattice.methods.default as default
    from usdlattice.cli import main

    src = (Path(__file__).resolve().parents[1] / "samples" / "walk_still_sphere.usda")
    stage = tmp_path / "ball.usda"
    stage.write_text(src.read_text().replace("double radius = 25", "double radius = 120"))

    def notes(out):
        rep = tmp_path / f"{out}.json"
        assert main(["apply", str(stage), "--out", str(tmp_path / out), "--report", str(rep),
                     "--quiet"]) == 0
        sk = json.loads(rep.read_text())["skeletons"][0]
        return sk["edits"]["kept"], [n for n in sk["notes"] if "path" in n]

    kept, said = notes("kept")
    assert kept.startswith("path_detour") and len(said) == 1
    assert said[0].startswith("the path bends around the obstacles on it by up to 1")
    real = default.guard

    def back(W_src, W, *a, **k):
        _, held = real(W_src, W, *a, **k)
        held.frames[:] = True
        return W_src.copy(), held
    monkeypatch.setattr(default, "guard", back)
    monkeypatch.setattr(default, "plausibility_faults", lambda m, res, *a, **k:
                        (0, 0.0) if any("path" in n for n in res.notes) else (9, 9.0))
    kept, said = notes("back")
    assert kept == "path_detour"
    assert any(n.startswith("the path was to bend around the obstacles on it by up to 1")
               and n.endswith("the body moves aside by at most 0.0 cm in the result")
               for n in said), said
