"""A real Dask cluster (a scheduler and two workers as separate OS processes
on loopback) runs ``d3dfacs run STORE rasterise --scheduler ...`` over a
store on the loopback S3 server: results are bit-identical to a serial
local run, and killing a worker mid-run loses and duplicates nothing.
"""
from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np
import pytest

from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.store import Store
from d3dfacs.testing import REFERENCE_CORPUS
from d3dfacs.transforms.provenance import status

from s3_server import DUMMY_ENV

#: 2 subjects x ("12", "26+25") x 4 frames (as test_s3): the session's reference_store.
CORPUS = REFERENCE_CORPUS
#: Seconds each task sleeps on the workers, so a run lasts long enough to
#: kill a worker half-way (``D3DFACS_TASK_DELAY_S``, read by the runner).
TASK_DELAY_S = 3.0
RASTERISE_ARRAYS = ("image3d", "mask", "degenerate_faces", "flipped_faces", "coverage")


def _kill_group(process: subprocess.Popen) -> None:
    if process.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(timeout=30)


@dataclass
class Cluster:
    address: str
    scheduler: subprocess.Popen
    workers: list[subprocess.Popen] = field(default_factory=list)

    def n_workers(self) -> int:
        from distributed import Client
        with Client(self.address, timeout="20s") as client:
            return len(client.scheduler_info(n_workers=-1)["workers"])


def _start_cluster(tmp_path, n_workers: int = 2) -> Cluster:
    env = {**os.environ, **DUMMY_ENV, "D3DFACS_TASK_DELAY_S": str(TASK_DELAY_S),
           "PYTHONWARNINGS": "ignore"}
    scheduler_file = tmp_path / "scheduler.json"
    scheduler = subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
         "--port", "0", "--no-dashboard", "--scheduler-file", str(scheduler_file)],
        stdout=subprocess.DEVNULL, stderr=open(tmp_path / "scheduler.log", "wb"),
        start_new_session=True, env=env)
    cluster = Cluster("", scheduler)
    try:
        deadline = time.monotonic() + 60
        while not scheduler_file.exists() or not scheduler_file.read_text().strip():
            if scheduler.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("dask scheduler did not start: "
                                   + (tmp_path / "scheduler.log").read_text()[-2000:])
            time.sleep(0.2)
        time.sleep(0.2)  # the file is written in one go, but be safe about partial JSON
        cluster.address = json.loads(scheduler_file.read_text())["address"]
        assert cluster.address.startswith("tcp://127.0.0.1:")
        for i in range(n_workers):
            cluster.workers.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file",
                 str(scheduler_file), "--host", "127.0.0.1", "--nworkers", "1", "--nthreads", "1",
                 "--no-nanny", "--no-dashboard", "--name", f"w{i}"],
                stdout=subprocess.DEVNULL, stderr=open(tmp_path / f"worker{i}.log", "wb"),
                start_new_session=True, env=env))
        while cluster.n_workers() < n_workers:
            if any(w.poll() is not None for w in cluster.workers) or time.monotonic() > deadline:
                raise RuntimeError("dask workers did not start: " + "".join(
                    (tmp_path / f"worker{i}.log").read_text()[-1000:] for i in range(n_workers)))
            time.sleep(0.3)
    except BaseException:
        _stop_cluster(cluster)
        raise
    return cluster


def _stop_cluster(cluster: Cluster) -> None:
    for process in cluster.workers + [cluster.scheduler]:
        _kill_group(process)


@pytest.fixture(scope="module")
def corpus(tiny_corpus_factory):
    return tiny_corpus_factory(**CORPUS)


@pytest.fixture(scope="module")
def serial_store(reference_store):
    """The reference: the session's local store of the corpus, rasterised in process."""
    return Store.open(reference_store)


@pytest.fixture()
def cluster(tmp_path):
    cluster = _start_cluster(tmp_path)
    yield cluster
    _stop_cluster(cluster)


def _s3_store(corpus, s3) -> tuple[str, dict]:
    url = f"s3://{s3.new_bucket()}/d3dfacs"
    ingest(corpus, url, storage_options=s3.storage_options, workers=1, progress=False)
    return url, s3.storage_options


