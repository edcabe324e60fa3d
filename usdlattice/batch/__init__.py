"""Many shots in one command: ``usdlattice batch``, on local worker processes or a Dask cluster.

:mod:`~usdlattice.batch.shots` plans the shots, checks which are up to date from the
provenance in their layers, and runs the rest as ``apply`` would, in local worker
processes; :mod:`~usdlattice.batch.farm` submits them to a Dask distributed cluster
(the only module that imports Dask, only with ``--scheduler``). The command line is
:mod:`usdlattice.cli_batch`.
"""
from __future__ import annotations

from .shots import plan_shots, run_batch, run_shot, up_to_date

__all__ = ["plan_shots", "run_batch", "run_shot", "up_to_date"]
