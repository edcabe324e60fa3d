"""Issue 17: ``usdlattice batch``, on local worker processes and on a real Dask cluster.

README, "Batch and farm": every shot runs as ``apply`` would (the same three layers,
the same joints); a bad shot gets its one error line and does not stop the others
(exit 1); a worker process killed mid-run costs a retry of its shot; Ctrl-C stops
cleanly and leaves the finished shots; a rerun skips up-to-date shots and rewrites
nothing; the report lists every shot. The Dask tests start a scheduler and two
workers on 127.0.0.1 (no mocks) and skip when ``distributed`` is not installed.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import SHOTS, requires_shared, run_cli, sha256, temp_leftovers
from pxr import Usd, UsdGeom, UsdSkel


def _sigint_default():
    """``preexec_fn`` of a batch that a test interrupts: SIGINT at its default, as in a
    foreground process a terminal's Ctrl-C reaches. A process started with SIGINT
    ignored (a background job of a non-interactive shell: ``make test &``) keeps it
    ignored across ``exec``, and Python honours that, so the batch would not stop."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT / "samples"
KINDS = ("lattice", "anim", "deformed")
#: Small and quick: a coarse lattice (as the golden tests).
OPTS = ["--cell-size", "0.25"]
TIMEOUT = 120.0

try:
    import distributed  # noqa: F401
    HAVE_DASK = True
except ImportError:
    HAVE_DASK = False
needs_dask = pytest.mark.skipif(not HAVE_DASK, reason="Dask's distributed is not installed "
                                "(pip install -e '.[distributed]')")
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="the kill and signal tests use Linux process semantics")


