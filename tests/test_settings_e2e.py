"""Issue 7: settings authored in the stage (usdLattice schema), end to end through ``apply``.

README, "The usdLattice USD schema": settings are taken in the order command-line
option > value authored on the Skeleton > value on its SkelRoot > default; the
attributes are read by name (the API schema need not be applied); spheres with
``usdlattice:enabled = false`` are not obstacles; ``usdlattice:padding`` adds to a
sphere's radius.

Every test authors on a copy of a bundled sample in ``tmp_path`` (most in a new,
stronger layer that sublayers the copy, as a pipeline would), runs
``usdlattice apply`` in-process and checks the ``--report`` JSON and the written
layers, with measured values (lattice spacing, penetration depths, sample values).
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import usdlattice  # noqa: F401  - registers the schema before any stage opens
from helpers import run_cli, temp_leftovers
from pxr import Sdf, Usd, UsdGeom

SAMPLES = Path(__file__).resolve().parents[1] / "samples"
SAMPLE = "walk_still_sphere.usda"   # metersPerUnit 0.01, one still sphere, 90 frames
SKEL = "/Character/Skel"
ROOT = "/Character"
BALL = "/Obstacles/Ball"
#: Quick and solver-independent enough for settings tests (method given where it matters).
PAPER = ["--method", "paper", "--quiet"]

_TYPES = {
    "usdlattice:cellSize": Sdf.ValueTypeNames.Float,
    "usdlattice:bodyRadius": Sdf.ValueTypeNames.Float,
    "usdlattice:margin": Sdf.ValueTypeNames.Float,
    "usdlattice:padding": Sdf.ValueTypeNames.Float,
    "usdlattice:maxIterations": Sdf.ValueTypeNames.Int,
    "usdlattice:romMargin": Sdf.ValueTypeNames.Float,
    "usdlattice:method": Sdf.ValueTypeNames.Token,
    "usdlattice:enabled": Sdf.ValueTypeNames.Bool,
}
_METADATA = ("metersPerUnit", "upAxis", "timeCodesPerSecond", "framesPerSecond",
             "startTimeCode", "endTimeCode", "defaultPrim")


def _author(prim, values: dict, api: str | None = None):
    if api:
        assert prim.ApplyAPI(api), f"cannot apply {api} to {prim.GetPath()}"
        assert prim.HasAPI(api)
    for name, value in values.items():
        if api:
            attr = prim.GetAttribute(name)
            assert attr, f"{api} does not define {name}: the schema plugin is not registered"
            assert attr.Set(value)
        else:
            attr = prim.CreateAttribute(name, _TYPES[name], custom=False,
                                        variability=Sdf.VariabilityUniform)
            assert attr.Set(value)


def make_shot(tmp_path: Path, skel=None, root=None, ball=None, api=False, sample=SAMPLE,
              in_copy=False) -> Path:
    """A copy of ``sample`` under ``tmp_path/src`` and, unless ``in_copy``, a new layer
    ``tmp_path/shot.usda`` that sublayers it and carries the authored settings (``over``
    specs). Returns the stage to run ``apply`` on."""
    src_dir = tmp_path / "src"
    src_dir.mkdir(parents=True, exist_ok=True)
    copy = src_dir / sample
    shutil.copyfile(SAMPLES / sample, copy)
    if in_copy:
        path = copy
    else:
        src_layer = Sdf.Layer.FindOrOpen(str(copy))
        path = tmp_path / "shot.usda"
        layer = Sdf.Layer.CreateNew(str(path))
        for key in _METADATA:  # stage metadata comes from the root layer
            if src_layer.pseudoRoot.HasInfo(key):
                layer.pseudoRoot.SetInfo(key, src_layer.pseudoRoot.GetInfo(key))
        layer.subLayerPaths.append(f"./src/{sample}")
        layer.Save()
    stage = Usd.Stage.Open(str(path))
    for prim_path, values, schema in ((SKEL, skel, "LatticeDeformerAPI"),
                                      (ROOT, root, "LatticeDeformerAPI"),
                                      (BALL, ball, "LatticeObstacleAPI")):
        if values:
            prim = stage.GetPrimAtPath(prim_path)
            assert prim, prim_path
            _author(prim, values, schema if api else None)
    stage.GetRootLayer().Save()
    return path


def apply(capsys, tmp_path, stage, *args, out="out", expect=0):
    out_dir = tmp_path / out
    report = tmp_path / f"{out}.json"
    r = run_cli(capsys, ["apply", stage, "--out", out_dir, "--report", report, *args])
    assert r.code == expect, r.err
    if expect != 0:
        return r, None
    rep = json.loads(report.read_text())
    assert len(rep["skeletons"]) == 1
    return r, rep["skeletons"][0]


def lattice_spacing(lattice_path: Path) -> tuple:
    """Cell edge (m) measured on every Rest mesh of the lattice layer, and the shapes."""
    stage = Usd.Stage.Open(str(lattice_path))
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    rests = [p for p in stage.Traverse() if p.GetName() == "Rest" and p.IsA(UsdGeom.Mesh)]
    assert rests, f"no Rest mesh in {lattice_path}"
    steps, shapes = [], []
    for prim in rests:
        P = np.array(UsdGeom.Mesh(prim).GetPointsAttr().Get(), dtype=float) * mpu
        shape = []
        for a in range(3):
            u = np.unique(np.round(P[:, a], 5))
            shape.append(len(u))
            steps.extend(np.diff(u))
        assert np.prod(shape) == len(P), "Rest points are not a full regular grid"
        shapes.append(shape)
    steps = np.asarray(steps)
    h = float(np.median(steps))
    assert np.allclose(steps, h, atol=2e-5), f"irregular lattice spacing {steps.min()}..{steps.max()}"
    return h, shapes


def _pen_max(rep, when="before"):
    return rep["penetration_m"][when]["max"]


def _body_pen_max(rep, when="before"):
    """Deepest penetration of the body the run cleared (the skinned mesh where the skin
    was the body, the capsules otherwise)."""
    if rep.get("body", {}).get("kind") == "skin":
        return rep["metrics"]["skin_penetration_m"][when]["max"]
    return _pen_max(rep, when)


# --------------------------------------------------------------------------- precedence
def test_defaults_without_authored_settings(tmp_path, capsys):
    stage = make_shot(tmp_path)
    _, rep = apply(capsys, tmp_path, stage, "--quiet")
    assert rep["method"] == "default"
    assert rep["settings"] == {"cell_size_m": 0.1, "body_radius_m": 0.08, "margin_m": 0.01,
                               "method": "default", "max_iterations": 16,
                               "rom_margin_deg": 30.0, "solver": "ours"}
    h, _ = lattice_spacing(tmp_path / "out" / "shot.lattice.usda")
    assert h == pytest.approx(0.1, abs=1e-5)


def test_cell_size_authored_on_skeleton(tmp_path, capsys):
    stage = make_shot(tmp_path, skel={"usdlattice:cellSize": 0.2})
    _, rep = apply(capsys, tmp_path, stage, *PAPER)
    assert rep["lattice"]["cell_size_m"] == 0.2          # float 0.2 reads back as 0.2
    assert rep["settings"]["cell_size_m"] == 0.2
    h, shapes = lattice_spacing(tmp_path / "out" / "shot.lattice.usda")
    assert h == pytest.approx(0.2, abs=1e-5)             # 20 stage units at metersPerUnit 0.01
    assert shapes[0] == rep["lattice"]["shape"]


def test_cli_cell_size_beats_authored(tmp_path, capsys):
    stage = make_shot(tmp_path, skel={"usdlattice:cellSize": 0.2},
                      root={"usdlattice:cellSize": 0.25})
    _, rep = apply(capsys, tmp_path, stage, "--cell-size", "0.15", *PAPER)
    assert rep["lattice"]["cell_size_m"] == 0.15
    h, _ = lattice_spacing(tmp_path / "out" / "shot.lattice.usda")
    assert h == pytest.approx(0.15, abs=1e-5)


def test_skelroot_value_used_when_skeleton_has_none(tmp_path, capsys):
    stage = make_shot(tmp_path, root={"usdlattice:cellSize": 0.2})
    _, rep = apply(capsys, tmp_path, stage, *PAPER)
    assert rep["lattice"]["cell_size_m"] == 0.2
    h, _ = lattice_spacing(tmp_path / "out" / "shot.lattice.usda")
    assert h == pytest.approx(0.2, abs=1e-5)


def test_skeleton_value_beats_skelroot_value(tmp_path, capsys):
    stage = make_shot(tmp_path, skel={"usdlattice:cellSize": 0.25},
                      root={"usdlattice:cellSize": 0.2, "usdlattice:bodyRadius": 0.06})
    _, rep = apply(capsys, tmp_path, stage, *PAPER)
    assert rep["lattice"]["cell_size_m"] == 0.25
    # per setting: what the Skeleton does not author still comes from the SkelRoot
    assert rep["settings"]["body_radius_m"] == 0.06
    h, _ = lattice_spacing(tmp_path / "out" / "shot.lattice.usda")
    assert h == pytest.approx(0.25, abs=1e-5)


def test_authored_method(tmp_path, capsys):
    stage = make_shot(tmp_path, skel={"usdlattice:method": "paper"})
    _, rep = apply(capsys, tmp_path, stage, "--quiet")
    assert rep["method"] == "paper"
    assert rep["settings"]["method"] == "paper"
    assert rep["lattice"]["windows"] == 1
    # the paper's single pass leaves penetration behind on this sample (default: none)
    assert _pen_max(rep, "after") > 0.02
    # and the command line wins over it
    _, rep2 = apply(capsys, tmp_path, stage, "--method", "default", "--quiet", out="out2")
    assert rep2["method"] == "default"
    assert _body_pen_max(rep2, "after") < 0.005


def test_authored_body_radius_margin_iterations(tmp_path, capsys):
    _, base = apply(capsys, tmp_path, make_shot(tmp_path / "a"), "--quiet", out="base")
    stage = make_shot(tmp_path / "b", skel={"usdlattice:bodyRadius": 0.06,
                                            "usdlattice:margin": 0.03,
                                            "usdlattice:maxIterations": 1})
    _, rep = apply(capsys, tmp_path, stage, "--quiet")
    s = rep["settings"]
    assert (s["body_radius_m"], s["margin_m"], s["max_iterations"]) == (0.06, 0.03, 1)
    assert rep["method"] == "default"
    assert 1 <= rep["iterations"] <= 1
    # penetration is measured with capsules of the effective body radius: 2 cm thinner
    # capsules penetrate the same still sphere exactly 2 cm less at the deepest frame
    assert _pen_max(base) > 0.05
    assert _pen_max(rep) == pytest.approx(_pen_max(base) - 0.02, abs=1e-9)


def test_api_schema_applied(tmp_path, capsys):
    """``prim.ApplyAPI("LatticeDeformerAPI")`` works because ``import usdlattice``
    registered the schema; the schema's attributes then carry the values."""
    stage = make_shot(tmp_path, api=True,
                      skel={"usdlattice:cellSize": 0.2, "usdlattice:method": "paper"},
                      root={"usdlattice:bodyRadius": 0.07},
                      ball={"usdlattice:padding": 0.0})
    layer = Sdf.Layer.FindOrOpen(str(stage))
    spec = layer.GetPrimAtPath(SKEL)
    assert "LatticeDeformerAPI" in list(spec.GetInfo("apiSchemas").GetAddedOrExplicitItems())
    _, rep = apply(capsys, tmp_path, stage, "--quiet")
    assert rep["method"] == "paper"
    assert rep["lattice"]["cell_size_m"] == 0.2
    assert rep["settings"]["body_radius_m"] == 0.07
    h, _ = lattice_spacing(tmp_path / "out" / "shot.lattice.usda")
    assert h == pytest.approx(0.2, abs=1e-5)


