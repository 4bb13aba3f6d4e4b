"""The store's catalogue: Arrow schemas of its tables, validation, and Parquet I/O.

The catalogue is a set of small Parquet tables (``subjects``, ``sequences``,
``au_codes``, ``frames``, ``annotations``, ``derived``, ``ingest_errors``)
whose schemas are fixed by ``schemas/catalog_v1.json``. One *version* of the
catalogue is a folder ``catalog/vNNNNNN/`` plus a manifest (a tiny JSON
listing each table's file, SHA-256, row count); ``catalog/CURRENT`` is the
manifest of the version readers should see. This module knows the tables
and the manifest; :mod:`d3dfacs.store` knows where they live and how a new
version is committed.

This module is named ``catalogue`` because ``d3dfacs.catalog`` is the
package of reference CSV tables (see ``pyproject.toml``).
"""
from __future__ import annotations

import functools
import hashlib
import io
import json
from datetime import datetime, timezone
from importlib import resources
from typing import Any, Iterable, Mapping

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import SchemaError, StoreError
from ..facs import FacsCombo, vocabulary

SCHEMA_VERSION = 1
MANIFEST_FORMAT = "d3dfacs-catalog"
TABLE_NAMES = ("subjects", "sequences", "au_codes", "frames", "annotations",
               "derived", "ingest_errors")
#: Codes 0..127 fit the two 64-bit masks; FACS 2002 stops at 99.
MAX_MASK_CODE = 127

_SIMPLE_TYPES = {
    "bool": pa.bool_(), "int8": pa.int8(), "int16": pa.int16(), "int32": pa.int32(),
    "int64": pa.int64(), "uint64": pa.uint64(), "float32": pa.float32(),
    "float64": pa.float64(), "string": pa.string(),
    "timestamp[us, tz=UTC]": pa.timestamp("us", tz="UTC"),
}


def _parse_type(text: str) -> pa.DataType:
    if text.startswith("list<") and text.endswith(">"):
        return pa.list_(_parse_type(text[5:-1]))
    try:
        return _SIMPLE_TYPES[text]
    except KeyError:
        raise SchemaError(f"schemas/catalog_v1.json: unknown type {text!r}") from None


@functools.lru_cache(maxsize=1)
def schema_document() -> dict:
    """The parsed ``schemas/catalog_v1.json``."""
    text = resources.files("d3dfacs.schemas").joinpath("catalog_v1.json").read_text()
    document = json.loads(text)
    if document.get("schema_version") != SCHEMA_VERSION:
        raise SchemaError("schemas/catalog_v1.json: schema_version is "
                          f"{document.get('schema_version')!r}, expected {SCHEMA_VERSION}")
    return document


def _table_spec(name: str) -> dict:
    try:
        return schema_document()["tables"][name]
    except KeyError:
        raise SchemaError(f"unknown catalogue table {name!r}; tables are "
                          f"{', '.join(TABLE_NAMES)}") from None


@functools.lru_cache(maxsize=None)
def table_schema(name: str) -> pa.Schema:
    """The Arrow schema of catalogue table ``name``.

    Every field is physically nullable; the ``nullable: false`` columns of
    the JSON schema are enforced by :func:`conform` instead, so that a
    Parquet round trip (which may relax nullability) keeps the same schema.
    """
    spec = _table_spec(name)
    return pa.schema([pa.field(c["name"], _parse_type(c["type"]))
                      for c in spec["columns"]])


def table_key(name: str) -> list[str]:
    """Columns that identify a row of ``name`` (empty for ``ingest_errors``)."""
    return list(_table_spec(name)["key"])


def required_columns(name: str) -> list[str]:
    """Columns of ``name`` that may not hold nulls."""
    return [c["name"] for c in _table_spec(name)["columns"] if not c["nullable"]]


def empty_table(name: str) -> pa.Table:
    """A zero-row table with the schema of ``name``."""
    return table_schema(name).empty_table()