# --------------------------------------------------------------------------- helpers
def make_shots(folder: Path, names=("walk_still_sphere", "punch_moving_sphere")) -> list:
    """Copies of samples in ``folder`` (writable); ``name`` may be ``copy=sample``."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name in names:
        stem, _, sample = name.partition("=")
        dst = folder / f"{stem}.usda"
        shutil.copyfile(SAMPLES / f"{sample or stem}.usda", dst)
        os.chmod(dst, 0o644)
        out.append(dst)
    return out


def layers(out: Path, stem: str) -> dict:
    return {k: out / f"{stem}.{k}.usda" for k in KINDS}


def joint_positions(path: Path) -> np.ndarray:
    """World joint positions (m) of every skeleton at every sample time, (T, J, 3)."""
    stage = Usd.Stage.Open(str(path))
    mpu = float(UsdGeom.GetStageMetersPerUnit(stage))
    cache = UsdSkel.Cache()
    out = []
    for prim in stage.Traverse():
        if not prim.IsA(UsdSkel.Skeleton):
            continue
        q = cache.GetSkelQuery(UsdSkel.Skeleton(prim))
        xf = UsdGeom.XformCache()
        for t in q.GetAnimQuery().GetJointTransformTimeSamples():
            xf.SetTime(t)
            to_world = np.array(xf.GetLocalToWorldTransform(prim))
            W = np.array([np.array(m) for m in q.ComputeJointSkelTransforms(t)])
            out.append((W @ to_world)[:, 3, :3] * mpu)
    assert out, f"{path}: no animated skeleton"
    return np.array(out)


def assert_same_as_apply(got: Path, want: Path, stem: str):
    """The batch's three layers are apply's: the joints to 1e-9 m, the text byte for byte
    (both output folders sit at the same depth, so the relative source paths agree)."""
    g, w = layers(got, stem), layers(want, stem)
    for k in KINDS:
        assert g[k].is_file(), f"{g[k]} missing"
    dj = np.abs(joint_positions(g["deformed"]) - joint_positions(w["deformed"])).max()
    assert dj <= 1e-9, f"{stem}: joints differ from apply's by {dj:.3g} m"
    for k in KINDS:
        assert sha256(g[k]) == sha256(w[k]), f"{g[k].name} differs from apply's"


def stat_of(paths) -> dict:
    return {str(p): (os.stat(p).st_ino, os.stat(p).st_mtime_ns, sha256(p)) for p in paths}


def apply_reference(capsys, shots, out: Path):
    for s in shots:
        r = run_cli(capsys, ["apply", s, "--out", out, "--quiet", *OPTS])
        assert r.code == 0, r.err


def batch_cmd(*args) -> list:
    return [sys.executable, "-m", "usdlattice", "batch", *map(str, args)]


def wait_for(pred, timeout=TIMEOUT, what="condition", proc=None):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"process ended ({proc.returncode}) before {what}: "
                                 f"{proc.stderr.read() if proc.stderr else ''}")
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


def started(hook_dir: Path, stem: str) -> list:
    """PIDs that started ``stem`` (the batch's test hook), oldest first."""
    files = sorted(hook_dir.glob(f"{stem}.*.started"), key=lambda p: p.stat().st_mtime_ns)
    return [int(p.name.split(".")[-2]) for p in files]


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is not alive
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def hook_env(hook_dir: Path, delay: str = "") -> dict:
    env = dict(os.environ, USDLATTICE_BATCH_HOOK_DIR=str(hook_dir))
    if delay:
        env["USDLATTICE_BATCH_HOOK_DELAY"] = delay
    return env


# --------------------------------------------------------------------------- local workers
@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """apply's outputs for two samples (a still and a moving obstacle)."""
    base = tmp_path_factory.mktemp("ref")
    shots = make_shots(base / "shots")
    out = base / "apply"
    for s in shots:
        from usdlattice.cli import main

        assert main(["apply", str(s), "--out", str(out), "--quiet", *OPTS]) == 0
    return base, shots, out


def test_local_batch_equals_apply_and_reports_every_shot(reference, tmp_path):
    base, shots, ref = reference
    out = base / "batch_local"
    rep_path = tmp_path / "report.json"
    code = ("import sys; from usdlattice.cli import main; rc = main(sys.argv[1:]); "
            "bad = sorted({m.split('.')[0] for m in sys.modules} & {'dask', 'distributed'}); "
            "sys.exit(rc if not bad else 'imported ' + ', '.join(bad))")
    r = subprocess.run([sys.executable, "-c", code, "batch", *map(str, shots), "--out", out,
                        "--jobs", "2", "--report", rep_path, *OPTS],
                       capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 0, r.stderr
    for s in shots:
        assert_same_as_apply(out, ref, s.stem)
    # not a terminal: one line per shot, no bar; the summary on stdout
    lines = [ln for ln in r.stderr.splitlines() if not ln.startswith("usdlattice: warning:")]
    assert sorted(ln.split()[2] for ln in lines) == sorted(str(s) for s in shots), r.stderr
    assert all(ln.startswith("usdlattice: ok ") for ln in lines), r.stderr
    assert "2 ok, 0 failed, 0 skipped" in r.stdout
    rep = json.loads(rep_path.read_text())
    assert rep["command"] == "batch" and rep["local_workers"] == 2
    assert [e["status"] for e in rep["shots"]] == ["ok", "ok"]
    for e, s in zip(rep["shots"], shots):
        assert e["path"] == str(s) and e["error"] is None and e["lost_workers"] == 0
        assert e["outputs"]["root"] == str(out / f"{s.stem}.deformed.usda")
        assert e["report"]["source"] == str(s)
        sk = e["report"]["skeletons"][0]
        pen = (sk["metrics"]["skin_penetration_m"] if sk["body"]["kind"] == "skin"
               else sk["penetration_m"])     # the body the run cleared
        assert pen["after"]["max"] < 0.01
        assert e["worker"].split(" pid ")[1].isdigit() and e["wall_s"] > 0
    t = rep["totals"]
    assert (t["shots"], t["ok"], t["failed"], t["skipped"]) == (2, 2, 0, 0)
    assert 0 < t["wall_s"] and t["shot_wall_s"] == pytest.approx(
        sum(e["wall_s"] for e in rep["shots"]), abs=1e-3)


def test_rerun_skips_up_to_date_shots_and_rewrites_nothing(tmp_path, capsys, monkeypatch):
    shots = make_shots(tmp_path / "shots")
    out = tmp_path / "out"
    argv = ["batch", *shots, "--out", out, *OPTS]
    r1 = run_cli(capsys, [*argv, "--report", tmp_path / "r1.json"])
    assert r1.code == 0, r1.err
    first = json.loads((tmp_path / "r1.json").read_text())
    files = [p for s in shots for p in layers(out, s.stem).values()]
    before = stat_of(files)
    r2 = run_cli(capsys, [*argv, "--report", tmp_path / "r2.json"])
    assert r2.code == 0, r2.err
    again = json.loads((tmp_path / "r2.json").read_text())
    assert [e["status"] for e in again["shots"]] == ["skipped", "skipped"]
    assert all(e["worker"] is None and e["report"] is None for e in again["shots"])
    assert stat_of(files) == before                      # not rewritten: same inode, mtime
    # a small fraction of the first run (no worker is even started)
    assert again["totals"]["wall_s"] < 0.2 * first["totals"]["wall_s"], \
        (again["totals"], first["totals"])
    assert r2.err.count("(up to date)") == 2

    # one source changes (a comment: its bytes, not its animation): only that shot runs
    with open(shots[1], "a") as fh:
        fh.write("\n# touched\n")
    r3 = run_cli(capsys, [*argv, "--report", tmp_path / "r3.json"])
    third = json.loads((tmp_path / "r3.json").read_text())
    assert [e["status"] for e in third["shots"]] == ["skipped", "ok"], r3.err
    assert third["shots"][1]["reason"].endswith(f"{shots[1].name} changed")
    now = stat_of(files)
    assert all(now[str(p)] == before[str(p)] for p in layers(out, shots[0].stem).values())
    assert all(now[str(p)][1] > before[str(p)][1] for p in layers(out, shots[1].stem).values())

    # other settings, or another usdlattice version: every shot runs again
    r4 = run_cli(capsys, [*argv, "--margin", "0.02", "--report", tmp_path / "r4.json"])
    assert r4.code == 0, r4.err
    fourth = json.loads((tmp_path / "r4.json").read_text())
    assert [(e["status"], e["reason"]) for e in fourth["shots"]] == [("ok", "other settings")] * 2
    import usdlattice.batch.shots as shots

    monkeypatch.setattr(shots, "__version__", "9.9.9")
    r5 = run_cli(capsys, [*argv, "--margin", "0.02", "--report", tmp_path / "r5.json"])
    fifth = json.loads((tmp_path / "r5.json").read_text())
    assert [e["reason"] for e in fifth["shots"]] == ["written by usdlattice 0.1.0"] * 2, r5.err
    monkeypatch.undo()
    # --force recomputes an up-to-date shot
    r6 = run_cli(capsys, [*argv, "--margin", "0.02", "--force", "--report", tmp_path / "r6.json"])
    sixth = json.loads((tmp_path / "r6.json").read_text())
    assert [e["status"] for e in sixth["shots"]] == ["ok", "ok"], r6.err
    assert temp_leftovers(out) == []


def test_with_render_a_shot_is_up_to_date_only_with_its_pictures(tmp_path, capsys):
    from usdlattice import batch
    from usdlattice.apply import Options

    shot = make_shots(tmp_path / "shots", ["walk_still_sphere"])[0]
    out = tmp_path / "out"
    r = run_cli(capsys, ["batch", shot, "--out", out, "--quiet", *OPTS])
    assert r.code == 0, r.err
    opts = Options(stage=str(shot), out=str(out), cell_size=0.25)
    assert batch.up_to_date(opts) is None
    assert batch.up_to_date(opts, render=True) == "no up-to-date walk_still_sphere.qa.png"
    # an output cut short since (its record still readable) is out of date
    anim = layers(out, shot.stem)["anim"]
    whole = anim.read_bytes()
    anim.write_bytes(whole[:4000])
    assert batch.up_to_date(opts) == ("walk_still_sphere.anim.usda cannot be read whole "
                                      "(damaged since it was written)")
    anim.write_bytes(whole)
    assert batch.up_to_date(opts) is None
    newest = max(p.stat().st_mtime for p in layers(out, shot.stem).values())
    for name in ("qa", "penetration"):
        pic = out / f"{shot.stem}.{name}.png"
        pic.write_bytes(b"png")
        os.utime(pic, (newest - 10, newest - 10))       # older than the layers: stale
    assert batch.up_to_date(opts, render=True) == "no up-to-date walk_still_sphere.qa.png"
    for name in ("qa", "penetration"):
        os.utime(out / f"{shot.stem}.{name}.png", (newest + 1, newest + 1))
    assert batch.up_to_date(opts, render=True) is None
    # a layer from another run (its record differs): out of date
    other = tmp_path / "other"
    r = run_cli(capsys, ["apply", shot, "--out", other, "--quiet", "--cell-size", "0.3"])
    assert r.code == 0, r.err
    shutil.copyfile(other / f"{shot.stem}.anim.usda", out / f"{shot.stem}.anim.usda")
    assert batch.up_to_date(opts) == "the three layers are from different runs"


def test_a_bad_shot_fails_alone(tmp_path, capsys):
    good = make_shots(tmp_path / "shots")
    broken = tmp_path / "shots" / "broken.usda"
    broken.write_text("#usda 1.0\n(\n  this is not usda\n")
    missing = tmp_path / "shots" / "missing.usda"
    noskel = tmp_path / "shots" / "noskel.usda"
    noskel.write_text('#usda 1.0\ndef Sphere "Ball" { double radius = 1 }\n')
    out = tmp_path / "out"
    shots = [good[0], broken, missing, noskel, good[1]]
    r = run_cli(capsys, ["batch", *shots, "--out", out, "--report", tmp_path / "r.json",
                         "--jobs", "2", *OPTS])
    assert r.code == 1, r.err
    assert "Traceback" not in r.err
    errors = [ln for ln in r.err.splitlines() if ln.startswith("usdlattice: error:")]
    assert len(errors) == 3, r.err
    for bad in (broken, missing, noskel):                 # each its one line, naming it
        assert sum(ln.startswith(f"usdlattice: error: {bad}") for ln in errors) == 1, r.err
    rep = json.loads((tmp_path / "r.json").read_text())
    assert [e["status"] for e in rep["shots"]] == ["ok", "failed", "failed", "failed", "ok"]
    for e in rep["shots"][1:4]:
        assert e["error"] and e["report"] is None
        assert not any(Path(p).exists() for p in e["outputs"].values())
    for s in good:
        assert all(p.is_file() for p in layers(out, s.stem).values())
    assert rep["totals"]["failed"] == 3 and rep["totals"]["ok"] == 2
    assert "2 ok, 3 failed, 0 skipped" in r.out


def test_same_file_names_with_one_out_are_refused(tmp_path, capsys):
    a = make_shots(tmp_path / "a", ["walk_still_sphere"])[0]
    b = make_shots(tmp_path / "b", ["walk_still_sphere"])[0]
    out = tmp_path / "out"
    r = run_cli(capsys, ["batch", a, b, "--out", out, *OPTS])
    assert r.code == 1 and len(r.err.splitlines()) == 1, r.err
    assert r.err.startswith("usdlattice: error:") and str(a) in r.err and str(b) in r.err
    assert not out.exists()                                # refused before anything ran
    # the same file twice is one shot; without --out each is written next to its shot
    r = run_cli(capsys, ["batch", a, b, a, "--quiet", *OPTS])
    assert r.code == 0, r.err
    assert "2 shot(s): 2 ok" in r.out
    for s in (a, b):
        assert all(p.is_file() for p in layers(s.parent, s.stem).values())


def test_globs_and_lists(tmp_path, capsys, monkeypatch):
    shots = make_shots(tmp_path / "seq" / "sh010", ["walk_still_sphere"]) + \
        make_shots(tmp_path / "seq" / "sh020", ["punch_moving_sphere"])
    monkeypatch.chdir(tmp_path)
    # written next to the shots; the same glob then matches the outputs too, which are
    # left out, so the rerun skips both shots instead of failing on our own layers
    for _ in range(2):
        r = run_cli(capsys, ["batch", "seq/**/*.usda", "--report", tmp_path / "r.json", *OPTS])
        assert r.code == 0, r.err
    rep = json.loads((tmp_path / "r.json").read_text())
    assert [e["shot"] for e in rep["shots"]] == ["seq/sh010/walk_still_sphere.usda",
                                                 "seq/sh020/punch_moving_sphere.usda"]
    assert [e["status"] for e in rep["shots"]] == ["skipped", "skipped"]
    # @list: paths relative to the list's folder, comments and blank lines ignored (and a
    # byte-order mark, as a Windows editor saves it: it made the first line a shot of its own)
    lst = tmp_path / "seq" / "shots.txt"
    lst.write_text("\ufeff# the sequence\nsh020/punch_moving_sphere.usda\n\nsh010/*.usda  # glob\n",
                   encoding="utf-8")
    r = run_cli(capsys, ["batch", "@seq/shots.txt", "--report", tmp_path / "r.json", *OPTS])
    assert r.code == 0, r.err
    rep = json.loads((tmp_path / "r.json").read_text())
    assert [e["path"] for e in rep["shots"]] == [str(shots[1]), str(shots[0])]
    # nothing matches / no list: one error line, nothing runs
    for arg, text in (("seq/*.usdc", "no shot matches 'seq/*.usdc'"),
                      ("@nolist.txt", "@nolist.txt: cannot read the list of shots")):
        r = run_cli(capsys, ["batch", arg, *OPTS])
        assert r.code == 1 and r.err.count("\n") == 1 and text in r.err, r.err


@linux_only
def test_killed_local_worker_costs_a_retry(reference, tmp_path):
    base, shots, ref = reference
    out = base / "batch_killed"
    hook = tmp_path / "hook"
    hook.mkdir()
    rep_path = tmp_path / "r.json"
    stem = shots[0].stem
    p = subprocess.Popen(batch_cmd(*shots, "--out", out, "--jobs", "2", "--report", rep_path,
                                   *OPTS),
                         env=hook_env(hook, f"{stem}=600"), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        pid = wait_for(lambda: started(hook, stem), what="the first shot to start", proc=p)[0]
        os.kill(pid, signal.SIGKILL)                     # the worker, mid-shot
        _, err = p.communicate(timeout=TIMEOUT)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err
    assert "stopped (exit status -9); running it again" in err
    pids = started(hook, stem)
    assert len(pids) == 2 and pids[0] != pids[1]         # started again on a new worker
    for s in shots:
        assert_same_as_apply(out, ref, s.stem)
    rep = json.loads(rep_path.read_text())
    assert [e["status"] for e in rep["shots"]] == ["ok", "ok"]
    assert [e["lost_workers"] for e in rep["shots"]] == [1, 0]
    assert rep["shots"][0]["worker"].endswith(f"pid {pids[1]}")
    assert temp_leftovers(out) == []


@linux_only
def test_ctrl_c_stops_cleanly_and_keeps_finished_shots(reference, tmp_path):
    base, shots, ref = reference
    src = make_shots(tmp_path / "shots", ["walk_still_sphere", "punch_moving_sphere",
                                          "third=walk_still_sphere"])
    out = tmp_path / "out"
    hook = tmp_path / "hook"
    hook.mkdir()
    rep_path = tmp_path / "r.json"
    # one worker: the shots run in order; the second sleeps until interrupted. Ctrl-C on
    # a terminal signals the whole process group: the batch and its worker
    p = subprocess.Popen(batch_cmd(*src, "--out", out, "--jobs", "1", "--report", rep_path,
                                   *OPTS),
                         env=hook_env(hook, "punch_moving_sphere=600"), stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True,
                         preexec_fn=_sigint_default)
    try:
        worker = wait_for(lambda: started(hook, "punch_moving_sphere"), proc=p,
                          what="the second shot to start")[0]
        t0 = time.monotonic()
        os.killpg(p.pid, signal.SIGINT)
        _, err = p.communicate(timeout=60)
        stop_s = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 130, err
    errors = [ln for ln in err.splitlines() if ln.startswith("usdlattice: error:")]
    assert errors == ["usdlattice: error: interrupted; 1 of 3 shots finished and kept; the "
                      "other 2 each wrote its three layers whole or left its earlier ones as "
                      "they were (a rerun skips those up to date)"], err
    assert stop_s < 30 and not alive(worker)
    rep = json.loads(rep_path.read_text())
    assert [e["status"] for e in rep["shots"]] == ["ok", "interrupted", "interrupted"]
    # the finished shot is whole (apply's layers); nothing of the others, no temporaries
    assert_same_as_apply(out, ref, "walk_still_sphere")
    assert sorted(p.name for p in out.iterdir()) == sorted(
        f"walk_still_sphere.{k}.usda" for k in KINDS)
    assert temp_leftovers(out) == []
    assert started(hook, "third") == []


def test_a_bar_over_shots_on_a_terminal(tmp_path, capsys, monkeypatch):
    shots = make_shots(tmp_path / "shots") + [tmp_path / "shots" / "missing.usda"]
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True, raising=False)
    monkeypatch.setenv("COLUMNS", "120")
    r = run_cli(capsys, ["batch", *shots, "--out", tmp_path / "out", *OPTS])
    assert r.code == 1
    assert "\r" in r.err and "shots: 100%|" in r.err and "3/3" in r.err, r.err
    assert re.search(r"done=2, failed=1, skipped=0", r.err), r.err
    assert "usdlattice: ok " not in r.err                 # the bar replaces the lines
    errors = [ln for ln in r.err.replace("\r", "\n").splitlines()
              if ln.startswith("usdlattice: error:")]
    assert len(errors) == 1 and str(shots[2]) in errors[0], r.err


def test_without_dask_the_scheduler_option_says_what_to_install(tmp_path, capsys, monkeypatch):
    shots = make_shots(tmp_path / "shots", ["walk_still_sphere"])
    monkeypatch.setitem(sys.modules, "distributed", None)   # as if not installed
    r = run_cli(capsys, ["batch", *shots, "--scheduler", "tcp://127.0.0.1:9", *OPTS])
    assert r.code == 1 and r.err.count("\n") == 1, r.err
    assert "pip install 'usdlattice[distributed]'" in r.err


# --------------------------------------------------------------------------- a Dask cluster
def _dask_bin() -> str:
    exe = Path(sys.executable).with_name("dask")
    return str(exe) if exe.is_file() else ""


class Cluster:
    """A Dask scheduler and ``n`` workers (one thread each, no nanny) on 127.0.0.1."""

    def __init__(self, folder: Path, n: int = 2, env=None):
        folder.mkdir(parents=True, exist_ok=True)
        self.folder, self.env = folder, dict(env or os.environ)
        self.procs, self.workers = [], {}
        sched_file = folder / "scheduler.json"
        self._start([_dask_bin(), "scheduler", "--host", "127.0.0.1", "--port", "0",
                     "--no-dashboard", "--scheduler-file", str(sched_file)], "scheduler")
        info = wait_for(lambda: _read_json(sched_file), timeout=60, what="the scheduler",
                        proc=self.procs[0])
        self.address = info["address"]
        for k in range(n):
            self.add_worker(f"w{k}")

    def _start(self, cmd, name):
        log = open(self.folder / f"{name}.log", "w")
        p = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL)
        log.close()
        self.procs.append(p)
        return p

    def add_worker(self, name):
        """Start a worker; ready once its log says it registered (no client in this
        process: the test process stays free of Dask's threads)."""
        p = self._start([_dask_bin(), "worker", self.address, "--host", "127.0.0.1",
                         "--nthreads", "1", "--no-nanny", "--no-dashboard", "--name", name,
                         "--death-timeout", "60"], name)
        log = self.folder / f"{name}.log"

        def registered():
            text = log.read_text()
            at = re.search(r"Start worker at:\s+(tcp://\S+)", text)
            return at.group(1) if at and "Registered to:" in text else None
        addr = wait_for(registered, timeout=60, what=f"worker {name}", proc=p)
        self.workers[addr] = p
        return addr

    def close(self):
        """Workers first (they close faster while their scheduler is up), then the
        scheduler; each gets 5 s to stop after SIGTERM (a worker still running a task
        waits for it), then SIGKILL."""
        for group in (self.procs[1:], self.procs[:1]):
            for p in group:
                if p.poll() is None:
                    p.terminate()
            for p in group:
                try:
                    p.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


@pytest.fixture
def cluster(tmp_path):
    if not _dask_bin():
        pytest.skip("the `dask` command is not installed next to this Python")
    hook = tmp_path / "hook"
    hook.mkdir()
    c = Cluster(tmp_path / "cluster", 2, hook_env(hook, "slow=600"))
    c.hook = hook
    try:
        yield c
    finally:
        c.close()


@needs_dask
@requires_shared()
def test_dask_cluster_runs_shots_as_apply_isolates_a_bad_one_and_skips_a_rerun(
        reference, cluster, tmp_path, capsys):
    base, shots, ref = reference
    shared = SHOTS / "cmu_walk_still_sphere.usda"    # read in place, written to --out
    apply_reference(capsys, [shared], ref)
    bad = tmp_path / "bad.usda"
    bad.write_text("#usda 1.0\n(\n  oops\n")
    out = base / "batch_dask"
    rep_path = tmp_path / "r.json"
    cmd = batch_cmd(*shots, shared, bad, "--out", out, "--scheduler", cluster.address,
                    "--report", rep_path, *OPTS)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 1, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("usdlattice: error:")]
    assert len(errors) == 1 and str(bad) in errors[0], r.stderr
    for s in [*shots, shared]:
        assert_same_as_apply(out, ref, s.stem)
    rep = json.loads(rep_path.read_text())
    assert rep["scheduler"] == cluster.address
    assert [e["status"] for e in rep["shots"]] == ["ok", "ok", "ok", "failed"]
    assert {e["worker"] for e in rep["shots"]} <= set(cluster.workers)
    assert all(e["wall_s"] > 0 for e in rep["shots"])
    # the rerun: the three good shots skipped, nothing rewritten; the bad one fails again
    files = [p for s in [*shots, shared] for p in layers(out, s.stem).values()]
    before = stat_of(files)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT)
    assert r.returncode == 1, r.stderr
    again = json.loads(rep_path.read_text())
    assert [e["status"] for e in again["shots"]] == ["skipped", "skipped", "skipped", "failed"]
    assert stat_of(files) == before


