"""The attack campaign of issue 16, one test (or more) per row, on a local
store; ``test_attacks_s3.py`` repeats the concurrent and lock rows on the
moto S3 server. Concurrency is real processes. Every test failed on the
code before the fix (noted per test)."""
from __future__ import annotations

import json
import os
import random
import shutil
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from d3dfacs.store import schema as catalogue
from d3dfacs.store.check import check_store, repair_store
from d3dfacs.cli import main
from d3dfacs.errors import StoreError
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.store import CommitConflict, Store
from d3dfacs.transforms import run

CORPUS = dict(n_frames=3, subjects=2, sequences=["12", "26+25", "1"])
ALL = {f"{s}/{q}" for s in ("Eva", "Joe") for q in ("12", "26+25", "1")}
CLI = [sys.executable, "-m", "d3dfacs"]


@pytest.fixture(scope="module")
def corpus(tiny_corpus_factory):
    return tiny_corpus_factory(**CORPUS)


@pytest.fixture(scope="module")
def reference(corpus, store_family):
    return store_family.store(CORPUS, ["rasterise"])


@pytest.fixture()
def raw_copy(corpus, tmp_path):
    path = tmp_path / "raw"
    shutil.copytree(corpus, path)
    return path


def _ids(url) -> set[str]:
    return set(Store.open(url).table("sequences")["sequence_id"])


def _cli(*args, capsys) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _wait_for_writer(store_path, process, timeout_s: float = 120.0) -> None:
    """Block until ``process`` holds the store's writer lock: a fixed sleep
    let a slow start (a loaded CI machine) reach the lock after the rival."""
    lock = store_path / ".run.lock"
    deadline = time.monotonic() + timeout_s
    while not lock.exists():
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, f"{lock} never appeared"
        time.sleep(0.02)


# -- two ingests at once ----------------------------------------------------------------

@pytest.mark.slow
def test_two_concurrent_ingests_keep_every_sequence(raw_copy, tmp_path):
    """Main: 3-8 of 18 sequences dropped, both exit 0 (no lock, lost updates)."""
    url = tmp_path / "store"
    command = CLI + ["ingest", str(raw_copy), str(url), "--workers", "1", "--batch-size", "1",
                     "--no-progress"]
    first = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_writer(url, first)
    second = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    outputs = [p.communicate(timeout=300) for p in (first, second)]
    assert [p.returncode for p in (first, second)] == [0, 0], [e[-800:] for _, e in outputs]
    assert _ids(url) == ALL
    assert check_store(url, deep=True).ok
    # They took turns on the writer lock: the later one waited, named the holder
    # and found everything unchanged.
    assert any("another writer holds" in err and "pid " in err for _, err in outputs)
    assert any("6 unchanged" in out for out, _ in outputs)


