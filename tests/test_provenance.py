"""Issue 7: provenance of the written layers, refusing usdlattice output as input, atomic writes.

README, "Output layout": every written layer is marked as usdlattice's
(``customLayerData`` ``usdlattice``: version, effective settings, source layer
identifiers, a digest of the source animation samples and obstacles); ``--force``
deforms a stage that already contains usdlattice output; layers are written to
temporary files and renamed into place together, so a failed run leaves earlier
outputs as they were.
"""
from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import pytest

import usdlattice
from helpers import digests, run_cli, temp_leftovers
from pxr import Sdf, Usd, UsdGeom

SAMPLES = Path(__file__).resolve().parents[1] / "samples"
SAMPLE = "walk_still_sphere.usda"
SKEL = "/Character/Skel"
FAST = ["--method", "paper", "--quiet"]
ROLES = {"lattice": "lattice", "anim": "anim", "root": "root"}


def copy_sample(folder: Path, name=SAMPLE) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    dst = folder / name
    shutil.copyfile(SAMPLES / name, dst)
    return dst


def outputs(out_dir: Path, stem="walk_still_sphere") -> dict:
    return {"lattice": out_dir / f"{stem}.lattice.usda", "anim": out_dir / f"{stem}.anim.usda",
            "root": out_dir / f"{stem}.deformed.usda"}


def apply(capsys, stage, out_dir, *args, expect=0, report=None):
    argv = ["apply", stage, "--out", out_dir, *args]
    if report:
        argv += ["--report", report]
    r = run_cli(capsys, argv)
    assert r.code == expect, r.err
    return r


def provenance(path: Path) -> dict:
    """customLayerData of a written layer, JSON fields decoded."""
    layer = Sdf.Layer.OpenAsAnonymous(str(path))
    data = dict(layer.customLayerData)
    assert "usdlattice" in data, f"{path} is not marked as usdlattice output"
    mine = dict(data["usdlattice"])
    out = {"role": data.get("role"), "version": mine["version"]}
    for key in ("settings", "sources", "digest"):
        out[key] = json.loads(mine[key])
    return out


def move_sphere(stage_path: Path, translate):
    stage = Usd.Stage.Open(str(stage_path))
    op = UsdGeom.Xformable(stage.GetPrimAtPath("/Obstacles/Ball")).GetOrderedXformOps()[0]
    op.Set(translate)
    stage.GetRootLayer().Save()


def nudge_sample(stage_path: Path, time=40.0, joint=0, dy=0.5):
    stage = Usd.Stage.Open(str(stage_path))
    attr = stage.GetPrimAtPath("/Character/Skel/Anim").GetAttribute("translations")
    v = attr.Get(time)
    v[joint] = v[joint] + type(v[joint])(0, dy, 0)
    attr.Set(v, time)
    stage.GetRootLayer().Save()


# --------------------------------------------------------------------------- provenance
def test_every_layer_records_provenance(tmp_path, capsys):
    src = copy_sample(tmp_path / "shots")
    out = tmp_path / "out"
    rep_path = tmp_path / "r.json"
    apply(capsys, src, out, *FAST, "--cell-size", "0.12", report=rep_path)
    rep = json.loads(rep_path.read_text())
    settings = rep["skeletons"][0]["settings"]
    digest = None
    for kind, path in outputs(out).items():
        p = provenance(path)
        assert p["role"] == ROLES[kind]
        assert p["version"] == usdlattice.__version__ == rep["usdlattice"]
        assert p["settings"] == {SKEL: settings}
        assert p["settings"][SKEL]["cell_size_m"] == 0.12
        assert p["settings"][SKEL]["method"] == "paper"
        # the source's layer stack, relative to the output folder, resolving to the source
        assert p["sources"] == ["../shots/walk_still_sphere.usda"]
        assert [os.path.realpath(out / s) for s in p["sources"]] == [os.path.realpath(src)]
        assert set(p["digest"]) == {SKEL}
        assert re.fullmatch(r"[0-9a-f]{16}", p["digest"][SKEL])
        digest = digest or p["digest"]
        assert p["digest"] == digest      # the same record in all three layers


