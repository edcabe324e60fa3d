"""Issue 14's bounds on stress cases of the shared motions (``scripts/stress.py``).

A handful of the seeded stress cases that the default method is meant to pass: each is
generated as ``scripts/stress.py`` generates it (same seed, same sphere), run through
``usdlattice apply --report``, and every bound of the issue is asserted on what the
report measured: penetration, foot slide, idle displacement, mean and peak acceleration,
fastest joint, hinge reversals, twist, hips drop, and none of the defects never allowed.
The README's Plausibility section lists the cases that still fail. Skipped without
``../shared/data``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import stress
from samplegen import write_spheres_shot
from usdlattice import constants as K

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
MOTIONS = DATA / "motions"

#: (motion file under ../shared/data, case name) of cases that meet every bound.
CASES = [
    ("motions/bandai_kick_spin.usda", "bandai_kick_spin_chest@226_d4_sweep"),
    ("motions/bandai_kick_spin.usda", "bandai_kick_spin_hand_r@280_d8_still"),
    ("motions/bandai_punch_left.usda", "bandai_punch_left_knee@197_d8_still"),
    ("motions/bandai_walk.usda", "bandai_walk_head@119_d6_sweep"),
    ("motions/cmu_02_01_walk.usda", "cmu_02_01_walk_knee_r@174_d9_still"),
    ("motions/cmu_02_01_walk.usda", "cmu_02_01_walk_knee_r@300_d10_sweep"),
    ("usdskel/blender_walk.usda", "blender_walk_hips@38_d8_sweep"),
    ("usdskel/blender_walk.usda", "blender_walk_chest@46_d7_sweep"),
    ("usdskel/CesiumMan.usdz", "CesiumMan_elbow@40_d6_still"),
    ("usdskel/CesiumMan.usdz", "CesiumMan_foot@33_d10_sweep"),
    ("usdskel/CesiumMan.usdz", "CesiumMan_head@26_d7_still"),
    # three spheres around a character standing in place: the whole stance moves out
    ("motions/bandai_kick_spin.usda", "bandai_kick_spin_three_spheres"),
    ("motions/bandai_punch_left.usda", "bandai_punch_left_three_spheres"),
    ("usdskel/CesiumMan.usdz", "CesiumMan_three_spheres"),
]
#: Cases where clearing every obstacle by deforming the body breaks the motion (before the
#: guard and the stance: a knee bent backwards on up to 179 frames, limbs wrung by up to
#: 179 degrees, pops up to 7.6x): the result must have none of the defects never allowed,
#: and say what remains.
HARD = [
    ("motions/bandai_kick_spin.usda", "bandai_kick_spin_knee_r@76_d9_still"),
    ("motions/bandai_punch_left.usda", "bandai_punch_left_knee@86_d9_still"),
    ("motions/bandai_walk.usda", "bandai_walk_three_spheres"),
]

pytestmark = pytest.mark.skipif(not MOTIONS.is_dir(),
                                reason="../shared/data is absent: no shared motions")


def _height(note):
    """The character's height (m) the hips note states."""
    return float(note.split("% of the ")[1].split(" cm")[0]) / 100


def _over(row, table):
    """The row's measures beyond their limits in ``table`` (``stress.BOUNDS`` or
    ``stress.NEVER``), by label."""
    return {label: row[key] for label, (key, lim) in table.items() if row[key] > lim}


def _meets_every_bound(row):
    """Assert the row meets every bound of issue 14 and has no defect never allowed."""
    failed = _over(row, stress.BOUNDS)
    assert not failed, failed
    never = _over(row, stress.NEVER)
    assert not never, never


def _off(tmp_path, case, seed):
    """The case ``(motion, name)`` run again in ``tmp_path/off`` (a rule switched off)."""
    (tmp_path / "off").mkdir()
    return _case(tmp_path / "off", *case, seed=seed)


def _case(tmp_path, motion, name, seed=14):
    found = [c for c in stress.cases([str(DATA / motion)], seed=seed) if c[2] == name]
    assert found, f"stress.py no longer generates {name}"
    mp, info, _, spheres = found[0]
    tmp_path.mkdir(parents=True, exist_ok=True)
    stage = write_spheres_shot(tmp_path / "case.usda", mp, info, spheres)
    sk = stress.run(stage, tmp_path)
    assert sk is not None
    return sk, stress.row_of(name, sk)


@pytest.mark.parametrize("motion,name", CASES, ids=[c[1] for c in CASES])
def test_stress_case_meets_every_bound(tmp_path, motion, name):
    sk, row = _case(tmp_path, motion, name)
    assert row["pen_before_cm"] > 1.0          # the case does penetrate in the source
    _meets_every_bound(row)
    # nothing left to say but, for a character standing in an obstacle, that it stepped away,
    # for one walking into it, that its path bent around it and which plants moved with it,
    # and (issue 14's item 1, not one of its bounds) where joints leave the range of motion
    rom = [n for n in sk["notes"] if n.startswith("the range of motion is left")]
    assert bool(rom) == (row["rom_deg"] > K.ROM_NOTE_DEG), (row["rom_deg"], sk["notes"])
    moved = [n for n in sk["notes"] if " plant from time " in n and " as a whole, out of the "
             "obstacles' way" in n]
    assert not [n for n in sk["notes"] if n not in rom and n not in moved and
                not n.startswith(("the whole stance moved", "the whole stance steps aside",
                                  "the path bends around the obstacles on it"))]


@pytest.mark.parametrize("motion,name", HARD, ids=[c[1] for c in HARD])
def test_hard_case_is_never_broken_and_says_what_remains(tmp_path, motion, name):
    sk, row = _case(tmp_path, motion, name)
    never = _over(row, stress.NEVER)
    assert not never, never
    # the bounds on the pose itself hold too: no reversed hinge, twist within 30 degrees,
    # no one-frame acceleration above 1.5x the source's largest
    for label in ("hinge reversals 0", "twist ≤ 30°", "peak accel. ≤ 1.5×"):
        key, lim = stress.BOUNDS[label]
        assert row[key] <= lim, (label, row[key])
    # the guard took something back, or the whole stance moved; where penetration remains
    # the report says why
    assert sk["guard"].get("frames", 0) > 0 or any(
        n.startswith(("the whole stance moved", "the whole stance steps aside",
                      "the path bends around")) for n in sk["notes"])
    if row["pen_after_cm"] > 1.0:
        assert any(n.startswith("plausibility before clearance") for n in sk["notes"])
    if any(n.startswith("the whole stance moved") for n in sk["notes"]):
        # the stance moves as a whole: the idle frames' displacement is its offset alone,
        # their pose is the source's (the kick: 499 mm of idle displacement, 0.00 mm of
        # pose change; the punch has no idle frame)
        assert row["idle_pose_mm"] <= 1e-4 * row["idle_mm"], (row["idle_pose_mm"],
                                                              row["idle_mm"])
        idle = sk["metrics"]["idle_displacement_m"]
        assert idle["frames"] == 0 or row["idle_mm"] > 100, idle
    # hips well over 10 cm low (6 % of these characters' 1.6-1.8 m): the report says the
    # body ducks, and a note says so only when they are more than 6 % of the height low
    notes = [n for n in sk["notes"] if n.startswith("the hips drop")]
    if row["hips_drop_cm"] > 11.0:
        assert notes, row["hips_drop_cm"]
    for n in notes:
        assert row["hips_drop_cm"] > 6.0 * _height(n), (n, row["hips_drop_cm"])


