"""Faults: corrupted stores (``d3dfacs check`` / ``--repair``), two runs at
once, and a full disk. Each test asserts the good data is all still there.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import uuid

import numpy as np
import pytest

from d3dfacs.store.check import QUARANTINE, check_store, repair_store
from d3dfacs.cli import main
from d3dfacs.errors import StoreError
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.store import Store
from d3dfacs.testing import REFERENCE_CORPUS
from d3dfacs.transforms import run
from d3dfacs.transforms.provenance import status

#: 2 subjects x ("12", "26+25") x 4 frames: the corpus of the session's reference_store.
CORPUS = REFERENCE_CORPUS
ALL = {"Eva/12", "Eva/26+25", "Joe/12", "Joe/26+25"}


@pytest.fixture(scope="module")
def corpus(tiny_corpus_factory):
    return tiny_corpus_factory(**CORPUS)


@pytest.fixture(scope="module")
def reference(reference_store):
    """The session's ingested and rasterised store (do not modify: copy it)."""
    assert check_store(reference_store).ok
    return Store.open(reference_store)


@pytest.fixture()
def damaged(reference, tmp_path):
    """A private copy of the reference store, to damage."""
    path = tmp_path / "store"
    shutil.copytree(reference.root, path)
    return path


def _arrays_equal(store: Store, reference: Store, prefixes, at=None) -> None:
    """Arrays of ``reference`` under each prefix equal ``store``'s under the
    same prefix (or under ``at[prefix]``, where an output was recomputed)."""
    for prefix in prefixes:
        here = (at or {}).get(prefix, prefix)
        assert store.prefix_is_complete(here), here
        for name, _ in reference.zarr_root[prefix].arrays():
            # Both through the Store API (3D images decoded to mm on each side).
            np.testing.assert_array_equal(store.open_array(f"{here}/{name}")[...],
                                          reference.open_array(f"{prefix}/{name}")[...],
                                          err_msg=f"{here}/{name}")


def _assert_intact_except(store_path, reference: Store, lost_sequences=(), lost_derived=(),
                          recomputed=()):
    """The store opens and checks out, and every sequence and derived output
    that was not damaged is still catalogued with the reference's arrays
    (``recomputed`` sequences' outputs equal, under a fresh prefix: the old
    one is still named by older catalogue versions, so never rewritten)."""
    store = Store.open(store_path)
    assert check_store(store_path).ok
    sequences = store.table("sequences").set_index("sequence_id")
    assert set(sequences.index) == ALL - set(lost_sequences)
    expected = reference.table("sequences").set_index("sequence_id")
    _arrays_equal(store, reference, [expected.loc[s, "array_prefix"] for s in sequences.index])
    derived = store.table("derived")
    kept = reference.table("derived")
    kept = kept[~kept["sequence_id"].isin(lost_sequences)
                & ~kept["sequence_id"].isin(lost_derived)]
    at = {}
    for row in derived.itertuples():
        old = kept[(kept["sequence_id"] == row.sequence_id) & (kept["step"] == row.step)]
        if row.sequence_id in recomputed and len(old) == 1 and old.iloc[0]["array_path"]:
            assert row.array_path.startswith(old.iloc[0]["array_path"] + "-"), row.array_path
            at[old.iloc[0]["array_path"]] = row.array_path
    assert sorted(at.get(p, p) for p in kept["array_path"]) == sorted(derived["array_path"])
    _arrays_equal(store, reference, kept["array_path"], at)
    return store


def _prefix(reference, sequence_id, step=None):
    if step is None:
        return reference.table("sequences").set_index("sequence_id").loc[sequence_id, "array_prefix"]
    derived = reference.table("derived").set_index(["sequence_id", "step"])
    return derived.loc[(sequence_id, step), "array_path"]


def _a_chunk(array_dir):
    return sorted(p for p in (array_dir / "c").rglob("*") if p.is_file())[0]


def _check_cli(path, *extra, capsys) -> tuple[int, str]:
    code = main(["check", str(path), *extra])
    return code, capsys.readouterr().out


# -- corrupted stores -------------------------------------------------------------

def test_clean_store_passes(reference, capsys):
    code, out = _check_cli(reference.root, "--deep", capsys=capsys)
    assert code == 0 and "OK: no damage found" in out and "8 prefixes" in out


@pytest.mark.slow
def test_deleted_chunk(corpus, reference, damaged, capsys):
    prefix = _prefix(reference, "Joe/12")
    chunk = _a_chunk(damaged / "zarr" / prefix / "texture")
    chunk.unlink()
    code, out = _check_cli(damaged, capsys=capsys)
    relative = chunk.relative_to(damaged / "zarr" / prefix).as_posix()
    assert code == 1 and "missing_object" in out and relative in out and "Joe/12" in out
    code, out = _check_cli(damaged, "--repair", capsys=capsys)
    assert code == 1 and "after repair: OK" in out
    store = _assert_intact_except(damaged, reference, lost_sequences=["Joe/12"])
    assert (damaged / "zarr" / QUARANTINE).is_dir()  # kept as evidence, not deleted
    errors = store.table("ingest_errors")
    assert errors["reason"].str.contains("missing_object").any()
    # Re-ingesting brings the sequence back.
    ingest(corpus, damaged, workers=1, progress=False)
    assert set(Store.open(damaged).table("sequences")["sequence_id"]) == ALL


