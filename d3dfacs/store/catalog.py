"""Catalogue versions and the commit protocol of :class:`d3dfacs.store.Store`.

A commit writes the changed tables to a new ``catalog/vNNNNNN/``, then
that version's ``MANIFEST.json``, then swaps ``CURRENT`` *conditionally*:
only if ``CURRENT`` is still the version the commit was built from
(compare-and-swap: an ``flock``-guarded read-compare-replace on local disk,
``PUT If-Match: <ETag>`` on S3). A commit that loses the race is rebuilt on
the newer version (upserts) or refused (:class:`CommitConflict`, when it
replaces a whole table that changed since its caller read it), never
applied over a newer version. Last, an empty ``vNNNNNN/PUBLISHED`` marks
the version as once current, so ``check`` can tell a ``CURRENT`` rolled
back to an older manifest from a commit that crashed before its swap.
Each manifest also records its parent's SHA-256 (``parent_sha256``).
"""
from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Mapping, Sequence

import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from . import schema as catalogue
from . import current as catalogue_view
from .schema import TABLE_NAMES
from ..errors import ParameterError, StoreError
from .locks import LOCK_TIMEOUT_S, _flock
from .rows import replace_spec, rows_to_drop
from .paths import check_relative_path

PUBLISHED = "PUBLISHED"
CURRENT_GUARD = ".current.guard"  # flock serialising the local CURRENT swap
COMMIT_ATTEMPTS = 8


class CommitConflict(StoreError):
    """A commit built on a catalogue version that is no longer current."""


def manifest_sha256(manifest: Mapping) -> str:
    return hashlib.sha256(catalogue.manifest_to_bytes(manifest)).hexdigest()


