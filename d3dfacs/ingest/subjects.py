"""The subjects table: read from ``RAW/subjects.csv`` (else the packaged
table) and merged into the store's, so that a second ingest keeps every
subject's values and id."""
from __future__ import annotations

import csv
import io
from importlib import resources
from pathlib import Path

import pandas as pd

from .paths import escapes
from .problems import _error_row


#: Where subjects come from when a RAW has no ``subjects.csv``.
PACKAGED_SUBJECTS = "d3dfacs.catalog/d3dfacs_subjects.csv"
SUBJECT_FIELDS = ("facs_expert", "sex", "age")


def read_subjects(raw: Path) -> tuple[pd.DataFrame, list[dict]]:
    """``RAW/subjects.csv`` (``subject,facs_expert,sex,age``), else the packaged table.

    Returns
    -------
    (DataFrame[subject, facs_expert, sex, age], list of ingest_errors rows)
    """
    path = raw / "subjects.csv"
    errors: list[dict] = []
    linked_out = escapes(path, raw) if path.exists() else None
    if linked_out is not None:
        errors.append(_error_row(f"links outside the RAW tree (to {linked_out}); not read, "
                                 "using the packaged table", "subjects", path="subjects.csv"))
    text = None
    if path.exists() and linked_out is None:
        data = path.read_bytes()
        try:
            source, text = "subjects.csv", data.decode("utf-8-sig")
        except UnicodeDecodeError as error:
            errors.append(_error_row(f"not UTF-8 (byte 0x{data[error.start]:02x}); not read, "
                                     "using the packaged table; save it as UTF-8", "subjects",
                                     path="subjects.csv", byte=error.start))
    if text is None:
        source = PACKAGED_SUBJECTS
        text = resources.files("d3dfacs.catalog").joinpath("d3dfacs_subjects.csv").read_text()
    rows = []
    reader = csv.DictReader(io.StringIO(text))
    if not reader.fieldnames or "subject" not in reader.fieldnames:
        errors.append(_error_row("no 'subject' column in the header", "subjects", path=source, line=1))
        frame = pd.DataFrame(columns=["subject", "facs_expert", "sex", "age"])
        frame.attrs["source"] = source
        return frame, errors
    for line, record in enumerate(reader, start=2):
        name = (record.get("subject") or "").strip()
        if not name:
            errors.append(_error_row("empty subject name", "subjects", path=source, line=line))
            continue
        expert_text = (record.get("facs_expert") or "").strip().lower()
        expert = {"true": True, "1": True, "yes": True, "false": False, "0": False,
                  "no": False, "": None}.get(expert_text, "bad")
        if expert == "bad":
            errors.append(_error_row(f"facs_expert {record.get('facs_expert')!r} is not "
                                     "true/false", "subjects", path=source, line=line))
            expert = None
        age_text = (record.get("age") or "").strip()
        age = None
        if age_text:
            if age_text.isdigit():
                age = int(age_text)
            else:
                errors.append(_error_row(f"age {age_text!r} is not a whole number",
                                         "subjects", path=source, line=line))
        rows.append({"subject": name, "facs_expert": expert,
                     "sex": (record.get("sex") or "").strip() or None, "age": age})
    frame = pd.DataFrame(rows, columns=["subject", "facs_expert", "sex", "age"])
    frame.attrs["source"] = source  # the packaged table only fills gaps (_subjects_table)
    return frame, errors


def _subjects_table(info: pd.DataFrame, view: pd.DataFrame,
                    current: pd.DataFrame | None = None) -> pd.DataFrame:
    """The subjects table after this ingest, merged into the store's ``current`` one.

    Every subject the store has, this RAW's subject table names, or a
    catalogued sequence belongs to gets a row. The facs_expert/sex/age of a
    subject that this RAW's own ``subjects.csv`` lists are taken from it;
    the packaged table (a RAW without ``subjects.csv``) only fills values
    the store does not have; every other row keeps its values and its
    ``subject_id`` (issue 26: a second RAW once set other subjects' to
    null). New subjects get the next ids, in name order. ``n_sequences`` and
    ``n_frames`` are counted from ``view`` (every catalogued sequence).
    """
    fields = list(SUBJECT_FIELDS)
    if current is None or current.empty:
        current = pd.DataFrame(columns=["subject_id", "subject", *fields])
    current = current.drop_duplicates("subject", keep="last").set_index("subject")
    only_gaps = info.attrs.get("source") == PACKAGED_SUBJECTS
    info = info.drop_duplicates("subject", keep="last").set_index("subject")
    names = sorted(set(current.index) | set(info.index) | set(view["subject"]))
    counts = view.groupby("subject")["n_frames"].agg(["count", "sum"])
    ids = {name: int(current.at[name, "subject_id"]) for name in current.index
           if pd.notna(current.at[name, "subject_id"])}
    next_id = max(ids.values(), default=-1) + 1
    rows = []
    for name in names:
        if name not in ids:
            ids[name], next_id = next_id, next_id + 1
        values = {f: _value(current, name, f) for f in fields}
        if name in info.index:
            given = {f: _value(info, name, f) for f in fields}
            values = ({f: given[f] if values[f] is None else values[f] for f in fields}
                      if only_gaps else given)
        rows.append({
            "subject_id": ids[name], "subject": name, **values,
            "n_sequences": int(counts.at[name, "count"]) if name in counts.index else 0,
            "n_frames": int(counts.at[name, "sum"]) if name in counts.index else 0})
    frame = pd.DataFrame(rows, columns=["subject_id", "subject", *fields,
                                        "n_sequences", "n_frames"])
    frame = frame.sort_values("subject_id", kind="stable").reset_index(drop=True)
    for column in fields:
        frame[column] = frame[column].astype(object).where(frame[column].notna(), None)
    return frame


def _value(table: pd.DataFrame, name: str, column: str):
    """``table.at[name, column]``, None where missing or null."""
    if name not in table.index or column not in table.columns:
        return None
    value = table.at[name, column]
    return None if pd.isna(value) else (value.item() if hasattr(value, "item") else value)
