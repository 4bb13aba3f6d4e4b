"""Splits, labels, writing and the loader, on hand-made catalogues with planted arrays."""
from __future__ import annotations

import tracemalloc

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

from d3dfacs.store.schema import au_code_rows, sequence_record
from d3dfacs.errors import InputError, ParameterError
from d3dfacs.facs import parse_facs
from d3dfacs.splits import (fold_cost, greedy_folds, iter_batches, load, load_labelled,
                                 make_splits, read_meta, round_robin_folds, subject_counts)
from d3dfacs.store import Store

N_LANDMARKS = 47


def build_store(path, sequences, *, n_frames=9, with_landmarks=True, seed=0,
                peak_index=None):
    """A store from ``(subject, combo)`` pairs (folder = bare combo).

    Each sequence has ``n_frames`` frames numbered from 100; its peak is at
    ``peak_index`` (default: the middle). With ``with_landmarks``, the raw
    prefix holds ``groundtruth/landmarks_mm (frame, 47, 3)``: a seeded
    neutral face plus, per coded AU, a fixed displacement pattern scaled by a
    rise-and-hold activation (0 at frame 0, 1 from the peak on).
    """
    rng = np.random.default_rng(seed)
    store = Store.create(path)
    patterns = {}
    base = rng.normal(0.0, 30.0, (N_LANDMARKS, 3))
    rows, codes, frames = [], [], []
    for number, (subject, text) in enumerate(sequences):
        combo = parse_facs(text)
        folder = combo.bare
        sequence_id = f"{subject}/{folder}"
        numbers = list(range(100, 100 + n_frames))
        peak = n_frames // 2 if peak_index is None else peak_index
        prefix = f"sequences/{sequence_id}/raw/k{number}"
        if with_landmarks:
            t = np.clip(np.arange(n_frames) / max(peak, 1), 0.0, 1.0)
            points = np.repeat(base[None], n_frames, axis=0)
            for code in combo.numbers:
                pattern = patterns.setdefault(code, rng.normal(0.0, 2.0, (N_LANDMARKS, 3)))
                points = points + t[:, None, None] * pattern[None]
            points = points + rng.normal(0.0, 0.3, points.shape)
            store.write_arrays(prefix, {"groundtruth/landmarks_mm": (
                points.astype(np.float32), ("frame", "landmark", "xyz"), {"units": "mm"})})
        rows.append(sequence_record(subject, folder, combo, frame_numbers=numbers,
                                    peak_frame=numbers[peak], source="coding_sheet",
                                    array_prefix=prefix, content_hash=f"h{number}"))
        codes += au_code_rows(sequence_id, combo)
        frames += [{"sequence_id": sequence_id, "frame": n, "frame_index": i,
                    "obj_path": f"{sequence_id}/{folder}_{n:03d}.obj",
                    "bmp_path": f"{sequence_id}/{folder}_{n:03d}.bmp", "n_vertices": 10,
                    "n_uvs": 10, "n_faces": 8, "obj_sha256": "a", "bmp_sha256": "b",
                    "is_peak": i == peak} for i, n in enumerate(numbers)]
    names = sorted({s for s, _ in sequences})
    subjects = [{"subject_id": i, "subject": name, "facs_expert": False,
                 "n_sequences": sum(s == name for s, _ in sequences),
                 "n_frames": n_frames * sum(s == name for s, _ in sequences)}
                for i, name in enumerate(names)]
    store.commit({"sequences": pd.DataFrame(rows), "au_codes": pd.DataFrame(codes),
                  "frames": pd.DataFrame(frames), "subjects": pd.DataFrame(subjects)})
    return Store.open(path)


