"""Running a transform over catalogue rows: plan, execute, commit.

The rules that keep a store consistent whichever executor runs the work:

- one task computes one sequence and writes that sequence's output arrays,
  whole, under a prefix named by the output fingerprint, so parallel tasks
  never share a chunk or shard (:mod:`.sink`);
- only the coordinator (the process that called :func:`run`) writes the
  catalogue; an output becomes visible when its row enters the ``derived``
  table, after the task that wrote it has returned, so a killed task leaves
  only unreferenced arrays, never a half-written visible one (:mod:`.commit`);
- results are committed in batches, so a killed run loses at most one batch
  and a rerun skips everything already committed (:mod:`.plan`).

Where the tasks run is :mod:`.executors`; a selection-wide step runs
through :mod:`.aggregate`.
"""
from __future__ import annotations

import time
from typing import Mapping

from ..errors import ParameterError
from ..runtime.progress import progress_bar
from .aggregate import run_aggregate
from .base import AggregateTransform, Transform
from .commit import commit
from .execute import TaskResult
from .executors import choose_executor, executor_iter
from .plan import plan
from .report import RunReport, record

__all__ = ["RunReport", "run"]


def run(store, transform: Transform | str, *, where=None, params: Mapping | None = None,
        force: bool = False, executor: str = "process", workers: int | None = None,
        scheduler: str | None = None, dask_local: int | None = None,
        progress: bool = True, commit_every_s: float = 5.0, lock_timeout: float = 3600.0,
        on_lock_wait=None) -> RunReport:
    """Run a transform over the catalogue rows that ``where`` selects.

    Two runs on one store take turns on ``STORE/.run.lock``: the second then
    finds the first's outputs up to date instead of rewriting the same
    fingerprinted prefixes.

    Parameters
    ----------
    store : d3dfacs.store.Store
        Opened for writing.
    transform : Transform or str
        A transform or its registered name (``d3dfacs.transforms.available()``).
    where : str, dict or DataFrame, optional
        A FACS string (sequences with all of these codes), keyword arguments
        for :meth:`Store.sequences`, or a selection of ``sequences`` rows.
    params : dict, optional
        Parameter values; validated before any work starts.
    force : bool
        Recompute even what is up to date.
    executor : {"process", "serial"}
        Local processes (the default) or in-process.
    workers : int, optional
        Local worker processes. ``None`` (the default) chooses: in process
        for a job of one sequence or too little work to repay starting a
        pool, else 2 processes (:mod:`d3dfacs.runtime.parallel`). A number is obeyed.
    scheduler : str, optional
        A Dask scheduler address (``tcp://host:port``): run there instead.
    dask_local : int, optional
        Start a Dask ``LocalCluster`` with this many worker processes.
    progress : bool
        Show sequences done, frames per second and the time left.
    commit_every_s : float
        Commit finished results to the catalogue at least this often.
    lock_timeout : float
        Seconds to wait for another run holding the store's run lock.
    on_lock_wait : callable, optional
        Called with the holder's description if the lock is taken.

    Returns
    -------
    RunReport
    """
    from .registry import get_transform

    transform = get_transform(transform) if isinstance(transform, str) else transform
    resolved = transform.resolve_params(params)
    if executor not in ("process", "serial"):
        raise ParameterError(f"unknown executor {executor!r}: serial or process "
                             "(or give scheduler= / dask_local= for Dask)")
    with store.run_lock(timeout=lock_timeout, on_wait=on_lock_wait):
        store.refresh()
        resolved = transform.bind_params(store, resolved)
        return _run_locked(store, transform, resolved, where=where, force=force,
                           executor=executor, workers=workers, scheduler=scheduler,
                           dask_local=dask_local, progress=progress,
                           commit_every_s=commit_every_s)


def _run_locked(store, transform, resolved, *, where, force, executor, workers, scheduler,
                dask_local, progress, commit_every_s) -> RunReport:
    if isinstance(transform, AggregateTransform):
        return run_aggregate(store, transform, resolved, where=where, force=force,
                             progress=progress)
    tasks, report = plan(store, transform, resolved, where, force)
    specs = {spec.sequence_id: spec for spec in tasks}
    choice = choose_executor(store, transform, tasks, executor, workers)
    report.executor = ("on Dask" if scheduler or dask_local else choice.describe())
    started = time.perf_counter()
    pending: list[TaskResult] = []
    last_commit = time.monotonic()
    bar = progress_bar(transform.name, total=len(tasks), enabled=progress)
    try:
        for result in executor_iter(tasks, choice, scheduler, dask_local):
            pending.append(result)
            record(report, result)
            bar.update(1)
            bar.set_postfix_str(f"{report.frames / max(time.perf_counter() - started, 1e-9):.1f} frames/s")
            if time.monotonic() - last_commit >= commit_every_s:
                commit(store, transform, specs, pending)
                pending, last_commit = [], time.monotonic()
    finally:
        if pending:
            commit(store, transform, specs, pending)
        bar.close()
    report.seconds = time.perf_counter() - started
    return report
