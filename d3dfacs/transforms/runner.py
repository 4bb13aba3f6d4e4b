"""Running a transform over catalogue rows: planning, executors, commits.

The rules that keep a store consistent whichever executor runs the work:

- one task computes one sequence and writes that sequence's output arrays,
  whole, under a prefix named by the output fingerprint, so parallel tasks
  never share a chunk or shard;
- only the coordinator (the process that called :func:`run`) writes the
  catalogue; an output becomes visible when its row enters the ``derived``
  table, after the task that wrote it has returned, so a killed task leaves
  only unreferenced arrays, never a half-written visible one;
- results are committed in batches, so a killed run loses at most one batch
  and a rerun skips everything already committed.
"""
from __future__ import annotations

import json
import os
import time
import traceback
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from multiprocessing import get_context
from typing import Any, Iterable, Mapping

import numpy as np
import pandas as pd

from .. import __version__
from ..errors import D3dfacsError, ParameterError, StoreError
from ..geometry.image3d import fixed_point_view
from ..names import (BLOCKED, DONE, FAILED, PROCRUSTES, RASTERISE, REGISTER_GLOBAL,
                     SAMPLE_MESHES, STEP2_METHODS)
from ..runtime.parallel import Choice, choose
from ..store.codecs import with_checksum
from ..units import cf_attrs
from .base import (AGGREGATE_ID, RAW_STEP, AggregateTransform, Transform, fingerprint,
                   one_frame_chunks, whole_array_chunks)


@dataclass(frozen=True)
class TaskSpec:
    """Everything a worker needs to compute one sequence, picklable."""

    store_url: str
    storage_options: dict | None
    transform: str
    params: dict
    sequence_id: str
    sequence: dict
    frames: list[int]
    input_prefixes: dict[str, str]
    input_fingerprints: dict[str, str]
    output_prefix: str
    fingerprint: str


@dataclass
class TaskResult:
    sequence_id: str
    fingerprint: str
    output_prefix: str
    status: str
    error: str = ""
    summary: dict = field(default_factory=dict)
    seconds: float = 0.0


@dataclass
class RunReport:
    """What a run did, per sequence."""

    transform: str
    selected: int = 0
    up_to_date: list[str] = field(default_factory=list)
    computed: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    blocked: dict[str, str] = field(default_factory=dict)
    frames: int = 0
    seconds: float = 0.0
    #: Where the tasks ran and why (:meth:`d3dfacs.runtime.parallel.Choice.describe`).
    executor: str = ""

    def table(self) -> pd.DataFrame:
        rows = ([(s, "up to date", "") for s in self.up_to_date]
                + [(s, "computed", "") for s in self.computed]
                + [(s, FAILED, e) for s, e in self.failed.items()]
                + [(s, BLOCKED, e) for s, e in self.blocked.items()])
        return pd.DataFrame(rows, columns=["sequence_id", "outcome", "detail"])

    def summary_line(self) -> str:
        rate = self.frames / self.seconds if self.seconds > 0 else 0.0
        return (f"{self.transform}: {self.selected} selected, {len(self.computed)} computed, "
                f"{len(self.up_to_date)} up to date, {len(self.failed)} failed, "
                f"{len(self.blocked)} blocked; {self.frames} frames in "
                f"{self.seconds:.1f} s ({rate:.1f} frames/s)"
                + (f"; ran {self.executor}" if self.executor else ""))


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

    def array(self, step: str, name: str):
        """The array ``name`` of input ``step`` for this sequence: stored, or
        a registration's rendering computed on read (:mod:`.views`)."""
        try:
            prefix = self.spec.input_prefixes[step]
        except KeyError:
            raise D3dfacsError(f"{self.spec.transform} did not declare input {step!r}") from None
        return _open_input(self._store, prefix, name)

    def has(self, step: str, name: str) -> bool:
        prefix = self.spec.input_prefixes.get(step)
        if prefix is None:
            return False
        try:
            _open_input(self._store, prefix, name)
        except Exception:
            return False
        return True


