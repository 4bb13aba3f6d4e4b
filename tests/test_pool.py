"""The one process pool (d3dfacs.runtime.pool), its cost model
(d3dfacs.runtime.parallel) and the one progress factory (d3dfacs.runtime.progress),
on real spawned processes."""
from __future__ import annotations

import io
import multiprocessing
import os
import signal
import time
from contextlib import contextmanager

import pytest

from d3dfacs.errors import D3dfacsError
from d3dfacs.runtime.parallel import POOL_START_S, Choice, FrameCost, choose_for_frames
from d3dfacs.runtime.pool import WINDOW_PER_WORKER, run_tasks
from d3dfacs.runtime.progress import progress_bar

IN_PROCESS = Choice(False, 1, "test")
TWO_WORKERS = Choice(True, 2, "test")


# Module-level task functions: a spawned worker imports them by name.
def _square_where(x: int) -> tuple[int, int, int]:
    """x squared, the process that computed it, and OpenCV's thread count there."""
    import cv2
    time.sleep(0.01 * (x % 3))  # uneven tasks, so completion order differs from task order
    return x * x, os.getpid(), cv2.getNumThreads()


def _fails_on_three(x: int) -> int:
    if x == 3:
        raise ValueError(f"task {x} is bad")
    return x


def _dies_on_two(x: int) -> int:
    if x == 2:
        os._exit(7)  # a worker killed mid-task (out of memory, SIGKILL)
    time.sleep(0.2)
    return x


def _mark_and_sleep(task: tuple[str, int]) -> int:
    folder, x = task
    open(os.path.join(folder, f"{x}.started"), "w").close()
    time.sleep(0.3)
    return x


@contextmanager
def _deadline(seconds: int):
    """Fail instead of hanging (the pool must never wait forever)."""
    def expired(*_):
        raise TimeoutError(f"the pool hung for {seconds} s")
    previous = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def test_two_workers_give_the_in_process_results_from_other_processes():
    tasks = list(range(9))
    with _deadline(120):
        here = list(run_tasks(_square_where, tasks, IN_PROCESS))
        ordered = list(run_tasks(_square_where, tasks, TWO_WORKERS, ordered=True))
        completed = list(run_tasks(_square_where, tasks, TWO_WORKERS))
    assert [r[0] for r in here] == [x * x for x in tasks]
    assert {r[1] for r in here} == {os.getpid()}
    assert [r[0] for r in ordered] == [r[0] for r in here]
    assert sorted(r[0] for r in completed) == [r[0] for r in here]
    workers = {r[1] for r in ordered}
    assert os.getpid() not in workers and 1 <= len(workers) <= 2
    # The initializer kept OpenCV to one thread in every worker.
    assert {r[2] for r in ordered + completed} == {1}
    assert multiprocessing.active_children() == []


def test_a_worker_that_raises_is_reported_not_hung():
    with _deadline(120), pytest.raises(ValueError, match="task 3 is bad"):
        list(run_tasks(_fails_on_three, range(12), TWO_WORKERS))
    assert multiprocessing.active_children() == []
    # In process, the same error, the same way.
    with pytest.raises(ValueError, match="task 3 is bad"):
        list(run_tasks(_fails_on_three, range(12), IN_PROCESS))


def test_a_worker_that_dies_is_one_error_not_a_hang():
    with _deadline(120), pytest.raises(D3dfacsError, match="a worker process died"):
        list(run_tasks(_dies_on_two, range(6), TWO_WORKERS, ordered=True))
    assert multiprocessing.active_children() == []


def test_stopping_early_cancels_the_tasks_not_started(tmp_path):
    tasks = [(str(tmp_path), x) for x in range(40)]
    with _deadline(120):
        results = run_tasks(_mark_and_sleep, tasks, TWO_WORKERS, ordered=True)
        assert next(results) == 0
        results.close()  # the consumer stops (an error, Ctrl-C in the caller)
    assert multiprocessing.active_children() == []
    started = len(list(tmp_path.glob("*.started")))
    # At most the window in flight, plus the refill after the first result.
    assert 1 <= started <= WINDOW_PER_WORKER * 2 + 1, started


def test_frame_cost_model_against_hand_computed_cases():
    cost = FrameCost(fixed_s=0.005, per_unit_s=0.17 / 1.31072)  # rasterise, per UV Mpx
    # 50 paper-size frames: 50 * (0.005 + 0.17) = 8.75 s per sequence.
    assert cost.task_seconds(50, 1.31072) == pytest.approx(8.75)
    assert cost.task_seconds(0, 1.31072) == pytest.approx(0.175)  # no frames: still opens inputs
    # Two such sequences: 17.5 s in process vs POOL_START_S + 8.75 s on 2: a pool.
    big = choose_for_frames([50, 50], 1.31072, cost, None)
    assert big.processes and big.workers == 2 and 17.5 >= 1.25 * (POOL_START_S + 8.75)
    # Two tiny sequences (3 frames of 32x40): in process.
    tiny = choose_for_frames([3, 3], 32 * 40 / 1e6, cost, None)
    assert not tiny.processes and tiny.describe().startswith("in process (automatic: est.")
    # An explicit count is obeyed whatever the size.
    assert choose_for_frames([3, 3], 0.001, cost, 2).describe() == "2 processes (--workers 2 given)"


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_progress_bar_draws_only_on_a_terminal_when_enabled(monkeypatch):
    terminal = _Terminal()
    monkeypatch.setattr("sys.stderr", terminal)
    bar = progress_bar("ingest", total=3, enabled=True)
    bar.update(3)
    bar.close()
    assert "ingest" in terminal.getvalue() and "3/3" in terminal.getvalue()
    for enabled, total in ((False, 3), (True, 0)):  # --quiet, or nothing to count
        quiet = _Terminal()
        monkeypatch.setattr("sys.stderr", quiet)
        bar = progress_bar("ingest", total=total, enabled=enabled)
        bar.update(1)
        bar.close()
        assert quiet.getvalue() == ""
    pipe = io.StringIO()  # a log or a pipe: no bar, but the same calls work
    monkeypatch.setattr("sys.stderr", pipe)
    assert list(progress_bar("evaluate", iterable=[1, 2, 3], enabled=True)) == [1, 2, 3]
    assert pipe.getvalue() == ""