def test_compare_lists_each_case_with_the_bounds_it_misses():
    """``stress.py --compare``: the two summaries side by side and, per case, what each run
    misses (pure function of the rows; no shared data needed)."""
    ok = {"case": "a", "pen_before_cm": 10.0, "pen_after_cm": 0.0, "slip_cm": 0.0, "idle_mm": 0.0,
          "accel": 1.0, "peak_accel": 1.0, "peak_speed": 1.0, "hinge_frames": 0, "twist_deg": 0.0,
          "rom_deg": 0.0, "hips_drop_cm": 0.0, "bone_rel": 0.0, "iterations": 1, "notes": 0}
    bad = dict(ok, pen_after_cm=5.0, hinge_frames=3, peak_accel=2.5, rom_deg=5.0)
    lines = stress.compare([bad], [ok])
    assert "| penetration ≤ 1 cm | 0/1 (0 %) | 1/1 (100 %) |" in lines
    # item 1's range of motion is counted beside the bounds, not in "all bounds"
    assert "| also: range of motion + margin (excess ≤ 1°) | 0/1 (0 %) | 1/1 (100 %) |" in lines
    assert "| never: reversed hinge | 1 case(s) | 0 case(s) |" in lines
    row = [ln for ln in lines if ln.startswith("| a |")][0]
    assert row == "| a | — (all met) | pen. 5, peak acc. 2.5, hinge 3 |"


def test_a_sized_case_keeps_the_shot_s_numbers_and_rows_are_in_its_own_terms(tmp_path):
    """``stress.py --size K``: the shot's metersPerUnit is K times the motion's and its
    spheres' numbers are unchanged (a character and spheres K times the size); the rows
    divide lengths by K and leave ratios alone."""
    from usdlattice.usd.read import StageInfo

    info = StageInfo(path="m.usda", meters_per_unit=0.01, up_axis="Y", up=1, tcps=30.0,
                     fps=30.0, start=0.0, end=10.0, default_prim="Character")
    spheres = [([np.array([0.5, 1.0, -0.25])], None, 0.2),
               ([np.array([0.0, 1.0, 0.0]), np.array([0.3, 1.0, 0.0])], [0.0, 5.0], 0.15)]
    texts = {}
    for k in (1.0, 0.07):
        inf, sph = stress.sized(info, spheres, k)
        assert inf.meters_per_unit == pytest.approx(0.01 * k)
        texts[k] = write_spheres_shot(tmp_path / f"s{k}.usda", tmp_path / "m.usda", inf,
                                      sph).read_text()
    import re
    num = re.compile(r"[-+]?\d+\.?\d*(?:[eE][-+]?\d+)?")
    a, b = (t.splitlines() for t in (texts[1.0], texts[0.07]))
    assert len(a) == len(b)
    for x, y in zip(a, b):
        if "metersPerUnit" in x:
            assert float(y.split("=")[1]) == pytest.approx(0.0007)
            continue
        assert num.sub("#", x) == num.sub("#", y), (x, y)
        assert np.allclose([float(v) for v in num.findall(x)], [float(v) for v in num.findall(y)],
                           rtol=1e-12, atol=0), (x, y)
    sk = {"metrics": {"foot_slip_m": {"max": 0.007}, "idle_displacement_m": {"mean": 0.0007,
                                                                           "pose_mean": 0.00007},
                      "acceleration_ratio": 1.2, "bone_length_change": {"max_relative": 0.0},
                      "plausibility": {"peak_acceleration_ratio": 1.3, "peak_speed_ratio": 1.1,
                                       "hinge_reversal_frames": 0,
                                       "twist_change_deg": {"max": 10.0},
                                       "rom_excess_deg": {"max": 0.0}, "hips_drop_m": 0.0035}},
          "penetration_m": {"before": {"max": 0.014}, "after": {"max": 0.0007}},
          "iterations": 2, "notes": [], "frames": 11,
          "timings_s": {"read": 0.25, "pose": 1.5, "tries": 2.0}}
    r = stress.row_of("c", sk, 0.07)
    # the case's seconds in the process are its stages' (the runs not kept included)
    assert r["seconds"] == pytest.approx(3.75) and r["frames"] == 11
    assert stress.cost([r]).startswith("cost per case in the process: median 3.8 s")
    assert r["pen_before_cm"] == pytest.approx(20.0) and r["pen_after_cm"] == pytest.approx(1.0)
    assert r["slip_cm"] == pytest.approx(10.0) and r["idle_mm"] == pytest.approx(10.0)
    assert r["idle_pose_mm"] == pytest.approx(1.0) and r["hips_drop_cm"] == pytest.approx(5.0)
    assert r["accel"] == 1.2 and r["peak_accel"] == 1.3 and r["twist_deg"] == 10.0


def test_a_walk_into_a_ball_steps_around_it_rather_than_ducking(tmp_path):
    """The Blender walk with a ball at chest height on its path: ducking under it cleared
    all but 7.7 cm with the hips 18 cm low (two faults), the detour clears it with the
    hips up and its fades move far frames. A hips drop counts twice among the faults, so
    the walk steps around. Its plants no longer slide (2.9 cm before PLANT_MINIMAX: at the
    heel strikes the shifted hip could not reach a plant left where the source put it)."""
    sk, row = _case(tmp_path, "usdskel/blender_walk.usda", "blender_walk_ball_on_path@116")
    assert row["pen_after_cm"] <= 1.0
    assert row["slip_cm"] <= 1.0, row["slip_cm"]
    assert row["hips_drop_cm"] <= 10.0, row["hips_drop_cm"]
    note = [n for n in sk["notes"] if n.startswith("the path bends around")]
    assert note
    # the report says which edits were tried and why the detour was kept: the run as it
    # stands (ducking) has more faults than the kept detour, which has the fewest
    ed = sk["edits"]
    assert ed["kept"].startswith("path_detour"), ed
    assert ed["faults"]["as_it_stands"] > ed["faults"][ed["kept"]] == min(ed["faults"].values())
    never = _over(row, stress.NEVER)
    assert not never, never
    # the swing feet go with the body, not beyond it: before CARRY_EXCESS a swing foot was
    # carried a plant's whole offset on top of the body's shift, 22 cm beyond the hips
    _assert_feet_go_with_the_hips(tmp_path)


def test_swing_feet_are_not_flung_beyond_a_detour(tmp_path, monkeypatch):
    """With CARRY_EXCESS off, the Blender walk's detour round its ball carries a swing foot
    a plant's whole offset on top of the body's own shift: over 5 cm beyond the hips (9.2
    cm; 22 cm before PLANT_MINIMAX; 2.3 cm short of them with it on)."""
    from usdlattice.methods import default as D
    monkeypatch.setattr(D, "CARRY_EXCESS", False)
    monkeypatch.setattr(D, "BRISK_DETOUR", False)    # the rule on the gentle detour,
    monkeypatch.setattr(D, "MEAN_PLANTS", False)     # with its plants' largest push
    monkeypatch.setattr(D, "BRISK_FADES", False)     # and its own fades
    monkeypatch.setattr(D, "BRISKER", False)
    sk, row = _case(tmp_path, "usdskel/blender_walk.usda", "blender_walk_ball_on_path@116")
    assert any(n.startswith("the path bends around") for n in sk["notes"])
    with pytest.raises(AssertionError, match="beyond the hips"):
        _assert_feet_go_with_the_hips(tmp_path, limit=0.05)


def test_a_detour_plant_goes_where_the_hip_is_least_out_of_reach(tmp_path, monkeypatch):
    """With PLANT_MINIMAX off, a plant of the Blender walk's detour that no place lets the
    hip reach on every frame stays where the source put it, and the foot slides over 2 cm
    (2.9 cm) at the heel strike the hip cannot reach (the plant lock after the guard,
    LOCK_PLANTS, off too: it holds that plant, to 0.4 cm; and MEAN_PLANTS, whose plants
    from their mean push the hip reaches)."""
    from usdlattice.methods import default as D
    monkeypatch.setattr(D, "PLANT_MINIMAX", False)
    monkeypatch.setattr(D, "LOCK_PLANTS", False)
    monkeypatch.setattr(D, "BRISK_DETOUR", False)    # the rule on the gentle detour
    monkeypatch.setattr(D, "MEAN_PLANTS", False)     # ... with its plants' largest push
    monkeypatch.setattr(D, "BRISKER", False)
    sk, row = _case(tmp_path, "usdskel/blender_walk.usda", "blender_walk_ball_on_path@116")
    assert any(n.startswith("the path bends around") for n in sk["notes"])
    assert row["slip_cm"] > 2.0, row["slip_cm"]


