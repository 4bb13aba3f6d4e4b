"""A reference AU-recognition baseline on a splits folder: one logistic regression per AU.

For every fold of a folder written by :func:`d3dfacs.splits.make_splits`,
the training rows' features are reduced to their first ``k`` principal
components (a PCA of the training rows only, centred on their mean), the
components are standardised on the training rows (``StandardScaler``) and
one ``LogisticRegression(class_weight="balanced")`` per AU is fitted, with
the rows' ``weight`` column as sample weights (1 except for onset/offset
frames of ``--frames all``). ``k`` is chosen **inside the training fold**
(``components="cv"``, the default): an inner subject-disjoint
cross-validation (``GroupKFold`` over the training subjects, at most
:data:`INNER_FOLDS` folds) scores every ``k`` of :data:`COMPONENT_GRID` up to
the training rank by its mean F1 over AUs, and the best (smallest on ties)
is refitted on the whole training fold; the test subjects are never seen.
Why: standardising every input dimension to unit variance gives the
low-variance ones, learnt from a few training subjects, as much weight as
the expression's main modes, so a long feature vector (a model's b_X with
dozens of components, 94 landmark coordinates) is mostly noise to the
classifier; the PCA keeps the training fold's main modes of variation and
drops the rest. ``components="all"`` is the earlier rule (standardise every
input dimension, no PCA); an integer fixes ``k``. Features are assumed to
share one unit (mm, px, model parameters in mm), as every vector source
does, so the PCA runs on the raw centred features.

Test rows are scored as the AU literature reports:

* F1 of the predictions thresholded at probability 0.5, per AU and fold;
* ROC AUC of the probabilities, per AU and fold.

A fold whose test rows hold no positive of an AU has NaN F1 and AUC for that
AU (both are undefined without positives); per-AU figures are the mean over
the folds where they are defined, and the reported mean is the mean over AUs.
Chance F1 is that of predicting every test row positive: ``2p / (1 + p)``
at the test prevalence ``p`` (pooled over folds).
"""
from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import ParameterError
from ..runtime.outdir import check_files, staged_files

SUMMARY_COLUMNS = ["au", "f1", "auc", "f1_chance", "prevalence", "n_test_pos", "n_test",
                   "n_folds"]
#: What :func:`run_baseline` writes into the splits folder.
OUTPUT_FILES = ("baseline.csv", "baseline_folds.csv", "baseline_f1.png")
#: Training-fold PCA sizes the inner cross-validation tries (capped at the rank).
COMPONENT_GRID = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128)
#: At most this many inner (subject-disjoint) folds choose ``k``.
INNER_FOLDS = 3


def chance_f1(prevalence: np.ndarray) -> np.ndarray:
    """F1 of the all-positive predictor at a positive rate ``prevalence``."""
    p = np.asarray(prevalence, dtype=np.float64)
    return np.where(p > 0, 2 * p / (1 + p), np.nan)


def principal_projection(X_train: np.ndarray, X_test: np.ndarray,
                         k: int) -> tuple[np.ndarray, np.ndarray]:
    """Both row sets on the first ``k`` principal axes of the training rows.

    ``Z = (X - mean_train) V_kᵀ`` with ``V_k`` the top-``k`` right singular
    vectors of the centred training matrix (``k`` is capped at its rank).

    Returns
    -------
    Z_train : (n, k') float64
    Z_test : (m, k') float64
        ``k' = min(k, rank)``.
    """
    mean = X_train.mean(axis=0)
    _, singular, vt = np.linalg.svd(X_train - mean, full_matrices=False)
    rank = int((singular > singular[:1].max(initial=0.0) * 1e-10).sum()) if singular.size else 0
    axes = vt[:max(1, min(int(k), rank))]
    return (X_train - mean) @ axes.T, (X_test - mean) @ axes.T


def training_rank(X_train: np.ndarray) -> int:
    """Numerical rank of the centred training rows (at most ``n - 1``)."""
    X = np.asarray(X_train, dtype=np.float64).reshape(len(X_train), -1)
    singular = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    return int((singular > singular[:1].max(initial=0.0) * 1e-10).sum()) if singular.size else 0


