"""Time windows solved in worker processes (usdlattice.methods.workers).

The output must not depend on ``--jobs``; a worker's error reaches the caller as
the same exception; a worker that dies is reported, not waited for forever.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

from usdlattice.methods import workers
from usdlattice.cli import main

from helpers import SHOTS, requires_shared, run_cli, sha256

ROOT = Path(__file__).resolve().parents[1]

linux_only = pytest.mark.skipif(not workers._fork_ok(),
                                reason="worker processes are only forked on Linux")


class _Win:
    """A stand-in window: ``solve`` doubles the targets into ``U``."""

    def __init__(self, n, fail=None):
        self.V = np.zeros((n, 3))
        self.disp = {}
        self.fail = fail
        self.factorisations = self.solves = 0
        self.dirty = True

    def solve(self):
        if self.fail == "raise":
            raise np.linalg.LinAlgError("ARAP system is singular: test")
        if self.fail == "die":
            os._exit(3)
        idx = np.array(sorted(self.disp), dtype=np.int64)
        self.U = self.V.copy()
        self.U[idx] = 2.0 * np.array([self.disp[int(i)] for i in idx]).reshape(-1, 3)
        self.idx, self.pinned, self.tgt = idx, np.zeros(0, np.int64), self.U[idx]
        self.factorisations += 1
        self.solves += 1
        self.dirty = False


def _pool(wins, jobs, monkeypatch):
    monkeypatch.setattr(workers, "PARALLEL_MIN_VERTICES", 0)
    return workers.WindowPool(wins, jobs)


@linux_only
def test_pool_returns_each_window_state(monkeypatch):
    wins = [_Win(50 + 10 * k) for k in range(3)]
    for k, w in enumerate(wins):
        w.disp = {k: np.array([1.0, 2.0, 3.0]) * (k + 1)}
    with _pool(wins, 2, monkeypatch) as pool:
        assert pool.jobs == 2 and len(pool._procs) == 2
        pool.solve([0, 1, 2])
        # state stays in the workers: a second round counts on from the first
        pool.solve([1])
    for k, w in enumerate(wins):
        np.testing.assert_array_equal(w.U[k], 2.0 * np.array([1.0, 2.0, 3.0]) * (k + 1))
        assert not w.dirty
    assert [w.solves for w in wins] == [1, 2, 1]
    # the largest window has a worker to itself
    assert sorted(pool.owner.values()).count(pool.owner[2]) == 1


@linux_only
def test_worker_error_is_raised_in_the_caller(monkeypatch):
    wins = [_Win(40), _Win(40, fail="raise"), _Win(40)]
    for w in wins:
        w.disp = {0: np.ones(3)}
    with _pool(wins, 2, monkeypatch) as pool:
        procs = list(pool._procs)
        with pytest.raises(np.linalg.LinAlgError, match="singular: test"):
            pool.solve([0, 1, 2])
    assert len(procs) == 2 and not any(p.is_alive() for p in procs)


@linux_only
def test_dead_worker_is_reported(monkeypatch):
    wins = [_Win(40, fail="die"), _Win(40)]
    for w in wins:
        w.disp = {0: np.ones(3)}
    with _pool(wins, 2, monkeypatch) as pool:
        with pytest.raises(RuntimeError, match="exit status 3"):
            pool.solve([0, 1])


@linux_only
def test_no_processes_to_be_had_falls_back_to_this_process(monkeypatch):
    import multiprocessing.process as mp_process

    def refuse(self):
        raise OSError(11, "Resource temporarily unavailable")

    monkeypatch.setattr(mp_process.BaseProcess, "start", refuse)
    wins = [_Win(40), _Win(40)]
    for w in wins:
        w.disp = {2: np.ones(3)}
    with _pool(wins, 2, monkeypatch) as pool:
        assert pool.jobs == 1 and not pool._procs
        pool.solve([0, 1])
    assert [w.solves for w in wins] == [1, 1]


def test_small_problems_stay_in_process():
    wins = [_Win(10), _Win(10)]
    for w in wins:
        w.disp = {1: np.ones(3)}
    with workers.WindowPool(wins, 2) as pool:
        assert pool.jobs == 1 and not pool._procs
        pool.solve([0, 1])
    assert wins[0].U[1].tolist() == [2.0, 2.0, 2.0]


def _run(stage, out, jobs, extra=()):
    report = out / "r.json"
    rc = main(["apply", str(stage), "--out", str(out), "--report", str(report), "--quiet",
               "--jobs", str(jobs), *extra])
    assert rc == 0
    return json.loads(report.read_text())


@linux_only
def test_output_does_not_depend_on_jobs_sample(tmp_path, monkeypatch):
    """The twist sample has two contact windows: solved in two workers or in one
    process, every layer is byte-identical."""
    monkeypatch.setattr(workers, "PARALLEL_MIN_VERTICES", 0)
    stage = ROOT / "samples" / "twist_two_spheres.usda"
    r1 = _run(stage, tmp_path / "j1", 1)
    r2 = _run(stage, tmp_path / "j2", 2)
    sk1, sk2 = r1["skeletons"][0], r2["skeletons"][0]
    assert sk1["lattice"]["windows"] >= 2, "the sample should have several contact windows"
    assert sk1["arap"]["jobs"] == 1 and sk2["arap"]["jobs"] == 2
    assert sk1["arap"]["factorisations"] == sk2["arap"]["factorisations"]
    for name in sorted(os.listdir(tmp_path / "j1")):
        if name.endswith(".usda"):
            assert sha256(tmp_path / "j1" / name) == sha256(tmp_path / "j2" / name), name


@linux_only
@requires_shared()
def test_output_does_not_depend_on_jobs_kick(tmp_path):
    """The shared kick (three windows, 22.7k lattice vertices: forked by default)."""
    stage = SHOTS / "kick_two_spheres.usda"
    r1 = _run(stage, tmp_path / "j1", 1)
    r2 = _run(stage, tmp_path / "j2", 2)
    assert r2["skeletons"][0]["arap"]["jobs"] == 2
    assert r1["skeletons"][0]["penetration_m"] == r2["skeletons"][0]["penetration_m"]
    for name in ("kick_two_spheres.anim.usda", "kick_two_spheres.lattice.usda"):
        assert sha256(tmp_path / "j1" / name) == sha256(tmp_path / "j2" / name), name


def test_jobs_must_be_positive(capsys):
    res = run_cli(capsys, ["apply", ROOT / "samples" / "walk_still_sphere.usda", "--jobs", "0"])
    assert res.code == 2
    assert "error: argument --jobs: must be at least 1" in res.err


_DRIVER = """
import sys, time
import usdlattice.methods.default as ad
import usdlattice.methods.workers as workers
from usdlattice.cli import main