@pytest.mark.slow
def test_truncated_parquet(reference, damaged, capsys):
    current = json.loads((damaged / "catalog" / "CURRENT").read_text())
    table = damaged / "catalog" / current["tables"]["derived"]["path"]
    data = table.read_bytes()
    table.write_bytes(data[: len(data) // 2])
    code, out = _check_cli(damaged, capsys=capsys)
    assert code == 1 and "table_unreadable" in out and current["tables"]["derived"]["path"] in out
    with pytest.raises(StoreError):
        Store.open(damaged).table("derived")
    report = repair_store(damaged)
    assert any("rolled back" in r for r in report.repaired)
    store = Store.open(damaged, mode="r+")
    assert check_store(damaged).ok
    # The rolled-back version predates some rasterise rows; the raw data is
    # all there, and a rerun recomputes exactly the reference's outputs.
    assert set(store.table("sequences")["sequence_id"]) == ALL
    assert not run(store, "rasterise", executor="serial", progress=False).failed
    _assert_intact_except(damaged, reference)


def test_bad_zarr_json(reference, damaged, capsys):
    prefix = _prefix(reference, "Eva/26+25", "rasterise")
    meta = damaged / "zarr" / prefix / "image3d" / "zarr.json"
    document = json.loads(meta.read_text())
    document["shape"] = "not a shape"
    meta.write_text(json.dumps(document))
    code, out = _check_cli(damaged, capsys=capsys)
    assert code == 1 and "bad_metadata" in out and "image3d/zarr.json" in out
    code, out = _check_cli(damaged, "--repair", capsys=capsys)
    assert "after repair: OK" in out
    store = _assert_intact_except(damaged, reference, lost_derived=["Eva/26+25"])
    states = status(store, steps=["rasterise"]).set_index("sequence_id")["state"]
    assert states["Eva/26+25"] != "done" and (states.drop("Eva/26+25") == "done").all()


def test_current_points_at_missing_version(reference, damaged, capsys):
    current = json.loads((damaged / "catalog" / "CURRENT").read_text())
    shutil.rmtree(damaged / "catalog" / f"v{current['version']:06d}")
    code, out = _check_cli(damaged, capsys=capsys)
    assert code == 1 and "version_missing" in out
    code, out = _check_cli(damaged, "--repair", capsys=capsys)
    assert "rolled back" in out and "after repair: OK" in out
    store = Store.open(damaged)
    assert store.catalog_version > current["version"]  # a new version, numbers never reused
    assert set(store.table("sequences")["sequence_id"]) == ALL
    _arrays_equal(store, reference, store.table("sequences")["array_prefix"])


@pytest.mark.slow
def test_table_checksum_mismatch(reference, damaged, capsys):
    import pyarrow.parquet as pq
    current = json.loads((damaged / "catalog" / "CURRENT").read_text())
    path = damaged / "catalog" / current["tables"]["derived"]["path"]
    table = pq.read_table(path)
    pq.write_table(table.slice(1), path)  # valid Parquet, one row fewer: replaced outside a commit
    code, out = _check_cli(damaged, capsys=capsys)
    assert code == 1 and "table_checksum" in out
    repair_store(damaged)
    store = Store.open(damaged, mode="r+")
    assert check_store(damaged).ok and set(store.table("sequences")["sequence_id"]) == ALL
    assert not run(store, "rasterise", executor="serial", progress=False).failed
    _assert_intact_except(damaged, reference)


@pytest.mark.slow
def test_incomplete_derived_prefix(reference, damaged, capsys):
    prefix = _prefix(reference, "Joe/26+25", "rasterise")
    meta = damaged / "zarr" / prefix / "zarr.json"
    document = json.loads(meta.read_text())
    document["attributes"]["complete"] = False
    meta.write_text(json.dumps(document))
    code, out = _check_cli(damaged, capsys=capsys)
    assert code == 1 and "prefix_incomplete" in out and "Joe/26+25 rasterise" in out
    code, out = _check_cli(damaged, "--repair", capsys=capsys)
    assert "after repair: OK" in out
    store = _assert_intact_except(damaged, reference, lost_derived=["Joe/26+25"])
    store = Store.open(damaged, mode="r+")
    report = run(store, "rasterise", executor="serial", progress=False)
    assert report.computed == ["Joe/26+25"]
    _assert_intact_except(damaged, reference, recomputed=["Joe/26+25"])


def test_deep_check_finds_garbled_chunk(reference, damaged, capsys):
    prefix = _prefix(reference, "Eva/12")
    chunk = _a_chunk(damaged / "zarr" / prefix / "texture")
    data = bytearray(chunk.read_bytes())
    data[20:60] = os.urandom(40)
    chunk.write_bytes(bytes(data))
    assert _check_cli(damaged, capsys=capsys)[0] == 0  # inventory and metadata are fine
    code, out = _check_cli(damaged, "--deep", capsys=capsys)
    assert code == 1 and "unreadable_chunk" in out and f"{prefix}/texture" in out


# -- two runs at once ---------------------------------------------------------------

@pytest.mark.slow
def test_two_concurrent_runs_leave_a_consistent_store(reference, damaged):
    # The copy, without its rasterise rows: both commands have all 4 to do.
    store = Store.open(damaged, mode="r+")
    store.replace_derived(store.table("derived").iloc[:0], step="rasterise")
    env = {**os.environ, "D3DFACS_TASK_DELAY_S": "0.5"}
    command = [sys.executable, "-m", "d3dfacs", "run", str(damaged), "rasterise", "--serial",
               "--quiet", "--commit-every", "0"]
    processes = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True, env=env) for _ in range(2)]
    outputs = [p.communicate(timeout=300) for p in processes]
    for process, (out, err) in zip(processes, outputs):
        assert process.returncode == 0, err[-2000:]
    # They took turns: one computed everything, the other waited (told whom
    # for) and then found everything up to date.
    summaries = sorted(out for out, _ in outputs)
    assert "4 computed" in summaries[0] + summaries[1]
    assert any("4 up to date" in out for out, _ in outputs)
    assert any("another run holds" in err and "pid " in err for _, err in outputs)
    store = Store.open(damaged)
    derived = store.table("derived")
    assert derived.set_index(["sequence_id", "step"]).index.is_unique  # no duplicate rows
    assert set(derived["sequence_id"]) == ALL  # no lost rows
    assert set(status(store, steps=["rasterise"])["state"]) == {"done"}
    assert check_store(damaged, deep=True).ok  # every catalogued array complete and readable
    # Recomputed under fresh prefixes: the old ones are named by older versions.
    _assert_intact_except(damaged, reference, recomputed=ALL)