def fit_fold(X_train: np.ndarray, y_train: np.ndarray, X_test: np.ndarray, *,
             sample_weight: np.ndarray | None = None, C: float = 1.0,
             max_iter: int = 1000, n_components: int | None = None) -> np.ndarray:
    """Probabilities of each AU for the test rows of one fold.

    Parameters
    ----------
    X_train : (n, d) array
    y_train : (n, a) int array, multi-hot
    X_test : (m, d) array
    sample_weight : (n,) array, optional
    C : float
        Inverse L2 regularisation strength.
    max_iter : int
    n_components : int, optional
        Reduce to the training rows' first ``n_components`` principal
        components (:func:`principal_projection`) before standardising;
        None: standardise every input dimension.

    Returns
    -------
    (m, a) float64
        NaN columns for AUs with a single class in ``y_train``.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    X_train = np.asarray(X_train, dtype=np.float64).reshape(len(X_train), -1)
    X_test = np.asarray(X_test, dtype=np.float64).reshape(len(X_test), -1)
    if n_components is not None:
        X_train, X_test = principal_projection(X_train, X_test, n_components)
    scaler = StandardScaler().fit(X_train)
    Z_train, Z_test = scaler.transform(X_train), scaler.transform(X_test)
    scores = np.full((len(X_test), y_train.shape[1]), np.nan)
    for j in range(y_train.shape[1]):
        target = y_train[:, j]
        if len(np.unique(target)) < 2:
            continue
        # newton-cholesky: the same L2 objective as lbfgs, solved exactly; ~10x faster
        # at these sizes (tens of features, hundreds of rows), which the inner CV needs.
        model = LogisticRegression(C=C, class_weight="balanced", max_iter=max_iter,
                                   solver="newton-cholesky")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", category=UserWarning)
            model.fit(Z_train, target, sample_weight=sample_weight)
        scores[:, j] = model.predict_proba(Z_test)[:, 1]
    return scores


def score_fold(y_test: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-AU F1 (threshold 0.5) and ROC AUC; NaN where a column has no positive."""
    from sklearn.metrics import f1_score, roc_auc_score
    f1 = np.full(y_test.shape[1], np.nan)
    auc = np.full(y_test.shape[1], np.nan)
    for j in range(y_test.shape[1]):
        truth, score = y_test[:, j], scores[:, j]
        if truth.sum() == 0 or np.isnan(score).any():
            continue
        f1[j] = f1_score(truth, score >= 0.5, zero_division=0.0)
        if truth.sum() < len(truth):
            auc[j] = roc_auc_score(truth, score)
    return f1, auc


def choose_components(X_train: np.ndarray, y_train: np.ndarray, groups: np.ndarray, *,
                      sample_weight: np.ndarray | None = None, C: float = 1.0,
                      max_iter: int = 1000, grid=COMPONENT_GRID,
                      inner_folds: int = INNER_FOLDS) -> tuple[int | None, dict]:
    """The PCA size ``k`` for one training fold, by inner subject-disjoint CV.

    The training rows are split by ``groups`` (their subjects) into
    ``min(inner_folds, n_subjects)`` ``GroupKFold`` folds; each ``k`` of
    ``grid`` up to the smallest inner training rank (plus that rank) is
    fitted on the inner training rows (:func:`fit_fold`) and scored by the
    mean over inner folds of the mean F1 over AUs (AUs without an inner test
    positive skipped, the same for every ``k``).

    Returns
    -------
    k : int or None
        The best ``k`` (smallest among ties); None with fewer than two
        training subjects (nothing to cross-validate: the caller keeps every
        dimension).
    scores : dict of int -> float
        Inner mean F1 of every ``k`` tried.
    """
    from sklearn.model_selection import GroupKFold
    X = np.asarray(X_train, dtype=np.float64).reshape(len(X_train), -1)
    groups = np.asarray(groups)
    n_groups = len(np.unique(groups))
    if n_groups < 2:
        return None, {}
    splits = list(GroupKFold(n_splits=min(int(inner_folds), n_groups)).split(X, groups=groups))
    rank = min(training_rank(X[train]) for train, _ in splits)
    candidates = sorted({int(k) for k in grid if k <= rank} | {max(rank, 1)})
    weight = None if sample_weight is None else np.asarray(sample_weight)
    scores = {}
    for k in candidates:
        per_fold = []
        for train, test in splits:
            probabilities = fit_fold(X[train], y_train[train], X[test], C=C, max_iter=max_iter,
                                     sample_weight=None if weight is None else weight[train],
                                     n_components=k)
            f1, _ = score_fold(y_train[test], probabilities)
            if np.isfinite(f1).any():
                per_fold.append(np.nanmean(f1))
        scores[k] = float(np.mean(per_fold)) if per_fold else np.nan
    finite = {k: v for k, v in scores.items() if np.isfinite(v)}
    if not finite:
        return None, scores
    best = max(finite.values())
    return min(k for k, v in finite.items() if v >= best - 1e-12), scores


