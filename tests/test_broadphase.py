"""The broad phase (usdlattice/solve/broadphase.py): far spheres are culled, near ones
never, and a crowd of far spheres changes nothing in the result."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from helpers import SHOTS, read_world, requires_shared
from usdlattice.cli import main
from usdlattice.solve.body import sphere_gaps
from usdlattice.solve.broadphase import SphereSet, chunk_bounds, cull
from usdlattice.types import Obstacles


def _random_scene(rng, F=60, J=12, S=400, moving=100):
    P = rng.normal(scale=0.3, size=(F, J, 3)) + np.linspace(0, 3, F)[:, None, None] * [1, 0, 0]
    C = np.repeat(rng.uniform(-4, 7, size=(1, S, 3)), F, axis=0)
    C[:, :moving] += np.linspace(-2, 2, F)[:, None, None] * rng.normal(size=(1, moving, 3))
    R = np.repeat(rng.uniform(0.05, 0.4, size=(1, S)), F, axis=0)
    R[: F // 3, moving:moving + 20] = 0.0  # some moving spheres invisible for a while
    return P, Obstacles(names=[f"/S{i}" for i in range(S)], centers=C, radii=R)


def test_every_sphere_within_reach_is_kept_and_far_ones_dropped():
    """Brute force over bones, spheres and frames: every sphere whose capsule gap ever
    falls within ``reach`` is kept (no false negative); the culled set is much
    smaller than all of them, so the test could fail either way."""
    rng = np.random.default_rng(3)
    P, obst = _random_scene(rng)
    bones = np.array([(j, j + 1) for j in range(P.shape[1] - 1)])
    rb, reach = 0.08, 0.4
    near, ids = cull(obst, P, reach + rb)
    g = sphere_gaps(P, bones, obst.centers, obst.radii, rb).min(axis=(0, 1))
    must = np.flatnonzero(g <= reach)
    assert must.size > 10
    assert set(must) <= set(ids)
    assert ids.size < 0.6 * obst.n_spheres
    # kept spheres keep their order and their values at every frame
    np.testing.assert_array_equal(near.centers, obst.centers[:, ids])
    np.testing.assert_array_equal(near.radii, obst.radii[:, ids])
    # and the cull is tight to the chunk boxes: a dropped sphere is farther than reach
    lo, hi = chunk_bounds(P, 8)
    far = np.setdiff1d(np.arange(obst.n_spheres), ids)
    ck = np.arange(P.shape[0]) // 8
    d = np.linalg.norm(np.maximum(np.maximum(lo[ck][:, None] - obst.centers[:, far],
                                             obst.centers[:, far] - hi[ck][:, None]), 0), axis=-1)
    vis = obst.radii[:, far] > 0
    assert np.all((d - obst.radii[:, far])[vis] > reach + rb)


def test_sphere_set_round_trip():
    rng = np.random.default_rng(4)
    _, obst = _random_scene(rng, S=50, moving=10)
    sset = SphereSet.from_obstacles(obst)
    assert int((~sset.still).sum()) == 30  # 10 moving, 20 that blink
    back = sset.take(np.arange(50))
    np.testing.assert_array_equal(back.centers, obst.centers)
    np.testing.assert_array_equal(back.radii, obst.radii)


@requires_shared()
def test_5000_far_spheres_give_the_same_joints(tmp_path):
    """The kick with its two spheres, and the same shot with 5000 more small still
    spheres that never come within 3 m of the body: same joints to 1e-6 m, same
    penetration figures (the far spheres are culled before every stage)."""
    from longtake import write_far_spheres

    twin = SHOTS / "kick_two_spheres.usda"
    crowd = write_far_spheres(twin, tmp_path / "kick_far.usda", n=5000, min_dist=3.0)
    reps = {}
    for name, shot in (("twin", twin), ("crowd", crowd)):
        out = tmp_path / name
        rep = out / "r.json"
        assert main(["apply", str(shot), "--out", str(out), "--report", str(rep),
                     "--quiet"]) == 0
        reps[name] = (json.loads(rep.read_text())["skeletons"][0],
                      read_world(out / f"{shot.stem}.deformed.usda")[0])
    (a, Pa), (b, Pb) = reps["twin"], reps["crowd"]
    assert a["penetration_m"]["before"]["max"] > 0.1
    assert np.abs(Pa - Pb).max() <= 1e-6
    for k in ("before", "after"):
        assert b["penetration_m"][k]["sum"] == pytest.approx(a["penetration_m"][k]["sum"], abs=1e-9)
    assert b["iterations"] == a["iterations"]


@requires_shared()
def test_repeated_walk_windows_converge_on_their_own(tmp_path):
    """The walk with its sphere, played 4 times in a row (scripts/longtake.py): four
    windows, each cleared with the single clip's iterations, and each repetition
    displaced as the single clip is (same lattice problem, shifted)."""
    from longtake import write_repeated

    walk = SHOTS / "walk_still_sphere.usda"
    res = {}
    for k in (1, 4):
        shot = write_repeated(walk, tmp_path / f"walk_x{k}.usda", k)
        out = tmp_path / f"o{k}"
        assert main(["apply", str(shot), "--out", str(out), "--report", str(out / "r.json"),
                     "--quiet"]) == 0
        sk = json.loads((out / "r.json").read_text())["skeletons"][0]
        src = read_world(shot)[0]
        res[k] = (sk, read_world(out / f"{shot.stem}.deformed.usda")[0] - src)
    (one, d1), (four, d4) = res[1], res[4]
    assert one["penetration_m"]["before"]["max"] > 0.05
    assert four["lattice"]["windows"] == 4
    assert four["window_iterations"] == one["window_iterations"] * 4
    assert four["penetration_m"]["after"]["max"] <= 0.01
    assert four["penetration_m"]["before"]["sum"] == pytest.approx(
        4 * one["penetration_m"]["before"]["sum"], rel=1e-3)
    # each repetition gets the single clip's correction: the same up to the lattice's
    # discretisation (the grid falls differently on a shifted body: measured 1.1 cm on
    # two repetitions, 5e-5 m on the others, of a 10 cm correction)
    n = d1.shape[0]
    big = float(np.abs(d1).max())
    assert big > 0.05
    dev = [float(np.abs(d4[k * n:(k + 1) * n] - d1).max()) for k in range(4)]
    assert max(dev) <= 0.2 * big, dev


def test_best_effort_notes_are_per_window():
    """A window still deeper than the margin gets its own note (its times, its own
    iterations); a cleared window none; penetration outside every window one more."""
    from types import SimpleNamespace

    from usdlattice.methods.default import window_notes

    F = 100
    times = np.arange(F, dtype=float) + 1000
    pen = np.zeros((F, 2))
    pen[15, 0] = 0.004        # window 0: within the 1 cm margin
    pen[62, 1] = 0.05         # window 1: 5 cm left
    wins = [SimpleNamespace(frames=np.arange(10, 30), iterations=2),
            SimpleNamespace(frames=np.arange(50, 80), iterations=7)]
    notes = window_notes(pen, wins, times, 0.01, 9)
    assert len(notes) == 1
    assert "5.0 cm" in notes[0] and "window 1 (times 1050-1079)" in notes[0]
    assert "time 1062" in notes[0] and "after 7 iterations" in notes[0]
    pen[90, 0] = 0.03         # outside both windows
    notes = window_notes(pen, wins, times, 0.01, 9)
    assert len(notes) == 2 and "outside the deformed windows" in notes[1]
    assert "3.0 cm" in notes[1] and "after 9 iterations" in notes[1]


def test_direct_and_kd_tree_still_tests_agree(monkeypatch):
    """Small sets of still spheres are tested against every chunk box directly (no
    scipy.spatial import); large ones through a cKDTree: the same spheres either way."""
    from usdlattice.solve import broadphase

    rng = np.random.default_rng(5)
    for S, F in ((3, 40), (400, 60), (3000, 200)):
        P = rng.normal(scale=0.3, size=(F, 10, 3)) + np.linspace(0, 3, F)[:, None, None] * [1, 0, 0]
        C = rng.uniform(-4, 7, size=(S, 3))
        R = rng.uniform(0.05, 0.4, size=S)
        lo, hi = chunk_bounds(P, 8)
        got = {}
        for pairs in (0, 10 ** 12):
            monkeypatch.setattr(broadphase, "DIRECT_PAIRS", pairs)
            got[pairs] = broadphase._near_still(C, R, lo, hi, 0.4)
        np.testing.assert_array_equal(got[0], got[10 ** 12])
        assert 0 < got[0].size < S or S == 3


def test_a_few_still_spheres_do_not_import_scipy_spatial():
    import subprocess
    import sys

    code = ("import sys, numpy as np\n"
            "from usdlattice.solve.broadphase import SphereSet\n"
            "s = SphereSet(names=['/a', '/b'], n_frames=30, still=np.ones(2, bool),\n"
            "              still_centers=np.array([[0., 1, 0], [9, 9, 9]]), still_radii=np.ones(2),\n"
            "              moving_index=np.zeros(0, int), moving_centers=np.zeros((30, 0, 3)),\n"
            "              moving_radii=np.zeros((30, 0)))\n"
            "assert list(s.near(np.zeros((30, 4, 3)), 0.5)) == [0]\n"
            "print('scipy.spatial' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _strewn(seed, F=300, J=10, S=12):
    """A body walking 20 m along x with spheres strewn along its path (some absent)."""
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(F, J, 3)) * 0.3 + np.linspace(0, 20, F)[:, None, None] * [1, 0, 0]
    bones = np.array([[i, i + 1] for i in range(J - 1)])
    C = rng.uniform(0, 20, size=(F, S, 3)) * [1, 0.05, 0.05]
    R = rng.uniform(0.1, 0.6, size=(F, S))
    R[:, 0] = 0.0
    R[5] = 0.0
    return P, bones, C, R


def test_within_frame_cull_gives_every_pair_the_same_depth_and_gap():
    """The frame-by-frame broad phase (``near_pairs``) computes only pairs whose sphere
    reaches the frame's body box; depths, closest points where they matter, and each
    frame's smallest gap equal the all-pairs values exactly."""
    from usdlattice.solve.body import (_bone_sphere_distance, capsule_penetration,
                                       min_sphere_gap, near_pairs, sphere_gaps)

    for seed in range(6):
        P, bones, C, R = _strewn(seed)
        rb = 0.08 if seed % 2 else np.random.default_rng(seed).uniform(0.02, 0.1, (len(bones), 1))
        near = near_pairs(P, bones, C, R, rb)
        assert 0.0 < near.mean() < 0.2        # the cull is really taken on this take
        d, s = _bone_sphere_distance(P, bones, C)
        dense = np.where(R[:, None] > 0, np.maximum(0.0, R[:, None] + rb - d), 0.0)
        depth, sp = capsule_penetration(P, bones, C, R, rb)
        assert (dense > 0).sum() > 50
        np.testing.assert_array_equal(depth, dense)
        np.testing.assert_array_equal(np.where(dense > 0, sp, 0.0), np.where(dense > 0, s, 0.0))
        g = sphere_gaps(P, bones, C, R, rb).min(axis=(1, 2))
        m = min_sphere_gap(P, bones, C, R, rb)
        assert np.isinf(m[5]) and np.isinf(g[5])
        np.testing.assert_array_equal(m, g)


