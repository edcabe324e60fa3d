"""``usdlattice batch``: many shots, each run as ``apply`` runs it.

A batch is planned in the calling process (:func:`plan_shots`: globs and
``@list.txt`` expanded, output clashes refused before anything runs), shots whose
outputs are up to date are skipped there (:func:`up_to_date`, from the provenance
``apply`` records in every layer it writes), and the rest run, one
:func:`run_shot` each, in local worker processes (:class:`LocalPool`) or on a Dask
cluster (:mod:`usdlattice.batch.farm`, the only module that imports Dask).

:func:`run_shot` calls :func:`usdlattice.apply.run` with the shot's
:class:`usdlattice.apply.Options`, so its three layers are the ones ``apply``
writes, committed the same way (atomically). A shot's own problem (bad input) is
its result, never an exception: the other shots go on. A worker process that dies
while running a shot costs a retry of that shot on a new worker.

No printing here: :mod:`usdlattice.cli_batch` turns the events and the report into
lines on the terminal.
"""
from __future__ import annotations

import contextlib
import glob
import json
import multiprocessing
import multiprocessing.connection
import os
import signal
import socket
import sys
import time
import traceback
import warnings
from collections import deque
from dataclasses import dataclass

from usdlattice import __version__
from usdlattice import apply as _apply
from usdlattice.errors import OutputError, UsdLatticeError

#: Times a shot is started again after the worker process running it stopped (local
#: workers; on Dask the scheduler's ``distributed.scheduler.allowed-failures`` decides).
LOST_WORKER_RETRIES = 2

#: Test hooks, read in the worker: a folder where every shot start leaves a file
#: ``STEM.PID.started``, and ``STEM=SECONDS[,STEM=SECONDS]``: sleep that long before
#: the first start of the shot ``STEM`` (so a test can kill its worker mid-run).
HOOK_DIR_ENV = "USDLATTICE_BATCH_HOOK_DIR"
HOOK_DELAY_ENV = "USDLATTICE_BATCH_HOOK_DELAY"

#: Statuses of a shot in the report.
STATUSES = ("ok", "failed", "skipped", "interrupted")


# --------------------------------------------------------------------------- planning
@dataclass
class Shot:
    """One shot of a batch: ``path`` absolute, ``name`` as listed (for messages)."""

    path: str
    name: str
    out_dir: str

    @property
    def outputs(self) -> dict:
        return output_paths(self.path, self.out_dir)


def output_paths(stage_path: str, out_dir: str) -> dict:
    """Where ``apply`` writes a stage's layers (the names of ``write.output_paths``)."""
    base = os.path.basename(stage_path)
    stem = base.rsplit(".", 1)[0] if "." in base else base
    return {"lattice": os.path.join(out_dir, f"{stem}.lattice.usda"),
            "anim": os.path.join(out_dir, f"{stem}.anim.usda"),
            "root": os.path.join(out_dir, f"{stem}.deformed.usda")}


def _is_glob(text: str) -> bool:
    return any(c in text for c in "*?[")


def _own_output(path: str) -> bool:
    """Whether ``path`` is a layer usdlattice wrote (its customLayerData says so)."""
    if not path.endswith((".lattice.usda", ".anim.usda", ".deformed.usda")):
        return False
    from usdlattice.usd.write import read_record

    return read_record(path) is not None