# Three subjects; AU 9 only in Joe, AU 43 (AU) + 61 (eye) + 19 (AD) in several.
THREE = [
    ("Eva", "1C+2B"), ("Eva", "4D"), ("Eva", "L12C+25B"), ("Eva", "43+61"), ("Eva", "19+25"),
    ("Joe", "1+2+4"), ("Joe", "12E"), ("Joe", "9+25"), ("Joe", "43+61"), ("Joe", "19+26"),
    ("Gwenda", "1B"), ("Gwenda", "4+12"), ("Gwenda", "L12B+R12D+25"), ("Gwenda", "2+43"),
    ("Gwenda", "61+19"),
]
BASIC_AUS = "1,2,4,12,25"

#: Ten subjects with uneven AU loads: subject i codes ~i+4 sequences drawn
#: from a skewed pool, so that how subjects are grouped matters.
POOL = ["1+2", "4", "12", "12+25", "25+26", "1+4", "6+12", "10+17", "20+25", "15+17",
        "2", "9+10"]


def ten_subjects(seed=1):
    rng = np.random.default_rng(seed)
    names = ["Adrian", "Darren", "Eva", "Gwenda", "Helen", "James", "Joe", "Kornelia",
             "Michaela", "Nat"]
    weights = np.linspace(3.0, 0.5, len(POOL))
    weights /= weights.sum()
    out = []
    for i, name in enumerate(names):
        n = 3 + (7 * i) % 9
        for j in rng.choice(len(POOL), size=n, replace=False, p=weights):
            out.append((name, POOL[j]))
    return out


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    return build_store(tmp_path_factory.mktemp("three") / "store", THREE)


@pytest.fixture(scope="module")
def ten(tmp_path_factory):
    return build_store(tmp_path_factory.mktemp("ten") / "store", ten_subjects(),
                       n_frames=5, with_landmarks=False)


def assert_exclusive(out):
    splits = pq.read_table(out / "splits.parquet").to_pandas()
    labels = pq.read_table(out / "labels.parquet").to_pandas()
    for fold, rows in splits.groupby("fold"):
        train = set(rows.loc[rows.split == "train", "subject"])
        test = set(rows.loc[rows.split == "test", "subject"])
        assert train and test and not train & test
        assert train | test == set(labels["subject"])
        assert set(labels.loc[labels["fold"] == fold, "subject"]) == test
    return splits, labels


# -- protocols -----------------------------------------------------------------

@pytest.mark.parametrize("protocol, n_folds", [("loso", 3), ("kfold:3", 3), ("holdout:0.3", 1)])
def test_protocols_are_subject_exclusive(three, tmp_path, protocol, n_folds):
    result = make_splits(three, protocol, out=tmp_path, aus=BASIC_AUS)
    splits, labels = assert_exclusive(tmp_path)
    assert splits["fold"].nunique() == n_folds == len(result.folds)
    assert len(splits) == 3 * n_folds
    if protocol == "loso":  # one subject per fold, in name order
        test = splits[splits.split == "test"].sort_values("fold")["subject"].tolist()
        assert test == ["Eva", "Gwenda", "Joe"]


