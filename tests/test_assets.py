"""Real assets of any layout (issue 13, parts 1 and 3), read in place from ../shared/data.

* Every file under ``usdskel/`` and ``motions/`` with an animation reads without error
  or warning, as UsdSkel composes it (lbs.usda too: no metersPerUnit authored), and
  the facts the README's Assets table states (``scripts/assets_table.py``) hold.
* A DCC export runs end to end: a shot over ``usdskel/blender_walk.usda`` (Blender 5.0.1:
  no SkelRoot, Z-up, meters, time codes 1-195 at 24 per second, time-sampled xformOps
  above the Skeleton) with the shared walk shot's sphere, in the export's frame, meets
  the bounds tests/test_shots.py asserts for the shared shots.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

import stagebuilder as sb
from helpers import assert_shared_shot_bounds, requires_shared
from usdlattice.usd import read, scene
from usdlattice.cli import main
import assets_table  # scripts/, on sys.path by tests/conftest.py

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ["usdskel/CesiumMan.usdz", "usdskel/RiggedFigure.usdz", "usdskel/blender_walk.usda",
          "usdskel/lbs.usda", "usdskel/lbs.baked.usda", "motions/bandai_walk.usda",
          "motions/bandai_punch_left.usda", "motions/bandai_kick_spin.usda",
          "motions/cmu_02_01_walk.usda"]
#: (metersPerUnit, authored?, upAxis, timeCodesPerSecond, first and last time code, joints,
#: skinned meshes), as the README's Assets table states them
FACTS = {
    "usdskel/CesiumMan.usdz": (1.0, True, "Y", 24.0, (1, 48), 19, 1),
    "usdskel/RiggedFigure.usdz": (1.0, True, "Y", 24.0, (0, 30), 19, 1),
    "usdskel/blender_walk.usda": (1.0, True, "Z", 24.0, (1, 195), 22, 0),
    "usdskel/lbs.usda": (0.01, False, "Y", 24.0, (1, 30), 3, 7),
    "usdskel/lbs.baked.usda": (0.01, False, "Y", 24.0, (1, 30), 3, 0),
    "motions/bandai_walk.usda": (0.01, True, "Y", 30.0, (0, 194), 22, 0),
    "motions/bandai_punch_left.usda": (0.01, True, "Y", 30.0, (0, 223), 22, 0),
    "motions/bandai_kick_spin.usda": (0.01, True, "Y", 30.0, (0, 357), 22, 0),
    "motions/cmu_02_01_walk.usda": (0.056444, True, "Y", 120.005, (0, 342), 31, 0),
}


def _shared_every(name):
    return sb.need_shared(*name.split("/"))


@pytest.mark.parametrize("name", [pytest.param(n, marks=_shared_every(n)) for n in ASSETS])
def test_every_shared_asset_reads_as_usdskel_composes_it(name):
    path = sb.shared(*name.split("/"))
    stage = read.open_stage(str(path))
    info = read.stage_info(stage, str(path))
    (sk, an), = read.select_skeletons(stage, str(path))
    warnings = []
    sd = read.read_skeleton(stage, info, sk, an, warn=warnings.append)
    assert warnings == []  # within the precision of the values' types
    assert sd.anim.type_names == {"translations": "float3[]", "rotations": "quatf[]",
                                  "scales": "half3[]"}
    keys = sb.usd_joint_world(str(path), sd.motion.skeleton)[1]
    # the keys, and the frames between keys farther apart than a frame (RiggedFigure's two)
    np.testing.assert_array_equal(sd.motion.times, read.frame_times(keys, info.tcps / info.fps))
    assert np.isin(keys, sd.motion.times).all()
    W, times = sb.usd_joint_world(str(path), sd.motion.skeleton, sd.motion.times)
    np.testing.assert_allclose(sd.motion.world[..., 3, :3], W[..., 3, :3] * info.meters_per_unit,
                               rtol=0, atol=1e-9)


@pytest.mark.parametrize("name", [pytest.param(n, marks=_shared_every(n)) for n in ASSETS])
def test_assets_table_facts(name):
    row = assets_table.describe(sb.shared(*name.split("/")))
    mpu, authored, up, tcps, (t0, t1), joints, meshes = FACTS[name]
    assert row["metersPerUnit"] == pytest.approx(mpu, rel=1e-12)
    assert row["metersPerUnit_authored"] is authored
    assert (row["upAxis"], row["timeCodesPerSecond"]) == (up, tcps)
    assert row["times"] == [t0, t1] and row["joints"] == joints
    assert row["skinned_meshes"] == meshes
    # the values compose to UsdSkel's transforms within float arithmetic (1e-6 of their size)
    assert row["mismatch_rel"] < 2e-6 and row["read_warnings"] == []


@sb.need_shared("usdskel", "blender_walk.usda")
def test_blender_export_layout_is_what_the_readme_says():
    row = assets_table.describe(sb.shared("usdskel", "blender_walk.usda"))
    assert row["skel_root"] is False and row["xform_above"] == "time-sampled"
    assert row["obstacles"] == 0


@sb.need_shared("usdskel", "blender_walk.usda")
@sb.need_shared("motions", "bandai_walk.usda")
def test_blender_export_is_the_bandai_walk():
    """Blender's BVH import (scale 0.01) and USD export kept the motion: the same joint
    positions as the Bandai walk in cm/Y-up, to 2e-6 m (measured), once Y-up is Z-up."""
    def positions(p):
        stage = read.open_stage(str(p))
        (sk, an), = read.select_skeletons(stage, str(p))
        return read.read_skeleton(stage, read.stage_info(stage, str(p)), sk, an).motion

    b = positions(sb.shared("usdskel", "blender_walk.usda"))
    w = positions(sb.shared("motions", "bandai_walk.usda"))
    np.testing.assert_array_equal(b.times, w.times + 1.0)
    assert [j.split("/")[-1] for j in b.joints] == [j.split("/")[-1] for j in w.joints]
    P = w.positions
    np.testing.assert_allclose(b.positions, np.stack([P[..., 0], -P[..., 2], P[..., 1]], -1),
                               rtol=0, atol=1e-5)
    assert b.up == 2 and b.tcps == 24.0


# --------------------------------------------------------------------------- the DCC shot
def _hashes():
    return {p: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sb.SHARED.rglob("*") if p.is_file()}


@pytest.fixture(scope="module")
def blender_shot(tmp_path_factory):
    """The Blender walk with the shared walk shot's sphere, default and paper methods."""
    if not sb.shared("usdskel", "blender_walk.usda").exists():
        pytest.skip("real test data ../shared/data/usdskel/blender_walk.usda not found")
    before = _hashes()
    d = tmp_path_factory.mktemp("blender_walk")
    shot = assets_table.write_blender_walk_shot(d, sb.SHARED)
    out = {"shot": shot, "dir": d, "hashes": before}
    for method in ("default", "paper"):
        report = d / f"{method}.json"
        rc = main(["apply", str(shot), "--out", str(d / method), "--report", str(report),
                   "--quiet", "--method", method])
        assert rc == 0
        out[method] = json.loads(report.read_text())
    return out


