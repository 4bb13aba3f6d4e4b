"""Reading a splits folder: its metadata and checksums, its labels and
features by fold and part, in memory or in batches.

The reading side of :mod:`d3dfacs.splits.make`'s folders (``schemas/splits.md``).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from ..errors import InputError, ParameterError, SchemaError, StoreError

#: The folder format written by :func:`d3dfacs.splits.make_splits`.
FORMAT = "d3dfacs-splits"
FORMAT_VERSION = 1


def read_meta(directory) -> dict:
    """The parsed ``DIR/splits.json``.

    Raises
    ------
    InputError
        Missing or not a d3dfacs splits folder.
    """
    path = Path(directory) / "splits.json"
    try:
        meta = json.loads(path.read_text())
    except FileNotFoundError:
        raise InputError("no splits.json: not a folder written by d3dfacs splits", path) from None
    except json.JSONDecodeError as error:
        raise InputError(f"not JSON: {error.msg}", path, line=error.lineno) from None
    if meta.get("format") != FORMAT or meta.get("format_version") != FORMAT_VERSION:
        raise InputError(f"format {meta.get('format')!r} v{meta.get('format_version')!r}; "
                         f"expected {FORMAT} v{FORMAT_VERSION}", path)
    return meta


def check_splits(directory) -> None:
    """Verify a written folder: subject exclusivity and label/feature alignment.

    Raises
    ------
    SchemaError
        A subject in both train and test of a fold, a labelled subject tested
        in a fold other than its ``fold``, or a feature file whose row count
        differs from ``labels.parquet``.
    """
    directory = Path(directory)
    splits = pq.read_table(directory / "splits.parquet").to_pandas()
    labels = pq.read_table(directory / "labels.parquet", columns=["subject", "fold"]).to_pandas()
    for fold, rows in splits.groupby("fold"):
        train = set(rows.loc[rows["split"] == "train", "subject"])
        test = set(rows.loc[rows["split"] == "test", "subject"])
        both = sorted(train & test)
        if both:
            raise SchemaError(f"{directory}/splits.parquet: fold {fold}: subjects {both} are in "
                              "both train and test")
        tested = labels.loc[labels["subject"].isin(test), "fold"]
        if (tested != fold).any():
            raise SchemaError(f"{directory}/labels.parquet: rows of fold {fold}'s test subjects "
                              "carry another fold")
    per_subject = splits[splits["split"] == "test"].groupby("subject")["fold"].nunique()
    if (per_subject > 1).any():
        raise SchemaError(f"{directory}/splits.parquet: subjects "
                          f"{sorted(per_subject[per_subject > 1].index)} are tested in several folds")
    n = len(labels)
    if (directory / "features.npy").exists():
        rows = np.load(directory / "features.npy", mmap_mode="r").shape[0]
        if rows != n:
            raise SchemaError(f"{directory}/features.npy has {rows} rows, labels.parquet {n}")
    if (directory / "features.parquet").exists():
        rows = pq.ParquetFile(directory / "features.parquet").metadata.num_rows
        if rows != n:
            raise SchemaError(f"{directory}/features.parquet has {rows} rows, labels.parquet {n}")


def _open_recorded_store(directory: Path, meta: dict):
    """The store a folder's reference features point into: ``store_url``,
    else ``store_url_relative`` from the folder (a moved pair)."""
    from ..store import Store
    candidates = [meta["store_url"]]
    if meta.get("store_url_relative"):
        candidates.append(os.path.join(os.path.abspath(directory), meta["store_url_relative"]))
    for url in candidates:
        try:
            return Store.open(url)
        except StoreError:
            continue
    raise StoreError(f"{directory}/splits.json: no store at {' or '.join(map(str, candidates))}; "
                     "pass store= (d3dfacs.splits.open(DIR, store=Store.open(URL)))")


#: The two sides of a fold, as ``splits.parquet``'s ``split`` column spells them.
SPLITS = ("train", "test")


def check_split(split: str) -> str:
    """``split`` if it is ``"train"`` or ``"test"``, else a one-line ParameterError."""
    if split not in SPLITS:
        raise ParameterError(f"split must be 'train' or 'test', not {split!r}")
    return split


def _split_subjects(directory: Path, fold: int, split: str) -> set[str]:
    check_split(split)
    splits = pq.read_table(directory / "splits.parquet").to_pandas()
    return _fold_subjects(splits, directory, fold, split)


def _fold_subjects(splits: pd.DataFrame, directory: Path, fold: int, split: str) -> set[str]:
    """Subjects of one fold's train or test side, from ``splits.parquet``'s table."""
    if fold not in set(splits["fold"]):
        raise ParameterError(f"{directory}: no fold {fold}; folds are "
                             f"{sorted(set(splits['fold'].tolist()))}")
    rows = splits[(splits["fold"] == fold) & (splits["split"] == split)]
    return set(rows["subject"])


class _Features:
    """Row access to a folder's features: a memory map or store references."""

    def __init__(self, directory: Path, meta: dict, store=None):
        info = meta.get("features")
        self.kind = None if info is None else info["kind"]
        self.store = store
        if self.kind == "vector":
            self.matrix = np.load(directory / "features.npy", mmap_mode="r")
        elif self.kind == "reference":
            self.refs = pq.read_table(directory / "features.parquet").to_pandas()
            if self.store is None:
                self.store = _open_recorded_store(directory, meta)

    def rows(self, index: np.ndarray) -> np.ndarray:
        if self.kind is None:
            return np.zeros((len(index), 0), dtype=np.float32)
        if self.kind == "vector":
            return np.asarray(self.matrix[np.asarray(index, dtype=np.int64)])
        from .features import read_references
        return read_references(self.store, self.refs.iloc[np.asarray(index, dtype=np.int64)])