def test_kfold_5_and_fixed_on_ten_subjects(ten, tmp_path):
    for name in ("kfold:3", "kfold:5"):
        result = make_splits(ten, name, out=tmp_path / name, min_count=3)
        splits, labels = assert_exclusive(tmp_path / name)
        k = int(name.split(":")[1])
        assert result.folds == list(range(k))
        assert splits[splits.split == "test"].groupby("fold").size().min() >= 1
    fixed = tmp_path / "folds.csv"
    subjects = sorted(ten.table("sequences")["subject"].unique())
    fixed.write_text("subject,fold\n" + "".join(f"{s},{i % 2}\n" for i, s in enumerate(subjects)))
    result = make_splits(ten, fixed=fixed, out=tmp_path / "fixed", min_count=3)
    splits, labels = assert_exclusive(tmp_path / "fixed")
    assert result.folds == [0, 1]
    tested = splits[splits.split == "test"].set_index("subject")["fold"]
    assert tested.to_dict() == {s: i % 2 for i, s in enumerate(subjects)}
    assert "--fixed" in read_meta(tmp_path / "fixed")["command"]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_greedy_balances_better_than_round_robin(tmp_path, seed):
    store = build_store(tmp_path / "s", ten_subjects(seed), n_frames=3, with_landmarks=False)
    result = make_splits(store, "kfold:5", min_count=3)
    counts = subject_counts(result.labels, result.codes)
    values = counts[[f"au_{c}" for c in result.codes]].to_numpy(np.float64)
    subjects = list(counts.index)
    assert len(subjects) == 10
    for k in (3, 5):
        greedy = greedy_folds(counts, k)
        naive = round_robin_folds(subjects, k)
        g = np.array([greedy[s] for s in subjects])
        r = np.array([naive[s] for s in subjects])
        assert set(g) == set(range(k))
        assert fold_cost(values, g, k) <= fold_cost(values, r, k)
        # The local search never makes the plain greedy worse.
        plain = greedy_folds(counts, k, improve=False)
        assert fold_cost(values, g, k) <= fold_cost(values, np.array([plain[s] for s in subjects]), k)
        # Stated tolerance (schemas/splits.md): every fold's count of every
        # AU is within (largest single-subject count of that AU) + 1 of the
        # target total/K, and the RMS deviation is below one positive.
        loads = np.zeros((k, values.shape[1]))
        np.add.at(loads, g, values)
        deviation = loads - values.sum(axis=0) / k
        assert (np.abs(deviation) <= values.max(axis=0) + 1).all(), deviation
        assert np.sqrt(np.mean(deviation ** 2)) < 1.0
    # The written per-fold table is the greedy's.
    g = greedy_folds(counts, 5)
    for fold in range(5):
        members = [s for s in subjects if g[s] == fold]
        assert result.au_counts.loc[fold, "au_12"] == counts.loc[members, "au_12"].sum()


@pytest.mark.slow
def test_holdout_fraction_and_seed(ten):
    total = len(make_splits(ten, "holdout:0.3", min_count=3).labels)
    tests = set()
    for seed in range(4):
        result = make_splits(ten, "holdout:0.3", min_count=3, seed=seed)
        test = result.labels[result.labels["fold"] == 0]
        assert abs(len(test) / total - 0.3) < 0.1
        tests.add(tuple(sorted(test["subject"].unique())))
        again = make_splits(ten, "holdout:0.3", min_count=3, seed=seed)
        assert again.labels["fold"].tolist() == result.labels["fold"].tolist()
    assert len(tests) > 1  # the seed matters


@pytest.mark.parametrize("kwargs, message", [
    ({"protocol": "kfold:4", "aus": BASIC_AUS}, "K=4 is more than the 3 subjects"),
    ({"protocol": "loso", "aus": "1,9"}, "AU 9 cannot be learned in fold 2"),
    ({"protocol": "holdout:1.5"}, "outside (0, 1)"),
    ({"protocol": "holdout:0"}, "outside (0, 1)"),
    ({"protocol": "kfold:1"}, "at least 2"),
    ({"protocol": "leave-two-out"}, "use loso, kfold:K"),
    ({"protocol": "loso", "aus": "61"}, "add --include-eye-head"),
    ({"protocol": "loso", "aus": "19"}, "add --include-ad"),
    ({"protocol": "loso", "min_count": 99}, "no code of kinds"),
    ({"protocol": "loso", "frames": "apex:x"}, "K must be an integer"),
    ({"protocol": "loso", "features": "landmarks"}, "needs a derived step"),
    ({"protocol": "loso", "aus": BASIC_AUS, "features": "landmarks:lk", "out": True},
     "no done 'lk' row"),
])
def test_impossible_protocols_raise(three, tmp_path, kwargs, message):
    if kwargs.pop("out", False):
        kwargs["out"] = tmp_path
    with pytest.raises(ParameterError) as error:
        make_splits(three, **kwargs)
    assert message in str(error.value)


