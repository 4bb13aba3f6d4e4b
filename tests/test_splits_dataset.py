"""``d3dfacs.splits.open``: a fold as a Dataset (len, [i]) equal to ``load``;
a folder made from a relative store URL opens from anywhere."""
from __future__ import annotations

import os
import shutil
import sys

import numpy as np
import pytest

import d3dfacs
from d3dfacs.errors import ParameterError
from d3dfacs.splits import load, make_splits


@pytest.fixture(scope="module")
def vector_splits(pipeline_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("splits") / "model"
    make_splits(pipeline_store, "kfold:2", out=out, aus="12+26", min_count=1,
                features="model:default")
    return out


def test_dataset_items_are_the_rows_of_load(vector_splits):
    X_train, y_train, X_test, y_test = load(vector_splits, fold=0)
    for part, X, y in (("train", X_train, y_train), ("test", X_test, y_test)):
        ds = d3dfacs.splits.open(vector_splits, fold=0, split=part)
        assert len(ds) == len(X) > 0
        for i in range(len(ds)):
            x, label = ds[i]
            assert x.dtype == np.float32 and label.dtype == np.float32
            np.testing.assert_array_equal(x, X[i])
            np.testing.assert_array_equal(label, y[i])
        np.testing.assert_array_equal(ds[-1][0], X[-1])
        with pytest.raises(IndexError):
            ds[len(ds)]
        with pytest.raises(TypeError):
            ds[0:2]
    with pytest.raises(ParameterError, match="split"):
        d3dfacs.splits.open(vector_splits, split="validation")
    with pytest.raises(ParameterError, match="no fold 7"):
        d3dfacs.splits.open(vector_splits, fold=7)


def test_hf_dataset_without_the_extra_is_a_one_line_error(vector_splits, monkeypatch):
    ds = d3dfacs.splits.open(vector_splits, fold=1, split="test")
    monkeypatch.setitem(sys.modules, "datasets", None)   # the extra absent: import fails
    with pytest.raises(ParameterError, match=r"d3dfacs\[hf\]"):
        ds.to_hf_dataset()


def test_hf_dataset_has_every_row_and_label_of_the_fold(vector_splits):
    datasets = pytest.importorskip("datasets", reason="the 'hf' extra (pip install "
                                   "'d3dfacs[hf]') is not installed")
    ds = d3dfacs.splits.open(vector_splits, fold=1, split="test")
    hf = ds.to_hf_dataset()
    assert isinstance(hf, datasets.Dataset) and len(hf) == len(ds) > 0
    assert {"x", "y", "sequence_id", "subject", "frame"} <= set(hf.column_names)
    _, _, X_test, y_test = load(vector_splits, fold=1)
    np.testing.assert_array_equal(np.asarray(hf["x"], np.float32), X_test)
    np.testing.assert_array_equal(np.asarray(hf["y"], np.float32), y_test)
    assert list(hf["sequence_id"]) == list(ds.rows["sequence_id"])


@pytest.mark.slow
def test_reference_splits_from_a_relative_store_url_open_elsewhere(tiny_corpus, tmp_path,
                                                                 monkeypatch):
    from d3dfacs.ingest.ingest_raw import ingest
    from d3dfacs.store import Store
    work = tmp_path / "work"
    work.mkdir()
    ingest(tiny_corpus, work / "store", workers=1, progress=False)
    monkeypatch.chdir(work)
    store = Store.open("store")
    # Codes every subject shows, so that each fold can learn them.
    codes = store.table("au_codes").merge(store.table("sequences")[["sequence_id", "subject"]])
    shared = codes.groupby("code")["subject"].nunique()
    aus = "+".join(str(c) for c in shared[shared == shared.max()].index)
    make_splits(store, "kfold:2", out="splits", aus=aus, min_count=1, features="textures")
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    ds = d3dfacs.splits.open(work / "splits", fold=0, split="train")
    x, _ = ds[0]
    row = ds.rows.iloc[0]
    oracle = d3dfacs.open_store(work / "store")  # the read side: .sequence(...)
    prefix = oracle.sequence(row["sequence_id"]).prefixes["raw"]
    frames = list(oracle.open_array(f"{prefix}/frames")[...])
    np.testing.assert_array_equal(
        x, oracle.open_array(f"{prefix}/texture")[frames.index(row["frame"])])
    # Store and splits moved together: the folder-relative URL finds the store.
    moved = tmp_path / "moved"
    shutil.move(str(work), str(moved))
    ds = d3dfacs.splits.open(moved / "splits", fold=0, split="train")
    np.testing.assert_array_equal(ds[0][0], x)
    assert not os.path.exists(work)