def _derived_compressor():
    """Blosc-LZ4 with byte shuffle: derived arrays are rewritten whenever a
    parameter changes, so write speed matters more than the last 20% of size
    (the raw arrays use zstd; see schemas/store.md)."""
    from zarr.codecs import BloscCodec
    return [BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")]


class OutputSink:
    """Creates a task's output arrays under its fingerprinted prefix.

    The prefix group is begun (erasing any unfinished earlier attempt there)
    on the first array and marked complete by :meth:`finish`.
    """

    def __init__(self, store, transform: Transform, spec: TaskSpec):
        self._store = store
        self._transform = transform
        self._spec = spec
        self._group = None
        self.created: list[str] = []

    def _begin(self):
        if self._group is None:
            self._group = self._store.begin_prefix(self._spec.output_prefix, {
                "step": self._transform.name, "sequence_id": self._spec.sequence_id,
                "fingerprint": self._spec.fingerprint, "params": self._spec.params,
                "code_version": __version__})
        return self._group

    def create(self, name: str, shape: tuple[int, ...], **overrides):
        """An empty output array ``name`` of ``shape``, with the declared dtype,
        dimension names and chunking, to be filled by the caller."""
        out = self._transform.output(name)
        kwargs = (one_frame_chunks if len(shape) > 1 else whole_array_chunks)(shape, self._spec.params)
        if out.array_kwargs is not None:
            kwargs.update(out.array_kwargs(tuple(shape), self._spec.params))
        kwargs.update(overrides)
        kwargs.setdefault("dimension_names", out.dimension_names)
        kwargs.setdefault("fill_value", 0)
        # Every stored chunk carries a CRC-32C (d3dfacs.store.codecs).
        kwargs["compressors"] = with_checksum(kwargs.get("compressors", _derived_compressor()))
        kwargs.setdefault("dtype", out.dtype)  # a fixed-point encoding stores int16
        # Written with the array's metadata (one zarr.json write, not two).
        kwargs["attributes"] = {**kwargs.get("attributes", {}), "step": self._transform.name,
                                **cf_attrs({"units": out.units}),
                                "sequence_id": self._spec.sequence_id,
                                "fingerprint": self._spec.fingerprint}
        array = self._begin().create_array(name, shape=tuple(int(s) for s in shape),
                                           overwrite=True, **kwargs)
        self.created.append(name)
        return fixed_point_view(array)

    def finish(self) -> None:
        self._store.finish_prefix(self._begin())


def _one_thread_per_worker() -> None:
    """In a worker process, keep OpenCV to one thread: the executor already
    runs one task per core, and nested threads only contend."""
    import multiprocessing
    if multiprocessing.parent_process() is not None:
        import cv2
        cv2.setNumThreads(1)


def execute_task(spec: TaskSpec) -> TaskResult:
    """Compute one sequence in this process (a worker or the coordinator)."""
    from ..store import Store
    from .registry import get_transform

    started = time.perf_counter()
    _one_thread_per_worker()
    # A testing aid for fault tests (kill a run mid-way): a pause per task.
    time.sleep(float(os.environ.get("D3DFACS_TASK_DELAY_S", "0") or 0))
    try:
        store = Store.open(spec.store_url, storage_options=spec.storage_options, mode="r+")
        transform = get_transform(spec.transform)
        sink = OutputSink(store, transform, spec)
        summary = transform.compute(SequenceInputs(store, spec), sink, spec.params) or {}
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
                      error, summary, time.perf_counter() - started)


def _select(store, where) -> pd.DataFrame:
    if where is None:
        return store.table("sequences")
    if isinstance(where, str):
        return store.sequences(all_of=where) if where.strip() else store.table("sequences")
    if isinstance(where, Mapping):
        return store.sequences(**where)
    if isinstance(where, pd.DataFrame):
        return where
    raise ParameterError(f"where must be a FACS string, a dict of query arguments or a "
                         f"DataFrame, not {type(where).__name__}")