def expand_shots(specs, cwd: str | None = None) -> list:
    """``SHOT`` arguments → ``(name, absolute path)`` pairs, in order, each file once.

    A spec is a path, a glob (``*``, ``?``, ``[...]``, ``**``; matches sorted, layers
    usdlattice wrote left out, so a batch writing next to its shots can be rerun with
    the same glob) or ``@FILE``: one path or glob per line, relative to FILE's folder,
    ``#`` comments and blank lines ignored. A glob that matches nothing and an
    unreadable list are errors; a named file that does not exist is a shot that will
    fail on its own.
    """
    cwd = cwd or os.getcwd()
    out, seen = [], set()

    def one(spec, base, where):
        spec = os.path.expanduser(spec)
        if _is_glob(spec):
            found = sorted(glob.glob(spec, root_dir=base, recursive=True))
            found = [p for p in found if os.path.isfile(os.path.join(base, p))
                     and not _own_output(os.path.join(base, p))]
            if not found:
                raise UsdLatticeError(f"{where}no shot matches {spec!r}")
        else:
            found = [spec]
        for p in found:  # relative to base, or absolute
            path = os.path.abspath(os.path.join(base, p))
            key = os.path.realpath(path)
            if key in seen:
                continue
            seen.add(key)
            if base != cwd and not os.path.isabs(p):  # a list's entry: as seen from here
                rel = os.path.relpath(path, cwd)
                p = rel if not rel.startswith("..") else path
            out.append((p, path))

    for spec in specs:
        spec = str(spec)
        if spec.startswith("@"):
            lst = os.path.abspath(os.path.join(cwd, spec[1:]))
            try:
                with open(lst, encoding="utf-8-sig") as fh:
                    lines = fh.read().splitlines()
            except (OSError, UnicodeDecodeError) as exc:
                raise UsdLatticeError(f"{spec}: cannot read the list of shots "
                                      f"({getattr(exc, 'strerror', None) or exc})") from None
            base = os.path.dirname(lst)
            for k, line in enumerate(lines, 1):
                line = line.split("#", 1)[0].strip()
                if line:
                    one(line, base, f"{spec[1:]} line {k}: ")
        else:
            one(spec, cwd, "")
    return out


def plan_shots(specs, out: str | None = None, cwd: str | None = None) -> list:
    """The shots of a batch, refused before anything runs when two would write the same
    output file (two shots named alike with one ``--out``) or one would overwrite
    another's source.
    """
    shots = []
    for name, path in expand_shots(specs, cwd):
        out_dir = os.path.abspath(out) if out else os.path.dirname(path)
        shots.append(Shot(path=path, name=name, out_dir=out_dir))
    writers = {}
    sources = {os.path.realpath(s.path): s for s in shots}
    for s in shots:
        for p in s.outputs.values():
            key = os.path.realpath(p)
            if key in writers:
                raise OutputError(
                    f"{writers[key].name} and {s.name} would both write {p}; shots with the "
                    "same file name need separate --out folders (run them as two batches, or "
                    "without --out to write next to each shot)")
            if key in sources:
                raise OutputError(f"{s.name} would overwrite {sources[key].name}, another shot "
                                  "of this batch; leave it out or choose another --out")
            writers[key] = s
    return shots


