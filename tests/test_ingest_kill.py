"""A real SIGKILL during ingest: the store stays readable, and a rerun ends in the
same catalogue and arrays as an uninterrupted run."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.store import Store

COMBOS = ["12", "4", "26+25", "1", "20", "16+10+25"]
TIMESTAMPS = {"ingested_at", "at", "created_at"}
KEYS = {"subjects": ["subject"], "sequences": ["sequence_id"], "au_codes": ["sequence_id", "code"],
        "frames": ["sequence_id", "frame"], "annotations": ["sequence_id", "frame"],
        "ingest_errors": ["sequence_id", "stage", "reason"], "derived": ["sequence_id", "step"]}


def catalogue_state(store: Store) -> dict:
    """Every table, timestamps dropped, sorted by key, as plain Python values."""
    state = {}
    for name, key in KEYS.items():
        frame = store.table(name)
        frame = frame.drop(columns=[c for c in frame.columns if c in TIMESTAMPS])
        frame = frame.sort_values(key).reset_index(drop=True)
        state[name] = json.loads(frame.to_json(orient="records"))
    return state


def array_state(store: Store) -> dict:
    """``{prefix/name: array}`` of every raw array the catalogue refers to."""
    arrays = {}
    for prefix in sorted(store.table("sequences")["array_prefix"]):
        group = store.zarr_root[prefix]
        for name, array in group.arrays():
            arrays[f"{prefix}/{name}"] = array[:]
        for sub, subgroup in group.groups():
            for name, array in subgroup.arrays():
                arrays[f"{prefix}/{sub}/{name}"] = array[:]
    return arrays


def current_version(store: Path) -> int:
    try:
        return json.loads((store / "catalog" / "CURRENT").read_text())["version"]
    except (FileNotFoundError, json.JSONDecodeError):
        return 0


@pytest.mark.slow
def test_sigkill_after_first_commit_then_resume(tiny_corpus_factory, tmp_path):
    raw = tiny_corpus_factory(n_frames=4, sequences=COMBOS, with_groundtruth=False)
    n_sequences = 2 * len(COMBOS)
    reference = tmp_path / "reference"
    ingest(raw, reference, workers=1, progress=False)

    killed = tmp_path / "killed"
    command = [sys.executable, "-m", "d3dfacs", "ingest", str(raw), str(killed), "--workers", "1",
               "--batch-size", "1", "--no-progress"]
    process = subprocess.Popen(command, start_new_session=True, stdout=subprocess.DEVNULL,
                               stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    try:
        # Version 1 is the empty store; version 2 the first batch (one sequence).
        while current_version(killed) < 2 and process.poll() is None:
            assert time.monotonic() < deadline, "no commit within 120 s"
            time.sleep(0.02)
    finally:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    assert process.returncode == -signal.SIGKILL, process.stderr.read().decode()

    interrupted = Store.open(killed)  # opens cleanly: CURRENT names complete files only
    done = interrupted.table("sequences")
    assert 1 <= len(done) < n_sequences
    for prefix in done["array_prefix"]:
        assert interrupted.prefix_is_complete(prefix)

    resumed = ingest(raw, killed, workers=1, progress=False)
    assert sorted(resumed.unchanged) == sorted(done["sequence_id"])
    assert len(resumed.ingested) + len(resumed.unchanged) == n_sequences

    final, expected = Store.open(killed), Store.open(reference)
    assert catalogue_state(final) == catalogue_state(expected)
    got, want = array_state(final), array_state(expected)
    assert sorted(got) == sorted(want) and len(got) >= n_sequences * 10
    for path in want:
        assert got[path].dtype == want[path].dtype and np.array_equal(got[path], want[path]), path
