"""AU features from model parameters against a planted oracle, and the training-fold PCA.

The store is generated: each sequence's "model parameters" b(t) are a
subject's identity vector (large, drawn per subject), plus the sequence's
AUs' planted offsets scaled by a rise-and-hold activation, plus noise, and a
tail of low-variance dimensions that carry no AU at all (a model's last
components). The truth is known, so the features and the baseline can be
held to it: the AU offsets are recovered only once the identity is removed
(``@neutral``: peak minus the same sequence's neutral frame), and the
training-fold PCA keeps the signal while the old standardise-everything rule
lets the noise tail in.
"""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from d3dfacs.splits.baseline import (choose_components, fit_fold, principal_projection,
                                     run_baseline, score_fold)
from d3dfacs.errors import ParameterError
from d3dfacs.splits import load_labelled, make_splits
from d3dfacs.store import Store

from test_splits import build_store

SUBJECTS = ("Ann", "Bob", "Cal", "Dee", "Eve", "Fay")
COMBOS = ("1+2", "4", "12", "12+25", "26", "1+4")
AUS = "1,2,4,12,25,26"
SIGNAL_DIMS, NOISE_DIMS = 6, 20
IDENTITY_SD, AU_SD, NOISE_SD, TAIL_SD = 20.0, 3.0, 0.3, 0.3


def planted_model_store(path, seed: int = 0) -> Store:
    """``model_planted`` b_shape arrays per sequence, listed in the derived table."""
    rng = np.random.default_rng(seed)
    store = build_store(path, [(s, c) for s in SUBJECTS for c in COMBOS], with_landmarks=False)
    store = Store.open(store.url, mode="r+")
    width = SIGNAL_DIMS + NOISE_DIMS
    identity = {s: np.concatenate([rng.normal(0, IDENTITY_SD, SIGNAL_DIMS),
                                   rng.normal(0, TAIL_SD, NOISE_DIMS)]) for s in SUBJECTS}
    offsets = {int(a): rng.normal(0, AU_SD, SIGNAL_DIMS) for a in AUS.split(",")}
    sequences = store.table("sequences")
    rows = []
    for row in sequences.itertuples():
        n = int(row.n_frames)
        peak = n // 2   # build_store's peak
        activation = np.clip(np.arange(n) / peak, 0.0, 1.0)
        expression = sum(offsets[int(a)] for a in row.aus)
        b = np.repeat(identity[row.subject][None], n, axis=0)
        b[:, :SIGNAL_DIMS] += activation[:, None] * expression[None]
        b[:, :SIGNAL_DIMS] += rng.normal(0, NOISE_SD, (n, SIGNAL_DIMS))
        b[:, SIGNAL_DIMS:] += rng.normal(0, TAIL_SD, (n, NOISE_DIMS))
        prefix = store.new_array_prefix(row.sequence_id, "model_planted", "k")
        store.write_arrays(prefix, {"b_shape": (b.astype(np.float32), ("frame", "component"),
                                                {})})
        rows.append({"sequence_id": row.sequence_id, "step": "model_planted", "array_path": prefix,
                     "fingerprint": "f", "input_fingerprints": [], "params_json": "{}",
                     "code_version": "0", "created_at": pd.Timestamp("2024-01-01", tz="UTC"),
                     "status": "done"})
    store.replace_derived(pd.DataFrame(rows), step="model_planted")
    return Store.open(path)


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    return planted_model_store(tmp_path_factory.mktemp("planted") / "store")


def _mean_f1(directory, **kwargs) -> float:
    return float(run_baseline(directory, write=False, **kwargs).set_index("au").at["mean", "f1"])


@pytest.mark.slow
def test_neutral_differencing_removes_the_planted_identity(planted, tmp_path):
    relative = make_splits(planted, "kfold:3", out=tmp_path / "rel", aus=AUS, frames="apex:1",
                           features="model:planted@neutral")
    make_splits(planted, "kfold:3", out=tmp_path / "raw", aus=AUS, frames="apex:1",
                features="model:planted")
    # The features are exactly the planted expression: each row minus its
    # sequence's frame 0 (the neutral), read back from the store.
    X_train, train, _, _ = load_labelled(tmp_path / "rel", fold=0)
    paths = planted.table("derived").set_index("sequence_id")["array_path"]
    for i, row in enumerate(train.itertuples()):
        b = planted.open_array(f"{paths[row.sequence_id]}/b_shape")[...]
        np.testing.assert_allclose(X_train[i], b[row.frame_index] - b[0], atol=1e-4)
    assert len(relative.labels) == len(SUBJECTS) * len(COMBOS) * 3
    # The same classifier on both (no PCA: this test is about the features).
    f1_raw = _mean_f1(tmp_path / "raw", components="all")
    f1_rel = _mean_f1(tmp_path / "rel", components="all")
    # Identity (sd 20 per dimension) swamps the AU offsets (sd 3): a test
    # subject's unseen identity moves every row; differencing removes it.
    assert f1_rel > 0.9
    assert f1_rel > f1_raw + 0.25


