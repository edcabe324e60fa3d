"""The default method's parts and its behaviour on generated stages (issue 4)."""
import json

import numpy as np
import pytest

import samplegen as samples
from usdlattice import constants as K
from usdlattice.methods.default import smooth_in_time, temporal_weights
from usdlattice.cli import main
from usdlattice.solve.ik import foot_ik, leg_chains
from usdlattice.qa.metrics import planted


def _report(tmp_path, stage, *extra):
    out = tmp_path / "out"
    rep = tmp_path / "r.json"
    rc = main(["apply", str(stage), "--out", str(out), "--report", str(rep), "--quiet", *extra])
    assert rc == 0
    return json.loads(rep.read_text())


def test_temporal_weights_are_one_on_contact_zero_far_and_ramp_smoothly():
    F = 120
    secs = np.arange(F) / 30.0
    active = np.zeros(F, bool)
    active[50:60] = True
    gap = np.full(F, 1.0)
    gap[40:70] = 0.1
    w = temporal_weights(active, gap, secs)
    assert np.all(w[50:60] == 1.0)
    assert np.all(w[:30] == 0.0) and np.all(w[80:] == 0.0)
    # monotone ramps, no step larger than a smoothstep over >= 0.2 s allows
    assert np.all(np.diff(w[:50]) >= -1e-12) and np.all(np.diff(w[60:]) <= 1e-12)
    assert np.abs(np.diff(w)).max() <= 1.5 / (0.2 * 30) + 1e-9


def _deep_contact():
    """A 20-frame contact in the middle of 400 frames at 30 fps, touching 5 frames either
    side: ``secs``, ``active``, ``gap``."""
    F = 400
    secs = np.arange(F) / 30.0
    active = np.zeros(F, bool)
    active[190:210] = True
    gap = np.full(F, 1.0)
    gap[185:215] = 0.0
    return secs, active, gap


def _added(d, w):
    """What a fade ``w`` (30 fps) adds to a joint it carries by ``d`` (m): its largest
    speed and acceleration (m/s, m/s^2)."""
    v = np.diff(d * w) * 30.0
    return np.abs(v).max(), np.abs(np.diff(v) * 30.0).max()


def test_ramps_grow_with_the_displacement_they_carry():
    secs, active, gap = _deep_contact()
    speed, accel = 4.0, 40.0   # the performer's fastest joint (m/s), largest accel. (m/s^2)
    spans, added = [], []
    for d in (0.02, 0.1, 0.3, 0.6):
        w = temporal_weights(active, gap, secs, np.where(active, d, 0.0), speed, accel)
        assert np.all(w[active] == 1.0)
        spans.append(int(np.count_nonzero(w > 0)))
        v, a = _added(d, w)
        added.append((v / speed, a / accel))
    assert spans == sorted(spans) and spans[-1] > spans[0]
    # shallow: the gap sets the ramp (0.2-0.5 s), as without a depth
    assert np.array_equal(temporal_weights(active, gap, secs, np.where(active, 0.02, 0.0),
                                           speed, accel), temporal_weights(active, gap, secs))
    # deep: within the shares of the performer's speed and acceleration (discretisation aside)
    for dv, da in added:
        assert dv <= K.RAMP_SPEED_FRAC * 1.1 and da <= K.RAMP_ACCEL_FRAC * 1.2


def test_smoothing_is_local_and_keeps_far_frames_exact():
    F = 100
    d = np.zeros((F, 3, 3))
    d[40:60] = 0.05
    out = smooth_in_time(d, np.arange(F) / 30.0)
    assert np.all(out[:30] == 0) and np.all(out[70:] == 0)
    assert np.abs(out[45:55] - 0.05).max() < 0.01


def test_foot_ik_puts_planted_ankles_back_and_keeps_bones():
    c = samples.clip("walk")
    W = c.world_transforms()
    P = W[:, :, 3, :3]
    ground = float(P[..., 1].min())
    dt = np.full(len(P), 1 / c.fps)
    feet, plant = planted(P, 1, ground, dt)
    chains = leg_chains(c.parents, P, feet)
    assert len(chains) == 2
    # push the whole body 4 cm sideways: feet slide unless IK fixes them
    Wm = W.copy()
    Wm[:, :, 3, 0] += 0.04
    beta = np.ones((len(P), len(chains)))
    Wf = foot_ik(Wm, W, c.parents, chains, beta)
    for h, k, a in chains:
        assert np.abs(Wf[:, a, 3, :3] - P[:, a]).max() < 1e-9
        for x, y in ((h, k), (k, a)):
            L0 = np.linalg.norm(P[:, x] - P[:, y], axis=-1)
            L1 = np.linalg.norm(Wf[:, x, 3, :3] - Wf[:, y, 3, :3], axis=-1)
            assert np.abs(L1 - L0).max() < 1e-9
    # the toes follow the restored ankle orientation
    toes = [i for i, j in enumerate(c.joints) if j.endswith("Toe_L")]
    assert np.abs(Wf[:, toes[0], 3, :3] - P[:, toes[0]]).max() < 1e-9


