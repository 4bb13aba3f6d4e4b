"""Committing results: a batch of task results becomes ``derived`` rows.

Only the coordinator (the process that called :func:`~.runner.run`) writes
the catalogue; an output becomes visible when its row enters the
``derived`` table, after the task that wrote it has returned, so a killed
task leaves only unreferenced arrays, never a half-written visible one.
"""
from __future__ import annotations

import json
from typing import Iterable, Mapping

import pandas as pd

from .. import __version__
from .base import Transform
from .execute import TaskResult
from .plan import TaskSpec


def derived_rows(transform: Transform, specs: Mapping[str, TaskSpec],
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


def commit(store, transform: Transform, specs, results: list[TaskResult]) -> None:
    rows = derived_rows(transform, specs, results)
    store.replace_derived(rows, message=f"{transform.name}: {len(rows)} sequence(s)")