# --------------------------------------------------------------------------- up to date
def up_to_date(opts, render: bool = False, cache: dict | None = None) -> str | None:
    """Why the outputs of ``opts`` (an :class:`usdlattice.apply.Options`) must be made
    again, or None when they are up to date.

    Up to date means: the three layers exist, carry one and the same usdlattice record,
    written by this version, for the same options (``apply.request_record``), and every
    source layer they record still has the recorded content (``apply.layer_hashes``),
    the shot's own file among them. With ``render`` the QA pictures must exist too and
    be newer than the layers. The layers are parsed (one cut short since it was written
    is out of date) and the source files' bytes hashed; ``cache`` (path → (size, mtime,
    hash)) saves hashing a file twice.
    """
    from usdlattice.usd.write import layer_parses, read_record

    stage = os.path.abspath(opts.stage)
    out_dir = os.path.abspath(opts.out) if opts.out else os.path.dirname(stage)
    paths = output_paths(stage, out_dir)
    record = None
    for kind, p in paths.items():
        if not os.path.isfile(p):
            return f"no {os.path.basename(p)}"
        mine = read_record(p)
        if not mine:
            return f"{os.path.basename(p)} has no usdlattice record (or cannot be read)"
        if record is not None and mine != record:
            return "the three layers are from different runs"
        record = mine
    if record.get("version") != __version__:
        return f"written by usdlattice {record.get('version')}"
    try:
        request = json.loads(record.get("request") or "null")
        layers = json.loads(record.get("layers") or "null")
    except ValueError:
        return "unreadable record"
    if request != _apply.request_record(opts):
        return "other settings"
    if not isinstance(layers, dict) or not layers:
        return "no record of the source layers"
    own = False
    for rel, recorded in layers.items():
        p = rel if os.path.isabs(rel) else os.path.normpath(os.path.join(out_dir, rel))
        if os.path.realpath(p) == os.path.realpath(stage):
            own = True
        if recorded is None or _cached_hash(p, cache) != recorded:
            return f"{rel} changed"
    if not own:
        return "the outputs are of another stage"
    for p in paths.values():    # the whole layer, not only its record (an output cut short)
        if not layer_parses(p):
            return f"{os.path.basename(p)} cannot be read whole (damaged since it was written)"
    if render:
        stem = os.path.basename(paths["root"])[: -len(".deformed.usda")]
        newest = max(os.path.getmtime(p) for p in paths.values())
        for pic in (f"{stem}.qa.png", f"{stem}.penetration.png"):
            pp = os.path.join(out_dir, pic)
            if not os.path.isfile(pp) or os.path.getmtime(pp) < newest:
                return f"no up-to-date {pic}"
    return None


def _cached_hash(path, cache):
    if cache is None:
        return _apply.file_hash(path)
    try:
        st = os.stat(path)
    except OSError:
        return None
    key = (st.st_size, st.st_mtime_ns, st.st_ino)
    hit = cache.get(path)
    if hit and hit[0] == key:
        return hit[1]
    h = _apply.file_hash(path)
    cache[path] = (key, h)
    return h


# --------------------------------------------------------------------------- one shot
def describe_error(exc: BaseException) -> str:
    """The text of the ``usdlattice: error:`` line ``apply`` would print for ``exc``
    (the cases of :func:`usdlattice.cli.main`)."""
    if isinstance(exc, UsdLatticeError):
        return str(exc)
    if isinstance(exc, MemoryError):
        return "out of memory; use a larger --cell-size or a lower --max-vertices"
    if isinstance(exc, OSError):
        where = f"{exc.filename}: " if getattr(exc, "filename", None) else ""
        return f"{where}{exc.strerror or exc}"
    if type(exc).__name__ == "ErrorException" and type(exc).__module__.startswith("pxr"):
        return f"USD error ({_squash(str(exc))}); check the stage, or rerun with --debug"
    return f"internal error ({type(exc).__name__}: {exc}); rerun with --debug and report it"


def _squash(text: str, n: int = 300) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= n else text[: n - 3] + "..."


def _hook(job):
    """The test hooks (:data:`HOOK_DIR_ENV`, :data:`HOOK_DELAY_ENV`); nothing when unset."""
    folder = os.environ.get(HOOK_DIR_ENV)
    delay = os.environ.get(HOOK_DELAY_ENV)
    if not folder:
        return
    stem = os.path.basename(job["options"]["stage"]).rsplit(".", 1)[0]
    first = not any(f.startswith(stem + ".") for f in os.listdir(folder))
    with open(os.path.join(folder, f"{stem}.{os.getpid()}.started"), "a"):
        pass
    for item in (delay or "").split(","):
        name, _, seconds = item.partition("=")
        if first and name == stem and seconds:
            time.sleep(float(seconds))


@contextlib.contextmanager
def _quiet(diags: list):
    """As ``apply`` runs under the command line: USD's messages on fd 2 kept in
    ``diags``, Python warnings silenced."""
    from usdlattice.usd.read import captured_diagnostics

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with captured_diagnostics(diags):
            yield


def _on_sigterm(signum, frame):
    exc = KeyboardInterrupt("interrupted by SIGTERM")
    exc.signum = int(signum)
    raise exc


