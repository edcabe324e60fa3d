"""Float and half animation data (issue 13, part 1): the values-compose check follows
the precision of the authored types and the magnitude of the values.

A BrainStem-like robot (translations ``float3[]`` of a few stage units, ``quatf[]``
rotations about arbitrary axes, ``half3[]`` scales that are not 1, 37 time codes per
second) whose quaternions are unit only to a few parts in 10^6..10^4, as data that went
through a float or quantised pipeline is: UsdSkel (which does not normalise them)
composes local matrices 1e-5..1e-3 of their size away from ours. Such stages load and
deform; a mismatch past the types' precision warns (one line) and still runs; a
composition that is really different (quaternions 3 % off unit, a joint order mix-up,
also at a tiny magnitude) is refused.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

import stagebuilder as sb
from helpers import run_cli
from usdlattice.usd import read, scene
from usdlattice.constants import ANIM_WARN_REL
from usdlattice.errors import AnimationError
from usdlattice.usd.precision import anim_mismatch, relative_tolerances, type_precision

SCHEMA_TYPES = {"translations": "float3[]", "rotations": "quatf[]", "scales": "half3[]"}


# --------------------------------------------------------------------------- the robot
def robot(units=0.1, norm_error=0.0, seed=13, frames=24) -> sb.Clip:
    """sb.figure's body (1.7 m, left arm swinging forward) re-rigged like a robot export.

    Every joint gets its own arbitrary frame (a fixed rotation of up to 150 degrees about
    a random axis) and a uniform half-precision scale of 0.7 to 1.6 of its parent's (the children's
    translations shrink or grow to match), so the world positions are the figure's while
    the local values are a robot's: translations of a few stage units (``units`` meters
    per unit), rotations far from identity, scales far from 1. The quaternions are then
    scaled by ``1 + e`` with ``e`` uniform in ``±norm_error`` per joint and frame.
    """
    from usdlattice.solve.pose import compose, decompose, quat_to_matrix

    fig = sb.figure(times=np.arange(frames, dtype=float))
    W = fig.skel_space()  # (F,J,4,4) meters, identity frames
    rng = np.random.default_rng(seed)
    F, J = W.shape[:2]
    axes = rng.normal(size=(J, 3))
    frames_q = np.stack([sb.axis_quat(a, ang) for a, ang in
                         zip(axes, rng.uniform(0.5, 2.6, J))])
    own = np.float16(rng.uniform(0.7, 1.6, J)).astype(float)  # each joint's local scale
    sigma = np.empty(J)
    for j, p in enumerate(fig.parents):
        sigma[j] = own[j] * (1.0 if p < 0 else sigma[p])
    frame = np.zeros((J, 4, 4))
    frame[:, :3, :3] = sigma[:, None, None] * np.swapaxes(quat_to_matrix(frames_q), -1, -2)
    frame[:, 3, 3] = 1.0
    Wr = np.einsum("jab,fjbc->fjac", frame, W)  # rotate and scale each joint's own frame
    Wr[..., 3, :3] = W[..., 3, :3] / units      # positions unchanged, in stage units
    L = np.empty_like(Wr)
    for j, p in enumerate(fig.parents):
        L[:, j] = Wr[:, j] if p < 0 else Wr[:, j] @ np.linalg.inv(Wr[:, p])
    t, q, s = decompose(L)
    s = np.float16(s).astype(float)  # = own, as half holds it
    q = q * (1.0 + rng.uniform(-norm_error, norm_error, size=q.shape[:2]))[..., None]
    rest = compose(t[0], q[0] / np.linalg.norm(q[0], axis=-1, keepdims=True), s[0])
    return sb.Clip(joints=fig.joints, parents=fig.parents, rest=rest, times=fig.times,
                   t=t, q=q, s=s, units=units, up="Y")


def robot_stage(path, clip, sphere=True):
    """The robot at 37 time codes per second, with a sphere in its swinging hand's path."""
    stage = sb.new_stage(path, units=clip.units, up="Y", tcps=37.0, fps=37.0,
                         start=float(clip.times[0]), end=float(clip.times[-1]))
    sb.character(stage, clip)
    if sphere:
        sb.add_sphere(stage, "/Obstacles/S0", center=sb.hand_sphere_center(clip),
                      radius=0.15 / clip.units)
    return sb.save(stage, "/Character")