def test_a_turned_detour_turns_the_body_no_more_than_a_walk(tmp_path, monkeypatch):
    """With path.DETOUR_TURN and DETOUR_HEADING_RAMP (both off by default: README, Methods
    item 12), the Blender walk's detour round its ball turns the body with the path by
    10-25 degrees and its plants as whole plants: cleared, no foot sliding over 1 cm
    (a plant turned as a whole is no slide), the feet with the hips."""
    from usdlattice import constants as K
    from usdlattice.solve import path
    from usdlattice.methods import default as D
    monkeypatch.setattr(path, "DETOUR_TURN", True)
    monkeypatch.setattr(path, "DETOUR_HEADING_RAMP", True)
    monkeypatch.setattr(D, "BRISK_DETOUR", False)    # the turn on the gentle detour
    monkeypatch.setattr(D, "BRISKER", False)
    sk, row = _case(tmp_path, "usdskel/blender_walk.usda", "blender_walk_ball_on_path@116")
    note = [n for n in sk["notes"] if n.startswith("the path bends around")]
    assert note and row["pen_after_cm"] <= 1.0 and row["slip_cm"] <= 1.0, row
    turn = float(note[0].split("turning by up to ")[1].split(" degrees")[0])
    assert 10.0 <= turn <= K.DETOUR_TURN_MAX_DEG
    _assert_feet_go_with_the_hips(tmp_path)


def _assert_feet_go_with_the_hips(tmp_path, limit=0.05):
    P, R, m = _source_and_result(tmp_path)
    from usdlattice.solve.body import joint_classes
    from usdlattice.solve.path import hips_joint
    _, in_body = joint_classes(P, m.parents)
    h = hips_joint(m.parents, in_body)
    D = R - P
    D[..., m.up] = 0.0
    feet = [j for j, n in enumerate(m.joints) if n.split("/")[-1].startswith(("Foot", "Toes"))]
    assert len(feet) == 4
    over = np.linalg.norm(D[:, feet], axis=-1).max() - np.linalg.norm(D[:, h], axis=-1).max()
    assert over < limit, f"a foot goes {over * 100:.1f} cm beyond the hips"


def _source_and_result(tmp_path):
    """Source and result joint positions (F,J,3) of the case _case ran, and the source
    motion."""
    from usdlattice.qa.evaluate import _load
    from usdlattice.usd import read
    s_stage, s_info, s_sel = _load(str(tmp_path / "case.usda"))
    sd = read.read_skeleton(s_stage, s_info, *s_sel[0])
    r_stage, r_info, _ = _load(str(tmp_path / "case" / "case.deformed.usda"))
    rd = read.read_skeleton(r_stage, r_info, r_stage.GetPrimAtPath(sd.motion.skeleton),
                            r_stage.GetPrimAtPath(sd.anim.path)).motion
    return sd.motion.positions, rd.positions, sd.motion


def test_held_hips_keep_a_stance_foot_planted(tmp_path, monkeypatch):
    """The Bandai walk with a sphere at its elbow, deformed as it stands: the deformation
    carried the hips 29 cm sideways over a planted foot. With the hips held within reach
    (ik.hip_hold) the foot stays planted and the report counts the frames held; with the
    hold off it slides."""
    from usdlattice.methods import default as D

    (tmp_path / "held").mkdir()
    (tmp_path / "free").mkdir()
    # the deformation as it stands (since the limits' clamp keeps both the range of motion
    # and the twist, limits.CLAMP_ROUNDS, the path detour wins there: it steps around)
    monkeypatch.setattr(D, "PATH_DETOUR", False)
    monkeypatch.setattr(D, "TARGET_CAP", 0.0)   # nor the capped run, which leaves 10 cm
    sk, row = _case(tmp_path / "held", "motions/bandai_walk.usda", "bandai_walk_elbow@121_d5_still")
    assert sk["hips_held"]["frames"] > 0 and sk["hips_held"]["max_m"] > 0.05
    # (the limits hold the arm back from the last 3.3 of its 29.5 cm there)
    assert row["slip_cm"] <= 1.0 and row["pen_after_cm"] <= 0.2 * row["pen_before_cm"], row
    monkeypatch.setattr(D, "HIP_HOLD", False)
    # the hold alone: without it (and without keep_plants, which would take the pose
    # back toward the source there instead, leaving the elbow in the sphere) the foot slides;
    # on the deformation as it stands (since PLANT_MINIMAX, unheld, the path detour wins)
    monkeypatch.setattr(D, "KEEP_PLANTS", False)
    monkeypatch.setattr(D, "LOCK_PLANTS", False)     # nor the lock, which holds it (0.9 cm)
    sk, row = _case(tmp_path / "free", "motions/bandai_walk.usda", "bandai_walk_elbow@121_d5_still")
    assert not sk["hips_held"]
    assert row["slip_cm"] > 3.0, row["slip_cm"]


def test_the_iteration_that_left_the_least_is_the_result(tmp_path, monkeypatch):
    """The Blender walk with a deep sphere at its hand, the deformation as it stands with
    the hips held: pushing on made the penetration worse after a few iterations (the
    missing clearance went 37, 25, 16, 18, 13.5 ... 24 cm). KEEP_BEST returns the
    iteration that left the least, not the last."""
    from usdlattice.methods import default as D

    runs = {}
    orig = D._deform

    def spy(motion, obstacles, settings, *a, **kw):
        res = orig(motion, obstacles, settings, *a, **kw)
        if kw.get("stance") == "check":             # the first run, as it stands
            runs[D.KEEP_BEST] = res
        return res

    monkeypatch.setattr(D, "_deform", spy)
    # the hips free to fold under the push, as before HIPS_CAP: where the pushes
    # lower the hips no more than 5 % of the height, this case no longer gets worse
    monkeypatch.setattr(D, "HIPS_CAP", False)
    for keep in (True, False):
        monkeypatch.setattr(D, "KEEP_BEST", keep)
        (tmp_path / str(keep)).mkdir()
        _case(tmp_path / str(keep), "usdskel/blender_walk.usda", "blender_walk_hand_r@56_d10_still")
    kept, last = runs[True], runs[False]
    least = min(kept.residuals[1:])
    assert last.residuals[-1] > least + 0.05         # the last iteration is much worse
    assert kept.pen_after.max() < least + 0.02       # the result is near the best one
    assert last.pen_after.max() > kept.pen_after.max() + 0.05


def test_a_stance_moves_as_far_as_clearing_needs(tmp_path, monkeypatch):
    """The punch with three spheres around it: with the stance's offsets only up to the
    deepest clearance missing (STANCE_REACH 1), moving out of one sphere met another and the
    deformation did the rest (13 cm of penetration left; before PLANT_JUMP a stance foot
    slid 30 cm instead); up to three times it (the default), the shortest offset that
    clears is found and no foot slides."""
    from usdlattice import constants as K

    (tmp_path / "short").mkdir()
    monkeypatch.setattr(K, "STANCE_REACH", 1.0)
    _, short = _case(tmp_path / "short", "motions/bandai_punch_left.usda",
                     "bandai_punch_left_three_spheres")
    monkeypatch.undo()
    (tmp_path / "far").mkdir()
    sk, far = _case(tmp_path / "far", "motions/bandai_punch_left.usda",
                    "bandai_punch_left_three_spheres")
    assert short["pen_after_cm"] > 5.0 or short["slip_cm"] > 10.0, (short["pen_after_cm"],
                                                                    short["slip_cm"])
    assert far["slip_cm"] <= 1.0 and far["pen_after_cm"] <= 1.0, (far["slip_cm"],
                                                                  far["pen_after_cm"])
    moved = [n for n in sk["notes"] if n.startswith("the whole stance moved")]
    assert moved
    # the offset is more than the deepest clearance missing (21.9 cm) and at most 3 times it
    cm = float(moved[0].split("moved by ")[1].split(" cm")[0])
    assert 21.9 < cm <= 3 * (21.9 + 5.0), cm


