"""One fingerprint per catalogue state and one hash per file: the provenance
every derived folder records.

In the manner of Hugging Face ``datasets`` (one fingerprint serves caching and
provenance), a catalogue state has exactly one name,
:func:`catalogue_fingerprint`, and a written file exactly one checksum,
:func:`sha256_file`. Splits folders (``splits.json`` ``store_fingerprint``)
and materialised subsets (``lineage.json`` ``catalog_fingerprint``) record
the same value for the same store.

What the catalogue fingerprint covers
    The name and SHA-256 of every table of the store's current catalogue
    version (the ``tables`` of its manifest): the catalogue's content. The
    ``derived`` table is one of those tables and names every computed
    array by its step fingerprint (:func:`d3dfacs.transforms.base.fingerprint`),
    so the arrays are covered through their rows.
What it does not cover
    The store's URL, its catalogue version number, commit messages and times,
    and array bytes that no table names. Two stores (or two versions of one)
    with the same table bytes have the same fingerprint; a commit that
    rewrites a table with new bytes (new ``created_at`` values, say) gives a
    new one.

Older records
    Before 0.2.0 splits folders recorded ``store_fingerprint`` by another
    formula (SHA-256 of ``"<table> <sha256>\\n"`` lines, tables in name
    order): it names the same catalogue state, spelled differently.
    Materialised subsets always used the formula kept here, so their
    records are unchanged. :func:`fingerprint_matches` accepts either, so an
    old folder can still be checked against its store.
"""
from __future__ import annotations

import hashlib
import json
import os
from typing import Mapping

#: Bytes read per block by :func:`sha256_file` (memory stays bounded).
HASH_BLOCK_BYTES = 1 << 20


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in ``HASH_BLOCK_BYTES`` blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(HASH_BLOCK_BYTES), b""):
            digest.update(block)
    return digest.hexdigest()


def _table_checksums(store_or_manifest) -> dict[str, str]:
    """``{table name: sha256}`` of a store's current manifest (or of a manifest)."""
    manifest = store_or_manifest if isinstance(store_or_manifest, Mapping) \
        else store_or_manifest.manifest
    return {name: str(entry["sha256"]) for name, entry in sorted(manifest["tables"].items())}


def catalogue_fingerprint(store_or_manifest) -> str:
    """Hex SHA-256 naming one catalogue state (what it covers: module docstring).

    Parameters
    ----------
    store_or_manifest : Store or mapping
        A store (its current manifest is read) or a manifest with
        ``tables: {name: {"sha256": ...}}``.

    Returns
    -------
    str
        SHA-256 of ``json.dumps({table: sha256}, sort_keys=True)``.
    """
    tables = _table_checksums(store_or_manifest)
    return hashlib.sha256(json.dumps(tables, sort_keys=True).encode()).hexdigest()


def legacy_splits_fingerprint(store_or_manifest) -> str:
    """The ``store_fingerprint`` a splits folder of d3dfacs 0.1 recorded.

    Only for reading old folders (:func:`fingerprint_matches`); nothing new
    records it.
    """
    tables = _table_checksums(store_or_manifest)
    text = "".join(f"{name} {digest}\n" for name, digest in tables.items())
    return hashlib.sha256(text.encode()).hexdigest()


def fingerprint_matches(store_or_manifest, recorded: str) -> bool:
    """Whether a recorded fingerprint names this catalogue state.

    Accepts :func:`catalogue_fingerprint` and the 0.1 splits formula
    (:func:`legacy_splits_fingerprint`), so a folder written before 0.2.0
    still matches the store it was made from. An empty or unknown value is
    not a match (it is never an error: the record is only provenance).
    """
    recorded = str(recorded or "")
    return recorded in (catalogue_fingerprint(store_or_manifest),
                        legacy_splits_fingerprint(store_or_manifest))


__all__ = ["HASH_BLOCK_BYTES", "catalogue_fingerprint", "fingerprint_matches",
           "legacy_splits_fingerprint", "sha256_file"]