def _fold_components(components, X_train, y_train, train, sample_weight, C, max_iter):
    """``n_components`` for :func:`fit_fold` under the ``components`` rule."""
    if components == "all":
        return None
    if components == "cv":
        k, _ = choose_components(X_train, y_train, train["subject"].to_numpy(),
                                 sample_weight=sample_weight, C=C, max_iter=max_iter)
        return k
    return int(components)


def _check_components(components) -> "str | int":
    """``components`` as given (``"cv"``, ``"all"``) or as a positive int."""
    if components in ("cv", "all"):
        return components
    text = str(components).strip()
    if not isinstance(components, bool) and text.isdigit() and int(text) >= 1:
        return int(text)
    raise ParameterError(f"components {components!r}: use 'cv' (chosen on the training "
                         "folds), 'all' (no PCA) or a positive integer")


def run_baseline(directory, *, folds=None, C: float = 1.0, max_iter: int = 1000,
                 components: "str | int" = "cv", write: bool = True, store=None,
                 overwrite: bool = False, progress: bool = False) -> pd.DataFrame:
    """Train and score the baseline on every fold of a splits folder.

    Parameters
    ----------
    directory : path
        Written by :func:`d3dfacs.splits.make_splits` with ``features``.
    folds : list of int, optional
        Default: every fold.
    C, max_iter : LogisticRegression settings.
    components : "cv", "all" or int
        Training-fold PCA size: chosen by inner CV on the training subjects
        (:func:`choose_components`), none (``"all"``: every input dimension
        standardised), or fixed.
    write : bool
        Write ``DIR/baseline.csv`` (this table), ``DIR/baseline_folds.csv``
        (per fold and AU) and the bar chart ``DIR/baseline_f1.png``, all
        three or none (:func:`d3dfacs.runtime.outdir.staged_files`).
    store : Store, optional
        For reference features.
    overwrite : bool
        Replace the files of an earlier baseline (else they are an error,
        raised before any training).

    Returns
    -------
    DataFrame
        One row per AU (``au`` = ``AU<n>``) and a last row ``mean`` (mean
        over AUs): columns ``f1``, ``auc``, ``f1_chance``, ``prevalence``,
        ``n_test_pos``, ``n_test``, ``n_folds`` (folds where F1 is defined).
        ``attrs["per_fold"]`` holds the per-fold table (with each fold's
        ``n_components``, 0 for ``"all"``).
    """
    from .read import open_labelled, read_meta
    directory = Path(directory)
    meta = read_meta(directory)
    if meta.get("features") is None:
        raise ParameterError(f"{directory}: the splits have no features; rerun d3dfacs splits "
                             "with --features (e.g. groundtruth-landmarks or model:<name>)")
    columns = meta["label_columns"]
    codes = meta["codes"]
    chosen = meta["folds"] if folds is None else list(folds)
    unknown = sorted(set(chosen) - set(meta["folds"]))
    if unknown:
        raise ParameterError(f"{directory}: no folds {unknown}; folds are {meta['folds']}")
    components = _check_components(components)
    outputs = [directory / name for name in OUTPUT_FILES]
    if write:
        check_files(outputs, overwrite=overwrite, option="baseline")
    folder = open_labelled(directory, store=store)
    rows = []
    from ..runtime.progress import progress_bar
    for fold in progress_bar("baseline folds", iterable=chosen, unit="fold", enabled=progress):
        X_train, train, X_test, test = folder.fold(fold)
        y_train = train[columns].to_numpy(np.int8)
        y_test = test[columns].to_numpy(np.int8)
        weight = train["weight"].to_numpy()
        k = _fold_components(components, X_train, y_train, train, weight, C, max_iter)
        scores = fit_fold(X_train, y_train, X_test, sample_weight=weight, C=C,
                          max_iter=max_iter, n_components=k)
        f1, auc = score_fold(y_test, scores)
        for j, code in enumerate(codes):
            rows.append({"fold": int(fold), "au": f"AU{code}", "f1": f1[j], "auc": auc[j],
                         "n_components": 0 if k is None else int(k),
                         "n_train_pos": int(y_train[:, j].sum()),
                         "n_test_pos": int(y_test[:, j].sum()), "n_test": len(y_test)})
    per_fold = pd.DataFrame(rows)
    summary = _summarise(per_fold, [f"AU{c}" for c in codes])
    summary.attrs["per_fold"] = per_fold
    if write:
        with staged_files(outputs, overwrite=overwrite, option="baseline") as staged:
            summary.to_csv(staged[0], index=False, float_format="%.4f")
            per_fold.to_csv(staged[1], index=False, float_format="%.4f")
            plot_f1(summary, staged[2],
                    title=f"{meta['protocol']}, features {meta['features']['source']}")
    return summary