def test_applied_api_fallbacks_are_not_authored(tmp_path, capsys):
    """Applying the API alone (schema fallbacks only) changes nothing; the CLI still wins."""
    stage = make_shot(tmp_path, in_copy=True)
    st = Usd.Stage.Open(str(stage))
    assert st.GetPrimAtPath(SKEL).ApplyAPI("LatticeDeformerAPI")
    st.GetRootLayer().Save()
    _, rep = apply(capsys, tmp_path, stage, "--cell-size", "0.12", *PAPER)
    assert rep["lattice"]["cell_size_m"] == 0.12
    assert rep["settings"]["body_radius_m"] == 0.08


# --------------------------------------------------------------------------- enabled / padding
def _anim_samples(layer_path, anim_path, name):
    layer = Sdf.Layer.FindOrOpen(str(layer_path))
    attr = f"{anim_path}.{name}"
    times = layer.ListTimeSamplesForPath(attr)
    return {t: np.array(layer.QueryTimeSample(attr, t)) for t in times}


def test_skeleton_disabled_leaves_motion_unchanged(tmp_path, capsys):
    stage = make_shot(tmp_path, skel={"usdlattice:enabled": False})
    r, rep = apply(capsys, tmp_path, stage)
    assert any("usdlattice:enabled is false" in ln for ln in r.err_lines), r.err
    anim = tmp_path / "out" / "shot.anim.usda"
    src = tmp_path / "src" / SAMPLE
    for name in ("translations", "rotations", "scales"):
        new = _anim_samples(anim, "/Character/Skel/Anim", name)
        old = _anim_samples(src, "/Character/Skel/Anim", name)
        assert sorted(new) == sorted(old) and len(new) == 90
        for t in old:
            assert np.array_equal(new[t], old[t]), f"{name} at {t} changed"
    # the source still penetrates the sphere, and so does the (unchanged) result
    b, a = rep["penetration_m"]["before"], rep["penetration_m"]["after"]
    assert b["max"] > 0.05
    assert a == b


