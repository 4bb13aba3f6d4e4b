"""Cold start (issue 15): where numba's compiled kernels go, and when a job
runs in process rather than on a process pool."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

import d3dfacs
from d3dfacs.runtime.parallel import POOL_START_S, choose

PACKAGE = Path(d3dfacs.__file__).resolve().parent

# A small rasterisation in a fresh interpreter: it compiles (or loads) the
# raster kernel, with its cache=True index, wherever numba is pointed.
_RASTERISE = textwrap.dedent("""
    import numpy as np
    from d3dfacs.geometry.raster import rasterise_faces
    points = np.array([[1.0, 1.0], [30.0, 2.0], [5.0, 28.0]])
    face_index, _ = rasterise_faces(points, np.array([[0, 1, 2]]), (32, 32))
    print(int((face_index == 0).sum()))
""")


def _index_files(root: Path) -> dict[Path, float]:
    return {p: p.stat().st_mtime for p in root.rglob("*.nbi")}


def _run_python(code: str, env: dict) -> str:
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                          text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


@pytest.mark.slow
def test_numba_kernels_cache_in_the_user_cache_folder_not_the_package(tmp_path):
    env = {k: v for k, v in os.environ.items()
           if k not in ("NUMBA_CACHE_DIR", "D3DFACS_NUMBA_CACHE_DIR")}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    package_before = _index_files(PACKAGE)
    started = time.time()
    covered = _run_python(_RASTERISE, env)
    # A triangle of area ~400 px^2 covers a few hundred pixel centres.
    assert 300 < int(covered) < 500
    folder = tmp_path / "xdg" / "d3dfacs" / "numba"
    first = _index_files(folder)
    assert first, f"no numba index files under {folder}"
    package_after = _index_files(PACKAGE)
    written_here = [p for p, t in package_after.items()
                    if p not in package_before or t >= started]
    assert written_here == [], f"numba wrote into the package: {written_here}"
    # A second interpreter loads the kernel: the cache is not rewritten.
    assert _run_python(_RASTERISE, env) == covered
    assert _index_files(folder) == first


@pytest.mark.slow
def test_d3dfacs_override_wins_over_xdg(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    env["D3DFACS_NUMBA_CACHE_DIR"] = str(tmp_path / "mine")
    _run_python(_RASTERISE, env)
    assert _index_files(tmp_path / "mine")
    assert not (tmp_path / "xdg").exists()


def test_choice_rule_against_hand_computed_cases():
    # One sequence: nothing to parallelise, whatever its size.
    assert not choose([100.0], None).processes
    # Two tasks of 0.5 s: a pool (POOL_START_S + 0.5 s) cannot win.
    assert not choose([0.5, 0.5], None).processes
    # Two tasks of 10 s: 20 s in process vs POOL_START_S + 10 s on 2 processes.
    big = choose([10.0, 10.0], None)
    assert big.processes and big.workers == 2 and POOL_START_S + 10.0 < 20.0 / 1.25
    # Unbalanced: one 20 s task and a 1 s one cannot be split usefully.
    assert not choose([20.0, 1.0], None).processes
    # An explicit count is obeyed, capped by the number of tasks.
    assert choose([0.01, 0.01], 2).processes
    assert choose([0.01, 0.01, 0.01], 8).workers == 3
    assert not choose([50.0, 50.0], 1).processes


@pytest.fixture(scope="module")
def two_sequence_store(tiny_corpus_factory, tmp_path_factory):
    from d3dfacs.ingest.ingest_raw import ingest
    raw = tiny_corpus_factory(subjects=1, sequences=2, n_frames=3)
    store_path = tmp_path_factory.mktemp("choice") / "store"
    report = ingest(raw, store_path, progress=False)
    assert report.executor.startswith("in process (automatic"), report.executor
    return d3dfacs.open_store(store_path, mode="r+")


@pytest.mark.slow
def test_small_job_runs_in_process_and_explicit_workers_override(two_sequence_store):
    from d3dfacs.names import RASTERISE
    from d3dfacs.transforms import run
    store = two_sequence_store
    one = store.table("sequences")["sequence_id"].iloc[:1].tolist()
    selection = store.table("sequences").query("sequence_id in @one")
    report = run(store, RASTERISE, where=selection, progress=False)
    assert report.computed == one
    assert report.executor.startswith("in process (automatic: 1 sequence"), report.executor
    assert "ran in process" in report.summary_line()
    # Both sequences, forced, with --workers 2: a pool, and the same outputs.
    before = store.refresh().table("derived").set_index("sequence_id")["fingerprint"]
    report = run(store, RASTERISE, force=True, workers=2, progress=False)
    assert sorted(report.computed) == sorted(store.table("sequences")["sequence_id"])
    assert report.executor.startswith("2 processes (--workers 2 given)"), report.executor
    after = store.refresh().table("derived").set_index("sequence_id")["fingerprint"]
    assert after[one[0]] == before[one[0]]
    # Tiny frames on two sequences: automatic is in process again.
    report = run(store, RASTERISE, force=True, progress=False)
    assert report.executor.startswith("in process (automatic: est."), report.executor


def test_each_job_prices_its_frames_with_the_one_cost_model():
    from d3dfacs.ingest import INGEST_FRAME_COST
    from d3dfacs.names import RASTERISE
    from d3dfacs.transforms.executors import frame_cost
    # rasterise: 0.17 s per paper-size (1024x1280) frame plus 0.005 s fixed.
    paper_mpx = 1024 * 1280 / 1e6
    assert frame_cost(RASTERISE).task_seconds(50, paper_mpx) == pytest.approx(50 * 0.175)
    # Two 50-frame paper-size sequences repay a pool; two 3-frame 32x40 ones do not.
    assert choose([frame_cost(RASTERISE).task_seconds(50, paper_mpx)] * 2, None).processes
    assert not choose([frame_cost(RASTERISE).task_seconds(3, 32 * 40 / 1e6)] * 2, None).processes
    # ingest: 0.03 s per MB of source files plus 0.005 s a frame.
    assert INGEST_FRAME_COST.task_seconds(10, 6.0) == pytest.approx(10 * 0.185)
