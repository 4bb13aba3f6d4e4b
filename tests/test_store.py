"""The store: create/open validation, the commit protocol, the writer lock, arrays, gc."""
import json
import os
import subprocess
import sys
import textwrap
import uuid

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from d3dfacs.store.schema import sequence_record
from d3dfacs.errors import SchemaError, StoreError
from d3dfacs.facs import as_combo
from d3dfacs.store import Store, default_chunks

PYTHON = sys.executable


def sequence_row(subject, folder, prefix):
    return sequence_record(subject, folder, as_combo(folder), frame_numbers=[0, 1],
                           array_prefix=prefix, content_hash="h")


def annotations(ids, frames, tag="p"):
    return pd.DataFrame({"sequence_id": ids, "frame": frames,
                         "path": [f"{tag}{i}.pts" for i in range(len(ids))],
                         "n_points": [47] * len(ids)})


def test_create_then_open_has_empty_valid_tables(tmp_path):
    store = Store.create(tmp_path / "s")
    assert store.catalog_version == 1
    reopened = Store.open(tmp_path / "s")
    for name in ("subjects", "sequences", "au_codes", "frames", "annotations", "derived",
                 "ingest_errors"):
        assert reopened.arrow_table(name).num_rows == 0
        assert os.path.exists(reopened.table_paths()[name])
    current = json.loads((tmp_path / "s" / "catalog" / "CURRENT").read_text())
    assert current["version"] == 1 and current["schema_version"] == 1
    assert reopened.zarr_root.attrs["d3dfacs_store"]["schema_version"] == 1


def test_create_refuses_existing_store_and_foreign_folder(tmp_path):
    Store.create(tmp_path / "s")
    with pytest.raises(StoreError, match="already exists"):
        Store.create(tmp_path / "s")
    assert Store.create(tmp_path / "s", exist_ok=True).mode == "r+"
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(StoreError, match="not empty and is not a d3dfacs store"):
        Store.create(tmp_path / "other")


def test_open_errors_name_the_problem(tmp_path):
    with pytest.raises(StoreError, match="no catalog/CURRENT"):
        Store.open(tmp_path / "nothing")
    Store.create(tmp_path / "s")
    current = tmp_path / "s" / "catalog" / "CURRENT"
    manifest = json.loads(current.read_text())
    current.write_text(json.dumps(dict(manifest, schema_version=2)))
    with pytest.raises(StoreError, match="schema version 2"):
        Store.open(tmp_path / "s")
    current.write_text(json.dumps(manifest))
    # A table whose schema drifted is refused at open, naming table and column.
    frames = tmp_path / "s" / "catalog" / manifest["tables"]["frames"]["path"]
    import pyarrow.parquet as pq
    pq.write_table(pa.table({"sequence_id": pa.array([], pa.string())}), frames)
    with pytest.raises(SchemaError, match="table 'frames'.*missing columns"):
        Store.open(tmp_path / "s")


def test_damaged_table_is_detected_by_checksum(tmp_path):
    store = Store.create(tmp_path / "s")
    store.commit({"annotations": annotations(["a/b"], [1])})
    path = store.table_paths()["annotations"]
    other = annotations(["a/b"], [2])
    import d3dfacs.store.schema as catalogue
    with open(path, "wb") as f:
        f.write(catalogue.table_to_parquet(catalogue.conform("annotations", other)))
    with pytest.raises(StoreError, match="SHA-256 .* does not match"):
        Store.open(tmp_path / "s").table("annotations")