def usdskel_mismatch(path):
    """The worst mismatch over all frames between our composition of the authored values
    and UsdSkel's local transforms: (absolute, relative to the values' size)."""
    from pxr import Usd, UsdSkel

    from usdlattice.solve.pose import compose

    stage = Usd.Stage.Open(str(path))
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/Character/Skel/Anim"))
    aq = UsdSkel.Cache().GetAnimQuery(anim)
    worst_abs = worst_rel = 0.0
    for tc in aq.GetJointTransformTimeSamples():
        t = np.array(anim.GetTranslationsAttr().Get(tc), float)
        q = np.array(anim.GetRotationsAttr().Get(tc), float)[:, [3, 0, 1, 2]]
        s = np.array(anim.GetScalesAttr().Get(tc), float)
        L = np.array(aq.ComputeJointLocalTransforms(tc), float).reshape(-1, 4, 4)
        M = compose(t, q, s)
        worst_abs = max(worst_abs, float(np.abs(M - L).max()))
        worst_rel = max(worst_rel, anim_mismatch(M, L, t, s, SCHEMA_TYPES).rel)
    return worst_abs, worst_rel


def _read(path):
    stage = read.open_stage(str(path))
    info = read.stage_info(stage, str(path))
    (sk, an), = read.select_skeletons(stage, str(path))
    warnings = []
    sd = read.read_skeleton(stage, info, sk, an, warn=warnings.append)
    return sd, warnings


# --------------------------------------------------------------------------- the tolerance
def test_tolerances_follow_the_types():
    assert type_precision("half3[]") == 2.0 ** -11
    assert type_precision("quath[]") == 2.0 ** -11
    assert type_precision("float3[]") == type_precision("quatf[]") == 2.0 ** -24
    assert type_precision("double3[]") == type_precision("quatd[]") == 2.0 ** -53
    rot, trans = relative_tolerances(SCHEMA_TYPES)
    # half scales: a row of the rotation block is known to one half ulp, about 1e-3 ...
    assert 9e-4 < rot < 1.1e-3
    # ... float translations to float precision (plus UsdSkel's float arithmetic)
    assert 1e-7 < trans < 1e-5
    rot_d, trans_d = relative_tolerances({"translations": "double3[]", "rotations": "quatd[]",
                                          "scales": "double3[]"})
    assert rot_d < rot / 100 and trans_d <= trans


def test_robot_values_are_what_a_real_robot_has(tmp_path):
    """The test robot is not a toy: translations of a few units, rotations far from
    identity, scales far from 1, all in the schema's float/half types."""
    clip = robot(norm_error=0.0)
    path = robot_stage(tmp_path / "robot.usda", clip)
    sd, warnings = _read(path)
    a = sd.anim
    assert a.type_names == SCHEMA_TYPES
    lengths = np.linalg.norm(a.translations, axis=-1)
    assert 2.0 < np.median(lengths[:, 1:]) < 10.0          # stage units (dm)
    assert np.abs(a.rotations[..., 0]).min() < 0.5          # more than 120 degrees
    assert np.ptp(a.scales) > 0.5 and np.any(np.abs(a.scales - 1.0) > 0.25)
    # float and half values, as stored
    np.testing.assert_array_equal(a.scales, np.float16(a.scales).astype(float))
    np.testing.assert_array_equal(a.translations, np.float32(a.translations).astype(float))
    assert warnings == []
    # the body is the figure's, in meters
    fig = sb.figure(times=clip.times)
    np.testing.assert_allclose(sd.motion.positions, fig.positions_m(), atol=1e-5)


# BrainStem's own figure: 1.37e-5, refused by the absolute 1e-5 tolerance before
@pytest.mark.parametrize("norm_error, lo, hi", [(1e-5, 1.0e-5, 1e-4),
                                                (2e-4, 1.0e-4, 9.8e-4)])