def test_blender_shot_is_the_shared_walk_shot_in_blender_units(blender_shot):
    """The sphere is where the shared walk shot has it: the source penetrates it as
    deeply (9.1 cm, 17 frames) although the clip is in meters, Z-up, from time 1."""
    from pxr import Sdf

    layer = Sdf.Layer.FindOrOpen(str(blender_shot["shot"]))
    assert layer.pseudoRoot.GetInfo("metersPerUnit") == 1.0
    assert layer.pseudoRoot.GetInfo("upAxis") == "Z"
    assert layer.timeCodesPerSecond == 24 and layer.startTimeCode == 1
    pen = blender_shot["default"]["skeletons"][0]["penetration_m"]["before"]
    if sb.shared("shots", "walk_still_sphere.usda").exists():
        d = blender_shot["dir"] / "shared"
        assert main(["apply", str(sb.shared("shots", "walk_still_sphere.usda")), "--out", str(d),
                     "--report", str(d / "r.json"), "--quiet"]) == 0
        ref = json.loads((d / "r.json").read_text())["skeletons"][0]["penetration_m"]["before"]
        assert pen["max"] == pytest.approx(ref["max"], abs=1e-4)
        assert pen["frames"] == ref["frames"]
    assert 0.08 < pen["max"] < 0.10 and pen["frames"] == 17


def test_blender_shot_meets_the_shared_shots_bounds(blender_shot):
    sk = blender_shot["default"]["skeletons"][0]
    assert sk["frames"] == 195 and sk["joints"] == 22
    assert_shared_shot_bounds(sk)
    paper = blender_shot["paper"]["skeletons"][0]
    assert paper["penetration_m"]["after"]["sum"] < 0.9 * paper["penetration_m"]["before"]["sum"]
    assert paper["metrics"]["bone_length_change"]["max_relative"] < 1e-4


