"""Making AU-recognition splits: :func:`make_splits` turns a store into a
folder a learner opens directly (the job's entry point)::

    DIR/splits.parquet     subject, fold, split (train/test): one row per subject and fold
    DIR/labels.parquet     one row per frame: ids, fold, phase, weight, au_<n>, int_<n>
    DIR/features.npy       (rows, d) float32, aligned with labels (vector sources)
    DIR/features.parquet   array_path, frame_index per row (mesh/texture sources)
    DIR/splits.json        machine-readable settings (label columns, features, store)
    DIR/README.md          command, store fingerprint, protocol, AU counts per fold, SHA-256s

This module only orders the concepts, each in its own module: the protocol
(:mod:`.protocol`), the label codes and rows (:mod:`.labels`, with the frame
rules of :mod:`.frames`), the folds (:mod:`.folds`) and the folder
(:mod:`.write`, :mod:`.readme`); :mod:`.read` and :mod:`.dataset` read it
back. The rules are in ``schemas/splits.md``; in short:

* ``loso``: one fold per subject (subjects in name order).
* ``kfold:K``: K subject-exclusive folds balanced on AU counts by a greedy.
* ``holdout:F``: one split with about a fraction ``F`` of the frames in test.
* ``fixed``: the user's ``subject,fold`` CSV.

Every split is checked for subject exclusivity after it is written (read
back from ``splits.parquet`` and ``labels.parquet``).
"""
from __future__ import annotations

import os
import shlex

import numpy as np

from ..errors import ParameterError
from ..runtime.outdir import check_out
from ..store.fingerprint import catalogue_fingerprint
from .features import FeatureSource, parse_feature_source
from .folds import assign_folds, check_learnable, splits_table, subject_counts
from .frames import FrameRule, parse_frames
from .labels import DEFAULT_MIN_COUNT, make_labels, select_label_codes
from .protocol import Protocol, parse_protocol, read_fixed
from .write import SplitResult, write_splits


def _protocol_of(protocol, fixed) -> tuple[Protocol, dict | None]:
    """The protocol and, for ``fixed``, its subject -> fold table."""
    if fixed is not None:
        return Protocol("fixed"), fixed if isinstance(fixed, dict) else read_fixed(fixed)
    protocol = parse_protocol(protocol)
    if protocol.kind == "fixed":
        raise ParameterError("protocol fixed needs --fixed FILE")
    return protocol, None


def _command(store_url: str, protocol: Protocol, fixed, aus, min_count, include_ad,
             include_eye_head, frames: FrameRule, features, seed) -> str:
    """The ``d3dfacs splits`` command line that makes this folder (``DIR`` for ``--out``)."""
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
    protocol, fixed_table = _protocol_of(protocol, fixed)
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
    splits = splits_table(assignment, folds)
    au_columns = [f"au_{c}" for c in codes]
    tested = labels[labels["fold"] >= 0]
    au_counts = tested.groupby("fold")[au_columns].sum().reindex(folds, fill_value=0)
    au_counts["rows"] = tested.groupby("fold").size().reindex(folds, fill_value=0)
    command = _command(store.url, protocol, fixed, aus and codes, min_count, include_ad,
                       include_eye_head, rule, source, seed)
    result = SplitResult(splits, labels, codes, folds, au_counts.astype(np.int64),
                         catalogue_fingerprint(store), command, skipped=skipped)
    if out is not None:
        write_splits(result, out, store, protocol, rule, source, overwrite=overwrite,
                     progress=progress)
    return result


__all__ = ["make_splits"]
