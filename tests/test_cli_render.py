"""Issue 6: the command line's pictures, progress and ``evaluate`` (README, "Command line").

* ``apply`` without ``--render`` never imports VTK/PyVista;
* ``apply --render`` writes ``DIR/STEM.qa.png`` and ``DIR/STEM.penetration.png`` with no
  display, ``--movie OUT.gif`` a multi-frame gif;
* ``usdlattice render`` pictures a source stage or a ``STEM.deformed.usda`` (read back
  from the written layers: the same data ``apply --render`` draws);
* a progress bar only on a terminal and without ``--quiet``; one summary line per
  skeleton on stderr after success;
* ``usdlattice evaluate`` (table and ``--json``) agrees with ``apply --report``.
"""
from __future__ import annotations

import json
import os
import pty
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from helpers import SHOTS, reduce_motion_text, run_cli

ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"
WALK = SAMPLES / "walk_still_sphere.usda"          # 1 window, metersPerUnit 0.01
TWIST = SAMPLES / "twist_two_spheres.usda"         # 2 windows (default method), Z-up
ATTACK = SAMPLES / "attack_two_characters.usda"    # 2 skeletons, both named "Skel"
PUNCH_SHOT = SHOTS / "punch_moving_sphere.usda"
SUMMARY = re.compile(r"^usdlattice: (/\S+): (\d+) frames, penetration max (\d+\.\d) -> "
                     r"(\d+\.\d) cm, sum (\d+\.\d{3}) -> (\d+\.\d{3}) m over (\d+) -> (\d+) frames$")
TQDM_MARKS = ("\r", "%|", "it/s", "s/it", "\u2588", "\x1b[")


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env.update(extra)
    return env