def load_labelled(directory, fold: int = 0, *, store=None
                  ) -> tuple[np.ndarray, pd.DataFrame, np.ndarray, pd.DataFrame]:
    """Features and label rows of one fold: ``(X_train, train, X_test, test)``.

    Parameters
    ----------
    directory : path
        A folder written by :func:`make_splits`.
    fold : int
    store : Store, optional
        For reference features (meshes, textures); default: open the store
        URL recorded in ``splits.json``.

    Returns
    -------
    X_train, X_test : arrays
        ``(n, d)`` float32 for vector features, ``(n, *frame_shape)`` for
        references, ``(n, 0)`` without features.
    train, test : DataFrame
        The matching rows of ``labels.parquet`` (original row number as index).
    """
    return open_labelled(directory, store=store).fold(fold)


@dataclass(frozen=True, eq=False)
class LabelledFolder:
    """A splits folder's fold-independent parts, read once for many folds.

    Attributes
    ----------
    directory : Path
    meta : dict
        ``splits.json``.
    labels : DataFrame
        ``labels.parquet``.
    splits : DataFrame
        ``splits.parquet``.
    """

    directory: Path
    meta: dict
    labels: pd.DataFrame
    splits: pd.DataFrame
    features: _Features = field(repr=False)

    def fold(self, fold: int) -> tuple[np.ndarray, pd.DataFrame, np.ndarray, pd.DataFrame]:
        """``(X_train, train, X_test, test)`` of one fold; see :func:`load_labelled`."""
        out = []
        for split in ("train", "test"):
            subjects = _fold_subjects(self.splits, self.directory, fold, split)
            part = self.labels[self.labels["subject"].isin(subjects)]
            out += [self.features.rows(part.index.to_numpy()), part]
        return out[0], out[1], out[2], out[3]


def open_labelled(directory, *, store=None) -> LabelledFolder:
    """Read a folder's metadata, labels, splits and features handle once.

    Parameters
    ----------
    directory : path
        A folder written by :func:`make_splits`.
    store : Store, optional
        For reference features; default: open the store URL recorded in
        ``splits.json``.
    """
    directory = Path(directory)
    meta = read_meta(directory)
    labels = pq.read_table(directory / "labels.parquet").to_pandas()
    features = _Features(directory, meta, store)
    splits = pq.read_table(directory / "splits.parquet").to_pandas()
    return LabelledFolder(directory, meta, labels, splits, features)


def load(directory, fold: int = 0, *, store=None
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(X_train, y_train, X_test, y_test)`` of one fold as numpy arrays.

    ``y`` is ``(n, n_aus)`` int8 multi-hot in the order of
    ``splits.json["label_columns"]``; see :func:`load_labelled` for ``X``.
    """
    meta = read_meta(directory)
    columns = meta["label_columns"]
    X_train, train, X_test, test = load_labelled(directory, fold, store=store)
    return (X_train, train[columns].to_numpy(np.int8), X_test, test[columns].to_numpy(np.int8))


def iter_batches(directory, fold: int = 0, split: str = "train", batch_size: int = 256, *,
                 store=None) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Yield ``(X, y)`` batches of one fold's train or test rows, in file order.

    Memory stays bounded by a batch and one label row group: features are
    memory-mapped (or read from the store per batch for references) and
    ``labels.parquet`` is read one row group at a time. Every row of the
    split is yielded exactly once; the last batch may be short.

    ``y`` is float32 (0.0/1.0), like :class:`~.dataset.SplitDataset`'s, so
    ``torch.from_numpy(y)`` is the target ``BCEWithLogitsLoss`` takes (an
    int8 target makes it fail); :func:`load` keeps compact int8 for
    scikit-learn.

    Parameters
    ----------
    directory : path
    fold : int
    split : {"train", "test"}
    batch_size : int
    store : Store, optional
        For reference features.

    Yields
    ------
    X : (b, d) float32 (or (b, *frame_shape) for references)
    y : (b, n_aus) float32
        Multi-hot, in the order of ``splits.json["label_columns"]``.
    """
    if batch_size < 1:
        raise ParameterError(f"batch_size {batch_size}: must be at least 1")
    directory = Path(directory)
    meta = read_meta(directory)
    columns = meta["label_columns"]
    subjects = _split_subjects(directory, fold, split)
    features = _Features(directory, meta, store)
    parquet = pq.ParquetFile(directory / "labels.parquet")
    pending_rows: list[np.ndarray] = []
    pending_y: list[np.ndarray] = []
    n_pending = 0
    offset = 0
    for group in range(parquet.num_row_groups):
        table = parquet.read_row_group(group, columns=["subject"] + columns)
        chosen = np.flatnonzero(np.isin(table.column("subject").to_numpy(zero_copy_only=False),
                                        list(subjects)))
        if len(chosen):
            y = np.stack([table.column(c).to_numpy()[chosen] for c in columns], axis=1) \
                if columns else np.zeros((len(chosen), 0), np.float32)
            pending_rows.append(chosen + offset)
            pending_y.append(y.astype(np.float32))
            n_pending += len(chosen)
        offset += table.num_rows
        while n_pending >= batch_size:
            rows, y = np.concatenate(pending_rows), np.concatenate(pending_y)
            yield features.rows(rows[:batch_size]), y[:batch_size]
            pending_rows, pending_y = [rows[batch_size:]], [y[batch_size:]]
            n_pending -= batch_size
    if n_pending:
        rows, y = np.concatenate(pending_rows), np.concatenate(pending_y)
        yield features.rows(rows), y