def test_commit_whole_table_upsert_and_delete(tmp_path):
    store = Store.create(tmp_path / "s")
    v2 = store.commit({"annotations": annotations(["a/b", "a/b", "a/c"], [1, 2, 1])})
    assert v2 == 2 and store.catalog_version == 2
    # Upsert by sequence: a/b's two rows become one, a/c stays.
    store.commit({"annotations": annotations(["a/b"], [9], tag="q")},
                 replace_rows_where="sequence_id")
    rows = store.table("annotations").sort_values(["sequence_id", "frame"])
    assert rows[["sequence_id", "frame"]].values.tolist() == [["a/b", 9], ["a/c", 1]]
    # Delete rows without adding: (column, values) with an empty update.
    store.commit({"annotations": annotations([], [])},
                 replace_rows_where={"annotations": ("sequence_id", ["a/c"])})
    assert store.table("annotations")["sequence_id"].tolist() == ["a/b"]
    # An expression.
    store.commit({"annotations": annotations(["x/y"], [1])},
                 replace_rows_where={"annotations": pc.field("frame") > 5})
    assert sorted(store.table("annotations")["sequence_id"]) == ["x/y"]
    # Whole replacement.
    store.commit({"annotations": annotations(["z/z"], [3])})
    assert store.table("annotations")["sequence_id"].tolist() == ["z/z"]
    assert store.catalog_version == 6
    # Untouched tables are carried over by reference to version 1's files.
    assert store.manifest["tables"]["frames"]["path"] == "v000001/frames.parquet"
    assert list(store.history()["version"]) == [1, 2, 3, 4, 5, 6]


def test_old_store_object_keeps_its_version_until_refresh(tmp_path):
    writer = Store.create(tmp_path / "s")
    reader = Store.open(tmp_path / "s")
    writer.commit({"annotations": annotations(["a/b"], [1])})
    assert reader.catalog_version == 1 and reader.table("annotations").empty
    assert reader.refresh().catalog_version == 2
    assert reader.table("annotations")["frame"].tolist() == [1]


def test_read_only_store_refuses_writes(tmp_path):
    Store.create(tmp_path / "s")
    store = Store.open(tmp_path / "s")
    with pytest.raises(StoreError, match="read-only"):
        store.commit({"annotations": annotations(["a/b"], [1])})


def test_commit_validates_before_writing(tmp_path):
    store = Store.create(tmp_path / "s")
    with pytest.raises(SchemaError, match="unexpected columns"):
        store.commit({"annotations": annotations(["a/b"], [1]).assign(extra=1)})
    assert store.refresh().catalog_version == 1
    assert not (tmp_path / "s" / "catalog" / "v000002").exists()


def test_replace_derived_upserts_by_sequence_and_step(tmp_path):
    store = Store.create(tmp_path / "s")

    def rows(ids, step, status="done"):
        return pd.DataFrame({
            "sequence_id": ids, "step": step, "array_path": [f"sequences/{i}/{step}/k" for i in ids],
            "fingerprint": "f", "input_fingerprints": [["raw:1"]] * len(ids),
            "params_json": "{}", "code_version": "0", "created_at": pd.Timestamp.now(tz="UTC"),
            "status": status, "error": None})
    store.replace_derived(rows(["a/1", "a/2"], "rasterise"))
    store.replace_derived(rows(["a/1"], "register"))
    store.replace_derived(rows(["a/2"], "rasterise", status="failed"))
    derived = store.table("derived").set_index(["sequence_id", "step"])["status"].to_dict()
    assert derived == {("a/1", "rasterise"): "done", ("a/2", "rasterise"): "failed",
                       ("a/1", "register"): "done"}
    store.replace_derived(rows(["a/3"], "rasterise"), step="rasterise")
    assert sorted(map(tuple, store.table("derived")[["sequence_id", "step"]].values)) == [
        ("a/1", "register"), ("a/3", "rasterise")]


def test_lock_held_by_live_process_times_out_naming_it(tmp_path):
    store = Store.create(tmp_path / "s")
    holder = subprocess.Popen([PYTHON, "-c", "import time; time.sleep(30)"])
    try:
        import socket
        (tmp_path / "s" / ".lock").write_text(json.dumps({
            "host": socket.gethostname(), "pid": holder.pid, "command": "d3dfacs ingest X",
            "time": "2026-01-01T00:00:00", "token": "t"}))
        with pytest.raises(StoreError, match=f"locked by pid {holder.pid} .*d3dfacs ingest X"):
            store.commit({"annotations": annotations(["a/b"], [1])}, lock_timeout=0.3)
    finally:
        holder.kill()
        holder.wait()
    # The holder is now dead: its lock is stale and is taken over.
    store.commit({"annotations": annotations(["a/b"], [1])}, lock_timeout=0.3)
    assert store.catalog_version == 2
    assert not (tmp_path / "s" / ".lock").exists()


