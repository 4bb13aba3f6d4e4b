"""Where derived arrays came from: per-step status and lineage chains."""
from __future__ import annotations

import json

import pandas as pd


from ..errors import D3dfacsError, ParameterError
from ..names import DONE, FAILED, MISSING, STALE, stage_name
from .base import RAW_STEP, AggregateTransform, fingerprint
from .plan import current_outputs, input_state


def status(store, steps: list[str] | None = None) -> pd.DataFrame:
    """Per step and sequence: ``done``, ``stale``, ``missing`` or ``failed``.

    An output is stale when the fingerprints of its inputs changed since it
    was computed (an input was re-ingested or recomputed with other
    parameters); missing when it has never been computed (``detail`` says
    when an input step is missing too).

    Returns
    -------
    pandas.DataFrame
        Columns ``step``, ``sequence_id``, ``state``, ``detail``,
        ``fingerprint``, ``created_at``.
    """
    from . import available, get_transform

    sequences = store.table("sequences")
    derived = current_outputs(store)
    _check_steps(steps, derived)
    rows = []
    for name in available():
        transform = get_transform(name)
        for step in _catalogued_steps(transform, derived):
            if steps and step not in steps and name not in steps:
                continue
            for sequence in sequences.to_dict("records"):
                rows.append(_state(store, transform, step, sequence, derived))
    return pd.DataFrame(rows, columns=["step", "sequence_id", "state", "detail",
                                       "fingerprint", "created_at"])


def _check_steps(steps, derived) -> None:
    """Refuse a step that is neither a transform nor a catalogued step, rather
    than answer an empty table as if it were all done."""
    from . import available, get_transform
    known = set(available()) | set(derived["step"])
    for name in available():
        known.update(_catalogued_steps(get_transform(name), derived))
    # A named output step ("meshes_lk", "model_default") is a step before it is catalogued.
    unknown = [s for s in steps or () if s not in known and stage_name(s) == s]
    if unknown:
        raise ParameterError(f"step {unknown[0]!r}: no such step in this store; steps: "
                             f"{', '.join(sorted(known))}")


def _catalogued_steps(transform, derived) -> list[str]:
    """A transform's step names: its own, or those it catalogued under names
    made from its parameters (one per model, for ``build_model``)."""
    prefix = transform.extra.get("step_prefix")
    if not prefix:
        return [transform.name]
    found = sorted({s for s in derived["step"] if s.startswith(prefix)})
    return found or [transform.name]


def _state(store, transform, step, sequence, derived) -> dict:
    """State of one output, judged against the parameters it was made with."""
    key = (sequence["sequence_id"], step)
    row = {"step": step, "sequence_id": sequence["sequence_id"],
           "fingerprint": "", "created_at": pd.NaT}
    if key not in derived.index:
        _, _, problem = input_state(store, transform, sequence, derived)
        return {**row, "state": MISSING, "detail": problem}
    record = derived.loc[key]
    params = transform.resolve_params(json.loads(record["params_json"] or "{}"))
    fps, _, problem = input_state(store, transform, sequence, derived, params)
    row.update(fingerprint=record["fingerprint"], created_at=record["created_at"])
    if record["status"] == FAILED:
        return {**row, "state": FAILED, "detail": str(record["error"]).splitlines()[0]}
    recorded = sorted(record["input_fingerprints"])
    current = sorted(f"{k}:{v}" for k, v in fps.items())
    if problem or recorded != current:
        changed = sorted({r.split(":")[0] for r in set(recorded) ^ set(current)})
        return {**row, "state": STALE,
                "detail": problem or f"input changed: {', '.join(changed)}"}
    if not isinstance(transform, AggregateTransform) and record["fingerprint"] != fingerprint(
            transform.name, transform.version, params, fps):
        # The same inputs and parameters, but the step's code (its version)
        # changed since: 'd3dfacs run' recomputes it.
        return {**row, "state": STALE,
                "detail": f"made by an earlier version of {transform.name} "
                          f"(now version {transform.version})"}
    return {**row, "state": DONE, "detail": ""}


def lineage(store, array_path: str) -> list[dict]:
    """The chain from a derived array back to the raw files.

    Parameters
    ----------
    array_path : str
        A derived array's path (``sequences/Joe/1+2/rasterise/<key>/image3d``)
        or its prefix, as listed by ``d3dfacs status``.

    Returns
    -------
    list of dict
        One entry per step, newest first, ending with the raw entry that
        lists the sequence's source files and their checksums.
    """
    derived = store.table("derived")
    path = array_path.strip("/")
    match = derived[derived["array_path"].map(lambda p: path == p or path.startswith(p + "/"))]
    if match.empty:
        raise D3dfacsError(f"no derived output contains {array_path!r}; "
                           "see 'd3dfacs status' for the current outputs")
    chain, raw = [], None
    record = match.iloc[0]
    while True:
        chain.append({
            "step": record["step"], "sequence_id": record["sequence_id"],
            "array_path": record["array_path"], "fingerprint": record["fingerprint"],
            "params": json.loads(record["params_json"] or "{}"),
            "code_version": record["code_version"], "created_at": str(record["created_at"]),
        })
        inputs = dict(item.split(":", 1) for item in record["input_fingerprints"])
        raw = raw or inputs.get(RAW_STEP)
        # follow this sequence's own inputs (a template is another sequence's,
        # so is register_global's subject_template)
        upstream = [(s, fp) for s, fp in sorted(inputs.items())
                    if s not in (RAW_STEP, "template", "subject_template")]
        if not upstream:
            break
        step, fp = upstream[0]
        found = derived[(derived["fingerprint"] == fp) & (derived["step"] == step)]
        if found.empty:
            chain.append({"step": step, "sequence_id": record["sequence_id"],
                          "fingerprint": fp, "missing": True})
            return chain
        # a selection-wide step gives every sequence the same fingerprint:
        # follow this sequence's own row
        same = found[found["sequence_id"] == record["sequence_id"]]
        record = (same if len(same) else found).iloc[0]
    if raw:
        chain.append(_raw_entry(store, record["sequence_id"], raw))
    return chain


def _raw_entry(store, sequence_id: str, content_hash: str) -> dict:
    sequences = store.table("sequences").set_index("sequence_id")
    frames = store.table("frames")
    frames = frames[frames["sequence_id"] == sequence_id].sort_values("frame")
    current = sequences.loc[sequence_id] if sequence_id in sequences.index else None
    sources = [c for c in ("obj_path", "bmp_path", "ply_path") if c in frames.columns]
    return {
        "step": RAW_STEP, "sequence_id": sequence_id, "fingerprint": content_hash,
        "array_path": None if current is None else current["array_prefix"],
        "current": current is not None and current["content_hash"] == content_hash,
        "files": frames[["frame", *sources]].to_dict("records"),
    }