def _summarise(per_fold: pd.DataFrame, names: list[str]) -> pd.DataFrame:
    grouped = per_fold.groupby("au", sort=False)
    table = pd.DataFrame({
        "au": names,
        "f1": grouped["f1"].mean().reindex(names).to_numpy(),  # pandas mean skips NaN
        "auc": grouped["auc"].mean().reindex(names).to_numpy(),
        "n_test_pos": grouped["n_test_pos"].sum().reindex(names).to_numpy(),
        "n_test": grouped["n_test"].sum().reindex(names).to_numpy(),
        "n_folds": grouped["f1"].count().reindex(names).to_numpy(),
    })
    table["prevalence"] = table["n_test_pos"] / table["n_test"].where(table["n_test"] > 0)
    table["f1_chance"] = chance_f1(table["prevalence"].to_numpy())
    mean = {"au": "mean", "f1": table["f1"].mean(), "auc": table["auc"].mean(),
            "f1_chance": table["f1_chance"].mean(), "prevalence": table["prevalence"].mean(),
            "n_test_pos": int(table["n_test_pos"].sum()), "n_test": int(table["n_test"].max()),
            "n_folds": int(table["n_folds"].max())}
    table = pd.concat([table, pd.DataFrame([mean])], ignore_index=True)
    return table[SUMMARY_COLUMNS]


def format_table(summary: pd.DataFrame) -> str:
    """The printed table: AU, F1, AUC, chance F1, positives."""
    lines = [f"{'AU':>6}  {'F1':>6}  {'AUC':>6}  {'chance':>6}  {'pos':>6}  {'folds':>5}"]
    for row in summary.itertuples(index=False):
        if row.au == "mean":
            lines.append("-" * len(lines[0]))
        lines.append(f"{row.au:>6}  {_fmt(row.f1)}  {_fmt(row.auc)}  {_fmt(row.f1_chance)}  "
                     f"{int(row.n_test_pos):>6}  {int(row.n_folds):>5}")
    return "\n".join(lines)


def _fmt(value: float) -> str:
    return "   nan" if pd.isna(value) else f"{value:6.3f}"


def plot_f1(summary: pd.DataFrame, path, title: str = "") -> None:
    """Bar chart of per-AU F1 with each AU's chance F1 marked."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = summary[summary["au"] != "mean"]
    figure, axes = plt.subplots(figsize=(max(4.0, 0.45 * len(rows) + 1.5), 3.2), dpi=100)
    x = np.arange(len(rows))
    axes.bar(x, rows["f1"].fillna(0.0), color="#4c72b0", label="F1 (threshold 0.5)")
    axes.scatter(x, rows["f1_chance"], color="#dd8452", marker="_", s=200, zorder=3,
                 label="chance (all positive)")
    axes.set_xticks(x, rows["au"], rotation=90 if len(rows) > 12 else 0)
    axes.set_ylim(0, 1.18)  # headroom for the legend above F1 = 1
    axes.set_yticks(np.linspace(0, 1, 6))
    axes.set_ylabel("F1")
    mean = summary.loc[summary["au"] == "mean", "f1"].iloc[0]
    axes.set_title(f"{title}\nmean F1 {mean:.3f}" if title else f"mean F1 {mean:.3f}",
                   fontsize=8)
    axes.legend(fontsize=7, loc="upper center", ncol=2, frameon=False)
    figure.tight_layout()
    figure.savefig(path, metadata={"Software": None})
    plt.close(figure)
