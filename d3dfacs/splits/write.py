"""Writing a splits folder: ``splits.parquet``, ``labels.parquet``, the
features, ``splits.json`` and the README, all-or-nothing, then checked.

The layout is ``schemas/splits.md``; :mod:`.read` reads it back. Every file's
SHA-256 (:func:`d3dfacs.store.fingerprint.sha256_file`, the one file hash)
goes into the README.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..runtime.outdir import check_out, staged_out
from ..store.fingerprint import sha256_file
from .features import FeatureSource
from .frames import FrameRule
from .protocol import Protocol
from .read import FORMAT, FORMAT_VERSION, check_splits
from .readme import readme_text

LABEL_ROW_GROUP = 8192
FILES = ("splits.parquet", "labels.parquet", "features.npy", "features.parquet",
         "splits.json")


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
        :func:`d3dfacs.store.fingerprint.catalogue_fingerprint` of the store used.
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


def _arrow(frame: pd.DataFrame, types: dict[str, pa.DataType]) -> pa.Table:
    """A table of exactly these column types, without pandas metadata."""
    arrays = [pa.array(frame[c].to_numpy() if types[c] != pa.string() else frame[c].astype(str).tolist(),
                       type=types[c]) for c in frame.columns]
    return pa.Table.from_arrays(arrays, names=list(frame.columns))  # no pandas metadata


def _write_parquet(table: pa.Table, path: Path, row_group_size: int | None = None) -> None:
    """zstd Parquet with statistics and no Arrow schema blob."""
    pq.write_table(table, path, compression="zstd", row_group_size=row_group_size,
                   write_statistics=True, store_schema=False)


def _label_types(labels: pd.DataFrame) -> dict[str, pa.DataType]:
    """Column types of ``labels.parquet`` (``schemas/splits.md``)."""
    types = {"sequence_id": pa.string(), "subject": pa.string(), "frame": pa.int32(),
             "frame_index": pa.int32(), "fold": pa.int16(), "phase": pa.string(),
             "weight": pa.float32()}
    for column in labels.columns:
        if column.startswith(("au_", "int_")):
            types[column] = pa.int8()
    return types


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
    (work / "README.md").write_text(readme_text(result, protocol, rule, source, store, files))
    files["README.md"] = sha256_file(work / "README.md")
    return files


def _write_features(store, source: FeatureSource, labels: pd.DataFrame, out: Path,
                    progress: bool = False) -> dict:
    """Write ``features.npy`` (vectors) or ``features.parquet`` (references);
    returns its ``splits.json`` entry."""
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
    from ..runtime.progress import progress_bar
    with progress_bar(f"splits features {source}", total=len(labels), unit="row",
                      enabled=progress) as bar:
        for rows, block in feat.iter_vector_blocks(store, source, labels, paths):
            matrix[rows] = block
            bar.update(len(block))
    matrix.flush()
    del matrix
    return {"source": str(source), "kind": "vector", "file": "features.npy",
            "shape": [int(len(labels)), int(width)], "dtype": "float32"}


def _store_urls(store, out: Path) -> dict:
    """``store_url`` (absolute, so the folder opens from anywhere) and, for a
    local store, ``store_url_relative`` (from the folder, so both can move
    together)."""
    if not store.is_local:
        return {"store_url": store.fs.unstrip_protocol(store.root)}
    root = os.path.abspath(store.root)
    return {"store_url": root,
            "store_url_relative": os.path.relpath(root, os.path.abspath(out))}


__all__ = ["FILES", "LABEL_ROW_GROUP", "SplitResult", "write_splits"]
