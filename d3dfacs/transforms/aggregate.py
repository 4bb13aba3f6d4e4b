"""Running a selection-wide step (:class:`~.base.AggregateTransform`) in this process.

Its per-sequence outputs and its one aggregate output are fingerprinted
together (every selected sequence's inputs), and committed in one catalogue
version with an ``AGGREGATE_ID`` row.
"""
from __future__ import annotations

import json
import logging
import time
import uuid
from dataclasses import asdict
from typing import Any, Mapping

import pandas as pd

from .. import __version__
from ..errors import D3dfacsError
from ..names import DONE, FAILED
from ..runtime.log import describe_writes
from .base import AGGREGATE_ID, AggregateTransform, fingerprint
from .commit import derived_rows
from .execute import SequenceInputs, TaskResult, log_task
from .plan import TaskSpec, fresh_output_prefix, current_outputs, plan
from .report import RunReport, record
from .sink import OutputSink

log = logging.getLogger(__name__)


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
                         "output_prefix": fresh_output_prefix(store, spec.sequence_id, step,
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
        log.info("%s: %d sequence(s), %d frame(s), in process", step, len(tasks),
                 sum(len(spec.frames) for spec in tasks))
        summaries, overall = transform.compute_all(store, inputs, sinks, group, params,
                                                   progress=progress)
        for sink in sinks:
            sink.finish()
        store.finish_prefix(group)
        results = [TaskResult(spec.sequence_id, agg_fp, spec.output_prefix, DONE,
                              summary=summary, reads=list(source.read),
                              writes=dict(sink.written))
                   for spec, summary, source, sink in zip(tasks, summaries, inputs, sinks)]
        for result in results:
            log_task(result, step)
        log.info("%s: wrote %s", step, describe_writes(
            agg_prefix, {name: array.nbytes for name, array in sorted(group.arrays())}))
        status, error = DONE, ""
    except D3dfacsError as exc:
        results, overall, status, error = [], {}, FAILED, str(exc)
    specs = {spec.sequence_id: spec for spec in tasks}
    rows = derived_rows(transform, specs, results)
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
        record(report, result)
    if status == FAILED:
        report.failed[AGGREGATE_ID] = error
    report.seconds = time.perf_counter() - started
    return report