def test_a_foot_that_would_slide_takes_the_pose_back_instead(tmp_path, monkeypatch):
    """``stress.py --seed 7``: a sphere sweeping past the spinning kick's elbow. Deformed
    and guarded, both stance feet slid 56 cm and the hips dropped 28 cm (the guard took
    the legs back under hips the push had carried away); now the pose goes back toward
    the source where a foot would slide (``guard.keep_plants``): no slide over 3 cm, and
    the penetration left is reported, with why. (With a stance that moves on any contact,
    ``STANCE_CONTACT_FRAC`` 0, this kick stands aside instead: the test keeps the stance
    to its former rule, more than half the frames, to see the deformation.)"""
    from usdlattice import constants as K
    from usdlattice.methods import default as D

    monkeypatch.setattr(K, "STANCE_CONTACT_FRAC", 0.5)
    monkeypatch.setattr(D, "TARGET_CAP", 0.0)   # the deformation, not the capped last try
    monkeypatch.setattr(D, "HOLD_DROP", False)  # nor the hips let down, the very last
    monkeypatch.setattr(D, "SWEEP_PUSH", False)  # nor the push across the sweep
    case = ("motions/bandai_kick_spin.usda", "bandai_kick_spin_elbow@131_d9_sweep")
    sk, row = _case(tmp_path, *case, seed=7)
    assert row["slip_cm"] <= 3.0, row["slip_cm"]
    assert row["hips_drop_cm"] <= 10.0, row["hips_drop_cm"]
    assert sk["guard"]["slide_frames"] > 0
    assert row["pen_after_cm"] > 1.0
    assert any(n.startswith("plausibility before clearance") and "slide a planted foot" in n
               for n in sk["notes"])
    monkeypatch.setattr(D, "KEEP_PLANTS", False)
    monkeypatch.setattr(D, "LOCK_PLANTS", False)     # the lock after it holds part (4.0 cm)
    (tmp_path / "off").mkdir()
    sk, row = _case(tmp_path / "off", *case, seed=7)
    assert row["slip_cm"] > 4.0, row["slip_cm"]     # 5.8 cm today (56 cm before PLANTED_ROOT)


def test_the_hips_stay_up_and_the_body_bends_above_them(tmp_path, monkeypatch):
    """``stress.py --seed 7``: a sphere sweeping past the Blender walk's hand pushed the
    hips 14 cm down (the legs folding), the one bound it missed. The pushes now lower the
    hips by at most 5 % of the height (``HIPS_CAP``): the body above them bends, and the
    case meets every bound."""
    from usdlattice.methods import default as D

    case = ("usdskel/blender_walk.usda", "blender_walk_hand@84_d6_sweep")
    sk, row = _case(tmp_path, *case, seed=7)
    failed = _over(row, stress.BOUNDS)
    assert not failed, failed
    monkeypatch.setattr(D, "HIPS_CAP", False)
    # on the deformation as it stands (since PLANT_MINIMAX, uncapped, the path detour wins)
    monkeypatch.setattr(D, "PATH_DETOUR", False)
    # (and the guard's range of motion off: the folded legs' hips go beyond it, and it
    # takes them back part of the way, 10.7 cm)
    import usdlattice.solve.guard as G
    monkeypatch.setattr(G, "ROM_GUARD", False)
    (tmp_path / "off").mkdir()
    sk, row = _case(tmp_path / "off", *case, seed=7)
    assert row["hips_drop_cm"] > 12.0, row["hips_drop_cm"]


def test_a_ball_at_the_knees_on_the_path_is_stepped_around(tmp_path, monkeypatch):
    """``stress.py --seed 7``: a still sphere at the Bandai walk's knee, on its path. The
    planted leg walked into it and stayed there (16.3 cm left: pushed out, its foot would
    slide). An obstacle the legs meet now bends the path too (``path.LEG_DETOUR``): the
    walk steps around it and meets every bound."""
    from usdlattice.solve import path

    case = ("motions/bandai_walk.usda", "bandai_walk_knee@102_d8_still")
    sk, row = _case(tmp_path, *case, seed=7)
    failed = _over(row, stress.BOUNDS)
    assert not failed, failed
    assert any(n.startswith("the path bends around") for n in sk["notes"])
    monkeypatch.setattr(path, "LEG_DETOUR", False)
    # (and no plant lock: with it, the run as it stands has its slide held and is kept,
    # 4.0 cm left)
    from usdlattice.methods import default as D
    monkeypatch.setattr(D, "LOCK_PLANTS", False)
    (tmp_path / "off").mkdir()
    sk, row = _case(tmp_path / "off", *case, seed=7)
    assert row["pen_after_cm"] > 10.0, row["pen_after_cm"]


def test_a_detour_that_clears_less_is_not_kept(tmp_path, monkeypatch):
    """``stress.py --seed 7``: a sphere at hip height sweeping after the Bandai walk. The
    detour cannot clear it; its slides were taken back toward the source, leaving 28 cm
    and a 3.9 cm slide, and it won on its faults against 14.7 cm. A detour that leaves
    deeper penetration than the best run so far is no longer kept (``DETOUR_CLEARS``).
    Since PLANT_MINIMAX the detour's plants go where its hips reach them and it clears all
    but 6.5 cm of the 27.9 cm (since DETOUR_ONE_SIDE, all of it), so it is kept; the rule
    is shown with each contact passed on its own side (DETOUR_ONE_SIDE off), and with
    BIG_SLIDE_FAULTS off (its 3.9 cm slide, over three times the bound, counting twice
    would keep that detour out on its faults alone)."""
    from usdlattice.methods import default as D
    monkeypatch.setattr(D, "SETTLE", False)   # shown on the run before the low-pass
    from usdlattice.solve import path

    case = ("motions/bandai_walk.usda", "bandai_walk_hand_r@65_d7_sweep")
    sk, row = _case(tmp_path, *case, seed=7)
    assert any(n.startswith("the path bends around") for n in sk["notes"])
    assert row["pen_after_cm"] < 10.0 < row["pen_before_cm"], row["pen_after_cm"]
    monkeypatch.setattr(path, "DETOUR_ONE_SIDE", False)
    monkeypatch.setattr(D, "BRISK_DETOUR", False)    # the rule on the gentle detour
    monkeypatch.setattr(D, "BRISKER", False)
    (tmp_path / "was").mkdir()
    sk, row = _case(tmp_path / "was", *case, seed=7)
    assert not any(n.startswith("the path bends around") for n in sk["notes"])
    assert row["slip_cm"] <= 1.0, row["slip_cm"]
    monkeypatch.setattr(D, "BIG_SLIDE_FAULTS", False)
    monkeypatch.setattr(D, "DETOUR_CLEARS", False)
    monkeypatch.setattr(D, "LOCK_PLANTS", False)     # which holds that slide (0.5 cm)
    import usdlattice.solve.guard as G
    monkeypatch.setattr(G, "ROM_GUARD", False)       # which takes back the hips it moves
    from usdlattice.solve import ik
    monkeypatch.setattr(ik, "LONG_SWING_RAMPS", 0.0)  # with which it slides 0.75 cm
    monkeypatch.setattr(D, "SWEEP_PUSH", False)       # with which it slides 1.8 cm
    (tmp_path / "off").mkdir()
    sk, row = _case(tmp_path / "off", *case, seed=7)
    assert any(n.startswith("the path bends around") for n in sk["notes"])
    assert row["slip_cm"] > 3.0, row["slip_cm"]