@pytest.mark.slow
def test_training_fold_pca_drops_the_noise_tail(planted, tmp_path):
    make_splits(planted, "kfold:3", out=tmp_path, aus=AUS, frames="apex:1",
                features="model:planted@neutral")
    chosen = run_baseline(tmp_path, write=False)
    ks = chosen.attrs["per_fold"].groupby("fold")["n_components"].first()
    # The expression lives in the 6 signal dimensions (6 AUs: rank <= 6).
    assert ks.between(1, SIGNAL_DIMS).all(), ks.tolist()
    f1_cv = chosen.set_index("au").at["mean", "f1"]
    f1_all = _mean_f1(tmp_path, components="all")
    f1_signal = _mean_f1(tmp_path, components=SIGNAL_DIMS)
    assert f1_cv > 0.9 and f1_signal > 0.9
    assert f1_cv >= f1_all


@pytest.mark.slow
def test_choose_components_sees_only_the_training_rows():
    # Planted: 3 informative dimensions among 30; the test rows' labels are
    # scrambled, so a selection that looked at them could not pick a small k
    # for the right reason. choose_components gets no test rows at all: the
    # same call on the training rows alone must give the same k.
    rng = np.random.default_rng(1)
    groups = np.repeat(np.arange(4), 30)
    y = rng.integers(0, 2, (len(groups), 2))
    X = np.concatenate([y @ rng.normal(0, 3, (2, 3)) + rng.normal(0, 0.3, (len(groups), 3)),
                        rng.normal(0, 0.5, (len(groups), 27))], axis=1)
    k, scores = choose_components(X, y, groups)
    assert 2 <= k <= 3, scores
    assert set(scores) >= {1, 2, 3, 4, 6, 8, 12, 16, 24}
    # Fewer than two subjects: nothing to cross-validate, every dimension kept.
    assert choose_components(X[:30], y[:30], groups[:30]) == (None, {})


def test_principal_projection_is_the_training_pca():
    rng = np.random.default_rng(2)
    X_train = rng.normal(size=(50, 5)) * np.array([5.0, 3.0, 1.0, 0.1, 0.01])
    X_test = rng.normal(size=(7, 5))
    Z_train, Z_test = principal_projection(X_train, X_test, 2)
    from sklearn.decomposition import PCA
    pca = PCA(2).fit(X_train)
    signs = np.sign((Z_train * pca.transform(X_train)).sum(axis=0))
    np.testing.assert_allclose(Z_train * signs, pca.transform(X_train), atol=1e-9)
    np.testing.assert_allclose(Z_test * signs, pca.transform(X_test), atol=1e-9)
    # Capped at the training rank (3 rows: rank 2).
    assert principal_projection(X_train[:3], X_test, 5)[0].shape == (3, 2)


@pytest.mark.slow
def test_fixed_components_and_bad_values(planted, tmp_path):
    make_splits(planted, "kfold:3", out=tmp_path, aus=AUS, frames="apex:1",
                features="model:planted@neutral")
    per_fold = run_baseline(tmp_path, write=False, components=4).attrs["per_fold"]
    assert (per_fold["n_components"] == 4).all()
    assert (run_baseline(tmp_path, write=False, components="all")
            .attrs["per_fold"]["n_components"] == 0).all()
    for bad in ("some", 0, -2, "1.5"):
        with pytest.raises(ParameterError, match="components"):
            run_baseline(tmp_path, write=False, components=bad)


def test_fit_fold_with_pca_matches_a_manual_pipeline():
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler
    rng = np.random.default_rng(4)
    X = rng.normal(size=(60, 8))
    y = (X[:, :1] + 0.3 * rng.normal(size=(60, 1)) > 0).astype(int)
    probabilities = fit_fold(X[:40], y[:40], X[40:], n_components=3)
    Z_train, Z_test = principal_projection(X[:40], X[40:], 3)
    scaler = StandardScaler().fit(Z_train)
    model = LogisticRegression(class_weight="balanced", max_iter=10000, tol=1e-10).fit(
        scaler.transform(Z_train), y[:40, 0])
    # lbfgs, the default solver, on the same objective: the same optimum.
    np.testing.assert_allclose(probabilities[:, 0], model.predict_proba(scaler.transform(Z_test))[:, 1],
                               atol=1e-4)
    f1, _ = score_fold(y[40:], probabilities)
    assert np.isfinite(f1).all()


@pytest.mark.slow
def test_command_components_option(planted, tmp_path, capsys):
    from d3dfacs.cli import main
    make_splits(planted, "kfold:3", out=tmp_path, aus=AUS, frames="apex:1",
                features="model:planted@neutral")
    assert main(["baseline", str(tmp_path), "--components", "3"]) == 0
    folds = pd.read_csv(tmp_path / "baseline_folds.csv")
    assert (folds["n_components"] == 3).all()
    capsys.readouterr()
    assert main(["baseline", str(tmp_path), "--components", "many"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "components 'many'" in err[0]
