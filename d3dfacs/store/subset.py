"""The record linking a materialised subset to its parent store, and what it says.

:mod:`d3dfacs.materialise` writes it (the root Zarr group attribute
:data:`PARENT_ATTR` and ``catalog/LINEAGE.json`` of a subset store, or
``lineage.json`` beside plain files); readers of a store (the Store API,
``check``) ask it which arrays the subset holds. It lives apart from
:mod:`d3dfacs.materialise` because those readers must not import the
transforms that module needs.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

from ..errors import StoreError
from ..names import RAW

#: Root Zarr group attribute (and ``catalog/LINEAGE.json``) of a materialised store.
PARENT_ATTR = "d3dfacs_materialised"
LINEAGE_FILE = "LINEAGE.json"
LINEAGE_FORMAT = "d3dfacs-materialised"


def parent_of(store_or_path) -> dict:
    """The record linking a materialised subset to the store it came from.

    Parameters
    ----------
    store_or_path : Store, or path of a materialised store or file folder

    Returns
    -------
    dict
        ``url``, ``catalog_version``, ``catalog_fingerprint`` of the parent,
        ``query``, ``stage``, ``steps``, ``format``, ``sequences``,
        ``created_at``, ``code_version``; empty when it was not materialised.
    """
    from . import Store

    if isinstance(store_or_path, Store):
        record = store_or_path.zarr_root.attrs.asdict().get(PARENT_ATTR)
        return dict(record) if isinstance(record, Mapping) else {}
    path = Path(store_or_path)
    for candidate in (path / "lineage.json", path / "catalog" / LINEAGE_FILE):
        if candidate.is_file():
            try:
                return dict(json.loads(candidate.read_text()))
            except (OSError, ValueError, TypeError) as error:
                raise StoreError(f"{candidate}: unreadable lineage record ({error})") from None
    return {}


def holds_raw(record: Mapping) -> bool:
    """Whether a store with parent record ``record`` (:func:`parent_of`) holds
    its sequences' raw arrays, the prefixes ``sequences.array_prefix`` names.

    Every store does but a subset materialised at a stage that leaves them in
    the parent (``meshes:``): its record's ``steps``, the steps it copied,
    lack ``raw``. Readers and ``check`` ask this rather than look for arrays
    that were never copied; a record without a ``steps`` list claims nothing.
    """
    steps = record.get("steps") if isinstance(record, Mapping) else None
    return not isinstance(steps, list) or RAW in steps


__all__ = ["LINEAGE_FILE", "LINEAGE_FORMAT", "PARENT_ATTR", "holds_raw", "parent_of"]
