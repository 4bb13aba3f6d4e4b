"""Subject-exclusive train/test splits for AU recognition, their labels and a loader.

:func:`make_splits` turns a store into a folder a learner opens directly::

    DIR/splits.parquet     subject, fold, split (train/test): one row per subject and fold
    DIR/labels.parquet     one row per frame: ids, fold, phase, weight, au_<n>, int_<n>
    DIR/features.npy       (rows, d) float32, aligned with labels (vector sources)
    DIR/features.parquet   array_path, frame_index per row (mesh/texture sources)
    DIR/splits.json        machine-readable settings (label columns, features, store)
    DIR/README.md          command, store fingerprint, protocol, AU counts per fold, SHA-256s

and :func:`load` / :func:`iter_batches` read it back as numpy arrays. The
protocols, the label rule and the fold-balancing greedy are documented in
``schemas/splits.md``; in short:

* ``loso``: one fold per subject (subjects in name order).
* ``kfold:K``: K subject-exclusive folds balanced on AU counts by a greedy.
* ``holdout:F``: one split with about a fraction ``F`` of the frames in test.
* ``fixed``: the user's ``subject,fold`` CSV.

Every split is checked for subject exclusivity after it is written (read
back from ``splits.parquet`` and ``labels.parquet``).
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import shlex
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import InputError, ParameterError, SchemaError, StoreError
from ..facs import vocabulary
from .features import FeatureSource, parse_feature_source
from .read import FORMAT, FORMAT_VERSION, check_splits
from ..materialise.subset import sha256_file
from ..runtime.outdir import check_out, staged_out

#: Default ``min_count``: an AU becomes a label when at least this many
#: sequences code it (the literature's usual cut keeps AUs with enough
#: positives to estimate F1; D3DFACS then has ~27 of its 37 codes).
DEFAULT_MIN_COUNT = 5
#: ``--frames all``: half-width (frames) of the apex window around the peak.
DEFAULT_APEX_HALF_WIDTH = 3
#: ``--frames all``: the first this fraction of the frames before the peak are
#: neutral (the corpus's sequences start at a neutral face).
NEUTRAL_FRACTION = 0.2
LABEL_ROW_GROUP = 8192
AD_KINDS = ("AD", "behaviour")
EYE_HEAD_KINDS = ("eye", "head")
NEVER_LABELS = ("visibility", "neutral")
FILES = ("splits.parquet", "labels.parquet", "features.npy", "features.parquet",
         "splits.json")


# -- parsing arguments ---------------------------------------------------------

@dataclass(frozen=True)
class Protocol:
    """A parsed ``--protocol`` (or ``fixed`` for a ``--fixed`` table)."""

    kind: str
    k: int = 0
    fraction: float = 0.0

    def __str__(self) -> str:
        if self.kind == "kfold":
            return f"kfold:{self.k}"
        if self.kind == "holdout":
            return f"holdout:{self.fraction:g}"
        return self.kind


def parse_protocol(text: "str | Protocol") -> Protocol:
    """``"loso"``, ``"kfold:5"``, ``"holdout:0.3"`` or ``"fixed"``.

    Raises
    ------
    ParameterError
        Unknown protocol, K not an integer >= 2, a fraction outside (0, 1).
    """
    if isinstance(text, Protocol):
        return text
    kind, sep, value = str(text).strip().partition(":")
    if kind in ("loso", "fixed") and not sep:
        return Protocol(kind)
    if kind == "kfold" and sep:
        try:
            k = int(value)
        except ValueError:
            raise ParameterError(f"protocol {text!r}: K must be an integer, e.g. kfold:5") from None
        if k < 2:
            raise ParameterError(f"protocol {text!r}: K must be at least 2")
        return Protocol("kfold", k=k)
    if kind == "holdout" and sep:
        try:
            fraction = float(value)
        except ValueError:
            raise ParameterError(f"protocol {text!r}: the test fraction must be a number, "
                                 "e.g. holdout:0.3") from None
        if not 0.0 < fraction < 1.0:
            raise ParameterError(f"protocol {text!r}: the test fraction {fraction:g} is "
                                 "outside (0, 1)")
        return Protocol("holdout", fraction=fraction)
    raise ParameterError(f"protocol {text!r}: use loso, kfold:K, holdout:FRACTION or "
                         "--fixed FILE")


@dataclass(frozen=True)
class FrameRule:
    """A parsed ``--frames``: ``peak``, ``apex:K``, ``all`` or ``all:K``."""

    kind: str
    k: int = 0

    def __str__(self) -> str:
        if self.kind == "apex" or (self.kind == "all" and self.k != DEFAULT_APEX_HALF_WIDTH):
            return f"{self.kind}:{self.k}"
        return self.kind


def parse_frames(text: "str | FrameRule") -> FrameRule:
    """Parse ``--frames`` (see ``schemas/splits.md`` for the rules)."""
    if isinstance(text, FrameRule):
        return text
    kind, sep, value = str(text).strip().partition(":")
    if kind == "peak" and not sep:
        return FrameRule("peak")
    if kind in ("apex", "all") and (sep or kind == "all"):
        k = DEFAULT_APEX_HALF_WIDTH
        if sep:
            try:
                k = int(value)
            except ValueError:
                k = -1
            if k < 0:
                raise ParameterError(f"--frames {text!r}: K must be an integer >= 0")
        return FrameRule(kind, k)
    raise ParameterError(f"--frames {text!r}: use peak, apex:K or all (all:K sets the "
                         "apex half-width)")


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


def read_fixed(path: "str | os.PathLike") -> dict[str, int]:
    """Read a ``subject,fold`` CSV (as BP4D and DISFA publish their folds).

    Folds are integers >= 0; ``-1`` means "always in train, never tested".

    Raises
    ------
    InputError
        Naming the file and line: no ``subject,fold`` header, a fold that is
        not an integer, a subject listed twice, an empty subject.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as error:
        raise InputError(f"cannot read the fixed folds file: {error.strerror}", path) from None
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None or [h.strip().lower() for h in header[:2]] != ["subject", "fold"]:
        raise InputError("expected a header 'subject,fold'", path, line=1)
    folds: dict[str, int] = {}
    for number, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) < 2 or not row[0].strip():
            raise InputError("expected 'subject,fold'", path, line=number)
        subject, fold = row[0].strip(), row[1].strip()
        try:
            value = int(fold)
        except ValueError:
            raise InputError(f"fold {fold!r} of {subject!r} is not an integer", path,
                             line=number) from None
        if value < -1:
            raise InputError(f"fold {value} of {subject!r}: folds are >= 0 (-1 = always train)",
                             path, line=number)
        if subject in folds:
            raise InputError(f"subject {subject!r} is listed twice", path, line=number)
        folds[subject] = value
    if not folds:
        raise InputError("no subject rows", path)
    return folds


