"""Computing what a stage lacks: the transforms to run, in order, with
``compute=True``.

Its own module because it is the only part of materialising that writes to
the parent store (reopened ``r+`` for the runs).
"""
from __future__ import annotations

import pandas as pd

from .stages import Stage


def compute_plan(parent, stage: Stage, selection: pd.DataFrame) -> list[tuple]:
    """(transform, params, rows) to run, in order, to produce the stage."""
    from ..registration.template import default_template

    if stage.kind == "rasterised":
        return [("rasterise", {}, selection)]
    if stage.kind == "registered":
        return [("rasterise", {}, selection), (stage.method, {}, selection)]
    # Global registration and mesh sampling read the template sequence's
    # outputs too; it is computed, not copied, when outside the selection.
    sequences = parent.table("sequences")
    template = default_template(sequences)
    upstream = selection if template in set(selection["sequence_id"]) else pd.concat(
        [selection, sequences[sequences["sequence_id"] == template]], ignore_index=True)
    method = {"method": stage.method}
    return [("rasterise", {}, upstream), (stage.method, {}, upstream),
            ("register_global", method, upstream), ("sample_meshes", method, selection)]


def compute_missing(parent, stage: Stage, selection: pd.DataFrame, *, executor: str,
                    workers: int, progress: bool) -> list[str]:
    """Run the plan on the parent (reopened writable); one summary line per run."""
    from ..transforms import run

    writable = parent if parent.mode == "r+" else _reopen(parent, "r+")
    lines = []
    for name, params, rows in compute_plan(writable, stage, selection):
        report = run(writable, name, where=rows, params=params, executor=executor,
                     workers=workers, progress=progress)
        lines.append(report.summary_line())
    parent.refresh()
    return lines


def _reopen(store, mode: str):
    from ..store import Store
    return Store.open(store.url, storage_options=store.storage_options or None, mode=mode)


__all__ = ["compute_missing", "compute_plan"]
