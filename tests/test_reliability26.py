"""Issue 26, items 5-9: each test fails on the code before the fix.

Oracles: the bytes and values read before the damage (planted truth), real
deletions and bit flips of chunk files, real concurrent processes, and the
fuzz oracles fed a reader whose faces are planted off by one.
"""
from __future__ import annotations

import json
import multiprocessing
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from d3dfacs.errors import StoreError
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.store import Store
from d3dfacs.store import schema as catalogue
from d3dfacs.store.check import check_store


@pytest.fixture(scope="module")
def reference(tiny_corpus, tmp_path_factory):
    url = tmp_path_factory.mktemp("rel26") / "store"
    ingest(tiny_corpus, url, workers=1, progress=False)
    return url


SEQUENCE = "Eva/1"  # of the tiny corpus


def _prefix(url, sequence_id=SEQUENCE) -> str:
    sequences = Store.open(url).table("sequences").set_index("sequence_id")
    return sequences.at[sequence_id, "array_prefix"]


def _tamper(store: Store, name: str, table) -> None:
    """A catalogue version written by hand (bypassing ``commit``), as an
    attacker editing files would, with a correct SHA-256."""
    base = store._read_current()
    version = base["version"] + 1
    tables = {n: dict(base["tables"][n]) for n in catalogue.TABLE_NAMES}
    tables[name] = store._write_table(version, name, catalogue.conform(name, table))
    store._publish(catalogue.make_manifest(version, tables, message="tampered"))


# -- item 5: a deleted chunk is an error on read; a re-ingest sees damage ----------------

def test_deleted_chunk_is_an_error_on_read_not_zeros(store_copy):
    """Before: the array read as zeros, no error."""
    prefix = _prefix(store_copy)
    store = Store.open(store_copy)
    assert np.any(store.open_array(f"{prefix}/vertices_mm")[...] != 0)
    (store_copy / "zarr" / prefix / "vertices_mm" / "c" / "0" / "0").unlink()
    for reader in (Store.open(store_copy), Store.open(store_copy, mode="r+")):
        with pytest.raises(StoreError, match="inventory") as info:
            reader.open_array(f"{prefix}/vertices_mm")[...]
        assert "vertices_mm/c/0/0" in str(info.value) and "\n" not in str(info.value)


def test_run_over_a_deleted_chunk_records_failed_not_done(store_copy):
    """Before: rasterise computed from zeros and recorded 'done'."""
    from d3dfacs.transforms import run
    prefix = _prefix(store_copy)
    (store_copy / "zarr" / prefix / "vertices_mm" / "c" / "0" / "0").unlink()
    report = run(Store.open(store_copy, mode="r+"), "rasterise", executor="serial", progress=False)
    assert set(report.failed) == {SEQUENCE} and "inventory" in report.failed[SEQUENCE]
    derived = Store.open(store_copy).table("derived").set_index("sequence_id")
    assert derived.at[SEQUENCE, "status"] == "failed"


def test_deleted_frame_chunk_is_an_error_in_the_fast_frame_reader(store_copy):
    """The per-frame reader (store.chunk_read) judges the same way."""
    from d3dfacs.store.chunk_read import read_frame
    store = Store.open(store_copy)
    prefix = _prefix(store_copy)
    texture = store.open_array(f"{prefix}/texture")
    chunks = sorted((store_copy / "zarr" / prefix / "texture" / "c").rglob("*"))
    chunks = [c for c in chunks if c.is_file()]
    assert np.any(read_frame(texture, 0) != 0)
    for chunk in chunks:
        chunk.unlink()
    with pytest.raises(StoreError, match="inventory"):
        read_frame(Store.open(store_copy).open_array(f"{prefix}/texture"), 0)


def test_chunk_never_written_still_reads_as_fill_value(tmp_path):
    """Zarr does not store chunks equal to the fill value: not listed, not an error."""
    store = Store.create(tmp_path / "store")
    prefix = store.new_array_prefix("a/b", "raw", "k")
    data = np.zeros((4, 3), np.float32)
    data[2:] = 5.0
    store.write_arrays(prefix, {"x": (data, ("i", "j"), {})}, chunks={"x": (2, 3)})
    assert not (tmp_path / "store" / "zarr" / prefix / "x" / "c" / "0").exists()
    np.testing.assert_array_equal(Store.open(tmp_path / "store").open_array(f"{prefix}/x")[...], data)