def _png(path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        assert im.format == "PNG", path
        return np.asarray(im.convert("RGB"))


def assert_picture(path, min_size=(1, 1)):
    """A PNG of at least ``min_size`` (w, h) that shows something (not one flat colour)."""
    img = _png(path)
    h, w = img.shape[:2]
    assert w >= min_size[0] and h >= min_size[1], f"{path}: {w}x{h}"
    flat = img.reshape(-1, 3)
    bg = np.median(flat, axis=0)
    differs = np.abs(flat.astype(int) - bg).max(axis=1) > 40
    assert differs.mean() > 0.03, f"{path} is (nearly) blank"
    assert len(np.unique(flat[:: max(1, len(flat) // 200000)], axis=0)) > 50, f"{path}: few colours"
    return img


# --------------------------------------------------------------------------- imports
def test_apply_without_render_never_imports_vtk(tmp_path):
    code = ("import sys; from usdlattice.cli import main; "
            f"rc = main(['apply', {str(WALK)!r}, '--out', {str(tmp_path / 'out')!r}, '--quiet']); "
            "assert rc == 0, rc; "
            "bad = sorted(m for m in sys.modules if m.startswith('vtkmodules') or m == 'vtk' "
            "or m == 'pyvista'); "
            "assert not bad, bad; "
            "print('ok', 'matplotlib' in sys.modules)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(),
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split()[0] == "ok"
    assert p.stdout.split()[1] == "False", "matplotlib imported without --render"
    assert (tmp_path / "out" / "walk_still_sphere.deformed.usda").is_file()


def test_apply_never_runs_numpy_f2py_or_testing_yet_both_still_work(tmp_path):
    # SciPy's array-API shim touches every NumPy name; usdlattice.apply makes the two
    # submodules it never uses lazy (0.15-0.2 s of start): not executed by a whole apply,
    # and working as ever on first use
    code = ("import sys; from usdlattice.cli import main; "
            f"rc = main(['apply', {str(WALK)!r}, '--out', {str(tmp_path / 'out')!r}, '--quiet']); "
            "assert rc == 0, rc; "
            "ran = sorted(m for m in ('numpy.f2py.crackfortran', 'numpy.testing._private.utils') "
            "if m in sys.modules); "
            "assert 'scipy.sparse' in sys.modules; "
            "assert not ran, ran; "
            "import numpy, numpy.testing as nt; nt.assert_allclose([1.0], [1.0]); "
            "assert callable(numpy.f2py.run_main); "
            "print('ok')")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(),
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split()[0] == "ok"


# --------------------------------------------------------------------------- apply --render
def test_apply_render_and_movie_without_display(tmp_path):
    # the walk sample cut to the 24 samples around the contact (frames 32-55), to keep the
    # movie quick
    clip = tmp_path / "walk_still_sphere.usda"
    clip.write_text(reduce_motion_text(WALK.read_text(), keep=24, start=32))
    out = tmp_path / "out"
    gif = tmp_path / "movies" / "walk.gif"
    gif.parent.mkdir()
    p = subprocess.run([sys.executable, "-m", "usdlattice", "apply", str(clip), "--out", str(out),
                        "--render", "--movie", str(gif), "--method", "paper"],
                       capture_output=True, text=True, env=_env(), timeout=600)
    assert p.returncode == 0, p.stderr
    assert "24 frames, penetration max 7.8" in p.stderr
    sheet, plot = out / "walk_still_sphere.qa.png", out / "walk_still_sphere.penetration.png"
    img = assert_picture(sheet, (1600, 900))
    assert_picture(plot, (600, 300))
    # the penetration shows in the sheet: some red-dominant pixels (the depth colour scale)
    red = (img[..., 0].astype(int) - img[..., 2]) > 100
    assert red.mean() > 0.001
    # stdout names every file written
    for f in (sheet, plot, gif):
        assert f"wrote {f}" in p.stdout
    from PIL import Image

    with Image.open(gif) as im:
        assert im.format == "GIF"
        n = im.n_frames
        assert n == 24, n           # every frame (a movie keeps up to 120)
        im.seek(0)
        first = np.asarray(im.convert("RGB")).copy()
        im.seek(n // 2)
        mid = np.asarray(im.convert("RGB")).copy()
        assert first.shape[1] >= 640
    assert np.abs(first.astype(int) - mid).max() > 40, "the movie does not move"


def test_movie_alone_writes_only_the_movie(tmp_path, capsys, monkeypatch):
    """``--movie`` without ``--render``: the README lists the sheet and the plot under
    ``--render`` only."""
    from usdlattice.qa import plot

    from usdlattice.qa import render

    written = []
    monkeypatch.setattr(render, "contact_sheet", lambda qa, path, **k: written.append(("sheet", path)))
    monkeypatch.setattr(plot, "penetration_plot", lambda qa, path, **k: written.append(("plot", path)))
    monkeypatch.setattr(render, "movie", lambda qa, path, **k: written.append(("movie", path)))
    gif = tmp_path / "m.gif"
    r = run_cli(capsys, ["apply", WALK, "--out", tmp_path / "out", "--movie", gif,
                         "--method", "paper", "--quiet"])
    assert r.code == 0, r.err
    assert [w[0] for w in written] == ["movie"]
    assert not list((tmp_path / "out").glob("*.png"))


def test_movie_per_skeleton_next_to_the_first(tmp_path, capsys, monkeypatch):
    """Two skeletons: ``m.gif`` and ``m.1.gif`` in the folder asked for (dots in folder
    names do not matter)."""
    from usdlattice.qa import render

    written = []
    monkeypatch.setattr(render, "movie", lambda qa, path, **k: written.append(str(path)))
    folder = tmp_path / "v1.2" / "qa.d"
    folder.mkdir(parents=True)
    r = run_cli(capsys, ["apply", ATTACK, "--out", tmp_path / "out", "--movie", folder / "m.gif",
                         "--quiet"])
    assert r.code == 0, r.err
    assert written == [str(folder / "m.gif"), str(folder / "m.1.gif")]


# --------------------------------------------------------------------------- render command
def _capture_qa(monkeypatch):
    """Record the QAData handed to the sheet renderer (and skip the drawing)."""
    from usdlattice.qa import plot

    from usdlattice.qa import render

    seen = []

    def sheet(qa, path, frames=None, **kw):
        seen.append((qa, str(path), frames))
        Path(path).write_bytes(b"")
        return []
    monkeypatch.setattr(render, "contact_sheet", sheet)
    monkeypatch.setattr(plot, "penetration_plot", lambda qa, path, **kw: Path(path).write_bytes(b""))
    return seen


def _same_qa(a, b, atol=2e-5):
    """The QA data ``render`` reads back from the written layers equals what ``apply``
    drew from memory (up to float32 storage)."""
    assert a.up == b.up and a.tcps == b.tcps
    np.testing.assert_array_equal(a.times, b.times)
    np.testing.assert_array_equal(a.parents, b.parents)
    np.testing.assert_array_equal(np.asarray(a.bones), np.asarray(b.bones))
    assert a.body_radius == b.body_radius
    np.testing.assert_allclose(a.source, b.source, atol=1e-9)
    np.testing.assert_allclose(a.result, b.result, atol=atol)
    np.testing.assert_allclose(a.centers, b.centers, atol=1e-9)
    np.testing.assert_allclose(a.radii, b.radii, atol=1e-9)
    np.testing.assert_allclose(a.pen_before, b.pen_before, atol=1e-9)
    np.testing.assert_allclose(a.pen_after, b.pen_after, atol=atol)
    assert tuple(int(x) for x in a.lattice_shape) == tuple(int(x) for x in b.lattice_shape)
    for name in ("lattice_rest", "lattice_deformed", "constraint_rest", "constraint_target",
                 "pinned"):
        x, y = np.asarray(getattr(a, name), float), np.asarray(getattr(b, name), float)
        assert x.shape == y.shape, name
        np.testing.assert_allclose(x, y, atol=atol, err_msg=name)


@pytest.mark.parametrize("sample,skeleton,windows", [
    (WALK, None, 1),
    (TWIST, None, 2),
    (ATTACK, "/Defender/Skel", 1),
    (ATTACK, "/Attacker/Skel", 1),
], ids=["walk", "twist-2-windows", "attack-defender", "attack-attacker"])
def test_render_deformed_reads_what_apply_drew(tmp_path, capsys, monkeypatch, sample, skeleton,
                                               windows):
    seen = _capture_qa(monkeypatch)
    out = tmp_path / "out"
    rep = tmp_path / "r.json"
    r = run_cli(capsys, ["apply", sample, "--out", out, "--render", "--quiet", "--report", rep])
    assert r.code == 0, r.err
    report = json.loads(rep.read_text())
    by_skel = {s["skeleton"]: s for s in report["skeletons"]}
    k = 0 if skeleton is None else list(by_skel).index(skeleton)
    skeleton = skeleton or list(by_skel)[0]
    assert by_skel[skeleton]["lattice"]["windows"] == windows
    assert len(seen) == len(by_skel)
    qa_apply = seen[k][0]
    deformed = out / f"{sample.stem}.deformed.usda"
    argv = ["render", deformed, "--out", tmp_path / "pics" / "r.png"]
    if k:
        argv += ["--skeleton", skeleton]
    r = run_cli(capsys, argv)
    assert r.code == 0, r.err
    qa_render = seen[-1][0]
    _same_qa(qa_render, qa_apply)
    assert (tmp_path / "pics" / "r.png").is_file()


def test_render_source_stage(tmp_path, capsys):
    out = tmp_path / "src.png"
    r = run_cli(capsys, ["render", WALK, "--out", out])
    assert r.code == 0, r.err
    assert f"wrote {out}" in r.out
    assert_picture(out, (1600, 900))


def test_render_source_has_no_result_change(tmp_path, capsys, monkeypatch):
    """On a plain stage the 'result' row is the source itself and the lattice is at rest."""
    seen = _capture_qa(monkeypatch)
    r = run_cli(capsys, ["render", WALK, "--out", tmp_path / "x.png", "--frame", "45"])
    assert r.code == 0, r.err
    qa, _, frames = seen[0]
    assert frames == [45.0]
    np.testing.assert_array_equal(qa.source, qa.result)
    np.testing.assert_array_equal(qa.lattice_rest, qa.lattice_deformed)
    # the sample has a bound mesh: the sheet draws it and shows its deepest vertex, as
    # UsdSkel skins it
    assert qa.has_skin and len(qa.skin.faces) > 0
    from usdlattice.usd import read, scene
    from usdlattice.usd.skin import usdskel_skinned_points

    st = read.open_stage(str(WALK), [])
    info = read.stage_info(st, str(WALK))
    (sp, _), = read.select_skeletons(st, str(WALK))
    X = usdskel_skinned_points(st, sp, qa.times, info.meters_per_unit)
    ob = scene.read_obstacles(st, info, qa.times, None)
    d = np.linalg.norm(X[:, :, None] - ob.centers[:, None], axis=-1)
    deepest = float(np.max(np.where(ob.radii[:, None] > 0, ob.radii[:, None] - d, 0.0)))
    assert deepest > 0.02
    assert qa.pen_before.max() == pytest.approx(deepest, abs=1e-5)
    assert np.prod(qa.lattice_shape) == len(qa.lattice_rest)


def test_render_deformed_with_frames(tmp_path, capsys):
    out = tmp_path / "out"
    r = run_cli(capsys, ["apply", WALK, "--out", out, "--method", "paper", "--quiet"])
    assert r.code == 0, r.err
    pic = tmp_path / "two.png"
    r = run_cli(capsys, ["render", out / "walk_still_sphere.deformed.usda", "--out", pic,
                         "--frame", "30", "45"])
    assert r.code == 0, r.err
    img = assert_picture(pic, (1600, 900))
    # a different frame choice draws a different sheet
    pic2 = tmp_path / "other.png"
    r = run_cli(capsys, ["render", out / "walk_still_sphere.deformed.usda", "--out", pic2,
                         "--frame", "10", "80"])
    assert r.code == 0, r.err
    img2 = _png(pic2)
    assert img.shape == img2.shape and np.abs(img.astype(int) - img2).max() > 40


@pytest.mark.skipif(not PUNCH_SHOT.is_file(), reason=f"{PUNCH_SHOT} not found")
def test_render_shared_punch_shot(tmp_path, capsys):
    out = tmp_path / "punch.png"
    r = run_cli(capsys, ["render", PUNCH_SHOT, "--out", out])
    assert r.code == 0, r.err
    assert_picture(out, (1600, 900))


# --------------------------------------------------------------------------- progress
def _summary_lines(err):
    return [ln for ln in err.splitlines() if SUMMARY.match(ln)]


@pytest.mark.parametrize("quiet", [False, True], ids=["not-a-tty", "quiet"])
def test_no_progress_bar_without_terminal(tmp_path, capsys, quiet):
    rep = tmp_path / "r.json"
    args = ["apply", WALK, "--out", tmp_path / "out", "--method", "paper", "--report", rep]
    r = run_cli(capsys, args + (["--quiet"] if quiet else []))
    assert r.code == 0, r.err
    for mark in TQDM_MARKS:
        assert mark not in r.err, f"progress output {mark!r} on stderr"
    # exactly one line: the summary, printed after success, matching the report
    assert len(r.err_lines) == 1, r.err
    m = SUMMARY.match(r.err_lines[0])
    assert m, r.err_lines[0]
    s = json.loads(rep.read_text())["skeletons"][0]
    b, a = s["penetration_m"]["before"], s["penetration_m"]["after"]
    assert m.group(1) == "/Character/Skel" and int(m.group(2)) == 90 == s["frames"]
    assert float(m.group(3)) == round(b["max"] * 100, 1) == 7.8
    assert float(m.group(4)) == round(a["max"] * 100, 1)
    assert float(m.group(5)) == round(b["sum"], 3) and float(m.group(6)) == round(a["sum"], 3)
    assert (int(m.group(7)), int(m.group(8))) == (b["frames"], a["frames"])
    if quiet:
        assert r.out == ""
    else:
        assert r.out.startswith("wrote ") and "walk_still_sphere.deformed.usda" in r.out


def test_one_summary_line_per_skeleton(tmp_path, capsys):
    r = run_cli(capsys, ["apply", TWIST, "--out", tmp_path / "o1", "--quiet"])
    assert r.code == 0, r.err
    assert [SUMMARY.match(ln).group(1) for ln in _summary_lines(r.err)] == ["/Character/Skel"]
    r = run_cli(capsys, ["apply", ATTACK, "--out", tmp_path / "o2", "--quiet"])
    assert r.code == 0, r.err
    lines = [ln for ln in r.err_lines if not ln.startswith("usdlattice: warning:")]
    assert [ln.split(":")[1].strip() for ln in lines] == ["/Defender/Skel", "/Attacker/Skel"]


def test_no_summary_after_failure(tmp_path, capsys, monkeypatch):
    from pxr import Sdf

    def boom(self):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(Sdf.Layer, "ExportToString", boom)
    r = run_cli(capsys, ["apply", WALK, "--out", tmp_path / "out", "--method", "paper", "--quiet"])
    assert r.code == 1
    assert len(r.err_lines) == 1 and r.errors, r.err


def _run_on_pty(argv, timeout=300, size=(40, 120)):
    """Run ``argv`` with stderr on a pseudo-terminal of ``size`` (rows, cols); returns
    (returncode, stdout, what the terminal received)."""
    import fcntl
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", size[0], size[1], 0, 0))
    p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave,
                         env=_env())
    os.close(slave)
    buf = bytearray()

    def reader():
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: the child closed the terminal
                break
            if not data:
                break
            buf.extend(data)
    t = threading.Thread(target=reader, daemon=True)
    t.start()
    try:
        out, _ = p.communicate(timeout=timeout)
    finally:
        t.join(10)
        os.close(master)
    return p.returncode, out.decode(), buf.decode("utf-8", "replace")


def test_progress_bar_on_a_terminal(tmp_path):
    base = [sys.executable, "-m", "usdlattice", "apply", str(WALK), "--method", "paper"]
    code, out, term = _run_on_pty(base + ["--out", str(tmp_path / "a")])
    assert code == 0, term
    assert "\r" in term.replace("\r\n", "\n")
    assert re.search(r"constraints:\s+\d+%\|", term), term[-2000:]
    assert "90/90" in term
    assert "wrote " in out
    # the bar is cleared (leave=False); the summary still ends the output
    lines = [ln for ln in term.replace("\r\n", "\n").split("\n") if ln.strip()]
    assert SUMMARY.match(lines[-1].split("\r")[-1]), lines[-1][-300:]
    # --quiet on the same terminal: no bar, just the summary
    code, out, term = _run_on_pty(base + ["--out", str(tmp_path / "b"), "--quiet"])
    assert code == 0, term
    assert out == ""
    lines = term.replace("\r\n", "\n").splitlines()
    assert len(lines) == 1 and SUMMARY.match(lines[0]), term
    assert "\r" not in term.replace("\r\n", "\n")


def test_progress_bar_when_isatty(tmp_path, capsys, monkeypatch):
    """In-process: a stderr that says it is a terminal gets a tqdm bar."""
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    monkeypatch.setenv("COLUMNS", "100")
    monkeypatch.setenv("LINES", "40")
    r = run_cli(capsys, ["apply", WALK, "--out", tmp_path / "out", "--method", "paper"])
    assert r.code == 0, r.err
    assert "\r" in r.err and "%|" in r.err
    assert _summary_lines(r.err.replace("\r", "\n"))


# --------------------------------------------------------------------------- evaluate
METRIC_KEYS = ("penetration_m", "foot_slip_m", "idle_displacement_m", "acceleration_ratio",
               "bone_length_change")


def _flat(d, prefix=""):
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flat(v, f"{prefix}/{k}"))
    else:
        out[prefix] = d
    return out


@pytest.fixture(scope="module")
def applied(tmp_path_factory):
    """``apply --method paper`` on the walk sample (it leaves penetration behind, so every
    metric is non-trivial), its report and the deformed stage."""
    d = tmp_path_factory.mktemp("evaluate")
    shutil.copyfile(WALK, d / WALK.name)
    rep = d / "r.json"
    from usdlattice.cli import main

    assert main(["apply", str(d / WALK.name), "--out", str(d / "out"), "--method", "paper",
                 "--quiet", "--report", str(rep)]) == 0
    return d / WALK.name, d / "out" / "walk_still_sphere.deformed.usda", json.loads(rep.read_text())


def test_evaluate_json_matches_apply_report(applied, capsys):
    src, res, report = applied
    r = run_cli(capsys, ["evaluate", src, res, "--json"])
    assert r.code == 0, r.err
    data = json.loads(r.out)
    assert data["body_radius_m"] == 0.08
    (ev,) = data["skeletons"]
    (rep,) = report["skeletons"]
    assert ev["skeleton"] == rep["skeleton"] == "/Character/Skel"
    assert ev["frames"] == rep["frames"] == 90
    for key in METRIC_KEYS:
        assert key in ev, key
    expected = _flat({"penetration_m": rep["penetration_m"],
                      **{k: rep["metrics"][k] for k in METRIC_KEYS[1:]}})
    got = _flat({k: ev[k] for k in METRIC_KEYS})
    assert set(got) == set(expected)
    assert len(expected) >= 14
    for k, v in expected.items():
        assert got[k] == pytest.approx(v, abs=1e-6), k
    # non-trivial values: the comparison means something
    assert ev["penetration_m"]["after"]["max"] > 0.02
    assert ev["penetration_m"]["before"]["max"] > ev["penetration_m"]["after"]["max"]
    assert ev["foot_slip_m"]["max"] > 0 and ev["idle_displacement_m"]["max"] > 0


def test_evaluate_table(applied, capsys):
    src, res, report = applied
    r = run_cli(capsys, ["evaluate", src, res])
    assert r.code == 0, r.err
    (rep,) = report["skeletons"]
    pen = rep["penetration_m"]
    text = r.out
    assert "/Character/Skel (90 frames)" in text
    rows = {ln[:30].strip(): ln[30:].split() for ln in text.splitlines() if ln.startswith("  ")}
    assert rows["penetration sum (m)"] == [f"{pen['before']['sum']:.4f}", f"{pen['after']['sum']:.4f}"]
    assert rows["penetration max (m)"] == [f"{pen['before']['max']:.4f}", f"{pen['after']['max']:.4f}"]
    assert rows["frames > 5 mm"] == [str(pen["before"]["frames"]), str(pen["after"]["frames"])]
    m = rep["metrics"]
    assert float(rows["foot slip max (m)"][0]) == pytest.approx(m["foot_slip_m"]["max"], abs=6e-5)
    assert float(rows["idle displacement (m)"][0]) == pytest.approx(
        m["idle_displacement_m"]["mean"], abs=6e-5)
    assert float(rows["of it, the pose (m)"][0]) == pytest.approx(
        m["idle_displacement_m"]["pose_mean"], abs=6e-5)
    assert float(rows["acceleration ratio"][0]) == pytest.approx(m["acceleration_ratio"], abs=6e-4)


def test_evaluate_takes_the_radius_apply_used(tmp_path, capsys):
    """``apply --body-radius 0.05 --rom-margin 10``, then ``evaluate`` with neither: it reads
    the 0.05 m and the 10 degrees apply recorded in the result's layers and measures what
    the report measured (with a person's 0.08 m it measured deeper); a radius given still
    wins."""
    shutil.copyfile(WALK, tmp_path / WALK.name)
    rep = tmp_path / "r.json"
    res = tmp_path / "out" / "walk_still_sphere.deformed.usda"
    r = run_cli(capsys, ["apply", tmp_path / WALK.name, "--out", tmp_path / "out", "--method",
                         "paper", "--quiet", "--report", rep, "--body-radius", "0.05",
                         "--rom-margin", "10"])
    assert r.code == 0, r.err
    (sk,) = json.loads(rep.read_text())["skeletons"]
    r = run_cli(capsys, ["evaluate", tmp_path / WALK.name, res, "--json"])
    assert r.code == 0, r.err
    got = json.loads(r.out)
    assert got["body_radius_m"] == 0.05
    (ev,) = got["skeletons"]
    assert ev["body_radius_m"] == 0.05
    for when in ("before", "after"):
        assert ev["penetration_m"][when]["max"] == pytest.approx(
            sk["penetration_m"][when]["max"], abs=1e-6)
    # and the range-of-motion margin apply used (10 degrees)
    assert ev["plausibility"]["rom_excess_deg"]["margin_deg"] == 10.0
    assert ev["plausibility"]["rom_excess_deg"] == sk["metrics"]["plausibility"]["rom_excess_deg"]
    r = run_cli(capsys, ["evaluate", tmp_path / WALK.name, res, "--json", "--body-radius", "0.08"])
    given = json.loads(r.out)
    assert given["body_radius_m"] == 0.08
    assert given["skeletons"][0]["penetration_m"]["before"]["max"] > \
        ev["penetration_m"]["before"]["max"] + 0.02
    # the source itself records nothing: the default for the character's size
    r = run_cli(capsys, ["evaluate", tmp_path / WALK.name, tmp_path / WALK.name, "--json"])
    assert json.loads(r.out)["body_radius_m"] == 0.08


def test_evaluate_source_against_itself(applied, capsys):
    src, _, _ = applied
    r = run_cli(capsys, ["evaluate", src, src, "--json"])
    assert r.code == 0, r.err
    (ev,) = json.loads(r.out)["skeletons"]
    assert ev["penetration_m"]["after"] == ev["penetration_m"]["before"]
    assert ev["foot_slip_m"]["max"] == 0 and ev["idle_displacement_m"]["max"] == 0
    assert ev["acceleration_ratio"] == pytest.approx(1.0)
    assert ev["bone_length_change"]["max_m"] == 0
