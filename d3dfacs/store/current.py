"""The catalogue's current view: its tables at stable paths, for plain tools.

``catalog/CURRENT`` names the Parquet file of each table in the visible
version (``catalog/vNNNNNN/<table>.parquet``); a tool that does not read
that JSON (DuckDB, pandas, pyarrow, Spark) would glob every version and see
superseded rows. So after each commit has replaced ``CURRENT`` (the commit
point), :func:`publish` copies the current version's table files to::

    catalog/current/<table>.parquet     byte-identical to the version's file
    catalog/current/MANIFEST.json       the manifest they belong to, written last

Each file is replaced in one write (a temporary file and ``os.replace``
locally, one PUT on object storage), so a reader never sees half a table.
Only tables whose SHA-256 differs from ``current/MANIFEST.json`` are
copied, so an interrupted publish is completed by the next commit. A
reader needing several tables from one version checks each file's SHA-256
against ``current/MANIFEST.json`` (or uses ``Store``); ``CURRENT`` stays the
truth. ``schemas/store.md`` documents it.
"""
from __future__ import annotations

import json
import logging
import os
import uuid

log = logging.getLogger(__name__)

VIEW_DIR = "current"


def _write(store, path: str, data: bytes) -> None:
    if store.is_local:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        temporary = f"{path}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
        with open(temporary, "wb") as f:
            f.write(data)
        os.replace(temporary, path)
    else:
        store.fs.pipe_file(path, data)


def _published(store) -> dict:
    try:
        return json.loads(store.fs.cat_file(store._path("catalog", VIEW_DIR, "MANIFEST.json")))
    except (FileNotFoundError, ValueError):
        return {}


def publish(store, manifest: dict) -> list[str]:
    """Copy the tables of ``manifest`` (just made current) to ``catalog/current/``.

    Returns the names of the tables copied. A failure is logged, not raised:
    the commit itself is already complete, and the next one retries.
    """
    from .schema import manifest_to_bytes
    try:
        before = _published(store).get("tables", {})
        copied = []
        for name, entry in sorted(manifest["tables"].items()):
            if before.get(name, {}).get("sha256") == entry["sha256"]:
                continue
            source = store._path("catalog", entry["path"])
            _write(store, store._path("catalog", VIEW_DIR, f"{name}.parquet"),
                   store.fs.cat_file(source))
            copied.append(name)
        _write(store, store._path("catalog", VIEW_DIR, "MANIFEST.json"),
               manifest_to_bytes(manifest))
        log.info("%s: catalogue v%d is current (%s); catalog/%s/ updated: %s", store.url,
                 manifest["version"], manifest.get("message", ""), VIEW_DIR,
                 ", ".join(copied) or "nothing changed")
        return copied
    except OSError as error:
        log.warning("%s: catalog/%s/ not updated (%s); the next commit retries", store.url,
                    VIEW_DIR, error)
        return []
