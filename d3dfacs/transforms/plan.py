"""Planning a run: which sequences a transform must compute, and each task's spec.

Nothing is written. A sequence is up to date when its ``derived`` row is
done with the fingerprint this run would give it (the step's name, version,
parameters and its inputs' fingerprints); it is blocked when an input step
has not run; every other selected sequence becomes a :class:`TaskSpec`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
import pandas as pd

from ..errors import ParameterError
from ..names import DONE
from .base import RAW_STEP, Transform, fingerprint
from .report import RunReport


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
            output_prefix=fresh_output_prefix(store, sequence_id, step, fp, named),
            fingerprint=fp))
    return tasks, report


def fresh_output_prefix(store, sequence_id: str, step: str, fp: str, named: set[str]) -> str:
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
