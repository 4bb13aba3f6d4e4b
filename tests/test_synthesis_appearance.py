"""AU-driven appearance: texture displacements learnt with the shape ones,
stored with the model, synthesised, exported and scored against the peaks."""
import dataclasses

import cv2
import numpy as np
import pytest
import zarr

from d3dfacs import open_store
from d3dfacs.cli import main
from d3dfacs.errors import ParameterError
from d3dfacs.evaluation.report import synthesis_section
from d3dfacs.evaluation.synthesis import MEAN_FACE, SYNTHESISED, synthesis_scores
from d3dfacs.model import MorphableModel, learn_au_displacements, load_model, save_model
from d3dfacs.model.api import open_model, synthesised_appearance
from d3dfacs.model.linear import LinearModel

COMBOS = ["12", "25", "12+25", "26", "25+26", "12+26", "12+25+26", "26"]
ROWS, COLS = 6, 8


def _orthonormal(rng, k, d):
    return np.linalg.qr(rng.normal(size=(d, k)))[0].T.copy()


@pytest.fixture(scope="module")
def planted():
    """A model over a 4-vertex quad with a (6, 8, 3) UV texture, and per-AU
    shape and texture displacements planted in parameter space."""
    rng = np.random.default_rng(3)
    n, k, k_i = 4, 3, 5
    shape = LinearModel(rng.normal(size=3 * n), _orthonormal(rng, k, 3 * n), np.ones(k) * 4)
    texture = LinearModel(np.full(ROWS * COLS * 3, 120.0), _orthonormal(rng, k_i, ROWS * COLS * 3),
                          np.ones(k_i) * 100)
    model = MorphableModel("planted", shape, texture, np.array([[0, 1, 2], [0, 2, 3]]),
                           np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float),
                           texture_shape=(ROWS, COLS, 3))
    codes = [12, 25, 26]
    moves = {c: rng.normal(size=k) for c in codes}
    texture_moves = {c: 20 * rng.normal(size=k_i) for c in codes}
    neutral, neutral_i = rng.normal(size=(len(COMBOS), k)), rng.normal(size=(len(COMBOS), k_i))
    peak = neutral + np.array([sum(moves[int(a)] for a in c.split("+")) for c in COMBOS])
    peak_i = neutral_i + np.array([sum(texture_moves[int(a)] for a in c.split("+"))
                                   for c in COMBOS])
    basis = learn_au_displacements(model, peak, neutral, COMBOS, ridge=1e-9,
                                   peak_texture=peak_i, neutral_texture=neutral_i)
    return {"model": model.with_au_basis(basis), "moves": moves, "texture_moves": texture_moves,
            "neutral_i": neutral_i.mean(axis=0)}


def test_the_planted_texture_displacements_are_recovered_and_synthesised(planted):
    model, moves = planted["model"], planted["texture_moves"]
    basis = model.au_basis
    for j, code in enumerate(basis.codes):
        np.testing.assert_allclose(basis.texture_displacements[j], moves[int(code)], atol=1e-6)
    # synthesise_texture = I_mean + P_I (neutral + D_12 + D_25), by eq. 3 by hand.
    b = planted["neutral_i"] + moves[12] + moves[25]
    expected = (model.texture.mean + b @ model.texture.components).reshape(ROWS, COLS, 3)
    np.testing.assert_allclose(model.synthesise_texture("12+25"), expected, atol=1e-4)
    half = model.synthesise_texture("12", intensity=0.5) - model.synthesise_texture("12", 0.0)
    full = model.synthesise_texture("12") - model.synthesise_texture("12", 0.0)
    np.testing.assert_allclose(half, full / 2, atol=1e-3)
    base = model.synthesise_texture("26", base="mean")
    np.testing.assert_allclose(base, (model.texture.mean + moves[26] @ model.texture.components)
                               .reshape(ROWS, COLS, 3), atol=1e-4)
    with pytest.raises(ParameterError, match="not in the model's AU basis"):
        model.synthesise_texture("4")


