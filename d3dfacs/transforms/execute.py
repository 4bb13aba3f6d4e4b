"""Computing one sequence in this process: a task's inputs, its run, its result.

A task runs in a worker (a local pool's or a Dask worker's) or in the
coordinator; whichever, it writes only its own arrays (:mod:`.sink`) and
returns a :class:`TaskResult`; it never writes the catalogue. Errors are
recorded in the result, never raised, so one bad sequence does not stop a run.
"""
from __future__ import annotations

import logging
import os
import time
import traceback
from dataclasses import dataclass, field

import numpy as np

from ..errors import D3dfacsError, StoreError
from ..names import DONE, FAILED
from ..runtime.log import describe_reads, describe_writes
from ..runtime.pool import one_thread_per_worker
from .plan import TaskSpec
from .sink import OutputSink

log = logging.getLogger(__name__)


@dataclass
class TaskResult:
    sequence_id: str
    fingerprint: str
    output_prefix: str
    status: str
    error: str = ""
    summary: dict = field(default_factory=dict)
    seconds: float = 0.0
    #: Array paths the task read (``PREFIX/NAME``), in first-read order.
    reads: list = field(default_factory=list)
    #: Arrays it wrote under ``output_prefix``: name -> decoded bytes.
    writes: dict = field(default_factory=dict)


def _open_input(store, prefix: str, name: str):
    """:func:`.views.open_output`, with a stored array opened before the views
    module is imported: that imports the registration package (SciPy's
    optimiser among it), about 0.5 s of a ``run rasterise`` start (issue 15)."""
    try:
        return store.open_array(f"{prefix.rstrip('/')}/{name}")
    except StoreError:
        from .views import open_output
        return open_output(store, prefix, name)


class SequenceInputs:
    """Read access, inside a task, to one sequence's inputs."""

    def __init__(self, store, spec: TaskSpec):
        self._store = store
        self.spec = spec
        self.sequence = spec.sequence
        self.frames = np.asarray(spec.frames, dtype=np.int32)
        #: ``PREFIX/NAME`` of every array opened, for the INFO log of the task.
        self.read: list[str] = []

    def array(self, step: str, name: str):
        """The array ``name`` of input ``step`` for this sequence: stored, or
        a registration's rendering computed on read (:mod:`.views`)."""
        try:
            prefix = self.spec.input_prefixes[step]
        except KeyError:
            raise D3dfacsError(f"{self.spec.transform} did not declare input {step!r}") from None
        array = _open_input(self._store, prefix, name)
        path = f"{prefix.rstrip('/')}/{name}"
        if path not in self.read:
            self.read.append(path)
        return array

    def has(self, step: str, name: str) -> bool:
        prefix = self.spec.input_prefixes.get(step)
        if prefix is None:
            return False
        try:
            _open_input(self._store, prefix, name)
        except Exception:
            return False
        return True


def execute_task(spec: TaskSpec) -> TaskResult:
    """Compute one sequence in this process (a worker or the coordinator)."""
    from ..store import Store
    from .registry import get_transform

    started = time.perf_counter()
    inputs = sink = None
    one_thread_per_worker()  # also on a Dask worker, which has no initializer
    # A testing aid for fault tests (kill a run mid-way): a pause per task.
    time.sleep(float(os.environ.get("D3DFACS_TASK_DELAY_S", "0") or 0))
    try:
        store = Store.open(spec.store_url, storage_options=spec.storage_options, mode="r+")
        transform = get_transform(spec.transform)
        sink = OutputSink(store, transform, spec)
        inputs = SequenceInputs(store, spec)
        summary = transform.compute(inputs, sink, spec.params) or {}
        missing = [o.name for o in transform.writes if o.name not in sink.created]
        if missing:
            raise D3dfacsError(f"{spec.transform} did not write {missing}")
        sink.finish()
        status, error = DONE, ""
    except D3dfacsError as exc:
        status, error, summary = FAILED, str(exc), {}
    except Exception as exc:  # a bug or a bad input we did not foresee: record, go on
        status, summary = FAILED, {}
        error = f"{type(exc).__name__}: {exc}\n" + traceback.format_exc(limit=4)
    return TaskResult(spec.sequence_id, spec.fingerprint, spec.output_prefix, status,
                      error, summary, time.perf_counter() - started,
                      reads=list(inputs.read) if inputs else [],
                      writes=dict(sink.written) if sink else {})


def log_task(result: TaskResult, step: str) -> None:
    """INFO: what one sequence's task read and wrote (logged by the
    coordinator: a spawned worker has no logging set up)."""
    if not log.isEnabledFor(logging.INFO):
        return
    if result.status == DONE:
        log.info("%s %s: read %s; wrote %s in %.2f s", step, result.sequence_id,
                 describe_reads(result.reads),
                 describe_writes(result.output_prefix, result.writes), result.seconds)
    else:
        log.info("%s %s: read %s; failed in %.2f s: %s", step, result.sequence_id,
                 describe_reads(result.reads), result.seconds,
                 result.error.splitlines()[0] if result.error else "")
