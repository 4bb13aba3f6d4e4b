"""d3dfacs.evaluation: the measures on planted data, and the report on a small
synthetic corpus run through the whole pipeline."""
from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
from PIL import Image

from d3dfacs.cli import main
from d3dfacs.errors import ParameterError
from d3dfacs.evaluation import (ErrorHistogram, canonical_image, dense_error_map, evaluate,
                                holdout_folds, landmark_errors_px, model_quality, paper_table2)
from d3dfacs.evaluation.dense import DENSE_FRAME_COLUMNS, merge_histograms
from d3dfacs.evaluation.model_quality import QUALITY_COLUMNS
from d3dfacs.evaluation.report import HEADLINE_COLUMNS
from d3dfacs.evaluation.sources import frame_canonical_mesh
from d3dfacs.evaluation.tracking import TRACKING_COLUMNS
from d3dfacs.registration.warp import identity_warp
from d3dfacs.store import Store

COMBOS = ["1+2+4+5+20+25", "4+7+17+23", "12+10"]  # three of Table 2's eight
SHAPE = (256, 320)


# -- the measures on planted data -------------------------------------------------------

def _cylinder_mesh(shape, shift_px=(0.0, 0.0), n=(40, 48)):
    """A grid mesh in UV whose canonical points lie on a cylinder; the UVs
    moved by ``shift_px`` (x right, y down) so that the same skin point
    appears shifted by it in the image."""
    rows, cols = shape
    s, t = np.meshgrid(np.linspace(0.1, 0.9, n[1]), np.linspace(0.1, 0.9, n[0]))
    theta = (s - 0.5) * np.pi * 0.8
    canonical = np.stack([80 * np.sin(theta), (t - 0.5) * 200, 80 * np.cos(theta)], -1)
    uv = np.stack([s + shift_px[0] / cols, t - shift_px[1] / rows], -1)
    index = np.arange(n[0] * n[1]).reshape(n)
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3),
                            np.stack([b, d, c], -1).reshape(-1, 3)]).astype(np.int32)
    return canonical.reshape(-1, 3), uv.reshape(-1, 2), faces, faces


def _analytic_canonical(x_px, y_px, shape):
    rows, cols = shape
    s = (x_px + 0.5) / cols
    t = 1 - (y_px + 0.5) / rows
    theta = (s - 0.5) * np.pi * 0.8
    return np.stack([80 * np.sin(theta), (t - 0.5) * 200, 80 * np.cos(theta)], -1)


def test_the_true_warp_scores_zero_and_a_wrong_one_its_displacement_in_mm():
    shift = (3.25, -1.5)
    neutral_mm, neutral_mask = canonical_image(*_cylinder_mesh(SHAPE), SHAPE)
    moved_mm, moved_mask = canonical_image(*_cylinder_mesh(SHAPE, shift), SHAPE)
    identity = identity_warp(SHAPE)
    truth = identity + np.array(shift, np.float32)

    exact = dense_error_map(neutral_mm, neutral_mask, moved_mm, moved_mask, truth)
    assert np.isfinite(exact).sum() > 0.5 * neutral_mask.sum()
    assert np.nanmax(exact) < 0.05  # bilinear sampling of a piecewise-linear surface

    wrong = dense_error_map(neutral_mm, neutral_mask, moved_mm, moved_mask, identity)
    y, x = np.nonzero(np.isfinite(wrong))
    expected = np.linalg.norm(_analytic_canonical(x - shift[0], y - shift[1], SHAPE)
                              - _analytic_canonical(x, y, SHAPE), axis=-1)
    assert np.nanmean(wrong) == pytest.approx(expected.mean(), rel=0.02)
    assert expected.mean() > 1.0  # the shift is a gross error at this scale


def test_undefined_where_the_neutral_or_the_frame_does_not_cover():
    neutral_mm, neutral_mask = canonical_image(*_cylinder_mesh(SHAPE), SHAPE)
    far = identity_warp(SHAPE) + np.array([400.0, 0.0], np.float32)  # off the map
    error = dense_error_map(neutral_mm, neutral_mask, neutral_mm, neutral_mask, far)
    assert not np.isfinite(error).any()
    same = dense_error_map(neutral_mm, neutral_mask, neutral_mm, neutral_mask,
                           identity_warp(SHAPE))
    assert np.array_equal(np.isfinite(same), neutral_mask)
    with pytest.raises(ParameterError, match="do not match"):
        dense_error_map(neutral_mm[:10], neutral_mask[:10], neutral_mm, neutral_mask,
                        identity_warp(SHAPE))


