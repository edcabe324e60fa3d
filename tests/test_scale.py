"""Any size of character: the same shot scaled by 0.07 (a toy) or by 10 (a giant), with
``--body-radius`` and ``--cell-size`` scaled alike, gives the same result in relative terms.

Two ways of scaling a shared shot, as real assets come:

- **metersPerUnit**: a root layer that sublayers the shot with ``metersPerUnit`` times the factor
  (the same numbers in the file mean a smaller or larger character);
- **a transform**: the shot's ``/Character`` and ``/Obstacles`` referenced under an Xform with a
  uniform ``xformOp:scale`` (the skeleton's world transform and the spheres scale together).

Measured: the deformed joints divided by the factor against the unscaled run's, relative to the
character's height; penetration, foot slide, plant shift and idle displacement divided by the
factor; frames deeper than the (scaled) threshold, iterations and windows equal.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from helpers import SHOTS, read_world, requires_shared, run_cli

pytestmark = requires_shared()

FACTORS = (0.07, 10.0)


def _mpu_stage(tmp, shot, factor):
    src = SHOTS / shot
    text = src.read_text()
    head = text[: text.index(")") + 1]
    mpu = float(head.split("metersPerUnit = ")[1].split()[0])
    layer = head.replace(f"metersPerUnit = {head.split('metersPerUnit = ')[1].split()[0]}",
                         f"metersPerUnit = {mpu * factor!r}")
    layer = layer.split("subLayers")[0] + f"subLayers = [\n        @{src.resolve()}@\n    ]\n" + \
        layer[layer.index("timeCodesPerSecond"):]
    out = tmp / f"{src.stem}.mpu.usda"
    out.write_text(layer + "\n")
    return out, "/Character/Skel"


def _xform_stage(tmp, shot, factor):
    src = SHOTS / shot
    text = src.read_text()
    head = text[: text.index(")") + 1]
    head = head.split("subLayers")[0] + head[head.index("timeCodesPerSecond"):]
    head = head.replace('defaultPrim = "Character"', 'defaultPrim = "World"')
    body = f'''
def Xform "World"
{{
    double3 xformOp:scale = ({factor!r}, {factor!r}, {factor!r})
    uniform token[] xformOpOrder = ["xformOp:scale"]

    def "Character" (prepend references = @{src.resolve()}@</Character>)
    {{
    }}

    def "Obstacles" (prepend references = @{src.resolve()}@</Obstacles>)
    {{
    }}
}}
'''
    out = tmp / f"{src.stem}.xform.usda"
    out.write_text(head + "\n" + body)
    return out, "/World/Character/Skel"


def _run(capsys, stage, out_dir, factor):
    rep = out_dir / "report.json"
    r = run_cli(capsys, ["apply", stage, "--out", out_dir, "--report", rep, "--quiet",
                         "--body-radius", repr(0.08 * factor), "--cell-size", repr(0.1 * factor)])
    assert r.code == 0, r.err
    report = json.loads(rep.read_text())
    return report["skeletons"][0], out_dir / f"{stage.stem}.deformed.usda"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The unscaled shots' reports and deformed joints (default settings)."""
    from usdlattice.cli import main

    out = {}
    for shot in ("walk_still_sphere.usda", "kick_two_spheres.usda"):
        d = tmp_path_factory.mktemp("ref")
        rep = d / "report.json"
        assert main(["apply", str(SHOTS / shot), "--out", str(d), "--report", str(rep),
                     "--quiet"]) == 0
        P, _, _ = read_world(d / shot.replace(".usda", ".deformed.usda"))
        out[shot] = (json.loads(rep.read_text())["skeletons"][0], P)
    return out