def test_a_still_sphere_beside_a_standing_kick_moves_its_stance(tmp_path, monkeypatch):
    """``stress.py --seed 7``: a still sphere at the spinning kick's knee near the end of
    the take. The body meets it in five short spans, 28 % of the frames (under half), so
    the stance did not move: deformed, the
    stance leg was taken back (19.4 cm left, a 2.6 cm slide). A still obstacle beside a
    standing character now moves the whole stance, once (``STANCE_CONTACT_FRAC`` 0), and
    the kick meets every bound."""
    from usdlattice import constants as K

    case = ("motions/bandai_kick_spin.usda", "bandai_kick_spin_knee_r@318_d10_still")
    sk, row = _case(tmp_path, *case, seed=7)
    failed = _over(row, stress.BOUNDS)
    assert not failed, failed
    assert any(n.startswith("the whole stance moved") for n in sk["notes"])
    monkeypatch.setattr(K, "STANCE_CONTACT_FRAC", 0.5)
    (tmp_path / "off").mkdir()
    sk, row = _case(tmp_path / "off", *case, seed=7)
    # 19.4 cm at f75b508; 8.5 cm since CARRY_EXCESS
    assert row["pen_after_cm"] > 5.0, row["pen_after_cm"]


def test_a_standing_kick_steps_aside_while_a_sphere_sweeps_past_and_back(tmp_path,
                                                                        monkeypatch):
    """``stress.py --seed 7``: a sphere sweeping past the spinning kick's head. Moved for
    the whole clip, the stance stood 25.8 cm aside on every frame (idle 258 mm) for a
    sphere that passes in a moment. The stance now steps aside only while it passes, and
    back (``STANCE_WINDOW``): idle 26.7 mm, every other bound met, the sphere cleared."""
    from usdlattice.methods import default as D
    monkeypatch.setattr(D, "SETTLE", False)   # shown on the run before the low-pass

    case = ("motions/bandai_kick_spin.usda", "bandai_kick_spin_head@118_d9_sweep")
    sk, row = _case(tmp_path, *case, seed=7)
    assert any(n.startswith("the whole stance steps aside") for n in sk["notes"])
    failed = _over(row, stress.BOUNDS)
    assert set(failed) <= {"idle ≤ 5 mm"}, failed
    assert row["idle_mm"] < 50.0, row["idle_mm"]
    monkeypatch.setattr(D, "STANCE_WINDOW", False)
    (tmp_path / "off").mkdir()
    sk, off = _case(tmp_path / "off", *case, seed=7)
    assert any(n.startswith("the whole stance moved") for n in sk["notes"])
    assert off["idle_mm"] > 5 * row["idle_mm"], (off["idle_mm"], row["idle_mm"])


def test_a_walk_between_two_sweeping_spheres_passes_both_on_one_side(tmp_path, monkeypatch):
    """``stress.py`` (seed 14): three spheres on the Blender walk, two of them sweeping
    across its path half a second apart, one a little to each side. Each passed on its
    own side, the detour jumped from 30 cm one way to 30 cm the other in one frame, its
    plants slid, ``keep_plants`` took the pose back and the walk went 31 cm into them
    (crossing between the sides at the pace, as it now does where one side will not do,
    the body meets the spheres on the way across: 31 cm still). Contacts whose fades
    overlap are now passed on one side (``path.DETOUR_ONE_SIDE``): cleared, no foot
    sliding over 1 cm, the hips within 10 cm."""
    from usdlattice.solve import path

    case = ("usdskel/blender_walk.usda", "blender_walk_three_spheres")
    sk, row = _case(tmp_path, *case)
    assert any(n.startswith("the path bends around") for n in sk["notes"])
    assert row["pen_after_cm"] <= 1.0 < row["pen_before_cm"], row["pen_after_cm"]
    assert row["slip_cm"] <= 1.0 and row["hips_drop_cm"] <= 10.0, row
    never = _over(row, stress.NEVER)
    assert not never, never
    monkeypatch.setattr(path, "DETOUR_ONE_SIDE", False)
    from usdlattice.methods import default as D
    monkeypatch.setattr(D, "SWEEP_PUSH", False)   # which takes it under 10 cm (9.6)
    (tmp_path / "off").mkdir()
    sk, off = _case(tmp_path / "off", *case)
    assert off["pen_after_cm"] > 10.0, off["pen_after_cm"]


def test_a_small_sidestep_fades_over_a_shorter_time(tmp_path, monkeypatch):
    """``stress.py --seed 7``: a still sphere beside the Blender walk's knee, stepped
    around by a few centimetres. Faded over half a second each way, the sidestep moved
    the frames 0.25 m from the sphere by 6.6 mm on average; faded over a share of that
    in proportion to the shift (``path.DETOUR_MIN_SCALES``), the case meets every bound.
    (Shown on the gentle detour: the brisk one, ``BRISK_DETOUR``, tried where the gentle
    one misses a bound, fades faster still and meets it with the rule off too.)"""
    from usdlattice.methods import default as D
    monkeypatch.setattr(D, "SETTLE", False)   # shown on the run before the low-pass
    from usdlattice.solve import path

    monkeypatch.setattr(D, "BRISK_DETOUR", False)
    monkeypatch.setattr(D, "BRISKER", False)
    case = ("usdskel/blender_walk.usda", "blender_walk_knee@173_d7_still")
    sk, row = _case(tmp_path, *case, seed=7)
    assert any(n.startswith("the path bends around") for n in sk["notes"])
    failed = _over(row, stress.BOUNDS)
    assert not failed, failed
    monkeypatch.setattr(path, "DETOUR_MIN_SCALES", False)
    monkeypatch.setattr(D, "HOLD_DROP", False)       # the hips let down: within, 4.1 mm
    (tmp_path / "off").mkdir()
    _, off = _case(tmp_path / "off", *case, seed=7)
    assert off["idle_mm"] > 5.0 and off["idle_mm"] > row["idle_mm"] + 1.0, \
        (off["idle_mm"], row["idle_mm"])


def test_a_big_slide_does_not_win_on_one_fault_fewer(tmp_path, monkeypatch):
    """``stress.py --seed 7``: the Bandai walk with a sphere sweeping at its right hand,
    stepped around. With its hips held its plants slide 1.5 cm and the guard takes back
    some frames; with the hips freed a plant slides 5.4 cm and nothing is taken back, one
    fault fewer. A slide over three times its bound counts twice (``BIG_SLIDE_FAULTS``): the
    held run is kept, its slide under 2 cm, where with the rule off the 5 cm slide wins.
    (With the limits once more after the low-pass of pops, DEPOP_LIMIT, the freed run
    slides 1.6 cm with the rule off: the rule is shown on the poses as they were.)"""
    from usdlattice.methods import default as D

    case = ("motions/bandai_walk.usda", "bandai_walk_hand_r@65_d7_sweep")
    _, row = _case(tmp_path, *case, seed=7)
    assert row["slip_cm"] < 2.0 and row["pen_after_cm"] <= 1.0, row
    monkeypatch.setattr(D, "DEPOP_LIMIT", False)
    monkeypatch.setattr(D, "BIG_SLIDE_FAULTS", False)
    monkeypatch.setattr(D, "LOCK_PLANTS", False)     # which holds the freed run's (0.7 cm)
    monkeypatch.setattr(D, "BRISK_DETOUR", False)    # which steps around the slide
    monkeypatch.setattr(D, "BRISKER", False)
    monkeypatch.setattr(D, "HOLD_DROP", False)       # the hips let down: 0.96 cm
    (tmp_path / "off").mkdir()
    _, off = _case(tmp_path / "off", *case, seed=7)
    assert off["slip_cm"] > 4.0, off["slip_cm"]