WRITER = textwrap.dedent("""
    import sys, pandas as pd
    from d3dfacs.store import Store
    store = Store.open(sys.argv[1], mode="r+")
    tag = sys.argv[2]
    for i in range(12):
        store.commit({"annotations": pd.DataFrame({"sequence_id": [f"{tag}/{i}"], "frame": [i],
                      "path": ["p"], "n_points": [47]})}, replace_rows_where="sequence_id")
""")


@pytest.mark.slow
def test_concurrent_writers_lose_no_update(tmp_path):
    Store.create(tmp_path / "s")
    writers = [subprocess.Popen([PYTHON, "-c", WRITER, str(tmp_path / "s"), tag])
               for tag in ("A", "B")]
    assert [w.wait(timeout=120) for w in writers] == [0, 0]
    store = Store.open(tmp_path / "s")
    assert store.catalog_version == 25
    assert sorted(store.table("annotations")["sequence_id"]) == sorted(
        [f"A/{i}" for i in range(12)] + [f"B/{i}" for i in range(12)])


READER = textwrap.dedent("""
    import sys
    from d3dfacs.store import Store
    seen = set()
    while len(seen) < 8:
        store = Store.open(sys.argv[1])
        a = store.table("annotations"); f = store.table("frames")
        # Every version writes both tables with `version` rows: a mix would differ.
        assert len(a) == len(f), (store.catalog_version, len(a), len(f))
        seen.add(store.catalog_version)
    print(len(seen))
""")


@pytest.mark.slow
def test_readers_never_see_a_half_commit(tmp_path):
    from d3dfacs.store.schema import conform, empty_table
    store = Store.create(tmp_path / "s")
    reader = subprocess.Popen([PYTHON, "-c", READER, str(tmp_path / "s")],
                              stdout=subprocess.PIPE, text=True)
    frame_row = {"frame_index": 0, "obj_path": "x.obj", "bmp_path": "x.bmp", "n_vertices": 1,
                 "n_uvs": 1, "n_faces": 1, "obj_sha256": "h", "bmp_sha256": "h", "is_peak": False}
    n = 1
    while reader.poll() is None and n < 400:
        n += 1
        ids = [f"s/{i}" for i in range(n)]
        store.commit({"annotations": annotations(ids, list(range(n))),
                      "frames": pd.DataFrame([{"sequence_id": i, "frame": k, **frame_row}
                                              for k, i in enumerate(ids)])})
    out, _ = reader.communicate(timeout=60)
    assert reader.returncode == 0, out
    assert int(out) >= 8


def test_write_arrays_dimension_names_attrs_and_round_trip(tmp_path):
    store = Store.create(tmp_path / "s")
    prefix = store.new_array_prefix("Joe/1+2", "raw", "abc123")
    assert prefix == "sequences/Joe/1+2/raw/abc123"
    texture = np.random.default_rng(0).integers(0, 256, (3, 8, 10, 3), dtype=np.uint8)
    vertices = np.random.default_rng(1).normal(size=(1000, 3)).astype(np.float32)
    store.write_arrays(prefix, {
        "texture": (texture, ("frame", "v", "u", "rgb"), {"units": "sRGB 8-bit"}),
        "vertices_mm": (vertices, ("vertex", "xyz"), {"units": "mm"}),
        "groundtruth/head_pose": (np.eye(4)[None].repeat(3, 0), ("frame", "row", "col"), {}),
    }, chunks={"vertices_mm": (256, 3)})
    back = Store.open(tmp_path / "s")
    array = back.open_array(f"{prefix}/texture")
    assert np.array_equal(array[:], texture)
    assert array.metadata.dimension_names == ("frame", "v", "u", "rgb")
    # Units in CF spelling; the free text the writer gave is kept as description.
    assert array.attrs["units"] == "1" and array.attrs["description"] == "sRGB 8-bit"
    assert back.open_array(f"{prefix}/groundtruth/head_pose").attrs["units"] == "1"
    assert back.open_array(f"{prefix}/vertices_mm").chunks == (256, 3)
    assert np.array_equal(back.open_array(f"{prefix}/vertices_mm")[:], vertices)
    assert back.open_array(f"{prefix}/groundtruth/head_pose").shape == (3, 4, 4)
    assert back.prefix_is_complete(prefix)
    with pytest.raises(StoreError, match="no array"):
        back.open_array(f"{prefix}/nothing")