def test_float_robot_loads_quietly_and_deforms(tmp_path, capsys, norm_error, lo, hi):
    clip = robot(norm_error=norm_error)
    path = robot_stage(tmp_path / "robot.usda", clip)
    mis_abs, mis_rel = usdskel_mismatch(path)
    assert lo < mis_abs and mis_rel < hi  # the old absolute 1e-5 refused all of these
    sd, warnings = _read(path)
    assert warnings == []
    # what is read is what UsdSkel shows
    W, _ = sb.usd_joint_world(str(path), "/Character/Skel")
    np.testing.assert_allclose(sd.motion.positions, W[..., 3, :3] * clip.units, atol=1e-12)
    r = run_cli(capsys, ["apply", path, "--out", tmp_path / "out", "--quiet",
                         "--report", tmp_path / "r.json"])
    assert r.code == 0, r.err
    assert not [ln for ln in r.err_lines if "compose" in ln or "differ" in ln]
    import json

    sk = json.loads((tmp_path / "r.json").read_text())["skeletons"][0]
    assert sk["penetration_m"]["before"]["max"] > 0.05
    assert sk["penetration_m"]["after"]["max"] <= 0.01
    # bones keep their length to the data's own precision (the low-pass of the offsets
    # turns joints whose float local matrices are off a rotation by mis_rel)
    assert sk["metrics"]["bone_length_change"]["max_relative"] < 1e-4 + mis_rel
    # read back, the result is the solver's pose to 0.1 mm plus what UsdSkel's composition
    # of not-quite-unit quaternions moves: the mismatch times the body's size (1.7 m);
    # measured 1.6e-5 m and 3.1e-4 m
    from usdlattice.methods import Settings, deform

    stage = read.open_stage(str(path))
    obst = scene.read_obstacles(stage, read.stage_info(stage, str(path)), sd.motion.times)
    res = deform(sd.motion, obst, Settings(), sd.anim.anim_to_skel)
    back, _ = _read(tmp_path / "out" / "robot.deformed.usda")
    assert np.abs(back.motion.positions - res.world[:, :, 3, :3]).max() <= 1e-4 + mis_rel * 1.7


def test_loose_quaternions_warn_once_and_run(tmp_path, capsys):
    """Quaternions unit only to 2e-3 (beyond the types' precision, still data precision):
    one warning line that says how far and why, and the shot runs. UsdSkel composes
    such quaternions into bones whose length changes 0.3-1 % from frame to frame along
    offsets that keep their direction in the parent's frame: they only stretch, and stay
    in the body (``constants.STRETCH_LEN_REL``), where they used to be left out, each
    with its own warning."""
    clip = robot(norm_error=2e-3)
    path = robot_stage(tmp_path / "robot.usda", clip)
    _, mis_rel = usdskel_mismatch(path)
    rot_tol, _ = relative_tolerances(SCHEMA_TYPES)
    assert rot_tol < mis_rel < ANIM_WARN_REL
    sd, warnings = _read(path)
    assert len(warnings) == 1
    assert "unit quaternions only to 0.002" in warnings[0]
    r = run_cli(capsys, ["apply", path, "--out", tmp_path / "out", "--quiet"])
    assert r.code == 0, r.err
    warned = [ln for ln in r.err_lines if "differ from UsdSkel" in ln]
    assert len(warned) == 1 and warned[0].startswith("usdlattice: warning: /Character/Skel/Anim:")
    assert not any("left out of the body" in ln for ln in r.err_lines), r.err
    assert all(ln.startswith("usdlattice: ") for ln in r.err_lines)
    assert (tmp_path / "out" / "robot.deformed.usda").exists()


def test_quaternions_far_from_unit_are_refused(tmp_path, capsys):
    clip = robot(norm_error=0.0)
    clip.q[:, 3] *= 1.03  # one joint 3 % off unit: its matrix 6 % (|q|^2 - 1) and more off
    path = robot_stage(tmp_path / "robot.usda", clip)
    with pytest.raises(AnimationError, match=r"do not compose .*off by 0\.0[6-9]\d* of .*unit "
                                             r"quaternions"):
        _read(path)
    r = run_cli(capsys, ["apply", path, "--out", tmp_path / "out"])
    assert r.code == 1 and len(r.errors) == 1 and len(r.err_lines) == 1
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_a_wrong_composition_at_a_tiny_size_is_refused(tmp_path):
    """Joint scales of 1e-6 (a character modelled in micrometers under a huge parent
    scale): quaternions 1.5 times too long change the matrices by only 1e-6 in absolute
    terms, under the old absolute tolerance, but by 100 % of their size."""
    clip = robot(norm_error=0.0)
    clip.s[:] = 1e-6  # half's subnormals hold it to 3 digits
    clip.s = np.float16(clip.s).astype(float)
    clip.q[:, 4] *= 1.5
    path = robot_stage(tmp_path / "robot.usda", clip, sphere=False)
    mis_abs, mis_rel = usdskel_mismatch(path)
    assert mis_abs < 1e-5 and mis_rel > 0.5
    with pytest.raises(AnimationError, match="do not compose"):
        _read(path)