@pytest.mark.parametrize("api", [False, True], ids=["attribute", "LatticeObstacleAPI"])
def test_disabled_sphere_is_not_an_obstacle(tmp_path, capsys, api):
    stage = make_shot(tmp_path, ball={"usdlattice:enabled": False}, api=api)
    _, rep = apply(capsys, tmp_path, stage, *PAPER)
    assert rep["penetration_m"]["before"] == {"sum": 0.0, "max": 0.0, "frames": 0}
    assert rep["lattice"]["targets"] == 0
    # the same stage with the sphere enabled penetrates
    stage2 = make_shot(tmp_path / "on", ball={"usdlattice:enabled": True}, api=api)
    _, rep2 = apply(capsys, tmp_path, stage2, *PAPER, out="on_out")
    assert _pen_max(rep2) > 0.05


@pytest.mark.parametrize("api", [False, True], ids=["attribute", "LatticeObstacleAPI"])
def test_sphere_padding_adds_to_radius(tmp_path, capsys, api):
    _, base = apply(capsys, tmp_path, make_shot(tmp_path / "a"), *PAPER, out="base")
    stage = make_shot(tmp_path / "b", ball={"usdlattice:padding": 0.05}, api=api)
    _, rep = apply(capsys, tmp_path, stage, *PAPER)
    # the deepest frame goes 5 cm deeper, and more frames count as penetrating
    assert _pen_max(rep) == pytest.approx(_pen_max(base) + 0.05, abs=1e-9)
    assert rep["penetration_m"]["before"]["frames"] > base["penetration_m"]["before"]["frames"]
    assert rep["penetration_m"]["before"]["sum"] > base["penetration_m"]["before"]["sum"] + 0.5