# -- labels --------------------------------------------------------------------

def store_fingerprint(store) -> str:
    """SHA-256 over the catalogue's table checksums (``name sha256`` lines).

    Two stores (or versions) with the same table bytes have the same
    fingerprint, whatever their URL or version number.
    """
    tables = store.manifest["tables"]
    text = "".join(f"{name} {tables[name]['sha256']}\n" for name in sorted(tables))
    return hashlib.sha256(text.encode()).hexdigest()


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


def _frame_phases(frames: np.ndarray, peak: int, first: int, last: int,
                  rule: FrameRule) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which frames a sequence contributes, their phase, weight and positivity."""
    distance = frames - peak
    if rule.kind == "peak":
        keep = distance == 0
    elif rule.kind == "apex":
        keep = np.abs(distance) <= rule.k
    else:
        keep = np.ones(len(frames), dtype=bool)
    frames, distance = frames[keep], distance[keep]
    phase = np.full(len(frames), "apex", dtype=object)
    weight = np.ones(len(frames), dtype=np.float32)
    positive = np.ones(len(frames), dtype=bool)
    if rule.kind == "all":
        k = rule.k
        neutral_from = (1.0 - NEUTRAL_FRACTION) * (peak - first)  # distance before the peak
        before = distance < -k
        neutral = before & (-distance >= neutral_from)
        onset = before & ~neutral
        offset = distance > k
        phase[neutral], phase[onset], phase[offset] = "neutral", "onset", "offset"
        positive[neutral] = False
        span_on = max(neutral_from - k, 1.0)
        weight[onset] = np.clip(1.0 - (-distance[onset] - k) / span_on, 0.0, 1.0)
        span_off = max(float(last - peak) - k + 1.0, 1.0)
        weight[offset] = np.clip(1.0 - (distance[offset] - k) / span_off, 0.0, 1.0)
    return frames, phase, weight, positive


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
        kept, phase, weight, positive = _frame_phases(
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


# -- fold assignment -------------------------------------------------------------

def subject_counts(labels: pd.DataFrame, codes: Sequence[int]) -> pd.DataFrame:
    """Positive label rows per subject (index) and AU (columns ``au_<n>``), plus ``rows``."""
    columns = [f"au_{c}" for c in codes]
    counts = labels.groupby("subject", sort=True)[columns].sum().astype(np.int64)
    counts["rows"] = labels.groupby("subject", sort=True).size()
    return counts


def fold_cost(counts: np.ndarray, assignment: np.ndarray, k: int) -> float:
    """Sum over folds and AUs of (fold count - total / K)^2.

    Parameters
    ----------
    counts : (subjects, aus) array
    assignment : (subjects,) int array of folds 0..K-1
    k : int
    """
    loads = np.zeros((k, counts.shape[1]))
    np.add.at(loads, assignment, counts)
    target = counts.sum(axis=0) / k
    return float(((loads - target) ** 2).sum())


def greedy_folds(counts: pd.DataFrame, k: int, improve: bool = True) -> dict[str, int]:
    """Balance AU counts over K subject-exclusive folds (deterministic greedy).

    Subjects are taken by total positive labels, descending (ties by name);
    each goes to the fold whose squared deviation from the per-fold target
    (total / K per AU) grows least (ties: lowest fold). While folds are
    empty and only as many subjects remain as there are empty folds, only an
    empty fold may be chosen, so no fold ends up without test subjects.
    With ``improve``, a local search follows: the single move of a subject
    to another fold, or swap of two subjects, that lowers
    :func:`fold_cost` most is applied, until none does (no fold is emptied).

    Parameters
    ----------
    counts : DataFrame
        From :func:`subject_counts` (columns ``au_<n>``; ``rows`` ignored).
    k : int
    improve : bool

    Returns
    -------
    dict of subject -> fold
    """
    au = counts[[c for c in counts.columns if c.startswith("au_")]]
    values = au.to_numpy(np.float64)
    target = values.sum(axis=0) / k
    totals = values.sum(axis=1)
    order = sorted(range(len(au)), key=lambda i: (-totals[i], au.index[i]))
    loads = np.zeros((k, values.shape[1]))
    members = np.zeros(k, dtype=np.int64)
    fold_of = np.zeros(len(au), dtype=np.int64)
    for position, i in enumerate(order):
        remaining = len(order) - position
        empty = np.flatnonzero(members == 0)
        candidates = empty if len(empty) >= remaining else np.arange(k)
        before = ((loads[candidates] - target) ** 2).sum(axis=1)
        after = ((loads[candidates] + values[i] - target) ** 2).sum(axis=1)
        fold = int(candidates[int(np.argmin(after - before))])
        loads[fold] += values[i]
        members[fold] += 1
        fold_of[i] = fold
    if improve:
        fold_of = _improve_folds(values, fold_of, k, order)
    return {str(au.index[i]): int(fold_of[i]) for i in range(len(au))}


def _improve_folds(values: np.ndarray, fold_of: np.ndarray, k: int,
                   order: Sequence[int]) -> np.ndarray:
    """Steepest-descent moves and swaps on :func:`fold_cost` (deterministic)."""
    fold_of = fold_of.copy()
    cost = fold_cost(values, fold_of, k)
    for _ in range(10 * len(fold_of) ** 2):  # each step lowers the cost; a safe cap
        best, best_change = cost - 1e-9, None
        sizes = np.bincount(fold_of, minlength=k)
        for i in order:
            for fold in range(k):
                if fold == fold_of[i]:
                    continue
                if sizes[fold_of[i]] > 1:
                    trial = fold_of.copy()
                    trial[i] = fold
                    c = fold_cost(values, trial, k)
                    if c < best:
                        best, best_change = c, trial
                for j in order:
                    if fold_of[j] == fold and j > i:
                        trial = fold_of.copy()
                        trial[i], trial[j] = fold_of[j], fold_of[i]
                        c = fold_cost(values, trial, k)
                        if c < best:
                            best, best_change = c, trial
        if best_change is None:
            break
        fold_of, cost = best_change, best
    return fold_of


def round_robin_folds(subjects: Sequence[str], k: int) -> dict[str, int]:
    """The naive assignment: subjects in name order to folds 0, 1, ..., K-1, 0, ..."""
    return {s: i % k for i, s in enumerate(sorted(subjects))}


def holdout_folds(counts: pd.DataFrame, fraction: float, seed: int) -> dict[str, int]:
    """Choose test subjects for a holdout of about ``fraction`` of the rows.

    Subjects are visited in a seeded random order; each joins the test set
    if that brings the test row count closer to ``fraction * rows``. At
    least one subject is tested and at least one trains. Test subjects get
    fold 0, the others -1 (never tested).
    """
    subjects = list(counts.index)
    if len(subjects) < 2:
        raise ParameterError(f"holdout needs at least 2 subjects with labelled frames; the "
                             f"store has {len(subjects)}")
    rows = counts["rows"].to_numpy(np.int64)
    target = fraction * rows.sum()
    order = np.random.default_rng(seed).permutation(len(subjects))
    test: list[int] = []
    total = 0
    for i in order:
        if len(test) == len(subjects) - 1:
            break
        if abs(total + rows[i] - target) < abs(total - target):
            test.append(int(i))
            total += rows[i]
    if not test:
        test = [int(order[0])]
    return {s: (0 if i in test else -1) for i, s in enumerate(subjects)}


def assign_folds(protocol: Protocol, counts: pd.DataFrame, *, fixed: dict | None = None,
                 known_subjects: Sequence[str] = (), seed: int = 0) -> dict[str, int]:
    """Subject -> test fold (-1: never tested) for a protocol.

    Raises
    ------
    ParameterError
        K greater than the number of subjects, a fixed table missing a
        subject or naming one the store does not have.
    """
    subjects = list(counts.index)
    if protocol.kind == "loso":
        if len(subjects) < 2:
            raise ParameterError(f"loso needs at least 2 subjects; the store has {len(subjects)}")
        return {s: i for i, s in enumerate(sorted(subjects))}
    if protocol.kind == "kfold":
        if protocol.k > len(subjects):
            raise ParameterError(f"kfold:{protocol.k}: K={protocol.k} is more than the "
                                 f"{len(subjects)} subjects with labelled frames; folds are "
                                 "subject-exclusive, so K can be at most "
                                 f"{len(subjects)}")
        return greedy_folds(counts, protocol.k)
    if protocol.kind == "holdout":
        return holdout_folds(counts, protocol.fraction, seed)
    if protocol.kind == "fixed":
        if fixed is None:
            raise ParameterError("protocol fixed needs a subject,fold table (--fixed FILE)")
        known = set(known_subjects) | set(subjects)
        unknown = sorted(set(fixed) - known)
        if unknown:
            raise ParameterError(f"--fixed: subjects {unknown} are not in the store "
                                 f"(it has {sorted(known)})")
        missing = sorted(set(subjects) - set(fixed))
        if missing:
            raise ParameterError(f"--fixed: subjects {missing} of the store have no fold in "
                                 "the file; give every subject a fold (-1 = always train)")
        return {s: int(fixed[s]) for s in subjects}
    raise ParameterError(f"unknown protocol {protocol}")


def check_learnable(labels: pd.DataFrame, assignment: dict[str, int], codes: Sequence[int],
                    protocol: Protocol) -> list[int]:
    """Fail unless every fold has test rows and every AU positives in its training set.

    Returns
    -------
    list of int
        The test folds, ascending.

    Raises
    ------
    ParameterError
        A fold with no test frames, or an AU whose positives all lie in one
        fold's test subjects (it cannot be learned there).
    """
    fold_of = labels["subject"].map(assignment).to_numpy()
    folds = sorted({f for f in assignment.values() if f >= 0})
    if not folds:
        raise ParameterError(f"protocol {protocol}: no subject is in a test fold")
    for fold in folds:
        test = fold_of == fold
        if not test.any():
            raise ParameterError(f"protocol {protocol}: fold {fold} has no test frames")
        train = ~test
        if not train.any():
            raise ParameterError(f"protocol {protocol}: fold {fold} has no training frames")
        for code in codes:
            column = labels[f"au_{code}"].to_numpy()
            if column[train].sum() == 0:
                holders = sorted(labels.loc[column == 1, "subject"].unique())
                raise ParameterError(
                    f"protocol {protocol}: AU {code} cannot be learned in fold {fold}: its "
                    f"{int(column.sum())} positive frames all belong to test subject(s) "
                    f"{holders}; drop it (--aus) or raise --min-count")
    return folds


# -- writing ---------------------------------------------------------------------

@dataclass
class SplitResult:
    """What :func:`make_splits` made.

    Attributes
    ----------
    splits : DataFrame
        ``subject, fold, split``: one row per subject and test fold.
    labels : DataFrame
        One row per frame (the rows of ``labels.parquet``).
    codes : tuple of int
        The label codes (columns ``au_<n>``, ``int_<n>``).
    folds : list of int
    au_counts : DataFrame
        Positive test rows per fold (index) and AU; column ``rows`` = test rows.
    fingerprint : str
        :func:`store_fingerprint` of the store used.
    out : Path or None
        The folder written, if any.
    files : dict of str -> str
        Written file -> SHA-256.
    skipped : list of str
        Sequences without a known peak (not labelled).
    command : str
    """

    splits: pd.DataFrame
    labels: pd.DataFrame
    codes: tuple[int, ...]
    folds: list[int]
    au_counts: pd.DataFrame
    fingerprint: str
    command: str
    out: Path | None = None
    files: dict[str, str] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)


def _splits_table(assignment: dict[str, int], folds: Sequence[int]) -> pd.DataFrame:
    rows = [{"subject": s, "fold": f, "split": "test" if assignment[s] == f else "train"}
            for f in folds for s in sorted(assignment)]
    return pd.DataFrame(rows, columns=["subject", "fold", "split"])


def _arrow(frame: pd.DataFrame, types: dict[str, pa.DataType]) -> pa.Table:
    arrays = [pa.array(frame[c].to_numpy() if types[c] != pa.string() else frame[c].astype(str).tolist(),
                       type=types[c]) for c in frame.columns]
    return pa.Table.from_arrays(arrays, names=list(frame.columns))  # no pandas metadata


def _write_parquet(table: pa.Table, path: Path, row_group_size: int | None = None) -> None:
    pq.write_table(table, path, compression="zstd", row_group_size=row_group_size,
                   write_statistics=True, store_schema=False)


def _label_types(labels: pd.DataFrame) -> dict[str, pa.DataType]:
    types = {"sequence_id": pa.string(), "subject": pa.string(), "frame": pa.int32(),
             "frame_index": pa.int32(), "fold": pa.int16(), "phase": pa.string(),
             "weight": pa.float32()}
    for column in labels.columns:
        if column.startswith(("au_", "int_")):
            types[column] = pa.int8()
    return types


def _command(store_url: str, protocol: Protocol, fixed, aus, min_count, include_ad,
             include_eye_head, frames: FrameRule, features, seed) -> str:
    parts = ["d3dfacs", "splits", store_url]
    parts += ["--fixed", str(fixed)] if protocol.kind == "fixed" else ["--protocol", str(protocol)]
    parts += ["--out", "DIR"]
    parts += ["--aus", ",".join(str(a) for a in aus)] if aus else ["--min-count", str(min_count)]
    parts += ["--include-ad"] if include_ad else []
    parts += ["--include-eye-head"] if include_eye_head else []
    parts += ["--frames", str(frames)]
    parts += ["--features", str(features)] if features else []
    parts += ["--seed", str(seed)]
    return shlex.join(parts)


def _readme(result: SplitResult, protocol: Protocol, rule: FrameRule, source, store,
            files: dict[str, str]) -> str:
    codes = result.codes
    table = result.au_counts
    header = "| fold | test subjects | test rows | " + " | ".join(f"AU{c}" for c in codes) + " |"
    lines = [header, "|" + "---|" * (3 + len(codes))]
    tested = result.splits[result.splits["split"] == "test"]
    for fold in result.folds:
        subjects = ", ".join(tested.loc[tested["fold"] == fold, "subject"])
        counts = " | ".join(str(int(table.at[fold, f"au_{c}"])) for c in codes)
        lines.append(f"| {fold} | {subjects} | {int(table.at[fold, 'rows'])} | {counts} |")
    totals = result.labels[[f"au_{c}" for c in codes]].sum()
    lines.append(f"| all | | {len(result.labels)} | "
                 + " | ".join(str(int(totals[f'au_{c}'])) for c in codes) + " |")
    never = sorted(s for s, f in zip(result.splits["subject"], result.splits["fold"])
                   if f == result.folds[0] and s not in set(tested["subject"]))
    described = {
        "loso": "leave one subject out: one fold per subject, in name order",
        "kfold": f"subject-exclusive {protocol.k}-fold, balanced on AU counts by the greedy "
                 "of schemas/splits.md",
        "holdout": f"subject-exclusive holdout, about {protocol.fraction:g} of the frames in "
                   "test (seeded subject order)",
        "fixed": "the folds of a user's subject,fold table",
    }[protocol.kind]
    frames_text = {"peak": "the FACS-coded peak frame of each sequence",
                   "apex": f"the peak frame +/- {rule.k} frame numbers",
                   "all": f"every frame: apex window +/- {rule.k}, neutral lead-in (first "
                          f"{NEUTRAL_FRACTION:g} of the rise) negative, onset/offset positive "
                          "with a linear weight"}[rule.kind]
    out = [
        "# AU-recognition splits", "",
        "Made by d3dfacs; see `schemas/splits.md` for the file formats and rules.", "",
        "## Command", "", "```", result.command, "```", "",
        "(`DIR` is this folder.)", "",
        "## Store", "",
        f"- fingerprint: `{result.fingerprint}` (SHA-256 over the catalogue tables' SHA-256s)",
        f"- catalogue version: {store.catalog_version}", "",
        "## Protocol", "",
        f"- `{protocol}`: {described}",
        f"- frames: `{rule}`: {frames_text}",
        f"- labels: {', '.join(f'AU{c}' for c in codes)} (columns `au_<n>`, `int_<n>`)",
        f"- features: `{source}`" if source else "- features: none",
        f"- rows: {len(result.labels)}; folds: {len(result.folds)}; subjects: "
        f"{result.splits['subject'].nunique()}"
        + (f" ({', '.join(never)} only ever train)" if never else ""),
        f"- sequences skipped (no known peak frame): {len(result.skipped)}", "",
        "## Positive test frames per fold", "", *lines, "",
        "## Files (SHA-256)", "",
        *[f"- `{name}`: `{digest}`" for name, digest in sorted(files.items())], "",
    ]
    return "\n".join(out)


def make_splits(store, protocol: "str | Protocol" = "loso", *, fixed=None, out=None,
                aus=None, min_count: int = DEFAULT_MIN_COUNT, include_ad: bool = False,
                include_eye_head: bool = False, frames: "str | FrameRule" = "peak",
                features: "str | FeatureSource | None" = None, seed: int = 0,
                overwrite: bool = False, progress: bool = False) -> SplitResult:
    """Make (and optionally write) subject-exclusive AU-recognition splits.

    Parameters
    ----------
    store : Store or str
        A store, or its URL.
    protocol : str
        ``loso``, ``kfold:K`` or ``holdout:FRACTION``; ignored with ``fixed``.
    fixed : path or dict, optional
        A ``subject,fold`` CSV (or a dict); makes the protocol ``fixed``.
    out : path, optional
        Folder to write, all-or-nothing: new, empty, or (with ``overwrite``)
        an earlier d3dfacs output, replaced only once the new one is
        complete; a failure leaves it as it was.
    aus : str or sequence of int, optional
        Label codes (``"1,2,4,12"``); default: codes in >= ``min_count``
        sequences.
    min_count : int
    include_ad, include_eye_head : bool
        Admit Action Descriptors / eye and head codes as labels.
    frames : str
        ``peak``, ``apex:K``, ``all`` (``all:K``).
    features : str, optional
        ``landmarks:<step>``, ``model:<name>``, ``meshes:<method>``,
        ``textures`` or ``groundtruth-landmarks``.
    seed : int
        Seeds the holdout's subject order.
    overwrite : bool
        Replace an earlier d3dfacs output at ``out``.

    Returns
    -------
    SplitResult

    Raises
    ------
    ParameterError
        A protocol that cannot be met (see :func:`assign_folds` and
        :func:`check_learnable`) or a bad argument.
    """
    from ..store import Store
    if out is not None:
        check_out(out, overwrite=overwrite)  # before the work, not after it
    if isinstance(store, (str, os.PathLike)):
        store = Store.open(store)
    if fixed is not None:
        protocol = Protocol("fixed")
        fixed_table = fixed if isinstance(fixed, dict) else read_fixed(fixed)
    else:
        protocol = parse_protocol(protocol)
        fixed_table = None
        if protocol.kind == "fixed":
            raise ParameterError("protocol fixed needs --fixed FILE")
    rule = parse_frames(frames)
    source = parse_feature_source(features) if features else None
    codes = select_label_codes(store.table("au_codes"), aus, min_count, include_ad,
                               include_eye_head)
    labels, skipped = make_labels(store, codes, rule)
    counts = subject_counts(labels, codes)
    known = set(store.table("subjects")["subject"]) | set(store.table("sequences")["subject"])
    assignment = assign_folds(protocol, counts, fixed=fixed_table, known_subjects=known,
                              seed=seed)
    folds = check_learnable(labels, assignment, codes, protocol)
    labels.insert(4, "fold", labels["subject"].map(assignment).astype(np.int16))
    splits = _splits_table(assignment, folds)
    au_columns = [f"au_{c}" for c in codes]
    tested = labels[labels["fold"] >= 0]
    au_counts = tested.groupby("fold")[au_columns].sum().reindex(folds, fill_value=0)
    au_counts["rows"] = tested.groupby("fold").size().reindex(folds, fill_value=0)
    command = _command(store.url, protocol, fixed, aus and codes, min_count, include_ad,
                       include_eye_head, rule, source, seed)
    result = SplitResult(splits, labels, codes, folds, au_counts.astype(np.int64),
                         store_fingerprint(store), command, skipped=skipped)
    if out is not None:
        write_splits(result, out, store, protocol, rule, source, overwrite=overwrite,
                     progress=progress)
    return result


def write_splits(result: SplitResult, out, store, protocol: Protocol, rule: FrameRule,
                 source: FeatureSource | None, *, overwrite: bool = False,
                 progress: bool = False) -> None:
    """Write a :class:`SplitResult` to ``out`` and check it (see module docstring).

    All-or-nothing (:func:`d3dfacs.runtime.outdir.staged_out`): the folder is built
    and checked beside ``out`` and only then replaces it, so a failure (a
    bad feature source, a full disk) leaves ``out`` as it was. An earlier
    splits folder is replaced only with ``overwrite``, and with it the
    baseline files trained on it.

    Raises
    ------
    OutFolderError
        ``out`` holds files d3dfacs did not write, or is an earlier output
        and not ``overwrite``.
    """
    target = check_out(out, overwrite=overwrite)
    with staged_out(target, overwrite=overwrite) as work:
        files = _write_folder(result, work, target, store, protocol, rule, source, progress)
        check_splits(work)
    result.out, result.files = target, files


def _write_folder(result: SplitResult, work: Path, target: Path, store, protocol: Protocol,
                  rule: FrameRule, source: FeatureSource | None, progress: bool) -> dict:
    """Write the files into ``work``, recording paths as seen from ``target``;
    returns file name -> SHA-256."""
    _write_parquet(_arrow(result.splits, {"subject": pa.string(), "fold": pa.int16(),
                                          "split": pa.string()}), work / "splits.parquet")
    _write_parquet(_arrow(result.labels, _label_types(result.labels)), work / "labels.parquet",
                   row_group_size=LABEL_ROW_GROUP)
    feature_info = None
    if source is not None:
        feature_info = _write_features(store, source, result.labels, work, progress)
    meta = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "command": result.command,
        **_store_urls(store, target), "store_fingerprint": result.fingerprint,
        "catalog_version": store.catalog_version, "protocol": str(protocol),
        "frames": str(rule), "codes": list(result.codes),
        "label_columns": [f"au_{c}" for c in result.codes],
        "intensity_columns": [f"int_{c}" for c in result.codes],
        "folds": list(result.folds), "n_rows": int(len(result.labels)),
        "features": feature_info, "skipped_sequences": list(result.skipped),
    }
    (work / "splits.json").write_text(json.dumps(meta, indent=1, sort_keys=True) + "\n")
    files = {name: sha256_file(work / name) for name in FILES if (work / name).exists()}
    (work / "README.md").write_text(_readme(result, protocol, rule, source, store, files))
    files["README.md"] = sha256_file(work / "README.md")
    return files


def _write_features(store, source: FeatureSource, labels: pd.DataFrame, out: Path,
                    progress: bool = False) -> dict:
    from . import features as feat
    if source.is_reference:
        refs = feat.reference_table(store, source, labels)
        _write_parquet(_arrow(refs, {"array_path": pa.string(), "frame_index": pa.int32()}),
                       out / "features.parquet", row_group_size=LABEL_ROW_GROUP)
        shape = list(store.open_array(refs["array_path"].iloc[0]).shape[1:]) if len(refs) else []
        return {"source": str(source), "kind": "reference", "file": "features.parquet",
                "frame_shape": shape}
    paths = feat.array_paths(store, source, labels["sequence_id"].unique())
    width = feat.vector_width(store, source, paths)
    # Written through a memory map one sequence at a time: bounded memory.
    matrix = np.lib.format.open_memmap(out / "features.npy", mode="w+", dtype=np.float32,
                                       shape=(len(labels), width))
    from tqdm.auto import tqdm
    with tqdm(total=len(labels), desc=f"splits features {source}", unit="row",
              disable=not progress) as bar:
        for rows, block in feat.iter_vector_blocks(store, source, labels, paths):
            matrix[rows] = block
            bar.update(len(block))
    matrix.flush()
    del matrix
    return {"source": str(source), "kind": "vector", "file": "features.npy",
            "shape": [int(len(labels)), int(width)], "dtype": "float32"}


# -- reading back ------------------------------------------------------------------


def _store_urls(store, out: Path) -> dict:
    """``store_url`` (absolute, so the folder opens from anywhere) and, for a
    local store, ``store_url_relative`` (from the folder, so both can move
    together)."""
    if not store.is_local:
        return {"store_url": store.fs.unstrip_protocol(store.root)}
    root = os.path.abspath(store.root)
    return {"store_url": root,
            "store_url_relative": os.path.relpath(root, os.path.abspath(out))}
