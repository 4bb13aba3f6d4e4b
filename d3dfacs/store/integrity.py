"""Is a finished array prefix still what was written? One judgement, shared
by ``d3dfacs check`` (every problem, named) and a re-ingest (which rewrites
a damaged prefix instead of calling it "unchanged").

A finished prefix's group records its inventory (``objects``: every key
under it) and the CRC-32C trailer of each checksummed chunk (``crc32c``),
see :meth:`d3dfacs.store.arrays.ArrayMixin.finish_prefix`. A prefix is
intact when every listed object is there, and each recorded chunk's bytes
match their own CRC (no bit flip) and the CRC recorded at write (no swap).
"""
from __future__ import annotations

import json
from typing import Iterator, Mapping

from .codecs import chunk_crc, crc_matches, ends_with_crc32c
from .paths import _join


def chunk_array_dir(key: str) -> str:
    """The array folder of a chunk key, relative like the key (zarr v3's
    default encoding: ``<array>/c/0/1``, or ``<array>/c`` for a 0-d array)."""
    return key.rsplit("/c/", 1)[0] if "/c/" in key else key.rsplit("/", 1)[0]


def chunk_damage(data: bytes, recorded: int | None, checksummed: bool) -> str | None:
    """Why a chunk's bytes are not the ones written (None if they are).

    ``checksummed``: its array's codec chain ends with ``crc32c``, so its
    last 4 bytes are a CRC of the rest (else only ``recorded`` is compared).
    """
    if checksummed and not crc_matches(data):
        return "bytes do not match their CRC-32C (bit rot or tampering)"
    if recorded is not None and chunk_crc(data) != recorded:
        return (f"CRC {chunk_crc(data)} is not the {recorded} recorded when the prefix "
                "was written (a swapped or replaced chunk)")
    return None


def group_attrs(fs, base: str) -> dict | None:
    """The attributes of the group at ``base`` (None if missing or not JSON)."""
    try:
        meta = json.loads(fs.cat_file(_join(base, "zarr.json")))
    except (FileNotFoundError, ValueError, UnicodeDecodeError):
        return None
    return meta.get("attributes", {}) if isinstance(meta, dict) else None


def missing_objects(fs, base: str, attrs: Mapping) -> list[str]:
    """Keys the prefix's inventory lists that are gone, sorted."""
    inventory = attrs.get("objects")
    if not isinstance(inventory, list):
        return []
    fs.invalidate_cache(base)
    present = {p[len(base) + 1:] for p in fs.find(base)}
    return sorted(set(inventory) - present)


def damaged_chunks(fs, base: str, attrs: Mapping,
                   checksummed: dict | None = None) -> Iterator[tuple[str, str]]:
    """``(key, reason)`` of each recorded chunk whose bytes changed (a missing
    one is left to :func:`missing_objects`). ``checksummed`` is filled with
    array folder -> ends with crc32c."""
    crcs = attrs.get("crc32c") if isinstance(attrs.get("crc32c"), dict) else {}
    checksummed = {} if checksummed is None else checksummed
    for key, recorded in sorted(crcs.items()):
        array_dir = chunk_array_dir(key)
        if array_dir not in checksummed:
            try:
                checksummed[array_dir] = ends_with_crc32c(
                    fs.cat_file(_join(base, array_dir, "zarr.json")))
            except FileNotFoundError:
                checksummed[array_dir] = False
        try:
            data = fs.cat_file(_join(base, key))
        except FileNotFoundError:
            continue
        reason = chunk_damage(data, recorded, checksummed[array_dir])
        if reason is not None:
            yield key, reason


def prefix_damage(fs, base: str) -> str | None:
    """One line saying why the prefix at ``base`` is not intact, or None."""
    attrs = group_attrs(fs, base)
    if attrs is None or not attrs.get("complete"):
        return "missing or not marked complete"
    missing = missing_objects(fs, base, attrs)
    if missing:
        return f"{len(missing)} object(s) of its inventory are gone ({missing[0]})"
    for key, reason in damaged_chunks(fs, base, attrs):
        return f"{key}: {reason}"
    return None


def links_out(store, prefix: str) -> list[str]:
    """Keys under ``zarr/<prefix>`` (the prefix folder itself included, as
    ``""``) that are symbolic links resolving outside the store's folder.

    The store never writes links; one leading out would let a reader (the
    viewer, an export) serve bytes of whatever it points to. Local stores
    only (object storage has no links): ``[]`` elsewhere.
    """
    import os
    if not store.is_local:
        return []
    root = os.path.realpath(store.root)
    base = store.path("zarr", prefix)

    def outside(path: str) -> bool:
        return os.path.commonpath([root, os.path.realpath(path)]) != root

    found = [""] if os.path.lexists(base) and outside(base) else []
    parts = prefix.split("/")  # a linked parent folder (sequences/<subject>) counts too
    for cut in range(1, len(parts)):
        if os.path.islink(store.path("zarr", *parts[:cut])) and outside(store.path("zarr", *parts[:cut])):
            return [""]
    if found:
        return found
    for folder, dirs, files in os.walk(base, followlinks=False):
        for name in dirs + files:
            path = os.path.join(folder, name)
            if os.path.islink(path) and outside(path):
                found.append(os.path.relpath(path, base))
    return sorted(found)
