"""Tests of the procedural humanoid and the bundled sample stages.

Everything here is measured from the USD stages themselves (``UsdSkel.Cache``
and ``SkeletonQuery.ComputeJointWorldTransforms``), in meters, with capsules of
radius 0.08 m around the parent-child bones (zero-length bones skipped).
"""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pxr = pytest.importorskip("pxr")
from pxr import Usd, UsdGeom, UsdSkel  # noqa: E402

import samplegen as samples  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"
BODY_RADIUS = 0.08
PEN_EPS = 0.005  # a frame counts as penetrating when deeper than this (m)


# --------------------------------------------------------------------------
# Helpers: read stages back in meters
# --------------------------------------------------------------------------

def stage_times(stage) -> np.ndarray:
    """Integer time codes from start to end, ``(F,) float``."""
    return np.arange(stage.GetStartTimeCode(), stage.GetEndTimeCode() + 0.5)


def skeleton_world(stage, skel_path: str, times) -> tuple:
    """Joint world positions in meters.

    Returns
    -------
    P : (F,J,3) float
    parents : (J,) int
    joints : list of str
    """
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    skel_prim = stage.GetPrimAtPath(skel_path)
    root = UsdSkel.Root.Find(skel_prim)
    cache = UsdSkel.Cache()
    cache.Populate(root, Usd.PrimDefaultPredicate)
    query = cache.GetSkelQuery(UsdSkel.Skeleton(skel_prim))
    P = []
    for t in times:
        W = np.array(query.ComputeJointWorldTransforms(UsdGeom.XformCache(Usd.TimeCode(float(t)))))
        P.append(W[:, 3, :3] * mpu)
    topo = query.GetTopology()
    parents = np.array([topo.GetParent(j) for j in range(topo.GetNumJoints())])
    joints = list(query.GetJointOrder())
    return np.array(P), parents, joints


def sphere_world(stage, path: str, times) -> tuple:
    """Sphere centres ``(F,3)`` and radii ``(F,)`` in meters."""
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    sph = UsdGeom.Sphere(stage.GetPrimAtPath(path))
    C, R = [], []
    for t in times:
        M = np.array(UsdGeom.XformCache(Usd.TimeCode(float(t))).GetLocalToWorldTransform(sph.GetPrim()))
        C.append(M[3, :3] * mpu)
        R.append(sph.GetRadiusAttr().Get(Usd.TimeCode(float(t))) * mpu * np.linalg.norm(M[0, :3]))
    return np.array(C), np.array(R)