def current_outputs(store) -> pd.DataFrame:
    """The ``derived`` rows, indexed by (sequence_id, step)."""
    derived = store.table("derived")
    return derived.set_index(["sequence_id", "step"], drop=False)


def input_state(store, transform: Transform, sequence: Mapping[str, Any],
                derived: pd.DataFrame, params: Mapping[str, Any] | None = None
                ) -> tuple[dict, dict, str]:
    """Fingerprints and array prefixes of a sequence's inputs.

    Returns ``(fingerprints, prefixes, problem)``; ``problem`` is empty when
    every input is available.
    """
    params = transform.resolve_params(params) if params is None else params
    fingerprints, prefixes = {}, {}
    for step in transform.input_steps(params):
        if step == RAW_STEP:
            fingerprints[step] = str(sequence["content_hash"])
            prefixes[step] = str(sequence["array_prefix"])
            continue
        key = (sequence["sequence_id"], step)
        if key not in derived.index or derived.loc[key, "status"] != DONE:
            return fingerprints, prefixes, (f"input step {step!r} has not run; "
                                            f"run 'd3dfacs run STORE {step.split('@')[0]}' first")
        row = derived.loc[key]
        fingerprints[step] = str(row["fingerprint"])
        prefixes[step] = str(row["array_path"])
    try:
        extra = transform.extra_inputs(store, sequence, params, derived)
    except ParameterError as error:
        return fingerprints, prefixes, str(error)
    for label, (prefix, fp) in extra.items():
        fingerprints[label] = fp
        prefixes[label] = prefix
    return fingerprints, prefixes, ""


def plan(store, transform: Transform, params: Mapping[str, Any], where=None,
         force: bool = False) -> tuple[list[TaskSpec], RunReport]:
    """Decide which sequences need computing; nothing is written."""
    selection = _select(store, where)
    derived = current_outputs(store)
    frames = store.table("frames")
    frame_lists = frames.sort_values(["sequence_id", "frame"]).groupby("sequence_id")["frame"]
    frame_lists = {k: [int(f) for f in v] for k, v in frame_lists}
    step = transform.step_name(params)
    report = RunReport(step, selected=len(selection))
    tasks = []
    named = store.named_prefixes()
    for sequence in selection.to_dict("records"):
        sequence_id = sequence["sequence_id"]
        fps, prefixes, problem = input_state(store, transform, sequence, derived, params)
        if problem:
            report.blocked[sequence_id] = problem
            continue
        fp = fingerprint(transform.name, transform.version, params, fps)
        key = (sequence_id, step)
        if (not force and key in derived.index and derived.loc[key, "status"] == DONE
                and derived.loc[key, "fingerprint"] == fp):
            report.up_to_date.append(sequence_id)
            continue
        tasks.append(TaskSpec(
            store_url=store.url, storage_options=store.storage_options,
            transform=transform.name, params=dict(params), sequence_id=sequence_id,
            sequence=_plain(sequence), frames=frame_lists.get(sequence_id, []),
            input_prefixes=prefixes, input_fingerprints=fps,
            output_prefix=_output_prefix(store, sequence_id, step, fp, named),
            fingerprint=fp))
    return tasks, report


def _output_prefix(store, sequence_id: str, step: str, fp: str, named: set[str]) -> str:
    """Outputs go under a prefix named by their fingerprint, so a resumed run
    rewrites the same place; a prefix that any catalogue version names (a
    forced recompute, a parameter set back to an older value) gets a fresh
    one: a reader may still be on that version."""
    return store.fresh_array_prefix(sequence_id, step, fp[:16], named=named)