class _SwappedQuery:
    """An animation query that hands back two joints' matrices swapped (a joint order
    mix-up between the values read and UsdSkel's composition)."""

    def __init__(self, query, a, b):
        self.query, self.a, self.b = query, a, b

    def ComputeJointLocalTransforms(self, tc):  # noqa: N802 - USD's name
        L = np.array(self.query.ComputeJointLocalTransforms(tc), float).reshape(-1, 4, 4)
        L[[self.a, self.b]] = L[[self.b, self.a]]
        return L


def test_a_joint_order_mix_up_is_refused(tmp_path):
    from pxr import Usd, UsdSkel

    clip = robot(norm_error=1e-5)
    path = robot_stage(tmp_path / "robot.usda", clip, sphere=False)
    stage = Usd.Stage.Open(str(path))
    anim = UsdSkel.Animation(stage.GetPrimAtPath("/Character/Skel/Anim"))
    aq = UsdSkel.Cache().GetAnimQuery(anim)
    tc = Usd.TimeCode(5.0)
    t = np.array(anim.GetTranslationsAttr().Get(tc), float)
    q = np.array(anim.GetRotationsAttr().Get(tc), float)[:, [3, 0, 1, 2]]
    s = np.array(anim.GetScalesAttr().Get(tc), float)
    # the real query agrees (within precision) ...
    assert read._check_anim_values(aq, tc, t, q, s, "/A", 5.0, SCHEMA_TYPES) is None
    # ... two joints swapped do not, even two hands with similar values
    with pytest.raises(AnimationError, match=r"/A: the animation values at time 5 do not "
                                             r"compose.*check the attribute types"):
        read._check_anim_values(_SwappedQuery(aq, 4, 6), tc, t, q, s, "/A", 5.0, SCHEMA_TYPES)


def test_half_rotations_are_not_composed_by_usdskel(tmp_path, capsys):
    """UsdSkel composes only float3/quatf/half3: ``quath[]`` rotations (or ``double3[]``
    translations) make it ignore the animation; one line says which types it needs."""
    from pxr import Sdf, Vt

    clip = robot(norm_error=0.0)
    path = robot_stage(tmp_path / "robot.usda", clip)
    layer = Sdf.Layer.FindOrOpen(str(path))
    spec = layer.GetPrimAtPath("/Character/Skel/Anim")
    del spec.properties["rotations"]
    attr = Sdf.AttributeSpec(spec, "rotations", Sdf.ValueTypeNames.QuathArray)
    from pxr import Gf

    for f, t in enumerate(clip.times):
        layer.SetTimeSample(attr.path, float(t), Vt.QuathArray(
            [Gf.Quath(*map(float, v)) for v in clip.q[f]]))
    layer.Save()
    r = run_cli(capsys, ["apply", path, "--out", tmp_path / "out"])
    assert r.code == 1 and len(r.err_lines) == 1
    assert "quatf[]" in r.errors[0] and "fix the attribute types" in r.errors[0]


def test_check_is_relative_to_each_joints_values():
    """A joint with translations 1e4 times another's is judged against its own size."""
    from usdlattice.solve.pose import compose

    rng = np.random.default_rng(1)
    t = np.array([[0.01, 0.02, 0.0], [300.0, -120.0, 40.0]])
    q = rng.normal(size=(2, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    s = np.array([[0.5, 0.5, 0.5], [2.0, 2.0, 2.0]])
    M = compose(t, q, s)
    L = M.copy()
    L[1, 3, 0] += 300.0 * 2e-7        # float-rounding size on the big translation: fine
    assert anim_mismatch(M, L, t, s, SCHEMA_TYPES).within_precision
    L = M.copy()
    L[0, 3, 1] += 0.02 * 0.05         # 5 % of the small joint's translation: not fine
    m = anim_mismatch(M, L, t, s, SCHEMA_TYPES)
    assert not m.plausible and m.joint == 0 and m.part == "translation"
    assert math.isclose(m.rel, 0.05, rel_tol=1e-9)