def test_truncation_keeps_the_texture_displacements_on_the_kept_axes(planted):
    short = planted["model"].truncate(2, 3)
    assert short.au_basis.texture_displacements.shape == (3, 3)
    np.testing.assert_allclose(short.au_basis.texture_displacements,
                               planted["model"].au_basis.texture_displacements[:, :3])
    assert short.synthesise_texture("12").shape == (ROWS, COLS, 3)


def test_texture_displacements_round_trip_and_schema_1_models_still_load(planted, tmp_path):
    model = planted["model"]
    group = zarr.open_group(tmp_path / "models", mode="w")
    save_model(model, group)
    loaded = load_model(group, "planted")
    np.testing.assert_array_equal(loaded.synthesise_texture("12+25"),
                                  model.synthesise_texture("12+25"))
    # A model written before schema 2: no texture displacements, version 1.
    del group["planted/au_basis/texture_displacements"], group["planted/au_basis/texture_neutral"]
    group["planted"].attrs["schema_version"] = 1
    old = load_model(group, "planted")
    assert not old.au_basis.has_texture
    np.testing.assert_array_equal(old.synthesise("12"), model.synthesise("12"))
    with pytest.raises(ParameterError, match="no AU texture displacements"):
        old.synthesise_texture("12")
    mesh, image, driven = synthesised_appearance(old, "12")
    assert not driven and image.shape == (ROWS, COLS, 3)   # falls back to the mean texture
    group["planted"].attrs["schema_version"] = 99
    with pytest.raises(Exception, match="schema_version 99"):
        load_model(group, "planted")


def test_a_basis_with_texture_must_match_the_texture_model(planted):
    model = planted["model"]
    with pytest.raises(ParameterError, match="texture displacements"):
        dataclasses.replace(model, texture=model.texture.truncate(2))


# --- on a store: the reference corpus through LK's chain to model_default ---------------

@pytest.fixture(scope="module")
def store(lk_model_store):
    return open_store(lk_model_store)


def test_synthesis_beats_the_mean_face_on_texture_for_every_planted_combination(store):
    """The generator plants AU 12's nasolabial wrinkle and 25+26's open mouth
    in the texture (d3dfacs.synth.texture.WRINKLES, the mouth's inside); a
    synthesis that drives appearance from the AUs must be nearer the true
    peaks' textures than the AU-blind mean face, and nearer their change
    from neutral than no change at all."""
    table, truths = synthesis_scores(store, "default")
    assert set(table["combination"]) == {"12", "25+26"}
    wide = table.set_index(["combination", "face"])
    for combination in ("12", "25+26"):
        synth, mean = wide.loc[(combination, SYNTHESISED)], wide.loc[(combination, MEAN_FACE)]
        assert synth["n_sequences"] == 2
        assert synth["texture_rms_grey"] < mean["texture_rms_grey"], combination
        assert synth["texture_change_rms_grey"] < mean["texture_change_rms_grey"], combination
        assert synth["mesh_change_error_mm"] <= mean["mesh_change_error_mm"], combination
    # The jaw drop is the largest planted shape change: synthesis explains part of it.
    assert wide.loc[("25+26", SYNTHESISED), "mesh_change_error_mm"] < \
        0.9 * wide.loc[("25+26", MEAN_FACE), "mesh_change_error_mm"]


def test_synthesise_command_writes_an_au_driven_texture_without_black_face_pixels(
        store, tmp_path, capsys):
    import trimesh
    model = open_model(store, "default")
    out = tmp_path / "smile.obj"
    assert main(["synthesise", store.url, "default", "12", "--out", str(out)]) == 0
    png = cv2.imread(str(tmp_path / "smile.png"))[:, :, ::-1]
    assert png.shape == tuple(model.texture_shape)
    assert not (png == 0).all(axis=2).any()  # no black pixel, on the face or off it
    mean = np.clip(np.rint(model.texture.mean.reshape(model.texture_shape)), 0, 255)
    region = (mean != 0).any(axis=2)
    synthesised = np.clip(np.rint(model.synthesise_texture("12")), 0, 255)
    np.testing.assert_array_equal(png[region], synthesised[region])
    assert np.abs(png[region].astype(float) - mean[region]).max() >= 5  # not the mean texture
    mesh = trimesh.load(out, process=False)
    np.testing.assert_allclose(mesh.vertices, model.synthesise("12"), atol=1e-3)


