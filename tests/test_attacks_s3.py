"""The concurrency and lock rows of issue 16's attack table on the moto S3
server (``tests/s3_server.py``): two ingests at once, a stale-lock
takeover race, an empty lock, and compare-and-swap on ``CURRENT``."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import fsspec
import pytest

from d3dfacs.store import schema as catalogue
from d3dfacs.store.check import check_store
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.store import CommitConflict, Store
from test_attacks import ALL, CLI, CORPUS, _dead_pid, _note, stale_lock_race


@pytest.fixture(scope="module")
def corpus(tiny_corpus_factory):
    return tiny_corpus_factory(**CORPUS)


@pytest.mark.slow
def test_two_concurrent_ingests_on_s3(corpus, s3):
    url = f"s3://{s3.new_bucket()}/store"
    command = CLI + ["ingest", str(corpus), url, "--workers", "1", "--batch-size", "1",
                     "--no-progress", *s3.cli_options]
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # The rival starts once the first holds the writer lock (a fixed sleep let a
    # slow start on a loaded machine reach it second).
    fs = fsspec.filesystem("s3", **s3.storage_options)
    deadline = time.monotonic() + 120
    while not fs.exists(url[len("s3://"):] + "/.run.lock"):
        assert first.poll() is None and time.monotonic() < deadline, first.communicate()
        fs.invalidate_cache()
        time.sleep(0.05)
    second = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    outputs = [p.communicate(timeout=300) for p in (first, second)]
    assert [p.returncode for p in (first, second)] == [0, 0], [e[-800:] for _, e in outputs]
    store = Store.open(url, storage_options=s3.storage_options)
    assert set(store.table("sequences")["sequence_id"]) == ALL
    assert check_store(url, storage_options=s3.storage_options, deep=True).ok
    assert any("another writer holds" in err for _, err in outputs)


@pytest.fixture(scope="module")
def s3_store(corpus, s3):
    url = f"s3://{s3.new_bucket()}/store"
    ingest(corpus, url, workers=1, progress=False, storage_options=s3.storage_options)
    return url


@pytest.mark.slow
def test_stale_lock_takeover_race_on_s3(s3_store, s3):
    """Main: 1 of 4 commits lost on S3 (delete-then-create takeover)."""
    store = Store.open(s3_store, storage_options=s3.storage_options, mode="r+")
    holder = {"host": os.uname().nodename, "pid": _dead_pid(), "command": "crashed",
              "time": "2026-01-01T00:00:00+00:00", "token": "dead"}
    store.fs.pipe_file(store.path(".lock"), json.dumps(holder).encode())
    expected = stale_lock_race(s3_store, json.dumps(s3.storage_options))
    reasons = set(Store.open(s3_store, storage_options=s3.storage_options)
                  .table("ingest_errors")["reason"])
    assert expected <= reasons
    assert not store.fs.exists(store.path(".lock"))


def test_empty_lock_on_s3_becomes_stale(s3_store, s3):
    store = Store.open(s3_store, storage_options=s3.storage_options, mode="r+")
    """Main: an empty lock blocked every writer until deleted by hand. (Its
    youth is tested locally: S3's LastModified has 1 s resolution.)"""
    store.fs.pipe_file(store.path(".lock"), b"")
    time.sleep(2.2)
    told = []
    with store.lock(timeout=2.0, on_wait=told.append):  # older than the timeout: taken over
        pass
    assert told in ([], ["an empty or unreadable lock"])
    assert not store.fs.exists(store.path(".lock"))


def test_compare_and_swap_on_s3_current(s3_store, s3):
    a = Store.open(s3_store, storage_options=s3.storage_options, mode="r+")
    b = Store.open(s3_store, storage_options=s3.storage_options, mode="r+")
    stale = a.read_current()
    b.commit({"ingest_errors": _note("b")}, replace_rows_where={"ingest_errors": ("stage", [])})
    manifest = catalogue.make_manifest(a.next_version(stale), stale["tables"],
                                       parent=stale["version"])
    with pytest.raises(CommitConflict):
        a.publish(manifest, expected_version=stale["version"])
    assert Store.open(s3_store, storage_options=s3.storage_options).catalog_version == \
        b.catalog_version