def test_a_foot_the_guard_left_sliding_is_held_and_the_case_meets_every_bound(tmp_path,
                                                                             monkeypatch):
    """Seed 21's Bandai walk with a still sphere at its head: the body bends away from it
    and the hips are held within the planted legs' reach, but the left foot's heel strike
    was left 1.2 cm off its plant (below keep_plants' broken slide, over the bound). The
    plant lock (methods/default.py LOCK_PLANTS) holds it; without it the case misses its
    slide bound. (With the limits once more after the low-pass of pops, DEPOP_LIMIT, the
    same case takes its path detour and has no slide to hold, idle 8.5 mm: the lock is
    shown on the pose as it was, DEPOP_LIMIT and guard.ROM_GUARD off.)"""
    from usdlattice.methods import default as D
    import usdlattice.solve.guard as G

    monkeypatch.setattr(D, "DEPOP_LIMIT", False)
    monkeypatch.setattr(G, "ROM_GUARD", False)     # the pose as it was, too
    monkeypatch.setattr(D, "BRISK_DETOUR", False)  # and no brisk detour, which steps around
    monkeypatch.setattr(D, "BRISKER", False)
    name = "bandai_walk_head@83_d10_still"
    sk, row = _case(tmp_path / "on", "motions/bandai_walk.usda", name, seed=21)
    failed = _over(row, stress.BOUNDS)
    assert not failed, failed
    assert sk["guard"].get("plants_locked", 0) >= 1
    monkeypatch.setattr(D, "LOCK_PLANTS", False)
    _, off = _case(tmp_path / "off", "motions/bandai_walk.usda", name, seed=21)
    assert off["slip_cm"] > 1.0, off["slip_cm"]
    assert row["slip_cm"] < 0.5 * off["slip_cm"], (row["slip_cm"], off["slip_cm"])


def test_a_plant_moved_whole_over_frames_far_from_the_obstacles_is_said(tmp_path):
    """Seed 42's punch with a sphere sweeping past its planted right foot: the foot's
    plant, the whole clip, moves out of the sphere's way as a whole (no slide), and the
    frames long after the sphere has gone move with it. The notes say so, with the move
    the report's plant shift measures (there was no note before)."""
    sk, row = _case(tmp_path, "motions/bandai_punch_left.usda",
                    "bandai_punch_left_foot@123_d6_sweep", seed=42)
    assert row["pen_after_cm"] <= 1.0 and row["slip_cm"] <= 1.0, row
    notes = [n for n in sk["notes"] if " plant from time " in n]
    assert notes, sk["notes"]
    moves = [float(n.split(" moves by ")[1].split(" cm")[0]) for n in notes]
    shift = 100 * sk["metrics"]["plant_shift_m"]["max"]
    assert 20.0 < max(moves) <= shift + 0.1, (moves, shift)
    far = [int(n.split(": ")[1].split(" frames")[0]) for n in notes]
    assert max(far) <= sk["metrics"]["idle_displacement_m"]["frames"]


def test_a_joint_out_of_its_range_of_motion_is_said(tmp_path):
    """Seed 3's Bandai walk with a sphere sweeping past its hand meets every bound, but the
    leg IK, holding the planted feet under a pelvis that turned, leaves a hip beyond the
    clip's range of motion (+30 degrees) by more than 5 degrees, under the guard's
    ``ROM_GUARD_DEG`` (10): the note names the joint with the report's excess (within
    0.05 degree) and the leg IK."""
    sk, row = _case(tmp_path, "motions/bandai_walk.usda", "bandai_walk_hand@143_d7_sweep",
                    seed=3)
    by = sk["metrics"]["plausibility"]["rom_excess_deg"]["by_joint"]
    assert 5.0 < row["rom_deg"] <= K.ROM_GUARD_DEG, row
    failed = _over(row, stress.BOUNDS)
    assert not failed, failed
    notes = [n for n in sk["notes"] if n.startswith("the range of motion is left")]
    assert len(notes) == 1, sk["notes"]
    named = notes[0].split("is left: ")[1].split(" degrees beyond")[0].split(", ")
    said = {n.split(" by ")[0]: float(n.split(" by ")[1]) for n in named}
    worst = max(by, key=by.get)
    assert worst in said and abs(said[worst] - by[worst]) <= 0.05, (said, by)
    assert "leg IK" in notes[0]


def test_a_joint_far_out_of_its_range_of_motion_is_taken_back(tmp_path, monkeypatch):
    """Seed 14's punch with a sphere sweeping past its left knee: the leg IK holds the
    planted right foot under a knee pushed 23 cm aside, and the foot leaves the clip's
    range of motion (+30 degrees) by over 40 degrees (42.5), with every bound met. Beyond
    ``ROM_GUARD_DEG`` that is a broken pose: the guard takes the joint back toward the
    source (``guard.ROM_GUARD``), and the result is cleared with every joint within
    ``ROM_GUARD_DEG`` of that range and none of the defects never allowed (the case then
    steps aside, its idle displacement over 5 mm)."""
    import usdlattice.solve.guard as G

    name = "bandai_punch_left_knee@138_d9_sweep"
    sk, row = _case(tmp_path / "on", "motions/bandai_punch_left.usda", name)
    assert row["rom_deg"] <= K.ROM_GUARD_DEG and row["pen_after_cm"] <= 1.0, row
    never = _over(row, stress.NEVER)
    assert not never, never
    monkeypatch.setattr(G, "ROM_GUARD", False)
    sk0, row0 = _case(tmp_path / "off", "motions/bandai_punch_left.usda", name)
    assert row0["rom_deg"] > 40.0, row0
    by = sk0["metrics"]["plausibility"]["rom_excess_deg"]["by_joint"]
    assert max(by, key=by.get) == "Foot_R", by


def test_a_result_busier_than_its_performer_says_so(tmp_path, monkeypatch):
    """Seed 21's CesiumMan with a sphere sweeping past its right knee: cleared, every
    bound met but the mean acceleration (1.28x the source's, over 1.25x). The notes give
    the ratio the report measures and where the pose moves; the cases that meet every
    bound (above) say nothing of it. (Seed 42's kick with a sweep past its chest was the
    case, 1.26x, until the limits' clamp kept both the range of motion and the twist,
    limits.CLAMP_ROUNDS: it now meets every bound; and this one does with the capped try,
    default.TARGET_CAP, off here.)"""
    from usdlattice.methods import default as _D
    monkeypatch.setattr(_D, "SETTLE", False)   # shown on the run before the low-pass
    monkeypatch.setattr(_D, "SKIN_CARRY", False)   # and before the fades carry the skin's depth
    monkeypatch.setattr(_D, "SWEEP_PUSH", False)   # and the push across the sweep (both meet it)
    from usdlattice.methods import default

    monkeypatch.setattr(default, "TARGET_CAP", 0.0)
    sk, row = _case(tmp_path, "usdskel/CesiumMan.usdz", "CesiumMan_knee_r@36_d5_sweep", seed=21)
    assert row["accel"] > 1.25 and row["pen_after_cm"] <= 1.0, row
    notes = [n for n in sk["notes"] if n.startswith("the motion is busier")]
    assert len(notes) == 1, sk["notes"]
    said = float(notes[0].split("acceleration is ")[1].split("x")[0])
    assert abs(said - row["accel"]) <= 0.005, (said, row["accel"])
    t0, t1 = (float(x) for x in notes[0].split(" from time ")[1].split(" to "))
    assert t0 < 36 <= t1