# --------------------------------------------------------------------------- enclosures
def test_a_sphere_holding_the_whole_body_on_every_frame_is_an_enclosure():
    from usdlattice.solve.broadphase import enclosing

    rng = np.random.default_rng(5)
    F, J = 40, 15
    P = rng.normal(scale=0.4, size=(F, J, 3)) + [0.0, 1.0, 0.0]
    far = float(np.linalg.norm(P - [0.0, 1.0, 0.0], axis=-1).max())
    C = np.zeros((F, 5, 3)) + [0.0, 1.0, 0.0]
    R = np.zeros((F, 5))
    R[:, 0] = 100.0                 # a dome
    R[:, 1] = far + 0.09            # just holds every joint and its 8 cm around it
    R[:, 2] = far + 0.07            # not quite: a joint's surface reaches out of it
    R[:, 3] = 100.0
    C[F // 2:, 3] += [300.0, 0.0, 0.0]    # moves away: half the clip the body is outside
    R[:10, 4] = 100.0               # there on 10 frames only, holding the body on each
    obst = Obstacles(names=[f"/S{i}" for i in range(5)], centers=C, radii=R)
    assert enclosing(obst, P, 0.08).tolist() == [True, True, False, False, True]
    # a ball over the character, not a dome: smaller than the least radius, an obstacle
    assert enclosing(obst, P, 0.08, min_radius=far + 1.0).tolist() == [True, False, False,
                                                                        False, True]


def test_a_dome_is_left_out_said_once_and_the_motion_untouched(tmp_path, capsys):
    # the walk sample with its ball grown to a 100 m dome around the set: apply says so,
    # leaves the motion as it was (no edit takes a character out of a dome) and evaluate
    # measures no penetration either
    src = (Path(__file__).resolve().parents[1] / "samples" / "walk_still_sphere.usda").read_text()
    assert "double radius = 25" in src
    stage = tmp_path / "dome.usda"
    stage.write_text(src.replace("double radius = 25", "double radius = 10000"))
    rep = tmp_path / "r.json"
    assert main(["apply", str(stage), "--out", str(tmp_path / "out"), "--report", str(rep)]) == 0
    err = capsys.readouterr().err
    said = [ln for ln in err.splitlines() if "hold the whole body" in ln]
    assert len(said) == 1 and "/Obstacles/Ball, radius 100 m" in said[0], err
    P0, _, _ = read_world(stage)
    P1, _, _ = read_world(tmp_path / "out" / "dome.deformed.usda")
    assert np.array_equal(P0, P1)
    sk = json.loads(rep.read_text())["skeletons"][0]
    assert sk["penetration_m"]["before"]["max"] == 0.0
    capsys.readouterr()
    assert main(["evaluate", str(stage), str(tmp_path / "out" / "dome.deformed.usda"),
                 "--json"]) == 0
    got = capsys.readouterr()
    ev = json.loads(got.out)
    # evaluate says it as apply does: one warning line, and in its JSON
    assert [ln for ln in got.err.splitlines() if "hold the whole body" in ln] == \
        [f"usdlattice: warning: {w}" for w in ev["warnings"]]
    assert len(ev["warnings"]) == 1 and said[0].endswith(ev["warnings"][0])
    assert ev["skeletons"][0]["penetration_m"]["before"]["max"] == 0.0
    # a 3 m ball that holds the walker on every frame (under three times its height) is
    # still an obstacle: the walk moves out of it
    stage2 = tmp_path / "boulder.usda"
    stage2.write_text(src.replace("double radius = 25", "double radius = 300")
                      .replace("(45, 140, 0)", "(45, 100, 0)"))
    assert main(["apply", str(stage2), "--out", str(tmp_path / "out2"), "--quiet"]) == 0
    assert "hold the whole body" not in capsys.readouterr().err
    P2, _, _ = read_world(tmp_path / "out2" / "boulder.deformed.usda")
    assert np.abs(P2 - P0).max() > 0.05


def test_a_sphere_hidden_at_every_time_is_named(tmp_path, capsys):
    """Visibility is an obstacle's on/off: the walk sample's ball made invisible leaves the
    motion as it is, and one warning names it (a hidden collision proxy used to be dropped
    with no word, and the run said only that no obstacle touched the body)."""
    import shutil

    from helpers import run_cli
    from pxr import Usd, UsdGeom

    src = tmp_path / "walk.usda"
    shutil.copyfile(Path(__file__).resolve().parents[1] / "samples" / "walk_still_sphere.usda",
                    src)
    st = Usd.Stage.Open(str(src))
    balls = [p for p in st.Traverse() if p.IsA(UsdGeom.Sphere)]
    assert len(balls) == 1
    UsdGeom.Imageable(balls[0]).MakeInvisible()
    st.GetRootLayer().Save()
    r = run_cli(capsys, ["apply", src, "--out", tmp_path / "out", "--method", "paper"])
    assert r.code == 0, r.err
    warn = [ln for ln in r.err.splitlines() if "invisible" in ln]
    assert warn == [f"usdlattice: warning: 1 sphere(s) invisible (or of radius 0) at every "
                    f"time are not obstacles, the first {balls[0].GetPath()}; make them visible "
                    "to avoid them"], r.err
    assert "no obstacle touches the body" in r.err
