"""Steps 3-6 against ground truth, the anatomical correspondence and the UV texture model."""
from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from d3dfacs.cli import main
from d3dfacs.evaluation.dense import canonical_image, dense_error_map
from d3dfacs.evaluation.groundtruth_steps import best_method, groundtruth_steps, step6_table
from d3dfacs.evaluation.sources import frame_canonical_mesh, step_outputs
from d3dfacs.model.texture import model_texture_image, uv_texture_samples
from d3dfacs.registration.track import register_to_template
from d3dfacs.synth.correspondence import REFERENCE, anatomical_params
from d3dfacs.synth.face import LANDMARK_NAMES, landmark_params, make_subject
from d3dfacs.model.api import open_model, synthesised_appearance
from d3dfacs.transforms.views import open_output


def test_anatomical_coordinates_align_features_across_subjects():
    corners = [LANDMARK_NAMES.index(n) for n in (
        "right_eye_outer_corner", "right_eye_inner_corner", "left_eye_inner_corner",
        "left_eye_outer_corner", "mouth_corner_right", "mouth_corner_left")]
    ref = anatomical_params(REFERENCE, landmark_params(REFERENCE))
    np.testing.assert_allclose(ref, landmark_params(REFERENCE), atol=1e-9)   # identity
    for name in ("Gwenda", "Joe", "Eva"):
        shape = make_subject(name, seed=3)
        mapped = anatomical_params(shape, landmark_params(shape))
        np.testing.assert_allclose(mapped[corners], ref[corners], atol=1e-9)
        # one-to-one: increasing in a at every height
        a = np.linspace(-129, 129, 400)
        for h in (-90.0, -48.0, 0.0, 36.0, 80.0):
            alpha = anatomical_params(shape, np.stack([a, np.full_like(a, h)], 1))[:, 0]
            assert np.all(np.diff(alpha) > 0)


def _subject_pairs(store, method):
    seqs = store.table("sequences")
    outputs = step_outputs(store, method)
    for subject, rows in seqs.groupby("subject"):
        rows = rows.sort_values("folder")
        if len(rows) >= 2:
            return rows.iloc[0], rows.iloc[1], outputs
    raise AssertionError("no subject with two sequences")


def test_default_step3_meets_half_a_mm_within_subject_and_beats_the_tps(pipeline_store):
    """Scored against the canonical surface: the stored default template warp
    (refine=rigid3d: the rigid 3D motion between the two sessions' surfaces)
    vs the 47-landmark TPS alone, on the same sequence pair. 0.5 mm is issue
    22's within-subject target; the TPS is what the paper's Step 3 does."""
    store = pipeline_store
    template, other, outputs = _subject_pairs(store, "aam_dense")
    glob = step_outputs(store, "global_aam_dense")
    raw_t, raw_o = (store.zarr_root[r["array_prefix"]] for r in (template, other))
    shape = raw_t["texture"].shape[1:3]
    nt = int(store.open_array(f"{outputs[template.sequence_id]}/neutral_index")[0])
    no = int(store.open_array(f"{outputs[other.sequence_id]}/neutral_index")[0])
    ref_mm, ref_mask = canonical_image(*frame_canonical_mesh(raw_t, nt), shape)
    frame_mm, frame_mask = canonical_image(*frame_canonical_mesh(raw_o, no), shape)
    refined = open_output(store, glob[other.sequence_id], "template_warp")[...]
    lm = {s: store.open_array(f"{outputs[s]}/landmarks")[i]
          for s, i in ((template.sequence_id, nt), (other.sequence_id, no))}
    tps = register_to_template(lm[other.sequence_id], lm[template.sequence_id], shape)
    err = {name: np.nanmean(dense_error_map(ref_mm, ref_mask, frame_mm, frame_mask, w))
           for name, w in (("default", refined), ("tps", tps))}
    assert err["default"] <= 0.5 and err["default"] < 0.8 * err["tps"], err


def test_groundtruth_steps_scores_every_step(pipeline_store):
    seqs = pipeline_store.table("sequences")
    result = groundtruth_steps(pipeline_store, seqs, "aam_dense", frame_step=6)
    s3 = result.tables["step3"]
    assert set(s3["relation"]) == {"within", "cross"} and {"inside", "outside"} <= set(s3["region"])
    within = s3[(s3["relation"] == "within") & s3["is_neutral"]]
    assert np.average(within["mean_mm"], weights=within["n_pixels"]) <= 1.0
    s4 = result.tables["step4"]
    assert s4[s4["relation"] == "within"]["mean_mm"].mean() < 2.0
    s5 = result.tables["step5"]
    assert s5["rotation_deg"].notna().all() and s5["rotation_deg"].mean() < 1.0
    s6 = result.tables["step6"]
    assert list(s6.columns) == ["k", "generalisation_mm", "specificity_mm"]
    assert (s6[["generalisation_mm", "specificity_mm"]] > 0).all().all()
    summary = result.summary()
    assert set(summary["step"]) == {3, 4, 5, 6}