def test_fixed_file_errors(three, tmp_path):
    path = tmp_path / "folds.csv"
    path.write_text("subject,fold\nEva,0\nJoe,1\n")
    with pytest.raises(ParameterError, match=r"\['Gwenda'\] of the store have no fold"):
        make_splits(three, fixed=path, aus=BASIC_AUS)
    path.write_text("subject,fold\nEva,0\nJoe,1\nGwenda,1\nZoe,0\n")
    with pytest.raises(ParameterError, match=r"\['Zoe'\] are not in the store"):
        make_splits(three, fixed=path, aus=BASIC_AUS)
    path.write_text("subject,fold\nEva,0\nJoe,one\n")
    with pytest.raises(InputError) as error:
        make_splits(three, fixed=path, aus=BASIC_AUS)
    assert error.value.line == 3 and "not an integer" in str(error.value)
    path.write_text("name,split\nEva,0\n")
    with pytest.raises(InputError, match="header 'subject,fold'"):
        make_splits(three, fixed=path)
    # A fold whose only subject has no labelled frame cannot be tested;
    # -1 keeps a subject in training only.
    path.write_text("subject,fold\nEva,0\nJoe,0\nGwenda,-1\n")
    result = make_splits(three, fixed=path, aus=BASIC_AUS)
    assert result.folds == [0]
    assert set(result.labels.loc[result.labels.fold == -1, "subject"]) == {"Gwenda"}


# -- labels --------------------------------------------------------------------

def test_peak_labels_and_intensities(three):
    result = make_splits(three, "loso", min_count=2)
    labels = result.labels
    assert len(labels) == len(THREE)
    assert labels.groupby("sequence_id").size().eq(1).all()
    # Default selection: AU kinds only, in >= 2 sequences (9 is in one).
    assert result.codes == (1, 2, 4, 12, 25, 43)
    codes = three.table("au_codes")
    sequences = three.table("sequences").set_index("sequence_id")
    for row in labels.itertuples():
        assert row.frame == sequences.at[row.sequence_id, "peak_frame"]
        coded = codes[codes.sequence_id == row.sequence_id]
        for code in result.codes:
            here = coded[coded.code == code]
            assert getattr(row, f"au_{code}") == int(len(here) > 0)
            expected = int(here["intensity_level"].max()) if len(here) else 0
            assert getattr(row, f"int_{code}") == expected
    bilateral = labels.set_index("sequence_id").loc["Gwenda/12+25"]
    assert bilateral["int_12"] == 4  # L12B + R12D keeps D
    assert labels.set_index("sequence_id").loc["Eva/1+2", "int_2"] == 2


def test_ad_and_eye_codes_need_flags(three):
    plain = make_splits(three, "loso", min_count=3).codes
    assert 61 not in plain and 19 not in plain and 43 in plain
    eye = make_splits(three, "loso", min_count=3, include_eye_head=True).codes
    assert 61 in eye and 19 not in eye
    both = make_splits(three, "loso", min_count=3, include_eye_head=True, include_ad=True)
    assert {19, 61} <= set(both.codes)
    assert both.labels.set_index("sequence_id").loc["Joe/19+26", "au_19"] == 1