def test_the_low_pass_of_pops_leaves_no_joint_out_of_range(tmp_path, monkeypatch):
    """Seed 3's punch with a sphere sweeping past its left elbow: the low-pass of pops
    blended the upper arm's rotations, each within the limits, into one 12.4 degrees out
    of the clip's range of motion (+30). The limits once more after it (DEPOP_LIMIT)
    keep it within 1 degree, and every bound is still met."""
    from usdlattice.methods import default as D
    monkeypatch.setattr(D, "SETTLE", False)   # shown on the run before the low-pass

    name = "bandai_punch_left_elbow@197_d5_sweep"
    (tmp_path / "on").mkdir()
    (tmp_path / "off").mkdir()
    sk, row = _case(tmp_path / "on", "motions/bandai_punch_left.usda", name, seed=3)
    failed = _over(row, stress.BOUNDS)
    assert not failed, failed
    assert row["rom_deg"] <= K.ROM_NOTE_DEG, row["rom_deg"]
    monkeypatch.setattr(D, "DEPOP_LIMIT", False)
    import usdlattice.solve.guard as G
    monkeypatch.setattr(G, "ROM_GUARD", False)     # which takes back what is over 10 degrees
    _, off = _case(tmp_path / "off", "motions/bandai_punch_left.usda", name, seed=3)
    assert off["rom_deg"] > 5.0, off["rom_deg"]


def test_a_brisk_detour_moves_fewer_far_frames(tmp_path, monkeypatch):
    """``stress.py --seed 3``: a ball at chest height on the Blender walk's path. The
    detour faded at a quarter of the performer's pace started well before the body came
    near and moved the frames 0.25 m from the ball by 29 mm on average; the brisk detour
    (``default.BRISK_DETOUR``, fades as fast as the speed and acceleration bounds allow)
    is kept and the case meets every bound, with the pace bounds and no defect never
    allowed. (With the brisk detour off, the gentle one with its plants from their mean
    push, ``MEAN_PLANTS``, gets to 9.4 mm, and with every fade brisk, ``BRISK_FADES``, to
    4.9 mm; both are off here too, to show the gentle detour as it was.)"""
    from usdlattice.methods import default

    case = ("usdskel/blender_walk.usda", "blender_walk_ball_on_path@78")
    sk, row = _case(tmp_path, *case, seed=3)
    assert sk["edits"]["kept"].startswith("path_detour_brisk"), sk["edits"]
    _meets_every_bound(row)
    monkeypatch.setattr(default, "BRISK_DETOUR", False)
    monkeypatch.setattr(default, "MEAN_PLANTS", False)  # the gentle detour as it was
    monkeypatch.setattr(default, "BRISK_FADES", False)
    monkeypatch.setattr(default, "BRISKER", False)
    monkeypatch.setattr(default, "HOLD_DROP", False)
    sk_off, off = _off(tmp_path, case, 3)
    assert sk_off["edits"]["kept"].startswith("path_detour"), sk_off["edits"]
    assert off["idle_mm"] > 5.0 and off["idle_mm"] > 3 * row["idle_mm"], (off, row)


def test_plants_in_the_middle_of_a_fade_move_fewer_far_frames(tmp_path, monkeypatch):
    """``stress.py --seed 14``: a still sphere at the Blender walk's right hand, stepped
    around by a brisk detour of 50 cm. Its moved plants took the detour's largest shift
    over each plant, so a plant the fade crosses went where the hip is at its end, and
    the swing into it, 0.25 m and more from the sphere, carried 16-18 cm: idle 5.6 mm.
    Tried once more with each plant starting from its mean push (``default.MEAN_PLANTS``)
    the case keeps that run and meets every bound, no defect never allowed; with the try
    off, idle is over 5 mm. Shown on the swings as they were before ``LONG_SWING_RAMPS``,
    with which the brisk detour alone meets every bound."""
    from usdlattice.methods import default
    from usdlattice.solve import ik

    monkeypatch.setattr(ik, "LONG_SWING_RAMPS", 0.0)
    case = ("usdskel/blender_walk.usda", "blender_walk_hand_r@56_d10_still")
    sk, row = _case(tmp_path, *case, seed=14)
    assert sk["edits"]["kept"].endswith("_mean_plants"), sk["edits"]
    _meets_every_bound(row)
    monkeypatch.setattr(default, "MEAN_PLANTS", False)
    monkeypatch.setattr(default, "BRISKER", False)
    sk_off, off = _off(tmp_path, case, 14)
    assert not sk_off["edits"]["kept"].endswith("_mean_plants"), sk_off["edits"]
    assert off["idle_mm"] > 5.0 > row["idle_mm"], (off, row)


def test_a_detour_with_every_fade_brisk_meets_every_bound(tmp_path, monkeypatch):
    """``stress.py --seed 14``: a ball at chest height on the Bandai walk's path. Its best
    detour, with the plants from their mean push, still moved the frames far from the
    ball by 8.5 mm on average. Tried once more with every fade at the brisk pace
    (``default.BRISK_FADES``: the deformation's, the detour's, the plants' blends and the
    guard's) the case keeps that run and meets every bound, no defect never allowed; with
    the try off, idle is over 5 mm. Shown on the swings as they were before
    ``LONG_SWING_RAMPS``, with which the brisk detour alone meets every bound."""
    from usdlattice.methods import default as _D
    monkeypatch.setattr(_D, "SETTLE", False)   # shown on the run before the low-pass
    from usdlattice.methods import default
    from usdlattice.solve import ik

    monkeypatch.setattr(ik, "LONG_SWING_RAMPS", 0.0)
    case = ("motions/bandai_walk.usda", "bandai_walk_ball_on_path@102")
    sk, row = _case(tmp_path, *case, seed=14)
    assert sk["edits"]["kept"].endswith("_brisk_fades"), sk["edits"]
    _meets_every_bound(row)
    monkeypatch.setattr(default, "BRISK_FADES", False)
    monkeypatch.setattr(default, "BRISKER", False)
    monkeypatch.setattr(default, "HOLD_DROP", False)
    sk_off, off = _off(tmp_path, case, 14)
    assert not sk_off["edits"]["kept"].endswith("_brisk_fades"), sk_off["edits"]
    assert off["idle_mm"] > 5.0 > row["idle_mm"], (off, row)


def test_a_long_swing_carries_its_plant_s_offset_back_at_once(tmp_path, monkeypatch):
    """``stress.py --seed 42``: a still sphere at the CMU walk's right knee, stepped around
    by a 31 cm detour. Its left foot's plant under the detour moved 23 cm as a whole, and
    the foot's next plant comes 0.78 s later: the swing foot carried that
    offset across the whole gap, on frames 0.25 m and more from the sphere, idle 8.3 mm.
    With a long swing's carry lasting one fade at the performer's pace next to the moved
    plant (``LONG_SWING_RAMPS``) the case meets every bound, no defect never allowed;
    with the rule off, idle is over 5 mm."""
    from usdlattice.methods import default as _D
    monkeypatch.setattr(_D, "SETTLE", False)   # shown on the run before the low-pass
    from usdlattice.methods import default
    from usdlattice.solve import ik

    case = ("motions/cmu_02_01_walk.usda", "cmu_02_01_walk_knee_r@95_d6_still")
    sk, row = _case(tmp_path, *case, seed=42)
    assert sk["edits"]["kept"].startswith("path_detour"), sk["edits"]
    _meets_every_bound(row)
    monkeypatch.setattr(ik, "LONG_SWING_RAMPS", 0.0)
    monkeypatch.setattr(default, "BRISKER", False)
    monkeypatch.setattr(default, "HOLD_DROP", False)
    sk_off, off = _off(tmp_path, case, 42)
    assert off["idle_mm"] > 5.0 > row["idle_mm"], (off, row)


