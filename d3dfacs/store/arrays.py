"""Array prefixes of :class:`d3dfacs.store.Store`: where arrays go, how a
prefix is begun, filled, marked complete and (only if no catalogue version
names it) erased.

A prefix ``sequences/<subject>/<folder>/<step>/<key>`` is immutable once
any catalogue version on disk names it: a reader may still be on that
version (readers do not lock), so :meth:`ArrayMixin.begin_prefix` and
:meth:`ArrayMixin.discard_prefix` refuse it, and writers pick a fresh key.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import zarr

from ..errors import ParameterError, StoreError
from ..names import FAILED
from ..units import cf_attrs
from .codecs import chunk_crc, default_chunks, default_compressor, ends_with_crc32c
from .integrity import chunk_array_dir, prefix_damage
from .paths import _join, _now, check_relative_path, effective_storage_options


class _RecordingMixin:
    """A zarr store that remembers the CRC trailer of every object it writes
    (the last 4 bytes a ``crc32c`` codec appended), for the prefix inventory:
    a swapped or replayed chunk has a valid CRC, but not the recorded one.

    It also remembers which arrays it wrote the metadata of end their codec
    chain with ``crc32c`` (``checksummed``: array folder -> bool): only
    their chunks' last 4 bytes are a CRC (:meth:`ArrayMixin.finish_prefix`)."""

    def _start_recording(self) -> None:
        self.written_crc: dict[str, int | None] = {}
        self.checksummed: dict[str, bool] = {}

    async def set(self, key, value, *args, **kwargs):
        data = value.as_numpy_array()
        self.written_crc[key] = chunk_crc(data[-4:].tobytes())
        if key == "zarr.json" or key.endswith("/zarr.json"):
            self.checksummed[key[:-len("zarr.json")].rstrip("/")] = ends_with_crc32c(data.tobytes())
        return await super().set(key, value, *args, **kwargs)


class _LocalPrefixStore(_RecordingMixin, zarr.storage.LocalStore):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._start_recording()


