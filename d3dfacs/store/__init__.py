"""The d3dfacs store: Zarr v3 arrays plus a versioned Parquet catalogue.

Layout (schema version 1, see ``schemas/store.md``)::

    STORE/
      zarr/                      Zarr v3 group (attrs: d3dfacs_store)
        sequences/<subject>/<folder>/<step>/<key>/<arrays...>
      catalog/
        CURRENT                  manifest of the visible version (JSON)
        v000001/<table>.parquet  + MANIFEST.json
        v000002/...
      .lock                      present while a writer commits
      .run.lock                  held by ingest, run and check --repair

A store is a local folder or any fsspec URL; every byte goes through fsspec
(and zarr's ``LocalStore``/``FsspecStore``), nothing relies on renames of
folders or on listings for truth: ``CURRENT`` alone says which files are
live, and it is replaced by one single write (``os.replace`` of a temporary
file on local disk, one PUT on object storage).

The code is in parts: :mod:`.paths` (relative paths, fsspec options),
:mod:`.codecs` (chunking and the one codec chain, with CRC-32C),
:mod:`.locks` (writer locks with atomic takeover), :mod:`.conditional`
(compare-and-swap on single objects), :mod:`.catalog` (versions and the
commit), :mod:`.arrays` (prefixes), :mod:`.gc`; :class:`Store` joins them.
"""
from __future__ import annotations

import json
import os
from typing import Any, Mapping

import fsspec
import pyarrow as pa
import zarr
from fsspec.implementations.local import LocalFileSystem

from . import schema as catalogue
from .schema import TABLE_NAMES, SCHEMA_VERSION
from ..errors import ParameterError, StoreError
from .arrays import ArrayMixin, _FreshPrefixStore, prefix_inventory
from .catalog import CURRENT_GUARD, PUBLISHED, CatalogueMixin, CommitConflict, manifest_sha256
from .codecs import (MESH_CODEC, TARGET_CHUNK_BYTES, TEXTURE_CODEC, crc_matches, chunk_crc,
                     default_chunks, default_compressor, with_checksum)
from .conditional import ConditionalMixin
from .gc import KEEP_VERSIONS, GcMixin
from .locks import LOCK_NAMES, LOCK_TIMEOUT_S, LockMixin, describe_holder, is_lock_file
from .paths import (S3_DEFAULTS, _join, _now, check_relative_path,
                    effective_storage_options)

ROOT_ATTR = "d3dfacs_store"


