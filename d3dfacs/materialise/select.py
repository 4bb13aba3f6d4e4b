"""Selection and readiness: the sequences a query picks, and which of the
outputs their stage needs are not up to date.

Checked before anything is written, so a subset that cannot be complete
fails with the list of what is missing (:class:`MissingStepsError`)
instead of leaving a partial folder.
"""
from __future__ import annotations

import pandas as pd

from ..errors import D3dfacsError
from ..names import DONE, MISSING
from .stages import Stage

MISSING_COLUMNS = ["sequence_id", "step", "state", "detail"]


class MissingStepsError(D3dfacsError):
    """The stage needs outputs that have not been computed (or are stale).

    Attributes
    ----------
    missing : pandas.DataFrame
        ``sequence_id``, ``step``, ``state``, ``detail`` of each missing output.
    """

    def __init__(self, message: str, missing: pd.DataFrame):
        self.missing = missing
        super().__init__(message)


def open_parent(store):
    """A Store as given, or the store at a URL opened read-only."""
    from ..store import Store
    if isinstance(store, Store):
        return store
    return Store.open(store, mode="r")


def query_of(where, any_of, none_of, subject) -> dict:
    """The query as ``Store.sequences`` keywords; blank arguments are left out."""
    def text(value):
        if value is None or (isinstance(value, str) and not value.strip()):
            return None
        if isinstance(value, (list, tuple)):
            return [str(v) for v in value]
        return str(value)
    return {k: v for k, v in (("all_of", text(where)), ("any_of", text(any_of)),
                              ("none_of", text(none_of)), ("subject", text(subject)))
            if v is not None}


def missing_outputs(parent, stage: Stage, selection: pd.DataFrame) -> pd.DataFrame:
    """The stage's required outputs that are not ``done`` for the selection."""
    from ..transforms.provenance import status

    ids = list(selection["sequence_id"])
    if not stage.steps:
        return pd.DataFrame(columns=MISSING_COLUMNS)
    states = status(parent, steps=list(stage.steps))
    states = states.set_index(["sequence_id", "step"])
    rows = []
    for step in stage.steps:
        for sequence_id in ids:
            key = (sequence_id, step)
            if key in states.index:
                state, detail = states.loc[key, "state"], states.loc[key, "detail"]
            else:
                state, detail = MISSING, "never computed"
            if state != DONE:
                rows.append({"sequence_id": sequence_id, "step": step, "state": state,
                             "detail": detail or ""})
    return pd.DataFrame(rows, columns=MISSING_COLUMNS)


def missing_message(parent, stage: Stage, missing: pd.DataFrame) -> str:
    lines = [f"{parent.url}: stage {stage.text} needs {len(missing)} output(s) that are not "
             "up to date (run them, or pass --compute / compute=True):"]
    for row in missing.head(20).itertuples():
        lines.append(f"  {row.sequence_id}: {row.step} {row.state}"
                     + (f" ({row.detail})" if row.detail else ""))
    if len(missing) > 20:
        lines.append(f"  ... and {len(missing) - 20} more")
    return "\n".join(lines)


__all__ = ["MissingStepsError", "missing_message", "missing_outputs", "open_parent", "query_of"]
