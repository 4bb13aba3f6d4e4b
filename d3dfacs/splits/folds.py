"""Folds: subject-exclusive test folds for a protocol, balanced on AU
counts (``kfold``), seeded (``holdout``), one per subject (``loso``) or the
user's (``fixed``), and the check that every fold can be learned.

The greedy and its local search are documented in ``schemas/splits.md``.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pandas as pd

from ..errors import ParameterError
from .protocol import Protocol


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


def splits_table(assignment: dict[str, int], folds: Sequence[int]) -> pd.DataFrame:
    """``subject, fold, split``: one row per subject and test fold."""
    rows = [{"subject": s, "fold": f, "split": "test" if assignment[s] == f else "train"}
            for f in folds for s in sorted(assignment)]
    return pd.DataFrame(rows, columns=["subject", "fold", "split"])


__all__ = ["assign_folds", "check_learnable", "fold_cost", "greedy_folds", "holdout_folds",
           "round_robin_folds", "splits_table", "subject_counts"]