def _run_command(url, s3, cluster, *extra) -> list[str]:
    return [sys.executable, "-m", "d3dfacs", "run", url, "rasterise", "--scheduler",
            cluster.address, "--quiet", *extra, "--storage-option",
            f"endpoint_url={s3.endpoint_url}"]


def _assert_same_as_serial(store: Store, serial: Store) -> None:
    """Every rasterise output equals the serial run's, bit for bit, and the
    ``derived`` rows agree (one per sequence, no duplicates)."""
    ours = store.table("derived").query("step == 'rasterise'").set_index("sequence_id")
    theirs = serial.table("derived").query("step == 'rasterise'").set_index("sequence_id")
    assert ours.index.is_unique and sorted(ours.index) == sorted(theirs.index)
    for sequence_id, row in ours.iterrows():
        assert row["status"] == "done", sequence_id
        for column in ("fingerprint", "array_path", "params_json", "summary_json"):
            assert row[column] == theirs.loc[sequence_id, column], (sequence_id, column)
        assert store.prefix_is_complete(row["array_path"])
        for name in RASTERISE_ARRAYS:
            a = store.open_array(f"{row['array_path']}/{name}")
            b = serial.open_array(f"{row['array_path']}/{name}")
            assert a.dtype == b.dtype and a.shape == b.shape
            np.testing.assert_array_equal(a[...], b[...], err_msg=f"{sequence_id} {name}")
    states = status(store, steps=["rasterise"])
    assert set(states["state"]) == {"done"} and len(states) == len(theirs)


def _rasterise_prefixes_on_storage(store: Store) -> set[str]:
    return {p for p in store._array_prefixes() if p.split("/")[3] == "rasterise"}


@pytest.mark.slow
def test_cluster_run_on_s3_is_bit_identical_to_serial(corpus, s3, serial_store, cluster):
    url, options = _s3_store(corpus, s3)
    result = subprocess.run(_run_command(url, s3, cluster), capture_output=True, text=True,
                            timeout=300, env={**os.environ, **DUMMY_ENV})
    assert result.returncode == 0, result.stderr[-3000:]
    assert "4 computed" in result.stdout
    store = Store.open(url, storage_options=options)
    _assert_same_as_serial(store, serial_store)
    assert _rasterise_prefixes_on_storage(store) == set(
        store.table("derived")["array_path"])


@pytest.mark.slow
def test_killed_worker_mid_run_loses_and_duplicates_nothing(corpus, s3, serial_store, cluster):
    url, options = _s3_store(corpus, s3)
    watcher = Store.open(url, storage_options=options)
    command = subprocess.Popen(_run_command(url, s3, cluster, "--commit-every", "0"),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               start_new_session=True, env={**os.environ, **DUMMY_ENV})
    try:
        deadline = time.monotonic() + 240
        done = 0
        while done == 0:  # wait until at least one task finished and was committed
            assert command.poll() is None, command.communicate()
            assert time.monotonic() < deadline, "no task finished"
            time.sleep(0.3)
            done = len(watcher.refresh().table("derived"))
        assert done < 4, "the run finished before a worker could be killed"
        victim = cluster.workers[0]
        os.killpg(victim.pid, signal.SIGKILL)
        victim.wait(timeout=30)
        out, err = command.communicate(timeout=300)
    finally:
        _kill_group(command)
    assert command.returncode == 0, err[-3000:]
    assert "4 computed" in out and "0 failed" in out, out
    store = Store.open(url, storage_options=options)
    _assert_same_as_serial(store, serial_store)
    # No half-written leftovers: the retried task rewrote its own prefix.
    assert _rasterise_prefixes_on_storage(store) == set(store.table("derived")["array_path"])
    # The raw data is all still there and complete.
    sequences = store.table("sequences")
    assert len(sequences) == 4
    assert all(store.prefix_is_complete(p) for p in sequences["array_prefix"])
    # A rerun has nothing to do.
    rerun = subprocess.run(_run_command(url, s3, cluster), capture_output=True, text=True,
                           timeout=300, env={**os.environ, **DUMMY_ENV})
    assert rerun.returncode == 0 and "4 up to date" in rerun.stdout, rerun.stdout + rerun.stderr