# --------------------------------------------------------------------------- invalid values
@pytest.mark.parametrize("prim_path,name,value,words", [
    (SKEL, "usdlattice:cellSize", -0.2, "> 0"),
    (SKEL, "usdlattice:cellSize", 0.0, "> 0"),
    (SKEL, "usdlattice:cellSize", float("nan"), "finite"),
    (SKEL, "usdlattice:bodyRadius", 0.0, "> 0"),
    (SKEL, "usdlattice:margin", -0.01, ">= 0"),
    (SKEL, "usdlattice:maxIterations", -3, ">= 0"),
    (SKEL, "usdlattice:method", "fancy", "default, paper"),
    (ROOT, "usdlattice:cellSize", float("inf"), "finite"),
    (BALL, "usdlattice:padding", -0.05, ">= 0"),
])
def test_invalid_authored_value_is_one_line_error(tmp_path, capsys, prim_path, name, value,
                                                  words):
    kind = {SKEL: "skel", ROOT: "root", BALL: "ball"}[prim_path]
    stage = make_shot(tmp_path, **{kind: {name: value}})
    r, _ = apply(capsys, tmp_path, stage, *PAPER, expect=1)
    assert len(r.err_lines) == 1, r.err
    line = r.err_lines[0]
    assert line.startswith("usdlattice: error: ")
    assert f"{prim_path}.{name}" in line
    assert words in line
    assert "Traceback" not in r.err
    # nothing was written
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())
    assert temp_leftovers(tmp_path) == []