def test_error_histogram_pools_like_numpy():
    rng = np.random.default_rng(1)
    parts = [rng.gamma(2.0, 0.8, size=5000), rng.gamma(1.0, 2.0, size=3000)]
    maps = [np.where(rng.random(p.shape) < 0.1, np.nan, p) for p in parts]
    pooled = merge_histograms(ErrorHistogram().add(m) for m in maps)
    values = np.concatenate([m[np.isfinite(m)] for m in maps])
    summary = pooled.summary()
    assert summary["n_pixels"] == values.size
    assert summary["mean_mm"] == pytest.approx(values.mean(), rel=1e-12)
    assert summary["max_mm"] == pytest.approx(values.max())
    assert summary["share_over_1mm"] == pytest.approx(np.mean(values > 1.0))
    for q, key in ((50, "median_mm"), (95, "p95_mm")):
        # Within one bin of the empirical (inverted-CDF) percentile.
        exact = np.percentile(values, q, method="inverted_cdf")
        assert abs(summary[key] - exact) <= pooled.bin_mm


def test_landmark_error_is_the_mean_euclidean_distance():
    rng = np.random.default_rng(0)
    truth = rng.uniform(0, 300, size=(5, 47, 2))
    tracked = truth + np.array([3.0, 4.0])
    np.testing.assert_allclose(landmark_errors_px(tracked, truth), 5.0)
    tracked[2, :10] = truth[2, :10]  # 10 of 47 exact in frame 2
    assert landmark_errors_px(tracked, truth)[2] == pytest.approx(5.0 * 37 / 47)
    with pytest.raises(ParameterError, match="landmarks, 2"):
        landmark_errors_px(tracked[:, :, :1], truth[:, :, :1])


def test_holdout_folds_are_subject_exclusive_when_possible():
    ids = ["A/1", "A/2", "B/1", "C/1", "C/2"]
    kind, folds = holdout_folds(ids, [i[0] for i in ids])
    assert kind == "subject" and folds == [["A/1", "A/2"], ["B/1"], ["C/1", "C/2"]]
    kind, folds = holdout_folds(["A/1", "A/2", "A/3"], ["A"] * 3, max_folds=2)
    assert kind == "sequence" and folds == [["A/1"], ["A/3"]]
    with pytest.raises(ParameterError):
        holdout_folds(["A/1"], ["A"])


def test_model_quality_on_a_planted_two_mode_shape_space():
    rng = np.random.default_rng(3)
    n_vertices, sigma = 200, 0.05
    mean = rng.normal(0, 30, size=(n_vertices, 3))
    modes = np.linalg.qr(rng.normal(size=(3 * n_vertices, 2)))[0].T.reshape(2, n_vertices, 3)
    meshes, subjects = {}, {}
    for i, sid in enumerate(["A/1", "A/2", "B/1", "B/2"]):
        b = rng.normal(0, [40.0, 20.0], size=(30, 2))
        meshes[sid] = (mean + np.einsum("fk,kvc->fvc", b, modes)
                       + rng.normal(0, sigma, size=(30, n_vertices, 3)))
        subjects[sid] = sid[0]
    curves, info = model_quality(meshes, subjects, max_components=10, n_samples=40)
    assert info["fold_kind"] == "subject" and len(info["folds"]) == 2
    assert list(curves.columns) == [c for c in QUALITY_COLUMNS if c != "train_reconstruction_mm"]
    by_k = curves.set_index("n_components")
    # Two modes explain nearly everything; beyond them only noise remains:
    # the held-out residual is then the noise's mean vertex length,
    # sigma * 2 * sqrt(2 / pi) for 3D Gaussian noise.
    assert by_k.loc[2, "compactness"] > 0.99
    assert by_k.loc[1, "generalisation_mm"] > 5 * by_k.loc[2, "generalisation_mm"]
    assert by_k.loc[2, "generalisation_mm"] == pytest.approx(sigma * 2 * np.sqrt(2 / np.pi),
                                                             rel=0.1)
    assert np.all(np.diff(curves["compactness"]) >= 0)
    assert (curves["specificity_mm"] > 0).all() and curves["specificity_mm"].notna().all()