def bones(P: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Parent-child pairs with non-zero length, ``(B,2) int``."""
    pairs = [(p, j) for j, p in enumerate(parents) if p >= 0]
    return np.array([(p, j) for p, j in pairs
                     if np.linalg.norm(P[0, j] - P[0, p]) > 1e-4])


def point_segment_distance(x, a, b) -> np.ndarray:
    """Distances from points ``x (...,3)`` to segments ``a, b (...,3)``, ``(...)``."""
    ab = b - a
    t = np.clip(np.sum((x - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-300), 0.0, 1.0)
    return np.linalg.norm(x - (a + t[..., None] * ab), axis=-1)


def sphere_penetration(P, parents, centers, radii) -> np.ndarray:
    """Deepest capsule/sphere penetration per frame, ``(F,) float`` (m, <= 0 when apart)."""
    B = bones(P, parents)
    a, b = P[:, B[:, 0]], P[:, B[:, 1]]                       # (F,B,3)
    d = point_segment_distance(centers[:, None, :], a, b)      # (F,B)
    return np.max(radii[:, None] + BODY_RADIUS - d, axis=1)


def capsule_penetration(P1, par1, P2, par2, samples_per_bone=41) -> np.ndarray:
    """Deepest penetration between two bodies' capsules per frame, ``(F,) float``.

    Segment-segment distances are approximated by sampling points along the
    first body's bones (spacing < 1.1 cm).
    """
    B1, B2 = bones(P1, par1), bones(P2, par2)
    s = np.linspace(0.0, 1.0, samples_per_bone)
    a1, b1 = P1[:, B1[:, 0]], P1[:, B1[:, 1]]                  # (F,B1,3)
    pts = a1[:, :, None] + s[None, None, :, None] * (b1 - a1)[:, :, None]  # (F,B1,S,3)
    pts = pts.reshape(pts.shape[0], -1, 3)
    a2, b2 = P2[:, B2[:, 0]], P2[:, B2[:, 1]]                  # (F,B2,3)
    d = point_segment_distance(pts[:, :, None], a2[:, None], b2[:, None])  # (F,N,B2)
    return 2 * BODY_RADIUS - d.reshape(d.shape[0], -1).min(axis=1)


def measure(name: str, directory: Path = SAMPLES) -> dict:
    """Penetration depth per frame per obstacle of a bundled sample: ``{label: (F,) float}``."""
    stage = Usd.Stage.Open(str(directory / (name + ".usda")))
    times = stage_times(stage)
    out = {}
    if name == "attack_two_characters":
        Pa, pa, _ = skeleton_world(stage, "/Attacker/Skel", times)
        Pd, pd, _ = skeleton_world(stage, "/Defender/Skel", times)
        out["Attacker-Defender"] = capsule_penetration(Pa, pa, Pd, pd)
        return out
    P, parents, _ = skeleton_world(stage, "/Character/Skel", times)
    for prim in stage.GetPrimAtPath("/Obstacles").GetChildren():
        C, R = sphere_world(stage, str(prim.GetPath()), times)
        out[prim.GetName()] = sphere_penetration(P, parents, C, R)
    return out


# --------------------------------------------------------------------------
# Bundled samples
# --------------------------------------------------------------------------

#: Expected (min, max) penetrating frame count and (min, max) deepest penetration (m).
EXPECTED = {
    "walk_still_sphere": {"Ball": ((10, 25), (0.05, 0.10))},
    "twist_two_spheres": {"BallA": ((8, 30), (0.03, 0.15)), "BallB": ((8, 30), (0.03, 0.15))},
    "punch_moving_sphere": {"Ball": ((4, 20), (0.03, 0.15))},
    "attack_two_characters": {"Attacker-Defender": ((4, 20), (0.03, 0.12))},
}


@pytest.mark.parametrize("name", samples.SAMPLE_NAMES)
def test_sample_penetrations(name):
    depths = measure(name)
    assert set(depths) == set(EXPECTED[name])
    for label, d in depths.items():
        (nlo, nhi), (dlo, dhi) = EXPECTED[name][label]
        n = int(np.sum(d > PEN_EPS))
        assert nlo <= n <= nhi, (name, label, n)
        assert dlo <= d.max() <= dhi, (name, label, d.max())
        # The motion starts collision-free, so the tool has something to fix later on.
        assert d[0] <= 0.0, (name, label, d[0])


@pytest.mark.parametrize("name", samples.SAMPLE_NAMES)
def test_sample_files_small(name):
    assert (SAMPLES / (name + ".usda")).stat().st_size < 300 * 1024


def test_sample_stage_metadata():
    expect = {"walk_still_sphere": (0.01, "Y", 30.0, 90),
              "twist_two_spheres": (1.0, "Z", 30.0, 90),
              "punch_moving_sphere": (1.0, "Y", 24.0, 60),
              "attack_two_characters": (1.0, "Y", 30.0, 75)}
    for name, (mpu, up, fps, frames) in expect.items():
        stage = Usd.Stage.Open(str(SAMPLES / (name + ".usda")))
        assert UsdGeom.GetStageMetersPerUnit(stage) == pytest.approx(mpu)
        assert UsdGeom.GetStageUpAxis(stage) == up
        assert stage.GetTimeCodesPerSecond() == fps
        assert stage.GetFramesPerSecond() == fps
        assert stage.GetStartTimeCode() == 0 and stage.GetEndTimeCode() == frames - 1
        roots = ["Attacker", "Defender"] if name.startswith("attack") else ["Character"]
        assert stage.GetDefaultPrim().GetName() in roots
        for r in roots:
            assert stage.GetPrimAtPath("/" + r).IsA(UsdSkel.Root)
            skel = UsdSkel.Skeleton(stage.GetPrimAtPath("/%s/Skel" % r))
            anim = UsdSkel.Animation(stage.GetPrimAtPath("/%s/Skel/Anim" % r))
            assert skel and anim
            src = UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().GetTargets()
            assert [str(p) for p in src] == ["/%s/Skel/Anim" % r]
            assert len(anim.GetTranslationsAttr().GetTimeSamples()) == frames
            assert len(anim.GetRotationsAttr().GetTimeSamples()) == frames
            assert len(anim.GetScalesAttr().GetTimeSamples()) == frames
            assert list(skel.GetJointsAttr().Get()) == list(samples.JOINTS)
        if not name.startswith("attack"):
            assert stage.GetPrimAtPath("/Obstacles").IsA(UsdGeom.Scope)
            for prim in stage.GetPrimAtPath("/Obstacles").GetChildren():
                sph = UsdGeom.Sphere(prim)
                r = sph.GetRadiusAttr().Get()
                assert np.allclose(np.array(sph.GetExtentAttr().Get()), [[-r] * 3, [r] * 3])
                assert sph.GetDisplayColorAttr().Get()
                op = UsdGeom.Xformable(prim).GetOrderedXformOps()[0]
                assert op.GetOpType() == UsdGeom.XformOp.TypeTranslate
                moving = name != "walk_still_sphere"
                assert (op.GetNumTimeSamples() == frames) if moving else (op.GetNumTimeSamples() == 0)


def test_samples_match_generator(tmp_path):
    res = subprocess.run([sys.executable, str(ROOT / "scripts" / "make_samples.py"), "--out", str(tmp_path)],
                         capture_output=True, text=True, check=True)
    assert res.returncode == 0
    for name in samples.SAMPLE_NAMES:
        fresh = (tmp_path / (name + ".usda")).read_text()
        bundled = (SAMPLES / (name + ".usda")).read_text()
        assert fresh == bundled, "samples/%s.usda is stale: run scripts/make_samples.py" % name


# --------------------------------------------------------------------------
# The character and its motions
# --------------------------------------------------------------------------

def test_skeleton_proportions():
    assert 18 <= len(samples.JOINTS) <= 22
    assert samples.JOINTS[0] == "Hips" and samples.JOINTS[1] == "Hips/Spine"
    P = samples.rest_world_positions()
    names = [j.split("/")[-1] for j in samples.JOINTS]
    assert P[names.index("Hips"), 1] == pytest.approx(0.95)
    head = P[names.index("Head"), 1]
    assert 1.55 <= head <= 1.65  # head centre; the top of the skull is ~1.75 m
    assert P[names.index("Toe_L"), 1] < 0.05
    shoulders = P[names.index("UpperArm_L")] - P[names.index("UpperArm_R")]
    assert 0.3 < np.linalg.norm(shoulders) < 0.45


@pytest.mark.parametrize("name", samples.CLIP_NAMES)
def test_clip_shapes_and_usd_fk(tmp_path, name):
    c = samples.clip(name)
    F, J = c.n_frames, c.n_joints
    assert c.translations.shape == (F, J, 3) and c.rotations.shape == (F, J, 4)
    assert c.scales.shape == (F, J, 3)
    assert np.allclose(np.linalg.norm(c.rotations, axis=-1), 1.0)
    assert 60 <= F <= 90
    # Our numpy FK agrees with UsdSkel's.
    path = tmp_path / (name + ".usda")
    stage = samples.write_clip_stage(path, c)
    stage = Usd.Stage.Open(str(path))
    P, parents, joints = skeleton_world(stage, "/Character/Skel", np.arange(F))
    assert joints == list(samples.JOINTS)
    assert np.array_equal(parents, samples.PARENTS)
    assert np.abs(P - c.world_positions()).max() < 1e-4


def test_units_and_up_axis_agree(tmp_path):
    c = samples.clip("walk")
    obstacles = [samples.Sphere("Ball", 0.2, np.array([0.4, 1.3, 0.2])),
                 samples.Sphere("Moving", 0.1, np.linspace([0.0, 1.0, -1.0], [0.5, 1.5, 1.0], c.n_frames))]
    a, b = tmp_path / "cm_y.usda", tmp_path / "m_z.usda"
    samples.write_clip_stage(a, c, meters_per_unit=0.01, up_axis="Y", obstacles=obstacles)
    samples.write_clip_stage(b, c, meters_per_unit=1.0, up_axis="Z", obstacles=obstacles)
    sa, sb = Usd.Stage.Open(str(a)), Usd.Stage.Open(str(b))
    assert UsdGeom.GetStageUpAxis(sb) == "Z"
    times = np.arange(c.n_frames)
    Pa, _, _ = skeleton_world(sa, "/Character/Skel", times)
    Pb, _, _ = skeleton_world(sb, "/Character/Skel", times)
    # Z-up -> Y-up: (x, y, z) -> (x, z, -y).
    to_y = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    assert np.abs(Pa - Pb @ to_y).max() < 1e-4
    assert np.abs(Pa - c.world_positions()).max() < 1e-4
    # The character stands along the stage's up axis.
    assert Pb[..., 2].max() > 1.4 and Pb[..., 2].min() > 0.0
    for name in ("Ball", "Moving"):
        Ca, Ra = sphere_world(sa, "/Obstacles/" + name, times)
        Cb, Rb = sphere_world(sb, "/Obstacles/" + name, times)
        assert np.abs(Ca - Cb @ to_y).max() < 1e-4
        assert np.allclose(Ra, Rb)
    # Same penetrations in both stages.
    for name in ("Ball", "Moving"):
        Ca, Ra = sphere_world(sa, "/Obstacles/" + name, times)
        Cb, Rb = sphere_world(sb, "/Obstacles/" + name, times)
        da = sphere_penetration(Pa, samples.PARENTS, Ca, Ra)
        db = sphere_penetration(Pb, samples.PARENTS, Cb, Rb)
        assert np.abs(da - db).max() < 1e-4


def test_tcps_differs_from_fps(tmp_path):
    c = samples.clip("punch", fps=24.0)
    path = tmp_path / "p.usda"
    samples.write_clip_stage(path, c, tcps=48.0)
    stage = Usd.Stage.Open(str(path))
    assert stage.GetFramesPerSecond() == 24 and stage.GetTimeCodesPerSecond() == 48
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/Character/Skel/Anim"))
    assert anim.GetRotationsAttr().GetTimeSamples() == [2.0 * i for i in range(c.n_frames)]
    assert stage.GetEndTimeCode() == 2.0 * (c.n_frames - 1)


def _runs(mask: np.ndarray) -> list:
    idx = np.flatnonzero(mask)
    return [r for r in np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1) if len(r)]


def test_walk_feet_planted():
    stage = Usd.Stage.Open(str(SAMPLES / "walk_still_sphere.usda"))
    times = stage_times(stage)
    P, _, joints = skeleton_world(stage, "/Character/Skel", times)
    c = samples.clip("walk")
    # Root travels 2.5-3 m along +Z.
    travel = P[-1, 0] - P[0, 0]
    assert 2.4 < travel[2] < 3.0 and abs(travel[0]) < 0.05
    n_runs = 0
    for token, stance in c.contacts.items():
        j = joints.index(token)
        assert stance.shape == (len(times),)
        assert 0.3 < stance.mean() < 0.7
        for r in _runs(stance):
            if len(r) < 3:
                continue  # a stance cut by the clip's ends
            n_runs += 1
            drift = np.linalg.norm(P[r, j] - P[r[0], j], axis=-1).max()
            assert drift < 0.01, (token, r, drift)
            assert P[r, j, 1].max() < 0.10  # on the ground (ankle 8 cm, toe 2 cm)
    assert n_runs >= 8
    # Both feet move forward over the clip and never dip below the ground.
    for side in "LR":
        toe = joints.index("Hips/UpperLeg_%s/LowerLeg_%s/Foot_%s/Toe_%s" % ((side,) * 4))
        assert P[:, toe, 1].min() > 0.0
        assert P[-1, toe, 2] - P[0, toe, 2] > 2.0


@pytest.mark.parametrize("name", ["twist", "punch", "idle"])
def test_standing_feet_planted(name):
    c = samples.clip(name)
    P = c.world_positions()
    for side in "LR":
        for leaf in ("Foot", "Toe"):
            tok = [j for j in c.joints if j.endswith("/%s_%s" % (leaf, side))][0]
            j = c.joints.index(tok)
            assert np.linalg.norm(P[:, j] - P[0, j], axis=-1).max() < 1e-3


def test_twist_range():
    c = samples.clip("twist")
    P = c.world_positions()
    names = [j.split("/")[-1] for j in c.joints]
    sh = P[:, names.index("UpperArm_L")] - P[:, names.index("UpperArm_R")]
    yaw = np.degrees(np.arctan2(-sh[:, 2], sh[:, 0]))
    assert 50 < yaw.max() < 70 and -70 < yaw.min() < -50
    # Arms out: wrists near shoulder height, far from the body.
    wrist = P[:, names.index("Hand_L")]
    assert np.all(wrist[:, 1] > 1.2)


def test_punch_jabs():
    c = samples.clip("punch")
    P = c.world_positions()
    names = [j.split("/")[-1] for j in c.joints]
    reach = P[:, names.index("Hand_L"), 2] - P[:, names.index("Chest"), 2]
    peaks = [i for i in range(1, c.n_frames - 1)
             if reach[i] > 0.45 and reach[i] >= reach[i - 1] and reach[i] >= reach[i + 1]]
    assert len(peaks) == 3
    assert reach.min() < 0.3


def test_deterministic():
    a, b = samples.clip("walk"), samples.clip("walk")
    assert np.array_equal(a.rotations, b.rotations) and np.array_equal(a.translations, b.translations)


def test_clip_fps_keeps_duration():
    a, b = samples.clip("punch", 30.0), samples.clip("punch", 24.0)
    assert a.n_frames == 75 and b.n_frames == 60
    # Same pose at the same time (t = 1 s: frame 30 vs frame 24).
    assert np.abs(a.world_positions()[30] - b.world_positions()[24]).max() < 1e-9


def test_place_moves_whole_body():
    c = samples.clip("idle")
    moved = samples.place(c, 180.0, (0.5, 0.0, 1.0))
    P, Q = c.world_positions(), moved.world_positions()
    expect = P * np.array([-1.0, 1.0, -1.0]) + np.array([0.5, 0.0, 1.0])
    assert np.abs(Q - expect).max() < 1e-9


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError):
        samples.clip("moonwalk")
    with pytest.raises(ValueError):
        samples.write_clip_stage(tmp_path / "x.usda", samples.clip("idle"), up_axis="X")
    with pytest.raises(ValueError):
        samples.write_sample("nope", tmp_path / "x.usda")