def _type_signature(data_type: pa.DataType) -> str:
    # Parquet renames list items ("item" <-> "element"); compare shapes only.
    if pa.types.is_list(data_type) or pa.types.is_large_list(data_type):
        return f"list<{_type_signature(data_type.value_type)}>"
    return str(data_type)


def check_schema(name: str, schema: pa.Schema, source: str = "") -> None:
    """Raise :class:`SchemaError` unless ``schema`` has exactly the columns and
    types of catalogue table ``name`` (list item names are ignored)."""
    where = f"{source}: " if source else ""
    expected = table_schema(name)
    found_names, expected_names = schema.names, expected.names
    missing = [n for n in expected_names if n not in found_names]
    extra = [n for n in found_names if n not in expected_names]
    if missing or extra:
        raise SchemaError(f"{where}table {name!r} does not match catalog schema v"
                          f"{SCHEMA_VERSION}: missing columns {missing}, unexpected "
                          f"columns {extra}")
    for field in expected:
        found = schema.field(field.name).type
        if _type_signature(found) != _type_signature(field.type):
            raise SchemaError(f"{where}table {name!r} column {field.name!r} has type "
                              f"{found}, schema v{SCHEMA_VERSION} says {field.type}")


def conform(name: str, data: "pa.Table | pd.DataFrame | Iterable[Mapping]") -> pa.Table:
    """Cast ``data`` to the schema of catalogue table ``name``, or fail.

    Parameters
    ----------
    name : str
        One of :data:`TABLE_NAMES`.
    data : pyarrow.Table, pandas.DataFrame or list of dict
        Must hold exactly the table's columns (any order); nullable columns
        that are absent are filled with nulls.

    Returns
    -------
    pyarrow.Table
        Columns in schema order with schema types.

    Raises
    ------
    SchemaError
        Naming the table, the column and what is wrong (unknown column,
        missing required column, a value that cannot be cast, a null in a
        required column and its row).
    """
    schema = table_schema(name)
    if isinstance(data, pd.DataFrame):
        columns = {c: data[c] for c in data.columns}
        n_rows = len(data)
    elif isinstance(data, pa.Table):
        columns = {c: data.column(c) for c in data.column_names}
        n_rows = data.num_rows
    else:
        rows = list(data)
        frame = pd.DataFrame.from_records(rows, columns=schema.names if not rows else None)
        return conform(name, frame)
    extra = [c for c in columns if c not in schema.names]
    if extra:
        raise SchemaError(f"table {name!r}: unexpected columns {extra}; schema v"
                          f"{SCHEMA_VERSION} has {schema.names}")
    required = set(required_columns(name))
    arrays = []
    for field in schema:
        if field.name not in columns:
            if field.name in required and n_rows:
                raise SchemaError(f"table {name!r}: required column {field.name!r} "
                                  "is missing")
            arrays.append(pa.nulls(n_rows, type=field.type))
            continue
        arrays.append(_cast_column(name, field, columns[field.name]))
    table = pa.Table.from_arrays(arrays, schema=schema)
    for column in required:
        nulls = table.column(column).null_count
        if nulls:
            row = int(np.flatnonzero(table.column(column).is_null().to_numpy(
                zero_copy_only=False))[0])
            raise SchemaError(f"table {name!r}: column {column!r} has {nulls} null "
                              f"value(s), first at row {row}; it is required")
    return table


def sequence_name_problem(sequence_id: str, subject: str, folder: str) -> str | None:
    """Why a ``sequences`` row's names are unsafe (None if they are not):
    ``subject`` and ``folder`` must each be one plain path component (they
    become file and folder names in exports, see
    :func:`d3dfacs.runtime.outdir.confined`), and ``sequence_id`` must be
    exactly ``subject/folder`` (code that splits it builds paths from it)."""
    from ..runtime.outdir import confined
    try:
        confined("", subject, folder, what="catalogue subject/folder")
    except StoreError as error:
        return str(error)
    if sequence_id != f"{subject}/{folder}":
        return (f"sequence_id {sequence_id!r} is not subject/folder "
                f"({subject!r}/{folder!r}); refused")
    return None