# -- the report on a pipeline-run corpus -------------------------------------------------

EVALUATION_CORPUS = dict(preset="small", seed=0, subjects=1, sequences=COMBOS, n_frames=12,
                         resolution=SHAPE, n_vertices=4000)
EVALUATION_STEPS = ("rasterise", "lk", "lk_tps", "aam_tps", "aam_flow")


@pytest.fixture(scope="module")
def corpus(store_family, tmp_path_factory):
    """A folder with ``store``: EVALUATION_CORPUS run through EVALUATION_STEPS
    (a private copy: ``evaluated`` runs the model chain in it)."""
    root = tmp_path_factory.mktemp("evaluation")
    store_family.copy(store_family.store(EVALUATION_CORPUS, EVALUATION_STEPS,
                                         with_groundtruth=True, workers=2), root / "store")
    return root


@pytest.fixture(scope="module")
def evaluated(corpus):
    """One evaluation with --compute: the model chain runs first."""
    store = Store.open(corpus / "store", mode="r+")
    before = set(store.table("derived")["step"])
    result = evaluate(store, out=corpus / "report", model="default", compute=True,
                      figure4_sequences=1, n_samples=30)
    return result, before, store.refresh()


@pytest.mark.slow
def test_compute_runs_the_missing_model_chain(evaluated):
    result, before, store = evaluated
    assert not {"procrustes_aam_dense", "model_default"} & before
    after = set(store.table("derived")["step"])
    assert {"global_aam_dense", "meshes_aam_dense", "procrustes_aam_dense",
            "model_default"} <= after
    assert result.missing.empty
    assert "model_quality" in result.tables


@pytest.mark.slow
def test_aam_tps_tracks_landmarks_better_than_lk_on_every_sequence(evaluated):
    means = evaluated[0].tables["tracking_per_sequence"]
    wide = means.pivot(index="sequence_id", columns="method", values="mean_error_px_1024")
    assert len(wide) == len(COMBOS)
    assert (wide["aam_tps"] < wide["lk"]).all(), wide


@pytest.mark.slow
def test_lk_drifts(evaluated):
    # chained flow accumulates error: the last frames are worse than the first ones
    frames = evaluated[0].tables["tracking_per_frame"]
    lk = frames[frames["method"] == "lk"]
    for sid, rows in lk.groupby("sequence_id"):
        rows = rows.sort_values("frame_index")["error_px_1024"]
        assert rows.iloc[-3:].mean() > rows.iloc[:3].mean(), (sid, rows.tolist())


@pytest.mark.slow
def test_errors_are_scaled_to_1024_rows(evaluated, corpus):
    frames = evaluated[0].tables["tracking_per_frame"]
    np.testing.assert_allclose(frames["error_px_1024"], frames["error_px"] * 1024 / SHAPE[0])
    store = Store.open(corpus / "store")
    derived = store.table("derived")
    row = derived[derived["step"] == "lk"].iloc[0]
    stored = store.open_array(f"{row.array_path}/landmark_error_px")[...]
    ours = frames[(frames["method"] == "lk") & (frames["sequence_id"] == row.sequence_id)]
    np.testing.assert_allclose(ours.sort_values("frame_index")["error_px"], stored, rtol=1e-5)


@pytest.mark.slow
def test_aam_flow_dense_error_below_aam_tps(evaluated):
    head = evaluated[0].headline.set_index("method")
    assert head.loc["aam_flow", "dense_mean_mm"] < head.loc["aam_tps", "dense_mean_mm"], head


@pytest.mark.slow
def test_neutral_frame_dense_error_is_zero_for_every_method(evaluated):
    frames = evaluated[0].tables["dense_per_frame"]
    neutral = frames[frames["is_neutral"]]
    assert sorted(neutral["method"]) == sorted(["lk", "lk_tps", "aam_tps", "aam_flow",
                                                "aam_dense", "identity",
                                                "similarity_oracle"] * 3)
    assert (neutral["mean_mm"] < 0.05).all()
    assert (neutral["coverage"] > 0.99).all()
    moving = frames[~frames["is_neutral"]]
    assert (moving.groupby("method")["mean_mm"].mean() > 0.1).all()  # the measure does see


