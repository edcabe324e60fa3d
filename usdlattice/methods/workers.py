"""Solve independent time windows in worker processes: :class:`WindowPool`.

The default method gives every contact episode its own lattice, factorisation
and targets (:mod:`usdlattice.methods.default`), so the windows' ARAP solves are
independent. Threads do not help here: OpenBLAS serialises calls from several
threads, and the local step is many short NumPy operations. Processes do: on
the 358-frame kick at ``--cell-size 0.05`` (three 40k-vertex windows) two
workers take the ARAP stage from about 3.6 s to about 2 s on 2 cores
(``make bench``).

Workers are forked after the windows are built, so each starts with its own
copy of them and keeps its windows' cached factorisations for the whole run;
only the targets go out and the deformed vertices come back. A window is always
solved by the same worker with the same arithmetic as in one process, so the
output does not depend on the number of jobs.

Where ``fork`` is not the safe default (macOS, Windows) the pool runs the
windows in this process.
"""
from __future__ import annotations

import multiprocessing
import os
import signal
import sys

import numpy as np

#: Windows with fewer lattice vertices than this in all are solved in this
#: process (forking and copying the results would cost more than they save).
PARALLEL_MIN_VERTICES = 20_000


def available_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _fork_ok() -> bool:
    return sys.platform.startswith("linux") and \
        "fork" in multiprocessing.get_all_start_methods()


class WindowPool:
    """Solve windows (objects with ``disp``, ``solve()`` and the attributes in
    :data:`_RESULT`) in up to ``jobs`` forked workers.

    Parameters
    ----------
    windows : list
        The windows, in a fixed order. Each is always solved by the same worker
        (largest windows first, each to the least loaded worker).
    jobs : int
        Worker processes; 0 picks one per available core. With one job, one
        window, few vertices or no safe ``fork``, everything runs in this
        process.

    Use as a context manager: leaving it stops the workers.
    """

    def __init__(self, windows, jobs: int = 0):
        self.windows = list(windows)
        n = available_cores() if jobs <= 0 else int(jobs)
        n = min(n, len(self.windows))
        if n > 1 and (sum(len(w.V) for w in self.windows) < PARALLEL_MIN_VERTICES
                      or not _fork_ok()):
            n = 1
        self.jobs = n
        # each window always goes to the same worker (its factorisations live
        # there): largest first, to the least loaded worker
        load = [0] * n
        self.owner = {}
        for k in sorted(range(len(self.windows)), key=lambda k: (-len(self.windows[k].V), k)):
            w = min(range(n), key=lambda i: (load[i], i))
            self.owner[k] = w
            load[w] += len(self.windows[k].V)
        self._conns, self._procs = [], []

    def __enter__(self):
        if self.jobs > 1:
            ctx = multiprocessing.get_context("fork")
            try:
                for w in range(self.jobs):
                    parent, child = ctx.Pipe()
                    p = ctx.Process(target=_serve, args=(child, self.windows), daemon=True)
                    p.start()
                    child.close()
                    self._conns.append(parent)
                    self._procs.append(p)
            except OSError:
                # no processes to be had (limits, memory): solve in this process
                self.__exit__(RuntimeError, None, None)
                self.jobs = 1
                self.owner = {k: 0 for k in self.owner}
        return self

    def __exit__(self, exc_type, exc, tb):
        # on an error or an interruption the workers may be busy: stop them now
        if exc_type is None:
            for c in self._conns:
                try:
                    c.send(None)
                except (OSError, ValueError):
                    pass
        for p in self._procs:
            if exc_type is None:
                p.join(timeout=2.0)
            if p.is_alive():
                p.terminate()
            p.join()
        for c in self._conns:
            c.close()
        self._conns, self._procs = [], []
        return False

    def solve(self, ks) -> None:
        """Solve windows ``ks`` (indices into ``windows``); their results are
        copied back onto this process's window objects."""
        ks = [int(k) for k in ks]
        if self.jobs <= 1 or not self._procs:
            for k in ks:
                self.windows[k].solve()
            return
        queues = {w: [k for k in ks if self.owner[k] == w] for w in range(self.jobs)}
        busy = {}
        # one request per worker at a time: a worker never blocks on a reply
        # while we are still writing it a request
        for w, q in queues.items():
            if q:
                self._send(w, q.pop(0))
                busy[w] = True
        error = None
        while busy:
            for w in list(busy):
                reply = self._recv(w)
                if reply[0] == "ok":
                    self._apply(reply)
                elif error is None:
                    error = reply[2]
                if queues[w] and error is None:
                    self._send(w, queues[w].pop(0))
                else:
                    del busy[w]
        if error is not None:
            raise error

    # ---------------------------------------------------------------- internals
    def _send(self, w, k):
        win = self.windows[k]
        idx = np.array(sorted(win.disp), dtype=np.int64)
        vec = np.array([win.disp[int(i)] for i in idx], dtype=np.float64).reshape(-1, 3)
        self._conns[w].send((k, idx, vec))

    def _recv(self, w):
        try:
            return self._conns[w].recv()
        except EOFError:
            p = self._procs[w]
            p.join(timeout=5.0)  # the pipe closes before the exit status is known
            return ("err", -1, RuntimeError(
                f"an ARAP worker process stopped (exit status {p.exitcode})"))

    def _apply(self, reply):
        _, k, values = reply
        win = self.windows[k]
        for name, v in zip(_RESULT, values):
            setattr(win, name, v)
        win.dirty = False


#: Window attributes a worker sends back after a solve.
_RESULT = ("U", "idx", "pinned", "tgt", "factorisations", "solves", "updates")


def _serve(conn, windows):
    """Worker loop: ``(k, idx, vec)`` in, the window's solved state out."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        k, idx, vec = msg
        win = windows[k]
        win.disp = {int(i): v.copy() for i, v in zip(idx, vec)}
        try:
            win.solve()
            conn.send(("ok", k, tuple(getattr(win, name, None) for name in _RESULT)))
        except BaseException as exc:  # noqa: BLE001 - sent to the parent, raised there
            try:
                conn.send(("err", k, exc))
            except Exception:  # noqa: BLE001 - unpicklable exception
                conn.send(("err", k, RuntimeError(f"{type(exc).__name__}: {exc}")))
