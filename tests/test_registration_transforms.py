"""Steps 2 and 3 as transforms: every method on the reduced small corpus."""
import shutil

import numpy as np
import pytest

from d3dfacs.cli import main
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.io.bmp import write_bmp
from d3dfacs.store import Store
from d3dfacs.transforms import run
from d3dfacs.transforms.views import open_output

METHODS = ("lk", "lk_tps", "aam_tps", "aam_flow", "aam_dense")


def _outputs(store, step, name):
    derived = store.table("derived")
    rows = derived[(derived["step"] == step) & (derived["status"] == "done")]
    return {r.sequence_id: open_output(store, r.array_path, name)[...]
            for r in rows.itertuples()}


def test_every_method_writes_the_same_outputs(pipeline_store):
    sequences = set(pipeline_store.table("sequences")["sequence_id"])
    for method in METHODS:
        warps = _outputs(pipeline_store, method, "warp")
        assert set(warps) == sequences, method
        for sequence_id, warp in warps.items():
            texture = pipeline_store.open_array(
                pipeline_store.table("sequences").set_index("sequence_id").loc[
                    sequence_id, "array_prefix"] + "/texture")
            assert warp.shape == texture.shape[:3] + (2,) and warp.dtype == np.float32
        for name in ("landmarks", "residual", "folds", "converged", "landmark_error_px"):
            assert set(_outputs(pipeline_store, method, name)) == sequences


def test_aam_tracks_landmarks_better_than_lk_and_lk_drifts(pipeline_store):
    aam = _outputs(pipeline_store, "aam_tps", "landmark_error_px")
    lk = _outputs(pipeline_store, "lk", "landmark_error_px")
    aam_mean = np.mean([e.mean() for e in aam.values()])
    lk_mean = np.mean([e.mean() for e in lk.values()])
    assert aam_mean < lk_mean, (aam_mean, lk_mean)
    # drift: LK's error grows with the frame index (the paper's Figure 3)
    early = np.mean([e[1:4].mean() for e in lk.values()])
    late = np.mean([e[-3:].mean() for e in lk.values()])
    assert late > early, (early, late)
    for errors in aam.values():
        assert np.isfinite(errors).all() and errors.mean() < 3.0   # px at 256x320


def test_global_registration_brings_every_frame_into_the_template(pipeline_store):
    derived = pipeline_store.table("derived")
    rows = derived[derived["step"] == "global_aam_dense"]
    assert len(rows) == len(pipeline_store.table("sequences"))
    template = rows.sort_values("sequence_id").iloc[0]
    warp = open_output(pipeline_store, rows.iloc[0]['array_path'], "warp")
    template_mask = open_output(pipeline_store, template['array_path'], "mask")[0]
    for row in rows.itertuples():
        mask = open_output(pipeline_store, row.array_path, "mask")[...]
        assert mask.shape[1:] == warp.shape[1:3]
        # every sequence covers most of the template's face in the common frame
        overlap = (mask.all(axis=0) & template_mask).sum() / template_mask.sum()
        assert overlap > 0.8, (row.sequence_id, overlap)


def test_methods_run_from_the_command_line(pipeline_store, tmp_path, capsys):
    copy = shutil.copytree(pipeline_store.url, tmp_path / "store")
    for method in METHODS:
        assert main(["run", str(copy), method, "--where", "26", "--serial", "--quiet",
                     "--force"]) == 0
        assert f"{method}: " in capsys.readouterr().out
    assert main(["run", str(copy), "register_global", "--param", "method=lk",
                 "--serial", "--quiet"]) == 0
    assert "global_lk: " in capsys.readouterr().out


@pytest.fixture
def tiny_broken(tiny_corpus, tmp_path):
    """The tiny corpus with one sequence's annotations removed and one
    garbage texture frame in another."""
    raw = shutil.copytree(tiny_corpus, tmp_path / "raw")
    shutil.rmtree(raw / "annotations" / "Joe" / "4")
    frames = sorted((raw / "Eva" / "20").glob("*.bmp"))
    noise = np.random.default_rng(0).integers(0, 256, (128, 160, 3), dtype=np.uint8)
    write_bmp(frames[3], noise)          # not an annotated frame (those are 0, 5, 9)
    url = tmp_path / "store"
    ingest(raw, url, with_groundtruth=True, workers=1, progress=False)
    store = Store.open(url, mode="r+")
    run(store, "rasterise", executor="serial", progress=False)
    return store


@pytest.mark.slow
def test_missing_annotations_skip_aam_and_divergence_is_flagged(tiny_broken):
    report = run(tiny_broken, "aam_tps", executor="serial", progress=False)
    assert list(report.failed) == ["Joe/4"]
    assert "annotat" in report.failed["Joe/4"]
    assert len(report.computed) == 5
    # the garbage frame is flagged, and the track recovers after it
    converged = _outputs(tiny_broken.refresh(), "aam_tps", "converged")["Eva/20"]
    reinitialised = _outputs(tiny_broken, "aam_tps", "reinitialised")["Eva/20"]
    errors = _outputs(tiny_broken, "aam_tps", "landmark_error_px")["Eva/20"]
    assert (not converged[3]) or reinitialised[3]
    assert errors[7:].mean() < 2.0
    # the flow methods need no annotations
    lk = run(tiny_broken, "lk", executor="serial", progress=False, where={"subject": "Joe"})
    assert not lk.failed and "Joe/4" in lk.computed