@needs_dask
@linux_only
def test_dask_worker_killed_mid_shot_is_survived(cluster, tmp_path, capsys):
    shots = make_shots(tmp_path / "shots", ["slow=walk_still_sphere", "punch_moving_sphere"])
    ref = tmp_path / "ref"
    apply_reference(capsys, shots, ref)
    out = tmp_path / "out"
    rep_path = tmp_path / "r.json"
    p = subprocess.Popen(batch_cmd(*shots, "--out", out, "--scheduler", cluster.address,
                                   "--report", rep_path, *OPTS),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pid = wait_for(lambda: started(cluster.hook, "slow"), proc=p,
                       what="the slow shot to start on a worker")[0]
        victim = [a for a, w in cluster.workers.items() if w.pid == pid]
        assert victim, "the slow shot runs in one of the two workers"
        os.kill(pid, signal.SIGKILL)                      # the worker, mid-shot
        _, err = p.communicate(timeout=TIMEOUT)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err
    pids = started(cluster.hook, "slow")
    assert len(pids) == 2 and pids[1] != pid              # run again on the other worker
    rep = json.loads(rep_path.read_text())
    assert [e["status"] for e in rep["shots"]] == ["ok", "ok"]
    survivor = next(a for a in cluster.workers if a != victim[0])
    assert rep["shots"][0]["worker"] == survivor
    for s in shots:
        assert_same_as_apply(out, ref, s.stem)
    assert temp_leftovers(out) == []


@needs_dask
@linux_only
def test_dask_ctrl_c_cancels_and_keeps_finished_shots(cluster, tmp_path, capsys):
    shots = make_shots(tmp_path / "shots", ["walk_still_sphere", "slow=punch_moving_sphere"])
    ref = tmp_path / "ref"
    apply_reference(capsys, shots[:1], ref)
    out = tmp_path / "out"
    rep_path = tmp_path / "r.json"
    err_file = tmp_path / "stderr.txt"
    with open(err_file, "w") as fh:
        p = subprocess.Popen(batch_cmd(*shots, "--out", out, "--scheduler", cluster.address,
                                       "--report", rep_path, *OPTS),
                             stdout=subprocess.DEVNULL, stderr=fh, text=True,
                             preexec_fn=_sigint_default)
    try:
        wait_for(lambda: started(cluster.hook, "slow"), proc=p, what="the slow shot to start")
        # the quick shot's result is in (not only its layers on disk)
        wait_for(lambda: "usdlattice: ok " in err_file.read_text(), proc=p,
                 what="the quick shot's result")
        p.send_signal(signal.SIGINT)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    err = err_file.read_text()
    assert p.returncode == 130, err
    errors = [ln for ln in err.splitlines() if ln.startswith("usdlattice: error:")]
    assert len(errors) == 1 and "interrupted; 1 of 2 shots finished and kept" in errors[0], err
    rep = json.loads(rep_path.read_text())
    assert [e["status"] for e in rep["shots"]] == ["ok", "interrupted"]
    assert_same_as_apply(out, ref, "walk_still_sphere")
    assert not any(out.glob("slow.*")) and temp_leftovers(out) == []


def test_only_farm_imports_dask():
    """Dask is an optional extra: no module but usdlattice/batch/farm.py imports it (read from
    the sources, as tests/test_layout.py reads them)."""
    from test_layout import PKG, _imports

    bad = [f"{p.relative_to(PKG.parent)}:{line} imports {imp}"
           for p in sorted(PKG.rglob("*.py")) if p.name != "farm.py"
           for imp, line in _imports(p) if imp.split(".")[0] in ("dask", "distributed")]
    assert not bad, "\n".join(bad)
    farm = [imp for imp, _ in _imports(PKG / "batch" / "farm.py")]
    assert "distributed" in farm                          # the check can see an import


def test_every_apply_option_is_a_batch_option_or_named_as_not_one():
    """A new apply option that changes the layers must reach the shots and the
    up-to-date check (apply.REQUEST_FIELDS); the rest are named here."""
    from usdlattice.apply import REQUEST_FIELDS
    from usdlattice.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command")
    apply_dests = {a.dest for a in sub.choices["apply"]._actions}
    batch_dests = {a.dest for a in sub.choices["batch"]._actions}
    layers_unchanged = {"help", "stage", "out", "jobs", "report", "render", "movie", "force",
                        "quiet", "debug"}
    assert apply_dests - layers_unchanged == set(REQUEST_FIELDS)
    assert set(REQUEST_FIELDS) | {"render", "quiet", "debug", "out", "jobs", "report",
                                  "force"} <= batch_dests
    assert "movie" not in batch_dests


@requires_shared()
def test_the_batch_line_gives_the_skin_where_meshes_are_bound(tmp_path, capsys):
    """CesiumMan's body is its skinned mesh: the batch's line gives the skin's depth, as
    apply's does (it gave the capsules', 7.9 -> 2.9 cm, where the skin was cleared)."""
    shot = SHOTS / "cesiumman_arm_sphere.usda"
    r = run_cli(capsys, ["batch", shot, "--out", tmp_path / "out", "--jobs", "1",
                         "--report", tmp_path / "r.json"])
    assert r.code == 0, r.err
    sk = json.loads((tmp_path / "r.json").read_text())["shots"][0]["report"]["skeletons"][0]
    assert sk["body"]["kind"] == "skin"
    skin = sk["metrics"]["skin_penetration_m"]
    assert skin["before"]["max"] != sk["penetration_m"]["before"]["max"]
    line = [ln for ln in r.err_lines if ln.startswith("usdlattice: ok ")]
    assert len(line) == 1, r.err
    assert (f"penetration max {skin['before']['max'] * 100:.1f} -> "
            f"{skin['after']['max'] * 100:.1f} cm") in line[0], line[0]


def test_a_malformed_scheduler_address_is_one_line(tmp_path):
    """``--scheduler 'not a url'`` or a port that is not a number: one line, exit 1, and
    no traceback after it (a Client half made on such an address printed one from its
    clean-up, 20 s later)."""
    pytest.importorskip("distributed")
    shots = make_shots(tmp_path / "shots", ["walk_still_sphere"])
    for address in ("not a url", "tcp://127.0.0.1:notaport"):
        r = subprocess.run([sys.executable, "-m", "usdlattice", "batch", *map(str, shots),
                            "--scheduler", address, *OPTS], capture_output=True, text=True,
                           timeout=TIMEOUT)
        assert r.returncode == 1, r.stderr
        assert r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
        assert f"--scheduler {address}: not a scheduler address" in r.stderr