def test_apex_window_and_all_frames_rule(tmp_path):
    store = build_store(tmp_path / "s", [("A", "1"), ("A", "4"), ("B", "1+4"), ("B", "4")],
                        n_frames=11, with_landmarks=False, peak_index=7)
    apex = make_splits(store, "loso", aus="1,4", frames="apex:2").labels
    assert apex.groupby("sequence_id").size().eq(5).all()
    assert apex.groupby("sequence_id")["frame"].apply(list).iloc[0] == [105, 106, 107, 108, 109]
    # Near the end only the frames that exist are kept: peak 107 of 100..110.
    clipped = make_splits(store, "loso", aus="1,4", frames="apex:4").labels
    assert clipped.groupby("sequence_id").size().eq(8).all()
    every = make_splits(store, "loso", aus="1,4", frames="all:1").labels
    one = every[every.sequence_id == "B/1+4"].set_index("frame")
    assert len(one) == 11
    # Peak 107, apex window 106..108; neutral: the first 20% of the 7-frame
    # rise, i.e. distance >= 5.6 (frames 100, 101).
    assert one.loc[[100, 101], "phase"].tolist() == ["neutral", "neutral"]
    assert (one.loc[[100, 101], ["au_1", "au_4", "int_1"]] == 0).all().all()
    assert one.loc[102:105, "phase"].eq("onset").all()
    assert one.loc[106:108, "phase"].eq("apex").all()
    assert one.loc[109:110, "phase"].eq("offset").all()
    assert (one.loc[102:110, ["au_1", "au_4"]] == 1).all().all()
    weights = one.loc[102:105, "weight"].to_numpy()
    assert np.all(np.diff(weights) > 0) and weights[-1] < 1 and weights[0] > 0
    assert one.loc[106:108, "weight"].eq(1.0).all()


# -- writing, determinism ---------------------------------------------------------

def test_writes_are_byte_identical(three, tmp_path):
    for name in ("a", "b"):
        make_splits(three, "kfold:3", out=tmp_path / name, aus=BASIC_AUS,
                    frames="apex:1", features="groundtruth-landmarks")
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == [".d3dfacs-output", "README.md", "features.npy", "labels.parquet",
                     "splits.json", "splits.parquet"]
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    readme = (tmp_path / "a" / "README.md").read_text()
    import hashlib
    for name in names:
        if name not in ("README.md", ".d3dfacs-output"):
            digest = hashlib.sha256((tmp_path / "a" / name).read_bytes()).hexdigest()
            assert f"`{name}`: `{digest}`" in readme
    meta = read_meta(tmp_path / "a")
    assert meta["store_fingerprint"] in readme
    assert "--protocol kfold:3" in readme and "| fold | test subjects" in readme


def test_fingerprint_follows_content(three, tmp_path):
    first = make_splits(three, "loso", aus=BASIC_AUS).fingerprint
    copy = build_store(tmp_path / "copy", THREE)
    assert make_splits(copy, "loso", aus=BASIC_AUS).fingerprint != first  # new timestamps
    assert make_splits(Store.open(three.url), "loso", aus=BASIC_AUS).fingerprint == first


# -- features and the loader --------------------------------------------------------

def test_loader_shapes_and_alignment(three, tmp_path):
    make_splits(three, "loso", out=tmp_path, aus=BASIC_AUS, frames="apex:1",
                features="groundtruth-landmarks")
    X_train, y_train, X_test, y_test = load(tmp_path, fold=1)
    _, train, _, test = load_labelled(tmp_path, fold=1)
    assert set(test["subject"]) == {"Gwenda"} and "Gwenda" not in set(train["subject"])
    assert X_train.shape == (len(train), N_LANDMARKS * 3) and X_train.dtype == np.float32
    assert X_test.shape == (len(test), N_LANDMARKS * 3)
    assert y_train.shape == (len(train), 5) and y_test.dtype == np.int8
    assert len(train) + len(test) == 3 * len(THREE)
    # Each row is its own frame's landmarks, read straight from the store.
    for frame, X in ((train, X_train), (test, X_test)):
        for i in (0, len(frame) - 1):
            row = frame.iloc[i]
            prefix = three.table("sequences").set_index("sequence_id").at[row.sequence_id,
                                                                           "array_prefix"]
            expected = three.open_array(f"{prefix}/groundtruth/landmarks_mm")[row.frame_index]
            np.testing.assert_array_equal(X[i], np.asarray(expected).ravel())
    np.testing.assert_array_equal(y_test, test[[f"au_{c}" for c in (1, 2, 4, 12, 25)]])