def test_far_frames_are_bit_identical(tmp_path):
    stage = samples.write_sample("walk_still_sphere", str(tmp_path / "walk.usda"))
    del stage
    # capsules: the window of the 8 cm body (the skin's broad phase, padded by the head's
    # reach, takes a longer one)
    rep = _report(tmp_path, tmp_path / "walk.usda", "--body", "capsules")
    from pxr import Sdf, Usd

    anim = Sdf.Layer.FindOrOpen(rep["outputs"]["anim"])
    src = Usd.Stage.Open(str(tmp_path / "walk.usda"))
    attr = src.GetPrimAtPath("/Character/Skel/Anim").GetAttribute("rotations")
    same, differ = 0, 0
    for t in anim.ListTimeSamplesForPath("/Character/Skel/Anim.rotations"):
        a = anim.QueryTimeSample("/Character/Skel/Anim.rotations", t)
        b = attr.Get(t)
        if list(a) == list(b):
            same += 1
        else:
            differ += 1
    # the contact lasts ~0.5 s of the 3 s walk: most frames are untouched, bit for bit
    assert differ > 5
    assert same > 45


def test_obstacle_over_a_planted_foot_moves_the_plant(tmp_path, capsys):
    """A ball on a planted foot: the plant moves out of it as a whole. Its hip
    cannot reach the new place at every frame of the stance, so the foot slides
    by the rest, and the report says how much."""
    c = samples.clip("walk")
    # a ball sitting on the left foot's second plant (x 0.1, z 0.221 in the clip's frame)
    ball = samples.Sphere(name="OnFoot", radius=0.12, center=np.array([0.1, 0.1, 0.221]),
                          color=(0.8, 0.2, 0.2))
    path = tmp_path / "foot.usda"
    samples.write_clip_stage(str(path), c, obstacles=[ball])
    rep = _report(tmp_path, path)
    sk = rep["skeletons"][0]
    capsys.readouterr()
    m = sk["metrics"]
    assert sk["penetration_m"]["before"]["max"] > 0.05
    assert sk["penetration_m"]["after"]["max"] <= 0.01
    assert m["plant_shift_m"]["max"] > 0.1       # the step lands elsewhere
    assert m["foot_slip_m"]["max"] < 0.1         # measured 6.7 cm
    assert m["foot_slip_m"]["max"] < 0.5 * m["plant_shift_m"]["max"]