@pytest.mark.slow
def test_two_concurrent_ingests_of_other_subjects_keep_both_subjects_metadata(raw_copy, tmp_path):
    """Issue 26: the later ingest set the earlier RAW's subjects' facs_expert,
    sex and age to null (it rebuilt the subjects table from its own RAW)."""
    raws = {}
    for subject, line in (("Eva", "Eva,true,F,27"), ("Joe", "Joe,false,M,33")):
        raw = tmp_path / f"raw_{subject}"
        raw.mkdir()
        shutil.copytree(raw_copy / subject, raw / subject)
        coding = (raw_copy / "facs_coding.csv").read_text().splitlines()
        (raw / "facs_coding.csv").write_text("\n".join(
            [coding[0]] + [row for row in coding[1:] if row.startswith(subject + ",")]) + "\n")
        (raw / "subjects.csv").write_text(f"subject,facs_expert,sex,age\n{line}\n")
        raws[subject] = raw
    url = tmp_path / "store"
    commands = [CLI + ["ingest", str(raws[s]), str(url), "--workers", "1", "--batch-size", "1",
                       "--no-progress"] for s in ("Eva", "Joe")]
    first = subprocess.Popen(commands[0], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_writer(url, first)
    second = subprocess.Popen(commands[1], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    outputs = [p.communicate(timeout=300) for p in (first, second)]
    assert [p.returncode for p in (first, second)] == [0, 0], [e[-800:] for _, e in outputs]
    assert _ids(url) == ALL
    subjects = Store.open(url).table("subjects").set_index("subject")
    assert subjects.loc["Eva", ["facs_expert", "sex", "age", "n_sequences"]].tolist() == \
        [True, "F", 27, 3]
    assert subjects.loc["Joe", ["facs_expert", "sex", "age", "n_sequences"]].tolist() == \
        [False, "M", 33, 3]
    assert len(Store.open(url).sequences(expert=True)) == 3


def test_ingest_lock_timeout_names_the_holder(raw_copy, tmp_path):
    url = tmp_path / "store"
    store = Store.create(url)
    with store.run_lock():
        with pytest.raises(StoreError, match=r"locked by pid \d+"):
            ingest(raw_copy, url, workers=1, progress=False, lock_timeout=0.2)


# -- compare-and-swap on CURRENT ----------------------------------------------------------

def test_commit_on_a_stale_version_is_refused_or_rebuilt(store_copy):
    """Main: no expected version (a stale commit replaced the newer one)."""
    a, b = Store.open(store_copy, mode="r+"), Store.open(store_copy, mode="r+")
    stale = a.read_current()
    b.commit({"ingest_errors": _note("b")}, replace_rows_where={"ingest_errors": ("stage", [])})
    manifest = catalogue.make_manifest(a.next_version(stale), stale["tables"], parent=stale["version"])
    with pytest.raises(CommitConflict):
        a.publish(manifest, expected_version=stale["version"])
    # An upsert built on the stale version is rebuilt on the newer one...
    a.commit({"ingest_errors": _note("a")}, replace_rows_where={"ingest_errors": ("stage", [])})
    reasons = set(Store.open(store_copy).table("ingest_errors")["reason"])
    assert {"a", "b"} <= reasons
    # ... a whole-table replacement of a table changed since it was read is refused.
    c = Store.open(store_copy, mode="r+")
    b.commit({"ingest_errors": _note("b2")}, replace_rows_where={"ingest_errors": ("stage", [])})
    with pytest.raises(CommitConflict, match="lose that update"):
        c.commit({"ingest_errors": c.table("ingest_errors")})


def _note(reason: str) -> pd.DataFrame:
    return pd.DataFrame([{"path": None, "line": None, "byte": None, "sequence_id": None,
                          "reason": reason, "stage": "test", "severity": "warning",
                          "at": pd.Timestamp.now(tz="UTC")}])


_COMMITTER = """
import sys, pandas as pd
from d3dfacs.store import Store
store = Store.open(sys.argv[1], mode="r+")
row = {"path": None, "line": None, "byte": None, "sequence_id": None, "reason": sys.argv[2],
       "stage": "test", "severity": "warning", "at": pd.Timestamp.now(tz="UTC")}
store.commit({"ingest_errors": pd.DataFrame([row])},
             replace_rows_where={"ingest_errors": ("stage", [])}, lock_timeout=60)
"""


def stale_lock_race(url, storage_options_json: str, n: int = 3) -> set[str]:
    """``n`` processes find one stale lock (a dead pid on this host) and commit."""
    env = {**os.environ, "D3DFACS_TEST_OPTIONS": storage_options_json}
    code = _COMMITTER if storage_options_json == "null" else _COMMITTER.replace(
        'Store.open(sys.argv[1], mode="r+")',
        'Store.open(sys.argv[1], mode="r+", storage_options=__import__("json").loads('
        '__import__("os").environ["D3DFACS_TEST_OPTIONS"]))')
    processes = [subprocess.Popen([sys.executable, "-c", code, str(url), f"racer-{i}"],
                                  stderr=subprocess.PIPE, text=True, env=env) for i in range(n)]
    errors = [p.communicate(timeout=120)[1] for p in processes]
    assert [p.returncode for p in processes] == [0] * n, errors
    return {f"racer-{i}" for i in range(n)}


def _dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


@pytest.mark.slow
def test_stale_lock_takeover_race_loses_no_commit(store_copy):
    """Main: rm-then-create takeover let two writers in (commits lost)."""
    holder = {"host": os.uname().nodename, "pid": _dead_pid(), "command": "crashed",
              "time": "2026-01-01T00:00:00+00:00", "token": "dead"}
    (store_copy / ".lock").write_text(json.dumps(holder))
    expected = stale_lock_race(store_copy, "null")
    store = Store.open(store_copy)
    assert expected <= set(store.table("ingest_errors")["reason"])
    assert not (store_copy / ".lock").exists()
    assert check_store(store_copy).ok


def test_empty_lock_older_than_the_timeout_is_stale(store_copy):
    """Main: an empty .lock (a crash right after creating it) was never stale."""
    (store_copy / ".lock").write_bytes(b"")
    old = time.time() - 120
    os.utime(store_copy / ".lock", (old, old))
    store = Store.open(store_copy, mode="r+")
    with store.lock(timeout=5):
        pass
    assert not (store_copy / ".lock").exists()
    # A fresh empty lock is not stale until it is older than the timeout.
    (store_copy / ".lock").write_bytes(b"")
    started = time.monotonic()
    told = []
    with store.lock(timeout=1.0, on_wait=told.append):
        assert time.monotonic() - started >= 1.0
    assert told == ["an empty or unreadable lock"]


# -- ingest validation --------------------------------------------------------------------

def _first_frame(folder):
    return sorted(folder.glob("*.obj"))[0]


def _summary_rows(url) -> pd.DataFrame:
    return Store.open(url).table("ingest_errors")


@pytest.mark.slow
def test_huge_frame_number_is_O_frames_and_keeps_the_corpus(raw_copy, tmp_path):
    """Main: set(range(first, last)) over the frame numbers: a 23 GB bomb.
    Run under a 3 GB address-space limit so the old code fails fast."""
    folder = raw_copy / "Eva" / "12"
    first = _first_frame(folder)
    last = int(sorted(folder.glob("*.obj"))[-1].stem.split("_")[1])
    for ext in ("obj", "bmp"):
        shutil.copy(first.with_suffix(f".{ext}"), folder / f"12_900000000.{ext}")
        shutil.copy(first.with_suffix(f".{ext}"), folder / f"12_{'9' * 240}.{ext}")
    url = tmp_path / "store"
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30));"
            "from d3dfacs.cli import main; sys.exit(main(sys.argv[1:]))")
    result = subprocess.run([sys.executable, "-c", code, "ingest", str(raw_copy), str(url),
                             "--workers", "1", "--no-progress"], capture_output=True, text=True,
                            timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert _ids(url) == ALL
    rows = _summary_rows(url)
    assert rows["reason"].str.contains(f"frame numbers skip {last + 1}-899999999").any()
    assert rows["reason"].str.contains("frame number is not ASCII digits in 0..").any()
    frames = Store.open(url).table("frames")
    assert 900000000 in set(frames["frame"])


@pytest.mark.slow
def test_non_utf8_names_are_reported_and_skipped(raw_copy, tmp_path, capsys):
    """Main: a crash, 0 of 6 ingested, reruns the same."""
    base = os.fsencode(raw_copy)
    shutil.copytree(raw_copy / "Eva", os.fsdecode(base + b"/Ev\xe9"))
    shutil.copytree(raw_copy / "Joe" / "12", os.fsdecode(base + b"/Joe/1\xff2"))
    folder = raw_copy / "Joe" / "1"
    shutil.copy(_first_frame(folder), os.fsdecode(os.fsencode(folder) + b"/1_\xfe01.obj"))
    url = tmp_path / "store"
    for _ in range(2):  # a rerun works the same
        code, out, err = _cli("ingest", raw_copy, url, "--workers", "1", "--no-progress",
                              capsys=capsys)
        assert code == 0, err
        assert _ids(url) == ALL
    assert "Ev\\xe9" in out and "Joe/1\\xff2" in out and "1_\\xfe01.obj" in out
    assert check_store(url).ok


@pytest.mark.slow
def test_coding_sheet_latin1_byte_and_missing_column(raw_copy, tmp_path):
    """Main: the whole ingest aborted."""
    sheet = raw_copy / "facs_coding.csv"
    lines = sheet.read_bytes().splitlines(keepends=True)
    bad = next(i for i, line in enumerate(lines) if line.startswith(b"Joe,12,"))
    lines[bad] = lines[bad].rstrip(b"\r\n") + b"\xe9\n"
    sheet.write_bytes(b"".join(lines))
    url = tmp_path / "a"
    report = ingest(raw_copy, url, workers=1, progress=False)
    assert set(report.ingested) == ALL - {"Joe/12"} and report.quarantined == ["Joe/12"]
    row = report.errors[report.errors["sequence_id"] == "Joe/12"].iloc[0]
    assert row["path"] == "facs_coding.csv" and row["line"] == bad + 1
    assert "not UTF-8" in row["reason"]
    # A header without the codes column: the sheet is reported, folder names code.
    sheet.write_text("subject,sequence,peak_frame\nEva,12,1\n")
    report = ingest(raw_copy, tmp_path / "b", workers=1, progress=False)
    assert set(report.ingested) == ALL
    assert report.errors["reason"].str.contains("lacks column").any()
    assert set(Store.open(tmp_path / "b").table("sequences")["source"]) == {"folder"}


def test_bad_second_row_beside_a_good_row_keeps_the_sequence(raw_copy, tmp_path):
    """Main: the sequence dropped."""
    sheet = raw_copy / "facs_coding.csv"
    text = sheet.read_text()
    sheet.write_text(text.rstrip("\n") + "\nEva,12,1,12Q\n")
    report = ingest(raw_copy, tmp_path / "store", workers=1, progress=False)
    assert set(report.ingested) == ALL and not report.quarantined
    bad = report.errors[report.errors["sequence_id"] == "Eva/12"]
    assert len(bad) == 1 and bad.iloc[0]["line"] == len(text.rstrip("\n").splitlines()) + 1
    source = Store.open(tmp_path / "store").table("sequences").set_index("sequence_id")
    assert source.loc["Eva/12", "source"] == "coding_sheet"


# -- repair ------------------------------------------------------------------------------------

def _chunks(store_path, prefix: str):
    """Every chunk file of a prefix (from its recorded CRCs)."""
    base = store_path / "zarr" / prefix
    meta = json.loads((base / "zarr.json").read_text())["attributes"]
    return [base / key for key in sorted(meta["crc32c"])]


def _kind(chunk) -> str:
    """The array a chunk belongs to (``texture``, ``image3d``, ...)."""
    return str(chunk).split("/c/")[0].rsplit("/", 1)[-1]


@pytest.mark.slow
def test_repair_on_a_store_with_ingest_errors_plans_then_works(raw_copy, tmp_path, capsys):
    """Main: crash (line became NaN) after prefixes were already moved."""
    texture = _first_frame(raw_copy / "Joe" / "1").with_suffix(".bmp")
    good = texture.read_bytes()
    texture.write_bytes(b"BM broken")
    url = tmp_path / "store"
    ingest(raw_copy, url, workers=1, progress=False)
    store = Store.open(url)
    assert store.table("ingest_errors")["line"].isna().any()  # nullable ints present
    prefix = store.table("sequences").set_index("sequence_id").loc["Eva/12", "array_prefix"]
    chunk = _chunks(url, prefix)[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10
    chunk.write_bytes(bytes(data))
    code, out, _ = _cli("check", url, "--repair", "--plan", "--deep", capsys=capsys)
    assert code == 1 and "plan: move zarr/" + prefix in out
    assert chunk.exists() and _ids(url) == ALL - {"Joe/1"}  # the plan changed nothing
    code, out, err = _cli("check", url, "--repair", "--deep", capsys=capsys)
    assert code == 1 and "after repair: OK" in out, out + err
    assert _ids(url) == ALL - {"Joe/1", "Eva/12"}
    # Re-ingest brings it back (the damaged prefix was never "unchanged").
    texture.write_bytes(good)
    ingest(raw_copy, url, workers=1, progress=False)
    assert _ids(url) == ALL and check_store(url, deep=True).ok


_RUNNER = """
import sys
from d3dfacs.store import Store
from d3dfacs.transforms import run
report = run(Store.open(sys.argv[1], mode="r+"), "rasterise", executor="serial",
             progress=False, commit_every_s=0)
print(sorted(report.computed))
"""


@pytest.mark.slow
def test_repair_beside_a_run_reverts_nothing(store_copy):
    """Main: repair read and replaced whole tables outside the lock, reverting
    the run's committed rows."""
    store = Store.open(store_copy, mode="r+")
    store.replace_derived(store.table("derived").iloc[:0], step="rasterise")
    # Damage to repair: a raw chunk of Joe/1 deleted.
    prefix = store.table("sequences").set_index("sequence_id").loc["Joe/1", "array_prefix"]
    _chunks(store_copy, prefix)[0].unlink()
    env = {**os.environ, "D3DFACS_TASK_DELAY_S": "0.4"}
    runner = subprocess.Popen([sys.executable, "-c", _RUNNER, str(store_copy)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    _wait_for_writer(store_copy, runner)
    repair = subprocess.run(CLI + ["check", str(store_copy), "--repair"], capture_output=True,
                            text=True, timeout=300)
    out, err = runner.communicate(timeout=300)
    assert runner.returncode == 0, err
    assert "after repair: OK" in repair.stdout, repair.stdout + repair.stderr
    assert "another writer holds" in repair.stderr  # it waited for the run
    derived = Store.open(store_copy).table("derived")
    assert set(derived[derived["step"] == "rasterise"]["sequence_id"]) == ALL - {"Joe/1"}
    assert check_store(store_copy, deep=True).ok


# -- checksums, swaps, rollback, duplicates ---------------------------------------------------

def _all_chunks(store_path) -> list:
    store = Store.open(store_path)
    prefixes = list(store.table("sequences")["array_prefix"]) + list(store.table("derived")["array_path"])
    return [c for p in prefixes for c in _chunks(store_path, p)]


@pytest.mark.slow
def test_single_bit_flips_are_all_detected(store_copy):
    """Main: 68% of flips silently wrong, check --deep OK."""
    rng = random.Random(16)
    by_kind = {}
    for chunk in _all_chunks(store_copy):
        by_kind.setdefault(_kind(chunk), []).append(chunk)
    assert {"texture", "vertices_mm", "faces_v", "uvs", "image3d", "mask"} <= set(by_kind)
    for chunk in [rng.choice(chunks) for _, chunks in sorted(by_kind.items())]:
        original = chunk.read_bytes()
        data = bytearray(original)
        bit = rng.randrange(len(data) * 8)
        data[bit // 8] ^= 1 << (bit % 8)
        chunk.write_bytes(bytes(data))
        report = check_store(store_copy, deep=True)
        assert [p.kind for p in report.problems] == ["unreadable_chunk"], (chunk, bit)
        chunk.write_bytes(original)


def test_swapped_chunks_are_detected(store_copy):
    """Main: never detected."""
    store = Store.open(store_copy)
    derived = store.table("derived")
    prefix = derived[derived["sequence_id"] == "Eva/12"]["array_path"].iloc[0]
    a, b = [c for c in _chunks(store_copy, prefix) if _kind(c) == "image3d"][:2]
    data_a, data_b = a.read_bytes(), b.read_bytes()
    a.write_bytes(data_b)
    b.write_bytes(data_a)
    report = check_store(store_copy, deep=True)
    assert {p.kind for p in report.problems} == {"unreadable_chunk"}
    assert any("swapped" in p.detail for p in report.problems)


def test_current_rolled_back_to_an_older_manifest_is_detected(store_copy, capsys):
    """Main: not detected."""
    store = Store.open(store_copy)
    older = store.version_numbers()[-2]
    current = store.catalog_version
    (store_copy / "catalog" / "CURRENT").write_bytes(
        (store_copy / "catalog" / catalogue.version_dir(older) / "MANIFEST.json").read_bytes())
    report = check_store(store_copy)
    assert [p.kind for p in report.problems] == ["rollback"]
    assert f"version {current} was published after it" in report.problems[0].detail
    code, out, _ = _cli("check", store_copy, "--repair", capsys=capsys)
    assert "after repair: OK" in out
    restored = Store.open(store_copy)
    assert restored.catalog_version > current
    assert restored.manifest["tables"] == store.manifest["tables"]


def test_duplicate_key_rows_are_a_check_error(store_copy):
    """Main: not detected."""
    store = Store.open(store_copy, mode="r+")
    au = store.arrow_table("au_codes")
    store.commit({"au_codes": au.slice(0, 1)}, replace_rows_where={"au_codes": ("code", [])})
    report = check_store(store_copy)
    assert [p.kind for p in report.problems] == ["duplicate_key"]
    repair_store(store_copy)
    assert check_store(store_copy).ok
    assert len(Store.open(store_copy).table("au_codes")) == au.num_rows


def test_uncatalogued_complete_prefix_is_reported(store_copy):
    """A lost update leaves a complete prefix the catalogue lacks: reported."""
    store = Store.open(store_copy, mode="r+")
    tables = {name: store.table(name) for name in ("sequences", "frames", "au_codes")}
    store.commit({name: t[t["sequence_id"] != "Joe/1"] for name, t in tables.items()})
    report = check_store(store_copy)
    assert [(p.kind, p.sequence_id) for p in report.problems] == [("uncatalogued", "Joe/1")]
    assert "d3dfacs ingest" in report.problems[0].detail


# -- a reader on an older version -----------------------------------------------------------

_READER = """
import hashlib, os, sys, time
from d3dfacs.store import Store
store = Store.open(sys.argv[1])  # stays on this catalogue version
prefixes = list(store.table("derived")["array_path"])
expected = {p: hashlib.sha256(store.open_array(p + "/image3d")[...].tobytes()).hexdigest()
            for p in prefixes}
print("ready", flush=True)
reads = wrong = errors = 0
deadline = time.monotonic() + 120
while time.monotonic() < deadline and not os.path.exists(sys.argv[2]):
    for p in prefixes:
        fresh = Store.open(sys.argv[1]); fresh._manifest = store._manifest
        try:
            data = fresh.open_array(p + "/image3d")[...]
            wrong += hashlib.sha256(data.tobytes()).hexdigest() != expected[p]
        except Exception:
            errors += 1
        reads += 1
print(reads, wrong, errors)
"""


@pytest.mark.slow
def test_reader_on_an_old_version_while_a_run_reverts_a_parameter(store_copy):
    """Main: begin_prefix erased a prefix an older version still named (9 of 502
    reads wrong, 2 errors); here the old prefixes are never touched."""
    store = Store.open(store_copy, mode="r+")
    old_paths = list(store.table("derived")["array_path"])
    before = {p: [(c, c.stat().st_mtime_ns, c.stat().st_ino) for c in _chunks(store_copy, p)]
              for p in old_paths}
    stop = store_copy.parent / "stop-reading"
    reader = subprocess.Popen([sys.executable, "-c", _READER, str(store_copy), str(stop)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert reader.stdout.readline().strip() == "ready"
    for params in ({"precision_mm": 0.0}, {}):  # change, then revert to the defaults
        report = run(Store.open(store_copy, mode="r+"), "rasterise", params=params,
                     executor="serial", progress=False, force=True)
        assert sorted(report.computed) == sorted(ALL)
    stop.touch()
    out, err = reader.communicate(timeout=120)
    reads, wrong, errors = map(int, out.split())
    assert reads > 0 and wrong == 0 and errors == 0, err
    for path, chunks in before.items():  # neither erased nor rewritten
        assert [(c, c.stat().st_mtime_ns, c.stat().st_ino) for c, _, _ in chunks] == chunks
    now = Store.open(store_copy).table("derived")["array_path"]
    assert not set(now) & set(old_paths)
    assert check_store(store_copy, deep=True).ok


# -- output folders and catalogue paths ---------------------------------------------------------

def test_catalogue_subject_with_dotdot_is_refused_everywhere(store_copy, tmp_path, capsys):
    """Main: materialise --format npz wrote outside --out; check said OK."""
    store = Store.open(store_copy, mode="r+")
    sequences = store.table("sequences")
    sequences.loc[sequences["sequence_id"] == "Eva/12", "subject"] = "../../x"
    store.commit({"sequences": sequences})
    report = check_store(store_copy)
    assert [p.kind for p in report.problems] == ["bad_path"]
    out = tmp_path / "deep" / "er" / "out"
    out.parent.mkdir(parents=True)
    code, _, err = _cli("materialise", store_copy, "--out", out, "--format", "npz",
                        "--stage", "raw", capsys=capsys)
    assert code == 1 and "'../../x' is not a plain file or folder name" in err
    assert len([line for line in err.splitlines() if "error" in line]) == 1
    assert not any(p.name.endswith(".npz") for p in tmp_path.rglob("*"))


@pytest.mark.slow
def test_out_folders_with_user_files_are_refused(store_copy, tmp_path, capsys):
    """Main: README.md / splits.json replaced; --overwrite deleted any folder."""
    for command in (["splits", store_copy, "--min-count", "1", "--out"],
                    ["materialise", store_copy, "--stage", "raw", "--overwrite", "--out"]):
        folder = tmp_path / command[0]
        folder.mkdir()
        (folder / "README.md").write_text("mine")
        (folder / "splits.json").write_text("{}")
        code, _, err = _cli(*command, folder, capsys=capsys)
        assert code == 1 and "holds files d3dfacs did not write" in err, err
        assert sorted(p.name for p in folder.iterdir()) == ["README.md", "splits.json"]
        assert (folder / "README.md").read_text() == "mine"
    # An empty folder, and a d3dfacs output (its marker) with --overwrite, are fine.
    empty = tmp_path / "empty"
    empty.mkdir()
    assert _cli("materialise", store_copy, "--stage", "raw", "--out", empty, capsys=capsys)[0] == 0
    assert _cli("materialise", store_copy, "--stage", "raw", "--out", empty, "--overwrite",
                capsys=capsys)[0] == 0
    code, _, err = _cli("materialise", store_copy, "--stage", "raw", "--out",
                        tmp_path / "missing" / "out", capsys=capsys)
    assert code == 1 and "does not exist" in err
    assert len([line for line in err.splitlines() if "error" in line]) == 1


# -- environment errors and exit codes ---------------------------------------------------------

@pytest.mark.slow
def test_unreachable_s3_endpoint_is_one_line(capsys):
    code, _, err = _cli("info", "s3://no-bucket/store", "--storage-option",
                        "endpoint_url=http://127.0.0.1:9", "--storage-option",
                        "config_kwargs.retries.max_attempts=1", capsys=capsys)
    assert code != 0 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err


@pytest.mark.slow
def test_disk_full_is_one_line(corpus, tmp_path):
    from test_faults import _fill, _small_disk
    with _small_disk(tmp_path / "disk", "6m") as disk:
        filler = _fill(disk, 5_600)
        result = subprocess.run(CLI + ["ingest", str(corpus), str(disk / "store"), "--workers",
                                       "1", "--no-progress"], capture_output=True, text=True,
                                timeout=300)
        filler.unlink()
    assert result.returncode != 0
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    # 5.6 KB free: the store's first commit cannot be written, so the command
    # fails with the one environment error (no sequence gets as far as quarantine).
    assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert "no space left" in result.stderr.lower(), result.stderr


@pytest.mark.slow
def test_run_exits_nonzero_when_blocked_and_names_the_unblocking_command(store_copy):
    store = Store.open(store_copy, mode="r+")
    store.replace_derived(store.table("derived").iloc[:0], step="rasterise")
    from d3dfacs.transforms import available, get_transform
    step = next(name for name in available()
                if "rasterise" in get_transform(name).input_steps(get_transform(name).resolve_params({})))
    result = subprocess.run(CLI + ["run", str(store_copy), step, "--serial", "--quiet"],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 1
    assert "blocked" in result.stderr and "d3dfacs run STORE rasterise" in result.stderr
