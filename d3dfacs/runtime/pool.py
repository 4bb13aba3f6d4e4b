"""Running independent tasks on the executor a :class:`~.parallel.Choice` names.

The one local process pool of d3dfacs, for ingest (one task per sequence
read and written), synth (one per sequence rendered) and the pipeline steps
(one per sequence computed). :func:`run_tasks` yields ``fn(task)`` for each
task, in process or on a pool of ``choice.workers`` processes, either in task
order (``ordered=True``) or as each finishes.

Why it is built this way:

- **spawn**, never fork: the coordinator has zarr's I/O thread (and maybe
  OpenCV's and numba's) running, and forking a threaded process is unsafe;
- **one thread per worker** (:func:`one_thread_per_worker`, the pool's
  initializer): the pool already runs one task per core, and OpenCV's own
  threads would only contend;
- **a bounded window** of ``2 * workers`` submitted tasks: the pool stays fed
  without every task's arguments queued up front (bounded memory);
- **clean shutdown**: when ``fn`` raises in a worker, a worker dies, the
  consumer stops early or Ctrl-C arrives, the tasks not yet started are
  cancelled and the running ones are waited for, so no worker outlives the
  call; the worker's exception is re-raised in the caller (a dead worker as
  a :class:`~d3dfacs.errors.D3dfacsError`).
"""
from __future__ import annotations

from collections import deque
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import Callable, Iterable, Iterator, TypeVar

from ..errors import D3dfacsError
from .parallel import Choice

T = TypeVar("T")
R = TypeVar("R")

#: Tasks submitted per worker ahead of the results read.
WINDOW_PER_WORKER = 2


def one_thread_per_worker() -> None:
    """In a worker process, keep OpenCV to one thread (no-op in the coordinator)."""
    import multiprocessing
    if multiprocessing.parent_process() is not None:
        import cv2
        cv2.setNumThreads(1)


def run_tasks(fn: Callable[[T], R], tasks: Iterable[T], choice: Choice, *,
              ordered: bool = False) -> Iterator[R]:
    """Yield ``fn(task)`` for every task, on the executor ``choice`` names.

    Parameters
    ----------
    fn : callable
        A module-level function (a spawned worker imports it by name).
    tasks : iterable
        Picklable task arguments, one call each.
    choice : Choice
        In process (``choice.processes`` false) or ``choice.workers`` processes.
    ordered : bool
        Yield in task order; otherwise as each task finishes.

    Raises
    ------
    Exception
        Whatever ``fn`` raised, for the first task that raised.
    D3dfacsError
        If a worker process died (killed, out of memory) during a task.
    """
    if not choice.processes:
        for task in tasks:
            yield fn(task)
        return
    yield from _pooled(fn, iter(tasks), max(int(choice.workers), 1), ordered)


def _pooled(fn, tasks: Iterator, workers: int, ordered: bool) -> Iterator:
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                               initializer=one_thread_per_worker)
    window = deque()
    try:
        _fill(pool, fn, tasks, window, WINDOW_PER_WORKER * workers)
        while window:
            if ordered:
                done = [window.popleft()]
            else:
                finished, _ = wait(window, return_when=FIRST_COMPLETED)
                done = [f for f in window if f in finished]  # in submission order
                for future in done:
                    window.remove(future)
            for future in done:
                yield _result(future)
            _fill(pool, fn, tasks, window, WINDOW_PER_WORKER * workers)
    finally:
        # Normal end, an error, the consumer closing us, or Ctrl-C: nothing
        # new starts, and no worker outlives this call.
        pool.shutdown(wait=True, cancel_futures=True)


def _fill(pool, fn, tasks: Iterator, window: deque, size: int) -> None:
    while len(window) < size:
        try:
            task = next(tasks)
        except StopIteration:
            return
        window.append(pool.submit(fn, task))


def _result(future):
    try:
        return future.result()
    except BrokenProcessPool as broken:
        raise D3dfacsError(f"a worker process died during a task ({broken})") from broken