def test_moved_plant_does_not_slide(tmp_path):
    """A ball beside the right foot's plant, reachable: the plant moves as a
    whole, the foot does not slide and the obstacle is cleared."""
    from usdlattice.qa.metrics import plant_slide

    c = samples.clip("walk")
    W = c.world_transforms()
    P = W[:, :, 3, :3]
    j = c.joints.index("Hips/UpperLeg_R/LowerLeg_R/Foot_R")
    # the middle frame of the right foot's longest slow stretch near the ground
    v = np.linalg.norm(np.diff(P[:, j], axis=0), axis=-1)
    low = np.flatnonzero((v < 0.005) & (P[1:, j, 1] < P[:, j, 1].min() + 0.03))
    f = int(low[len(low) // 2])
    ball = samples.Sphere(name="BesideFoot", radius=0.1,
                          center=P[f, j] + np.array([-0.12, 0.0, 0.0]), color=(0.8, 0.2, 0.2))
    path = tmp_path / "beside.usda"
    samples.write_clip_stage(str(path), c, obstacles=[ball])
    sk = _report(tmp_path, path)["skeletons"][0]
    m = sk["metrics"]
    assert sk["penetration_m"]["before"]["max"] > 0.03
    assert sk["penetration_m"]["after"]["max"] <= 0.01
    assert m["foot_slip_m"]["max"] <= 0.005
    assert m["plant_shift_m"]["max"] > 0.02


def test_plant_slide_measures_drift_not_shift():
    d = np.zeros((6, 1, 3))
    plant = np.ones((6, 1), bool)
    d[:, 0, 0] = 0.3                              # the plant moved as a whole
    assert plant_slide_max(d, plant) == 0.0
    d[3:, 0, 2] = 0.05                            # then it drifts 5 cm
    assert abs(plant_slide_max(d, plant) - 0.05) < 1e-12
    plant[4, 0] = False                           # two plants, each on its own:
    assert abs(plant_slide_max(d, plant) - 0.05) < 1e-12   # frames 0-3 drift
    d[:3, 0, 2] = 0.05                            # now frames 0-3 moved as a whole
    assert plant_slide_max(d, plant) == 0.0


def test_minimax_plant_offset_leaves_the_hip_least_out_of_reach():
    """``ik._minimax_offset``: for discs around the hip's foot points that have no common
    place, the place whose worst disc it is farthest out of is nearest; it never does
    worse than where it starts."""
    from usdlattice.solve.ik import _minimax_offset, _worst

    # two hips 1 m apart, each reaching 0.3 m: halfway, 0.2 m out of both
    c = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    r = np.array([0.3, 0.3])
    o, w = _minimax_offset(c, r, np.zeros(3))
    assert np.allclose(o, [0.5, 0, 0], atol=1e-6) and abs(w - 0.2) < 1e-6
    assert _worst(c, r, np.zeros(3)) == pytest.approx(0.7)
    # a heel strike with the leg straight (reach 0) 0.5 m from the rest of the plant's
    # hips (reach 0.3): the plant goes 0.4 m toward it, 0.1 m out of reach at worst
    c = np.array([[0.5, 0, 0]] + [[0.0, 0, 0]] * 9)
    r = np.array([0.0] + [0.3] * 9)
    o, w = _minimax_offset(c, r, np.zeros(3))
    assert np.allclose(o, [0.4, 0, 0], atol=1e-6) and abs(w - 0.1) < 1e-6
    # three discs: the point equally far out of all three
    c = np.array([[0.0, 0, 0], [1.0, 0, 0], [0.5, 0, 0.8]])
    r = np.array([0.3, 0.3, 0.1])
    o, w = _minimax_offset(c, r, np.zeros(3))
    d = np.linalg.norm(c - o, axis=-1) - r
    assert np.ptp(d) < 1e-6 and w == pytest.approx(d.max())


def test_idle_pose_change_takes_out_the_whole_body_move_only():
    """The report's ``idle_displacement_m.pose_mean``: a whole body moved sideways (a
    stance moved, a path bent) keeps its pose, a limb moved alone does not, nor does a
    body lifted (the move taken out is in the ground plane only)."""
    from usdlattice.solve.measure import idle_pose_change

    rng = np.random.default_rng(3)
    F, J, up = 8, 7, 1
    body = np.ones(J, bool)
    d = np.zeros((F, J, 3))
    d[..., 0] = rng.uniform(-0.5, 0.5, (F, 1))       # each frame's body moved along x
    d[..., 2] = rng.uniform(-0.5, 0.5, (F, 1))       # and along z
    assert np.abs(idle_pose_change(d, body, up)).max() < 1e-12
    assert np.linalg.norm(d, axis=-1).min() > 0       # (what the idle displacement counts)
    arm = d.copy()
    arm[:, 2, 0] += 0.07                              # one joint moved 7 cm on top
    got = idle_pose_change(arm, body, up)
    assert np.allclose(got[:, 2], 0.07) and np.abs(np.delete(got, 2, axis=1)).max() < 1e-12
    lift = d.copy()
    lift[..., up] += 0.04                             # the whole body lifted 4 cm
    assert np.allclose(idle_pose_change(lift, body, up), 0.04)
    # only the body joints count, and they alone are returned
    body[5] = False
    d[:, 5, 0] += 1.0
    assert idle_pose_change(d, body, up).shape == (F, J - 1)
    assert np.abs(idle_pose_change(d, body, up)).max() < 1e-12


def test_a_plant_turned_as_a_whole_is_no_slide():
    """A path detour turns its plants with the path: the source's ankle rolling 4 cm
    within its plant, turned by 20 degrees about the vertical as a whole, is no slide;
    without the source to fit a turn to, it measures 2 sin(10 deg) x 4 cm = 1.4 cm. A
    drift on top of the turn still counts, and so does a turn beyond the largest a detour
    makes (DETOUR_TURN_MAX_DEG)."""
    from usdlattice import constants as K
    from usdlattice.qa.metrics import plant_slide

    n = 12
    S = np.zeros((n, 1, 3))
    S[:, 0, 0] = np.linspace(0.0, 0.04, n)          # the ankle rolls 4 cm forward (x)
    S[:, 0, 2] = 0.3
    plant = np.ones((n, 1), bool)

    def turned(deg):        # about y (up), around a pivot 1 m away, then moved 0.4 m
        a = np.radians(deg)
        R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
        piv = np.array([1.0, 0.0, 0.0])
        return (S - piv) @ R.T + piv + [0.0, 0.0, 0.4]

    d = turned(20.0) - S
    assert abs(plant_slide(d, plant).max() - 2 * np.sin(np.radians(10)) * 0.04) < 1e-9
    assert plant_slide(d, plant, S, 1).max() < 1e-9
    d2 = d.copy()
    d2[n // 2:, 0, 2] += 0.03                        # then it drifts 3 cm
    assert plant_slide(d2, plant, S, 1).max() > 0.02
    big = K.DETOUR_TURN_MAX_DEG + 30.0
    d3 = turned(big) - S
    expect = 2 * np.sin(np.radians(30.0) / 2) * 0.04     # what the largest turn leaves
    assert abs(plant_slide(d3, plant, S, 1).max() - expect) < 1e-6


def plant_slide_max(d, plant):
    from usdlattice.qa.metrics import plant_slide

    return float(plant_slide(d, plant).max())


def test_default_beats_the_paper_on_every_sample(tmp_path):
    for name in ("walk_still_sphere", "twist_two_spheres", "punch_moving_sphere"):
        stage = tmp_path / f"{name}.usda"
        samples.write_sample(name, str(stage))
        d = _report(tmp_path / name / "d", stage, "--body", "capsules")["skeletons"][0]  # as the paper
        p = _report(tmp_path / name / "p", stage, "--method", "paper")["skeletons"][0]
        assert d["penetration_m"]["after"]["max"] <= 0.01, name
        assert d["penetration_m"]["after"]["sum"] < p["penetration_m"]["after"]["sum"], name
        assert d["metrics"]["idle_displacement_m"]["mean"] <= 0.005, name
        assert d["metrics"]["acceleration_ratio"] <= 1.15, name
        assert d["metrics"]["foot_slip_m"]["max"] <= 0.01, name


def _ground_stage(tmp_path, step):
    """The walk sample plus a ground mesh: flat at 0, or with a raised slab ahead."""
    from pxr import Gf, Sdf, Usd, UsdGeom, Vt

    stage_path = tmp_path / "walk.usda"
    samples.write_sample("walk_still_sphere", str(stage_path))
    st = Usd.Stage.Open(str(stage_path))
    mpu = UsdGeom.GetStageMetersPerUnit(st)
    mesh = UsdGeom.Mesh.Define(st, "/Ground")
    pts = [(-2, 0, -3), (2, 0, -3), (2, 0, 3), (-2, 0, 3)]
    counts, idx = [4], [0, 1, 2, 3]
    if step:
        # a 15 cm slab far from the path of the feet, but under part of the lattice
        pts += [(0.35, 0.15, -3), (2, 0.15, -3), (2, 0.15, 3), (0.35, 0.15, 3)]
        counts.append(4)
        idx += [4, 5, 6, 7]
    mesh.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*(v / mpu for v in p)) for p in pts]))
    mesh.CreateFaceVertexCountsAttr(counts)
    mesh.CreateFaceVertexIndicesAttr(idx)
    st.GetRootLayer().Save()
    return stage_path