def test_write_arrays_refuses_a_visible_prefix(tmp_path):
    store = Store.create(tmp_path / "s")
    prefix = store.new_array_prefix("Joe/1+2", "raw", "k1")
    store.write_arrays(prefix, {"x": (np.arange(3), ("i",), {})})
    store.commit({"sequences": pd.DataFrame([sequence_row("Joe", "1+2", prefix=prefix)])})
    with pytest.raises(StoreError, match="refusing to write"):
        store.write_arrays(prefix, {"x": (np.arange(4), ("i",), {})})
    assert store.open_array(f"{prefix}/x").shape == (3,)


def test_default_chunks_by_bytes():
    assert default_chunks((90, 1024, 1280, 3), np.uint8) == (1, 1024, 1280, 3)
    assert default_chunks((2_700_000, 3), np.float32) == ((1 << 20) // 12, 3)
    assert default_chunks((90, 4, 4), np.float64) == (90, 4, 4)
    assert default_chunks((0, 3), np.int32) == (1, 3)


def test_gc_removes_unreferenced_versions_and_arrays(tmp_path):
    store = Store.create(tmp_path / "s")
    old = store.write_arrays(store.new_array_prefix("Joe/1", "raw", "old"),
                             {"x": (np.arange(3), ("i",), {})})
    store.commit({"sequences": pd.DataFrame([sequence_row("Joe", "1", prefix=old)])})
    new = store.write_arrays(store.new_array_prefix("Joe/1", "raw", "new"),
                             {"x": (np.arange(4), ("i",), {})})
    for i in range(7):
        store.commit({"annotations": annotations(["Joe/1"], [i])})
    store.commit({"sequences": pd.DataFrame([sequence_row("Joe", "1", prefix=new)])})
    orphan = store.write_arrays(store.new_array_prefix("Joe/1", "raw", "orphan"),
                                {"x": (np.arange(5), ("i",), {})})
    # Keeping 3 versions (8-10): v8 and v9 still see `old` through v2's
    # sequences file, so v2 and `old` stay; the orphan is in its grace period.
    removed = store.gc(keep=3)
    assert removed == {"versions": [f"v{v:06d}" for v in range(3, 8)], "prefixes": []}
    removed = store.gc(keep=1, grace_seconds=0)
    # v10 points at v1 (empty tables), v9 (annotations) and itself.
    assert removed["versions"] == ["v000002", "v000008"]
    assert sorted(p.name for p in (tmp_path / "s" / "catalog").iterdir()) == [
        "CURRENT", "current", "v000001", "v000009", "v000010"]  # current/: plain tools' view
    assert set(removed["prefixes"]) == {old, orphan}
    assert not (tmp_path / "s" / "zarr" / old).exists()
    assert np.array_equal(Store.open(tmp_path / "s").open_array(f"{new}/x")[:], np.arange(4))
    assert Store.open(tmp_path / "s").catalog_version == 10


def test_fsspec_memory_store_works_like_local():
    url = f"memory://d3dfacs-test-{uuid.uuid4().hex[:8]}"
    store = Store.create(url)
    store.commit({"annotations": annotations(["a/b"], [4])})
    prefix = store.write_arrays(store.new_array_prefix("a/b", "raw", "k"),
                                {"v": (np.arange(6.0).reshape(2, 3), ("vertex", "xyz"), {"units": "mm"})})
    back = Store.open(url)
    assert back.catalog_version == 2
    assert back.table("annotations")["frame"].tolist() == [4]
    assert np.array_equal(back.open_array(f"{prefix}/v")[:], np.arange(6.0).reshape(2, 3))
    assert back.table_paths()["annotations"].startswith("memory://")
