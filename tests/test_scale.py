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
