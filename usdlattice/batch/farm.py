"""The Dask side of ``usdlattice batch --scheduler ADDRESS``.

The only module that imports Dask (``pip install 'usdlattice[distributed]'``), and
only when a batch is given a scheduler. Every shot is one task,
:func:`usdlattice.batch.shots.run_shot` on a worker, submitted with ``pure=False`` (a shot
is run again when asked, never taken from a cache). The scheduler reschedules the
tasks of a worker that is lost while running them (up to its
``distributed.scheduler.allowed-failures``, 3 by default); ``retries`` covers tasks
that fail by an exception outside the shot (the shot's own problems are results,
not exceptions). Workers must see the shots and the output folders at the same
paths as this process, and run the same usdlattice version.
"""
from __future__ import annotations

import uuid

from usdlattice.errors import SettingsError

#: Extra attempts of a task that raised (a shot's own errors never raise).
TASK_RETRIES = 2
#: Seconds to wait for the scheduler, and for its first worker.
CONNECT_TIMEOUT_S = 10.0
WORKER_TIMEOUT_S = 60.0


def _dask():
    try:
        import distributed
    except ImportError:
        raise SettingsError("--scheduler needs Dask's distributed package; install it with "
                            "pip install 'usdlattice[distributed]' (or run without "
                            "--scheduler to use this machine's cores)") from None
    return distributed


def _task(run_shot, job: dict) -> dict:
    """One shot on a Dask worker (named by its address in the report); ``run_shot`` is
    :func:`usdlattice.batch.shots.run_shot`, passed in (by reference) so this module needs no
    import of the batch."""
    from distributed import get_worker

    try:
        name = get_worker().address
    except ValueError:  # pragma: no cover - not on a worker
        name = None
    return run_shot(job, worker=name)


def run(address: str, jobs, on_result, run_shot, retries: int = TASK_RETRIES,
        connect_timeout: float | None = None, worker_timeout: float | None = None) -> None:
    """Run ``run_shot(job)`` for ``jobs`` on the cluster at ``address``;
    ``on_result(result)`` as each ends.

    On an interruption the tasks not finished are cancelled (a task already running
    finishes on its worker, and its outputs are committed whole or not at all).
    """
    distributed = _dask()
    connect_timeout = CONNECT_TIMEOUT_S if connect_timeout is None else connect_timeout
    worker_timeout = WORKER_TIMEOUT_S if worker_timeout is None else worker_timeout
    try:
        # a malformed address is refused here: a Client that fails on it leaves a
        # half-made object whose clean-up prints a traceback 20 s later
        from distributed.comm.addressing import parse_address, parse_host_port

        scheme, loc = parse_address(address)
        if scheme in ("tcp", "tls", "ws", "wss"):
            parse_host_port(loc)
    except (ValueError, TypeError) as exc:
        raise SettingsError(f"--scheduler {address}: not a scheduler address ({exc}); give "
                            "the tcp://HOST:PORT that `dask scheduler` prints") from None
    try:
        client = distributed.Client(address, timeout=connect_timeout, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise SettingsError(f"--scheduler {address}: cannot connect ({exc}); start one with "
                            "`dask scheduler` and give its tcp://HOST:PORT") from None
    futures = {}
    try:
        try:
            client.wait_for_workers(1, timeout=worker_timeout)
        except (TimeoutError, OSError):
            raise SettingsError(f"--scheduler {address}: no worker joined within "
                                f"{worker_timeout:g} s; start some with `dask worker "
                                f"{address}`") from None
        token = uuid.uuid4().hex[:8]
        for job in jobs:
            fut = client.submit(_task, run_shot, job, key=f"usdlattice-{token}-{job['index']}",
                                pure=False, retries=retries)
            futures[fut] = job
        for fut in distributed.as_completed(list(futures), loop=client.loop):
            job = futures[fut]
            try:
                result = fut.result()
            except Exception as exc:  # noqa: BLE001 - KilledWorker, a task that raised
                result = {"index": job["index"], "shot": job["shot"], "status": "failed",
                          "error": f"on the cluster: {type(exc).__name__}: {exc}",
                          "warnings": [], "report": None, "worker": None, "wall_s": None}
            on_result(result)
    except KeyboardInterrupt:
        try:
            client.cancel(list(futures), force=True)
        except Exception:  # noqa: BLE001 - best effort on the way out
            pass
        raise
    finally:
        client.close()
