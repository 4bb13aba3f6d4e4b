"""What to copy: the array prefixes of a selection at a stage, and the
``derived`` rows that go with them.

Both writers (a store, plain files) work from this one plan, so a subset
holds the same outputs whatever its format.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from ..names import DONE, RAW as RAW_STEP
from .stages import Stage


@dataclass
class Item:
    """One array prefix to copy: a sequence's output of one step."""

    sequence_id: str
    step: str
    prefix: str


def plan_items(parent, stage: Stage, selection: pd.DataFrame) -> tuple[list[Item], pa.Table]:
    """The prefixes to copy, per sequence, and the ``derived`` rows that go with them."""
    derived = parent.arrow_table("derived")
    ids = list(selection["sequence_id"])
    steps = list(stage.steps) + list(stage.optional_steps)
    keep = pc.and_(pc.is_in(derived["sequence_id"], value_set=pa.array(ids, pa.string())),
                   pc.is_in(derived["step"], value_set=pa.array(steps, pa.string())))
    keep = pc.and_(keep, pc.equal(derived["status"], DONE))
    rows = derived.filter(keep)
    by_key = {(r["sequence_id"], r["step"]): r["array_path"] for r in rows.to_pylist()}
    items = []
    for sequence in selection.itertuples():
        if stage.raw:
            items.append(Item(sequence.sequence_id, RAW_STEP, str(sequence.array_prefix)))
        for step in steps:
            prefix = by_key.get((sequence.sequence_id, step))
            if prefix:
                items.append(Item(sequence.sequence_id, step, prefix))
    # A selection-wide output (the Procrustes mean) goes with its per-sequence rows.
    present = {step for _, step in by_key}
    aggregate = derived.filter(pc.and_(pc.equal(derived["sequence_id"], "*"),
                                       pc.is_in(derived["step"], value_set=pa.array(
                                           sorted(present & set(stage.optional_steps)),
                                           pa.string()))))
    aggregate = aggregate.filter(pc.equal(aggregate["status"], DONE))
    for row in aggregate.to_pylist():
        items.append(Item("*", row["step"], row["array_path"]))
    return items, pa.concat_tables([rows, aggregate])


def by_sequence(items: Sequence[Item]) -> dict[str, list[Item]]:
    """Plan items grouped by sequence id, in plan order."""
    groups: dict[str, list[Item]] = {}
    for item in items:
        groups.setdefault(item.sequence_id, []).append(item)
    return groups


def byte_bar(total: int, label: str, enabled: bool):
    """A bar counting the bytes (of ``total``) a writer has written."""
    from ..runtime.progress import progress_bar
    return progress_bar(label, total=total, unit="B", enabled=enabled, unit_scale=True,
                        unit_divisor=1024)


__all__ = ["Item", "by_sequence", "byte_bar", "plan_items"]
