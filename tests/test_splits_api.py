"""The splits reading API: one spelling of a fold's side (``split=``, the old
``part=`` deprecated), float32 labels for torch, and an HF dataset that keeps
label names, weights, phases and intensities. Oracles: the folder's own
parquet files read with pyarrow."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pyarrow.parquet as pq
import pytest

import d3dfacs
from d3dfacs.errors import ParameterError
from d3dfacs.splits import SplitDataset, iter_batches, load, make_splits

from test_splits import BASIC_AUS, THREE, build_store


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """A loso folder over three subjects, every frame (onset/offset rows carry
    weights below 1), ground-truth landmark features."""
    root = tmp_path_factory.mktemp("splits_api")
    store = build_store(root / "store", THREE)
    out = root / "splits"
    make_splits(store, "loso", out=out, aus=BASIC_AUS, frames="all",
                features="groundtruth-landmarks")
    return out


def _side(folder, fold, split):
    """Row numbers of ``labels.parquet`` on one side of a fold, from the files."""
    splits = pq.read_table(folder / "splits.parquet").to_pandas()
    labels = pq.read_table(folder / "labels.parquet").to_pandas()
    subjects = set(splits.loc[(splits["fold"] == fold) & (splits["split"] == split), "subject"])
    return labels[labels["subject"].isin(subjects)]


def test_open_and_iter_batches_take_the_same_split_keyword(folder):
    for split in ("train", "test"):
        expected = _side(folder, 1, split)
        ds = d3dfacs.splits.open(folder, fold=1, split=split)
        assert ds.split == split and list(ds.rows.index) == list(expected.index)
        X = np.concatenate([x for x, _ in iter_batches(folder, fold=1, split=split,
                                                       batch_size=4)])
        np.testing.assert_array_equal(X, np.stack([ds[i][0] for i in range(len(ds))]))
    with pytest.raises(ParameterError, match="split must be 'train' or 'test'"):
        d3dfacs.splits.open(folder, split="validation")
    with pytest.raises(ParameterError, match="split must be 'train' or 'test'"):
        next(iter_batches(folder, split="validation"))


def test_part_keyword_still_works_with_a_deprecation_warning(folder):
    new = d3dfacs.splits.open(folder, fold=0, split="test")
    with pytest.warns(DeprecationWarning, match="part= is renamed split="):
        old = d3dfacs.splits.open(folder, fold=0, part="test")
    assert list(old.rows.index) == list(new.rows.index)
    with pytest.warns(DeprecationWarning, match="part= is renamed split="):
        direct = SplitDataset(folder, 0, part="test")
    assert list(direct.rows.index) == list(new.rows.index)
    with pytest.warns(DeprecationWarning, match=r"\.part is renamed \.split"):
        assert new.part == "test"
    with pytest.raises(ParameterError, match="split= only"):
        d3dfacs.splits.open(folder, split="test", part="test")
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # the new spelling warns of nothing
        d3dfacs.splits.open(folder, fold=0, split="train")
        d3dfacs.splits.open(folder, 0, "train")


def test_dataset_and_batches_give_float32_labels_load_keeps_int8(folder):
    meta = json.loads((folder / "splits.json").read_text())
    expected = _side(folder, 0, "train")[meta["label_columns"]].to_numpy()
    ds = d3dfacs.splits.open(folder, fold=0, split="train")
    ys = np.stack([ds[i][1] for i in range(len(ds))])
    assert ys.dtype == np.float32 and ds.labels.dtype == np.float32
    np.testing.assert_array_equal(ys, expected)
    assert set(np.unique(ys)) <= {0.0, 1.0} and ys.any()
    batches = [y for _, y in iter_batches(folder, fold=0, split="train", batch_size=5)]
    assert all(y.dtype == np.float32 for y in batches)
    np.testing.assert_array_equal(np.concatenate(batches), expected)
    _, y_train, _, _ = load(folder, fold=0)
    assert y_train.dtype == np.int8


def test_torch_loader_batches_feed_bce_as_they_are(folder):
    torch = pytest.importorskip("torch", reason="torch is not installed")
    ds = d3dfacs.splits.open(folder, fold=0, split="train")
    x, y = next(iter(torch.utils.data.DataLoader(ds, batch_size=4)))
    assert y.dtype == torch.float32
    logits = torch.zeros_like(y)
    loss = torch.nn.BCEWithLogitsLoss()(logits, y)   # an int8 y raises here
    assert abs(float(loss) - np.log(2.0)) < 1e-6


def test_hf_columns_keep_label_names_weights_phases_and_intensities(folder):
    meta = json.loads((folder / "splits.json").read_text())
    rows = _side(folder, 2, "test")
    ds = d3dfacs.splits.open(folder, fold=2, split="test")
    columns, metadata = ds.hf_columns()
    assert metadata["label_columns"] == meta["label_columns"]
    assert metadata["label_names"] == [f"AU{c}" for c in meta["codes"]]
    assert metadata["intensity_columns"] == meta["intensity_columns"] != []
    assert (metadata["fold"], metadata["split"]) == (2, "test")
    assert len({len(v) for v in columns.values()}) == 1 and len(columns["x"]) == len(rows)
    for name in ("sequence_id", "subject", "frame", "phase", "weight",
                 *meta["intensity_columns"]):
        assert columns[name] == rows[name].tolist(), name
    assert set(columns["phase"]) > {"apex"} and min(columns["weight"]) < 1.0
    assert max(max(columns[c]) for c in meta["intensity_columns"]) > 0
    np.testing.assert_array_equal(np.stack(columns["y"]),
                                  rows[meta["label_columns"]].to_numpy(np.float32))


def test_hf_dataset_carries_the_columns_and_the_label_names(folder):
    datasets = pytest.importorskip("datasets", reason="the 'hf' extra is not installed")
    ds = d3dfacs.splits.open(folder, fold=2, split="test")
    hf = ds.to_hf_dataset()
    columns, metadata = ds.hf_columns()
    assert set(hf.column_names) == set(columns) and len(hf) == len(ds)
    assert json.loads(hf.info.description) == metadata and str(hf.split) == "test"
    assert list(hf["weight"]) == pytest.approx(columns["weight"])
    assert list(hf["phase"]) == columns["phase"]
    assert isinstance(hf, datasets.Dataset)