def test_ground_mesh_pins_vertices_at_or_below_it(tmp_path):
    flat = _ground_stage(tmp_path / "flat", step=False)
    base = _report(tmp_path / "flat" / "a", flat)["skeletons"][0]
    with_ground = _report(tmp_path / "flat" / "b", flat, "--ground", "/Ground")["skeletons"][0]
    assert with_ground["lattice"]["fixed"] >= base["lattice"]["fixed"]
    pen = (with_ground["metrics"]["skin_penetration_m"] if with_ground["body"]["kind"] == "skin"
           else with_ground["penetration_m"])   # the body the run cleared
    assert pen["after"]["max"] <= 0.01

    stepped = _ground_stage(tmp_path / "step", step=True)
    rep = _report(tmp_path / "step" / "b", stepped, "--ground", "/Ground")
    sk = rep["skeletons"][0]
    assert sk["lattice"]["fixed"] > with_ground["lattice"]["fixed"]
    assert sk["metrics"]["foot_slip_m"]["max"] <= 0.01
    from pxr import Usd, UsdGeom

    lat = Usd.Stage.Open(rep["outputs"]["lattice"])
    pinned = [p for p in lat.Traverse() if p.GetName() == "Pinned"]
    pts = np.concatenate([np.array(UsdGeom.Points(p).GetPointsAttr().Get()) for p in pinned]) * 0.01
    # some pinned vertices sit above the flat floor, on the slab (x > 0.35 m, y <= 0.15 m)
    assert np.any((pts[:, 0] > 0.35) & (pts[:, 1] > 0.05) & (pts[:, 1] <= 0.15 + 1e-6))