@pytest.mark.parametrize("prim_path,name,value", [
    (SKEL, "usdlattice:margin", 1e6),
    (ROOT, "usdlattice:bodyRadius", 1e6),
    (SKEL, "usdlattice:cellSize", 1e30),   # (a float attribute: 1e100 is inf)
])
def test_an_authored_length_many_times_the_body_is_named_as_authored(tmp_path, capsys,
                                                                       prim_path, name, value):
    """A margin, body radius or cell size authored on the stage far beyond the body is
    refused naming the attribute that holds it (it had said ``--margin``, an option the
    TD never gave)."""
    kind = {SKEL: "skel", ROOT: "root"}[prim_path]
    stage = make_shot(tmp_path, **{kind: {name: value}})
    r, _ = apply(capsys, tmp_path, stage, expect=1)
    assert len(r.err_lines) == 1, r.err
    line = r.err_lines[0]
    assert line.startswith("usdlattice: error: ") and "times the body" in line, line
    assert f"{prim_path}.{name}" in line and " --" not in line.split(" m is ")[0], line
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_invalid_value_on_skelroot_shadowed_by_skeleton_is_fine(tmp_path, capsys):
    """Only the winning value is validated (settings.authored_deformer_settings)."""
    stage = make_shot(tmp_path, skel={"usdlattice:cellSize": 0.2},
                      root={"usdlattice:cellSize": -1.0})
    _, rep = apply(capsys, tmp_path, stage, *PAPER)
    assert rep["lattice"]["cell_size_m"] == 0.2



def test_rom_margin_authored_then_cli(tmp_path, capsys):
    """``usdlattice:romMargin`` on the Skeleton is used (and measured with); the command
    line's ``--rom-margin`` wins over it."""
    stage = make_shot(tmp_path / "r", skel={"usdlattice:romMargin": 12.5})
    _, rep = apply(capsys, tmp_path, stage, "--quiet")
    assert rep["settings"]["rom_margin_deg"] == 12.5
    assert rep["metrics"]["plausibility"]["rom_excess_deg"]["margin_deg"] == 12.5
    _, rep2 = apply(capsys, tmp_path, stage, "--quiet", "--rom-margin", "40", out="out2")
    assert rep2["settings"]["rom_margin_deg"] == 40.0