def _cast_column(table: str, field: pa.Field, values: Any) -> pa.ChunkedArray:
    try:
        if isinstance(values, (pa.Array, pa.ChunkedArray)):
            return values.cast(field.type)
        series = values
        if pa.types.is_timestamp(field.type) and series.dtype == object:
            series = pd.to_datetime(series, utc=True)
        if (pa.types.is_integer(field.type) or pa.types.is_boolean(field.type)) \
                and series.dtype == object:
            # Nullable integers/bools arrive as object columns holding None.
            return pa.array(series.tolist(), type=field.type)
        return pa.array(series, type=field.type, from_pandas=True)
    except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError,
            TypeError, ValueError, OverflowError) as error:
        raise SchemaError(f"table {table!r} column {field.name!r}: cannot convert to "
                          f"{field.type}: {error}") from None


# -- Parquet bytes ----------------------------------------------------------

def table_to_parquet(table: pa.Table) -> bytes:
    """Serialise a table to Parquet bytes (zstd, with statistics)."""
    buffer = io.BytesIO()
    pq.write_table(table, buffer, compression="zstd", write_statistics=True)
    return buffer.getvalue()


def table_from_parquet(name: str, data: bytes, *, source: str = "",
                       sha256: str | None = None) -> pa.Table:
    """Parse, checksum and validate one catalogue table's Parquet bytes.

    Raises
    ------
    StoreError
        When the bytes do not match ``sha256`` or are not Parquet.
    SchemaError
        When the columns or types differ from the schema.
    """
    if sha256 is not None:
        found = hashlib.sha256(data).hexdigest()
        if found != sha256:
            raise StoreError(f"{source}: SHA-256 {found[:12]}... does not match the "
                             f"manifest's {sha256[:12]}...; the file is damaged or was "
                             "replaced outside a commit")
    try:
        table = pq.read_table(io.BytesIO(data))
    except (pa.ArrowInvalid, OSError) as error:
        raise StoreError(f"{source}: not a readable Parquet file: {error}") from None
    check_schema(name, table.schema, source)
    return table.select(table_schema(name).names).cast(table_schema(name))


# -- the manifest -------------------------------------------------------------

def version_dir(version: int) -> str:
    """Folder name of a catalogue version, relative to ``catalog/``."""
    return f"v{version:06d}"


def make_manifest(version: int, tables: Mapping[str, Mapping], *, message: str = "",
                  parent: int | None = None) -> dict:
    """The JSON manifest of one catalogue version.

    ``tables`` maps each table name to ``{"path", "sha256", "rows", "bytes"}``
    with ``path`` relative to ``catalog/`` (a table carried over unchanged
    points into the older version's folder).
    """
    return {
        "format": MANIFEST_FORMAT,
        "schema_version": SCHEMA_VERSION,
        "version": int(version),
        "parent": parent,
        "created_at": datetime.now(timezone.utc).isoformat(timespec="microseconds"),
        "message": message,
        "tables": {name: dict(tables[name]) for name in TABLE_NAMES},
    }