def test_ground_must_be_a_mesh(tmp_path, capsys):
    stage = tmp_path / "walk.usda"
    samples.write_sample("walk_still_sphere", str(stage))
    rc = main(["apply", str(stage), "--out", str(tmp_path / "o"), "--ground", "/Obstacles",
               "--quiet"])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a UsdGeom.Mesh" in err[0]


def test_joint_a_body_bone_starts_on_through_zero_length_bones_is_body():
    """Root -> zero-length hip joint -> thigh: the root is a body joint (the thigh
    capsule starts on it), a lone end effector below a zero-length chain too."""
    from usdlattice.solve.body import joint_classes

    F = 4
    parents = np.array([-1, 0, 1, 2, 0])
    P = np.zeros((F, 5, 3))
    P[:, 0] = [0.0, 1.0, 0.0]
    P[:, 1] = P[:, 0]                     # zero-length "LHipJoint"
    P[:, 2] = [0.0, 0.55, 0.0]            # knee: the thigh bone 1 -> 2
    P[:, 3] = [0.0, 0.1, 0.0]             # ankle
    P[:, 4] = [0.0, 1.0, 0.0]
    P[:, 4, 0] = np.arange(F) * 0.3       # a "bone" that changes length: not body
    chained, in_body = joint_classes(P, parents)
    assert chained.tolist() == [False, True, True, True, False]
    assert in_body.tolist() == [True, True, True, True, False]


# --------------------------------------------------------------------------- stretchy bones
def _stretchy_figure(tmp_path, amp):
    """The stick figure with its arm (shoulder -> hand) stretching by up to ``amp`` of its
    length along its own offset, as a squash-and-stretch rig does, and a sphere at the
    hand's path: its stage and source motion."""
    from helpers import default_sphere, stick_figure, write_stage
    from usdlattice.usd import read

    ch = stick_figure(times=np.arange(24, dtype=float))
    ch.translations[:, 4] *= (1.0 + amp * np.sin(ch.times / 3.0))[:, None]
    path = write_stage(tmp_path / "stretch.usda", ch, spheres=[default_sphere(ch)])
    st = read.open_stage(str(path))
    (sk, an), = read.select_skeletons(st, str(path))
    return path, read.read_skeleton(st, read.stage_info(st, str(path)), sk, an).motion


def test_a_bone_that_only_stretches_is_body(tmp_path):
    """A bone whose length varies (3 % here) along an offset that keeps its direction in
    its parent's frame is a capsule of its length at each frame; one whose offset turns in
    its parent's frame moves freely and is left out, as before. A stretchy arm used to be
    left out of the body: the run said no obstacle touched it."""
    from usdlattice.solve.body import joint_classes, rigid_bones

    path, m = _stretchy_figure(tmp_path, 0.03)
    P, W = m.positions, m.world
    assert (3, 4) in map(tuple, rigid_bones(P, m.parents, W)[0])
    assert (3, 4) not in map(tuple, rigid_bones(P, m.parents)[0])   # by length alone
    assert joint_classes(P, m.parents, W)[0][4]
    # the knee's offset from the hips turned by 10 degrees over the clip, same length
    th = np.radians(10.0) * np.linspace(0, 1, len(P))[:, None]
    off = P[:, 5] - P[:, 0]
    turned = P.copy()
    turned[:, 5] = P[:, 0] + np.stack([off[:, 0], off[:, 1] * np.cos(th[:, 0]) -
                                       off[:, 2] * np.sin(th[:, 0]),
                                       off[:, 1] * np.sin(th[:, 0]) + off[:, 2] * np.cos(th[:, 0])],
                                      axis=-1) * (1.0 + 0.02 * np.linspace(0, 1, len(P)))[:, None]
    Wt = W.copy()
    Wt[:, 5, 3, :3] = turned[:, 5]
    assert (0, 5) not in map(tuple, rigid_bones(turned, m.parents, Wt)[0])
    # a shoulder scaled to nothing at one frame (an animator's hide) has no frame to judge
    # its child's offset in: the stretching arm is left out then, and nothing fails
    Wz = W.copy()
    Wz[3, 3, :3, :3] = 0.0
    assert (3, 4) not in map(tuple, rigid_bones(P, m.parents, Wz)[0])
    # end to end: the stretching arm is pushed out of the sphere
    rep = tmp_path / "r.json"
    assert main(["apply", str(path), "--out", str(tmp_path / "out"), "--report", str(rep),
                 "--quiet"]) == 0
    pen = json.loads(rep.read_text())["skeletons"][0]["penetration_m"]
    assert pen["before"]["max"] > 0.05 and pen["after"]["max"] <= 0.01, pen