class CatalogueMixin:
    """Catalogue reading and committing for :class:`d3dfacs.store.Store`."""

    # -- reading -----------------------------------------------------------------

    def read_current(self) -> dict:
        """The manifest ``catalog/CURRENT`` holds now (not cached)."""
        path = self.path("catalog", "CURRENT")
        try:
            data = self.fs.cat_file(path)
        except FileNotFoundError:
            raise StoreError(f"{self.url}: not a d3dfacs store (no catalog/CURRENT)") from None
        return catalogue.parse_manifest(data, self._url(path))

    _read_current = read_current

    def read_version(self, version: int) -> dict:
        """The manifest of catalogue version ``version`` (its MANIFEST.json).

        Raises
        ------
        FileNotFoundError, StoreError
        """
        path = self.path("catalog", catalogue.version_dir(version), "MANIFEST.json")
        return catalogue.parse_manifest(self.fs.cat_file(path), self._url(path))

    def is_published(self, version: int) -> bool:
        """Whether ``version`` was ever made current (its PUBLISHED marker)."""
        path = self.path("catalog", catalogue.version_dir(version), PUBLISHED)
        self.fs.invalidate_cache(os.path.dirname(path))
        return self.fs.exists(path)

    @property
    def manifest(self) -> dict:
        """A copy of the manifest of the version this object reads."""
        return json.loads(json.dumps(self._manifest))

    @property
    def catalog_version(self) -> int:
        return int(self._manifest["version"])

    def _table_file(self, manifest: Mapping, name: str) -> str:
        relative = check_relative_path(manifest["tables"][name]["path"], f"table {name!r} path",
                                       f"{self.url}/catalog manifest v{manifest.get('version')}")
        return self.path("catalog", relative)

    def _check_table_schema(self, name: str) -> None:
        import pyarrow.parquet as pq
        path = self._table_file(self._manifest, name)
        try:
            with self.fs.open(path, "rb") as f:
                schema = pq.read_schema(f)
        except FileNotFoundError:
            raise StoreError(f"{self._url(path)}: listed in catalog/CURRENT but missing") from None
        except (pa.ArrowInvalid, OSError) as error:
            raise StoreError(f"{self._url(path)}: not a readable Parquet file: {error}") from None
        catalogue.check_schema(name, schema, self._url(path))

    def load_table(self, manifest: Mapping, name: str, *, cache: bool = True) -> pa.Table:
        """Table ``name`` of the version ``manifest`` describes (checksummed)."""
        entry = manifest["tables"][name]
        key = (entry["path"], entry["sha256"])
        if key in self._cache:
            return self._cache[key]
        path = self._table_file(manifest, name)
        try:
            data = self.fs.cat_file(path)
        except FileNotFoundError:
            raise StoreError(f"{self._url(path)}: listed in the catalogue manifest "
                             "but missing") from None
        table = catalogue.table_from_parquet(name, data, source=self._url(path),
                                             sha256=entry["sha256"])
        if cache:
            self._cache[key] = table
        return table

    _load = load_table

    def arrow_table(self, name: str) -> pa.Table:
        """Catalogue table ``name`` of this version, as a ``pyarrow.Table``."""
        if name not in TABLE_NAMES:
            raise ParameterError(f"unknown table {name!r}; tables are {', '.join(TABLE_NAMES)}")
        return self._load(self._manifest, name)

    def table(self, name: str) -> pd.DataFrame:
        """Catalogue table ``name`` of this version, as a ``pandas.DataFrame``."""
        return self.arrow_table(name).to_pandas()

    def table_paths(self) -> dict[str, str]:
        """Table name -> URL (or local path) of its Parquet file in this version."""
        return {name: self._url(self._table_file(self._manifest, name))
                for name in TABLE_NAMES}

    def history(self) -> pd.DataFrame:
        """The catalogue versions still on disk: version, created_at, message."""
        rows = []
        for version in self.version_numbers():
            try:
                manifest = self.read_version(version)
            except (FileNotFoundError, StoreError):
                continue
            rows.append({"version": version, "created_at": manifest["created_at"],
                         "message": manifest["message"],
                         "current": version == self.catalog_version})
        return pd.DataFrame(rows, columns=["version", "created_at", "message", "current"])

    def version_numbers(self) -> list[int]:
        """Numbers of the ``catalog/vNNNNNN`` folders present, by listing."""
        versions = []
        self.fs.invalidate_cache(self.path("catalog"))  # s3fs caches listings
        for path in self.fs.ls(self.path("catalog"), detail=False):
            name = path.rstrip("/").rsplit("/", 1)[-1]
            if len(name) == 7 and name[0] == "v" and name[1:].isdigit():
                versions.append(int(name[1:]))
        return sorted(versions)

    _version_numbers = version_numbers

    # -- writing -------------------------------------------------------------------

    def write_table(self, version: int, name: str, table: pa.Table) -> dict:
        """Write one table of a new version; its manifest entry."""
        data = catalogue.table_to_parquet(table)
        relative = f"{catalogue.version_dir(version)}/{name}.parquet"
        self.put(self.path("catalog", relative), data)
        return {"path": relative, "sha256": hashlib.sha256(data).hexdigest(),
                "rows": table.num_rows, "bytes": len(data)}

    _write_table = write_table

    def put(self, path: str, data: bytes) -> None:
        if self.is_local:
            os.makedirs(os.path.dirname(path), exist_ok=True)
        self.fs.pipe_file(path, data)

    _put = put

    def publish(self, manifest: dict, expected_version: int | None = -1) -> None:
        """Write the version's MANIFEST.json, then swap CURRENT if it still
        holds ``expected_version`` (None: only if there is no CURRENT yet;
        -1: whatever it holds, for callers that checked under the lock).

        Raises
        ------
        CommitConflict
            ``CURRENT`` holds another version (another writer got there first).
        """
        data = catalogue.manifest_to_bytes(manifest)
        version_dir = catalogue.version_dir(manifest["version"])
        self.put(self.path("catalog", version_dir, "MANIFEST.json"), data)
        current = self.path("catalog", "CURRENT")
        if self.is_local:
            with _flock(self.path(CURRENT_GUARD)):
                self._check_expected(self._current_version_or_none(), expected_version)
                self._write_local(current, data)
        else:
            try:
                found, etag, _ = self.get_with_etag(current)
                found_version = catalogue.parse_manifest(found, current)["version"]
            except FileNotFoundError:
                found_version, etag = None, None
            self._check_expected(found_version, expected_version)
            if not self.put_if_match(current, data, etag):
                raise CommitConflict(f"{self.url}: catalog/CURRENT changed while version "
                                     f"{manifest['version']} was being published")
        self.put(self.path("catalog", version_dir, PUBLISHED), b"")
        self._manifest = manifest
        catalogue_view.publish(self, manifest)  # catalog/current/ for plain tools, after CURRENT

    _publish = publish

    def _current_version_or_none(self) -> int | None:
        try:
            return self.read_current()["version"]
        except StoreError:
            if self.fs.exists(self.path("catalog", "CURRENT")):
                raise
            return None

    def _check_expected(self, found: int | None, expected: int | None) -> None:
        if expected == -1 or found == expected:
            return
        raise CommitConflict(f"{self.url}: catalog/CURRENT is version {found}, not the "
                             f"version {expected} this commit was built on")

    def next_version(self, base: Mapping) -> int:
        """A version number above ``base`` and above every folder on disk, so a
        commit never writes into a folder an earlier (maybe published) one used."""
        return max([int(base["version"])] + self.version_numbers()) + 1

    def commit(self, updates: Mapping[str, "pa.Table | pd.DataFrame"], *,
               replace_rows_where: "str | Sequence[str] | Mapping[str, Any] | None" = None,
               message: str = "", lock_timeout: float = LOCK_TIMEOUT_S) -> int:
        """Write a new catalogue version and make it current.

        Parameters
        ----------
        updates : dict of table name -> pyarrow.Table or DataFrame
            New content for these tables; the others are carried over by
            reference (the new manifest points at their existing files).
        replace_rows_where : optional
            How an update combines with the current rows of its table:

            * ``None``: the update replaces the whole table.
            * a column name (or list of names): upsert by key; current rows
              whose key appears in the update are dropped, the update's rows
              appended. Applies to every updated table.
            * a dict ``{table: spec}`` with, per table, a column name (upsert
              as above), a ``(column, values)`` pair (drop current rows whose
              column is in ``values``, then append) or a
              ``pyarrow.compute.Expression`` (drop matching rows, append).
              Tables absent from the dict are replaced whole.
        message : str
            Recorded in the manifest.
        lock_timeout : float
            Seconds to wait for another writer's lock before failing.

        Returns
        -------
        int
            The new catalogue version.

        Raises
        ------
        CommitConflict
            A table replaced whole was changed by another commit after this
            object read it (applying it would lose that update).

        Notes
        -----
        Holds ``STORE/.lock`` while it re-reads ``CURRENT`` (so upserts build
        on the newest version, not the one this object opened), writes the
        changed tables to a new ``catalog/vNNNNNN/``, writes its
        ``MANIFEST.json`` and swaps ``CURRENT`` conditionally. A crash before
        the swap leaves the visible catalogue untouched; a lost race rebuilds.
        """
        self._require_writable()
        unknown = [n for n in updates if n not in TABLE_NAMES]
        if unknown:
            raise ParameterError(f"unknown tables {unknown}; tables are {', '.join(TABLE_NAMES)}")
        conformed = {name: catalogue.conform(name, data) for name, data in updates.items()}
        read = self._manifest
        for _ in range(COMMIT_ATTEMPTS):
            with self.lock(timeout=lock_timeout):
                base = self.read_current()
                self._refuse_lost_update(read, base, conformed, replace_rows_where)
                version = self.next_version(base)
                tables = {name: dict(base["tables"][name]) for name in TABLE_NAMES}
                for name, new in conformed.items():
                    spec = replace_spec(replace_rows_where, name)
                    if spec is not None:
                        current = self._load(base, name)
                        drop = rows_to_drop(current, new, spec, name)
                        new = pa.concat_tables([current.filter(pc.invert(drop)), new])
                    tables[name] = self.write_table(version, name, new)
                    self._cache[(tables[name]["path"], tables[name]["sha256"])] = new
                manifest = catalogue.make_manifest(version, tables, message=message,
                                                   parent=base["version"])
                manifest["parent_sha256"] = manifest_sha256(base)
                try:
                    self.publish(manifest, expected_version=base["version"])
                    return version
                except CommitConflict:
                    continue  # another writer (past a broken lock) won: rebuild
        raise CommitConflict(f"{self.url}: {COMMIT_ATTEMPTS} commit attempts lost the race "
                             "for catalog/CURRENT")

    def _refuse_lost_update(self, read: Mapping | None, base: Mapping, conformed: Mapping,
                            replace_rows_where) -> None:
        if read is None or read["version"] == base["version"]:
            return
        for name in conformed:
            if replace_spec(replace_rows_where, name) is None and \
                    read["tables"][name]["sha256"] != base["tables"][name]["sha256"]:
                raise CommitConflict(
                    f"{self.url}: table {name!r} changed in catalogue version {base['version']} "
                    f"after this commit's data was read from version {read['version']}; "
                    "replacing it whole would lose that update. Re-read and retry.")

    def replace_derived(self, rows: "pa.Table | pd.DataFrame", *, step: str | None = None,
                        sequence_ids: Sequence[str] | None = None,
                        message: str = "") -> int:
        """Add or replace ``derived`` rows in one commit.

        Parameters
        ----------
        rows : table or DataFrame with the ``derived`` columns
        step : str, optional
            Without it, rows are upserted by ``(sequence_id, step)``: a
            current row with the same pair is replaced, others kept. With
            it, every current row of ``step`` (only those of
            ``sequence_ids``, when given) is removed first, and ``rows``
            must all belong to ``step``.
        sequence_ids : list of str, optional
            With ``step``: limit the removal to these sequences.

        Returns
        -------
        int
            The new catalogue version.
        """
        table = catalogue.conform("derived", rows)
        if step is None:
            if sequence_ids is not None:
                raise ParameterError("replace_derived: sequence_ids needs step")
            where: Any = ["sequence_id", "step"]
        else:
            steps = set(table.column("step").to_pylist())
            if steps - {step}:
                raise ParameterError(f"replace_derived(step={step!r}): rows have steps "
                                     f"{sorted(steps)}")
            where = pc.field("step") == step
            if sequence_ids is not None:
                where = where & pc.field("sequence_id").isin(list(sequence_ids))
        label = step or ",".join(sorted(set(table.column("step").to_pylist())))
        return self.commit({"derived": table}, replace_rows_where={"derived": where},
                           message=message or f"derived {label}")
