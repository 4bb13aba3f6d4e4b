"""Output folders are written all-or-nothing and never replace the user's files.

Every command that writes (splits, baseline, evaluate, synthesise,
resynthesise, synth; materialise in test_materialise.py) is run for real,
through the CLI, into: a folder of the user's files (refused, untouched),
an earlier output without ``--overwrite`` (refused, untouched), and with
``--overwrite`` but a failure part-way (untouched, no temporary sibling).
Failures are real ones (a misspelt feature source, a missing model) or
faults injected into the libraries that write the files (pyarrow, pandas,
matplotlib, OpenCV), after the first file is written.
"""
from __future__ import annotations

import hashlib
import json

import pandas as pd
import pyarrow.parquet as pq
import pytest

from d3dfacs.cli import main
from d3dfacs.runtime.outdir import MARKER, OutFolderError, staged_files, staged_out
from test_splits import BASIC_AUS, THREE, build_store


def digests(folder):
    """Relative path -> SHA-256 of every file under ``folder``."""
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def leftovers(path):
    """Temporary siblings of ``path`` (``NAME.partial-*``, ``NAME.old-*``) still there."""
    return [p.name for p in path.parent.iterdir()
            if p.name.startswith((f"{path.name}.partial-", f"{path.name}.old-"))]


def user_folder(path):
    path.mkdir()
    (path / "report.md").write_text("mine\n")
    return path


def fail_after_first(monkeypatch, owner, name):
    """Make ``owner.name`` do its work once, then raise: a disk that fills up
    after the first file (fault injection into the writing library)."""
    original = getattr(owner, name)
    calls = []

    def flaky(*args, **kwargs):
        calls.append(1)
        if len(calls) > 1:
            raise OSError(28, "No space left on device (injected)")
        return original(*args, **kwargs)
    monkeypatch.setattr(owner, name, flaky)
    return calls


def refused(argv, capsys, *words):
    """Run the CLI; it must fail with one line naming every word."""
    code = main(argv)
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1, (code, err)
    for word in words:
        assert str(word) in err, (word, err)
    return err


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return build_store(tmp_path_factory.mktemp("outdir") / "store", THREE)


# -- the helpers ------------------------------------------------------------------

def test_staged_out_publishes_only_a_complete_folder(tmp_path):
    out = tmp_path / "out"
    with staged_out(out) as work:
        (work / "a.txt").write_text("1")
        assert not out.exists()                      # nothing visible while writing
    assert sorted(digests(out)) == [MARKER, "a.txt"] and not leftovers(out)
    with pytest.raises(OutFolderError, match="--overwrite"):
        with staged_out(out):
            pass
    before = digests(out)
    with pytest.raises(RuntimeError):
        with staged_out(out, overwrite=True) as work:
            (work / "b.txt").write_text("2")
            raise RuntimeError("boom")
    assert digests(out) == before and not leftovers(out)
    with staged_out(out, overwrite=True) as work:
        (work / "b.txt").write_text("2")
    assert sorted(digests(out)) == [MARKER, "b.txt"] and not leftovers(out)


