"""Where a run's tasks execute: in process, a local process pool, or Dask.

The local choice is :func:`d3dfacs.runtime.parallel.choose` on each task's
estimated seconds (:data:`FRAME_COSTS`, scaled by the frames' UV size); the
pool is :func:`d3dfacs.runtime.pool.run_tasks`. Every executor yields
:class:`~.execute.TaskResult` objects as tasks finish.
"""
from __future__ import annotations

import logging

from ..names import PROCRUSTES, RASTERISE, REGISTER_GLOBAL, SAMPLE_MESHES, STEP2_METHODS
from ..runtime.parallel import Choice, FrameCost, choose_for_frames
from ..runtime.pool import run_tasks
from .base import RAW_STEP, Transform
from .execute import execute_task, log_task
from .plan import TaskSpec

log = logging.getLogger(__name__)

#: Measured core-seconds per frame at the paper's size (1024x1280 UV, ~30K
#: vertices; issue 15's table, main before it), for the executor choice. A
#: frame of another size is scaled by its UV pixels, plus a fixed part.
#: The Step-2 methods measured 0.37-0.93 s; one middle figure serves them all.
_PAPER_FRAME_S = {**dict.fromkeys(STEP2_METHODS, 0.6), RASTERISE: 0.17,
                  REGISTER_GLOBAL: 0.35, SAMPLE_MESHES: 0.12, PROCRUSTES: 0.06}
_PAPER_MPX = 1024 * 1280 / 1e6
#: Per-frame seconds that do not scale with the frame (reads, small arrays).
_FIXED_FRAME_S = 0.005
#: A step not measured: about a Step-2 method.
_UNMEASURED_FRAME_S = 0.5


def frame_cost(step: str) -> FrameCost:
    """In-process seconds of one frame of ``step``, per UV megapixel plus a fixed part."""
    return FrameCost(fixed_s=_FIXED_FRAME_S,
                     per_unit_s=_PAPER_FRAME_S.get(step, _UNMEASURED_FRAME_S) / _PAPER_MPX)


def _frame_megapixels(store, tasks: list[TaskSpec]) -> float:
    """UV megapixels of the first task's raw texture (paper size if unknown)."""
    for spec in tasks[:1]:
        prefix = spec.input_prefixes.get(RAW_STEP)
        if prefix is None:
            break
        try:
            shape = store.open_array(f"{prefix}/texture").shape
        except Exception:  # no texture (FLAME PLY): assume paper-size work
            break
        return shape[1] * shape[2] / 1e6
    return _PAPER_MPX


def choose_executor(store, transform: Transform, tasks: list[TaskSpec], executor: str,
                    workers: int | None) -> Choice:
    """In process or a process pool for these tasks (:mod:`d3dfacs.runtime.parallel`)."""
    if executor == "serial":
        choice = Choice(False, 1, "--serial")
    elif not tasks:
        choice = Choice(False, 1, "nothing to compute")
    else:
        choice = choose_for_frames([len(spec.frames) for spec in tasks],
                                   _frame_megapixels(store, tasks), frame_cost(transform.name),
                                   workers)
    log.info("%s: %d sequence(s), %d frame(s) to compute, %s", transform.name, len(tasks),
             sum(len(spec.frames) for spec in tasks), choice.describe())
    return choice


def executor_iter(tasks: list[TaskSpec], choice: Choice, scheduler: str | None,
                  dask_local: int | None):
    """Yield TaskResults as tasks finish, on the chosen executor; each is
    logged (INFO) here, in the coordinator, with what it read and wrote."""
    steps = {spec.sequence_id: _step_name(spec) for spec in tasks}
    results = (_dask_iter(tasks, scheduler, dask_local) if scheduler or dask_local
               else run_tasks(execute_task, tasks, choice))
    try:
        for result in results:
            log_task(result, steps.get(result.sequence_id, ""))
            yield result
    finally:
        results.close()  # a consumer that stops early stops the pool now


def _step_name(spec: TaskSpec) -> str:
    from .registry import get_transform
    return get_transform(spec.transform).step_name(spec.params)


def _dask_iter(tasks, scheduler, dask_local):
    from distributed import Client, LocalCluster, as_completed as dask_completed

    cluster = None
    if scheduler:
        client = Client(scheduler, timeout="30s")
    else:
        cluster = LocalCluster(n_workers=int(dask_local), threads_per_worker=1,
                               processes=True, dashboard_address=None)
        client = Client(cluster)
    try:
        futures = [client.submit(execute_task, spec, pure=False, retries=2,
                                 key=f"{spec.transform}-{spec.fingerprint[:12]}-{i}")
                   for i, spec in enumerate(tasks)]
        for future in dask_completed(futures):
            yield future.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