@pytest.mark.parametrize("damage", ["flip", "delete"])
def test_reingest_after_damage_rewrites_the_sequence(store_copy, tiny_corpus, damage):
    """Before: 'unchanged', and the damage stayed."""
    prefix = _prefix(store_copy)
    expected = Store.open(store_copy).open_array(f"{prefix}/vertices_mm")[...]
    chunk = store_copy / "zarr" / prefix / "vertices_mm" / "c" / "0" / "0"
    if damage == "flip":
        data = bytearray(chunk.read_bytes())
        data[len(data) // 2] ^= 0x10
        chunk.write_bytes(bytes(data))
    else:
        chunk.unlink()
    report = ingest(tiny_corpus, store_copy, workers=1, progress=False)
    assert report.ingested == [SEQUENCE] and len(report.unchanged) == 5
    new_prefix = _prefix(store_copy)
    assert new_prefix != prefix
    np.testing.assert_array_equal(
        Store.open(store_copy).open_array(f"{new_prefix}/vertices_mm")[...], expected)
    assert check_store(store_copy, deep=True).ok


# -- item 6: sequence_id must be subject/folder ----------------------------------------

@pytest.fixture(scope="module")
def modelled(lk_model_store):
    """The session's store taken through the cheapest chain to a model
    (``d3dfacs.testing.LK_MODEL_CHAIN``); tests copy it before changing it."""
    return lk_model_store


def test_tampered_sequence_id_is_flagged_by_check_and_refused_by_resynthesise(modelled, tmp_path):
    """Before: check said OK; resynthesise wrote OBJ files above --out."""
    from d3dfacs.model.api import resynthesise_sequence
    url = tmp_path / "store"
    shutil.copytree(modelled, url)
    store = Store.open(url, mode="r+")
    victim = "Joe/12"
    written, _ = resynthesise_sequence(store, "default", victim, tmp_path / "good")
    assert written and all(p.parent == tmp_path / "good" and p.is_file() for p in written)
    evil = "Joe/../../../../x"
    for name in catalogue.TABLE_NAMES:
        table = store.table(name)
        if "sequence_id" in table.columns and (table["sequence_id"] == victim).any():
            table.loc[table["sequence_id"] == victim, "sequence_id"] = evil
            _tamper(store, name, table)
    report = check_store(url)
    bad = [p for p in report.problems if p.kind == "bad_path"]
    assert len(bad) == 1 and "is not subject/folder" in bad[0].detail
    out = tmp_path / "a" / "b" / "c" / "d" / "out"
    out.parent.mkdir(parents=True)
    with pytest.raises(StoreError, match="is not subject/folder"):
        resynthesise_sequence(Store.open(url), "default", evil, out)
    assert [p for p in tmp_path.rglob("*.obj") if p.parent != tmp_path / "good"] == []


def test_sequence_rows_with_unsafe_names_are_refused_where_made():
    from d3dfacs.errors import SchemaError
    from d3dfacs.facs import parse_facs
    with pytest.raises(SchemaError, match="not a plain file or folder name"):
        catalogue.sequence_record("Eva", "..", parse_facs("12"), frame_numbers=[0],
                                  array_prefix="p", content_hash="h")


# -- item 7: concurrent Store.create in real processes -----------------------------------

def _create(url: str, start, results) -> None:
    start.wait()
    try:
        Store.create(url, exist_ok=True)
        results.put("ok")
    except Exception as error:  # noqa: BLE001 - reported to the parent
        results.put(f"{type(error).__name__}: {error}")


def test_concurrent_creates_all_succeed(tmp_path):
    """Before: 3 of 20 trials failed on the lock's temporary file."""
    context = multiprocessing.get_context("fork")
    for trial in range(10):
        url = str(tmp_path / f"store{trial}")
        start, results = context.Event(), context.Queue()
        workers = [context.Process(target=_create, args=(url, start, results)) for _ in range(4)]
        for worker in workers:
            worker.start()
        start.set()
        outcomes = [results.get(timeout=120) for _ in workers]
        for worker in workers:
            worker.join(timeout=60)
        assert outcomes == ["ok"] * 4, (trial, outcomes)
        assert check_store(url).ok


def test_lock_temporary_file_is_a_store_leftover(tmp_path):
    """The deterministic core of the race: a live writer's lock temp file."""
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / ".lock.12345.0a1b2c3d.tmp").write_bytes(b"")
    Store.create(tmp_path / "s")
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "notes.tmp").write_bytes(b"")
    with pytest.raises(StoreError, match="not a d3dfacs store"):
        Store.create(tmp_path / "t")


# -- item 9: smaller caveats -------------------------------------------------------------

@pytest.fixture()
def raw_copy(tiny_corpus, tmp_path):
    path = tmp_path / "raw"
    shutil.copytree(tiny_corpus, path)
    return path