workers.PARALLEL_MIN_VERTICES = 0
def solve(self):  # runs in the forked workers
    print("READY", flush=True)
    time.sleep(60)
ad._Window.solve = solve
sys.exit(main(sys.argv[1:]))
"""


def _children(pid):
    """Pids of live processes whose parent is ``pid``."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    fields = fh.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(d))
    return out


@linux_only
def test_sigterm_while_workers_run(tmp_path):
    """SIGTERM during the parallel ARAP stage: a clean stop at once, no output,
    no worker left behind."""
    import signal
    import subprocess
    import time

    out = tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.Popen([sys.executable, "-c", _DRIVER, "apply",
                             str(ROOT / "samples" / "twist_two_spheres.usda"), "--out", str(out),
                             "--jobs", "2", "--quiet"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        line = proc.stdout.readline()  # both workers print: "READY" may come twice in a line
        assert line.startswith("READY"), (line, proc.stderr.read() if proc.poll() is not None
                                          else "")
        kids = _children(proc.pid)
        assert kids, "the workers should be running"
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert err.strip().splitlines() == [
        "usdlattice: error: interrupted by SIGTERM; no output was changed"], err
    assert took < 10.0, took  # the sleeping workers were stopped, not waited for
    for k in kids:
        try:
            with open(f"/proc/{k}/stat") as fh:
                state = fh.read().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        assert state == "Z", f"worker {k} still running"
    assert not out.exists() or not any(out.iterdir())