def local_worker_name() -> str:
    return f"{socket.gethostname()} pid {os.getpid()}"


def run_shot(job: dict, worker: str | None = None) -> dict:
    """Run one shot as ``apply`` would; its result for the batch report.

    ``job``: ``{"index", "shot", "options"}`` (``options``: the fields of
    :class:`usdlattice.apply.Options`), optionally ``"debug"`` (keep the traceback).
    A problem with the shot is the result's ``error``; only an interruption raises.
    """
    t0 = time.perf_counter()
    said, summaries, diags = [], [], []

    def warn(msg):
        if msg not in said:
            said.append(msg)
    result = {"index": job["index"], "shot": job["shot"], "status": "ok", "error": None,
              "warnings": said, "report": None, "worker": worker or local_worker_name()}
    try:
        _hook(job)
        opts = _apply.Options(**job["options"])
        with _quiet(diags):  # USD's own messages kept, as apply keeps them
            result["report"] = _apply.run(opts, warn=warn, info_cb=summaries.append)
    except KeyboardInterrupt:
        raise
    except Exception as exc:  # noqa: BLE001 - any problem of one shot is its result
        result.update(status="failed", error=describe_error(exc), report=None)
        if job.get("debug"):
            result["traceback"] = traceback.format_exc()
    if diags:
        warn(f"USD reported {len(diags)} diagnostic line(s), the first: {_squash(diags[0])}")
    result["summaries"] = summaries
    result["wall_s"] = round(time.perf_counter() - t0, 4)
    return result


# --------------------------------------------------------------------------- local workers
def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


class _Worker:
    def __init__(self, ctx, parent_pid):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, parent_pid), daemon=False,
                                name="usdlattice-batch")
        self.proc.start()
        child.close()
        self.job = None


