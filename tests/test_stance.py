"""The whole stance moved once (usdlattice.solve.stance) for a character standing in an
obstacle, on a small synthetic figure whose answers are known; and the fault count that
decides between a moved stance (or a detour) and the deformation as it stands."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from usdlattice import constants as K
from usdlattice.solve.body import capsule_penetration, sphere_gaps
from usdlattice.solve.stance import stance_shift

#: pelvis -> spine -> head; pelvis -> left knee -> left ankle; pelvis -> right knee -> ankle
PARENTS = np.array([-1, 0, 1, 0, 3, 0, 5])
REST = np.array([[0, 1.0, 0], [0, 1.4, 0], [0, 1.7, 0], [0.1, 0.5, 0], [0.1, 0.05, 0],
                 [-0.1, 0.5, 0], [-0.1, 0.05, 0]])
BONES = np.array([[0, 1], [1, 2], [0, 3], [3, 4], [0, 5], [5, 6]])
IN_BODY = np.ones(len(PARENTS), bool)
F = 60
RB, MG = 0.08, 0.01


def _figure(travel=0.0):
    """Standing, swaying a little (2 cm), or walking ``travel`` m along z over the clip."""
    t = np.linspace(0, 2 * np.pi, F)
    P = np.repeat(REST[None], F, 0).copy()
    P[:, :3, 0] += 0.02 * np.sin(t)[:, None]
    P[..., 2] += np.linspace(0, travel, F)[:, None]
    return P


def _sphere(x=0.15, present=None):
    """A still ball beside the chest (the spine's capsule 3 cm inside it)."""
    c = np.repeat(np.array([[[x, 1.45, 0.0]]]), F, 0)
    r = np.full((F, 1), 0.1)
    if present is not None:
        r[~present] = 0.0
    return c, r


def _fn(P, c, r):
    return lambda s: capsule_penetration(P + s, BONES, c, r, RB + MG)[0]


def _depth(P, c, r):
    g = sphere_gaps(P, BONES, c, r, RB)
    return np.maximum(MG - g.min(axis=(1, 2)), 0.0).sum()


def test_standing_in_a_ball_moves_the_whole_stance_away_from_it():
    P = _figure()
    c, r = _sphere()
    assert _depth(P, c, r) > 0
    s, info = stance_shift(P, BONES, PARENTS, IN_BODY, 1, _fn(P, c, r))
    assert info["contact_frac"] == 1.0
    assert s[1] == 0.0                         # in the ground plane
    assert s[0] < 0                            # away from the ball (it is at +x)
    assert abs(s[2]) < 0.5 * abs(s[0])
    assert _depth(P + s, c, r) <= K.STANCE_KEEP * _depth(P, c, r)
    # no farther than the deepest missing clearance of any frame
    deepest = np.maximum(MG - sphere_gaps(P, BONES, c, r, RB).min(axis=(1, 2)), 0.0).max()
    assert np.linalg.norm(s) <= deepest + 1e-9
    # deterministic
    s2, _ = stance_shift(P, BONES, PARENTS, IN_BODY, 1, _fn(P, c, r))
    assert np.array_equal(s, s2)


def test_a_travelling_character_or_a_far_ball_is_left_to_the_method(monkeypatch):
    c, r = _sphere()
    s, _ = stance_shift(_figure(travel=1.5), BONES, PARENTS, IN_BODY, 1,
                        _fn(_figure(travel=1.5), c, r))
    assert not s.any()
    # a contact on a quarter of the clip moves the stance too (STANCE_CONTACT_FRAC 0: a
    # still obstacle beside a standing character), and clears it
    present = np.zeros(F, bool)
    present[20:35] = True
    c, r = _sphere(present=present)
    s, info = stance_shift(_figure(), BONES, PARENTS, IN_BODY, 1, _fn(_figure(), c, r))
    assert 0.2 < info["contact_frac"] < 0.3 and info["eligible"] and s.any()
    assert _depth(_figure() + s, c, r) <= K.STANCE_KEEP * _depth(_figure(), c, r)
    # required on more than half the frames, as before, it does not
    monkeypatch.setattr(K, "STANCE_CONTACT_FRAC", 0.5)
    s, info = stance_shift(_figure(), BONES, PARENTS, IN_BODY, 1, _fn(_figure(), c, r))
    assert not info["eligible"] and not s.any()
    # a ball far away: nothing to do
    c, r = _sphere(x=2.0)
    s, info = stance_shift(_figure(), BONES, PARENTS, IN_BODY, 1, _fn(_figure(), c, r))
    assert info["contact_frac"] == 0.0 and not s.any()


def test_the_fastest_joint_and_the_largest_pop_count_among_the_faults(tmp_path, monkeypatch):
    """``plausibility_faults`` counts every bound of issue 14 that decides between edits:
    a result whose hand jumps 25 cm for one frame (4x the source's fastest joint and
    more than 1.5x its largest acceleration) has two faults more with ``SPEED_FAULTS``
    than without it, and the result as the method made it has none of those two."""
    from dataclasses import replace

    from usdlattice.cli import main
    from usdlattice.methods import default as D

    got = []
    orig = D._deform

    def spy(motion, obstacles, settings, *a, **k):
        res = orig(motion, obstacles, settings, *a, **k)
        got.append((motion, obstacles, settings, res))
        return res

    monkeypatch.setattr(D, "_deform", spy)
    sample = Path(__file__).resolve().parents[1] / "samples" / "walk_still_sphere.usda"
    assert main(["apply", str(sample), "--out", str(tmp_path), "--quiet"]) == 0
    motion, obstacles, settings, res = got[0]
    names = [j.split("/")[-1].lower() for j in motion.joints]
    hand = next(i for i, n in enumerate(names) if "hand" in n or "wrist" in n)
    W = res.world.copy()
    f = W.shape[0] // 2
    W[f, hand, 3, :3] += np.array([0.25, 0.0, 0.0])
    spiked = replace(res, world=W)
    monkeypatch.setattr(D, "SPEED_FAULTS", True)
    on, on_kept = D.plausibility_faults(motion, spiked, obstacles, settings)[0], \
        D.plausibility_faults(motion, res, obstacles, settings)[0]
    monkeypatch.setattr(D, "SPEED_FAULTS", False)
    off, off_kept = D.plausibility_faults(motion, spiked, obstacles, settings)[0], \
        D.plausibility_faults(motion, res, obstacles, settings)[0]
    assert on == off + 2, (on, off)
    assert on_kept == off_kept


def test_a_dodge_steps_aside_for_the_contact_only_and_longer_for_a_longer_step():
    """``_window_profile`` (``STANCE_WINDOW``): 1 on the contact frames, 0 on frames
    farther than one ramp from them, a smoothstep in between; the ramp is the one that
    carries the step at the performer's pace (``timing.ramp_seconds``, at least
    ``DETOUR_MIN_S``), so a longer step starts earlier; two contacts closer than two
    ramps keep the stance aside between them."""
    from usdlattice.methods.default import _window_profile
    from usdlattice.solve.timing import ramp_seconds

    secs = np.arange(600) / 60.0
    contact = np.zeros(600, bool)
    contact[300:330] = True
    w = _window_profile(contact, secs, 0.3, 2.0, 40.0)
    assert np.all(w[contact] == 1.0)
    T = max(ramp_seconds(0.3, 2.0, 40.0), K.DETOUR_MIN_S)
    far = np.abs(secs - secs[300]) > T + 1e-9
    far &= np.abs(secs - secs[329]) > T + 1e-9
    far &= ~contact
    assert np.all(w[far] == 0.0) and far.sum() > 400
    assert 0.0 < w[300 - int(T * 60) // 2] < 1.0
    assert np.all(np.diff(w[:300]) >= 0) and np.all(np.diff(w[330:]) <= 0)
    # a step ten times as long at a slow performer's pace starts earlier
    long_ = _window_profile(contact, secs, 3.0, 0.5, 5.0)
    T2 = min(max(ramp_seconds(3.0, 0.5, 5.0), K.DETOUR_MIN_S), K.RAMP_MAX_S)
    assert T2 > T
    assert np.flatnonzero(long_ > 0)[0] < np.flatnonzero(w > 0)[0]
    # a second contact one ramp later: aside all the way between
    two = contact.copy()
    two[330 + int(T * 60):360 + int(T * 60)] = True
    w2 = _window_profile(two, secs, 0.3, 2.0, 40.0)
    assert np.all(w2[300:360 + int(T * 60)] == 1.0)
    assert not _window_profile(np.zeros(600, bool), secs, 0.3, 2.0, 40.0).any()


def test_a_dodge_stays_aside_between_contacts_with_no_far_frame_between(monkeypatch):
    """``WINDOW_NEAR_GAPS``: two contacts three ramps apart step aside and back twice,
    unless every frame between them is near the obstacles (``near``): then the stance
    stays aside between them (there is no far frame to leave alone). One far frame in the
    gap brings the dip back, and so does the rule off."""
    from usdlattice.methods import default as D
    from usdlattice.solve.timing import ramp_seconds

    secs = np.arange(600) / 60.0
    T = max(ramp_seconds(0.3, 2.0, 40.0), K.DETOUR_MIN_S)
    gap = int(3 * T * 60)
    contact = np.zeros(600, bool)
    contact[200:230] = True
    contact[230 + gap:260 + gap] = True
    between = slice(230, 230 + gap)
    near = np.zeros(600, bool)
    near[190:270 + gap] = True
    dips = D._window_profile(contact, secs, 0.3, 2.0, 40.0)
    assert dips[between].min() == 0.0                     # back to the source between
    stays = D._window_profile(contact, secs, 0.3, 2.0, 40.0, near=near)
    assert np.all(stays[200:260 + gap] == 1.0)
    assert np.array_equal(stays[:200], dips[:200]) and np.array_equal(stays[260 + gap:],
                                                                      dips[260 + gap:])
    near[230 + gap // 2] = False                          # one far frame in the gap
    assert D._window_profile(contact, secs, 0.3, 2.0, 40.0, near=near)[between].min() == 0.0
    near[230 + gap // 2] = True
    monkeypatch.setattr(D, "WINDOW_NEAR_GAPS", False)
    assert D._window_profile(contact, secs, 0.3, 2.0, 40.0, near=near)[between].min() == 0.0


def test_only_obstacles_that_travel_farther_than_the_body_is_wide_may_be_dodged():
    """``_moves``: a still ball, or one that drifts less than the reach given, does not
    move; one that sweeps past does, and frames it is absent (radius 0) do not count."""
    from usdlattice.methods.default import _moves

    c, r = _sphere()
    assert not _moves(c, r, 0.08)
    c2 = c.copy()
    c2[:, 0, 0] += np.linspace(0, 0.05, F)
    assert not _moves(c2, r, 0.08)
    c2[:, 0, 0] += np.linspace(0, 1.0, F)
    assert _moves(c2, r, 0.08)
    r2 = r.copy()
    r2[3:] = 0.0         # it is only there for three frames, while it moves 5 cm
    assert not _moves(c2, r2, 0.08)