@pytest.mark.slow
def test_a_frame_registered_to_itself_scores_zero(corpus):
    store = Store.open(corpus / "store")
    sequence = store.table("sequences").iloc[0]
    raw = store.zarr_root[sequence["array_prefix"]]
    image, mask = canonical_image(*frame_canonical_mesh(raw, 7), SHAPE)
    error = dense_error_map(image, mask, image, mask, identity_warp(SHAPE))
    assert np.isfinite(error).sum() > 0.8 * mask.sum()
    assert np.nanmax(error) == 0.0


@pytest.mark.slow
def test_table2_lists_the_store_combos_beside_the_paper(evaluated):
    table = evaluated[0].tables["table2"]
    paper = paper_table2().set_index("sequence")
    assert sorted(table["combo"]) == sorted(COMBOS)
    for row in table.itertuples():
        assert row.paper_lk_px == paper.loc[row.combo, "lk_px"]
        assert row.paper_aam_tps_px == paper.loc[row.combo, "aam_tps_px"]
        assert row.lk_over_aam_tps == pytest.approx(row.lk_px_1024 / row.aam_tps_px_1024)


@pytest.mark.slow
def test_report_files_exist_and_parse(evaluated):
    result = evaluated[0]
    text = result.report_path.read_text()
    assert text.startswith("# d3dfacs evaluation report")
    head_at = text.index("## Headline")
    assert text.index("| method | name | sequences | landmark error (px @1024)") > head_at
    assert text.index("## Headline") < text.index("## Table 2")
    for method in ("lk", "lk_tps", "aam_tps", "aam_flow", "aam_dense", "identity",
                   "similarity_oracle"):
        assert f"| {method} |" in text
    columns = {"headline": HEADLINE_COLUMNS, "tracking_per_frame": TRACKING_COLUMNS,
               "dense_per_frame": DENSE_FRAME_COLUMNS, "model_quality": QUALITY_COLUMNS,
               "table2": ["combo", "sequence_id", "aam_tps_px_1024", "lk_px_1024",
                          "lk_tps_px_1024", "aam_flow_px_1024", "aam_dense_px_1024",
                          "identity_px_1024",
                          "similarity_oracle_px_1024", "paper_aam_tps_px",
                          "paper_lk_px", "lk_over_aam_tps", "paper_lk_over_aam_tps"],
               "tracking_per_sequence": ["sequence_id", "subject", "folder", "method",
                                         "n_frames", "mean_error_px", "mean_error_px_1024",
                                         "last_error_px_1024", "max_error_px_1024",
                                         "n_annotated", "annotated_error_px_1024"],
               "difficulty": ["sequence_id", "folder", "rigid_px_1024", "nonrigid_px_1024",
                              "outside_span_share"],
               "dense_per_sequence": ["sequence_id", "method", "n_frames", "n_pixels",
                                      "mean_mm", "median_mm", "p95_mm", "max_mm",
                                      "share_over_1mm", "folds_total", "folds_per_frame"],
               "missing": ["sequence_id", "step"]}
    # Steps 3-5 vs ground truth (one subject: no leave-one-subject-out Step 6)
    steps = {f"groundtruth_aam_dense_step{k}" for k in (3, 4, 5)}
    assert set(result.tables) == set(columns) | steps
    for name, expected in columns.items():
        csv = pd.read_csv(result.out / f"{name}.csv")
        parquet = pd.read_parquet(result.out / f"{name}.parquet")
        assert list(csv.columns) == expected, name
        assert list(parquet.columns) == expected, name
        assert len(csv) == len(parquet) == len(result.tables[name]), name
    assert len(pd.read_parquet(result.out / "dense_per_frame.parquet")) == 7 * 3 * 12
    pngs = sorted(result.out.glob("*.png"))
    assert {p.name for p in pngs} == {Path(p).name for p in result.figures.values()}
    assert {"figure3", "dense_error_per_frame", "model_quality",
            "groundtruth_steps"} <= set(result.figures)
    assert sum(name.startswith("figure4_") for name in result.figures) == 1
    for png in pngs:
        assert f"]({png.name})" in text
        with Image.open(png) as image:
            image.verify()
        with Image.open(png) as image:
            width, height = image.size
        assert 300 <= width <= 4000 and 200 <= height <= 4000, (png.name, image.size)