def _serve(conn, parent_pid):
    """Worker loop: a job in, its result out; ``None`` or a gone parent stops it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C: the batch decides
    signal.signal(signal.SIGTERM, _on_sigterm)     # the batch stops us: a clean interruption
    name = local_worker_name()
    while True:
        try:
            while not conn.poll(1.0):
                if os.getppid() != parent_pid:
                    return
            job = conn.recv()
        except (EOFError, OSError):
            return
        if job is None:
            return
        try:
            result = run_shot(job, worker=name)
        except KeyboardInterrupt:
            return
        try:
            conn.send(result)
        except (OSError, ValueError):
            return


class LocalPool:
    """Run jobs in ``jobs`` worker processes on this machine (0: one per core).

    A worker that stops while running a job (killed, out of memory) is replaced and the
    job started again on a free worker, up to :data:`LOST_WORKER_RETRIES` times; other
    workers are not disturbed. Leaving :meth:`run` by an exception (Ctrl-C) stops the
    busy workers with SIGTERM, which ``apply`` treats as an interruption (no partial
    output), and waits for them.
    """

    def __init__(self, jobs: int = 0, retries: int = LOST_WORKER_RETRIES):
        self.jobs = available_cores() if jobs <= 0 else int(jobs)
        self.retries = int(retries)
        self.lost = 0

    def run(self, jobs, on_result, on_lost=None) -> None:
        jobs = list(jobs)
        if not jobs:
            return
        method = "fork" if sys.platform.startswith("linux") and \
            "fork" in multiprocessing.get_all_start_methods() else "spawn"
        ctx = multiprocessing.get_context(method)
        pending = deque(jobs)
        tries = {}
        everyone, idle, busy = [], [], []
        try:
            for _ in range(min(self.jobs, len(jobs))):
                w = _Worker(ctx, os.getpid())
                everyone.append(w)
                idle.append(w)
            while pending or busy:
                while idle and pending:
                    w = idle.pop(0)
                    w.job = pending.popleft()
                    busy.append(w)
                    try:
                        w.conn.send(w.job)
                    except (OSError, ValueError):
                        pass  # found dead below
                ready = multiprocessing.connection.wait(
                    [w.conn for w in busy] + [w.proc.sentinel for w in busy])
                for w in list(busy):
                    if w.conn not in ready and w.proc.sentinel not in ready:
                        continue
                    result = None
                    try:
                        if w.conn.poll():
                            result = w.conn.recv()
                    except (EOFError, OSError):
                        result = None
                    if result is not None:
                        busy.remove(w)
                        job, w.job = w.job, None
                        idle.append(w)
                        on_result(result)
                        continue
                    if w.proc.is_alive() and w.proc.sentinel not in ready:
                        continue  # woken without a message: keep waiting
                    # the worker stopped while running its job
                    busy.remove(w)
                    w.proc.join(timeout=5.0)
                    code = w.proc.exitcode
                    w.conn.close()
                    job, w.job = w.job, None
                    self.lost += 1
                    k = job["index"]
                    tries[k] = tries.get(k, 0) + 1
                    why = f"the worker process running it stopped (exit status {code})"
                    if tries[k] > self.retries:
                        on_result(_lost_result(job, f"{why}, {tries[k]} times",
                                               local_worker_name(), tries[k]))
                    else:
                        if on_lost is not None:
                            on_lost(job, why)
                        pending.appendleft(job)
                    if pending:
                        nw = _Worker(ctx, os.getpid())
                        everyone.append(nw)
                        idle.append(nw)
        finally:
            _stop(everyone, interrupted=sys.exc_info()[0] is not None)


def _lost_result(job, why, worker, tries=None):
    return {"index": job["index"], "shot": job["shot"], "status": "failed", "error": why,
            "warnings": [], "report": None, "worker": worker, "wall_s": None,
            "summaries": [], "lost_workers": tries}


def _stop(workers, interrupted: bool):
    """Stop worker processes: politely when all went well, at once on an interruption."""
    for w in workers:
        if not w.proc.is_alive():
            continue
        if interrupted and w.job is not None:
            w.proc.terminate()  # SIGTERM: apply stops and leaves no partial output
        else:
            try:
                w.conn.send(None)
            except (OSError, ValueError):
                w.proc.terminate()
    deadline = time.monotonic() + 30.0
    for w in workers:
        w.proc.join(timeout=max(0.1, deadline - time.monotonic()))
        if w.proc.is_alive():
            w.proc.kill()
            w.proc.join()
        try:
            w.conn.close()
        except OSError:
            pass


# --------------------------------------------------------------------------- the batch
def _entry(shot: Shot, status: str, **kw) -> dict:
    e = {"shot": shot.name, "path": shot.path, "status": status, "error": None,
         "warnings": [], "outputs": shot.outputs, "report": None, "worker": None,
         "wall_s": None, "lost_workers": None}
    e.update(kw)
    return e


def run_batch(shots, options: dict, *, scheduler: str | None = None, jobs: int = 0,
              force: bool = False, render: bool = False, report: str | None = None,
              debug: bool = False, on_event=None) -> dict:
    """Run ``shots`` (from :func:`plan_shots`); returns the batch report.

    Parameters
    ----------
    options : dict
        Fields of :class:`usdlattice.apply.Options` shared by every shot (settings).
    scheduler : str, optional
        A Dask scheduler address (``tcp://HOST:PORT``); default: local workers.
    jobs : int
        Local worker processes (0: one per core).
    force : bool
        Recompute up-to-date shots (and pass ``--force`` to apply).
    report : str, optional
        Where to write the report (also on an interruption, with the shots finished).
    on_event : callable(kind, entry), optional
        ``"start"`` (entry: the totals so far, ``{"shots": n}``), ``"skipped"``,
        ``"done"`` (ok or failed), ``"lost"`` (a worker stopped; the shot runs again).
    """
    on_event = on_event or (lambda kind, entry: None)
    t_start = time.perf_counter()
    if report:
        _apply._check_report_path(report, [s.path for s in shots],
                                  [o for s in shots for o in s.outputs.values()])
    entries = [None] * len(shots)
    todo = []
    cache = {}
    n_local = available_cores() if jobs <= 0 else int(jobs)
    on_event("start", {"shots": len(shots)})
    for i, shot in enumerate(shots):
        fields = dict(options, stage=shot.path, out=shot.out_dir, force=force, render=render,
                      report=None, movie=None)
        t0 = time.perf_counter()
        stale = "--force" if force else up_to_date(_apply.Options(**fields), render, cache)
        if stale is None:
            entries[i] = _entry(shot, "skipped", reason="up to date",
                                wall_s=round(time.perf_counter() - t0, 4))
            on_event("skipped", entries[i])
        else:
            todo.append({"index": i, "shot": shot.name, "options": fields, "debug": debug,
                         "stale": stale})

    # a shot solves its time windows on its worker's share of the cores (the layers do
    # not depend on it); on Dask a worker is one core
    started = min(n_local, len(todo))   # the local workers that will run (LocalPool's)
    busy = started or 1
    for job in todo:
        job["options"]["jobs"] = 1 if scheduler else max(1, available_cores() // busy)
    lost = {}
    stale_of = {j["index"]: j["stale"] for j in todo}

    def collect(result):
        i = result["index"]
        if "lost_workers" in result:
            tries = result["lost_workers"]
        else:
            tries = None if scheduler else lost.get(i, 0)
        entries[i] = _entry(shots[i], result["status"], error=result["error"],
                            warnings=result["warnings"], report=result["report"],
                            worker=result["worker"], wall_s=result["wall_s"],
                            summaries=result.get("summaries", []), lost_workers=tries,
                            reason=stale_of[i])
        if "traceback" in result:
            entries[i]["traceback"] = result["traceback"]
        on_event("done", entries[i])

    def on_lost(job, why):
        lost[job["index"]] = lost.get(job["index"], 0) + 1
        on_event("lost", dict(_entry(shots[job["index"]], "running"), error=why))

    try:
        if todo and scheduler:
            from . import farm

            farm.run(scheduler, todo, collect, run_shot)
        elif todo:
            LocalPool(n_local).run(todo, collect, on_lost)
    except KeyboardInterrupt as exc:
        rep = _report(shots, entries, scheduler, started, options, force,
                      time.perf_counter() - t_start)
        if report:
            _apply._write_report(report, rep)
        t = rep["totals"]
        how = "interrupted by SIGTERM" if getattr(exc, "signum", None) == signal.SIGTERM \
            else "interrupted"
        exc.args = (f"{how}; {t['shots'] - t['interrupted']} of {t['shots']} shots finished "
                    f"and kept; the other {t['interrupted']} each wrote its three layers whole "
                    "or left its earlier ones as they were (a rerun skips those up to date)",)
        raise
    rep = _report(shots, entries, scheduler, started, options, force,
                  time.perf_counter() - t_start)
    if report:
        _apply._write_report(report, rep)
    return rep


def _report(shots, entries, scheduler, jobs, options, force, wall) -> dict:
    rows = [e if e is not None else _entry(s, "interrupted") for s, e in zip(shots, entries)]
    totals = {k: sum(1 for e in rows if e["status"] == k) for k in STATUSES}
    totals.update(shots=len(rows), wall_s=round(wall, 4),
                  shot_wall_s=round(sum(e["wall_s"] or 0.0 for e in rows
                                        if e["status"] in ("ok", "failed")), 4))
    where = {"scheduler": scheduler} if scheduler else {"local_workers": jobs}
    return {"usdlattice": __version__, "command": "batch", **where,
            "settings": {**{k: options.get(k) for k in _apply.REQUEST_FIELDS}, "force": force},
            "shots": rows, "totals": totals}


__all__ = ["Shot", "expand_shots", "plan_shots", "output_paths", "up_to_date", "run_shot",
           "describe_error", "LocalPool", "run_batch", "available_cores"]
