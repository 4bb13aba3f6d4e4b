"""Catalogue schemas: conformance, validation, Parquet round trips, manifests, masks."""
import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pytest

from d3dfacs.store import schema as catalogue
from d3dfacs.errors import SchemaError, StoreError
from d3dfacs.facs import parse_facs


def test_schema_document_lists_every_table_with_types():
    document = catalogue.schema_document()
    assert set(document["tables"]) == set(catalogue.TABLE_NAMES)
    sequences = catalogue.table_schema("sequences")
    assert sequences.field("aus").type == pa.list_(pa.int16())
    assert sequences.field("au_mask_lo").type == pa.uint64()
    assert sequences.field("ingested_at").type == pa.timestamp("us", tz="UTC")
    assert catalogue.table_schema("au_codes").field("intensity_level").type == pa.int8()
    assert catalogue.table_key("frames") == ["sequence_id", "frame"]


def test_conform_casts_dataframe_and_fills_nullable_columns():
    frame = pd.DataFrame({"subject": ["Joe", "Eva"], "subject_id": [1, 0],
                          "facs_expert": [False, True], "n_sequences": [3, 4],
                          "n_frames": [270, 360]})
    table = catalogue.conform("subjects", frame)
    assert table.schema == catalogue.table_schema("subjects")
    assert table.column("subject_id").type == pa.int32()
    assert table.column("age").null_count == 2
    assert table.column("sex").null_count == 2
    assert table.column("n_frames").to_pylist() == [270, 360]


def test_conform_rejects_unknown_missing_and_null_required_columns():
    good = {"sequence_id": ["a/1"], "frame": [3], "path": ["p.pts"], "n_points": [47]}
    with pytest.raises(SchemaError, match="unexpected columns \\['colour'\\]"):
        catalogue.conform("annotations", pd.DataFrame({**good, "colour": ["red"]}))
    with pytest.raises(SchemaError, match="required column 'path' is missing"):
        catalogue.conform("annotations", pd.DataFrame({k: v for k, v in good.items() if k != "path"}))
    with pytest.raises(SchemaError, match="'frame' has 1 null value.*row 1"):
        catalogue.conform("annotations", pd.DataFrame({
            "sequence_id": ["a/1", "a/1"], "frame": [3, None], "path": ["x", "y"],
            "n_points": [47, 47]}))
    with pytest.raises(SchemaError, match="column 'frame'.*int32"):
        catalogue.conform("annotations", pd.DataFrame({**good, "frame": ["three"]}))


def test_conform_accepts_list_of_dicts_and_empty_input():
    rows = catalogue.au_code_rows("Joe/1+2", parse_facs("R2C+1"))
    table = catalogue.conform("au_codes", rows)
    assert table.column("code").to_pylist() == [1, 2]
    assert table.column("intensity_level").to_pylist() == [0, 3]
    assert table.column("laterality").to_pylist() == ["", "R"]
    assert table.column("kind").to_pylist() == ["AU", "AU"]
    assert catalogue.conform("au_codes", []).num_rows == 0


def test_parquet_round_trip_is_exact_and_checksummed():
    table = catalogue.conform("derived", [{
        "sequence_id": "Joe/1+2", "step": "rasterise", "array_path": "sequences/Joe/1+2/r/ab",
        "fingerprint": "ab", "input_fingerprints": ["raw:12", "x:34"], "params_json": "{}",
        "code_version": "0.1.0", "created_at": pd.Timestamp("2026-01-02T03:04:05.123456Z"),
        "status": "done", "error": None}])
    data = catalogue.table_to_parquet(table)
    import hashlib
    digest = hashlib.sha256(data).hexdigest()
    back = catalogue.table_from_parquet("derived", data, source="x.parquet", sha256=digest)
    assert back.equals(table)
    with pytest.raises(StoreError, match="x.parquet: SHA-256"):
        catalogue.table_from_parquet("derived", data, source="x.parquet", sha256="0" * 64)
    with pytest.raises(StoreError, match="not a readable Parquet"):
        catalogue.table_from_parquet("derived", b"garbage", source="x.parquet")
    with pytest.raises(SchemaError, match="table 'frames'.*missing columns"):
        catalogue.table_from_parquet("frames", data, source="x.parquet")


def test_check_schema_names_wrong_type():
    schema = catalogue.table_schema("frames")
    bad = schema.set(schema.get_field_index("frame"), pa.field("frame", pa.string()))
    with pytest.raises(SchemaError, match="column 'frame' has type string"):
        catalogue.check_schema("frames", bad)


def test_manifest_validation_messages():
    tables = {name: {"path": f"v000002/{name}.parquet", "sha256": "ab", "rows": 0}
              for name in catalogue.TABLE_NAMES}
    manifest = catalogue.make_manifest(2, tables, message="m", parent=1)
    assert catalogue.parse_manifest(catalogue.manifest_to_bytes(manifest), "C") == manifest
    with pytest.raises(StoreError, match="C: not a JSON manifest"):
        catalogue.parse_manifest(b"{", "C")
    newer = dict(manifest, schema_version=99)
    with pytest.raises(StoreError, match="schema version 99"):
        catalogue.parse_manifest(json.dumps(newer).encode(), "C")
    partial = dict(manifest, tables={k: v for k, v in tables.items() if k != "frames"})
    with pytest.raises(StoreError, match="table 'frames' is missing"):
        catalogue.parse_manifest(json.dumps(partial).encode(), "C")


@pytest.mark.parametrize("codes, lo, hi", [
    ([], 0, 0), ([1, 2], 0b110, 0), ([63], 1 << 63, 0), ([64, 70], 0, 1 | (1 << 6)),
    ([0, 127], 1, 1 << 63),
])
def test_au_mask_bits(codes, lo, hi):
    assert catalogue.au_mask(codes) == (lo, hi)


def test_au_mask_rejects_out_of_range():
    with pytest.raises(SchemaError, match="128"):
        catalogue.au_mask([128])


def test_masks_fit_uint64_columns():
    lo, hi = catalogue.au_mask([1, 63, 64, 99])
    table = catalogue.conform("sequences", pd.DataFrame({
        "sequence_id": ["a/b"], "subject": ["a"], "folder": ["b"], "combo": ["1"],
        "aus": [[1, 63, 64, 99]], "au_mask_lo": [np.uint64(lo)], "au_mask_hi": [np.uint64(hi)],
        "n_codes": [4], "peak_frame": [None], "n_frames": [2], "first_frame": [0],
        "last_frame": [1], "has_gap": [False], "source": ["folder"], "array_prefix": ["p"],
        "content_hash": ["h"], "format": ["obj"],
        "ingested_at": [pd.Timestamp.now(tz="UTC")]}))
    assert table.column("au_mask_lo")[0].as_py() == lo
    assert table.column("au_mask_hi")[0].as_py() == hi == (1 | (1 << 35))
    assert table.column("peak_frame").null_count == 1
