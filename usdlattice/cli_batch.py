"""The command line of ``usdlattice batch`` (the library side is :mod:`usdlattice.batch`).

Output: a bar over the shots on a terminal (done, failed, skipped), one line per shot
otherwise; every failed shot its one ``usdlattice: error:`` line naming it, warnings
as ``usdlattice: warning: SHOT: ...``; a summary line on stdout at the end. Exit
status 1 when any shot failed, 0 otherwise.
"""
from __future__ import annotations

import argparse
import sys

BATCH_HELP = """\
Run apply on many shots: each shot's three layers are the ones apply writes (same
options, same provenance, written atomically). SHOT is a stage, a quoted glob
('shots/**/*.usda'; layers usdlattice wrote are left out) or @FILE (one path or glob
per line, relative to FILE's folder). Shots run in worker processes on this machine
(--jobs) or, with --scheduler, on a Dask cluster. A shot whose outputs are up to date
(same source layers, settings and usdlattice version) is skipped; --force recomputes.
A failed shot does not stop the others; the exit status is 1 if any failed.
"""

#: apply's options that batch takes as they are (the others are batch's own or, like
#: --movie (one file) and --report (the batch's), do not apply to many shots).
SHARED = ("render", "quiet", "debug")  # and every option of apply.REQUEST_FIELDS


def add_parser(sub, apply_parser, positive_count) -> argparse.ArgumentParser:
    """The ``batch`` subparser, with ``apply``'s shot options taken from ``apply_parser``
    (one definition of each); ``positive_count`` parses ``--jobs``."""
    b = sub.add_parser("batch", help="run apply on many shots, here or on a Dask cluster",
                       description=BATCH_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("shots", metavar="SHOT", nargs="+",
                   help="a stage, a quoted glob, or @FILE listing stages")
    b.add_argument("--out", metavar="DIR",
                   help="one output folder for every shot (default: each shot's folder); two "
                        "shots with the same file name are then refused")
    b.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on the Dask cluster of this scheduler (tcp://HOST:PORT); needs "
                        "pip install 'usdlattice[distributed]'")
    b.add_argument("--jobs", metavar="N", type=positive_count, default=0,
                   help="worker processes on this machine (default: one per core)")
    b.add_argument("--report", metavar="FILE.json", help="write the batch report (JSON)")
    b.add_argument("--force", action="store_true",
                   help="recompute shots that are up to date (and deform stages that contain "
                        "usdlattice output, as apply --force)")
    from .apply import REQUEST_FIELDS

    for action in apply_parser._actions:  # argparse has no public way to share an option
        if action.dest in SHARED or action.dest in REQUEST_FIELDS:
            b._add_action(action)
    return b


class _Lines:
    """Where a batch's lines go: a tqdm bar on a terminal, plain lines otherwise."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.tty = not quiet and sys.stderr.isatty()
        self.bar = None
        self.n = {"ok": 0, "failed": 0, "skipped": 0}

    def write(self, line: str):
        if self.bar is not None:
            self.bar.write(line, file=sys.stderr)
        else:
            sys.stderr.write(line + "\n")

    def __call__(self, kind, e):
        if kind == "start":
            if self.tty:
                from tqdm import tqdm

                tqdm.monitor_interval = 0  # no monitor thread: worker processes are forked
                self.bar = tqdm(total=e["shots"], desc="shots", unit="shot", file=sys.stderr,
                                dynamic_ncols=True, leave=False)
            return
        if kind == "lost":
            self.write(f"usdlattice: warning: {e['shot']}: {e['error']}; running it again")
            return
        status = e["status"]
        self.n[status] = self.n.get(status, 0) + 1
        for w in e.get("warnings", []):
            self.write(f"usdlattice: warning: {e['shot']}: {' '.join(str(w).split())}")
        if status == "failed":
            msg = " ".join(str(e["error"]).split())
            if not msg.startswith(e["shot"]) and not msg.startswith(e["path"]):
                msg = f"{e['shot']}: {msg}"
            self.write(f"usdlattice: error: {msg}")
            if e.get("traceback"):
                self.write(e["traceback"].rstrip())
        elif not self.tty and not self.quiet:
            self.write(f"usdlattice: {status} {e['shot']}{_detail(e)}")
        if self.bar is not None:
            self.bar.set_postfix(done=self.n["ok"], failed=self.n["failed"],
                                 skipped=self.n["skipped"], refresh=False)
            self.bar.update(1)
            self.bar.refresh()  # shots are few and slow: show every one

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None


def _detail(e) -> str:
    if e["status"] == "skipped":
        return " (up to date)"
    parts = []
    rep = e.get("report") or {}
    for sk in rep.get("skeletons", []):
        # the body's own measure, as apply's line gives it: the skin where meshes are bound
        pen = sk.get("body_penetration_m", sk["penetration_m"])
        b, a = pen["before"], pen["after"]
        parts.append(f"{sk['skeleton']}: penetration max {b['max'] * 100:.1f} -> "
                     f"{a['max'] * 100:.1f} cm")
    where = f"{e['wall_s']:.2f} s on {e['worker']}" if e.get("wall_s") is not None else ""
    return (f" ({where})" if where else "") + (": " + "; ".join(parts) if parts else "")


def cmd_batch(args) -> int:
    from . import batch

    from .apply import REQUEST_FIELDS

    options = {k: getattr(args, k) for k in REQUEST_FIELDS}
    shots = batch.plan_shots(args.shots, args.out)
    lines = _Lines(args.quiet)
    try:
        rep = batch.run_batch(shots, options, scheduler=args.scheduler, jobs=args.jobs,
                              force=args.force, render=args.render, report=args.report,
                              debug=args.debug, on_event=lines)
    finally:
        lines.close()
    t = rep["totals"]
    where = f"on {args.scheduler}" if args.scheduler else \
        f"on {rep['local_workers']} local worker(s)" if rep["local_workers"] else "(nothing to run)"
    sys.stdout.write(f"usdlattice batch: {t['shots']} shot(s): {t['ok']} ok, {t['failed']} "
                     f"failed, {t['skipped']} skipped, in {t['wall_s']:.2f} s {where}\n")
    return 1 if t["failed"] else 0