def test_staged_out_leaves_nothing_after_a_failure_into_a_new_folder(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with staged_out(tmp_path / "new") as work:
            (work / "a.txt").write_text("1")
            raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_staged_out_refuses_user_files_even_if_they_appear_while_writing(tmp_path):
    mine = user_folder(tmp_path / "mine")
    with pytest.raises(OutFolderError, match="did not write"):
        with staged_out(mine, overwrite=True):
            pass
    assert digests(mine) == {"report.md": hashlib.sha256(b"mine\n").hexdigest()}
    late = tmp_path / "late"
    with pytest.raises(OutFolderError, match="did not write"):
        with staged_out(late, overwrite=True) as work:
            (work / "ours.txt").write_text("1")
            user_folder(late)                        # the user saves files there meanwhile
    assert (late / "report.md").read_text() == "mine\n" and not leftovers(late)
    with pytest.raises(OutFolderError, match="parent folder"):
        with staged_out(tmp_path / "no" / "such"):
            pass


def test_staged_files_replace_only_their_own_names(tmp_path):
    (tmp_path / "face.png").write_text("my picture")
    (tmp_path / "notes.txt").write_text("mine")
    paths = [tmp_path / "face.obj", tmp_path / "face.png"]
    with pytest.raises(OutFolderError, match="face.png: already exists"):
        with staged_files(paths):
            pass
    with pytest.raises(OSError):
        with staged_files(paths, overwrite=True) as (obj, png):
            obj.write_text("o")
            raise OSError("disk full")
    assert (tmp_path / "face.png").read_text() == "my picture"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["face.png", "notes.txt"]
    with staged_files(paths, overwrite=True) as (obj, png):
        obj.write_text("o")
        png.write_text("p")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["face.obj", "face.png", "notes.txt"]
    assert (tmp_path / "face.png").read_text() == "p"
    assert (tmp_path / "notes.txt").read_text() == "mine"


# -- splits and baseline ------------------------------------------------------------

def splits_argv(store, out, *extra):
    return ["splits", store.url, "--protocol", "loso", "--aus", BASIC_AUS, "--quiet",
            "--out", str(out), *extra]


def test_a_failed_splits_rerun_leaves_the_folder_as_it_was(store, tmp_path, capsys):
    out = tmp_path / "splits"
    assert main(splits_argv(store, out, "--features", "groundtruth-landmarks")) == 0
    before = digests(out)
    assert {"features.npy", "splits.json", "README.md", MARKER} <= set(before)
    # The typo: a landmark step that does not exist.
    refused(splits_argv(store, out, "--features", "landmarks:aam", "--overwrite"), capsys)
    assert digests(out) == before and not leftovers(out)
    refused(splits_argv(store, out, "--features", "groundtruth-landmarks"), capsys,
            out, "--overwrite")
    assert digests(out) == before
    assert main(splits_argv(store, out, "--overwrite")) == 0        # now without features
    assert "features.npy" not in digests(out) and not leftovers(out)
    assert json.loads((out / "splits.json").read_text())["features"] is None


def test_a_failed_splits_run_into_a_new_folder_leaves_nothing(store, tmp_path, capsys):
    refused(splits_argv(store, tmp_path / "new", "--features", "landmarks:aam"), capsys)
    assert list(tmp_path.iterdir()) == []


def test_splits_refuse_a_folder_of_user_files(store, tmp_path, capsys):
    mine = user_folder(tmp_path / "mine")
    refused(splits_argv(store, mine, "--overwrite"), capsys, mine, "did not write")
    assert sorted(p.name for p in mine.iterdir()) == ["report.md"]
    assert (mine / "report.md").read_text() == "mine\n"


def test_a_splits_write_failing_after_its_first_file_publishes_nothing(store, tmp_path,
                                                                       monkeypatch):
    from d3dfacs.splits import make_splits
    out = tmp_path / "splits"
    make_splits(store, "loso", out=out, aus=BASIC_AUS, features="groundtruth-landmarks")
    before = digests(out)
    calls = fail_after_first(monkeypatch, pq, "write_table")
    with pytest.raises(OSError, match="injected"):
        make_splits(store, "kfold:3", out=out, aus=BASIC_AUS, overwrite=True)
    assert len(calls) == 2 and digests(out) == before and not leftovers(out)


@pytest.mark.slow
def test_baseline_files_are_refused_then_replaced_all_or_nothing(store, tmp_path, capsys,
                                                                 monkeypatch):
    import matplotlib.figure
    out = tmp_path / "splits"
    assert main(splits_argv(store, out, "--features", "groundtruth-landmarks")) == 0
    argv = ["baseline", str(out), "--components", "all", "--max-iter", "50", "--quiet"]
    assert main(argv) == 0
    before = digests(out)
    assert {"baseline.csv", "baseline_folds.csv", "baseline_f1.png"} <= set(before)
    refused(argv, capsys, out / "baseline.csv", "--overwrite")
    assert digests(out) == before
    # CSVs written, then the chart fails: neither CSV may change.
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig",
                        lambda *a, **k: (_ for _ in ()).throw(OSError(28, "disk full")))
    assert main(argv + ["--fold", "0", "--overwrite"]) != 0
    assert digests(out) == before and not leftovers(out / "baseline.csv")
    monkeypatch.undo()
    assert main(argv + ["--fold", "0", "--overwrite"]) == 0
    assert pd.read_csv(out / "baseline.csv")["n_folds"].max() == 1   # one fold now


# -- evaluate, synthesise, resynthesise ---------------------------------------------

def test_evaluate_refuses_user_files_and_an_unasked_rerun(store, tmp_path, capsys):
    mine = user_folder(tmp_path / "mine")
    refused(["evaluate", store.url, "--out", str(mine), "--overwrite"], capsys,
            mine, "did not write")
    assert sorted(p.name for p in mine.iterdir()) == ["report.md"]
    assert (mine / "report.md").read_text() == "mine\n"
    ours = tmp_path / "ours"
    with staged_out(ours) as work:
        (work / "report.md").write_text("an earlier report\n")
    before = digests(ours)
    refused(["evaluate", store.url, "--out", str(ours)], capsys, ours, "--overwrite")
    # The store has no ground truth: evaluate fails after it started writing.
    refused(["evaluate", store.url, "--out", str(ours), "--overwrite"], capsys, "ground truth")
    assert digests(ours) == before and not leftovers(ours)
    refused(["evaluate", store.url, "--out", str(tmp_path / "new")], capsys, "ground truth")
    assert not (tmp_path / "new").exists() and not leftovers(tmp_path / "new")


