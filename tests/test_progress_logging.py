"""Issue 25 item 9: every long operation shows progress, and ``-v`` logs what
each step reads and writes.

Oracles: an independent count of the blocks a PCA source yields; the
catalogue the run wrote (its ``derived`` prefixes, the raw prefixes); the
bars' own final ``n/total`` on standard error (``D3DFACS_PROGRESS=always``
draws them off a terminal). Nothing is timed.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from d3dfacs.geometry.pca import concatenated_blocks, streaming_pca
from d3dfacs.runtime.progress import ENV_PROGRESS
from d3dfacs.store import Store
from d3dfacs.testing import REFERENCE_CORPUS

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def reference(reference_store):
    return reference_store


def _cli(*args, progress: bool = True) -> subprocess.CompletedProcess:
    """``d3dfacs ARGS`` in a subprocess, bars drawn to its (piped) stderr."""
    env = {**os.environ, "PYTHONPATH": str(ROOT), ENV_PROGRESS: "always" if progress else ""}
    done = subprocess.run([sys.executable, "-m", "d3dfacs", *map(str, args)],
                          capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    return done


def _final_counts(stderr: str, label: str) -> list[tuple[int, int]]:
    """Every ``label: ...| n/total`` state a bar drew (tqdm redraws with ``\\r``)."""
    states = re.split(r"[\r\n]", stderr)
    pattern = re.compile(re.escape(label) + r": +\d+%\|[^|]*\| *(\d+)/(\d+)")
    return [(int(m.group(1)), int(m.group(2))) for s in states if (m := pattern.search(s))]


def _reached_total(stderr: str, label: str) -> int:
    """The bar ``label`` ended at its total (>0): returns that total."""
    counts = _final_counts(stderr, label)
    assert counts, f"no {label!r} bar in:\n{stderr[-2000:]}"
    done, total = counts[-1]
    assert done == total > 0, (label, counts[-3:])
    return total


# -- the PCA's block progress ---------------------------------------------------

def _counting_source(arrays, block_size, reads: list):
    """A block reader without a known length that counts what it yields."""
    def blocks():
        for array in arrays:
            for start in range(0, len(array), block_size):
                reads.append(1)
                yield array[start:start + block_size]
    return blocks


@pytest.mark.parametrize("method", ["gram", "randomized", "incremental", "auto"])
def test_streaming_pca_reports_every_block_read_and_the_same_result(method):
    rng = np.random.default_rng(3)
    arrays = [rng.normal(size=(n, 12)).astype(np.float32) for n in (9, 5, 7)]
    reads, calls = [], []
    result = streaming_pca(_counting_source(arrays, 4, reads), method=method, n_components=3,
                           on_block=lambda done, total: calls.append((done, total)))
    plain = streaming_pca(_counting_source(arrays, 4, []), method=method, n_components=3)
    np.testing.assert_array_equal(result.components, plain.components)
    # Every read counted once (a reader of unknown length is told its total,
    # with the same count, once a whole pass has counted its blocks).
    assert sorted({done for done, _ in calls}) == list(range(1, len(reads) + 1))
    assert [d for d, _ in calls] == sorted(d for d, _ in calls)
    assert calls[-1] == (len(reads), len(reads))     # ends at its total
    totals = {total for _, total in calls if total is not None}
    assert totals == {len(reads)}                     # one total, once known
    # A reader of known length (the shapes) has its total from the first block.
    known_reads, known = [], []
    counted = concatenated_blocks(arrays, block_size=4)

    def tracked():
        for block in counted():
            known_reads.append(1)
            yield block
    tracked.n_blocks, tracked.n_rows = counted.n_blocks, counted.n_rows
    streaming_pca(tracked, method=method, n_components=3,
                  on_block=lambda done, total: known.append((done, total)))
    assert known[0][1] == known[-1][0] == len(known_reads) == known[-1][1]


# -- a per-sequence step: -v names the prefixes, the bar reaches its total ---------

def test_run_v_logs_each_sequences_read_and_written_prefixes(store_copy):
    quiet = _cli("run", store_copy, "rasterise", "--force", "--serial", progress=False)
    assert "INFO" not in quiet.stderr
    done = _cli("run", store_copy, "rasterise", "--force", "--serial", "-v")
    store = Store.open(store_copy)
    derived = store.table("derived")
    rows = derived[derived["step"] == "rasterise"]
    raw = dict(zip(store.table("sequences")["sequence_id"],
                   store.table("sequences")["array_prefix"]))
    lines = [line for line in done.stderr.splitlines()
             if line.startswith("INFO d3dfacs.transforms.execute: rasterise ")]
    assert len(rows) >= 2
    for sequence_id, written in zip(rows["sequence_id"], rows["array_path"]):
        line = next(line for line in lines if f"rasterise {sequence_id}:" in line)
        assert f"read {raw[sequence_id]} (" in line, line
        assert re.search(rf"wrote {re.escape(written)} \(.*: [\d.]+ [kMG]?B\) in ", line), line
    assert any(f"rasterise: {len(rows)} sequence(s)" in line for line in done.stderr.splitlines())
    assert _reached_total(done.stderr, "rasterise") == len(rows)


# -- the selection-wide steps on the smallest store with a model ------------------

@pytest.fixture()
def model_copy(lk_model_store, tmp_path):
    import shutil
    path = tmp_path / "store"
    shutil.copytree(lk_model_store, path)
    return path


def test_procrustes_and_build_model_report_progress_and_io(model_copy):
    done = _cli("run", model_copy, "procrustes", "--param", "method=lk", "--force", "-v")
    store = Store.open(model_copy)
    derived = store.table("derived")
    rows = derived[(derived["step"] == "procrustes_lk") & (derived["sequence_id"] != "*")]
    assert _reached_total(done.stderr, "procrustes: write") == len(rows) >= 2
    _reached_total(done.stderr, "procrustes: fit")
    aggregate = derived[(derived["step"] == "procrustes_lk") & (derived["sequence_id"] == "*")]
    meshes = derived[derived["step"] == "meshes_lk"].set_index("sequence_id")["array_path"]
    for sequence_id, written in zip(rows["sequence_id"], rows["array_path"]):
        assert re.search(rf"procrustes_lk {re.escape(sequence_id)}: read "
                         rf"{re.escape(meshes[sequence_id])} \(vertices_mm.*wrote "
                         rf"{re.escape(written)} \(vertices_mm", done.stderr), sequence_id
    assert f"procrustes_lk: wrote {aggregate['array_path'].iloc[0]} (mean_mm, vertex_weight: " \
        in done.stderr

    done = _cli("run", model_copy, "build_model", "--param", "method=lk", "--force", "-v")
    derived = Store.open(model_copy).table("derived")
    rows = derived[(derived["step"] == "model_default") & (derived["sequence_id"] != "*")]
    for label in ("build_model default: shape PCA", "build_model default: texture EM-PCA"):
        _reached_total(done.stderr, label)
    assert _reached_total(done.stderr, "build_model default: parameterise") == len(rows)
    for written in rows["array_path"]:
        assert f"wrote {written} (b_shape, b_texture" in done.stderr
    assert re.search(r"shape PCA \(\w+\): \d+ samples", done.stderr)


# -- check --deep, compile, evaluate -------------------------------------------------

def test_check_deep_counts_every_catalogued_prefix(reference):
    store = Store.open(reference)
    derived = store.table("derived")
    prefixes = len(store.table("sequences")) + int(
        ((derived["status"] == "done") & derived["array_path"].astype(bool)).sum())
    done = _cli("check", reference, "--deep", "-v")
    assert _reached_total(done.stderr, "check --deep") == prefixes
    assert f"{prefixes} catalogued prefix(es), decoding every chunk" in done.stderr
    quiet = _cli("check", reference, "--deep", "--quiet")
    assert "check --deep:" not in quiet.stderr


def test_compile_counts_its_three_stages(monkeypatch, capsys, caplog):
    import logging
    from d3dfacs.precompile import STAGES, compile_kernels
    monkeypatch.setenv(ENV_PROGRESS, "always")
    with caplog.at_level(logging.INFO, logger="d3dfacs"):
        compile_kernels(progress=True)
    assert _reached_total(capsys.readouterr().err, "compile") == len(STAGES) == 3
    assert any("ingest read" in r.getMessage() and "wrote the store" in r.getMessage()
               for r in caplog.records)


def test_evaluate_counts_its_phases(store_family, tmp_path, monkeypatch, capsys, caplog):
    import logging
    from d3dfacs.evaluation import evaluate
    url = store_family.store(REFERENCE_CORPUS, ["rasterise", "lk"], with_groundtruth=True)
    monkeypatch.setenv(ENV_PROGRESS, "always")
    with caplog.at_level(logging.INFO, logger="d3dfacs"):
        result = evaluate(url, methods="lk", out=tmp_path / "report", progress=True)
    err = capsys.readouterr().err
    assert _reached_total(err, "evaluate") == 5            # no compute phase
    assert _reached_total(err, "evaluate: dense error") >= 1
    messages = [r.getMessage() for r in caplog.records]
    assert any(m.startswith(f"evaluate: reads {url}") for m in messages)
    assert any(m.startswith(f"evaluate: wrote {result.out}") for m in messages)
