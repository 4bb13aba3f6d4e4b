"""Lineage: the record a subset keeps of its parent, and the provenance
chain of its arrays continued into that parent.

A materialised subset records where it came from (URL, catalogue version
and :func:`d3dfacs.store.fingerprint.catalogue_fingerprint`, query, stage,
code version) so that its arrays can be traced back even where it did not
copy the upstream steps.
"""
from __future__ import annotations

import os
from datetime import datetime, timezone
from typing import Mapping

from .. import __version__
from ..errors import D3dfacsError
from ..store.fingerprint import catalogue_fingerprint
from ..store.subset import LINEAGE_FORMAT, parent_of
from .stages import Stage


def _absolute_url(store) -> str:
    """The store's root as a URL that opens from anywhere."""
    return os.path.abspath(store.root) if store.is_local else store.fs.unstrip_protocol(store.root)


def lineage_record(parent, query: Mapping, stage: Stage, fmt: str, sequence_ids,
                   steps, computed) -> dict:
    """The parent link a subset records (``schemas/materialise.md``, "Lineage")."""
    return {"format": LINEAGE_FORMAT, "format_version": 1,
            "url": _absolute_url(parent), "catalog_version": parent.catalog_version,
            "catalog_fingerprint": catalogue_fingerprint(parent),
            "query": dict(query), "stage": stage.text, "steps": list(steps),
            "output_format": fmt, "sequences": list(sequence_ids),
            "computed": list(computed), "code_version": __version__,
            "created_at": datetime.now(timezone.utc).isoformat()}


def lineage(store, array_path: str, *, follow_parent: bool = True) -> list[dict]:
    """:func:`d3dfacs.transforms.provenance.lineage`, continued into the parent.

    The chain of a materialised store's array starts with a
    ``materialise`` entry (the parent link). Entries the subset does not
    catalogue (upstream steps a ``meshes:`` subset did not copy) are looked
    up in the parent store, when it can be opened, by fingerprint.

    Returns
    -------
    list of dict
        Newest first; each entry has a ``store`` key naming where it was found.
    """
    from ..store import Store
    from ..transforms.provenance import lineage as store_lineage

    chain = []
    parent = parent_of(store)
    if parent:
        chain.append({"step": "materialise", "store": store.url, "array_path": array_path,
                      "parent": parent["url"], "parent_catalog_version": parent["catalog_version"],
                      "query": parent["query"], "stage": parent["stage"],
                      "created_at": parent["created_at"]})
    entries = [dict(e, store=store.url) for e in store_lineage(store, array_path)]
    if follow_parent and parent and entries and entries[-1].get("missing"):
        try:
            upstream = Store.open(parent["url"])
        except D3dfacsError:
            upstream = None
        if upstream is not None:
            gap = entries[-1]
            derived = upstream.table("derived")
            hit = derived[(derived["fingerprint"] == gap["fingerprint"])
                          & (derived["step"] == gap["step"])]
            if not hit.empty:
                entries = entries[:-1] + lineage(upstream, hit.iloc[0]["array_path"])
    return chain + entries


__all__ = ["lineage", "lineage_record"]