def test_step6_is_exact_on_a_planted_linear_family():
    """Meshes spanned by 2 planted modes: registered == truth gives 0 error
    from k=2; registered offset by 1 mm from the truth gives 1 mm."""
    rng = np.random.default_rng(0)
    mean, modes = rng.normal(size=(50, 3)), rng.normal(size=(2, 50, 3))
    truth, subjects = {}, {}
    for i in range(6):
        b = rng.normal(size=(8, 2)) * (3.0, 1.0)
        truth[f"s{i}"] = mean + np.einsum("fk,kvd->fvd", b, modes)
        subjects[f"s{i}"] = f"subject{i % 3}"
    exact = step6_table(truth, truth, subjects, [1, 2, 4], n_samples=20)
    assert exact.loc[exact["k"] == 1, "generalisation_mm"].item() > 0.1
    assert exact.loc[exact["k"] >= 2, "generalisation_mm"].max() < 1e-8
    shifted = {s: m + np.array([1.0, 0.0, 0.0]) for s, m in truth.items()}
    off = step6_table(shifted, truth, subjects, [2], n_samples=20)
    assert off["generalisation_mm"].item() == pytest.approx(1.0, abs=1e-6)


def test_best_method_names_the_winner_and_the_compromise():
    head = pd.DataFrame({"method": ["a", "b", "c", "identity"], "n_sequences": [3] * 4,
                         "landmark_error_px_1024": [1.0, 2.0, 3.0, 0.1],
                         "dense_mean_mm": [0.5, 1.0, 0.2, 0.0]})
    best, why = best_method(head.iloc[:2], ["a", "b"])
    assert best == "a" and "lowest on both" in why
    best, why = best_method(head, ["a", "b", "c"])        # reference rows are not methods
    assert best == "a" and "compromise" in why and "next c 0.2" in why


def test_uv_texture_samples_fill_holes_and_zero_outside():
    texture = np.zeros((2, 64, 80, 3), np.uint8)
    texture[..., 0], texture[..., 1], texture[..., 2] = 200, 120, 40
    masks = np.ones((2, 64, 80), bool)
    masks[:, 20:30, 20:30] = False                      # a hole
    texture[~masks] = 0                                  # holes store 0
    region = np.zeros((32, 40), bool)
    region[4:28, 4:36] = True
    out = uv_texture_samples(texture, masks, region, rows=32)
    assert out.shape == (2, 32, 40, 3)
    np.testing.assert_allclose(out[:, region], np.broadcast_to([200, 120, 40], out[:, region].shape),
                               atol=1e-3)
    assert (out[:, ~region] == 0).all()


def test_synthesise_writes_the_texture_model_and_trimesh_loads_it(pipeline_store, tmp_path,
                                                                  capsys):
    import trimesh
    model = open_model(pipeline_store, "default")
    image = model_texture_image(model)
    assert image is not None and image.shape == tuple(model.texture_shape)
    out = tmp_path / "face.obj"
    assert main(["synthesise", pipeline_store.url, "default", "12+10", "--out", str(out)]) == 0
    assert {p.suffix for p in tmp_path.iterdir()} == {".obj", ".mtl", ".png"}
    mesh = trimesh.load(out, process=False)
    loaded = np.asarray(mesh.visual.material.image.convert("RGB"))
    # The PNG is the AU-driven texture (face pixels outside the model's
    # region take the nearest face colour), not the mean texture.
    np.testing.assert_array_equal(loaded, synthesised_appearance(model, "12+10")[1])


@pytest.mark.parametrize("argv", [["run", "{url}", "no_such_step"],
                                  ["run", "{url}", "register_global", "--param", "method=nope"],
                                  ["evaluate", "{url}", "--methods", "lk,nope", "--out", "{tmp}"]])
def test_unknown_method_or_step_is_one_line_listing_the_known(pipeline_store, tmp_path, capsys,
                                                              argv):
    argv = [a.format(url=pipeline_store.url, tmp=tmp_path / "r") for a in argv]
    assert main(argv) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "aam_dense" in err[0], err
