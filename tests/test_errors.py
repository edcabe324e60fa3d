"""Issue 8: never a traceback, never a half-written layer.

Every problem with the input ends with exit status 1 and one line on stderr,
``usdlattice: error: <what, where, what to do>``; usage errors exit 2 (argparse);
USD's own C++ diagnostics never reach stderr; the sources stay byte-identical and
``--out`` never holds temporaries or a partial set of new layers.

Tests run ``usdlattice.cli.main`` in-process under ``capfd`` (file-descriptor capture,
so anything USD prints on fd 2 would show up in the captured stderr), except the
signal tests, which also run a real subprocess.

Unreadable files: the tests run as root, where ``chmod 000`` does not stop reads, so
an unreadable source is simulated two ways: ``os.access`` reporting no read
permission, and ``open`` raising ``PermissionError`` (what a non-root user gets).
A read-only ``--out`` is simulated the same way (``os.access``), and by making the
temporary-file creation fail with ``EACCES``; a full disk by making the write of the
second temporary file fail with ``ENOSPC``.
"""
from __future__ import annotations

import errno
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import (FAST, copy_shot, default_sphere, requires_shared, run_cli, stick_figure,
                     temp_leftovers, tree_digests, write_stage)

REPO = Path(__file__).resolve().parents[1]
OUTPUT_SUFFIXES = (".lattice.usda", ".anim.usda", ".deformed.usda")


# --------------------------------------------------------------------------- helpers
def _one_error(res, pattern):
    """Exit 1, exactly one stderr line, ``usdlattice: error:``, matching ``pattern``."""
    lines = res.err_lines
    assert res.code == 1, f"exit {res.code}, stderr:\n{res.err}"
    assert len(lines) == 1, f"expected one stderr line, got:\n{res.err}"
    line = lines[0]
    assert line.startswith("usdlattice: error: "), line
    assert "Traceback" not in res.err and "internal error" not in line, line
    assert re.search(pattern, line, re.I), f"{pattern!r} not in {line!r}"
    return line


def _no_usd_noise(err):
    for bad in ("Warning: in ", "Coding Error", "Runtime Error", "Error in '", "pxrInternal",
                "Traceback"):
        assert bad not in err, f"{bad!r} leaked to stderr:\n{err}"


def _fails(capfd, argv, pattern, src_dir, out_dir=None):
    """Run, check the one-line error, the untouched sources and the clean ``--out``."""
    before = tree_digests(src_dir)
    out_before = tree_digests(out_dir) if out_dir else {}
    res = run_cli(capfd, argv)
    line = _one_error(res, pattern)
    _no_usd_noise(res.err)
    assert tree_digests(src_dir) == before, "a source file changed"
    assert temp_leftovers(src_dir) == []
    if out_dir is not None:
        assert temp_leftovers(out_dir) == []
        assert tree_digests(out_dir) == out_before, "--out changed on failure"
    return line


@pytest.fixture
def src(tmp_path):
    """A folder with a generated seven-joint character and a sphere it touches."""
    d = tmp_path / "src"
    d.mkdir()
    return d


def _stage(src, name="char.usda", ch=None, **kw):
    ch = ch or stick_figure()
    kw.setdefault("spheres", [default_sphere(ch)])
    return write_stage(src / name, ch, **kw)


def _apply(stage, out, *extra):
    return ["apply", str(stage), "--out", str(out), *FAST, *extra]


def _outputs(out: Path, stem="char"):
    return [out / f"{stem}{s}" for s in OUTPUT_SUFFIXES]


# --------------------------------------------------------------------------- the file
def test_missing_file(capfd, tmp_path):
    _fails(capfd, _apply(tmp_path / "nope.usda", tmp_path / "out"), r"nope\.usda: no such file",
           tmp_path)
    assert not (tmp_path / "out").exists()


def test_directory_named_like_a_stage(capfd, tmp_path):
    (tmp_path / "x.usda").mkdir()
    _fails(capfd, _apply(tmp_path / "x.usda", tmp_path / "out"), r"x\.usda: is a directory",
           tmp_path)


def _deny_access(monkeypatch, target, flag):
    """``os.access`` answers False for ``target`` and ``flag`` (as for a read-only
    or unreadable path when running as root, where chmod does not stop us)."""
    real = os.access

    def access(path, mode, *a, **k):
        if os.path.abspath(path) == str(target) and mode & flag:
            return False
        return real(path, mode, *a, **k)

    monkeypatch.setattr(os, "access", access)


def test_unreadable_file_access(capfd, src, monkeypatch):
    stage = _stage(src)
    _deny_access(monkeypatch, stage, os.R_OK)
    _fails(capfd, _apply(stage, src / "out"), r"char\.usda: cannot read the file "
           r"\(permission denied\); check its permissions", src)


def test_unreadable_file_open(capfd, src, monkeypatch):
    import builtins

    from usdlattice.usd import read

    stage = _stage(src)
    real = builtins.open

    def fake_open(path, *a, **k):
        if os.path.abspath(str(path)) == str(stage):
            raise PermissionError(errno.EACCES, "Permission denied", str(path))
        return real(path, *a, **k)

    monkeypatch.setattr(read, "open", fake_open, raising=False)
    _fails(capfd, _apply(stage, src / "out"), r"cannot read the file \(Permission denied\)", src)


