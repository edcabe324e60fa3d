"""A real client reads the result (issue 13, part 4): ``scripts/client_check.py``.

The fast tests check the pxr side of the comparison (positions in Blender's world:
meters, Y-up turned Z-up) and the matching of joints to bones on generated stages. The
end-to-end test imports a shared shot and its ``STEM.deformed.usda`` with Blender's own
USD importer; it needs ``.venv-client`` (``make client-check`` creates it; the bpy wheel
is large, so ``make test`` does not) and skips without it.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import stagebuilder as sb
import client_check as cc  # scripts/, on sys.path by tests/conftest.py

ROOT = Path(__file__).resolve().parents[1]
CLIENT_PYTHON = ROOT / ".venv-client" / "bin" / "python"


@pytest.mark.parametrize("up, units", [("Y", 0.01), ("Z", 1.0), ("Y", 0.056444)])
def test_pxr_side_is_in_blenders_world(tmp_path, up, units):
    """Meters, and a Y-up stage turned Z-up as Blender's importer turns it
    (+90 degrees about X: (x, y, z) -> (x, -z, y))."""
    clip = sb.figure(units=units, up=up)
    path, clip, sp, _ = sb.figure_stage(tmp_path / "s.usda", clip)
    times, joints, P, skel, info = cc.pxr_positions(path)
    ref, ref_times = sb.usd_positions_m(path, sp)
    np.testing.assert_array_equal(times, ref_times)
    if up == "Y":
        ref = np.stack([ref[..., 0], -ref[..., 2], ref[..., 1]], axis=-1)
    np.testing.assert_allclose(P, ref, rtol=0, atol=1e-12)
    assert skel == "Skel" and info == {"metersPerUnit": units, "upAxis": up}
    # Blender's world is Z-up: the figure stands along +Z, feet at 0
    assert P[0, :, 2].min() == pytest.approx(0.0, abs=1e-9) and np.ptp(P[0, :, 2]) > 1.5


def test_bones_are_matched_by_name_and_deviations_measured():
    joints = ["hips", "hips/chest", "hips/chest/head"]
    rng = np.random.default_rng(0)
    P = rng.normal(size=(4, 3, 3))
    names = ["head", "hips", "chest"]             # Blender's own bone order
    heads = P[:, [2, 0, 1]].copy()
    heads[2, 2] += [0.0, 2e-4, 0.0]               # Blender reads the chest 0.2 mm off at frame 2
    dev, B = cc.compare(joints, P, names, heads, "s.usda")
    np.testing.assert_allclose(B[:, 0], P[:, 0])
    assert dev.shape == (4, 3) and dev.max() == pytest.approx(2e-4)
    assert np.unravel_index(np.argmax(dev), dev.shape) == (2, 1)
    assert dev.max() > cc.TOLERANCE_M              # the check would fail on it
    with pytest.raises(SystemExit, match="no bone for joint"):
        cc.compare(joints, P, names[:2], heads[:, :2], "s.usda")


@pytest.mark.skipif(not CLIENT_PYTHON.exists(),
                    reason=".venv-client (the bpy wheel) is absent; make client-check creates it")
@sb.need_shared("shots", "walk_still_sphere.usda")
@sb.need_shared("shots", "cesiumman_arm_sphere.usda")
def test_blender_reads_source_and_result_as_pxr_composes_them(tmp_path, capsys):
    """The Bandai walk (cm, Y-up) and CesiumMan (Z-up skeleton under a rotating Xform):
    every bone head at every frame where pxr puts the joint."""
    shots = [sb.shared("shots", "walk_still_sphere.usda"),
             sb.shared("shots", "cesiumman_arm_sphere.usda")]
    rc = cc.main([str(s) for s in shots] + ["--client-python", str(CLIENT_PYTHON),
                                            "--out", str(tmp_path), "--json",
                                            str(tmp_path / "rows.json")])
    out = capsys.readouterr().out
    assert rc == 0, out
    rows = {r["shot"]: r for r in json.loads((tmp_path / "rows.json").read_text())}
    cesium, walk = rows["cesiumman_arm_sphere"], rows["walk_still_sphere"]
    # CesiumMan: within 1e-4 m, source and result (measured 4e-7 m)
    assert cesium["strict"] and cesium["max_dev_result_m"] <= 1e-4
    # the walk: Blender misreads the source itself by 1.3e-4 m (it travels 8 m; Blender's
    # bone rest orientations are head/tail/roll, 1e-5 off the joints'); the result no worse
    assert walk["max_dev_result_m"] <= walk["max_dev_source_m"] + 1e-5
    for r in (cesium, walk):
        assert r["ok"] and r["max_dev_deformation_m"] <= 1e-4
        assert r["blender"].startswith("5.0")
        # Blender sees the deformation: the result moves joints by centimetres in both readings
        assert r["moved_pxr_m"] > 0.05
        assert r["moved_blender_m"] == pytest.approx(r["moved_pxr_m"], abs=1e-4)
    assert "| walk_still_sphere |" in out and "| cesiumman_arm_sphere |" in out


@pytest.mark.skipif(not CLIENT_PYTHON.exists(),
                    reason=".venv-client (the bpy wheel) is absent; make client-check creates it")
@sb.need_shared("usdskel", "CesiumMan.usdz")
def test_a_blender_export_with_a_skinned_mesh_is_deformed_with_its_skin(tmp_path):
    """``scripts/blender_export.py``: CesiumMan as Blender 5 writes it, Y-up in centimetres
    with matrix xform ops. Its skinned mesh is the body, and three stress spheres around
    it are cleared to 1 cm of the skin with no defect never allowed."""
    import subprocess

    import stress
    from samplegen import write_spheres_shot

    dst = tmp_path / "cesium_yup_cm.usda"
    r = subprocess.run([str(CLIENT_PYTHON), str(ROOT / "scripts" / "blender_export.py"),
                        str(sb.shared("usdskel", "CesiumMan.usdz")), str(dst),
                        "convert_orientation=True", "convert_scene_units=CENTIMETERS",
                        "xform_op_mode=MAT"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    text = dst.read_text()
    assert "metersPerUnit = 0.01" in text and 'upAxis = "Y"' in text and "def SkelRoot" in text
    (mp, info, name, spheres), = [c for c in stress.cases([str(dst)], 4, 14)
                                  if c[2].endswith("three_spheres")]
    stage = write_spheres_shot(tmp_path / "case.usda", mp, info, spheres)
    sk = stress.run(stage, tmp_path)
    row = stress.row_of(name, sk)
    assert sk["body"]["kind"] == "skin" and "skin_penetration_m" in sk["metrics"]
    assert row["pen_before_cm"] > 10.0 and row["pen_after_cm"] <= 1.0, row
    never = {label: row[key] for label, (key, lim) in stress.NEVER.items() if row[key] > lim}
    assert not never, never