def _plain(row: Mapping[str, Any]) -> dict:
    """A catalogue row with numpy/pandas scalars turned into plain Python."""
    def convert(value):
        if isinstance(value, np.ndarray):
            return value.tolist()
        if isinstance(value, (np.generic,)):
            return value.item()
        if isinstance(value, pd.Timestamp):
            return value.isoformat()
        return value
    return {k: convert(v) for k, v in row.items()}


def _derived_rows(transform: Transform, specs: Mapping[str, TaskSpec],
                  results: Iterable[TaskResult]) -> pd.DataFrame:
    now = pd.Timestamp.now(tz="UTC")
    rows = []
    for result in results:
        spec = specs[result.sequence_id]
        rows.append({
            "sequence_id": result.sequence_id, "step": transform.step_name(spec.params),
            "array_path": result.output_prefix, "fingerprint": result.fingerprint,
            "input_fingerprints": [f"{k}:{v}" for k, v in sorted(spec.input_fingerprints.items())],
            "params_json": json.dumps(spec.params, sort_keys=True),
            "code_version": __version__, "created_at": now,
            "status": result.status, "error": result.error,
            "summary_json": json.dumps(result.summary, sort_keys=True, default=str),
        })
    return pd.DataFrame(rows)


#: Measured core-seconds per frame at the paper's size (1024x1280 UV, ~30K
#: vertices; issue 15's table, main before it), for the executor choice. A
#: frame of another size is scaled by its UV pixels, plus a fixed part.
#: The Step-2 methods measured 0.37-0.93 s; one middle figure serves them all.
_PAPER_FRAME_S = {**dict.fromkeys(STEP2_METHODS, 0.6), RASTERISE: 0.17,
                  REGISTER_GLOBAL: 0.35, SAMPLE_MESHES: 0.12, PROCRUSTES: 0.06}
_PAPER_MPX = 1024 * 1280 / 1e6
#: Per-frame seconds that do not scale with the frame (reads, small arrays).
_FIXED_FRAME_S = 0.005


def frame_seconds(step: str, megapixels: float) -> float:
    """Estimated in-process seconds of one frame of ``step`` at this UV size."""
    per_mpx = _PAPER_FRAME_S.get(step, 0.5) / _PAPER_MPX
    return _FIXED_FRAME_S + per_mpx * megapixels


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
        return Choice(False, 1, "--serial")
    if not tasks:
        return Choice(False, 1, "nothing to compute")
    per_frame = frame_seconds(transform.name, _frame_megapixels(store, tasks))
    return choose([per_frame * max(len(spec.frames), 1) for spec in tasks], workers)


def _executor_iter(tasks: list[TaskSpec], choice: Choice, scheduler: str | None,
                   dask_local: int | None):
    """Yield TaskResults as tasks finish, on the chosen executor."""
    if scheduler or dask_local:
        yield from _dask_iter(tasks, scheduler, dask_local)
    elif not choice.processes:
        for spec in tasks:
            yield execute_task(spec)
    else:
        with ProcessPoolExecutor(max_workers=choice.workers,
                                 mp_context=get_context("spawn")) as pool:
            futures = [pool.submit(execute_task, spec) for spec in tasks]
            for future in as_completed(futures):
                yield future.result()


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
    bar = _progress_bar(len(tasks), transform.name, progress)
    try:
        for result in _executor_iter(tasks, choice, scheduler, dask_local):
            pending.append(result)
            _record(report, result)
            bar.update(1)
            bar.set_postfix_str(f"{report.frames / max(time.perf_counter() - started, 1e-9):.1f} frames/s")
            if time.monotonic() - last_commit >= commit_every_s:
                _commit(store, transform, specs, pending)
                pending, last_commit = [], time.monotonic()
    finally:
        if pending:
            _commit(store, transform, specs, pending)
        bar.close()
    report.seconds = time.perf_counter() - started
    return report