def test_reference_features_resolve_through_the_store(tmp_path):
    # A mesh step's output stand-in: per-sequence vertices_mm arrays under a
    # derived prefix, listed in the derived table.
    store = build_store(tmp_path / "store", THREE, with_landmarks=False)
    store = Store.open(store.url, mode="r+")
    rng = np.random.default_rng(3)
    rows, vertices = [], {}
    for sequence_id, n_frames in zip(store.table("sequences").sequence_id,
                                     store.table("sequences").n_frames):
        prefix = store.new_array_prefix(sequence_id, "meshes_fake", "k")
        vertices[sequence_id] = rng.normal(size=(n_frames, 20, 3)).astype(np.float32)
        store.write_arrays(prefix, {"vertices_mm": (vertices[sequence_id],
                                                    ("frame", "vertex", "xyz"), {"units": "mm"})})
        rows.append({"sequence_id": sequence_id, "step": "meshes_fake", "array_path": prefix,
                     "fingerprint": "f", "input_fingerprints": [], "params_json": "{}",
                     "code_version": "0", "created_at": pd.Timestamp("2024-01-01", tz="UTC"),
                     "status": "done"})
    store.replace_derived(pd.DataFrame(rows), step="meshes_fake")
    make_splits(store, "loso", out=tmp_path / "out", aus=BASIC_AUS, features="meshes:fake")
    out = tmp_path / "out"
    assert not (out / "features.npy").exists()
    refs = pq.read_table(out / "features.parquet").to_pandas()
    assert list(refs.columns) == ["array_path", "frame_index"] and len(refs) == len(THREE)
    X_train, y_train, X_test, y_test = load(out, fold=0)
    assert X_train.shape[1:] == (20, 3) and X_train.dtype == np.float32
    _, train, _, test = load_labelled(out, fold=0)
    for X, frame in ((X_train, train), (X_test, test)):
        for i, row in enumerate(frame.itertuples()):
            np.testing.assert_array_equal(X[i], vertices[row.sequence_id][row.frame_index])
    batches = list(iter_batches(out, fold=0, split="test", batch_size=2))
    assert sum(len(x) for x, _ in batches) == len(y_test)
    np.testing.assert_array_equal(np.concatenate([x for x, _ in batches]), X_test)


def test_iter_batches_cover_each_row_once_with_bounded_memory(three, tmp_path):
    make_splits(three, "loso", out=tmp_path, aus=BASIC_AUS, frames="all")
    labels = pq.read_table(tmp_path / "labels.parquet").to_pandas()
    # A large feature file: 64 KiB per row (~10 MB); the iterator must not read it whole.
    width = 16384
    matrix = np.lib.format.open_memmap(tmp_path / "features.npy", mode="w+", dtype=np.float32,
                                       shape=(len(labels), width))
    matrix[:, 0] = np.arange(len(labels))
    matrix.flush()
    del matrix
    import json
    meta = json.loads((tmp_path / "splits.json").read_text())
    meta["features"] = {"source": "test", "kind": "vector", "file": "features.npy",
                        "shape": [len(labels), width], "dtype": "float32"}
    (tmp_path / "splits.json").write_text(json.dumps(meta))
    size = len(labels) * width * 4
    for fold in (0, 1, 2):
        seen = []
        tracemalloc.start()
        for split in ("train", "test"):
            for X, y in iter_batches(tmp_path, fold=fold, split=split, batch_size=7):
                assert len(X) == len(y) <= 7 and X.shape[1] == width
                rows = X[:, 0].astype(int)
                np.testing.assert_array_equal(
                    y, labels.loc[rows, [f"au_{c}" for c in (1, 2, 4, 12, 25)]].to_numpy())
                assert (labels.loc[rows, "fold"] == fold).all() == (split == "test")
                seen += rows.tolist()
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert sorted(seen) == list(range(len(labels)))
        assert peak < size / 8, (peak, size)
