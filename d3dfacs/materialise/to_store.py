"""Writing a subset as a new store: its catalogue filtered to the selection,
and its arrays copied file by file under the same paths.

Zarr chunk files are copied through a 1 MiB buffer and every copied chunk
is decoded once afterwards (:mod:`.source`), so no array is held whole and
a damaged chunk fails the copy. The new store records its parent
(``PARENT_ATTR`` and ``catalog/lineage.json``).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Mapping

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from ..errors import StoreError
from ..store.subset import LINEAGE_FILE, PARENT_ATTR
from .plan import Item, byte_bar
from .source import decode_all, list_files, verified_arrays, zarr_path
from .stages import Stage

COPY_BUFFER_BYTES = 1 << 20


def _subset_tables(parent, selection: pd.DataFrame, derived_rows: pa.Table) -> dict[str, pa.Table]:
    """The catalogue of the subset: every table filtered to its sequences."""
    ids = pa.array(list(selection["sequence_id"]), pa.string())

    def rows_of(name):
        table = parent.arrow_table(name)
        return table.filter(pc.fill_null(pc.is_in(table["sequence_id"], value_set=ids), False))

    tables = {name: rows_of(name) for name in ("sequences", "au_codes", "frames",
                                                "annotations", "ingest_errors")}
    subjects = parent.table("subjects")
    subjects = subjects[subjects["subject"].isin(set(selection["subject"]))].copy()
    # Subject totals describe this store, as an ingest of these sequences would.
    counts = selection.groupby("subject")["n_frames"].agg(["size", "sum"])
    subjects["n_sequences"] = subjects["subject"].map(counts["size"]).astype("int64")
    subjects["n_frames"] = subjects["subject"].map(counts["sum"]).astype("int64")
    tables["subjects"] = subjects
    tables["derived"] = derived_rows
    return tables


def _copy_file(fs, source: str, target: str) -> None:
    os.makedirs(os.path.dirname(target), exist_ok=True)
    with fs.open(source, "rb") as src, open(target, "wb") as dst:
        shutil.copyfileobj(src, dst, COPY_BUFFER_BYTES)


def _ancestor_groups(parent, prefix: str, dst_zarr: str) -> None:
    """Copy the group metadata above a prefix (``sequences/<subject>/...``)."""
    parts = prefix.strip("/").split("/")
    for depth in range(1, len(parts)):
        relative = "/".join(parts[:depth]) + "/zarr.json"
        target = os.path.join(dst_zarr, relative)
        if os.path.exists(target):
            continue
        source = f"{parent.root}/zarr/{relative}"
        if parent.fs.exists(source):
            _copy_file(parent.fs, source, target)
        else:  # implicit in the parent: an empty group is equivalent
            os.makedirs(os.path.dirname(target), exist_ok=True)
            with open(target, "w") as f:
                json.dump({"zarr_format": 3, "node_type": "group", "attributes": {}}, f)


def _copy_prefix(parent, item: Item, files: Mapping[str, int], dst_zarr: str, dst_store,
                 bar) -> int:
    """Copy one prefix's files, then decode every copied chunk. Returns arrays copied."""
    if not parent.prefix_is_complete(item.prefix):
        raise StoreError(f"{parent.url}: zarr/{item.prefix} is not marked complete; the "
                         "catalogue should not refer to it")
    _ancestor_groups(parent, item.prefix, dst_zarr)
    base = zarr_path(parent, item.prefix)
    for relative, size in sorted(files.items()):
        _copy_file(parent.fs, f"{base}/{relative}",
                   os.path.join(dst_zarr, item.prefix, relative))
        bar.update(size)
    label = f"{parent.url}: zarr/{item.prefix}"
    arrays = verified_arrays(dst_store, item.prefix, label)
    for name, array in arrays:
        decode_all(array, f"{label}/{name}")
    return len(arrays)


def write_store(parent, stage: Stage, selection: pd.DataFrame, items: list[Item],
                derived_rows: pa.Table, record: Mapping, partial: Path,
                progress: bool) -> tuple[int, int]:
    """Copy the planned prefixes into a new store at ``partial`` and commit
    its catalogue. Returns ``(files, arrays)`` copied."""
    import zarr
    from ..store import Store

    listings = [(item, list_files(parent, item.prefix)) for item in items]
    total = sum(sum(files.values()) for _, files in listings)
    sub = Store.create(partial)
    dst_zarr = os.path.join(partial, "zarr")
    dst_store = zarr.storage.LocalStore(dst_zarr, read_only=False)
    last = {item.sequence_id: index for index, item in enumerate(items)}
    done = arrays = 0
    with byte_bar(total, f"materialise {stage.text}", progress) as bar:
        for index, (item, files) in enumerate(listings):
            arrays += _copy_prefix(parent, item, files, dst_zarr, dst_store, bar)
            if item.sequence_id != "*" and last[item.sequence_id] == index:
                done += 1
                bar.set_postfix_str(f"{done}/{len(selection)} seq")
    tables = _subset_tables(parent, selection, derived_rows)
    sub.commit(tables, message=f"materialise {stage.text} of {len(selection)} sequence(s) "
                               f"from {record['url']} v{record['catalog_version']} "
                               f"({json.dumps(record['query'])})")
    sub.zarr_root.attrs[PARENT_ATTR] = record
    with open(os.path.join(partial, "catalog", LINEAGE_FILE), "w") as f:
        json.dump(record, f, indent=1, sort_keys=True)
    return sum(len(files) for _, files in listings), arrays


__all__ = ["COPY_BUFFER_BYTES", "write_store"]