@pytest.mark.parametrize("how", ["mpu", "xform"])
@pytest.mark.parametrize("factor", FACTORS)
@pytest.mark.parametrize("shot", ["walk_still_sphere.usda", "kick_two_spheres.usda"])
def test_scaled_shot_same_result_in_relative_terms(tmp_path, capsys, reference, shot, factor, how):
    ref_rep, ref_P = reference[shot]
    stage, skel = (_mpu_stage if how == "mpu" else _xform_stage)(tmp_path, shot, factor)
    rep, deformed = _run(capsys, stage, tmp_path / "out", factor)
    P, _, _ = read_world(deformed, skel)
    height = float(np.ptp(ref_P[..., 1]))
    # joints: the scaled result divided by the factor is the reference's, to 1e-5 of the height
    # (float32 translations in the written layer round at ~1e-7 of the values)
    dev = float(np.abs(P / factor - ref_P).max()) / height
    assert dev < 1e-5, f"{shot} x{factor} via {how}: joints differ by {dev:.2e} of the height"
    pb, pa = rep["penetration_m"]["before"], rep["penetration_m"]["after"]
    rb, ra = ref_rep["penetration_m"]["before"], ref_rep["penetration_m"]["after"]
    assert pb["max"] / factor == pytest.approx(rb["max"], rel=1e-6, abs=1e-9)
    assert pb["frames"] == rb["frames"] and pa["frames"] == ra["frames"]
    assert pa["max"] / factor == pytest.approx(ra["max"], abs=1e-4)
    m, mr = rep["metrics"], ref_rep["metrics"]
    for key in ("foot_slip_m", "plant_shift_m", "idle_displacement_m"):
        assert m[key]["max"] / factor == pytest.approx(mr[key]["max"], abs=1e-4 * height), key
    assert m["idle_displacement_m"]["frames"] == mr["idle_displacement_m"]["frames"]
    assert m["acceleration_ratio"] == pytest.approx(mr["acceleration_ratio"], rel=1e-3)
    assert rep["iterations"] == ref_rep["iterations"]
    assert rep["lattice"]["windows"] == ref_rep["lattice"]["windows"]
    assert rep["lattice"]["shape"] == ref_rep["lattice"]["shape"]
    assert rep["settings"]["margin_m"] == pytest.approx(0.01 * factor)


# --- the defaults follow a toy or a giant -------------------------------------------------

@pytest.fixture(scope="module")
def walk_proportional(tmp_path_factory):
    """The unscaled walk run with the cell size and body radius in proportion to its size
    (what the defaults give a toy or a giant of it), and that proportion."""
    from usdlattice import constants as K
    from usdlattice.cli import main
    from usdlattice.solve.body import joint_classes

    P0, parents, _ = read_world(SHOTS / "walk_still_sphere.usda")
    body = joint_classes(P0, parents)[1]
    Pb = P0[:, body]
    s = float((Pb.max(axis=1) - Pb.min(axis=1)).max()) / K.REFERENCE_HEIGHT
    d = tmp_path_factory.mktemp("prop")
    rep = d / "report.json"
    assert main(["apply", str(SHOTS / "walk_still_sphere.usda"), "--out", str(d), "--report",
                 str(rep), "--quiet", "--body-radius", repr(K.BODY_RADIUS * s),
                 "--cell-size", repr(K.CELL_SIZE * s)]) == 0
    P, _, _ = read_world(d / "walk_still_sphere.deformed.usda")
    return json.loads(rep.read_text())["skeletons"][0], P, s


@pytest.mark.parametrize("how", ["mpu", "xform"])
@pytest.mark.parametrize("factor", FACTORS)
def test_defaults_follow_a_toy_or_a_giant(tmp_path, capsys, walk_proportional, factor, how):
    """No options: a toy (x0.07, 9.5 cm) or a giant (x10, 13.6 m) of the shared walk gets the
    cell size, body radius and margin in proportion to its size, so it deforms as the walk
    does with those lengths scaled to it. With the defaults of a person (8 cm capsules
    round a 9.5 cm toy, a 10 cm grid over a 13.6 m giant) the toy kept 7.8 cm of its 8.1
    cm penetration and the giant's lattice was refused (1.2 million vertices)."""
    ref_rep, ref_P, s = walk_proportional
    stage, skel = (_mpu_stage if how == "mpu" else _xform_stage)(tmp_path, "walk_still_sphere.usda",
                                                                 factor)
    rep_path = tmp_path / "out" / "report.json"
    r = run_cli(capsys, ["apply", stage, "--out", tmp_path / "out", "--report", rep_path, "--quiet"])
    assert r.code == 0, r.err
    rep = json.loads(rep_path.read_text())["skeletons"][0]
    st = rep["settings"]
    assert st["default_scale"] == pytest.approx(s * factor, rel=1e-6)
    assert st["body_radius_m"] == pytest.approx(0.08 * s * factor, rel=1e-6)
    assert st["cell_size_m"] == pytest.approx(0.1 * s * factor, rel=1e-6)
    assert st["margin_m"] == pytest.approx(0.01 * s * factor, rel=1e-6)
    P, _, _ = read_world(tmp_path / "out" / "walk_still_sphere.xform.deformed.usda"
                         if how == "xform" else tmp_path / "out" / "walk_still_sphere.mpu.deformed.usda",
                         skel)
    height = float(np.ptp(ref_P[..., 1]))
    dev = float(np.abs(P / factor - ref_P).max()) / height
    assert dev < 1e-5, f"x{factor} via {how}: joints differ by {dev:.2e} of the height"
    pa, ra = rep["penetration_m"]["after"], ref_rep["penetration_m"]["after"]
    assert rep["penetration_m"]["before"]["max"] / factor == pytest.approx(
        ref_rep["penetration_m"]["before"]["max"], rel=1e-6)
    assert pa["max"] / factor == pytest.approx(ra["max"], abs=1e-4) and pa["max"] < 0.01 * factor
    assert rep["lattice"]["shape"] == ref_rep["lattice"]["shape"]
    # evaluate's default radius is apply's for the character's size: the same penetration
    ev = run_cli(capsys, ["evaluate", stage, tmp_path / "out" / (stage.stem + ".deformed.usda"),
                          "--json"])
    assert ev.code == 0, ev.err
    got = json.loads(ev.out)
    assert got["body_radius_m"] == pytest.approx(st["body_radius_m"], rel=1e-9)
    assert got["skeletons"][0]["penetration_m"]["before"]["max"] == pytest.approx(
        rep["penetration_m"]["before"]["max"], rel=1e-6)


