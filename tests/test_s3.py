"""The whole tiny pipeline on object storage (a real S3 server on loopback)
gives the same arrays and catalogue as on a local folder.

The server is ``moto_server`` bound to 127.0.0.1 (``tests/s3_server.py``),
one per session; if it cannot start these tests fail, they never skip.
"""
from __future__ import annotations

import json
import re

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
import zarr

from d3dfacs.store.schema import TABLE_NAMES
from d3dfacs.cli import main
from d3dfacs.errors import StoreError
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.materialise import materialise
from d3dfacs.splits import make_splits
from d3dfacs.store import Store
from d3dfacs.transforms import run


#: ingest, then Steps 1-3 with the LK registration, then a model.
STEPS = (("rasterise", {}), ("lk", {}), ("register_global", {"method": "lk"}),
         ("sample_meshes", {"method": "lk"}), ("procrustes", {"method": "lk"}),
         ("build_model", {"method": "lk", "texture": False}))
#: Columns that hold wall-clock times (they differ between any two runs).
TIME_COLUMNS = {"ingested_at", "created_at", "at"}
TIMESTAMP = re.compile(r"\d{4}-\d\d-\d\d[ T]\d\d:\d\d:\d\d(\.\d+)?(\+00:00)?")
#: 2 subjects x 2 sequences x 4 frames.
CORPUS = dict(n_frames=4, subjects=2, sequences=["12", "26+25"])


@pytest.fixture(scope="module")
def corpus(tiny_corpus_factory):
    return tiny_corpus_factory(**CORPUS)


def _pipeline(raw, url, storage_options=None) -> Store:
    report = ingest(raw, url, storage_options=storage_options, workers=1, progress=False,
                    with_groundtruth=True)
    assert len(report.ingested) == 4 and not report.quarantined
    store = Store.open(url, storage_options=storage_options, mode="r+")
    for step, params in STEPS:
        result = run(store, step, params=params, executor="serial", progress=False)
        assert not result.failed and not result.blocked, (step, result.failed, result.blocked)
    return Store.open(url, storage_options=storage_options)


@pytest.fixture(scope="module")
def stores(corpus, s3, tmp_path_factory):
    local = _pipeline(corpus, tmp_path_factory.mktemp("local") / "store")
    remote = _pipeline(corpus, f"s3://{s3.new_bucket()}/d3dfacs", s3.storage_options)
    return local, remote


def _comparable(store: Store, name: str) -> pd.DataFrame:
    table = store.table(name)
    table = table.drop(columns=[c for c in TIME_COLUMNS if c in table.columns])
    key = [c for c in ("sequence_id", "step", "frame", "code", "subject") if c in table.columns]
    return table.sort_values(key).reset_index(drop=True) if key else table


def _arrays(store: Store) -> dict[str, zarr.Array]:
    """Every array under the prefixes the catalogue refers to."""
    found = {}
    for prefix in sorted(store.visible_prefixes()):
        found.update(_walk(store.zarr_root[prefix], prefix))
    return found


def _walk(group: zarr.Group, path: str):
    for name, node in group.members():
        if isinstance(node, zarr.Array):
            yield f"{path}/{name}", node
        else:
            yield from _walk(node, f"{path}/{name}")


def test_server_is_loopback_with_dummy_credentials(s3, stores):
    import os
    _, remote = stores
    assert s3.endpoint_url.startswith("http://127.0.0.1:")
    assert remote.fs.client_kwargs["endpoint_url"] == s3.endpoint_url
    assert os.environ["AWS_ACCESS_KEY_ID"].startswith("d3dfacs-test")
    assert remote.url.startswith("s3://")


def test_catalogue_identical_to_local(stores):
    local, remote = stores
    for name in TABLE_NAMES:
        a, b = _comparable(local, name), _comparable(remote, name)
        assert len(a) == len(b), name
        pd.testing.assert_frame_equal(a, b, check_dtype=True, obj=name)
    derived = remote.table("derived")
    assert set(derived["status"]) == {"done"}
    assert len(derived) == 4 * 6 + 2  # 6 steps x 4 sequences + 2 aggregates


@pytest.mark.slow
def test_arrays_identical_to_local(stores):
    local, remote = stores
    a, b = _arrays(local), _arrays(remote)
    assert a.keys() == b.keys() and len(a) > 50
    for path in a:
        x, y = a[path], b[path]
        assert (x.shape, x.dtype, x.chunks) == (y.shape, y.dtype, y.chunks), path
        np.testing.assert_array_equal(x[...], y[...], err_msg=path)
        assert {k: v for k, v in x.attrs.items() if k != "created_at"} == \
            {k: v for k, v in y.attrs.items() if k != "created_at"}, path