# -- a full disk ----------------------------------------------------------------------

@contextlib.contextmanager
def _small_disk(path, size: str = "8m"):
    """A tmpfs of ``size`` at ``path`` (needs root; skips otherwise)."""
    path.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                            capture_output=True, text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({result.stderr.strip()})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def _fill(disk, leave_bytes: int):
    """Fill ``disk`` so that about ``leave_bytes`` stay free."""
    free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
    filler = disk / f"filler-{uuid.uuid4().hex[:6]}"
    with open(filler, "wb") as f:
        f.write(b"\0" * max(0, free - leave_bytes))
    return filler


@pytest.mark.slow
def test_disk_full_during_ingest(corpus, reference, tmp_path):
    with _small_disk(tmp_path / "disk") as disk:
        url = disk / "store"
        Store.create(url)
        filler = _fill(disk, 300_000)  # the corpus needs ~1.3 MB
        try:
            report = ingest(corpus, url, workers=1, progress=False)
            failed_write = set(report.quarantined)
        except OSError as error:  # the commit itself hit the full disk
            assert "No space left" in str(error) or error.errno == 28
            failed_write = ALL
        assert failed_write, "the disk was not full enough"
        store = Store.open(url)  # still opens
        assert check_store(url).ok  # nothing incomplete is catalogued
        for prefix in store.table("sequences")["array_prefix"]:
            assert store.prefix_is_complete(prefix)
        assert not (disk / "store" / ".lock").exists()
        filler.unlink()
        report = ingest(corpus, url, workers=1, progress=False)
        store = Store.open(url)
        assert set(store.table("sequences")["sequence_id"]) == ALL and check_store(url).ok
        _arrays_equal(store, reference, store.table("sequences")["array_prefix"])


@pytest.mark.slow
def test_disk_full_during_transform(corpus, reference, tmp_path):
    with _small_disk(tmp_path / "disk", "16m") as disk:
        url = disk / "store"
        ingest(corpus, url, workers=1, progress=False)
        filler = _fill(disk, 400_000)  # rasterise needs more
        store = Store.open(url, mode="r+")
        try:
            report = run(store, "rasterise", executor="serial", progress=False,
                         commit_every_s=0)
            assert report.failed, "the disk was not full enough"
        except OSError as error:
            assert error.errno == 28
        store = Store.open(url)
        assert check_store(url).ok
        done = store.table("derived")
        for prefix in done.loc[done["status"] == "done", "array_path"]:
            assert store.prefix_is_complete(prefix)
        assert set(store.table("sequences")["sequence_id"]) == ALL  # raw data untouched
        assert not (disk / "store" / ".lock").exists()
        filler.unlink()
        store = Store.open(url, mode="r+")
        assert not run(store, "rasterise", executor="serial", progress=False).failed
        store = Store.open(url)
        assert set(status(store, steps=["rasterise"])["state"]) == {"done"}
        _arrays_equal(store, reference, store.table("derived")["array_path"])