def test_default_scale_band():
    """1 for a person (0.75-3 m: the shared characters, whose layers the band leaves
    as they were), the size itself for a toy under 0.375 m or a giant over 6 m, continuous
    and increasing between."""
    from usdlattice.solve.size import _band_factor, default_scale

    s = np.geomspace(0.01, 100, 2001)
    g = np.array([_band_factor(v) for v in s])
    assert np.all(np.diff(g) > -1e-15), "the factor decreases somewhere"
    assert np.all(g[(s >= 0.5) & (s <= 2.0)] == 1.0)
    assert np.allclose(g[(s <= 0.25) | (s >= 4.0)], s[(s <= 0.25) | (s >= 4.0)])
    for edge in (0.25, 0.5, 2.0, 4.0):    # no jump at the band's edges
        lo, hi = _band_factor(edge * (1 - 1e-9)), _band_factor(edge * (1 + 1e-9))
        assert abs(hi - lo) < 1e-6 * edge
    for shot in ("walk_still_sphere.usda", "kick_two_spheres.usda", "cmu_walk_still_sphere.usda"):
        P, parents, _ = read_world(SHOTS / shot)
        assert default_scale(P, parents) == 1.0, shot
    P, parents, _ = read_world(SHOTS / "walk_still_sphere.usda")
    assert default_scale(0.07 * P, parents) == pytest.approx(0.07 * 1.357 / 1.5, rel=0.01)


def test_a_toy_cesiumman_counts_its_skin_frames_as_at_full_size(tmp_path, capsys):
    """The skin's frames over the depth that counts follow the character's size, as the
    capsules' do: CesiumMan at x0.07 (its skin the body) counts as many as at full size
    (it counted none: a fixed 5 mm is a third of a toy's body radius)."""
    from usdlattice.cli import main

    shot = "cesiumman_arm_sphere.usda"
    d = tmp_path / "ref"
    d.mkdir()
    rep = d / "report.json"
    assert main(["apply", str(SHOTS / shot), "--out", str(d), "--report", str(rep),
                 "--quiet"]) == 0
    ref = json.loads(rep.read_text())["skeletons"][0]["metrics"]["skin_penetration_m"]
    stage, _ = _mpu_stage(tmp_path, shot, 0.07)
    (tmp_path / "toy").mkdir()
    trep = tmp_path / "toy" / "report.json"
    assert main(["apply", str(stage), "--out", str(tmp_path / "toy"), "--report", str(trep),
                 "--quiet"]) == 0
    toy = json.loads(trep.read_text())["skeletons"][0]["metrics"]["skin_penetration_m"]
    assert ref["before"]["frames"] >= 10
    assert toy["before"]["frames"] == ref["before"]["frames"], (toy, ref)
    assert toy["before"]["max"] / 0.07 == pytest.approx(ref["before"]["max"], rel=1e-3)
