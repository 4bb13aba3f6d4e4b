"""The logistic-regression baseline on an ingested synthetic corpus, and the two commands."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from d3dfacs.splits.baseline import chance_f1, run_baseline, score_fold
from d3dfacs.cli import main
from d3dfacs.errors import ParameterError
from d3dfacs.splits import load, make_splits

COMBOS = ["1+2", "4", "12+25", "26"]


@pytest.fixture(scope="module")
def corpus_store(store_family):
    """3 subjects x 4 sequences x 10 frames, synthesised and ingested with
    ground truth (the session's; do not modify it)."""
    return store_family.store(dict(preset="small", seed=0, sequences=COMBOS, n_frames=10,
                                   n_vertices=1500, resolution=(64, 80)), with_groundtruth=True)


def test_chance_f1():
    np.testing.assert_allclose(chance_f1([0.5, 0.25, 1.0]), [2 / 3, 0.4, 1.0])
    assert np.isnan(chance_f1([0.0])[0])


@pytest.mark.slow
def test_baseline_beats_chance_on_synthetic_landmarks(corpus_store, tmp_path):
    result = make_splits(corpus_store, "loso", out=tmp_path, min_count=3, frames="apex:2",
                         features="groundtruth-landmarks@neutral")
    assert result.codes == (1, 2, 4, 12, 25, 26)
    X_train, y_train, X_test, y_test = load(tmp_path, fold=0)
    assert X_train.shape[1] == 47 * 3
    summary = run_baseline(tmp_path)
    per_au = summary[summary.au != "mean"].set_index("au")
    mean = summary.set_index("au").loc["mean"]
    # Every AU is varied by the corpus and each subject performs each
    # sequence, so every fold has positives: F1 and AUC defined everywhere.
    assert per_au["n_folds"].eq(3).all()
    # 5 frames of 1 sequence among 4 per subject: prevalence 0.25, chance
    # F1 0.4 (AU25 is in 1 of 4 sequences too).
    np.testing.assert_allclose(per_au["f1_chance"], 0.4)
    # Measured: mean F1 0.99, mean AUC 1.00 (chance F1 0.40).
    assert mean["f1"] > 0.8 and mean["f1"] > mean["f1_chance"] + 0.35
    assert (per_au["f1"] > per_au["f1_chance"] + 0.2).all()
    assert mean["auc"] > 0.9
    written = pd.read_csv(tmp_path / "baseline.csv")
    assert written["au"].tolist() == [f"AU{c}" for c in result.codes] + ["mean"]
    np.testing.assert_allclose(written["f1"], summary["f1"], atol=1e-4)
    folds = pd.read_csv(tmp_path / "baseline_folds.csv")
    assert len(folds) == 3 * 6
    assert (tmp_path / "baseline_f1.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_raw_landmarks_are_harder_than_neutral_relative(corpus_store, tmp_path):
    # Without removing head motion and identity, the same learner does worse:
    # the @neutral rule is what makes the features comparable across subjects.
    raw = make_splits(corpus_store, "loso", out=tmp_path / "raw", min_count=3, frames="apex:2",
                      features="groundtruth-landmarks")
    relative = make_splits(corpus_store, "loso", out=tmp_path / "rel", min_count=3,
                           frames="apex:2", features="groundtruth-landmarks@neutral")
    assert raw.labels.equals(relative.labels)
    # max_iter=200 keeps the (slowly converging) raw fit short; same for both.
    f1_raw = run_baseline(tmp_path / "raw", write=False, max_iter=200).set_index("au").at["mean", "f1"]
    f1_rel = run_baseline(tmp_path / "rel", write=False, max_iter=200).set_index("au").at["mean", "f1"]
    assert f1_rel > f1_raw + 0.1


def test_no_positive_in_a_test_fold_gives_nan_auc():
    y = np.array([[0, 1], [0, 0], [0, 1], [0, 0]])
    scores = np.array([[0.9, 0.8], [0.2, 0.3], [0.1, 0.6], [0.4, 0.1]])
    f1, auc = score_fold(y, scores)
    assert np.isnan(auc[0]) and np.isnan(f1[0])
    assert auc[1] == 1.0 and f1[1] == 1.0


@pytest.mark.slow
def test_baseline_with_an_au_missing_from_one_test_fold(tmp_path):
    from test_splits import build_store
    # AU 4 only in Eva and Joe: Gwenda's fold has no positive of it.
    store = build_store(tmp_path / "s", [
        ("Eva", "1"), ("Eva", "4"), ("Eva", "1+4"), ("Joe", "1"), ("Joe", "4"),
        ("Gwenda", "1"), ("Gwenda", "12"), ("Eva", "12"), ("Joe", "12")])
    make_splits(store, "loso", out=tmp_path / "out", aus="1,4,12", frames="apex:1",
                features="groundtruth-landmarks@neutral")
    summary = run_baseline(tmp_path / "out")
    per_fold = summary.attrs["per_fold"].set_index(["fold", "au"])
    # LOSO folds in name order: 0 Eva, 1 Gwenda, 2 Joe.
    assert np.isnan(per_fold.at[(1, "AU4"), "auc"]) and per_fold.at[(1, "AU4"), "n_test_pos"] == 0
    assert np.isfinite(per_fold.at[(0, "AU4"), "auc"])
    row = summary.set_index("au").loc["AU4"]
    assert row["n_folds"] == 2 and np.isfinite(row["auc"])


@pytest.mark.slow
def test_baseline_needs_features(corpus_store, tmp_path):
    make_splits(corpus_store, "loso", out=tmp_path, min_count=3)
    with pytest.raises(ParameterError, match="no features"):
        run_baseline(tmp_path)


@pytest.mark.slow
def test_commands(corpus_store, tmp_path, capsys):
    out = tmp_path / "k3"
    assert main(["splits", str(corpus_store), "--protocol", "kfold:3", "--frames", "peak",
                 "--features", "groundtruth-landmarks@neutral", "--aus", "1,4,12,26",
                 "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "12 rows, 4 labels (AU1, AU4, AU12, AU26), 3 folds" in printed
    assert main(["baseline", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "mean" in printed and "F1" in printed and (out / "baseline.csv").exists()
    # An impossible protocol is a clean error (exit 1), not a traceback.
    assert main(["splits", str(corpus_store), "--protocol", "kfold:4", "--out",
                 str(tmp_path / "bad"), "--min-count", "3"]) == 1
    assert "K=4 is more than the 3 subjects" in capsys.readouterr().err


@pytest.mark.slow
def test_texture_references_on_the_ingested_corpus(corpus_store, tmp_path):
    from d3dfacs.splits import iter_batches, load_labelled
    from d3dfacs.store import Store
    make_splits(str(corpus_store), "kfold:3", out=tmp_path, min_count=3, features="textures")
    X_train, train, X_test, test = load_labelled(tmp_path, fold=1)
    assert X_train.shape == (len(train), 64, 80, 3) and X_train.dtype == np.uint8
    store = Store.open(corpus_store)
    prefixes = store.table("sequences").set_index("sequence_id")["array_prefix"]
    for X, rows in ((X_train, train), (X_test, test)):
        for i, row in enumerate(rows.itertuples()):
            expected = store.open_array(f"{prefixes[row.sequence_id]}/texture")[row.frame_index]
            np.testing.assert_array_equal(X[i], expected)
    batches = [x for x, _ in iter_batches(tmp_path, fold=1, split="train", batch_size=5)]
    np.testing.assert_array_equal(np.concatenate(batches), X_train)


#: The model-feature corpus: every subject performs every sequence, at the
#: pipeline tests' resolution, so that the registered meshes are real
#: registrations (aam_dense, Steps 3-6's default) rather than ground truth.
MODEL_CORPUS = dict(preset="small", seed=0, sequences=COMBOS, n_frames=10,
                    resolution=(256, 320), n_vertices=4000)
MODEL_STEPS = ("rasterise", "aam_dense", "register_global", "sample_meshes", "procrustes",
               "build_model")


@pytest.fixture(scope="module")
def model_store(store_family):
    """3 subjects x 4 sequences x 10 frames through the pipeline up to the model."""
    from d3dfacs.store import Store
    return Store.open(store_family.store(MODEL_CORPUS, MODEL_STEPS, with_groundtruth=True,
                                         workers=2))


@pytest.mark.slow
@pytest.mark.parametrize("protocol", ["loso", "kfold:3"])
def test_baseline_on_model_parameters_beats_chance(model_store, tmp_path, protocol):
    # The baseline: the dynamic model's b_X parameters, as each
    # frame's change from its sequence's neutral, tracked by AAM-TPS and
    # registered for real, on a corpus whose AUs are 1, 2, 4, 12, 25, 26.
    make_splits(model_store, protocol, out=tmp_path, min_count=3, frames="apex:2",
                features="model:default@neutral")
    X_train, _, X_test, _ = load(tmp_path, fold=0)
    from d3dfacs.model.api import open_model
    k = open_model(model_store, "default").shape.n_components   # b_X only
    assert X_train.shape[1] == X_test.shape[1] == k and k > 2
    summary = run_baseline(tmp_path).set_index("au")
    mean = summary.loc["mean"]
    np.testing.assert_allclose(summary["f1_chance"].drop("mean"), 0.4)
    # Measured (both protocols: 3 subjects): mean F1 0.794, AUC 0.947 against
    # chance 0.400; every AU's F1 0.61-0.96. Before 3D images were resampled
    # from covered pixels only, the same run gave F1 0.164, AUC 0.539: edge
    # samples pulled toward the origin dominated the model's variance.
    assert mean["f1"] > 0.65 and mean["auc"] > 0.9
    assert (summary["f1"].drop("mean") > summary["f1_chance"].drop("mean")).all()
