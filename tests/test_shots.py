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
    rc = main(["apply", str(shot), "--out", str(out), "--report", str(report), "--quiet",
               "--solver", SOLVER, *extra])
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
    sk = results[shot]["default"]["skeletons"][0]
    m = sk["metrics"]
    assert sk["penetration_m"]["before"]["max"] > 0.05
    assert sk["penetration_m"]["after"]["max"] <= 0.01
    assert m["foot_slip_m"]["max"] <= 0.01
    assert m["idle_displacement_m"]["mean"] <= 0.005
    assert m["acceleration_ratio"] <= 1.25
    assert m["bone_length_change"]["max_relative"] < 1e-4


def test_walk_paper_pass_drops_sum_by_a_third(results):
    pen = results["walk_still_sphere"]["paper"]["skeletons"][0]["penetration_m"]
    assert pen["after"]["sum"] <= (2 / 3) * pen["before"]["sum"]


def test_sources_are_unchanged(results, source_hashes):
    assert _hashes() == source_hashes


@pytest.mark.parametrize("shot", [s.stem for s in SHOTS])
def test_round_trip_gives_solver_positions(results, shot, tmp_path):
    from usdlattice import read
    from usdlattice.avoid import Settings, deform

    src = SHARED / "shots" / f"{shot}.usda"
    stage = read.open_stage(str(src))
    info = read.stage_info(stage, str(src))
    (sk, an), = read.select_skeletons(stage, str(src))
    sd = read.read_skeleton(stage, info, sk, an)
    obst = read.read_obstacles(stage, info, sd.motion.times)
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