def _errors(url) -> list[str]:
    from d3dfacs.ingest.ingest_raw import format_error
    return [format_error(row) for row in Store.open(url).table("ingest_errors").to_dict("records")]


def test_hidden_and_private_subject_folders_are_named_in_a_warning(raw_copy, tmp_path):
    """Before: skipped without a word."""
    shutil.copytree(raw_copy / "Eva", raw_copy / ".Eva2")
    shutil.copytree(raw_copy / "Eva", raw_copy / "_Eva3")
    ingest(raw_copy, tmp_path / "store", workers=1, progress=False)
    lines = _errors(tmp_path / "store")
    for name in (".Eva2", "_Eva3"):
        assert any(line.startswith("warning") and f"] {name}:" in line for line in lines), lines


@pytest.mark.parametrize("name", ["a\nb", "a\\b"])
def test_odd_folder_names_give_one_clear_line(raw_copy, tmp_path, name):
    """Before: a newline split the error over two lines; a backslash gave a
    cryptic error from deep inside the write."""
    shutil.copytree(raw_copy / "Eva", raw_copy / name)
    report = ingest(raw_copy, tmp_path / "store", workers=1, progress=False)
    lines = [line for line in _errors(tmp_path / "store") if "folder name holds" in line]
    assert len(lines) == 1 and "\n" not in lines[0] and "rename it" in lines[0]
    assert repr(name[1])[1:-1] in lines[0]
    assert len(report.ingested) == 6  # the others are untouched
    assert "\n" not in "".join(line for line in report.summary().splitlines() if "holds" in line)


def test_non_utf8_subjects_csv_is_one_line_naming_file_and_byte(raw_copy, tmp_path):
    """Before: decoded with replacement characters, no warning."""
    (raw_copy / "subjects.csv").write_bytes(b"subject,facs_expert,sex,age\nEva,true,F,3\xe90\n")
    ingest(raw_copy, tmp_path / "store", workers=1, progress=False)
    lines = [line for line in _errors(tmp_path / "store") if "subjects.csv" in line]
    offset = (b"subject,facs_expert,sex,age\nEva,true,F,3\xe90\n").index(b"\xe9")
    assert len(lines) == 1 and "not UTF-8" in lines[0] and "0xe9" in lines[0]
    assert f"(byte {offset})" in lines[0]


def test_interrupted_ingest_is_unfinished_writes_not_damage(store_copy):
    """Before: DAMAGED ('uncatalogued') though the store is consistent. The
    state is made as an ingest stopped before its commit leaves it: a
    complete raw prefix no catalogue version names."""
    store = Store.open(store_copy, mode="r+")
    prefix = store.new_array_prefix("Zed/12", "raw", "0123456789abcdef")
    store.write_arrays(prefix, {"frames": (np.arange(3, dtype=np.int32), ("frame",), {})})
    report = check_store(store_copy)
    assert report.ok, report.summary()
    assert any("unfinished writes" in note and "Zed/12" in note and "d3dfacs ingest" in note
               for note in report.notes)
    assert "OK" in report.summary().splitlines()[1]


def test_check_names_a_lock_holder_from_another_host_and_how_to_break_it(store_copy):
    """Before: check said nothing; a waiter blocked until its timeout."""
    holder = {"host": "elsewhere.example", "pid": 4242, "command": "d3dfacs run S x",
              "time": "2026-01-02T03:04:05+00:00", "token": "t"}
    (store_copy / ".run.lock").write_text(json.dumps(holder))
    notes = [n for n in check_store(store_copy).notes if ".run.lock" in n]
    assert len(notes) == 1
    for part in ("pid 4242", "elsewhere.example", "2026-01-02T03:04:05", "ps -p 4242", "delete"):
        assert part in notes[0], notes[0]
    with pytest.raises(StoreError, match="ps -p 4242"):
        with Store.open(store_copy, mode="r+").run_lock(timeout=0.2):
            pass


_MATERIALISE = """
import sys, time
from d3dfacs.runtime.outdir import staged_out
with staged_out(sys.argv[1]) as work:
    (work / "a.txt").write_text("x")
    print("writing", flush=True)
    time.sleep(60)
"""


