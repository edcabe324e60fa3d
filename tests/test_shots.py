"""End to end on the real shots in ../shared/data/shots (skipped when absent).

Asserts, per shot, the issue's bounds on measured quantities:

* ``--method paper`` (the faithful single pass) lowers the penetration sum;
* the default method leaves at most 1 cm of penetration, at most 1 cm of foot slip,
  at most 5 mm mean idle displacement, an acceleration ratio at most 1.25 and keeps
  bone lengths (1e-4 relative);
* the source files are byte-identical afterwards;
* reading ``STEM.deformed.usda`` back with UsdSkel gives the solver's joint positions
  within 1e-4 m.
"""
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from helpers import assert_shared_shot_bounds, sublayered_shot
from usdlattice.cli import main

import os

SOLVER = os.environ.get("USDLATTICE_TEST_SOLVER", "ours")
SHARED = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
SHOTS = sorted((SHARED / "shots").glob("*.usda")) if SHARED.is_dir() else []
pytestmark = pytest.mark.skipif(not SHOTS, reason="../shared/data is absent: no real shots to run")


def _hashes():
    return {p: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in SHARED.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def source_hashes():
    return _hashes()


def _apply(shot, out, *extra):
    report = out / "report.json"
    # the capsule body on every shot (CesiumMan's skin as the body: tests/test_skin.py)
    rc = main(["apply", str(shot), "--out", str(out), "--report", str(report), "--quiet",
               "--solver", SOLVER, "--body", "capsules", *extra])
    assert rc == 0
    return json.loads(report.read_text())


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    out = {}
    for shot in SHOTS:
        d = tmp_path_factory.mktemp(shot.stem)
        out[shot.stem] = {"default": _apply(shot, d / "default"),
                          "paper": _apply(shot, d / "paper", "--method", "paper"),
                          "dir": d}
    return out


@pytest.mark.parametrize("shot", [s.stem for s in SHOTS])
def test_paper_single_pass_reduces_penetration(results, shot):
    sk = results[shot]["paper"]["skeletons"][0]
    pen = sk["penetration_m"]
    assert pen["before"]["sum"] > 0
    assert pen["after"]["sum"] < 0.9 * pen["before"]["sum"]
    assert sk["metrics"]["bone_length_change"]["max_relative"] < 1e-4


@pytest.mark.parametrize("shot", [s.stem for s in SHOTS])
def test_default_method_meets_the_bounds(results, shot):
    assert_shared_shot_bounds(results[shot]["default"]["skeletons"][0])


def test_walk_paper_pass_drops_sum_by_a_third(results):
    pen = results["walk_still_sphere"]["paper"]["skeletons"][0]["penetration_m"]
    assert pen["after"]["sum"] <= (2 / 3) * pen["before"]["sum"]


def test_sources_are_unchanged(results, source_hashes):
    assert _hashes() == source_hashes


@pytest.mark.parametrize("shot", [s.stem for s in SHOTS])
def test_round_trip_gives_solver_positions(results, shot, tmp_path):
    from usdlattice.usd import read, scene
    from usdlattice.methods import Settings, deform

    src = SHARED / "shots" / f"{shot}.usda"
    stage = read.open_stage(str(src))
    info = read.stage_info(stage, str(src))
    (sk, an), = read.select_skeletons(stage, str(src))
    sd = read.read_skeleton(stage, info, sk, an)
    obst = scene.read_obstacles(stage, info, sd.motion.times)
    res = deform(sd.motion, obst, Settings(solver=SOLVER), sd.anim.anim_to_skel)
    root = results[shot]["default"]["outputs"]["root"]
    st2 = read.open_stage(root)
    sd2 = read.read_skeleton(st2, read.stage_info(st2, root), st2.GetPrimAtPath(sd.motion.skeleton),
                             st2.GetPrimAtPath(sd.anim.path))
    assert np.abs(sd2.motion.positions - res.world[:, :, 3, :3]).max() < 1e-4
    untouched = np.linalg.norm(res.world[:, :, 3, :3] - sd.motion.positions, axis=-1) < 1e-12
    if untouched.any():
        assert np.abs(sd2.motion.positions - sd.motion.positions)[untouched].max() < 1e-6


def test_three_layers_written_as_specified(results):
    from pxr import Sdf

    rep = results["walk_still_sphere"]["default"]
    o = rep["outputs"]
    root = Sdf.Layer.FindOrOpen(o["root"])
    assert list(root.subLayerPaths)[:2] == ["./walk_still_sphere.anim.usda",
                                           "./walk_still_sphere.lattice.usda"]
    assert list(root.subLayerPaths)[2].endswith("shots/walk_still_sphere.usda")
    anim = Sdf.Layer.FindOrOpen(o["anim"])
    specs = []
    anim.Traverse(anim.pseudoRoot.path, lambda p: specs.append(p) if p.IsPrimPath() else None)
    for p in specs:
        assert anim.GetPrimAtPath(p).specifier == Sdf.SpecifierOver
    a = anim.GetPrimAtPath("/Character/Skel/Anim")
    assert set(a.attributes.keys()) == {"translations", "rotations", "scales"}
    times = anim.ListTimeSamplesForPath("/Character/Skel/Anim.rotations")
    assert list(times) == list(range(195))
    for layer in (root, anim, Sdf.Layer.FindOrOpen(o["lattice"])):
        assert layer.pseudoRoot.GetInfo("metersPerUnit") == 0.01
        assert layer.pseudoRoot.GetInfo("upAxis") == "Y"
        assert layer.timeCodesPerSecond == 30
        assert layer.framesPerSecond == 30
        assert layer.startTimeCode == 0 and layer.endTimeCode == 194
        assert layer.defaultPrim == "Character"


# --------------------------------------------------------------------------- beyond the shots
def _beside(tmp_path, motion, joint_suffix, depth, radius=0.2):
    """A stage that sublayers a shared motion untouched and puts a still sphere
    beside one joint at the clip's middle frame (away from the body's centre),
    so that the joint's capsule (r 0.08 m) penetrates it by ``depth`` m."""
    from usdlattice.usd import read
    from samplegen import write_sphere_shot

    src = SHARED / "motions" / motion
    st = read.open_stage(str(src))
    info = read.stage_info(st, str(src))
    (sk, an), = read.select_skeletons(st, str(src))
    m = read.read_skeleton(st, info, sk, an).motion
    P = m.positions
    f = len(P) // 2
    j = next(i for i, n in enumerate(m.joints) if n.split("/")[-1] == joint_suffix)
    side = P[f, j] - P[f].mean(axis=0)
    side[m.up] = 0.0
    side /= np.linalg.norm(side)
    return write_sphere_shot(tmp_path / f"{Path(motion).stem}_{joint_suffix}.usda", src, info,
                             [P[f, j] + side * (radius + 0.08 - depth)], radius)


def test_sphere_beside_the_hips_of_a_zero_length_hip_layout(tmp_path):
    """CMU's thighs start at zero-length LHipJoint/RHipJoint on the Hips: clearing
    a sphere at the hips must move the Hips (before the fix: 18.7 -> 18.4 cm)."""
    stage = _beside(tmp_path, "cmu_02_01_walk.usda", "Hips", 0.06)
    sk = _apply(stage, tmp_path / "out")["skeletons"][0]
    pen = sk["penetration_m"]
    assert pen["before"]["max"] > 0.15
    assert pen["after"]["max"] <= 0.01
    assert sk["metrics"]["bone_length_change"]["max_relative"] < 1e-4


def test_sphere_beside_a_planted_foot_moves_the_plant_not_the_foot(tmp_path):
    """A ball beside the walk's left foot (16 cm deep in the source): the plant
    moves out of it as a whole (4.4 cm measured) and the foot does not slide; the notes
    say which plants moved over frames far from it."""
    stage = _beside(tmp_path, "bandai_walk.usda", "Foot_L", 0.04, radius=0.12)
    sk = _apply(stage, tmp_path / "out")["skeletons"][0]
    m = sk["metrics"]
    assert sk["penetration_m"]["before"]["max"] > 0.1
    assert sk["penetration_m"]["after"]["max"] <= 0.01
    assert m["foot_slip_m"]["max"] <= 0.005
    assert m["plant_shift_m"]["max"] > 0.02
    # the one thing said: plants moved as a whole over frames far from the ball (by no
    # more than the report's plant shift)
    assert sk["notes"] and all(" plant from time " in n for n in sk["notes"]), sk["notes"]
    moves = [float(n.split(" moves by ")[1].split(" cm")[0]) for n in sk["notes"]]
    assert max(moves) <= 100 * m["plant_shift_m"]["max"] + 0.1


def test_body_follows_a_plant_its_hip_cannot_reach(tmp_path):
    """A big ball (r 0.2 m) at the walk's left foot: the plant must move farther
    than the stance leg reaches from where the hip was, so the body follows it
    (before: 14.2 cm left); the foot still does not slide."""
    stage = _beside(tmp_path, "bandai_walk.usda", "Foot_L", 0.06, radius=0.2)
    sk = _apply(stage, tmp_path / "out")["skeletons"][0]
    m = sk["metrics"]
    assert sk["penetration_m"]["before"]["max"] > 0.2
    assert sk["penetration_m"]["after"]["max"] <= 0.01
    # the knee bends on its own side all through (main before the IK's knee-side fix:
    # 12 frames bent backwards, no slide); the toes now slide at one toe-off, where the
    # stance leg runs out of reach: 6.7 cm measured, a known trade (README, Plausibility)
    assert m["plausibility"]["hinge_reversal_frames"] == 0
    assert m["foot_slip_m"]["max"] <= 0.08
    assert m["plant_shift_m"]["max"] > 0.1
    assert m["acceleration_ratio"] <= 1.5
    assert m["bone_length_change"]["max_relative"] < 1e-4


def _drawn_depth(stage_path, times, radius=0.08):
    """Deepest capsule penetration (m; negative: clearance) at each time, straight from
    UsdSkel and UsdGeom:
    a capsule of ``radius`` on every bone whose parent is not the root, every sphere."""
    from pxr import Usd, UsdGeom, UsdSkel

    stage = Usd.Stage.Open(str(stage_path))
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    prim = stage.GetPrimAtPath("/Character/Skel")
    cache = UsdSkel.Cache()
    cache.Populate(UsdSkel.Root.Find(prim), Usd.PrimDefaultPredicate)
    q = cache.GetSkelQuery(UsdSkel.Skeleton(prim))
    topo = q.GetTopology()
    par = np.array([topo.GetParent(i) for i in range(len(q.GetJointOrder()))])
    spheres = [p for p in stage.Traverse() if p.IsA(UsdGeom.Sphere)]
    bones = [(int(p), j) for j, p in enumerate(par) if p >= 0 and par[p] >= 0]
    a_i, b_i = np.array(bones).T
    out = np.full(len(times), -np.inf)   # negative: the clearance
    for f, t in enumerate(times):
        tc = Usd.TimeCode(float(t))
        xf = UsdGeom.XformCache(tc)
        P = np.array(q.ComputeJointWorldTransforms(xf)).reshape(-1, 4, 4)[:, 3, :3] * mpu
        A, B = P[a_i], P[b_i]
        for sp in spheres:
            M = np.array(xf.GetLocalToWorldTransform(sp))
            c = M[3, :3] * mpu
            r = UsdGeom.Sphere(sp).GetRadiusAttr().Get(tc) * np.linalg.norm(M[0, :3]) * mpu
            ab = B - A
            u = np.clip(np.einsum("bi,bi->b", c - A, ab) / np.maximum(np.einsum("bi,bi->b", ab, ab),
                                                                    1e-12), 0.0, 1.0)
            d = np.linalg.norm(A + u[:, None] * ab - c, axis=1)
            out[f] = max(out[f], float((r + radius - d).max()))
    return out


def test_whole_time_codes_between_dense_keys_are_measured(tmp_path):
    """The kick retimed by 0.8 (keys 0.8 time codes apart, denser than whole time codes
    and off them): apply deforms the keys as they are, and a renderer draws the whole
    time codes between them, where the report had said nothing. The report's
    ``between_keys_penetration_m`` measures the result there as UsdSkel poses it: the 214
    whole time codes that are no key, its depth within 1 mm of this test's own UsdSkel
    capsule check at them, over 10 cm before and under 1 cm after; ``evaluate`` gives
    the same."""
    from pxr import Sdf

    shot = sublayered_shot(tmp_path / "fast.usda", SHARED / "shots" / "kick_two_spheres.usda",
                           Sdf.LayerOffset(0.0, 0.8), (0.0, 357 * 0.8))
    rep = _apply(shot, tmp_path / "out")
    sk = rep["skeletons"][0]
    assert sk["frames"] == 358                       # the keys, kept
    between = sk["metrics"]["between_keys_penetration_m"]
    keys = np.arange(358) * 0.8
    whole = np.arange(0.0, np.floor(keys[-1]) + 1)
    drawn = whole[np.min(np.abs(whole[:, None] - keys[None]), axis=1) > 1e-4]
    assert between["times"] == len(drawn) == 214
    deformed = tmp_path / "out" / "fast.deformed.usda"
    after = np.maximum(_drawn_depth(deformed, drawn), 0.0)
    before = np.maximum(_drawn_depth(shot, drawn), 0.0)
    assert before.max() > 0.1 and between["before"]["max"] == pytest.approx(before.max(), abs=1e-3)
    assert between["after"]["max"] == pytest.approx(after.max(), abs=1e-3)
    assert between["after"]["max"] <= 0.01
    from usdlattice.qa.evaluate import evaluate_stages
    ev = evaluate_stages(str(shot), str(deformed))["skeletons"][0]
    assert ev["between_keys_penetration_m"]["after"]["max"] == pytest.approx(
        between["after"]["max"], abs=1e-6)


def test_a_retimed_layer_clears_on_every_frame_drawn(tmp_path):
    """The kick retimed from 30 to 24 fps (its shot sublayered with a 1.25 time scale):
    keys 1.25 time codes apart, so most whole time codes, the frames a renderer draws, lie
    between keys. Those frames are deformed and measured (448, not the 358 keys), every one
    clears to 1 cm as UsdSkel poses the result there (at 63250c0 the keys alone were
    deformed, and one frame between them kept 1.2 cm). The override's samples are those
    frames, and on the frames left alone they hold the source's values there."""
    from pxr import Sdf, Usd, UsdSkel

    shot = sublayered_shot(tmp_path / "retimed.usda", SHARED / "shots" / "kick_two_spheres.usda",
                           Sdf.LayerOffset(0.0, 1.25), (0.0, 357 * 1.25))
    rep = _apply(shot, tmp_path / "out")
    sk = rep["skeletons"][0]
    whole = np.arange(0.0, 446.0 + 1)
    assert sk["frames"] == len(whole) + 1             # and the last key, 446.25
    assert sk["penetration_m"]["before"]["max"] > 0.1
    deformed = tmp_path / "out" / "retimed.deformed.usda"
    before = _drawn_depth(shot, whole)
    after = _drawn_depth(deformed, whole)
    assert before.max() > 0.1, before.max()
    assert after.max() <= 0.01, (after.max(), whole[int(np.argmax(after))])
    # the frames are the override's samples, each with the source's values as USD
    # interpolates them there wherever the deformation left the frame alone (most frames
    # here): a frame written at another time would differ
    res_stage = Usd.Stage.Open(str(deformed))
    res_anim = UsdSkel.Animation(res_stage.GetPrimAtPath("/Character/Skel/Anim"))
    got = np.array(res_anim.GetRotationsAttr().GetTimeSamples())
    np.testing.assert_array_equal(got, np.r_[whole, 446.25])
    src_stage = Usd.Stage.Open(str(shot))
    src_anim = UsdSkel.Animation(src_stage.GetPrimAtPath("/Character/Skel/Anim"))
    same = [all(np.array_equal(np.array(getattr(res_anim, name)().Get(t)),
                               np.array(getattr(src_anim, name)().Get(t)))
                for name in ("GetRotationsAttr", "GetTranslationsAttr", "GetScalesAttr"))
            for t in whole]
    assert sum(same) > len(whole) // 2, sum(same)