def test_sources_list_the_whole_layer_stack(tmp_path, capsys):
    """A shot composed from sublayers records every layer of its stack."""
    src = copy_sample(tmp_path / "shots" / "anim")
    shot = tmp_path / "shots" / "shot.usda"
    layer = Sdf.Layer.CreateNew(str(shot))
    src_layer = Sdf.Layer.FindOrOpen(str(src))
    for key in ("metersPerUnit", "upAxis", "timeCodesPerSecond", "framesPerSecond",
                "startTimeCode", "endTimeCode", "defaultPrim"):
        layer.pseudoRoot.SetInfo(key, src_layer.pseudoRoot.GetInfo(key))
    layer.subLayerPaths.append("./anim/walk_still_sphere.usda")
    layer.Save()
    out = tmp_path / "out"
    apply(capsys, shot, out, *FAST)
    p = provenance(out / "shot.anim.usda")
    assert p["sources"] == sorted(["../shots/shot.usda", "../shots/anim/walk_still_sphere.usda"])


def _digest_of(capsys, src, out):
    apply(capsys, src, out, *FAST)
    return provenance(outputs(out)["anim"])["digest"][SKEL]


def test_digest_tracks_samples_and_obstacles(tmp_path, capsys):
    src = copy_sample(tmp_path / "shots")
    d0 = _digest_of(capsys, src, tmp_path / "o0")
    # unchanged source (rewritten, re-saved, different settings): same digest
    shutil.copyfile(SAMPLES / SAMPLE, src)
    assert _digest_of(capsys, src, tmp_path / "o1") == d0
    apply(capsys, src, tmp_path / "o2", *FAST, "--cell-size", "0.15", "--body-radius", "0.07")
    assert provenance(outputs(tmp_path / "o2")["root"])["digest"][SKEL] == d0
    # the obstacle moves 1 cm (1 stage unit): new digest
    move_sphere(src, (46.0, 140.0, 0.0))
    d_moved = _digest_of(capsys, src, tmp_path / "o3")
    assert d_moved != d0
    # moved back: the original digest again
    move_sphere(src, (45.0, 140.0, 0.0))
    assert _digest_of(capsys, src, tmp_path / "o4") == d0
    # one animation sample changes: new digest
    nudge_sample(src)
    d_sample = _digest_of(capsys, src, tmp_path / "o5")
    assert d_sample not in (d0, d_moved)


def test_rerun_is_byte_identical(tmp_path, capsys):
    src = copy_sample(tmp_path / "shots")
    out = tmp_path / "out"
    apply(capsys, src, out, "--quiet")
    first = digests(outputs(out).values())
    for p in outputs(out).values():
        os.utime(p, (0, 0))  # make sure the files are rewritten, not left alone
    apply(capsys, src, out, "--quiet")
    assert digests(outputs(out).values()) == first
    assert all(p.stat().st_mtime > 0 for p in outputs(out).values())
    assert temp_leftovers(out) == []


def test_changing_a_setting_changes_the_settings_record(tmp_path, capsys):
    src = copy_sample(tmp_path / "shots")
    out = tmp_path / "out"
    apply(capsys, src, out, *FAST)
    before = {k: provenance(p) for k, p in outputs(out).items()}
    apply(capsys, src, out, *FAST, "--margin", "0.02")
    after = {k: provenance(p) for k, p in outputs(out).items()}
    for k in before:
        assert before[k]["settings"][SKEL]["margin_m"] == 0.01
        assert after[k]["settings"][SKEL]["margin_m"] == 0.02
        assert {**after[k]["settings"][SKEL], "margin_m": 0.01} == before[k]["settings"][SKEL]
        assert after[k]["digest"] == before[k]["digest"]
        assert after[k]["sources"] == before[k]["sources"]