def manifest_to_bytes(manifest: Mapping) -> bytes:
    return (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode()


def parse_manifest(data: bytes, source: str) -> dict:
    """Parse and validate a manifest (``CURRENT`` or ``vNNNNNN/MANIFEST.json``).

    Raises
    ------
    StoreError
        Naming ``source`` and what is wrong: not JSON, another format, a
        schema version this code does not read, a missing table entry.
    """
    try:
        manifest = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise StoreError(f"{source}: not a JSON manifest ({error})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != MANIFEST_FORMAT:
        raise StoreError(f"{source}: not a d3dfacs catalogue manifest "
                         f"(format {manifest.get('format') if isinstance(manifest, dict) else None!r})")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise StoreError(f"{source}: catalogue schema version "
                         f"{manifest.get('schema_version')!r}; this d3dfacs reads "
                         f"version {SCHEMA_VERSION}")
    if not isinstance(manifest.get("version"), int) or manifest["version"] < 1:
        raise StoreError(f"{source}: bad catalogue version {manifest.get('version')!r}")
    tables = manifest.get("tables")
    if not isinstance(tables, dict):
        raise StoreError(f"{source}: no 'tables' entry")
    for name in TABLE_NAMES:
        entry = tables.get(name)
        if not isinstance(entry, dict) or not {"path", "sha256"} <= set(entry):
            raise StoreError(f"{source}: table {name!r} is missing or has no path/sha256")
    return manifest


# -- rows derived from FACS codes ----------------------------------------------

def au_mask(codes: Iterable[int]) -> tuple[int, int]:
    """The ``(au_mask_lo, au_mask_hi)`` bitmask pair of a set of code numbers.

    Bit ``n`` of ``lo`` is code ``n`` for 0 <= n < 64, bit ``n - 64`` of
    ``hi`` is code ``n`` for 64 <= n <= 127.
    """
    lo = hi = 0
    for code in codes:
        code = int(code)
        if not 0 <= code <= MAX_MASK_CODE:
            raise SchemaError(f"code {code} is outside the bitmask range 0..{MAX_MASK_CODE}")
        if code < 64:
            lo |= 1 << code
        else:
            hi |= 1 << (code - 64)
    return lo, hi


def au_code_rows(sequence_id: str, combo: FacsCombo) -> list[dict]:
    """Rows of the ``au_codes`` table for one sequence's coded combination."""
    vocab = vocabulary()
    return [{
        "sequence_id": sequence_id, "code": c.code, "token": str(c),
        "intensity": c.intensity, "intensity_level": c.intensity_level,
        "laterality": c.laterality, "kind": str(vocab.at[c.code, "kind"]),
        "region": str(vocab.at[c.code, "region"] or ""),
    } for c in combo]


def sequence_record(subject: str, folder: str, combo: FacsCombo, *, frame_numbers,
                    array_prefix: str, content_hash: str, source: str = "folder",
                    peak_frame: int | None = None, format: str = "obj",
                    ingested_at: datetime | None = None) -> dict:
    """One row of the ``sequences`` table.

    Parameters
    ----------
    subject, folder : str
        The RAW folder names; ``sequence_id`` is ``"<subject>/<folder>"``.
    combo : FacsCombo
        The coded combination (from the coding sheet, else the folder).
    frame_numbers : sequence of int
        The frame numbers from the file names, ascending.
    array_prefix, content_hash, source, peak_frame, format, ingested_at
        Stored as given (``ingested_at`` defaults to now).

    Raises
    ------
    SchemaError
        No frames, or a subject or folder that is not one plain name
        (:func:`sequence_name_problem`): rows are checked where they are made.
    """
    frames = np.asarray(frame_numbers, dtype=np.int64)
    if frames.size == 0:
        raise SchemaError(f"sequence {subject}/{folder}: no frames")
    problem = sequence_name_problem(f"{subject}/{folder}", subject, folder)
    if problem is not None:
        raise SchemaError(f"sequence {subject!r}/{folder!r}: {problem}")
    lo, hi = au_mask(combo.numbers)
    return {
        "sequence_id": f"{subject}/{folder}", "subject": subject, "folder": folder,
        "combo": combo.canonical, "aus": list(combo.numbers),
        "au_mask_lo": np.uint64(lo), "au_mask_hi": np.uint64(hi),
        "n_codes": len(combo.numbers), "peak_frame": peak_frame,
        "n_frames": int(frames.size), "first_frame": int(frames[0]),
        "last_frame": int(frames[-1]),
        "has_gap": bool(np.any(np.diff(frames) != 1)),
        "source": source, "array_prefix": array_prefix, "content_hash": content_hash,
        "format": format, "ingested_at": ingested_at or datetime.now(timezone.utc),
    }


def peak_position(sequence: Mapping, frames: np.ndarray) -> int:
    """Position of a sequence's FACS-coded peak frame among its stored
    ``frames`` (frame numbers); the middle frame when the peak is unknown."""
    peak = sequence.get("peak_frame")
    if peak is not None and not pd.isna(peak):
        hits = np.flatnonzero(np.asarray(frames) == int(peak))
        if len(hits):
            return int(hits[0])
    return len(frames) // 2
