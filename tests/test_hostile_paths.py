"""Hostile paths are never followed out of the RAW tree or the store.

RAW side: symlinked subject/sequence folders, frame files and annotation
files that point outside the tree are reported in ``ingest_errors`` and
skipped, and everything else is ingested. Store side: ``..`` or absolute
paths in a tampered catalogue (array prefixes, ``derived.array_path``,
table paths in the manifest) raise :class:`StoreError`.
"""
from __future__ import annotations

import hashlib
import shutil

import numpy as np
import pandas as pd
import pytest

from d3dfacs.store import schema as catalogue
from d3dfacs.errors import StoreError
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.store import Store, check_relative_path
from d3dfacs.transforms import run

CORPUS = dict(n_frames=4, subjects=2, sequences=["12", "26+25"])
ALL = {"Eva/12", "Eva/26+25", "Joe/12", "Joe/26+25"}


@pytest.fixture()
def raw(tiny_corpus_factory, tmp_path):
    """A private copy of the corpus, and a folder outside it."""
    copy = tmp_path / "raw"
    shutil.copytree(tiny_corpus_factory(**CORPUS), copy)
    (tmp_path / "outside").mkdir()
    return copy


def _ingest(raw, tmp_path):
    url = tmp_path / "store"
    report = ingest(raw, url, workers=1, progress=False)
    return report, Store.open(url)


def _errors_about(store, needle: str) -> pd.DataFrame:
    errors = store.table("ingest_errors")
    return errors[errors["reason"].str.contains(needle, regex=False)]


def _assert_good_data_intact(store, raw, expected: set[str]) -> None:
    """The sequences that were fine are all there, with all their frames."""
    sequences = store.table("sequences").set_index("sequence_id")
    assert set(sequences.index) == expected
    for sequence_id in expected:
        prefix = sequences.loc[sequence_id, "array_prefix"]
        assert store.prefix_is_complete(prefix)
        assert store.open_array(f"{prefix}/texture").shape[0] == 4


def test_sequence_folder_symlinked_outside_is_skipped(raw, tmp_path):
    # A perfectly valid sequence, but stored outside RAW and linked in.
    target = tmp_path / "outside" / "4"
    shutil.copytree(raw / "Joe" / "12", target)
    for path in target.iterdir():
        path.rename(target / path.name.replace("12_", "4_"))
    (raw / "Joe" / "4").symlink_to(target, target_is_directory=True)
    report, store = _ingest(raw, tmp_path)
    assert "Joe/4" in report.quarantined
    rows = _errors_about(store, "outside the RAW tree")
    assert list(rows["sequence_id"]) == ["Joe/4"] and str(target) in rows["reason"].iloc[0]
    _assert_good_data_intact(store, raw, ALL)


def test_sequence_folder_symlinked_to_etc_is_never_listed(raw, tmp_path):
    (raw / "Eva" / "1+2").symlink_to("/etc", target_is_directory=True)
    report, store = _ingest(raw, tmp_path)
    rows = _errors_about(store, "outside the RAW tree")
    assert list(rows["sequence_id"]) == ["Eva/1+2"] and "/etc" in rows["reason"].iloc[0]
    _assert_good_data_intact(store, raw, ALL)


def test_subject_folder_symlinked_outside_is_skipped(raw, tmp_path):
    shutil.copytree(raw / "Joe", tmp_path / "outside" / "Adrian")
    (raw / "Adrian").symlink_to(tmp_path / "outside" / "Adrian", target_is_directory=True)
    _, store = _ingest(raw, tmp_path)
    rows = _errors_about(store, "subject folder links outside")
    assert list(rows["path"]) == ["Adrian"]
    assert not store.table("sequences")["subject"].eq("Adrian").any()
    _assert_good_data_intact(store, raw, ALL)


def test_frame_file_symlinked_outside_quarantines_its_sequence(raw, tmp_path):
    frame = sorted((raw / "Eva" / "12").glob("*.obj"))[1]
    outside = tmp_path / "outside" / frame.name
    shutil.copy(frame, outside)  # the same bytes: only the link is wrong
    frame.unlink()
    frame.symlink_to(outside)
    report, store = _ingest(raw, tmp_path)
    assert "Eva/12" in report.quarantined
    rows = _errors_about(store, "outside the RAW tree")
    assert list(rows["path"]) == [f"Eva/12/{frame.name}"]
    _assert_good_data_intact(store, raw, ALL - {"Eva/12"})


def test_annotation_symlinked_outside_quarantines_its_sequence(raw, tmp_path):
    pts = sorted((raw / "annotations" / "Joe" / "26+25").glob("*.pts"))
    assert pts, "the corpus has annotations"
    (tmp_path / "outside" / "x.pts").write_text((pts[0]).read_text())
    pts[0].unlink()
    pts[0].symlink_to(tmp_path / "outside" / "x.pts")
    report, store = _ingest(raw, tmp_path)
    assert "Joe/26+25" in report.quarantined
    assert len(_errors_about(store, "outside the RAW tree")) == 1
    _assert_good_data_intact(store, raw, ALL - {"Joe/26+25"})