def _record(report: RunReport, result: TaskResult) -> None:
    if result.status == DONE:
        report.computed.append(result.sequence_id)
        report.frames += int(result.summary.get("n_frames", 0))
    else:
        report.failed[result.sequence_id] = result.error.splitlines()[0] if result.error else FAILED


def _commit(store, transform: Transform, specs, results: list[TaskResult]) -> None:
    rows = _derived_rows(transform, specs, results)
    store.replace_derived(rows, message=f"{transform.name}: {len(rows)} sequence(s)")


def run_aggregate(store, transform: AggregateTransform, params: Mapping[str, Any], *,
                  where=None, force: bool = False, progress: bool = True) -> RunReport:
    """Run a selection-wide transform in this process (see :class:`AggregateTransform`)."""
    started = time.perf_counter()
    tasks, report = plan(store, transform, params, where, force=True)
    report.executor = "in process (a selection-wide step)"
    step = transform.step_name(params)
    if not tasks:
        return report
    aggregate_inputs = {spec.sequence_id: fingerprint(transform.name, transform.version, params,
                                                      spec.input_fingerprints)
                        for spec in tasks}
    agg_fp = fingerprint(transform.name, transform.version, params, aggregate_inputs)
    derived = current_outputs(store)
    if not force and (AGGREGATE_ID, step) in derived.index and \
            derived.loc[(AGGREGATE_ID, step), "fingerprint"] == agg_fp and \
            derived.loc[(AGGREGATE_ID, step), "status"] == DONE:
        report.up_to_date = [spec.sequence_id for spec in tasks]
        return report
    named = store.named_prefixes()
    tasks = [TaskSpec(**{**asdict(spec), "fingerprint": agg_fp,
                         "output_prefix": _output_prefix(store, spec.sequence_id, step,
                                                         agg_fp, named)})
             for spec in tasks]
    agg_prefix = f"aggregates/{step}/{agg_fp[:16]}"
    if agg_prefix in named:  # never rewrite what an older catalogue version names
        agg_prefix += f"-{uuid.uuid4().hex[:8]}"
    inputs = [SequenceInputs(store, spec) for spec in tasks]
    sinks = [OutputSink(store, transform, spec) for spec in tasks]
    group = store.begin_prefix(agg_prefix, {"step": step, "fingerprint": agg_fp,
                                            "params": dict(params), "code_version": __version__})
    try:
        summaries, overall = transform.compute_all(store, inputs, sinks, group, params)
        for sink in sinks:
            sink.finish()
        store.finish_prefix(group)
        results = [TaskResult(spec.sequence_id, agg_fp, spec.output_prefix, DONE,
                              summary=summary) for spec, summary in zip(tasks, summaries)]
        status, error = DONE, ""
    except D3dfacsError as exc:
        results, overall, status, error = [], {}, FAILED, str(exc)
    specs = {spec.sequence_id: spec for spec in tasks}
    rows = _derived_rows(transform, specs, results)
    aggregate_row = pd.DataFrame([{
        "sequence_id": AGGREGATE_ID, "step": step, "array_path": agg_prefix,
        "fingerprint": agg_fp,
        "input_fingerprints": [f"{k}:{v}" for k, v in sorted(aggregate_inputs.items())],
        "params_json": json.dumps(dict(params), sort_keys=True), "code_version": __version__,
        "created_at": pd.Timestamp.now(tz="UTC"), "status": status, "error": error,
        "summary_json": json.dumps(overall, sort_keys=True, default=str)}])
    store.replace_derived(pd.concat([rows, aggregate_row], ignore_index=True),
                          message=f"{step}: {len(results)} sequence(s), aggregate")
    for result in results:
        _record(report, result)
    if status == FAILED:
        report.failed[AGGREGATE_ID] = error
    report.seconds = time.perf_counter() - started
    return report


def _progress_bar(total: int, label: str, enabled: bool):
    from tqdm.auto import tqdm
    return tqdm(total=total, desc=label, unit="seq", disable=not enabled or total == 0,
                dynamic_ncols=True)
