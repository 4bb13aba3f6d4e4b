"""When a local process pool pays for itself: the automatic executor choice.

A spawned worker starts a fresh interpreter and imports numpy, zarr, numba,
OpenCV and SciPy before its first task: measured on the 2-core reference
machine (``benchmarks/bench_pipeline.py --spawn-only``) that is about
1.3 core-seconds of imports per worker, ``POOL_START_S`` of wall time for
a 2-worker pool on idle cores. The pool then saves at most the part of the
job's work that runs in parallel. With ``W`` the job's estimated in-process
seconds, ``T`` its largest task and ``w`` workers, a pool finishes in about
``POOL_START_S + max(T, W / w)``; it is chosen only when that is at least
``MARGIN`` times faster than ``W``, so estimates that are off by a few tens
of percent still land on the right side. A job of fewer sequences than
workers can only use as many workers as it has sequences; one sequence is
always run in process.

Every job estimates its tasks the same way (:class:`FrameCost`): a task
of ``n`` frames costs ``n * (fixed_s + per_unit_s * size)`` in-process
seconds, with ``size`` the frame's size in the unit its rate was measured
in (UV megapixels for rendering and the pipeline steps, source MB for
ingest) and the two rates measured per job on the reference machine.

Giving a worker count explicitly overrides all of this. The pool itself is
:mod:`d3dfacs.runtime.pool`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

#: Wall seconds for a 2-worker spawn pool to start and import the pipeline
#: (measured: 1.3 core-s of imports per worker, plus interpreter start).
POOL_START_S = 2.0
#: The pool must be estimated this many times faster than in-process.
MARGIN = 1.25
#: Workers when none are given (and the job is big enough for a pool).
DEFAULT_WORKERS = 2


@dataclass(frozen=True)
class Choice:
    """The executor chosen for a job, and why (printed in run reports)."""

    processes: bool
    workers: int
    reason: str

    @property
    def label(self) -> str:
        return f"{self.workers} processes" if self.processes else "in process"

    def describe(self) -> str:
        return f"{self.label} ({self.reason})"


def choose(task_seconds: Sequence[float], workers: int | None) -> Choice:
    """In process or a process pool, for tasks of these estimated seconds.

    Parameters
    ----------
    task_seconds : sequence of float
        Estimated in-process seconds of each task (one per sequence).
    workers : int or None
        ``None``: decide automatically (up to ``DEFAULT_WORKERS``). An
        explicit count is obeyed (``<= 1`` means in process), whatever the
        job's size, except that no more workers start than there are tasks.
    """
    n = len(task_seconds)
    if workers is not None:
        if workers <= 1 or n <= 1:
            return Choice(False, 1, f"--workers {workers}" if workers <= 1
                          else f"{n} task(s): nothing to run in parallel")
        return Choice(True, min(workers, n), f"--workers {workers} given")
    w = min(DEFAULT_WORKERS, n)
    if w <= 1:
        return Choice(False, 1, f"automatic: {n} sequence(s), nothing to run in parallel")
    total = float(sum(task_seconds))
    pooled = POOL_START_S + max(max(task_seconds), total / w)
    estimate = f"est. {total:.1f} s in process vs {pooled:.1f} s on {w} processes"
    if total >= MARGIN * pooled:
        return Choice(True, w, f"automatic: {estimate}")
    return Choice(False, 1, f"automatic: {estimate}")


@dataclass(frozen=True)
class FrameCost:
    """Measured in-process seconds of one frame: ``fixed_s + per_unit_s * size``.

    ``fixed_s`` is the part that does not scale with the frame (catalogue
    rows, small arrays, opening files); ``per_unit_s`` the seconds per unit
    of frame size (per UV megapixel, or per MB of source files).
    """

    fixed_s: float
    per_unit_s: float

    def task_seconds(self, n_frames: int, size: float) -> float:
        """Estimated seconds of a task of ``n_frames`` frames of this ``size``;
        a task of no frames still counts as one (it opens its inputs)."""
        return max(int(n_frames), 1) * (self.fixed_s + self.per_unit_s * float(size))


def choose_for_frames(frame_counts: Sequence[int], size: float, cost: FrameCost,
                      workers: int | None) -> Choice:
    """:func:`choose` for tasks of these frame counts, each frame of ``size``."""
    return choose([cost.task_seconds(n, size) for n in frame_counts], workers)