def test_queries_and_sql_on_s3(stores):
    local, remote = stores
    assert remote.sql("SELECT count(*) AS n FROM frames")["n"].item() == 16
    query = "SELECT sequence_id, n_frames FROM sequences WHERE aus @> [26] ORDER BY 1"
    pd.testing.assert_frame_equal(remote.sql(query), local.sql(query))
    assert list(remote.sequences(all_of="12")["sequence_id"]) == ["Eva/12", "Joe/12"]


def test_splits_identical_to_local(stores, tmp_path):
    local, remote = stores
    for store, out in ((local, tmp_path / "a"), (remote, tmp_path / "b")):
        make_splits(store, "loso", out=out, aus="12", min_count=1)
    files = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert files == sorted(p.name for p in (tmp_path / "b").iterdir())
    assert "labels.parquet" in files or any(f.endswith(".parquet") for f in files)
    for name in files:
        if name.endswith(".parquet"):
            assert pq.read_table(tmp_path / "a" / name).equals(pq.read_table(tmp_path / "b" / name)), name


@pytest.mark.slow
def test_materialise_from_s3(stores, tmp_path):
    local, remote = stores
    for store, out in ((local, tmp_path / "a.store"), (remote, tmp_path / "b.store")):
        materialise(store, where="12", stage="meshes:lk", out=out, progress=False)
    a = dict(_walk(Store.open(tmp_path / "a.store").zarr_root, ""))
    b = dict(_walk(Store.open(tmp_path / "b.store").zarr_root, ""))
    assert a.keys() == b.keys() and a
    for path in a:
        np.testing.assert_array_equal(a[path][...], b[path][...], err_msg=path)


@pytest.mark.slow
def test_evaluate_on_s3_equals_local(stores, s3, tmp_path):
    from d3dfacs.evaluation import evaluate
    local, remote = stores
    evaluate(local, methods="lk", out=tmp_path / "a", figure4_sequences=0, n_samples=5,
             progress=False)
    assert main(["evaluate", remote.url, "--methods", "lk", "--out", str(tmp_path / "b"),
                 "--figure4", "0", "--samples", "5", "--quiet", *s3.cli_options]) == 0
    for name in ("headline", "dense_per_frame", "tracking_per_frame"):
        a = pq.read_table(tmp_path / "a" / f"{name}.parquet")
        assert a.num_rows and a.equals(pq.read_table(tmp_path / "b" / f"{name}.parquet")), name


@pytest.mark.slow
def test_cli_commands_take_s3_urls(stores, s3, capsys, tmp_path):
    local, remote = stores
    commands = (["status", "--all"], ["query", "12"], ["sql", "SELECT count(*) AS n FROM frames"],
                ["info"], ["lineage", "Joe/12", "procrustes_lk"])
    for command in commands:
        outputs = []
        for url, options in ((str(local.url), []), (remote.url, s3.cli_options)):
            assert main([command[0], url, *command[1:], *options]) == 0, command
            text = capsys.readouterr().out.replace(url, "STORE")
            outputs.append(TIMESTAMP.sub("<time>", text))
        if command[0] != "info":  # info prints byte counts, which differ by backend
            assert outputs[0] == outputs[1], command
    out = tmp_path / "splits"
    assert main(["splits", remote.url, "--out", str(out), "--aus", "12",
                 *s3.cli_options]) == 0
    assert any(out.iterdir())


def test_refresh_sees_another_writers_commit(stores, s3):
    _, remote = stores
    # A reader with s3fs's default caches on: CURRENT is a GET, never cached.
    options = {"client_kwargs": {"endpoint_url": s3.endpoint_url}}
    reader = Store.open(remote.url, storage_options=options)
    writer = Store.open(remote.url, storage_options=s3.storage_options, mode="r+")
    before = reader.catalog_version
    writer.commit({}, message="empty commit")
    assert reader.catalog_version == before
    assert reader.refresh().catalog_version == before + 1
    assert before + 1 in set(reader.history()["version"])


def test_lock_is_exclusive_on_s3(stores, s3):
    _, remote = stores
    a = Store.open(remote.url, storage_options=s3.storage_options, mode="r+")
    b = Store.open(remote.url, storage_options=s3.storage_options, mode="r+")
    with a.lock() as holder:
        with pytest.raises(StoreError, match=f"locked by pid {holder['pid']}"):
            with b.lock(timeout=0.3):
                pass
        assert json.loads(a.fs.cat_file(a._path(".lock")))["token"] == holder["token"]
    with b.lock():
        pass
    assert not a.fs.exists(a._path(".lock"))