def test_synthesise_never_touches_files_beside_its_obj(store, tmp_path, capsys):
    (tmp_path / "face.png").write_text("my picture")
    argv = ["synthesise", store.url, "default", "12", "--out", str(tmp_path / "face.obj")]
    refused(argv, capsys, tmp_path / "face.png", "--overwrite")
    # With --overwrite the store's missing model fails the command: still untouched.
    refused(argv + ["--overwrite"], capsys, "default")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["face.png"]
    assert (tmp_path / "face.png").read_text() == "my picture"
    refused(["synthesise", store.url, "default", "12", "--out",
             str(tmp_path / "missing" / "face.obj")], capsys,
            tmp_path / "missing" / "face.obj", "does not exist")


def test_export_textured_obj_failing_midway_replaces_none_of_its_files(tmp_path,
                                                                       monkeypatch):
    import cv2
    import numpy as np

    from d3dfacs.errors import ParameterError
    from d3dfacs.model.export import export_textured_obj
    mesh = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float)
    faces, uv = np.array([[0, 1, 2]]), np.array([[0, 0], [1, 0], [0, 1]], float)
    out = tmp_path / "face.obj"
    export_textured_obj(mesh, faces, uv, out, texture_shape=(8, 8))
    (tmp_path / "notes.txt").write_text("mine")
    before = digests(tmp_path)
    with pytest.raises(OutFolderError, match="already exists"):
        export_textured_obj(mesh + 1, faces, uv, out, texture_shape=(8, 8))
    write = cv2.imwrite
    monkeypatch.setattr(cv2, "imwrite", lambda path, image: write(path, image) and False)
    with pytest.raises(ParameterError, match="could not write"):
        export_textured_obj(mesh + 1, faces, uv, out, texture_shape=(8, 8), overwrite=True)
    assert digests(tmp_path) == before
    monkeypatch.undo()
    export_textured_obj(mesh + 1, faces, uv, out, texture_shape=(8, 8), overwrite=True)
    after = digests(tmp_path)
    assert after["face.obj"] != before["face.obj"] and after["notes.txt"] == before["notes.txt"]
    assert sorted(after) == ["face.mtl", "face.obj", "face.png", "notes.txt"]


def test_resynthesise_refuses_and_leaves_its_folder_on_failure(store, tmp_path, capsys):
    mine = user_folder(tmp_path / "mine")
    argv = ["resynthesise", store.url, "default", "Joe/12E"]
    refused(argv + ["--out", str(mine), "--overwrite"], capsys, mine, "did not write")
    assert (mine / "report.md").read_text() == "mine\n"
    ours = tmp_path / "ours"
    with staged_out(ours) as work:
        (work / "12E_000.obj").write_text("an earlier mesh\n")
    before = digests(ours)
    refused(argv + ["--out", str(ours)], capsys, ours, "--overwrite")
    refused(argv + ["--out", str(ours), "--overwrite"], capsys, "default")   # no such model
    assert digests(ours) == before and not leftovers(ours)


# -- synth -----------------------------------------------------------------------

def synth_argv(out, *extra):
    return ["synth", str(out), "--preset", "tiny", "--n-subjects", "1", "--max-sequences", "1",
            "--frames", "3", "--workers", "1", "--quiet", *extra]


def test_synth_onto_an_existing_root_is_refused_or_replaced_whole(tmp_path, capsys,
                                                                  monkeypatch):
    mine = user_folder(tmp_path / "mine")
    refused(synth_argv(mine, "--overwrite"), capsys, mine, "did not write")
    assert sorted(p.name for p in mine.iterdir()) == ["report.md"]
    corpus = tmp_path / "corpus"
    assert main(synth_argv(corpus)) == 0
    before = digests(corpus)
    assert "facs_coding.csv" in before and MARKER in before
    refused(synth_argv(corpus), capsys, corpus, "--overwrite")
    # Sequences written, then the first CSV fails: the old corpus stays whole.
    fail_after_first(monkeypatch, pd.DataFrame, "to_csv")
    refused(synth_argv(corpus, "--seed", "1", "--overwrite"), capsys, "no space left")
    assert digests(corpus) == before and not leftovers(corpus)
    monkeypatch.undo()
    assert main(synth_argv(corpus, "--seed", "1", "--overwrite")) == 0
    assert digests(corpus) != before and not leftovers(corpus)