@pytest.mark.slow
def test_cli_prints_the_report_path_the_headline_and_what_is_missing(corpus, tmp_path, capsys):
    code = main(["evaluate", str(corpus / "store"), "--out", str(tmp_path / "r"),
                 "--methods", "lk,aam_tps", "--where", "12+10", "--model", "absent",
                 "--frame-step", "6", "--figure4", "0", "--quiet"])
    out = capsys.readouterr().out
    assert code == 0
    assert f"report: {tmp_path / 'r' / 'report.md'}  (" in out
    assert "landmark error (px @1024)" in out and "AAM-TPS" in out and "LK+TPS" not in out
    assert "missing (not evaluated; use --compute): model_absent x1" in out
    frames = pd.read_csv(tmp_path / "r" / "dense_per_frame.csv")
    assert set(frames["frame_index"]) == {0, 6}  # every 6th frame (the neutral is 0)
    assert "Model `absent` is not built" in (tmp_path / "r" / "report.md").read_text()


@pytest.mark.slow
def test_bad_arguments_raise_parameter_errors(corpus, tmp_path):
    with pytest.raises(ParameterError, match="unknown"):
        evaluate(corpus / "store", methods="lk,sift", out=tmp_path)
    with pytest.raises(ParameterError, match="holds no sequences"):
        evaluate(corpus / "store", where="43", out=tmp_path)
    with pytest.raises(ParameterError, match="frame_step"):
        evaluate(corpus / "store", frame_step=0, out=tmp_path)



# -- reference rows, annotated frames, statistics over seeds ---------------------------

def test_similarity_fit_agrees_with_scikit_image():
    from skimage.transform import SimilarityTransform
    from d3dfacs.evaluation.tracking import apply_similarity, fit_similarity
    rng = np.random.default_rng(4)
    source = rng.uniform(0, 300, size=(47, 2))
    target = source @ np.array([[0.9, -0.3], [0.3, 0.9]]).T + [12.0, -7.0]
    target += rng.normal(0, 2.0, target.shape)
    ours = apply_similarity(fit_similarity(source, target), source)
    theirs = SimilarityTransform.from_estimate(source, target)
    assert theirs
    np.testing.assert_allclose(ours, theirs(source), atol=1e-6)


@pytest.mark.slow
def test_reference_rows_score_what_the_ground_truth_says(evaluated, corpus):
    from skimage.transform import SimilarityTransform
    result = evaluated[0]
    head = result.headline.set_index("method")
    assert {"identity", "similarity_oracle"} <= set(head.index)
    assert "oracle" in head.loc["similarity_oracle", "label"]
    store = Store.open(corpus / "store")
    frames = result.tables["tracking_per_frame"]
    for sequence in store.table("sequences").to_dict("records"):
        truth = store.open_array(f"{sequence['array_prefix']}/groundtruth/landmarks_px")[...]
        rows = frames[frames["sequence_id"] == sequence["sequence_id"]].sort_values("frame_index")
        identity = rows[rows["method"] == "identity"]["error_px"].to_numpy()
        np.testing.assert_allclose(identity, np.linalg.norm(truth - truth[0], axis=-1).mean(1),
                                   rtol=1e-5, atol=1e-5)
        oracle = rows[rows["method"] == "similarity_oracle"]["error_px"].to_numpy()
        expected = []
        for t in truth:
            fit = SimilarityTransform.from_estimate(truth[0].astype(float), t.astype(float))
            expected.append(np.linalg.norm(fit(truth[0]) - t, axis=-1).mean())
        np.testing.assert_allclose(oracle, expected, rtol=1e-4, atol=1e-4)
    # the dense table has them too, and the oracle beats doing nothing
    dense = result.tables["dense_per_sequence"]
    assert {"identity", "similarity_oracle"} <= set(dense["method"])
    assert head.loc["similarity_oracle", "dense_mean_mm"] < head.loc["identity", "dense_mean_mm"]