def test_brisk_fades_are_shorter_and_within_their_own_shares():
    """The same deep contact with the brisk pace (``fracs``: the shares
    ``BRISK_SPEED_FRAC``, ``BRISK_ACCEL_FRAC`` of ``default.BRISK_FADES``): the ramps are
    shorter than at the default pace and add at most those shares (discretisation aside),
    more than the default's."""
    secs, active, gap = _deep_contact()
    speed, accel, d = 4.0, 40.0, 0.6
    fr = (K.BRISK_SPEED_FRAC, K.BRISK_ACCEL_FRAC)
    gentle = temporal_weights(active, gap, secs, np.where(active, d, 0.0), speed, accel)
    brisk = temporal_weights(active, gap, secs, np.where(active, d, 0.0), speed, accel,
                             fracs=fr)
    assert np.all(brisk[active] == 1.0)
    assert np.count_nonzero(brisk > 0) < np.count_nonzero(gentle > 0)
    v, a = _added(d, brisk)
    assert v / speed <= fr[0] * 1.1 and a / accel <= fr[1] * 1.2
    assert a > _added(d, gentle)[1]


def test_a_point_in_a_sweeping_sphere_is_pushed_across_its_motion_out_of_its_tube():
    """A sphere (r 0.2 m) moving along +x at 1.5 m/s comes at a point 5 cm to its side, a
    little ahead of its centre: pushed along the line from the centre (the still sphere's
    way out), the point would go mostly ahead of the sphere, which keeps coming. The sweep
    push (``SWEEP_PUSH``) goes across the motion (+z), by what puts the point on the
    sphere's surface that way: farther than the radial depth; level with the centre, it is
    the tube's radius less the point's distance from its axis, more still. A still sphere,
    one the point moves with, and one coming straight at it keep the radial way out."""
    from usdlattice.methods.default import _sweep_push

    R = 0.2
    c = np.array([0.0, 1.0, 0.0])
    x = np.array([0.12, 1.0, 0.05])          # ahead of the centre (+x) and 5 cm aside (+z)
    w = x - c
    nn = float(np.linalg.norm(w))
    depth = R - nn
    radial = w / nn
    sweep = np.array([1.5, 0.0, 0.0])         # the sphere's velocity; the point's is 0
    still = np.zeros(3)
    n, amount = _sweep_push(w, nn, depth, radial, sweep, still, 0.2)
    assert abs(radial[0]) > 0.9                       # the radial way out is ahead
    np.testing.assert_allclose(n, [0.0, 0.0, 1.0], atol=1e-12)
    assert amount > depth                             # across the tube is farther ...
    moved = w + amount * n
    assert abs(np.hypot(moved[1], moved[2]) - np.sqrt(R * R - moved[0] ** 2)) < 1e-12
    # level with the centre (along 0), it takes the point out of the sphere's tube
    level = np.array([0.0, 0.0, 0.05])
    n0, a0 = _sweep_push(level, 0.05, R - 0.05, level / 0.05, sweep, still, 0.2)
    np.testing.assert_allclose(n0, [0.0, 0.0, 1.0], atol=1e-12)
    assert a0 == pytest.approx(R - 0.05) and amount < a0
    assert _sweep_push(w, nn, depth, radial, still, still, 0.2) == (radial, depth)
    # the point moves with the sphere
    assert _sweep_push(w, nn, depth, radial, sweep, sweep, 0.2) == (radial, depth)
    head_on = np.array([0.12, 0.0, 0.0])
    r2 = head_on / 0.12
    assert _sweep_push(head_on, 0.12, R - 0.12, r2, sweep, still, 0.2) == \
        (r2, R - 0.12)