def test_rerun_removes_the_partial_folder_a_killed_run_left(tmp_path):
    """Before: OUT.partial-* folders of killed runs stayed forever. A real
    process is killed (SIGKILL) while it writes; a live writer's partial is kept."""
    from d3dfacs.runtime.outdir import staged_out
    out = tmp_path / "out"
    killed = subprocess.Popen([sys.executable, "-c", _MATERIALISE, str(out)],
                              stdout=subprocess.PIPE, text=True)
    live = subprocess.Popen([sys.executable, "-c", _MATERIALISE, str(out)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert killed.stdout.readline().strip() == "writing"
        assert live.stdout.readline().strip() == "writing"
        killed.kill()
        killed.wait()
        assert len([p for p in tmp_path.glob("out.partial-*") if p.is_dir()]) == 2
        with staged_out(out) as work:
            assert list(work.iterdir()) == []  # the folder to fill stays empty
            (work / "b.txt").write_text("y")
        left = sorted(p.name for p in tmp_path.glob("out.partial-*"))
        assert len(left) == 2 and left[1] == left[0] + ".owner"
        assert str(live.pid) in (tmp_path / left[1]).read_text()
        assert sorted(p.name for p in out.iterdir()) == [".d3dfacs-output", "b.txt"]
    finally:
        live.kill()
        live.wait()


@pytest.fixture()
def viewer(store_copy):
    import threading
    from d3dfacs.viewer import make_server

    def serve():
        server = make_server(Store.open(store_copy), 0)
        threading.Thread(target=server.serve_forever, daemon=True).start()
        return server
    servers = []
    yield lambda: servers.append(serve()) or servers[-1]
    for server in servers:
        server.shutdown()
        server.server_close()


def _get(server, path: str) -> tuple[int, bytes]:
    import http.client
    connection = http.client.HTTPConnection(*server.server_address, timeout=60)
    connection.request("GET", path, headers={"Host": f"127.0.0.1:{server.server_address[1]}"})
    response = connection.getresponse()
    return response.status, response.read()


def _texture_chunk(store_copy) -> Path:
    return next(p for p in (store_copy / "zarr" / _prefix(store_copy) / "texture" / "c").rglob("*")
                if p.is_file())


def test_viewer_errors_carry_no_absolute_path(store_copy, viewer, tmp_path):
    """Before: the answer named the chunk's absolute path."""
    chunk = _texture_chunk(store_copy)
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 1
    chunk.write_bytes(bytes(data))
    server = viewer()
    status, body = _get(server, f"/api/texture?id={SEQUENCE}&frame=0")
    assert status == 400 and json.loads(body)["error"]
    assert str(tmp_path).encode() not in body and b"/tmp" not in body
    from d3dfacs.viewer.server import public_message
    store = Store.open(store_copy)
    shown = public_message(StoreError(f"{store_copy}/zarr/x/c/0: bad (see /etc/passwd)\nmore"),
                           store)
    assert shown == "STORE/zarr/x/c/0: bad (see <path>)\\nmore"


def test_viewer_refuses_a_symlink_out_of_the_store_and_check_deep_flags_it(store_copy, viewer,
                                                                           tmp_path):
    """Before: served through the link (bytes of the target in the answer);
    check --deep did not flag it."""
    secret = tmp_path / "secret.bin"
    secret.write_bytes(b"SECRET-BYTES" * 100)
    chunk = _texture_chunk(store_copy)
    chunk.unlink()
    chunk.symlink_to(secret)
    status, body = _get(viewer(), f"/api/texture?id={SEQUENCE}&frame=0")
    assert status == 400 and b"SECRET" not in body and b"symbolic link" in body
    assert str(tmp_path).encode() not in body
    kinds = [p.kind for p in check_store(store_copy, deep=True).problems]
    assert kinds == ["link_out"]


def test_every_array_kind_the_store_writes_ends_with_crc32c(modelled):
    """Walks every array of a store taken through the chain to a model
    (raw, registrations, Procrustes, model): each codec chain ends with
    crc32c, and every stored chunk's CRC is in its prefix's inventory."""
    url = modelled
    kinds, recorded = {}, set()
    for meta_path in (url / "zarr").rglob("zarr.json"):
        meta = json.loads(meta_path.read_text())
        if meta["node_type"] == "group":
            crcs = meta.get("attributes", {}).get("crc32c") or {}
            recorded |= {str(meta_path.parent / key) for key in crcs}
            continue
        kinds.setdefault(meta_path.parent.name, []).append(meta["codecs"][-1]["name"])
    assert {"texture", "vertices_mm", "faces_v", "uvs", "image3d", "mean_mm",
            "vertex_weight"} <= set(kinds), sorted(kinds)
    assert {name for name, chains in kinds.items() if set(chains) != {"crc32c"}} == set()
    chunks = {str(p) for p in (url / "zarr").rglob("*") if p.is_file() and p.name != "zarr.json"}
    assert chunks and chunks <= recorded