def test_blender_shot_leaves_the_sources_unchanged(blender_shot):
    assert _hashes() == blender_shot["hashes"]


def test_blender_shot_reads_back_as_the_solver_left_it(blender_shot):
    """STEM.deformed.usda read back with UsdSkel gives the solver's joints (1e-4 m); the
    written layers keep the export's units, axis and time codes."""
    from pxr import Sdf

    from usdlattice.methods import Settings, deform

    shot = blender_shot["shot"]
    stage = read.open_stage(str(shot))
    info = read.stage_info(stage, str(shot))
    (sk, an), = read.select_skeletons(stage, str(shot))
    sd = read.read_skeleton(stage, info, sk, an)
    res = deform(sd.motion, scene.read_obstacles(stage, info, sd.motion.times), Settings(),
                 sd.anim.anim_to_skel, None)
    root = blender_shot["default"]["outputs"]["root"]
    st2 = read.open_stage(root)
    sd2 = read.read_skeleton(st2, read.stage_info(st2, root),
                             st2.GetPrimAtPath(sd.motion.skeleton), st2.GetPrimAtPath(sd.anim.path))
    assert np.abs(sd2.motion.positions - res.world[:, :, 3, :3]).max() < 1e-4
    np.testing.assert_array_equal(sd2.motion.times, np.arange(1.0, 196.0))
    anim = Sdf.Layer.FindOrOpen(blender_shot["default"]["outputs"]["anim"])
    assert anim.pseudoRoot.GetInfo("upAxis") == "Z"
    assert anim.pseudoRoot.GetInfo("metersPerUnit") == 1.0
    assert anim.timeCodesPerSecond == 24
    assert list(anim.ListTimeSamplesForPath(f"{sd.anim.path}.rotations")) == \
        list(np.arange(1.0, 196.0))


# --------------------------------------------------------------------------- a production rig
def _big_rig(path: Path) -> list:
    """The Bandai walk with 150 more joints, as a production rig has them: five 3-joint
    fingers on each hand, 120 face joints under the head, each animated with its rest
    transform. Returns the added joints' paths."""
    from pxr import Gf, Sdf, Usd, UsdSkel, Vt

    src = ROOT / ".." / "shared" / "data" / "motions" / "bandai_walk.usda"
    layer = Sdf.Layer.CreateNew(str(path))
    layer.TransferContent(Sdf.Layer.FindOrOpen(str(src)))
    layer.Save()
    st = Usd.Stage.Open(str(path))
    skel = UsdSkel.Skeleton(st.GetPrimAtPath("/Character/Skel"))
    anim = next(UsdSkel.Animation(p) for p in st.Traverse() if p.IsA(UsdSkel.Animation))
    joints = list(skel.GetJointsAttr().Get())
    named = {j.split("/")[-1].lower(): j for j in joints}
    new, local = [], []
    for hand, side in ((named["hand_l"], 1.0), (named["hand_r"], -1.0)):
        for f in range(5):
            parent = hand
            for k in range(3):
                parent = f"{parent}/F{f}_{k}"
                new.append(parent)
                local.append((side * (4.0 if k == 0 else 2.5), 1.6 - 0.8 * f if k == 0 else 0.0, 0.0))
    for i in range(120):
        a = 2 * np.pi * i / 120
        new.append(f"{named['head']}/Face{i}")
        local.append((6 * np.cos(a), 4 + 3 * np.sin(3 * a), 8 * np.sin(a)))
    rest = list(skel.GetRestTransformsAttr().Get())
    bind = list(skel.GetBindTransformsAttr().Get())
    world = dict(zip(joints, bind))
    for name, t in zip(new, local):
        m = Gf.Matrix4d(1.0)
        m.SetTranslateOnly(Gf.Vec3d(*t))
        world[name] = m * world[name.rsplit("/", 1)[0]]
        rest.append(m)
        bind.append(world[name])
    skel.GetJointsAttr().Set(Vt.TokenArray(joints + new))
    skel.GetRestTransformsAttr().Set(Vt.Matrix4dArray(rest))
    skel.GetBindTransformsAttr().Set(Vt.Matrix4dArray(bind))
    anim.GetJointsAttr().Set(Vt.TokenArray(list(anim.GetJointsAttr().Get()) + new))
    for attr, extra in ((anim.GetTranslationsAttr(), [Gf.Vec3f(*t) for t in local]),
                        (anim.GetRotationsAttr(), [Gf.Quatf(1, 0, 0, 0)] * len(new)),
                        (anim.GetScalesAttr(), [Gf.Vec3h(1, 1, 1)] * len(new))):
        for tc in attr.GetTimeSamples() or [Usd.TimeCode.Default()]:
            v = attr.Get(tc)
            attr.Set(type(v)(list(v) + extra), tc)
    st.GetRootLayer().Save()
    return new