def test_symlink_inside_the_tree_is_followed(raw, tmp_path):
    # A link that stays inside RAW is an ordinary file (no false alarm).
    frames = sorted((raw / "Joe" / "12").glob("*.bmp"))
    frames[1].unlink()
    frames[1].symlink_to(frames[0])
    report, store = _ingest(raw, tmp_path)
    assert not report.quarantined
    prefix = store.table("sequences").set_index("sequence_id").loc["Joe/12", "array_prefix"]
    texture = store.open_array(f"{prefix}/texture")[...]
    np.testing.assert_array_equal(texture[1], texture[0])


def test_coding_sheet_symlinked_outside_is_not_read(raw, tmp_path):
    sheet = raw / "facs_coding.csv"
    shutil.move(sheet, tmp_path / "outside" / "facs_coding.csv")
    sheet.symlink_to(tmp_path / "outside" / "facs_coding.csv")
    _, store = _ingest(raw, tmp_path)
    assert len(_errors_about(store, "outside the RAW tree")) == 1
    # Without the sheet, the folder names code the sequences.
    assert set(store.table("sequences")["source"]) == {"folder"}
    _assert_good_data_intact(store, raw, ALL)


# -- the store side -----------------------------------------------------------

@pytest.mark.parametrize("path", ["../outside", "sequences/../../x", "/etc/passwd",
                                  "sequences//Joe", "./sequences", "s3://other/bucket",
                                  "C:/windows", "a\\b", ""])
def test_check_relative_path_refuses(path):
    with pytest.raises(StoreError, match="not a relative path inside the store"):
        check_relative_path(path, "array prefix")


@pytest.fixture()
def rasterised(raw, tmp_path):
    _, store = _ingest(raw, tmp_path)
    store = Store.open(store.url, mode="r+")
    assert not run(store, "rasterise", executor="serial", progress=False).failed
    return store


def _tamper(store: Store, name: str, table) -> None:
    """Write a catalogue version by hand, as an attacker editing files would
    (bypassing ``commit``), with a correct SHA-256."""
    base = store._read_current()
    version = base["version"] + 1
    tables = {n: dict(base["tables"][n]) for n in catalogue.TABLE_NAMES}
    tables[name] = store._write_table(version, name, catalogue.conform(name, table))
    store._publish(catalogue.make_manifest(version, tables, message="tampered"))


def test_tampered_array_prefix_is_refused(rasterised, tmp_path):
    store = rasterised
    (tmp_path / "secret").mkdir()
    sequences = store.table("sequences")
    sequences.loc[0, "array_prefix"] = "../../secret"
    _tamper(store, "sequences", sequences)
    store = Store.open(store.url, mode="r+")
    with pytest.raises(StoreError, match="not a relative path"):
        store.open_array("../../secret/texture")
    with pytest.raises(StoreError, match="not a relative path"):
        store.prefix_is_complete(sequences.loc[0, "array_prefix"])
    report = run(store, "rasterise", executor="serial", progress=False, force=True)
    bad = sequences.loc[0, "sequence_id"]
    assert bad in report.failed and "not a relative path" in report.failed[bad]
    assert len(report.computed) == 3  # the other sequences still run


@pytest.mark.slow
def test_tampered_derived_path_is_refused(rasterised):
    store = rasterised
    derived = store.table("derived")
    derived.loc[0, "array_path"] = "/etc"
    _tamper(store, "derived", derived)
    store = Store.open(store.url, mode="r+")
    with pytest.raises(StoreError, match="not a relative path"):
        store.open_array("/etc/passwd")
    with pytest.raises(StoreError, match="not a relative path"):
        store.begin_prefix("/etc/d3dfacs")
    report = run(store, "lk", executor="serial", progress=False)
    assert derived.loc[0, "sequence_id"] in report.failed
    assert len(report.computed) == 3


def test_tampered_manifest_table_path_is_refused(rasterised, tmp_path):
    store = rasterised
    outside = tmp_path / "evil.parquet"
    data = catalogue.table_to_parquet(catalogue.empty_table("frames"))
    outside.write_bytes(data)
    manifest = store.manifest
    manifest["tables"]["frames"] = {"path": "../../evil.parquet",
                                    "sha256": hashlib.sha256(data).hexdigest(),
                                    "rows": 0, "bytes": len(data)}
    (tmp_path / "store" / "catalog" / "CURRENT").write_bytes(catalogue.manifest_to_bytes(manifest))
    with pytest.raises(StoreError, match="table 'frames' path '../../evil.parquet' is not a relative"):
        Store.open(tmp_path / "store")