def test_a_brisker_detour_meets_every_bound(tmp_path, monkeypatch):
    """``stress.py --seed 42``: the Blender walk into a ball on its path. Every other try
    leaves idle over 5 mm: the best, a brisk detour with its plants from their mean push
    and every fade brisk, gives 5.1 mm (its left foot's plant under the detour moved 16 cm
    as a whole, 8 of its frames 0.25 m and more from the ball). Its fades adding up
    to ``BRISKER_ACCEL_FRAC`` of the performer's largest acceleration instead of
    ``BRISK_ACCEL_FRAC`` (``BRISKER``, the last try) meets every bound, no defect never
    allowed; with the try off, idle is over 5 mm."""
    from usdlattice.methods import default as _D
    monkeypatch.setattr(_D, "SETTLE", False)   # shown on the run before the low-pass
    from usdlattice.methods import default

    case = ("usdskel/blender_walk.usda", "blender_walk_ball_on_path@95")
    sk, row = _case(tmp_path, *case, seed=42)
    assert sk["edits"]["kept"].endswith("_brisker"), sk["edits"]
    _meets_every_bound(row)
    monkeypatch.setattr(default, "BRISKER", False)
    monkeypatch.setattr(default, "HOLD_DROP", False)
    sk_off, off = _off(tmp_path, case, 42)
    assert off["idle_mm"] > 5.0 > row["idle_mm"], (off, row)


def test_a_run_with_its_lattice_targets_capped_meets_every_bound(tmp_path, monkeypatch):
    """``stress.py --seed 21``: a sphere sweeping past CesiumMan's right knee. Every try
    leaves the mean acceleration over 1.25x (1.29x). The best run once more with no lattice
    target's accumulated displacement beyond ``TARGET_CAP`` (1.5) times its window's
    deepest source penetration (the iterations no longer wind the targets up), the last
    try, meets every bound, no defect never allowed; with the try off, the mean
    acceleration is over 1.25x."""
    from usdlattice.methods import default as _D
    monkeypatch.setattr(_D, "SETTLE", False)   # shown on the run before the low-pass
    monkeypatch.setattr(_D, "SKIN_CARRY", False)   # and before the fades carry the skin's depth
    monkeypatch.setattr(_D, "SWEEP_PUSH", False)   # and the push across the sweep (both meet it)
    from usdlattice.methods import default

    case = ("usdskel/CesiumMan.usdz", "CesiumMan_knee_r@36_d5_sweep")
    sk, row = _case(tmp_path, *case, seed=21)
    assert sk["edits"]["kept"].endswith("_capped"), sk["edits"]
    _meets_every_bound(row)
    monkeypatch.setattr(default, "TARGET_CAP", 0.0)
    sk_off, off = _off(tmp_path, case, 21)
    assert off["accel"] > 1.25 >= row["accel"], (off, row)


def test_a_capped_run_that_turns_the_walk_round_is_not_kept(tmp_path, monkeypatch):
    """``stress.py --seed 21``: a sphere sweeping past the CMU walk's hand. Its capped run
    clears it and meets every bound by shoving the pelvis round: its heading turns by over
    90 degrees (174). It is not kept (``HEADING_ROUND_DEG``): the result is the run as it
    stands, its heading within 30 degrees of the source's; with the check off, the capped
    run wins."""
    from usdlattice.methods import default as _D
    monkeypatch.setattr(_D, "SETTLE", False)   # shown on the run before the low-pass
    monkeypatch.setattr(_D, "SWEEP_PUSH", False)   # which meets every bound another way
    case = ("motions/cmu_02_01_walk.usda", "cmu_02_01_walk_hand@66_d10_sweep")
    sk, row = _case(tmp_path, *case, seed=21)
    assert "as_it_stands_capped" in sk["edits"]["faults"], sk["edits"]
    assert not sk["edits"]["kept"].endswith("_capped"), sk["edits"]
    assert row["heading_deg"] < 30.0, row
    monkeypatch.setattr(K, "HEADING_ROUND_DEG", 180.0)
    sk_off, off = _off(tmp_path, case, 21)
    assert sk_off["edits"]["kept"].endswith("_capped"), sk_off["edits"]
    assert off["heading_deg"] > 90.0, off


def test_a_standing_character_lets_its_hips_down_rather_than_move_its_plant(tmp_path,
                                                                             monkeypatch):
    """``stress.py --seed 7``: a sphere sweeping past the left-handed punch's hips. The
    right foot is down for the whole clip; pushed aside, the hips left its reach, so its
    one plant moved 7.1 cm as a whole and every far frame with it (idle 9.7 mm, the one
    bound missed). The last try lets the held hips down to reach it, the knees bending
    (``HOLD_DROP``): the plant stays where the source put it, no plant-move note, every
    bound met, the hips within their 10 cm, every joint within the range of motion (the
    hip was 5.8 degrees beyond it). With the try off, the idle bound is missed again."""
    from usdlattice.methods import default as D

    case = ("motions/bandai_punch_left.usda", "bandai_punch_left_hips@159_d12_sweep")
    sk, row = _case(tmp_path, *case, seed=7)
    _meets_every_bound(row)
    assert sk["edits"]["kept"].endswith("_hips_let_down"), sk["edits"]
    assert row["rom_deg"] <= 1.0, row
    assert not [n for n in sk["notes"] if "Foot_R plant" in n], sk["notes"]
    monkeypatch.setattr(D, "HOLD_DROP", False)
    sk0, off = _off(tmp_path, case, seed=7)
    assert off["idle_mm"] > 5.0 and off["idle_mm"] > 5 * row["idle_mm"], (off, row)
    assert any("Foot_R plant" in n and "moves by" in n for n in sk0["notes"]), sk0["notes"]


def test_a_hip_out_of_its_range_of_motion_lets_the_hips_down(tmp_path, monkeypatch):
    """``stress.py --seed 3``: a still sphere at the Bandai walk's hand. The case meets every
    bound, but under a body that moved the leg IK holds the planted feet with the hips
    5.2 degrees beyond the clip's range of motion (+30 degrees). Where the joint farthest
    out is a leg's hip, the let-down is tried with no bound missed too (``HOLD_DROP_ROM``):
    kept, every bound met and every joint within 1 degree of the range, the hips within
    their 10 cm; with it off, the hip is over 5 degrees out again."""
    from usdlattice.methods import default as D

    case = ("motions/bandai_walk.usda", "bandai_walk_hand@37_d9_still")
    sk, row = _case(tmp_path, *case, seed=3)
    _meets_every_bound(row)
    assert sk["edits"]["kept"].endswith("_hips_let_down"), sk["edits"]
    assert row["rom_deg"] <= 1.0, row
    monkeypatch.setattr(D, "HOLD_DROP_ROM", False)
    sk0, off = _off(tmp_path, case, seed=3)
    assert off["rom_deg"] > 5.0, off
    by = sk0["metrics"]["plausibility"]["rom_excess_deg"]["by_joint"]
    assert max(by, key=by.get).startswith("UpperLeg"), by


def test_a_hand_is_pushed_out_across_a_sweeping_sphere(tmp_path, monkeypatch):
    """``stress.py --seed 11``: a sphere sweeping at 1-2 m/s past the left-handed punch's
    right hand. Pushed out along the line from the sphere's centre, the hand is shoved
    ahead of a sphere that keeps coming: every try leaves frames far from the sphere moved
    (idle 71.5 mm, the one bound missed). Pushed out across the sphere's motion
    (``SWEEP_PUSH``, tried first where the run as it stands has a fault and an obstacle
    moves), it meets every bound with no defect never allowed; with the try off, the idle
    bound is missed by more than five times."""
    from usdlattice.methods import default as D

    case = ("motions/bandai_punch_left.usda", "bandai_punch_left_hand_r@186_d4_sweep")
    sk, row = _case(tmp_path, *case, seed=11)
    assert row["pen_before_cm"] > 1.0
    _meets_every_bound(row)
    assert sk["edits"]["kept"].endswith("_across_sweeps"), sk["edits"]
    monkeypatch.setattr(D, "SWEEP_PUSH", False)
    sk0, off = _off(tmp_path, case, seed=11)
    assert "across" not in sk0["edits"]["kept"], sk0["edits"]
    assert off["idle_mm"] > 5 * 5.0, off