class _FreshPrefixStore(_RecordingMixin, zarr.storage.FsspecStore):
    """A zarr store over a prefix that :meth:`Store.begin_prefix` just erased.

    ``create_array(..., overwrite=True)`` first deletes whatever is at the
    array's path: on object storage a listing and two HEADs per array, for
    nothing, since the prefix is empty but for what this object wrote. So
    ``delete_dir`` only goes to storage for paths this object wrote under.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._start_recording()

    async def delete_dir(self, prefix: str) -> None:
        base = prefix.rstrip("/")
        if not base or any(k == base or k.startswith(base + "/") for k in self.written_crc):
            await super().delete_dir(prefix)


class _InventoryMixin:
    """A zarr store for reading that judges a missing chunk by its prefix's
    inventory (issue 26): zarr reads an absent chunk as the fill value (it
    never stores chunks equal to it), so a chunk deleted from a finished
    prefix would read as zeros. A key the enclosing prefix's ``objects``
    attribute lists (:meth:`ArrayMixin.finish_prefix`) but that is gone is a
    :class:`StoreError` naming it; a key it does not list is a fill-value
    chunk, as zarr reads it. Inventories are cached (a finished prefix never
    changes); only missing keys pay for the lookup."""

    def _start_inventories(self) -> None:
        self._inventories: dict[str, frozenset | None] = {}

    async def get(self, key, prototype=None, byte_range=None):
        value = await super().get(key, prototype, byte_range)
        if value is None and not key.endswith("zarr.json"):
            where = await self._listing_prefix(key, prototype)
            if where is not None:
                raise StoreError(f"zarr/{key}: chunk is missing, but its prefix's inventory "
                                 f"(zarr/{where}) lists it: deleted after the write; "
                                 "run 'd3dfacs check --repair STORE'")
        return value

    async def _listing_prefix(self, key: str, prototype) -> str | None:
        """The nearest folder above ``key`` whose group inventory lists it."""
        import json
        from zarr.core.buffer import default_buffer_prototype
        parts = key.split("/")
        for cut in range(len(parts) - 1, 0, -1):
            folder = "/".join(parts[:cut])
            if folder not in self._inventories:
                raw = await super().get(f"{folder}/zarr.json", prototype or default_buffer_prototype())
                listed = None
                try:
                    attrs = json.loads(raw.to_bytes()).get("attributes", {}) if raw else {}
                    if isinstance(attrs.get("objects"), list):
                        listed = frozenset(attrs["objects"])
                except (ValueError, UnicodeDecodeError, AttributeError):
                    listed = None
                self._inventories[folder] = listed
            listed = self._inventories[folder]
            if listed is not None:
                return folder if "/".join(parts[cut:]) in listed else None
        return None


class _LocalReadStore(_InventoryMixin, zarr.storage.LocalStore):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._start_inventories()


class _FsspecReadStore(_InventoryMixin, zarr.storage.FsspecStore):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._start_inventories()


def prefix_inventory(group: zarr.Group) -> list[str]:
    """Sorted keys under a group, relative to it, without its ``zarr.json``
    (one listing; on object storage one ListObjectsV2 per 1000 keys)."""
    from zarr.core.sync import sync

    base = group.store_path.path.strip("/")
    start = f"{base}/" if base else ""

    async def collect():
        return [key async for key in group.store_path.store.list_prefix(start)]

    keys = sorted(k[len(start):] for k in sync(collect()))
    return [k for k in keys if k and k != "zarr.json"]


def _overlaps(prefix: str, others) -> bool:
    return any(prefix == p or prefix.startswith(p + "/") or p.startswith(prefix + "/")
               for p in others)


class ArrayMixin:
    """Array methods of :class:`d3dfacs.store.Store`."""

    def _make_zarr_store(self, read_only: bool):
        path = self.path("zarr")
        if self.is_local:
            import os
            os.makedirs(path, exist_ok=True) if not read_only else None
            return _LocalReadStore(path, read_only=read_only)
        return _FsspecReadStore.from_url(
            self._url(path), storage_options=effective_storage_options(self.url, self.storage_options)
            or None, read_only=read_only)

    @property
    def zarr_root(self) -> zarr.Group:
        """The store's root Zarr group."""
        if self._zarr_root is None:
            self._zarr_store = self._make_zarr_store(read_only=self.mode == "r")
            try:
                self._zarr_root = zarr.open_group(self._zarr_store, mode="r" if self.mode == "r" else "a")
            except FileNotFoundError:
                raise StoreError(f"{self.url}: no Zarr group under zarr/") from None
        return self._zarr_root

    def open_array(self, path: str) -> zarr.Array:
        """The Zarr array at ``path`` (relative to ``zarr/``).

        Array metadata is cached per ``Store`` object (visible prefixes are
        never rewritten; :meth:`begin_prefix` drops the cache of the prefix
        it erases).

        Raises
        ------
        StoreError
            No such array, a group there, or a path that is not a plain
            relative path (``..``, absolute), which is never followed.
        """
        path = check_relative_path(str(path).rstrip("/"), "array path", self.url)
        node = self._arrays.get(path)
        if node is not None:
            return node
        try:
            node = self.zarr_root[path]
        except KeyError:
            raise StoreError(f"{self.url}: no array {path!r} in zarr/") from None
        if not isinstance(node, zarr.Array):
            raise StoreError(f"{self.url}: {path!r} is a group, not an array")
        from ..geometry.image3d import fixed_point_view  # int16 fixed-point 3D images read as mm
        node = self._arrays[path] = fixed_point_view(node)
        return node

    def new_array_prefix(self, sequence_id: str, step: str, key: str) -> str:
        """``sequences/<subject>/<folder>/<step>/<key>``: where a step's arrays go.

        ``key`` should be derived from the inputs (a content hash or
        fingerprint), so the same inputs land on the same prefix and new
        inputs on a new one.
        """
        subject, sep, folder = sequence_id.partition("/")
        for label, value in (("subject", subject), ("folder", folder), ("step", step),
                             ("key", key)):
            if not value or "/" in value or value.startswith("__") or value in (".", ".."):
                raise ParameterError(f"new_array_prefix: bad {label} {value!r} "
                                     f"(sequence_id {sequence_id!r})")
        return "/".join(("sequences", subject, folder, step, key))

    def fresh_array_prefix(self, sequence_id: str, step: str, key: str,
                           named: set[str] | None = None) -> str:
        """:meth:`new_array_prefix`, or, if a catalogue version names that
        prefix, the same with a random suffix (never a named prefix).
        ``named``: :meth:`named_prefixes`, when the caller has it."""
        import uuid
        prefix = self.new_array_prefix(sequence_id, step, key)
        if _overlaps(prefix, self.named_prefixes() if named is None else named):
            prefix = self.new_array_prefix(sequence_id, step, f"{key}-{uuid.uuid4().hex[:8]}")
        return prefix

    def visible_prefixes(self) -> set[str]:
        """Array prefixes the current catalogue refers to."""
        return self.referenced_prefixes(self._manifest)

    def referenced_prefixes(self, manifest: Mapping, *, cache: bool = True) -> set[str]:
        """Array prefixes the catalogue version ``manifest`` refers to (a
        failed ``derived`` row's prefix is an unfinished attempt: not named)."""
        paths = set(self._load(manifest, "sequences", cache=cache).column("array_prefix").to_pylist())
        derived = self._load(manifest, "derived", cache=cache).select(["array_path", "status"])
        paths |= {row["array_path"] for row in derived.to_pylist()
                  if row["array_path"] and row["status"] != FAILED}
        return paths

    _referenced_prefixes = referenced_prefixes

    def named_prefixes(self) -> set[str]:
        """Array prefixes that any catalogue version readers may be on names:
        CURRENT and every version on disk, except versions above CURRENT
        that were never published (a commit that stopped before its swap).

        Per-version sets are cached (a version's tables never change).
        """
        current = self.read_current()
        named = set(self.referenced_prefixes(current))
        for version in self.version_numbers():
            if version > current["version"] and not self.is_published(version):
                continue  # a commit that stopped before its swap: never visible
            found = self._named_cache.get(version)
            if found is None:
                try:
                    found = self.referenced_prefixes(self.read_version(version), cache=False)
                except (FileNotFoundError, StoreError):
                    continue  # a commit that crashed before its manifest, or damage
                self._named_cache[version] = found
            named |= found
        return named

    def prefix_is_complete(self, prefix: str) -> bool:
        """Whether ``write_arrays`` finished writing ``prefix``."""
        prefix = check_relative_path(prefix, "array prefix", self.url)
        try:
            group = self.zarr_root[prefix]
        except KeyError:
            return False
        return isinstance(group, zarr.Group) and bool(group.attrs.get("complete"))

    def prefix_damage(self, prefix: str) -> str | None:
        """Why ``prefix`` is not what :meth:`finish_prefix` recorded (not
        complete, an inventory object gone, a chunk whose bytes changed), or
        None when it is intact. Reads every checksummed chunk's bytes (no decoding)."""
        prefix = check_relative_path(prefix, "array prefix", self.url)
        return prefix_damage(self.fs, self.path("zarr", prefix))

    def _refuse_named(self, prefix: str, action: str) -> None:
        if _overlaps(prefix, self.named_prefixes()):
            raise StoreError(f"{self.url}: refusing to {action} {prefix!r}: a catalogue "
                             "version refers to it (a reader may be using it); use a new prefix")

    def begin_prefix(self, prefix: str, attrs: Mapping | None = None) -> zarr.Group:
        """Start writing a fresh array prefix (erasing an unfinished one there).

        Raises
        ------
        StoreError
            If any catalogue version on disk refers to ``prefix``.
        """
        self._require_writable()
        prefix = check_relative_path(prefix, "array prefix", self.url)
        # Against the newest catalogue, not the one this object opened:
        # another process may have catalogued this prefix since.
        self.refresh()
        self._refuse_named(prefix, "write under")
        for path in [p for p in self._arrays if p == prefix or p.startswith(prefix + "/")]:
            del self._arrays[path]
        self._writers.pop(prefix, None)
        group = zarr.open_group(self.zarr_root.store, path=prefix, mode="w", attributes={
            "created_at": _now().isoformat(), "complete": False, **dict(attrs or {})})
        return self._rooted_group(prefix, group)

    def discard_prefix(self, prefix: str) -> bool:
        """Erase an unfinished prefix; never one a catalogue version names.

        Returns whether anything was erased.
        """
        self._require_writable()
        prefix = check_relative_path(prefix, "array prefix", self.url)
        self._refuse_named(prefix, "erase")
        self._writers.pop(prefix, None)
        try:
            self.fs.rm(self.path("zarr", prefix), recursive=True)
        except (FileNotFoundError, OSError):
            return False
        return True

    def _prefix_store(self, prefix: str):
        """A zarr store rooted at ``zarr/<prefix>`` (one per prefix being written).

        Zarr writes the metadata of every missing parent group when it
        creates an array, checking each level with a HEAD on object storage
        (6 levels down to an array of a prefix). Arrays created through a
        store rooted at their prefix check only the levels inside it.
        """
        store = self._writers.get(prefix)
        if store is None:
            root_store = self.zarr_root.store
            if self.is_local:
                store = _LocalPrefixStore(self.path("zarr", prefix), read_only=False)
            else:
                store = _FreshPrefixStore(root_store.fs, read_only=False,
                                          path=_join(root_store.path, prefix))
            self._writers[prefix] = store
        return store

    def _rooted_group(self, prefix: str, group: zarr.Group) -> zarr.Group:
        from zarr.core.group import AsyncGroup
        from zarr.storage import StorePath
        return zarr.Group(AsyncGroup(metadata=group.metadata,
                                     store_path=StorePath(self._prefix_store(prefix), "")))

    def create_array(self, group: zarr.Group, name: str, shape: Sequence[int], dtype: Any,
                     dimension_names: Sequence[str], attrs: Mapping | None = None,
                     chunks: Sequence[int] | None = None) -> zarr.Array:
        """Create an empty array in a group made by :meth:`begin_prefix`
        (for arrays written piece by piece, such as textures frame by frame)."""
        dtype = np.dtype(dtype)
        if len(dimension_names) != len(shape):
            raise ParameterError(f"{name}: {len(dimension_names)} dimension names for "
                                 f"{len(shape)} dimensions")
        chunks = tuple(chunks) if chunks is not None else default_chunks(shape, dtype)
        # The prefix is fresh (begin_prefix erased it): no delete-first.
        return group.create_array(name, shape=tuple(int(s) for s in shape), dtype=dtype,
                                  chunks=chunks, compressors=default_compressor(dtype, dimension_names),
                                  dimension_names=tuple(dimension_names),
                                  attributes=cf_attrs(attrs), fill_value=0, overwrite=False)

    def finish_prefix(self, group: zarr.Group) -> None:
        """Mark a prefix complete (after its last array is written).

        Also records the prefix's inventory (attribute ``objects``: every
        key under it but the group's own ``zarr.json``) and the CRC trailer
        of each chunk this process wrote (``crc32c``: key -> CRC), in the
        same write, so that ``d3dfacs check`` can tell a deleted chunk from
        one zarr never wrote (chunks equal to the fill value are not
        stored), and a swapped chunk from its own. Only chunks of arrays
        whose codec chain ends with ``crc32c`` are recorded (any other
        chunk's last 4 bytes are no checksum: ``check --deep`` decodes those).
        """
        objects = prefix_inventory(group)
        store = group.store_path.store
        written = getattr(store, "written_crc", {})
        checksummed = getattr(store, "checksummed", {})
        crcs = {key: written[key] for key in objects
                if not key.endswith("zarr.json") and written.get(key) is not None
                and checksummed.get(chunk_array_dir(key), False)}
        group.attrs.update({"complete": True, "objects": objects, "crc32c": crcs})
        for prefix, store in list(self._writers.items()):
            if store is group.store_path.store:
                del self._writers[prefix]

    def write_arrays(self, prefix: str,
                     arrays: Mapping[str, tuple[np.ndarray, Sequence[str], Mapping]],
                     chunks: Mapping[str, Sequence[int]] | None = None,
                     attrs: Mapping | None = None) -> str:
        """Write whole arrays under a fresh prefix.

        Parameters
        ----------
        prefix : str
            From :meth:`new_array_prefix`; must not be named by any
            catalogue version (an unfinished earlier attempt there is erased).
        arrays : dict of name -> (ndarray, dimension_names, attrs)
            ``name`` may contain ``/`` (``groundtruth/landmarks_px``);
            ``attrs`` should carry units (``{"units": "mm"}``).
        chunks : dict of name -> chunk shape, optional
            Overrides :func:`default_chunks`.
        attrs : dict, optional
            Attributes of the prefix group (e.g. provenance).

        Returns
        -------
        str
            ``prefix``. Its group gets ``complete: true`` after the last array.
        """
        group = self.begin_prefix(prefix, attrs)
        self.put_arrays(prefix, arrays, chunks)
        self.finish_prefix(group)
        return prefix.strip("/")

    def put_arrays(self, prefix: str,
                   arrays: Mapping[str, tuple[np.ndarray, Sequence[str], Mapping]],
                   chunks: Mapping[str, Sequence[int]] | None = None) -> None:
        """Write whole arrays into a prefix opened by :meth:`begin_prefix`.

        The arrays are created and written concurrently (zarr's async API):
        per-array metadata round trips, not bytes, dominate small arrays.
        """
        import asyncio
        import zarr.api.asynchronous as zarr_async
        from zarr.core.sync import sync
        self._require_writable()
        prefix = check_relative_path(prefix, "array prefix", self.url)
        zarr_store = self._prefix_store(prefix)
        specs = []
        for name, (data, dimension_names, array_attrs) in arrays.items():
            data = np.ascontiguousarray(data)
            if len(dimension_names) != data.ndim:
                raise ParameterError(f"{name}: {len(dimension_names)} dimension names for "
                                     f"{data.ndim} dimensions")
            chunk = (chunks or {}).get(name)
            specs.append(dict(
                name=name, shape=data.shape, dtype=data.dtype,
                chunks=tuple(chunk) if chunk is not None else default_chunks(
                    data.shape, data.dtype),
                compressors=default_compressor(data.dtype, dimension_names),
                dimension_names=tuple(dimension_names), attributes=cf_attrs(array_attrs),
                fill_value=0, data=data))

        async def write_one(spec):
            data = spec.pop("data")
            # begin_prefix erased the prefix; overwrite=True would list and
            # delete first (3 round trips per array on object storage).
            array = await zarr_async.create_array(zarr_store, overwrite=False, **spec)
            if data.size:
                await array.setitem(Ellipsis, data)

        async def write_all():
            await asyncio.gather(*(write_one(spec) for spec in specs))

        sync(write_all())