def test_report_section_writes_the_table_and_the_figure(store, tmp_path):
    text = synthesis_section(store, "default", store.table("sequences"), tmp_path)
    assert "| 12 | synthesised |" in text and "| 12 | mean face |" in text
    assert "synthesis.png" in text
    image = cv2.imread(str(tmp_path / "synthesis.png"))
    assert image is not None and image.shape[0] > 100
    assert (tmp_path / "synthesis.csv").exists()
    assert "No model evaluated" in synthesis_section(store, None, store.table("sequences"),
                                                     tmp_path)


def test_vertex_colours_bake_into_a_uv_image_without_black_pixels():
    from d3dfacs.model.export import vertex_colour_texture
    uv = np.array([[0.1, 0.1], [0.9, 0.1], [0.9, 0.9], [0.1, 0.9]])
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    colours = np.array([[200, 0, 0], [0, 200, 0], [0, 0, 200], [100, 100, 100]], float)
    image = vertex_colour_texture(uv, faces, colours, (64, 64))
    assert not (image == 0).all(axis=2).any()
    # A pixel at a vertex's UV shows that vertex's colour (t upward: row = (1 - t) rows).
    np.testing.assert_allclose(image[int(0.9 * 64) - 1, int(0.1 * 64) + 1], [200, 0, 0], atol=12)
    np.testing.assert_allclose(image[int(0.1 * 64) + 1, int(0.9 * 64) - 1], [0, 0, 200], atol=12)
    # Outside the UV square (the image's bottom-left corner, nearest vertex 0):
    # the nearest inside colour, not black.
    np.testing.assert_allclose(image[63, 0], [200, 0, 0], atol=6)


def test_the_texture_model_never_reads_the_colours_of_filled_vertices(store_family,
                                                                       lk_model_store, tmp_path):
    """Fault injection: scramble the colours Step 4 filled (``filled``) and
    rebuild; a texture PCA that treats them as missing data is unchanged."""
    from d3dfacs.names import DONE, meshes_step, procrustes_step
    from d3dfacs.store import Store
    from d3dfacs.testing import run_steps
    url = store_family.copy(lk_model_store, tmp_path / "store")
    params = {"method": "lk", "texture_source": "vertex", "name": "clean"}
    run_steps(url, [("build_model", params)])
    store = Store.open(url, mode="r+")
    derived = store.table("derived")
    done = derived["status"] == DONE
    meshes = dict(derived[done & (derived["step"] == meshes_step("lk"))]
                  [["sequence_id", "array_path"]].itertuples(index=False))
    aligned = derived[done & (derived["step"] == procrustes_step("lk"))
                      & derived["sequence_id"].isin(list(meshes))]
    scrambled = 0
    for sid, path in aligned[["sequence_id", "array_path"]].itertuples(index=False):
        colours = store.open_array(f"{path}/colours")
        filled = store.open_array(f"{meshes[sid]}/filled")[...]
        values = colours[...]
        values[filled] = 255 - values[filled]
        colours[...] = values
        scrambled += int(filled.sum())
    assert scrambled > 0
    run_steps(url, [("build_model", dict(params, name="scrambled"))])
    store = Store.open(url, mode="r")
    clean, dirty = open_model(store, "clean"), open_model(store, "scrambled")
    assert clean.texture.n_components == dirty.texture.n_components
    np.testing.assert_allclose(dirty.texture.mean, clean.texture.mean, atol=1e-3)
    np.testing.assert_allclose(np.abs(dirty.texture.components @ clean.texture.components.T),
                               np.eye(clean.texture.n_components), atol=1e-3)
    np.testing.assert_allclose(dirty.synthesise_texture("12"), clean.synthesise_texture("12"),
                               atol=1e-2)
