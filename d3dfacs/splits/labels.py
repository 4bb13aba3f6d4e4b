"""Labels: which FACS codes become label columns, and the multi-hot
``au_<n>`` / intensity ``int_<n>`` rows of the frames a frame rule keeps.

The label rule of ``schemas/splits.md``: Action Units by default, Action
Descriptors and eye/head codes only on request, visibility and neutral codes
never; several rows of one code (L12 + R12) keep the strongest intensity.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd

from ..errors import ParameterError, SchemaError
from ..facs import vocabulary
from .frames import FrameRule, frame_phases, parse_frames

#: Default ``min_count``: an AU becomes a label when at least this many
#: sequences code it (the literature's usual cut keeps AUs with enough
#: positives to estimate F1; D3DFACS then has ~27 of its 37 codes).
DEFAULT_MIN_COUNT = 5
AD_KINDS = ("AD", "behaviour")
EYE_HEAD_KINDS = ("eye", "head")
NEVER_LABELS = ("visibility", "neutral")


def parse_aus(value) -> tuple[int, ...] | None:
    """``"1,2,4,12"`` (or ``"1+2"``, or a list of ints) -> ``(1, 2, 4, 12)``."""
    if value is None:
        return None
    if isinstance(value, str):
        parts = [p for p in value.replace("+", ",").replace(" ", ",").split(",") if p]
    else:
        parts = list(value)
    try:
        codes = sorted({int(p) for p in parts})
    except (TypeError, ValueError):
        raise ParameterError(f"--aus {value!r}: expected code numbers such as 1,2,4,12") from None
    if not codes:
        raise ParameterError("--aus: no codes given")
    vocab = vocabulary()
    unknown = [c for c in codes if c not in vocab.index]
    if unknown:
        raise ParameterError(f"--aus: {unknown} are not FACS 2002 codes")
    return tuple(codes)


def _allowed_kinds(include_ad: bool, include_eye_head: bool) -> set[str]:
    kinds = {"AU"}
    if include_ad:
        kinds |= set(AD_KINDS)
    if include_eye_head:
        kinds |= set(EYE_HEAD_KINDS)
    return kinds


def select_label_codes(au_codes: pd.DataFrame, aus=None, min_count: int = DEFAULT_MIN_COUNT,
                       include_ad: bool = False, include_eye_head: bool = False) -> tuple[int, ...]:
    """The codes that become label columns.

    Parameters
    ----------
    au_codes : DataFrame
        The store's ``au_codes`` table.
    aus : sequence of int, optional
        Exactly these codes. A code of an excluded kind needs its flag.
    min_count : int
        Without ``aus``: codes coded in at least this many sequences.
    include_ad, include_eye_head : bool
        Admit Action Descriptors (kinds ``AD``, ``behaviour``) and eye/head
        codes; kinds ``visibility`` and ``neutral`` never become labels.

    Raises
    ------
    ParameterError
        An excluded code requested without its flag, or no code left.
    """
    vocab = vocabulary()
    allowed = _allowed_kinds(include_ad, include_eye_head)
    if aus is not None:
        codes = parse_aus(aus)
        for code in codes:
            kind = str(vocab.at[code, "kind"])
            if kind in NEVER_LABELS:
                raise ParameterError(f"--aus: code {code} is a {kind} code, never a label")
            if kind not in allowed:
                flag = "--include-ad" if kind in AD_KINDS else "--include-eye-head"
                raise ParameterError(f"--aus: code {code} is of kind {kind!r}; add {flag}")
        return codes
    if min_count < 1:
        raise ParameterError(f"--min-count {min_count}: must be at least 1")
    per_code = au_codes.drop_duplicates(["sequence_id", "code"]).groupby("code").size()
    kinds = vocab["kind"].reindex(per_code.index).astype(str)
    chosen = per_code[(per_code >= min_count) & kinds.isin(sorted(allowed)).to_numpy()]
    if chosen.empty:
        best = per_code[kinds.isin(sorted(allowed)).to_numpy()].max() if len(per_code) else 0
        raise ParameterError(f"--min-count {min_count}: no code of kinds {sorted(allowed)} "
                             f"occurs in that many sequences (the most is {best or 0}); "
                             "lower --min-count or pass --aus")
    return tuple(int(c) for c in sorted(chosen.index))


def make_labels(store, codes: Sequence[int], frames: "str | FrameRule" = "peak"
                ) -> tuple[pd.DataFrame, list[str]]:
    """One row per selected frame with multi-hot AU and intensity columns.

    Parameters
    ----------
    store : Store
    codes : sequence of int
        Label codes (from :func:`select_label_codes`).
    frames : str or FrameRule
        ``peak``, ``apex:K`` or ``all`` (rules in ``schemas/splits.md``).

    Returns
    -------
    labels : DataFrame
        ``sequence_id, subject, frame, frame_index, phase, weight,
        au_<n>..., int_<n>...``, sorted by subject, sequence_id, frame. The
        ``fold`` column is added by :func:`make_splits`.
    skipped : list of str
        Sequences left out because their peak frame is unknown.
    """
    rule = parse_frames(frames)
    sequences = store.table("sequences").sort_values(["subject", "sequence_id"])
    au_codes = store.table("au_codes")
    table = store.table("frames")
    au_codes = au_codes[au_codes["code"].isin(list(codes))]
    # Several rows of one code (L12 + R12) keep the strongest intensity.
    intensity = au_codes.groupby(["sequence_id", "code"])["intensity_level"].max().to_dict()
    by_sequence = table.groupby("sequence_id", sort=False)
    parts, skipped = [], []
    for row in sequences.itertuples(index=False):
        if pd.isna(row.peak_frame):
            skipped.append(row.sequence_id)
            continue
        try:
            frame_rows = by_sequence.get_group(row.sequence_id).sort_values("frame")
        except KeyError:
            raise SchemaError(f"sequence {row.sequence_id}: no rows in the frames table") from None
        numbers = frame_rows["frame"].to_numpy(np.int64)
        index_of = dict(zip(numbers, frame_rows["frame_index"].to_numpy(np.int64)))
        kept, phase, weight, positive = frame_phases(
            numbers, int(row.peak_frame), int(row.first_frame), int(row.last_frame), rule)
        if len(kept) == 0:
            skipped.append(row.sequence_id)
            continue
        part = {"sequence_id": row.sequence_id, "subject": row.subject,
                "frame": kept.astype(np.int32),
                "frame_index": np.array([index_of[n] for n in kept], dtype=np.int32),
                "phase": phase, "weight": weight}
        for code in codes:
            level = intensity.get((row.sequence_id, code))
            on = positive & (level is not None)
            part[f"au_{code}"] = on.astype(np.int8)
            part[f"int_{code}"] = np.where(on, int(level or 0), 0).astype(np.int8)
        parts.append(pd.DataFrame(part))
    columns = (["sequence_id", "subject", "frame", "frame_index", "phase", "weight"]
               + [f"au_{c}" for c in codes] + [f"int_{c}" for c in codes])
    if not parts:
        raise ParameterError("no labelled frames: every sequence lacks a known peak frame")
    labels = pd.concat(parts, ignore_index=True)[columns]
    labels = labels.sort_values(["subject", "sequence_id", "frame"], kind="stable")
    return labels.reset_index(drop=True), skipped


__all__ = ["AD_KINDS", "DEFAULT_MIN_COUNT", "EYE_HEAD_KINDS", "NEVER_LABELS", "make_labels",
           "parse_aus", "select_label_codes"]