@requires_shared()
def test_a_rig_with_fingers_and_a_face_clears_like_the_bare_skeleton(tmp_path):
    """Held-out skeleton layouts have many more joints than the mocap: the shared walk
    shot over the walk with 150 finger and face joints added (172 in all) meets the shared
    shots' bounds, its knees and elbows keep their side, no twist over 30 degrees, and the
    face joints are written with their local transforms unchanged."""
    from pxr import Usd, UsdSkel

    motion = tmp_path / "walk_rig.usda"
    added = _big_rig(motion)
    shot = tmp_path / "walk_rig_shot.usda"
    shot.write_text((ROOT / ".." / "shared" / "data" / "shots" / "walk_still_sphere.usda")
                    .read_text().replace("@../motions/bandai_walk.usda@", f"@{motion}@"))
    rep = tmp_path / "r.json"
    assert main(["apply", str(shot), "--out", str(tmp_path / "out"), "--report", str(rep),
                 "--quiet"]) == 0
    sk = json.loads(rep.read_text())["skeletons"][0]
    assert sk["joints"] == 172
    assert_shared_shot_bounds(sk)
    pl = sk["metrics"]["plausibility"]
    assert pl["hinge_reversal_frames"] == 0 and pl["twist_change_deg"]["max"] <= 30.0
    res = Usd.Stage.Open(str(tmp_path / "out" / "walk_rig_shot.deformed.usda"))
    anim = UsdSkel.Animation(res.GetPrimAtPath("/Character/Skel/Anim"))
    names = list(anim.GetJointsAttr().Get())
    face = [names.index(j) for j in added if "/Face" in j]
    src_stage = Usd.Stage.Open(str(motion))
    src = UsdSkel.Animation(src_stage.GetPrimAtPath("/Character/Skel/Anim"))
    for tc in anim.GetRotationsAttr().GetTimeSamples()[::20]:
        for get in ("GetRotationsAttr", "GetTranslationsAttr"):
            a = np.array(getattr(anim, get)().Get(tc))[face]
            b = np.array(getattr(src, get)().Get(tc))[face]
            assert np.array_equal(a, b)


@requires_shared()
def test_a_character_5_km_from_the_origin_gets_the_same_joints(tmp_path):
    """Sets are laid out far from the origin: the shared walk shot referenced under an
    Xform 5 km away (character and sphere together) gives the origin's joints, moved."""
    from helpers import read_world

    shot = ROOT / ".." / "shared" / "data" / "shots" / "walk_still_sphere.usda"
    far = tmp_path / "far.usda"
    head = shot.read_text().split(")", 1)[0] + ")"
    head = head.split("subLayers")[0] + head[head.index("timeCodesPerSecond"):]
    far.write_text(head.replace('defaultPrim = "Character"', 'defaultPrim = "World"') + f'''

def Xform "World"
{{
    double3 xformOp:translate = (500000, 0, -300000)
    uniform token[] xformOpOrder = ["xformOp:translate"]

    def "Character" (prepend references = @{shot.resolve()}@</Character>)
    {{
    }}

    def "Obstacles" (prepend references = @{shot.resolve()}@</Obstacles>)
    {{
    }}
}}
''')
    for stage, out in ((shot, "near"), (far, "far")):
        assert main(["apply", str(stage), "--out", str(tmp_path / out), "--quiet"]) == 0
    P0, _, _ = read_world(tmp_path / "near" / "walk_still_sphere.deformed.usda")
    P1, _, _ = read_world(tmp_path / "far" / "far.deformed.usda", "/World/Character/Skel")
    assert np.abs(P0 - read_world(shot)[0]).max() > 0.05          # the walk was deformed
    assert np.abs(P1 - [5000.0, 0.0, -3000.0] - P0).max() < 1e-6
