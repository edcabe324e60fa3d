"""usdlattice benchmarks (``make bench``): one run, printed tables.

1. ARAP, ours vs libigl, on the paper's lattice sizes and 30x60x40
   (``benchmarks/bench_arap.py``; ``--quick`` skips libigl on the big lattice).
2. Pose refit time per frame (22 joints, the Bandai layout), vectorised over frames.
3. Whole ``usdlattice apply`` on each shared shot: wall time of the command in a
   fresh process (process start included) and the per-stage timings of ``--report``;
   also with ``--cell-size 0.05``.
4. ``usdlattice batch`` over the shared shots: one vs two local workers, the rerun
   (every shot up to date), and, when Dask's distributed is installed, a scheduler
   and two one-thread workers started on 127.0.0.1 (``--batch-only``: just this).
5. Cost with the work (``benchmarks/bench_cost.py``; ``--cost-only`` runs just these):
   long takes, 5000 far spheres, and the whole ``apply`` against a straightforward
   libigl single pass (``benchmarks/igl_reference.py``).

5. The skin as the body against capsules (``--skin-only``: just this): ``apply --body skin``
   and ``--body capsules`` on the shared CesiumMan shot and the bundled walk sample (the
   ratio in the same run), and a generated 1300-frame, 60-mesh stage (the sample's idle
   clip repeated, its body mesh at 24 x 10 points per part split into 60 bound meshes,
   a still sphere at the left arm): wall time and the report's skinning time.

Figures are measured on the machine that runs this; nothing is hard-coded.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHOTS = ROOT / ".." / "shared" / "data" / "shots"
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(1, str(Path(__file__).resolve().parents[1] / "scripts"))


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}"


def bench_pose(repeats: int = 21):
    """Median refit time per frame on a real 22-joint clip (or a synthetic one)."""
    from usdlattice.solve.body import joint_classes
    from usdlattice.solve.pose import RefitPlan

    W = None
    kick = SHOTS / "kick_two_spheres.usda"
    if kick.is_file():
        from usdlattice.usd import read

        st = read.open_stage(str(kick))
        info = read.stage_info(st, str(kick))
        (sk, an), = read.select_skeletons(st, str(kick))
        sd = read.read_skeleton(st, info, sk, an)
        W, parents = sd.motion.world, sd.motion.parents
    else:
        from samplegen import clip

        c = clip("walk")
        W, parents = c.world_transforms(), c.parents
    P = W[:, :, 3, :3]
    rng = np.random.default_rng(0)
    Q = P + rng.normal(scale=0.02, size=P.shape)
    chained, _ = joint_classes(P, parents)
    t0 = time.perf_counter()
    plan = RefitPlan(P, parents, chained)  # once per skeleton and source clip
    t_plan = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        plan.solve(W, Q)
        times.append(time.perf_counter() - t0)
    t = float(np.median(times))
    return {"frames": int(W.shape[0]), "joints": int(W.shape[1]), "total_s": t,
            "per_frame_us": 1e6 * t / W.shape[0], "plan_s": t_plan}


def bench_apply(shot: Path, out: Path, extra=(), runs: int = 3):
    """``usdlattice apply`` in ``runs`` fresh processes: median and slowest wall
    time, and the ``--report`` stage timings of the median run."""
    report = out / f"{shot.stem}.json"
    cmd = [sys.executable, "-m", "usdlattice", "apply", str(shot), "--out", str(out),
           "--report", str(report), "--quiet", "--force", *extra]
    done = []
    for _ in range(runs):
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if r.returncode != 0:
            return {"shot": shot.stem, "error": r.stderr.strip()}
        done.append((wall, json.loads(report.read_text())))
    done.sort(key=lambda d: d[0])
    wall, rep = done[len(done) // 2]
    sk = rep["skeletons"][0]
    return {"shot": shot.stem, "wall_s": wall, "wall_max_s": done[-1][0], "frames": sk["frames"],
            "vertices": sk["lattice"]["vertices"], "iterations": sk["iterations"],
            "stages": sk["timings_s"], "total_s": rep["timings_s"]["total"],
            "meshes": sk["body"].get("meshes", "-"), "skin_vertices": sk["body"].get("vertices", "-")}


def _batch_run(args, out: Path, report: Path):
    cmd = [sys.executable, "-m", "usdlattice", "batch", *map(str, args), "--out", str(out),
           "--report", str(report), "--quiet"]
    t0 = time.perf_counter()
    r = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if r.returncode != 0:
        return {"error": (r.stderr.strip() or r.stdout.strip())[-300:]}
    t = json.loads(report.read_text())["totals"]
    return {"wall_s": wall, "in_process_s": t["wall_s"], "shot_wall_s": t["shot_wall_s"],
            "ok": t["ok"], "skipped": t["skipped"], "shots": t["shots"]}


class _LocalCluster:
    """A Dask scheduler and two one-thread workers on 127.0.0.1 (subprocesses)."""

    def __init__(self, folder: Path, workers: int = 2):
        dask = Path(sys.executable).with_name("dask")
        self.procs = []
        sched = folder / "scheduler.json"
        log = open(folder / "cluster.log", "w")
        self.procs.append(subprocess.Popen(
            [str(dask), "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard",
             "--scheduler-file", str(sched)], stdout=log, stderr=subprocess.STDOUT))
        t_end = time.monotonic() + 60
        while not sched.is_file() and time.monotonic() < t_end:
            time.sleep(0.1)
        time.sleep(0.2)
        self.address = json.loads(sched.read_text())["address"]
        for k in range(workers):
            self.procs.append(subprocess.Popen(
                [str(dask), "worker", self.address, "--host", "127.0.0.1", "--nthreads", "1",
                 "--no-nanny", "--no-dashboard", "--name", f"bench{k}"],
                stdout=log, stderr=subprocess.STDOUT))
        from distributed import Client

        with Client(self.address, timeout=30) as c:
            c.wait_for_workers(workers, timeout=120)
            # the first task on a worker imports usdlattice: warm them up, unmeasured
            c.run(lambda: __import__("usdlattice.apply") and None)

    def close(self):
        for group in (self.procs[1:], self.procs[:1]):
            for p in group:
                p.terminate()
            for p in group:
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()


def bench_batch(shots, tmp: Path):
    """Rows of the batch table: (label, result)."""
    rows = []
    glob = str(SHOTS / "*.usda")
    for jobs in (1, 2):
        rows.append((f"local, --jobs {jobs}", _batch_run([glob, "--jobs", jobs],
                                                        tmp / f"j{jobs}", tmp / f"j{jobs}.json")))
    rows.append(("local, --jobs 2, rerun (up to date)",
                 _batch_run([glob, "--jobs", 2], tmp / "j2", tmp / "j2b.json")))
    try:
        import distributed  # noqa: F401
    except ImportError:
        rows.append(("Dask, 2 workers on 127.0.0.1", {"error": "distributed not installed"}))
        return rows
    (tmp / "dask").mkdir(parents=True)
    cluster = _LocalCluster(tmp / "dask")
    try:
        args = [glob, "--scheduler", cluster.address]
        rows.append(("Dask, 2 workers on 127.0.0.1", _batch_run(args, tmp / "d", tmp / "d.json")))
        rows.append(("Dask, 2 workers, rerun (up to date)",
                     _batch_run(args, tmp / "d", tmp / "db.json")))
    finally:
        cluster.close()
    return rows


def print_batch(shots, tmp: Path):
    print("## `usdlattice batch` over the shared shots (fresh process, process start "
          "included)\n")
    print(f"`usdlattice batch '../shared/data/shots/*.usda' --out DIR` ({len(shots)} shots, "
          "default settings), one run each; the rerun uses the folder of the row above.\n")
    print("| run | shots ok | skipped | wall (s) | in-process (s) | sum of shot walls (s) |")
    print("|---|---|---|---|---|---|")
    for label, r in bench_batch(shots, tmp):
        if "error" in r:
            print(f"| {label} | error: {r['error']} |")
            continue
        print(f"| {label} | {r['ok']} | {r['skipped']} | {r['wall_s']:.2f} | "
              f"{r['in_process_s']:.2f} | {r['shot_wall_s']:.2f} |")
    print()


def long_skinned_stage(dest: Path, frames: int = 1300, meshes: int = 60) -> Path:
    """The sample's idle clip repeated to ``frames``, its body mesh (24 points around, 10
    rings per part) split into ``meshes`` bound meshes, a still sphere 4 cm into the left
    forearm's skin."""
    from dataclasses import replace

    import samplegen as sg

    c = sg.clip("idle", 30.0)
    n = -(-frames // c.n_frames)
    rep = lambda a: np.concatenate([a] * n)[:frames]  # noqa: E731
    c = replace(c, translations=rep(c.translations), rotations=rep(c.rotations),
                scales=rep(c.scales), contacts={k: rep(v) for k, v in c.contacts.items()})
    P = c.world_positions()[0]
    arm = P[[t.split("/")[-1] for t in c.joints].index("LowerArm_L")]
    ball = sg.Sphere("Ball", 0.2, np.array([arm[0] + 0.05 + 0.2 - 0.04, arm[1], arm[2]]))
    sg.write_clip_stage(dest, c, obstacles=[ball],
                        skin={"bulk": 1.0, "around": 24, "rings": 10, "pieces": meshes})
    return dest


def print_skin(tmp: Path, runs: int):
    """The table of `apply` with the skin against capsules (fresh processes)."""
    shots = [SHOTS / "cesiumman_arm_sphere.usda", ROOT / "samples" / "walk_still_sphere.usda",
             long_skinned_stage(tmp / "long_60_meshes.usda")]
    print("## `apply` with the skin as the body against capsules (fresh process)\n")
    print(f"Wall time: median and slowest of {runs} runs; skinning (s): the report's "
          "`skin` (in the method) + `skin_metrics` (the report's mesh penetration).\n")
    print("| shot | frames | meshes | vertices | body | wall (s) | slowest (s) | skinning (s) "
          "| iterations | skin / capsules |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for shot in shots:
        if not shot.is_file():
            continue
        rows = {b: bench_apply(shot, tmp / f"body_{b}", ["--body", b], runs)
                for b in ("capsules", "skin")}
        if any("error" in r for r in rows.values()):
            print(f"| {shot.stem} | error: {[r.get('error') for r in rows.values()]} |")
            continue
        for b, r in rows.items():
            ratio = r["wall_s"] / rows["capsules"]["wall_s"]
            st = r["stages"]
            print(f"| {r['shot']} | {r['frames']} | {r['meshes']} | {r['skin_vertices']} | {b} "
                  f"| {r['wall_s']:.2f} | {r['wall_max_s']:.2f} "
                  f"| {st.get('skin', 0) + st.get('skin_metrics', 0):.2f} | {r['iterations']} "
                  f"| {ratio:.2f} |")
    print()


def bytecode() -> str:
    """Compile usdlattice's bytecode before timing, as ``pip install`` does: where the
    environment sets ``PYTHONDONTWRITEBYTECODE`` (this project's machines do), an editable
    install otherwise compiles every module from source in every fresh process (about
    0.1 s of each ``apply``'s wall here)."""
    import compileall
    import os

    ok = compileall.compile_dir(str(ROOT / "usdlattice"), quiet=1)
    env = "set" if os.environ.get("PYTHONDONTWRITEBYTECODE") else "not set"
    return (f"bytecode: usdlattice compiled before the runs ({'ok' if ok else 'FAILED'}; "
            f"PYTHONDONTWRITEBYTECODE {env})")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true", help="skip libigl on 30x60x40")
    p.add_argument("--skip-arap", action="store_true")
    p.add_argument("--runs", type=int, default=3, help="fresh-process runs per apply row")
    p.add_argument("--batch-only", action="store_true",
                   help="only the usdlattice batch table")
    p.add_argument("--cost-only", action="store_true",
                   help="only the cost tables (benchmarks/bench_cost.py: long takes, far "
                        "spheres, the libigl single-pass reference)")
    p.add_argument("--skip-cost", action="store_true", help="leave out the cost tables")
    p.add_argument("--skin-only", action="store_true",
                   help="only the table of the skin against capsules")
    a = p.parse_args(argv)
    print(f"machine: {machine()}\n")
    print(bytecode() + "\n")
    if a.skin_only:
        with tempfile.TemporaryDirectory() as tmp:
            print_skin(Path(tmp), a.runs)
        return 0
    if a.batch_only:
        shots = sorted(SHOTS.glob("*.usda"))
        if not shots:
            print("(../shared/data/shots absent: batch table skipped)")
            return 0
        with tempfile.TemporaryDirectory() as tmp:
            print_batch(shots, Path(tmp))
        return 0
    if a.cost_only:
        import bench_cost

        return bench_cost.main(["--quick"] if a.quick else ["--runs", str(a.runs)])
    if not a.skip_arap:
        try:
            import bench_arap
        except ImportError:
            print("(benchmarks/bench_arap.py missing: ARAP table skipped)\n")
        else:
            bench_arap.main(["--quick"] if a.quick else [])
            print()
    pose = bench_pose()
    print("## Pose refit\n")
    print("Median of RefitPlan.solve over all frames at once; the plan (joint levels and "
          "aims, once per skeleton) is made beforehand.\n")
    print("| frames | joints | plan (ms) | total (ms) | per frame (µs) "
          "| paper (i7-6700, per frame) |")
    print("|---|---|---|---|---|---|")
    print(f"| {pose['frames']} | {pose['joints']} | {1000 * pose['plan_s']:.2f} | "
          f"{1000 * pose['total_s']:.2f} | {pose['per_frame_us']:.1f} "
          "| 120 µs mean, 380 µs max |\n")
    shots = sorted(SHOTS.glob("*.usda"))
    if not shots:
        print("(../shared/data/shots absent: apply table skipped)")
        return 0
    print("## Whole `usdlattice apply` (fresh process, process start included)\n")
    print(f"Wall time: median and slowest of {a.runs} runs; stages (s) from the median "
          "run's `--report`.\n")
    print("| shot | cell (m) | frames | lattice vertices | iterations | wall (s) | slowest (s) "
          "| read | constraints | arap | pose | feet | in-process total (s) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for cell in ("0.1", "0.05"):
            for shot in shots:
                r = bench_apply(shot, Path(tmp) / cell, ["--cell-size", cell], a.runs)
                if "error" in r:
                    print(f"| {shot.stem} | {cell} | error: {r['error']} |")
                    continue
                s = r["stages"]
                print(f"| {r['shot']} | {cell} | {r['frames']} | {r['vertices']} | "
                      f"{r['iterations']} | {r['wall_s']:.2f} | {r['wall_max_s']:.2f} "
                      f"| {s.get('read', 0):.3f} | "
                      f"{s.get('constraints', 0):.3f} | {s.get('arap', 0):.3f} | "
                      f"{s.get('pose', 0):.3f} | {s.get('feet', 0):.3f} | {r['total_s']:.2f} |")
        print()
        print_skin(Path(tmp) / "skin", a.runs)
        print_batch(shots, Path(tmp) / "batch")
    if not a.skip_cost:
        import bench_cost

        print()
        bench_cost.main(["--quick"] if a.quick else ["--runs", str(a.runs)])
    return 0


if __name__ == "__main__":
    sys.exit(main())