@requires_shared()
def test_truncated_motion_sublayer(capfd, tmp_path):
    shot = copy_shot(tmp_path)
    motion = tmp_path / "motions" / "bandai_walk.usda"
    text = motion.read_bytes()
    motion.write_bytes(text[: len(text) // 2])
    line = _fails(capfd, _apply(shot, tmp_path / "out"), r"composition failed", tmp_path)
    assert "bandai_walk.usda" in line and "parse error" in line, line
    assert not (tmp_path / "out").exists()


@requires_shared()
def test_truncated_shot(capfd, tmp_path):
    shot = copy_shot(tmp_path)
    text = shot.read_bytes()
    shot.write_bytes(text[: len(text) // 2])
    line = _fails(capfd, _apply(shot, tmp_path / "out"), r"cannot open the stage", tmp_path)
    assert "walk_still_sphere.usda" in line and "parse error" in line


@requires_shared()
def test_corrupted_motion_token(capfd, tmp_path):
    shot = copy_shot(tmp_path)
    motion = tmp_path / "motions" / "bandai_walk.usda"
    text = motion.read_text()
    motion.write_text(text.replace("quatf[] rotations.timeSamples", "quatf[] rotations.timeSamplez",
                                   1))
    _fails(capfd, _apply(shot, tmp_path / "out"), r"composition failed: .*bandai_walk\.usda",
           tmp_path)


def test_random_bytes(capfd, tmp_path):
    p = tmp_path / "noise.usda"
    p.write_bytes(np.random.default_rng(8).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    _fails(capfd, _apply(p, tmp_path / "out"), r"noise\.usda: cannot open the stage .*not a valid "
           r"usda layer.*check it is a complete", tmp_path)


def test_zero_byte_file(capfd, tmp_path):
    p = tmp_path / "zero.usda"
    p.write_bytes(b"")
    _fails(capfd, _apply(p, tmp_path / "out"), r"zero\.usda: cannot open the stage", tmp_path)


def test_empty_stage(capfd, tmp_path):
    p = tmp_path / "empty.usda"
    p.write_text("#usda 1.0\n")
    _fails(capfd, _apply(p, tmp_path / "out"), r"empty\.usda: no Skeleton prim", tmp_path)


def test_no_skeleton(capfd, tmp_path):
    p = tmp_path / "props.usda"
    p.write_text('#usda 1.0\ndef Xform "Set"\n{\n    def Sphere "Ball"\n    {\n        double radius = 2\n'
                 '    }\n}\n')
    _fails(capfd, _apply(p, tmp_path / "out"), r"props\.usda: no Skeleton prim", tmp_path)


def test_skeleton_without_animation(capfd, src):
    stage = _stage(src, bind=False)
    _fails(capfd, _apply(stage, src / "out"), r"no Skeleton has a bound SkelAnimation "
           r"\(skel:animationSource\).*; skeletons found: /Character/Skel", src)
    _fails(capfd, _apply(stage, src / "out", "--skeleton", "/Character/Skel"),
           r"--skeleton /Character/Skel: the Skeleton has no bound SkelAnimation", src)


# --------------------------------------------------------------------------- the animation
@pytest.mark.parametrize("attr,n", [("translations", 5), ("translations", 9), ("rotations", 3),
                                    ("rotations", 8), ("scales", 1), ("scales", 12)])
def test_array_size_mismatch(capfd, src, attr, n):
    ch = stick_figure()
    width = 4 if attr == "rotations" else 3
    bad = np.zeros((n, width))
    if attr == "rotations":
        bad[:, 0] = 1.0
    if attr == "scales":
        bad[:] = 1.0
    stage = _stage(src, ch=ch, time_code_overrides={attr: {2.0: bad}})
    _fails(capfd, _apply(stage, src / "out"),
           rf"/Character/Skel/Anim: {attr} has {n} entries at time 2 for 7 joints", src)


@pytest.mark.parametrize("attr", ["translations", "rotations", "scales"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_animation(capfd, src, attr, value):
    ch = stick_figure()
    arr = getattr(ch, attr)[3].copy()
    arr[4, 1] = value
    stage = _stage(src, ch=ch, time_code_overrides={attr: {3.0: arr}})
    _fails(capfd, _apply(stage, src / "out"),
           rf"/Character/Skel/Anim at time 3: {attr} contains NaN or inf", src)


@pytest.mark.parametrize("q", [(0.0, 0.0, 0.0, 0.0), (1e-40, 0.0, 0.0, 0.0), (0.0, 1e-41, 0.0, 0.0)])
def test_zero_or_denormal_quaternion(capfd, src, q):
    ch = stick_figure()
    rot = ch.rotations[1].copy()
    rot[3] = q
    stage = _stage(src, ch=ch, time_code_overrides={"rotations": {1.0: rot}})
    _fails(capfd, _apply(stage, src / "out"),
           r"zero or denormal rotation quaternion for joint j0/j1/j3 at time 1", src)


def test_bad_rest_transforms_no_usd_noise(capfd, src):
    """UsdSkel warns on fd 2 about a malformed Skeleton; none of it may reach stderr."""
    from pxr import Usd, Vt

    stage = _stage(src)
    st = Usd.Stage.Open(str(stage))
    a = st.GetPrimAtPath("/Character/Skel").GetAttribute("restTransforms")
    a.Set(Vt.Matrix4dArray(list(a.Get())[:3]))
    st.GetRootLayer().Save()
    del st, a
    _fails(capfd, _apply(stage, src / "out"), r"/Character/Skel: (invalid Skeleton|restTransforms)",
           src)


def test_bad_topology(capfd, src):
    from pxr import Usd, Vt

    stage = _stage(src)
    st = Usd.Stage.Open(str(stage))
    a = st.GetPrimAtPath("/Character/Skel").GetAttribute("joints")
    names = list(a.Get())
    names[1], names[2] = names[2], names[1]  # a child listed before its parent
    a.Set(Vt.TokenArray(names))
    st.GetRootLayer().Save()
    del st, a
    _fails(capfd, _apply(stage, src / "out"), r"/Character/Skel: invalid (joint topology|Skeleton)",
           src)


def _edit(stage, fn):
    """Open a generated stage with pxr, let ``fn(stage)`` change it, save."""
    from pxr import Usd

    st = Usd.Stage.Open(str(stage))
    fn(st)
    st.GetRootLayer().Save()
    del st


def test_non_finite_rest_transforms(capfd, src):
    from pxr import Gf, Vt

    stage = _stage(src)

    def poison(st):
        a = st.GetPrimAtPath("/Character/Skel").GetAttribute("restTransforms")
        m = list(a.Get())
        m[2] = Gf.Matrix4d(float("nan"))
        a.Set(Vt.Matrix4dArray(m))

    _edit(stage, poison)
    _fails(capfd, _apply(stage, src / "out"),
           r"/Character/Skel: restTransforms contains NaN or inf \(joint j0/j1/j2\)", src)


def test_zero_scale(capfd, src):
    ch = stick_figure()
    sc = ch.scales[2].copy()
    sc[3] = (1.0, 0.0, 1.0)
    stage = _stage(src, ch=ch, time_code_overrides={"scales": {2.0: sc}})
    _fails(capfd, _apply(stage, src / "out"),
           r"/Character/Skel at time 2: joint j0/j1/j3 has a zero \(degenerate\) scale", src)


@pytest.mark.parametrize("mpu,pattern", [("1e300", r"overflow in meters|m from the origin"),
                                         ("1e12", r"m from the origin \(metersPerUnit 1e\+12\)")])
def test_absurd_units(capfd, src, mpu, pattern):
    stage = _stage(src)
    stage.write_text(stage.read_text().replace("metersPerUnit = 1", f"metersPerUnit = {mpu}", 1))
    _fails(capfd, _apply(stage, src / "out"), pattern, src)


def test_bad_up_axis(capfd, src):
    stage = _stage(src)
    text = stage.read_text()
    assert 'upAxis = "Y"' in text
    stage.write_text(text.replace('upAxis = "Y"', 'upAxis = "X"'))
    _fails(capfd, _apply(stage, src / "out"), r'upAxis "X" is not "Y" or "Z"', src)


def test_bad_xform_op_order(capfd, src):
    """USD raises (and prints) on an xformOpOrder naming a missing op: one clean line."""
    from pxr import Vt

    stage = _stage(src)
    _edit(stage, lambda st: st.GetPrimAtPath("/Obstacles/S0").GetAttribute("xformOpOrder").Set(
        Vt.TokenArray(["Character"])))
    _fails(capfd, _apply(stage, src / "out"), r"/Obstacles/S0: USD cannot compute the sphere's "
           r"transform at time 0 \(Invalid xform op: </Obstacles/S0.Character>\); fix its "
           r"xformOps", src)


def test_unanticipated_usd_exception(capfd, src, monkeypatch):
    """The CLI's safety net: a USD exception no reader catches is still one clean line."""
    from pxr import Tf

    from usdlattice.usd import scene

    def boom(*a, **k):
        Tf.RaiseRuntimeError("boom in USD")

    monkeypatch.setattr(scene, "read_sphere_set", boom)  # what apply reads through
    _fails(capfd, _apply(_stage(src), src / "out"), r"^usdlattice: error: USD error \(.*boom in "
           r"USD\); check the stage, or rerun with --debug", src)


# --------------------------------------------------------------------------- the obstacles
@pytest.mark.parametrize("radius", [-0.3, float("nan"), float("inf")])
def test_bad_sphere_radius(capfd, src, radius):
    ch = stick_figure()
    sp = default_sphere(ch)
    sp["radius"] = radius
    stage = _stage(src, ch=ch, spheres=[sp])
    _fails(capfd, _apply(stage, src / "out"), r"/Obstacles/S0: sphere radius \S+ at time 0 must be "
           r"zero \(not there\) or a positive finite number; .*--obstacles", src)


def test_a_sphere_of_radius_zero_is_not_there(capfd, src):
    """Radius 0 is valid USD: a sphere of radius 0 throughout is no obstacle (one warning
    names it), and one growing in from radius 0 is avoided once it is there. (Both
    stopped the shot with an error.)"""
    from pxr import Sdf, Usd

    ch = stick_figure()
    sp = default_sphere(ch)
    sp["radius"] = 0.0
    stage = _stage(src, ch=ch, spheres=[sp])
    res = run_cli(capfd, _apply(stage, src / "out"))
    assert res.code == 0, res.err
    assert any("invisible (or of radius 0) at every time" in ln for ln in res.err_lines), res.err
    st = Usd.Stage.Open(str(stage))
    attr = st.GetPrimAtPath("/Obstacles/S0").GetAttribute("radius")
    r = float(default_sphere(ch)["radius"])
    for t in (0.0, 1.0, 2.0, 3.0):
        attr.Set(r * min(t / 2.0, 1.0), Usd.TimeCode(t))
    st.GetRootLayer().Save()
    out = src / "out2"
    res = run_cli(capfd, _apply(stage, out, "--method", "default", "--report", str(out / "r.json")))
    assert res.code == 0, res.err
    rep = json.loads((out / "r.json").read_text())
    pen = rep["skeletons"][0]["penetration_m"]
    assert pen["before"]["max"] > 0.02 and pen["after"]["max"] <= 0.01, pen


@pytest.mark.parametrize("field,value", [("center", (float("nan"), 1.0, 0.0)),
                                         ("center", (0.0, float("inf"), 0.0)),
                                         ("scale", (1.0, float("nan"), 1.0))])
def test_non_finite_sphere_transform(capfd, src, field, value):
    ch = stick_figure()
    sp = default_sphere(ch)
    sp[field] = value
    stage = _stage(src, ch=ch, spheres=[sp])
    _fails(capfd, _apply(stage, src / "out"), r"/Obstacles/S0: non-finite \(NaN or inf\) transform",
           src)


def test_animated_radius_goes_negative(capfd, src):
    ch = stick_figure()
    sp = default_sphere(ch)
    del sp["radius"]
    sp["radii"] = {0.0: 0.25, 4.0: 0.2, 5.0: -0.1}
    stage = _stage(src, ch=ch, spheres=[sp])
    _fails(capfd, _apply(stage, src / "out"), r"sphere radius -0\.1 at time 5", src)


# --------------------------------------------------------------------------- settings
@pytest.mark.parametrize("value", ["0", "-0.1", "abc", "nan", "inf", ""])
def test_cell_size_usage_error(capfd, src, value):
    stage = _stage(src)
    before = tree_digests(src)
    res = run_cli(capfd, ["apply", str(stage), "--cell-size", value])
    assert res.code == 2
    assert "usage: usdlattice apply" in res.err
    assert re.search(r"error: argument --cell-size: .*(not a number|must be a positive)", res.err)
    assert "Traceback" not in res.err
    assert tree_digests(src) == before


def test_max_vertices(capfd, src):
    stage = _stage(src)
    out = src / "out"
    line = _fails(capfd, _apply(stage, out, "--max-vertices", "60"), r"--max-vertices 60", src,
                  out)
    m = re.search(r"would have (\d+) vertices \((\d+)x(\d+)x(\d+)\).*--cell-size ([0-9.e-]+) "
                  r"or larger", line)
    assert m, line
    n, a, b, c = (int(g) for g in m.groups()[:4])
    assert n == a * b * c and n > 60
    # the suggestion works
    res = run_cli(capfd, _apply(stage, out, "--max-vertices", "60", "--cell-size", m.group(5)))
    assert res.code == 0, res.err
    assert all(p.is_file() for p in _outputs(out))


def test_unknown_skeleton(capfd, src):
    stage = _stage(src)
    _fails(capfd, _apply(stage, src / "out", "--skeleton", "/Character/Nope"),
           r"--skeleton /Character/Nope: no such Skeleton; skeletons found: /Character/Skel", src)


def test_unknown_obstacles_root(capfd, src):
    stage = _stage(src)
    _fails(capfd, _apply(stage, src / "out", "--obstacles", "/Nothing"),
           r"--obstacles /Nothing: no such prim", src)


def test_obstacles_root_inactive_or_only_an_over(capfd, src):
    """An --obstacles prim that is deactivated, or only an over, holds nothing on the
    stage: one line naming why (before, the run went on and said no obstacle touched the
    body)."""
    from pxr import Sdf

    stage = _stage(src)
    layer = Sdf.Layer.FindOrOpen(str(stage))
    off = Sdf.CreatePrimInLayer(layer, "/Off")
    off.specifier = Sdf.SpecifierDef
    off.active = False
    Sdf.CreatePrimInLayer(layer, "/Ghost").specifier = Sdf.SpecifierOver
    layer.Save()
    _fails(capfd, _apply(stage, src / "out", "--obstacles", "/Off"),
           r"--obstacles /Off: the prim is inactive \(active = false\)", src)
    _fails(capfd, _apply(stage, src / "out", "--obstacles", "/Ghost"),
           r"--obstacles /Ghost: the prim is only an over", src)


# --------------------------------------------------------------------------- --out
def test_out_under_a_regular_file(capfd, src, tmp_path):
    stage = _stage(src)
    f = tmp_path / "plain.txt"
    f.write_text("not a folder\n")
    _fails(capfd, _apply(stage, f / "sub"), r"--out .*plain\.txt/sub: cannot create the folder",
           src)
    _fails(capfd, _apply(stage, f), r"--out .*plain\.txt: exists and is not a folder", src)
    assert f.read_text() == "not a folder\n"


def test_out_not_writable_access(capfd, src, tmp_path, monkeypatch):
    stage = _stage(src)
    out = tmp_path / "ro"
    out.mkdir()
    _deny_access(monkeypatch, out, os.W_OK)
    _fails(capfd, _apply(stage, out), r"--out .*ro: the folder is not writable", src, out)


def test_out_not_writable_eacces(capfd, src, tmp_path, monkeypatch):
    """What a non-root user gets in a read-only folder: creating the temporary fails."""
    import tempfile

    stage = _stage(src)
    out = tmp_path / "ro"

    def mkstemp(*a, **k):
        raise PermissionError(errno.EACCES, "Permission denied", k.get("dir"))

    monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    _fails(capfd, _apply(stage, out), r"char\.lattice\.usda: cannot create a file in .*"
           r"\(Permission denied\); check the folder's permissions", src, out)
    assert not out.exists() or list(out.iterdir()) == []


def _first_run(capfd, stage, out):
    res = run_cli(capfd, _apply(stage, out))
    assert res.code == 0, res.err
    first = tree_digests(out)
    assert sorted(first) == sorted(p.name for p in _outputs(out))
    return first


def _fail_on_fsync(monkeypatch, n, what):
    """Make the n-th ``os.fsync`` of a write raise ``what`` (an exception) or deliver the
    signal ``what``; returns the list of fsync calls seen."""
    calls = []
    real = os.fsync

    def fsync(fd):
        calls.append(fd)
        if len(calls) == n:
            if isinstance(what, BaseException):
                raise what
            signal.raise_signal(what)
        return real(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    return calls


def test_full_disk(capfd, src, tmp_path, monkeypatch):
    stage = _stage(src)
    out = tmp_path / "out"
    first = _first_run(capfd, stage, out)
    calls = _fail_on_fsync(monkeypatch, 2, OSError(errno.ENOSPC, "No space left on device"))
    line = _fails(capfd, _apply(stage, out, "--cell-size", "0.13"),
                  r"char\.anim\.usda: cannot write \(No space left on device\); free some disk "
                  r"space", src, out)
    assert "earlier outputs were left as they were" in line
    assert len(calls) == 2
    assert tree_digests(out) == first
    monkeypatch.undo()
    # the same run with space to spare replaces all three layers: the check above could fail
    res = run_cli(capfd, _apply(stage, out, "--cell-size", "0.13"))
    assert res.code == 0, res.err
    after = tree_digests(out)
    assert all(after[k] != first[k] for k in first)


def test_out_would_overwrite_a_source_sublayer(capfd, tmp_path):
    """``shot.usda`` sublayers ``shot.anim.usda``: writing next to it would replace the motion."""
    d = tmp_path / "shot"
    d.mkdir()
    ch = stick_figure()
    write_stage(d / "shot.anim.usda", ch, spheres=[default_sphere(ch)])
    (d / "shot.usda").write_text("#usda 1.0\n(\n    subLayers = [@./shot.anim.usda@]\n)\n")
    _fails(capfd, ["apply", str(d / "shot.usda"), *FAST],
           r"shot\.anim\.usda: would overwrite a source layer; choose another --out", d)
    _fails(capfd, _apply(d / "shot.usda", d), r"would overwrite a source layer", d)


def test_out_already_deformed(capfd, src, tmp_path):
    stage = _stage(src)
    out = tmp_path / "out"
    _first_run(capfd, stage, out)
    _fails(capfd, _apply(out / "char.deformed.usda", out), r"already contains usdlattice output.*"
           r"--force", src, out)


def test_a_shot_referencing_a_result_is_already_deformed(capfd, src, tmp_path):
    """A shot that brings an earlier result in by a reference (not a sublayer) holds
    usdlattice output too: refused the same way (it had been deformed again, silently)."""
    stage = _stage(src)
    out = tmp_path / "out"
    _first_run(capfd, stage, out)
    shot = tmp_path / "shot.usda"
    shot.write_text('#usda 1.0\n(\n    defaultPrim = "Shot"\n)\n\ndef Xform "Shot" (\n'
                    f'    references = @{(out / "char.deformed.usda").as_posix()}@\n)\n{{\n}}\n')
    line = _fails(capfd, _apply(shot, tmp_path / "again"), r"already contains usdlattice "
                  r"output \(.*char\.(anim|deformed|lattice)\.usda.*--force", src, out)
    assert not (tmp_path / "again").exists(), line


def test_out_foreign_file(capfd, src, tmp_path):
    stage = _stage(src)
    out = tmp_path / "out"
    out.mkdir()
    (out / "char.anim.usda").write_text("#usda 1.0\n# somebody's hand-made layer\n")
    _fails(capfd, _apply(stage, out), r"char\.anim\.usda: exists and was not written by "
           r"usdlattice; .*--force", src, out)
    res = run_cli(capfd, _apply(stage, out, "--force"))
    assert res.code == 0, res.err


def test_report_path_checked_first(capfd, src, tmp_path):
    stage = _stage(src)
    f = tmp_path / "plain.txt"
    f.write_text("x")
    out = tmp_path / "out"
    _fails(capfd, _apply(stage, out, "--report", str(f / "r.json")), r"--report .*plain\.txt/r\.json: cannot create its folder",
           src)
    assert not out.exists() or list(out.iterdir()) == []


# --------------------------------------------------------------------------- composition
def test_cyclic_sublayers(capfd, tmp_path):
    (tmp_path / "a.usda").write_text("#usda 1.0\n(\n    subLayers = [@./b.usda@]\n)\n")
    (tmp_path / "b.usda").write_text("#usda 1.0\n(\n    subLayers = [@./a.usda@]\n)\n")
    _fails(capfd, _apply(tmp_path / "a.usda", tmp_path / "out"),
           r"a\.usda: composition failed: a cyclic sublayer", tmp_path)


def test_missing_sublayer(capfd, tmp_path):
    (tmp_path / "m.usda").write_text("#usda 1.0\n(\n    subLayers = [@./gone.usda@]\n)\n")
    _fails(capfd, _apply(tmp_path / "m.usda", tmp_path / "out"),
           r"m\.usda: composition failed: .*gone\.usda.*; fix the layer or remove the arc",
           tmp_path)


def test_missing_nested_sublayer(capfd, tmp_path):
    (tmp_path / "top.usda").write_text("#usda 1.0\n(\n    subLayers = [@./mid.usda@]\n)\n")
    (tmp_path / "mid.usda").write_text("#usda 1.0\n(\n    subLayers = [@./gone.usda@]\n)\n")
    _fails(capfd, _apply(tmp_path / "top.usda", tmp_path / "out"),
           r"top\.usda: composition failed: .*gone\.usda", tmp_path)


def test_missing_reference(capfd, src):
    stage = _stage(src)
    text = stage.read_text()
    stage.write_text(text + '\ndef Xform "Prop" (\n    references = @./gone.usda@\n)\n{\n}\n')
    _fails(capfd, _apply(stage, src / "out"), r"composition failed: .*gone\.usda", src)


def test_nan_time_codes_per_second_in_sublayer(src, tmp_path):
    """A NaN timeCodesPerSecond in a sublayer made UsdSkel's time-sample query spin forever
    (found by the mutation fuzz); it must be refused up front. Run in a subprocess with a
    timeout so a regression fails instead of hanging the suite."""
    ch = stick_figure()
    write_stage(src / "motion.usda", ch, spheres=[default_sphere(ch)])
    text = (src / "motion.usda").read_text()
    assert "timeCodesPerSecond = 24" in text
    (src / "motion.usda").write_text(text.replace("timeCodesPerSecond = 24",
                                                  "timeCodesPerSecond = nan"))
    (src / "shot.usda").write_text("#usda 1.0\n(\n    subLayers = [@./motion.usda@]\n)\n")
    before = tree_digests(src)
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run([sys.executable, "-m", "usdlattice", *_apply(src / "shot.usda",
                                                                      tmp_path / "out")],
                          capture_output=True, text=True, timeout=120, env=env)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == 1, proc.stderr
    assert len(lines) == 1 and re.search(r"shot\.usda: composition failed: timeCodesPerSecond "
                                         r"nan in @motion\.usda@ is not a positive finite number",
                                         lines[0]), proc.stderr
    assert tree_digests(src) == before


# --------------------------------------------------------------------------- interruptions
def test_interrupt_during_export_in_process(capfd, src, tmp_path, monkeypatch):
    """A KeyboardInterrupt while the second layer is written leaves the first outputs."""
    stage = _stage(src)
    out = tmp_path / "out"
    first = _first_run(capfd, stage, out)
    calls = _fail_on_fsync(monkeypatch, 2, KeyboardInterrupt())
    res = run_cli(capfd, _apply(stage, out, "--cell-size", "0.13"))
    assert res.code == 130
    assert res.err_lines == ["usdlattice: error: interrupted; no output was changed"]
    assert tree_digests(out) == first
    assert temp_leftovers(out) == []


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_during_write_is_deferred(capfd, src, tmp_path, monkeypatch, sig):
    """A real signal delivered while a temporary is written: deferred, then a clean stop."""
    stage = _stage(src)
    out = tmp_path / "out"
    first = _first_run(capfd, stage, out)
    calls = _fail_on_fsync(monkeypatch, 1, sig)
    res = run_cli(capfd, _apply(stage, out, "--cell-size", "0.13"))
    assert res.code == 128 + sig
    assert res.err_lines == [f"usdlattice: error: interrupted by {signal.Signals(sig).name}; "
                             "no output was changed"]
    assert len(calls) == 1  # stopped after the first temporary, before the renames
    assert tree_digests(out) == first
    assert temp_leftovers(out) == []


_DRIVER = textwrap.dedent("""
    import os, sys, time
    import usdlattice.apply as apply_mod
    from usdlattice.cli import main

    where = sys.argv[1]
    if where == "write":
        real = os.fsync
        def fsync(fd):
            print("READY", flush=True)
            time.sleep(2.0)
            return real(fd)
        os.fsync = fsync
    else:
        real = apply_mod.deform
        def deform(*a, **k):
            print("READY", flush=True)
            time.sleep(2.0)
            return real(*a, **k)
        apply_mod.deform = deform
    sys.exit(main(sys.argv[2:]))
""")


@pytest.mark.parametrize("where", ["write", "compute"])
def test_sigterm_subprocess(capfd, src, tmp_path, where):
    stage = _stage(src)
    out = tmp_path / "out"
    first = _first_run(capfd, stage, out)
    src_before = tree_digests(src)
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", _DRIVER, where,
                             *_apply(stage, out, "--cell-size", "0.13")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        t0 = time.monotonic()
        line = proc.stdout.readline()
        assert line.strip() == "READY", (line, proc.stderr.read() if proc.poll() is not None
                                         else "")
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert time.monotonic() - t0 < 60
    assert proc.returncode == 128 + signal.SIGTERM, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert lines == ["usdlattice: error: interrupted by SIGTERM; no output was changed"], err
    assert tree_digests(out) == first
    assert temp_leftovers(out) == []
    assert tree_digests(src) == src_before


# --------------------------------------------------------------------------- warnings
def _warnings(res):
    assert res.code == 0, res.err
    assert all(ln.startswith("usdlattice: warning: ") or ln.startswith("usdlattice: ")
               for ln in res.err_lines), res.err
    _no_usd_noise(res.err)
    return [ln for ln in res.err_lines if ln.startswith("usdlattice: warning: ")]


def test_warning_tiny_character(capfd, src, tmp_path):
    """A 1.65 cm character (meters written as centimeters) given a person's cell size and
    body radius: too few cells, a suggestion. Left to the defaults, they follow its size
    (``solve/size.py``) and nothing is too coarse."""
    ch = stick_figure()
    sp = default_sphere(ch)
    stage = write_stage(src / "char.usda", ch, units=0.01, spheres=[sp])
    out = tmp_path / "out"
    rep = tmp_path / "r.json"
    res = run_cli(capfd, ["apply", str(stage), "--out", str(out), *FAST[:-1], "--report", str(rep)])
    assert not [w for w in _warnings(res) if "lattice cells" in w], res.err
    st = json.loads(rep.read_text())["skeletons"][0]["settings"]
    assert st["default_scale"] == pytest.approx(0.0165 / 1.5, rel=0.05)
    assert st["cell_size_m"] == pytest.approx(0.1 * st["default_scale"], rel=1e-9)
    res = run_cli(capfd, ["apply", str(stage), "--out", str(out), *FAST[:-1], "--cell-size",
                          "0.1", "--body-radius", "0.08"])
    warns = [w for w in _warnings(res) if "lattice cells" in w]
    assert len(warns) == 1, res.err
    m = re.search(r"spans only ([0-9.]+) lattice cells along y \(body height ([0-9.e-]+) m.*"
                  r"use --cell-size ([0-9.e-]+) or smaller.* with --body-radius ([0-9.e-]+)",
                  warns[0])
    assert m, warns[0]
    assert float(m.group(1)) < 3
    assert float(m.group(2)) == pytest.approx(0.0165, rel=0.05)
    h, r = float(m.group(3)), float(m.group(4))
    assert 0 < h <= 0.0165 / 15 and 0 < r <= 0.0165 / 20
    res = run_cli(capfd, ["apply", str(stage), "--out", str(out), *FAST[:-1], "--cell-size",
                          str(h), "--body-radius", str(r)])
    assert not [w for w in _warnings(res) if "lattice cells" in w], res.err


def test_usd_diagnostics_summarised(capfd, src, tmp_path):
    """A harmless USD warning (dangling skel:skeleton) becomes one summary line, not USD's text;
    ``--debug`` shows USD's own line."""
    stage = _stage(src)
    _edit(stage, lambda st: st.GetPrimAtPath("/Character/Skel").CreateRelationship(
        "skel:skeleton").SetTargets(["/Nowhere"]))
    res = run_cli(capfd, _apply(stage, tmp_path / "out"))
    warns = _warnings(res)
    assert len(warns) == 1, res.err
    assert re.match(r"usdlattice: warning: USD reported 1 diagnostic line\(s\), the first: "
                    r"/Character/Skel\.skel:skeleton -- Invalid target </Nowhere>; rerun with "
                    r"--debug", warns[0]), warns[0]
    res = run_cli(capfd, _apply(stage, tmp_path / "out", "--debug"))
    assert res.code == 0
    assert "Warning: in " in res.err and "Invalid target </Nowhere>" in res.err


def test_no_coarse_warning_for_a_person(capfd, src, tmp_path):
    stage = _stage(src)
    res = run_cli(capfd, _apply(stage, tmp_path / "out"))
    assert not [w for w in _warnings(res) if "lattice cells" in w]


def test_warning_non_uniform_obstacle_scale(capfd, src, tmp_path):
    ch = stick_figure()
    sp = default_sphere(ch)
    sp["scale"] = (1.0, 1.6, 1.0)
    stage = _stage(src, ch=ch, spheres=[sp])
    before = tree_digests(src)
    res = run_cli(capfd, _apply(stage, tmp_path / "out"))
    warns = _warnings(res)
    assert warns == ["usdlattice: warning: /Obstacles/S0: non-uniform scale makes an ellipsoid; "
                     "using its bounding sphere"]
    assert tree_digests(src) == before


def test_warning_non_rigid_bone(capfd, src, tmp_path):
    ch = stick_figure()
    ch.translations[:, 6] *= (1.0 + 0.2 * np.arange(len(ch.times)))[:, None]  # the shin stretches
    stage = _stage(src, ch=ch)
    res = run_cli(capfd, _apply(stage, tmp_path / "out"))
    warns = _warnings(res)
    assert len(warns) == 1, res.err
    assert re.match(r"usdlattice: warning: /Character/Skel: bone j5 -> j6 changes length "
                    r"\(0\.474-0\.949 m\); left out of the body", warns[0]), warns[0]


@requires_shared()
def test_real_shot_succeeds_quietly(capfd, tmp_path):
    """The baseline the failures are measured against: the real shot works, sources intact."""
    shot = copy_shot(tmp_path)
    before = tree_digests(tmp_path)
    out = tmp_path / "out"
    res = run_cli(capfd, _apply(shot, out))
    assert res.code == 0, res.err
    assert tree_digests(tmp_path / "shots") == {k[len("shots/"):]: v for k, v in before.items()
                                                if k.startswith("shots/")}
    assert tree_digests(tmp_path / "motions") == {k[len("motions/"):]: v for k, v in
                                                  before.items() if k.startswith("motions/")}
    assert sorted(tree_digests(out)) == sorted(f"walk_still_sphere{s}" for s in OUTPUT_SUFFIXES)
    assert temp_leftovers(tmp_path) == []
    _no_usd_noise(res.err)


def test_interrupt_after_the_layers_are_written_says_so(tmp_path, monkeypatch, capsys):
    """Ctrl-C while rendering: the layers are already in place, and the message says so."""
    from pathlib import Path

    from usdlattice import apply as apply_mod
    from usdlattice.cli import main

    def boom(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(apply_mod, "_render", boom)
    sample = Path(__file__).resolve().parents[1] / "samples" / "walk_still_sphere.usda"
    out = tmp_path / "out"
    rc = main(["apply", str(sample), "--out", str(out), "--render", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 130
    assert err[-1].startswith("usdlattice: error: interrupted after the layers were written")
    assert sorted(p.name for p in out.iterdir()) == [
        "walk_still_sphere.anim.usda", "walk_still_sphere.deformed.usda",
        "walk_still_sphere.lattice.usda"]


def _clip_shot(d: Path, clip_names) -> Path:
    """``d/shot.usda``: the stick figure with a sphere, its SkelAnimation's samples moved
    into value clips ``clip_names`` (the first half of the frames, then the rest) next
    to it, with a manifest."""
    from pxr import Sdf, Usd

    ch = stick_figure()
    shot = write_stage(d / "shot.usda", ch, spheres=[default_sphere(ch)])
    stage = Usd.Stage.Open(str(shot))
    anim = stage.GetPrimAtPath("/Character/Skel/Anim")
    names = ("translations", "rotations", "scales")
    times = anim.GetAttribute("translations").GetTimeSamples()
    half = times[len(times) // 2]
    for k, name in enumerate(clip_names):
        clip = Sdf.Layer.CreateNew(str(d / name))
        Sdf.CreatePrimInLayer(clip, "/Clip")
        Sdf.CopySpec(stage.GetRootLayer(), anim.GetPath(), clip, "/Clip/Anim")
        for n in names:
            spec = clip.GetAttributeAtPath(f"/Clip/Anim.{n}")
            for t in list(clip.ListTimeSamplesForPath(spec.path)):
                if (t >= half) != bool(k):
                    clip.EraseTimeSample(spec.path, t)
        clip.Save()
    for n in names:
        for t in anim.GetAttribute(n).GetTimeSamples():
            anim.GetAttribute(n).ClearAtTime(t)
    api = Usd.ClipsAPI(anim)
    api.SetClipAssetPaths(Sdf.AssetPathArray([f"./{n}" for n in clip_names]))
    api.SetClipPrimPath("/Clip/Anim")
    api.SetClipActive([(times[0], 0), (half, 1)])
    api.SetClipTimes([(times[0], times[0]), (times[-1], times[-1])])
    api.GenerateClipManifest().Export(str(d / "manifest.usda"))
    api.SetClipManifestAssetPath(Sdf.AssetPath("./manifest.usda"))
    stage.GetRootLayer().Save()
    return shot


def test_out_would_overwrite_a_value_clip(capfd, tmp_path):
    """A value clip named as an output (``shot.anim.usda`` next to ``shot.usda``): USD opens
    clip layers only when their values are asked for, so a check of the layers used at
    opening alone let ``--force`` replace the clip with the override."""
    d = tmp_path / "shot"
    d.mkdir()
    shot = _clip_shot(d, ["clip0.usda", "shot.anim.usda"])
    import gc
    gc.collect()    # no clip layer left open in this process (apply must find them itself)
    _fails(capfd, ["apply", str(shot), "--force", *FAST],
           r"shot\.anim\.usda: would overwrite a source layer; choose another --out", d)
    from pxr import Usd
    st = Usd.Stage.Open(str(shot))
    assert len(st.GetPrimAtPath("/Character/Skel/Anim").GetAttribute(
        "translations").GetTimeSamples()) == 6, "the clips give the samples"
    del st
    # elsewhere it runs, and its provenance records the clips and the manifest
    out = tmp_path / "out"
    res = run_cli(capfd, _apply(shot, out))
    assert res.code == 0, res.err
    from pxr import Sdf
    rec = json.loads(Sdf.Layer.OpenAsAnonymous(str(out / "shot.anim.usda"))
                     .customLayerData["usdlattice"]["layers"])
    assert sorted(Path(k).name for k in rec) == ["clip0.usda", "manifest.usda",
                                                 "shot.anim.usda", "shot.usda"]


@pytest.mark.parametrize("layout", ["one joint", "all roots"])
def test_a_skeleton_with_no_bone(capfd, tmp_path, layout):
    """No bone to build a body from: a one-joint skeleton, or joints that are all roots (an
    export with skeleton-space locals): one line for apply and for evaluate, where both
    stopped on an internal error."""
    from helpers import Character

    ch = stick_figure()
    if layout == "one joint":
        ch = Character(joints=["j0"], parents=np.array([-1]), rest=ch.rest[:1],
                       times=ch.times, translations=ch.translations[:, :1],
                       rotations=ch.rotations[:, :1], scales=ch.scales[:, :1])
    else:
        from helpers import world_positions
        P = world_positions(ch)
        J = len(ch.joints)
        ch = Character(joints=[f"j{j}" for j in range(J)], parents=np.full(J, -1),
                       rest=P[0], times=ch.times, translations=P.copy(),
                       rotations=np.tile([1.0, 0.0, 0.0, 0.0], P.shape[:2] + (1,)),
                       scales=ch.scales)
    d = tmp_path / "src"
    d.mkdir()
    shot = write_stage(d / "char.usda", ch, spheres=[default_sphere(stick_figure())])
    out = tmp_path / "out"
    _fails(capfd, _apply(shot, out), r"/Character/Skel: no bone to build the body from", d)
    assert not out.exists()
    _fails(capfd, ["evaluate", str(shot), str(shot)], r"no bone to build the body from", d)


def test_evaluate_a_result_of_another_skeleton(capfd, tmp_path):
    """``evaluate`` of a stage whose skeleton has the source's path but other joints (the
    walk sample's 21 against the stick figure's 7): one line, where it stopped on an
    internal error (an index or a broadcast out of bounds)."""
    d = tmp_path / "src"
    d.mkdir()
    fig = write_stage(d / "char.usda", stick_figure(), spheres=[default_sphere(stick_figure())])
    walk = REPO / "samples" / "walk_still_sphere.usda"
    for a, b in ((fig, walk), (walk, fig)):
        _fails(capfd, ["evaluate", str(a), str(b)],
               r"/Character/Skel has other joints than the source's \(\d+ against \d+\)", d)


def test_render_and_movie_names_are_checked_before_anything_is_written(capfd, tmp_path):
    """``render --out`` a folder or a .jpg, a ``--frame`` outside the clip, ``apply
    --movie m.avi``: one line each and nothing written. (``render`` wrote FOLDER.png and
    said it wrote FOLDER, a .jpg stopped on an internal error, an outside frame drew the
    nearest, and apply refused the movie only after its three layers were written.)"""
    d = tmp_path / "src"
    d.mkdir()
    ch = stick_figure()
    shot = write_stage(d / "char.usda", ch, spheres=[default_sphere(ch)])
    out = tmp_path / "out"
    out.mkdir()
    _fails(capfd, ["render", str(shot), "--out", str(out)], r"is a folder", d, out)
    _fails(capfd, ["render", str(shot), "--out", str(out / "s.jpg")], r"is a PNG", d, out)
    _fails(capfd, ["render", str(shot), "--out", str(out / "s.png"), "--frame", "9999"],
           r"--frame 9999: outside the clip's times 0-5", d, out)
    _fails(capfd, _apply(shot, out, "--movie", str(out / "m.avi")),
           r"cannot write a movie as m\.avi: use \.gif or \.mp4", d, out)
    assert list(out.iterdir()) == []


def test_outputs_the_run_would_clobber_or_lose_are_refused_first(capfd, tmp_path):
    """A --report naming one of the layers the run writes (it replaced that layer with
    JSON, and USD then skipped the sublayer), a --movie into a folder that does not exist
    (refused only after the three layers had replaced the earlier ones), a --cell-size a
    million times the body (an internal error), --obstacle-skeleton naming the one
    skeleton to deform (said that no Skeleton had an animation) and --max-iterations 0
    (ran one): each refused before anything is written, earlier outputs kept."""
    d = tmp_path / "src"
    d.mkdir()
    ch = stick_figure()
    shot = write_stage(d / "char.usda", ch, spheres=[default_sphere(ch)])
    out = tmp_path / "out"
    res = run_cli(capfd, _apply(shot, out))
    assert res.code == 0, res.err
    anim = out / "char.anim.usda"
    _fails(capfd, _apply(shot, out, "--report", str(anim), "--force"),
           r"--report .*char\.anim\.usda: is one of the layers this run writes", d, out)
    _fails(capfd, _apply(shot, out, "--movie", str(tmp_path / "nowhere" / "m.gif"), "--force"),
           r"--movie .*m\.gif: the folder .*nowhere does not exist", d, out)
    _fails(capfd, _apply(shot, out, "--cell-size", "1e100", "--force", "--method", "default"),
           r"--cell-size 1e\+100 m is .* times the body height .*use --cell-size", d, out)
    _fails(capfd, _apply(shot, out, "--obstacle-skeleton", "/Character/Skel", "--force"),
           r"every animated Skeleton \(/Character/Skel\) is named by --obstacle-skeleton", d,
           out)
    res = run_cli(capfd, _apply(shot, out, "--max-iterations", "0", "--force"))
    assert res.code == 2 and "--max-iterations: must be at least 1" in res.err, res.err


def test_evaluate_says_when_the_result_was_made_from_another_stage(capfd, tmp_path):
    """``evaluate SOURCE RESULT`` where RESULT's provenance names another stage: one
    warning saying which (it measured a twist's result against a punch with no word)."""
    samples = Path(__file__).resolve().parents[1] / "samples"
    out = tmp_path / "out"
    res = run_cli(capfd, ["apply", str(samples / "twist_two_spheres.usda"), "--out", str(out),
                          *FAST])
    assert res.code == 0, res.err
    result = out / "twist_two_spheres.deformed.usda"
    res = run_cli(capfd, ["evaluate", str(samples / "punch_moving_sphere.usda"), str(result)])
    said = [ln for ln in res.err_lines if "usdlattice wrote it from" in ln]
    assert len(said) == 1 and "twist_two_spheres.usda, not from" in said[0], res.err
    res = run_cli(capfd, ["evaluate", str(samples / "twist_two_spheres.usda"), str(result)])
    assert res.code == 0 and "usdlattice wrote it from" not in res.err, res.err


def test_a_radius_or_margin_many_times_the_body_is_one_line(capfd, tmp_path):
    """``--margin 1e6`` left the motion as it was with no word (nothing was deeper than
    such a margin); ``--body-radius 1e6`` blamed the stage's units. Over ten times the
    body's height, each is refused naming itself; a large but sane value still runs."""
    d = tmp_path / "src"
    d.mkdir()
    ch = stick_figure()
    shot = write_stage(d / "char.usda", ch, spheres=[default_sphere(ch)])
    out = tmp_path / "out"
    _fails(capfd, _apply(shot, out, "--margin", "1e6"),
           r"--margin 1e\+06 m is .* times the body height", d)
    _fails(capfd, _apply(shot, out, "--body-radius", "1e6"),
           r"--body-radius 1e\+06 m is .* times the body height", d)
    res = run_cli(capfd, _apply(shot, out, "--margin", "0.3"))
    assert res.code == 0, res.err