class Store(CatalogueMixin, LockMixin, ConditionalMixin, ArrayMixin, GcMixin):
    """A d3dfacs store: open with :meth:`open` or make with :meth:`create`.

    Attributes
    ----------
    url : str
        What the store was opened with.
    mode : {"r", "r+"}
    fs : fsspec.AbstractFileSystem
    root : str
        The store's path inside ``fs``.

    Notes
    -----
    A ``Store`` remembers the catalogue version it read (``catalog_version``)
    and serves tables from that version until :meth:`refresh` or
    :meth:`commit`; tables are cached per version (they are immutable).
    """

    def __init__(self, url: str, fs: fsspec.AbstractFileSystem, root: str, mode: str,
                 storage_options: Mapping | None):
        self.url = str(url)
        self.fs = fs
        self.root = root.rstrip("/")
        self.mode = mode
        self.storage_options = dict(storage_options or {})
        self._manifest: dict | None = None
        self._cache: dict[tuple[str, str], pa.Table] = {}
        self._zarr_store = None
        self._zarr_root = None
        self._duckdb = None  # (catalog_version, connection), see d3dfacs.store.query.sql
        # Metadata of arrays opened for reading: catalogued prefixes are
        # immutable, and on object storage each open is a round trip.
        self._arrays: dict[str, zarr.Array] = {}
        self._writers: dict[str, Any] = {}  # prefix -> zarr store being written
        self._named_cache: dict[int, set[str]] = {}  # version -> prefixes it names

    # -- opening ----------------------------------------------------------

    @staticmethod
    def _resolve(url: "str | os.PathLike", storage_options: Mapping | None):
        url = os.fspath(url)
        fs, root = fsspec.core.url_to_fs(url, **effective_storage_options(url, storage_options))
        return url, fs, root

    @classmethod
    def create(cls, url: "str | os.PathLike", *, storage_options: Mapping | None = None,
               exist_ok: bool = False) -> "Store":
        """Make an empty store (catalogue version 1 with empty tables).

        Parameters
        ----------
        url : str or path
            A folder or an fsspec URL (``s3://bucket/prefix``).
        storage_options : dict, optional
            Passed to fsspec (credentials, endpoint).
        exist_ok : bool
            Open an existing store (mode ``r+``) instead of failing.

        Raises
        ------
        StoreError
            If a store (or something else) is already there and not ``exist_ok``.
        """
        url, fs, root = cls._resolve(url, storage_options)
        current = _join(root, "catalog", "CURRENT")
        if fs.exists(current):
            if exist_ok:
                return cls.open(url, storage_options=storage_options, mode="r+")
            raise StoreError(f"{url}: a store already exists here (catalog/CURRENT); "
                             "pass exist_ok=True to open it")
        if fs.exists(root) and fs.isdir(root) and fs.ls(root, detail=False):
            leftovers = {p.rstrip("/").rsplit("/", 1)[-1] for p in fs.ls(root, detail=False)}
            if not all(is_lock_file(n) or n in ("zarr", "catalog", CURRENT_GUARD)
                       for n in leftovers):
                raise StoreError(f"{url}: folder is not empty and is not a d3dfacs store "
                                 f"(holds {sorted(leftovers)[:5]})")
        fs.makedirs(_join(root, "catalog"), exist_ok=True)
        store = cls(url, fs, root, "r+", storage_options)
        with store.lock():
            fs.invalidate_cache(_join(root, "catalog"))
            won = not fs.exists(current)
            if won:
                group = zarr.open_group(store._make_zarr_store(read_only=False), mode="a")
                group.attrs[ROOT_ATTR] = {"schema_version": SCHEMA_VERSION,
                                          "layout": "sequences/<subject>/<folder>/<step>/<key>"}
                tables = {name: store.write_table(1, name, catalogue.empty_table(name))
                          for name in TABLE_NAMES}
                store.publish(catalogue.make_manifest(1, tables, message="create"),
                              expected_version=None)
        if not won:  # another creator won the race
            if exist_ok:
                return cls.open(url, storage_options=storage_options, mode="r+")
            raise StoreError(f"{url}: a store was created here concurrently")
        return store

    @classmethod
    def open(cls, url: "str | os.PathLike", *, storage_options: Mapping | None = None,
             mode: str = "r") -> "Store":
        """Open an existing store and validate it.

        Checks the catalogue manifest (format, schema version, one entry per
        table), every table's Parquet schema against ``catalog_v1.json`` and
        the Zarr root's ``d3dfacs_store`` attribute.

        Raises
        ------
        StoreError
            No store at ``url``, a damaged manifest, a schema version this
            code does not read.
        SchemaError
            A table whose columns or types are not those of the schema.
        """
        if mode not in ("r", "r+"):
            raise ParameterError(f"mode must be 'r' or 'r+', not {mode!r}")
        url, fs, root = cls._resolve(url, storage_options)
        store = cls(url, fs, root, mode, storage_options)
        store._manifest = store._read_current()
        for name in TABLE_NAMES:
            store._check_table_schema(name)
        attrs = store.zarr_root.attrs.asdict().get(ROOT_ATTR)
        if not isinstance(attrs, dict) or attrs.get("schema_version") != SCHEMA_VERSION:
            raise StoreError(f"{url}/zarr: root group attribute {ROOT_ATTR!r} is "
                             f"{attrs!r}; expected schema_version {SCHEMA_VERSION}")
        return store

    def refresh(self) -> "Store":
        """Re-read ``CURRENT`` (see commits made by other processes)."""
        self._manifest = self._read_current()
        return self

    def __repr__(self) -> str:
        return f"Store({self.url!r}, mode={self.mode!r}, catalog_version={self.catalog_version})"

    # -- paths ------------------------------------------------------------

    @property
    def is_local(self) -> bool:
        return isinstance(self.fs, LocalFileSystem)

    def path(self, *parts: str) -> str:
        """The fsspec path of ``parts`` inside the store."""
        return _join(self.root, *parts)

    _path = path

    def _url(self, path: str) -> str:
        return path if self.is_local else self.fs.unstrip_protocol(path)

    def _require_writable(self) -> None:
        if self.mode != "r+":
            raise StoreError(f"{self.url}: opened read-only; use Store.open(..., mode='r+')")

    # -- queries (see d3dfacs.store.query) ---------------------------------------------

    def sequences(self, all_of=None, any_of=None, none_of=None, exactly=None,
                  min_intensity=None, laterality=None, subject=None, expert=None,
                  min_frames=None, max_frames=None) -> pd.DataFrame:
        """Sequences matching AU and subject filters; see :func:`d3dfacs.store.query.select_sequences`."""
        from . import query
        return query.select_sequences(
            self, all_of=all_of, any_of=any_of, none_of=none_of, exactly=exactly,
            min_intensity=min_intensity, laterality=laterality, subject=subject,
            expert=expert, min_frames=min_frames, max_frames=max_frames).to_pandas()

    def frames(self, all_of=None, any_of=None, none_of=None, exactly=None,
               min_intensity=None, laterality=None, subject=None, expert=None,
               min_frames=None, max_frames=None, peak_window=None) -> pd.DataFrame:
        """Frame rows of the matching sequences; see :func:`d3dfacs.store.query.select_frames`."""
        from . import query
        return query.select_frames(
            self, all_of=all_of, any_of=any_of, none_of=none_of, exactly=exactly,
            min_intensity=min_intensity, laterality=laterality, subject=subject,
            expert=expert, min_frames=min_frames, max_frames=max_frames,
            peak_window=peak_window).to_pandas()

    def sql(self, query: str) -> pd.DataFrame:
        """Run DuckDB SQL over the current tables; see :func:`d3dfacs.store.query.sql`."""
        from . import query as _query
        return _query.sql(self, query)