# --------------------------------------------------------------------------- refuse own output
def test_refuses_deformed_stage_unless_forced(tmp_path, capsys):
    src = copy_sample(tmp_path / "shots")
    out = tmp_path / "out"
    rep1 = tmp_path / "r1.json"
    apply(capsys, src, out, *FAST, report=rep1)
    deformed = outputs(out)["root"]
    before = digests(list(outputs(out).values()) + [src])
    r = apply(capsys, deformed, tmp_path / "again", *FAST, expect=1)
    assert len(r.err_lines) == 1 and r.errors, r.err
    msg = r.errors[0]
    found = re.search(r"usdlattice output \(([^)]*)\)", msg)
    assert found, msg
    # exactly our three layers, not the source
    assert sorted(found.group(1).split(", ")) == sorted(
        ["walk_still_sphere.deformed.usda", "walk_still_sphere.anim.usda",
         "walk_still_sphere.lattice.usda"])
    assert "--force" in msg
    assert not (tmp_path / "again").exists()
    assert digests(list(outputs(out).values()) + [src]) == before
    # with --force it deforms the deformed motion: it starts where the first run ended
    rep2 = tmp_path / "r2.json"
    apply(capsys, deformed, tmp_path / "again", *FAST, "--force", report=rep2)
    again = outputs(tmp_path / "again", stem="walk_still_sphere.deformed")
    assert all(p.is_file() for p in again.values())
    s1 = json.loads(rep1.read_text())["skeletons"][0]
    s2 = json.loads(rep2.read_text())["skeletons"][0]
    assert s1["penetration_m"]["after"]["max"] > 0.02      # the paper pass leaves some
    assert s2["penetration_m"]["before"]["max"] == pytest.approx(
        s1["penetration_m"]["after"]["max"], abs=1e-6)
    assert digests(list(outputs(out).values()) + [src]) == before


# --------------------------------------------------------------------------- atomic writes
def _failing_after(n, exc):
    calls = []

    def fail(*args, **kwargs):
        calls.append(args)
        if len(calls) > n:
            raise exc
        return fail.orig(*args, **kwargs)
    return fail, calls


@pytest.mark.parametrize("n_ok", [0, 1, 2])
def test_failed_export_leaves_earlier_outputs(tmp_path, capsys, monkeypatch, n_ok):
    src = copy_sample(tmp_path / "shots")
    out = tmp_path / "out"
    apply(capsys, src, out, *FAST)
    first = digests(outputs(out).values())
    fail, calls = _failing_after(n_ok, OSError(28, "No space left on device"))
    fail.orig = Sdf.Layer.ExportToString
    monkeypatch.setattr(Sdf.Layer, "ExportToString", fail)
    # different settings, so a partial commit would show
    r = apply(capsys, src, out, *FAST, "--cell-size", "0.15", expect=1)
    assert len(calls) == n_ok + 1
    assert len(r.err_lines) == 1 and "No space left on device" in r.errors[0], r.err
    assert digests(outputs(out).values()) == first
    assert temp_leftovers(out) == []
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in outputs(out).values())


@pytest.mark.parametrize("n_ok", [0, 1, 2])
def test_failed_rename_leaves_earlier_outputs(tmp_path, capsys, monkeypatch, n_ok):
    """Renamed into place together: a rename failing after others succeeded undoes them."""
    src = copy_sample(tmp_path / "shots")
    out = tmp_path / "out"
    apply(capsys, src, out, *FAST)
    first = digests(outputs(out).values())
    fail, calls = _failing_after(n_ok, OSError(5, "Input/output error"))
    fail.orig = os.replace
    real_replace = os.replace

    def replace(a, b, *args, **kwargs):  # only the commit's renames of our temporaries
        if str(a).endswith(".tmp.usda") and str(b).endswith(".usda"):
            return fail(a, b, *args, **kwargs)
        return real_replace(a, b, *args, **kwargs)
    monkeypatch.setattr(os, "replace", replace)
    r = apply(capsys, src, out, *FAST, "--cell-size", "0.15", expect=1)
    assert len(r.err_lines) == 1 and r.errors, r.err
    assert "Input/output error" in r.errors[0]
    assert "earlier outputs were left as they were" in r.errors[0]
    monkeypatch.undo()
    assert digests(outputs(out).values()) == first
    assert temp_leftovers(out) == []
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in outputs(out).values())


@pytest.mark.parametrize("what", ["export", "rename"])
def test_failed_first_run_leaves_nothing(tmp_path, capsys, monkeypatch, what):
    src = copy_sample(tmp_path / "shots")
    out = tmp_path / "out"
    fail, calls = _failing_after(1, OSError(28, "No space left on device"))
    if what == "export":
        fail.orig = Sdf.Layer.ExportToString
        monkeypatch.setattr(Sdf.Layer, "ExportToString", fail)
    else:
        fail.orig = real_replace = os.replace

        def replace(a, b, *args, **kwargs):
            if str(a).endswith(".tmp.usda"):
                return fail(a, b, *args, **kwargs)
            return real_replace(a, b, *args, **kwargs)
        monkeypatch.setattr(os, "replace", replace)
    apply(capsys, src, out, *FAST, expect=1)
    assert len(calls) == 2
    monkeypatch.undo()
    assert not out.exists() or list(out.iterdir()) == []
