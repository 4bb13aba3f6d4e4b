"""Committing finished sequences to the catalogue, in batches.

Only the coordinator commits: a batch of task results replaces the rows of
the sequences it touched (and their ``ingest_errors``) and the merged
subjects table in one catalogue version; a rerun over unchanged files makes
no new version.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from ..store import Store
from ..store import schema as catalogue
from .subjects import _subjects_table
from .task import SequenceResult


@dataclass
class _Batch:
    sequences: list[dict] = field(default_factory=list)
    frames: list[dict] = field(default_factory=list)
    au_codes: list[dict] = field(default_factory=list)
    annotations: list[dict] = field(default_factory=list)
    errors: list[dict] = field(default_factory=list)
    touched: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    clear_global: bool = False

    def add(self, result: SequenceResult) -> None:
        self.errors += result.errors
        if result.status == "unchanged":
            # Its rows stay; only its warnings are rewritten (same content).
            self.unchanged.append(result.sequence_id)
            return
        self.touched.append(result.sequence_id)
        if result.status == "ingested":
            self.sequences.append(result.sequence)
            self.frames += result.frames
            self.au_codes += result.au_codes
            self.annotations += result.annotations


def _commit(store: Store, batch: _Batch, subject_info: pd.DataFrame, view: pd.DataFrame,
            final: bool = False) -> int | None:
    if not batch.touched and not batch.unchanged and not batch.clear_global and not final:
        return None
    touched = sorted(set(batch.touched))
    by_id = ("sequence_id", touched)
    # conform gives an empty list the table's exact (empty) schema
    updates = {name: catalogue.conform(name, rows) for name, rows in (
        ("sequences", batch.sequences), ("frames", batch.frames), ("au_codes", batch.au_codes),
        ("annotations", batch.annotations), ("ingest_errors", batch.errors))}
    updates["subjects"] = _subjects_table(subject_info, view, store.table("subjects"))
    # typed, so that an empty batch filters on an empty string set, not a null one
    error_filter = pc.field("sequence_id").isin(
        pa.array(sorted(set(touched) | set(batch.unchanged)), type=pa.string()))
    if batch.clear_global:
        error_filter = error_filter | pc.field("sequence_id").is_null()
    where = {"sequences": by_id, "frames": by_id, "au_codes": by_id, "annotations": by_id,
             "ingest_errors": error_filter}
    if not touched:
        for name in ("sequences", "frames", "au_codes", "annotations"):
            del updates[name]
        if _same_rows(store.refresh().arrow_table("ingest_errors").filter(error_filter),
                      updates["ingest_errors"]) and _same_rows(
                store.arrow_table("subjects"), catalogue.conform("subjects", updates["subjects"])):
            return None  # a rerun over unchanged files: no new catalogue version
    message = f"ingest: {len(batch.sequences)} sequence(s), {len(touched) - len(batch.sequences)} quarantined"
    return store.commit(updates, replace_rows_where=where, message=message)


def _same_rows(current: "pa.Table", new: "pa.Table") -> bool:
    """Equal as sets of rows, ignoring timestamps."""
    drop = [c for c in ("at", "ingested_at") if c in current.column_names]
    a = current.drop_columns(drop).to_pandas()
    b = new.drop_columns(drop).to_pandas()
    if len(a) != len(b):
        return False
    key = list(a.columns)
    a = a.astype(str).sort_values(key).reset_index(drop=True)
    b = b.astype(str).sort_values(key).reset_index(drop=True)
    return a.equals(b)