@pytest.mark.slow
def test_table2_means_exclude_the_annotated_frames(evaluated, corpus):
    result = evaluated[0]
    store = Store.open(corpus / "store")
    frames = result.tables["tracking_per_frame"]
    table = result.tables["table2"].set_index("sequence_id")
    for sequence in store.table("sequences").to_dict("records"):
        numbers = store.open_array(f"{sequence['array_prefix']}/frames")[...]
        marked = store.open_array(f"{sequence['array_prefix']}/annotations/frames")[...]
        assert len(marked) == 3
        rows = frames[(frames["sequence_id"] == sequence["sequence_id"])
                      & (frames["method"] == "aam_tps")]
        free = rows[~rows["frame"].isin(marked)]
        assert len(free) == len(numbers) - 3
        assert table.loc[sequence["sequence_id"], "aam_tps_px_1024"] == pytest.approx(
            free["error_px_1024"].mean())


def test_mean_ci_and_paired_test_agree_with_scipy():
    from scipy import stats
    from d3dfacs.evaluation.seeds import mean_ci, paired_p
    x = [17.0, 19.5, 15.2, 18.1]
    mean, low, high = mean_ci(x)
    expected = stats.t.interval(0.95, len(x) - 1, loc=np.mean(x), scale=stats.sem(x))
    assert (low, high) == pytest.approx(expected) and mean == pytest.approx(np.mean(x))
    y = [20.0, 23.1, 16.0, 22.0]
    assert paired_p(x, y) == pytest.approx(stats.ttest_rel(x, y).pvalue)
    assert np.isnan(mean_ci([3.0])[1])


@pytest.fixture(scope="module")
def seed1_store(store_family):
    """EVALUATION_CORPUS under corpus seed 1, with the two methods the seeds test compares."""
    return store_family.store({**EVALUATION_CORPUS, "seed": 1}, ("rasterise", "lk", "aam_tps"),
                              with_groundtruth=True, workers=2)


@pytest.mark.slow
def test_cli_evaluate_over_seeds_reports_cis_and_orderings(corpus, seed1_store, tmp_path,
                                                           capsys):
    code = main(["evaluate", str(corpus / "store"), "--seed-store", str(seed1_store),
                 "--methods", "lk,aam_tps", "--out", str(tmp_path / "r"), "--frame-step", "6",
                 "--figure4", "0", "--model", "absent", "--quiet"])
    out = capsys.readouterr().out
    assert code == 0 and "95% CI" in out
    text = (tmp_path / "r" / "report.md").read_text()
    assert "over 2 corpus seeds" in text and "mean [95% CI]" in text
    assert "no registration" in text and "similarity oracle" in text
    seeds = pd.read_csv(tmp_path / "r" / "table2_seeds.csv")
    assert set(seeds["method"]) >= {"aam_tps", "lk", "identity", "similarity_oracle"}
    # Every method asked for, and the two reference rows, over both seeds
    # (methods not asked for are listed with no seeds).
    asked = seeds[seeds["method"].isin(["aam_tps", "lk", "identity", "similarity_oracle"])]
    assert (asked["n_seeds"] == 2).all() and (seeds.drop(asked.index)["n_seeds"] == 0).all()
    single = [pd.read_csv(tmp_path / "r" / f"seed_{k}" / "table2.csv").set_index("combo")
              for k in (0, 1)]
    # The same combos under both seeds, but other faces and motions: other errors.
    assert sorted(single[0].index) == sorted(single[1].index) == sorted(COMBOS)
    for method in ("lk", "aam_tps"):
        column = f"{method}_px_1024"
        assert (single[0][column] != single[1][column]).all(), method
        for row in seeds[seeds["method"] == method].itertuples():
            values = [s.loc[row.combo, column] for s in single]
            # The seed aggregate: the mean of the two, inside its 95% t interval.
            assert row.mean == pytest.approx(np.mean(values))
            assert row.ci_low < row.mean < row.ci_high
            half = scipy.stats.t.ppf(0.975, 1) * np.std(values, ddof=1) / np.sqrt(2)
            assert row.ci_high - row.mean == pytest.approx(half)
    assert (tmp_path / "r" / "orderings_table2.csv").exists()
