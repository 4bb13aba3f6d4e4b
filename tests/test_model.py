"""The morphable model on generated sequences with a planted AU basis."""
import dataclasses

import cv2
import numpy as np
import pandas as pd
import pytest
import trimesh
import zarr

from d3dfacs.errors import FacsParseError, ParameterError, StoreError
from d3dfacs.model import (build_model, export_textured_obj, learn_au_displacements,
                           list_models, load_model, parameterise_sequence,
                           resynthesis_report, resynthesise, save_model)
from d3dfacs.model.figures import plot_variance_explained, render_mesh, render_modes

COMBOS = ["26", "2", "12", "25", "12+25", "2+26", "25+26", "2+12+25", "12+26", "2+25"]
FRAMES = 8


def face_mesh(rows=40, cols=50):
    """A face-like surface (mm) on a partial cylinder: vertices, faces, uv."""
    s, t = np.meshgrid(np.linspace(0.02, 0.98, cols), np.linspace(0.02, 0.98, rows))
    uv = np.stack([s.ravel(), t.ravel()], axis=1)
    theta = (uv[:, 0] - 0.5) * np.pi * 0.9
    y = (uv[:, 1] - 0.5) * 200.0
    radius = 80.0 - 0.001 * y ** 2
    x, z = radius * np.sin(theta), radius * np.cos(theta)
    z = z + 22 * np.exp(-(x ** 2 / (2 * 9 ** 2) + (y + 5) ** 2 / (2 * 18 ** 2)))
    idx = np.arange(rows * cols).reshape(rows, cols)
    a, b, c, d = idx[:-1, :-1], idx[:-1, 1:], idx[1:, :-1], idx[1:, 1:]
    faces = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3),
                            np.stack([a, d, c], -1).reshape(-1, 3)]).astype(np.int32)
    return np.stack([x, y, z], axis=1), faces, uv


def blob(v, cx, cy, sx, sy):
    return np.exp(-((v[:, 0] - cx) ** 2 / (2 * sx ** 2) + (v[:, 1] - cy) ** 2 / (2 * sy ** 2)))


def planted_au_fields(v):
    """Displacement (mm) at the peak of each AU, in distinct face regions."""
    return {
        2: np.outer(blob(v, 0, 45, 50, 10), [0, 6, 0]),  # brow raise
        12: (np.outer(blob(v, 30, -40, 10, 10), [5, 4, -2])
             + np.outer(blob(v, -30, -40, 10, 10), [-5, 4, -2])),  # lip corners
        25: np.outer(blob(v, 0, -45, 20, 5), [0, -3, 1]),  # lips part
        26: np.outer(blob(v, 0, -75, 40, 20), [0, -10, -2]),  # jaw drop
    }


@pytest.fixture(scope="module")
def corpus():
    """Sequences from neutral to peak, for 3 subjects, with colours."""
    rng = np.random.default_rng(0)
    base, faces, uv = face_mesh()
    fields = planted_au_fields(base)
    identity = [np.outer(blob(base, 0, -5, 12, 20), [0, 0, 4]),  # nose size
                base * [0.05, 0, 0]]  # face width
    meshes, colours, rows, peaks, neutrals, sets = [], [], [], [], [], []
    for i in range(30):
        combo = COMBOS[i % len(COMBOS)]
        subject = base + np.einsum("i,inj->nj", rng.normal(size=2), np.stack(identity))
        peak = sum(fields[int(code)] for code in combo.split("+"))
        ramp = np.linspace(0, 1, FRAMES)
        seq = subject + ramp[:, None, None] * peak
        seq = seq + rng.normal(scale=0.01, size=seq.shape)
        meshes.append(seq)
        # Each AU darkens the skin where it moves: rank 4 in texture space.
        shade = sum(np.linalg.norm(fields[int(c)], axis=1) for c in combo.split("+")) / 50
        colours.append(np.repeat(0.6 - ramp[:, None, None] * shade[None, :, None], 3, axis=2))
        rows += [(f"S{i % 3:03d}_{i:03d}", 10 + f) for f in range(FRAMES)]
        neutrals.append(len(rows) - FRAMES)
        peaks.append(len(rows) - 1)
        sets.append(combo)
    return {"meshes": np.concatenate(meshes).astype(np.float32),
            "colours": np.concatenate(colours).astype(np.float32), "faces": faces, "uv": uv,
            "trained_on": pd.DataFrame(rows, columns=["sequence_id", "frame"]),
            "fields": fields, "peaks": peaks, "neutrals": neutrals, "au_sets": sets,
            "base": base}


@pytest.fixture(scope="module")
def model(corpus):
    return build_model(corpus["meshes"], corpus["colours"], corpus["faces"], corpus["uv"],
                       corpus["trained_on"], n_components=6, n_texture_components=4,
                       name="planted")


@pytest.fixture(scope="module")
def au_model(model, corpus):
    params = model.project(corpus["meshes"])
    basis = learn_au_displacements(model, params[corpus["peaks"]], params[corpus["neutrals"]],
                                   corpus["au_sets"])
    return model.with_au_basis(basis)


def test_linear_model_project_reconstruct_round_trip():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(20, 12)) @ rng.normal(size=(12, 60)) + 5.0
    full = build_model(x.reshape(20, 20, 3).astype(np.float32), None,
                       np.array([[0, 1, 2]]), np.zeros((20, 2)), variance_kept=None).shape
    assert full.n_components == 12  # the planted rank, not n - 1
    b = full.project(x)
    np.testing.assert_allclose(full.reconstruct(b), x, atol=1e-3)
    np.testing.assert_allclose(full.project(x[3]), b[3], atol=1e-4)  # float32 products
    assert full.variance_explained.sum() == pytest.approx(1.0, abs=1e-5)
    short = full.truncate(4)
    assert short.n_components == 4 and short.total_variance == full.total_variance
    np.testing.assert_allclose(short.project(x), b[:, :4], atol=1e-4)
    with pytest.raises(ParameterError):
        full.truncate(13)
    with pytest.raises(ParameterError, match="length 60"):
        full.project(np.zeros(59))


def test_model_captures_planted_rank(model, corpus):
    assert model.shape.n_components == 6
    # 2 identity modes + 4 AUs carry everything but the 0.01 mm noise.
    assert model.shape.cumulative_variance[-1] > 0.999
    b = parameterise_sequence(model, corpus["meshes"][:FRAMES])
    assert b.shape == (FRAMES, 6) and b.dtype == np.float32
    again = resynthesise(model, b)
    error = np.linalg.norm(again - corpus["meshes"][:FRAMES], axis=2)
    assert error.mean() < 0.03


def test_training_frame_returns_exactly_with_all_components(corpus):
    meshes = corpus["meshes"][:40]
    full = build_model(meshes, None, corpus["faces"], corpus["uv"], n_components=None,
                       variance_kept=None, name="full")
    assert full.shape.n_components == 39  # n - 1 for centred data plus noise
    back = full.reconstruct(full.project(meshes[17]))
    assert np.abs(back - meshes[17]).max() < 1e-3
    report = resynthesis_report(full, meshes, n_components=range(1, 40))
    errors = report["mean_error_mm"].to_numpy()
    assert np.all(np.diff(errors) <= 1e-9)
    assert errors[0] > 10 * errors[-1]
    assert report["max_error_mm"].iloc[-1] < 1e-3


def test_resynthesis_report_storage_ratio(model, corpus):
    report = resynthesis_report(model, corpus["meshes"][:FRAMES])
    assert report["n_components"].tolist() == [1, 2, 4, 6]
    n = len(corpus["uv"])
    np.testing.assert_allclose(report["storage_ratio"], 3 * n / report["n_components"])
    assert (report["param_bytes"] == FRAMES * report["n_components"] * 4).all()
    assert report["mean_error_mm"].is_monotonic_decreasing


def test_texture_model_round_trip(model, corpus):
    assert model.texture_shape == (len(corpus["uv"]), 3)
    colours = corpus["colours"][FRAMES - 1]
    b = model.project_texture(colours)
    assert b.shape == (4,)
    np.testing.assert_allclose(model.reconstruct_texture(b), colours, atol=1e-3)
    assert model.project_texture(corpus["colours"][:3]).shape == (3, 4)


def test_au_synthesis_moves_the_planted_region(au_model, corpus):
    basis = au_model.au_basis
    assert basis.codes.tolist() == [2, 12, 25, 26]
    neutral = au_model.reconstruct(basis.neutral)
    v = corpus["base"]
    jaw = blob(v, 0, -75, 40, 20) > 0.5
    moved = np.linalg.norm(au_model.synthesise("26") - neutral, axis=1)
    assert jaw[np.argmax(moved)]
    assert moved[jaw].mean() > 5 * moved[~jaw].mean()
    np.testing.assert_allclose(au_model.synthesise("26") - neutral, corpus["fields"][26],
                               atol=0.1)


def test_au_combination_recovers_planted_sum(au_model, corpus):
    neutral = au_model.reconstruct(au_model.au_basis.neutral)
    fields = corpus["fields"]
    for combo in ("12+25", "2+12+26", "25+2"):
        planted = sum(fields[int(c)] for c in combo.split("+"))
        got = au_model.synthesise(combo) - neutral
        assert np.sqrt(np.mean(np.sum((got - planted) ** 2, axis=1))) < 0.05
    half = au_model.synthesise("12+26", intensity={26: 0.5}) - neutral
    np.testing.assert_allclose(half, fields[12] + 0.5 * fields[26], atol=0.1)


def test_au_synthesis_errors(au_model, model):
    with pytest.raises(ParameterError, match="AU 4 .*not in the model's AU basis"):
        au_model.synthesise("4+12")
    with pytest.raises(FacsParseError):
        au_model.synthesise("12++25")
    with pytest.raises(ParameterError, match="no AU basis"):
        model.synthesise("12")
    with pytest.raises(ParameterError, match="not in"):
        au_model.synthesise("12", intensity={25: 1.0})
    # A side or intensity letter the basis cannot show is refused, not dropped.
    for lettered, named in (("L12", "L12"), ("12C+26", "12C"), ("R12B+L26", "R12B, L26")):
        with pytest.raises(ParameterError, match=f"^{named} in .*cannot honour"):
            au_model.synthesise(lettered)


def test_save_load_round_trip_is_exact(au_model, tmp_path):
    root = zarr.open_group(tmp_path / "models.zarr", mode="w")
    save_model(au_model, root)
    other = dataclasses.replace(au_model.truncate(3, 2), name="small")
    save_model(other, root)
    assert list_models(root) == ["planted", "small"]
    loaded = load_model(tmp_path / "models.zarr", "planted")
    for part in ("shape", "texture"):
        for attr in ("mean", "components", "eigenvalues"):
            np.testing.assert_array_equal(getattr(getattr(loaded, part), attr),
                                          getattr(getattr(au_model, part), attr))
        assert getattr(loaded, part).total_variance == getattr(au_model, part).total_variance
    np.testing.assert_array_equal(loaded.faces, au_model.faces)
    np.testing.assert_array_equal(loaded.uv_grid, au_model.uv_grid)
    pd.testing.assert_frame_equal(loaded.trained_on, au_model.trained_on)
    assert loaded.provenance == au_model.provenance
    assert loaded.texture_shape == au_model.texture_shape
    np.testing.assert_array_equal(loaded.au_basis.displacements, au_model.au_basis.displacements)
    np.testing.assert_array_equal(loaded.synthesise("12+25"), au_model.synthesise("12+25"))
    small = load_model(root, "small")
    assert small.shape.n_components == 3 and small.texture.n_components == 2
    # Every array names its dimensions.
    def arrays(group):
        for _, array in group.arrays():
            yield array
        for _, sub in group.groups():
            yield from arrays(sub)
    for array in arrays(root["planted"]):
        assert array.metadata.dimension_names is not None
        assert len(array.metadata.dimension_names) == array.ndim


def test_store_errors(model, tmp_path):
    root = zarr.open_group(tmp_path / "m.zarr", mode="w")
    save_model(model, root)
    with pytest.raises(StoreError, match="exists"):
        save_model(model, root)
    save_model(model, root, overwrite=True)
    with pytest.raises(StoreError, match="no model 'other'"):
        load_model(root, "other")
    root.create_group("broken")
    with pytest.raises(StoreError, match="interrupted"):
        load_model(root, "broken")
    assert load_model(root).name == "planted"  # the only complete model


@pytest.mark.slow
def test_provenance_fingerprint_tracks_the_data(model, corpus):
    prov = model.provenance
    assert set(prov) >= {"fingerprint", "params", "code_version"}
    assert prov["params"]["n_samples"] == len(corpus["meshes"])
    again = build_model(corpus["meshes"], corpus["colours"], corpus["faces"], corpus["uv"],
                        corpus["trained_on"], n_components=6, n_texture_components=4,
                        name="planted")
    changed = corpus["colours"].copy()
    changed[0, 0, 0] += 0.1
    other = build_model(corpus["meshes"], changed, corpus["faces"], corpus["uv"],
                        corpus["trained_on"], n_components=6, n_texture_components=4,
                        name="planted")
    assert again.provenance["fingerprint"] == prov["fingerprint"]
    assert other.provenance["fingerprint"] != prov["fingerprint"]
    with pytest.raises(ParameterError, match="trained_on has 5 rows"):
        build_model(corpus["meshes"], None, corpus["faces"], corpus["uv"],
                    corpus["trained_on"][:5], n_components=2)


def test_exported_obj_loads_with_its_checkerboard(au_model, corpus, tmp_path):
    mesh = au_model.synthesise("12+25")
    paths = export_textured_obj(mesh, au_model.faces, au_model.uv_grid, tmp_path / "smile.obj")
    loaded = trimesh.load(paths["obj"], process=False)
    assert len(loaded.vertices) == len(mesh) and len(loaded.faces) == len(au_model.faces)
    np.testing.assert_allclose(loaded.vertices, mesh, atol=1e-4)
    np.testing.assert_allclose(loaded.visual.uv, au_model.uv_grid, atol=1e-6)
    image = np.asarray(loaded.visual.material.image)
    assert image.shape[:2] == (512, 512)
    # A checkerboard: half the pixels bright, half dark.
    assert 0.45 < np.mean(image[:, :, 0] > 128) < 0.55


def test_figures(au_model, tmp_path):
    spectrum = cv2.imread(plot_variance_explained(au_model, tmp_path / "var.png"))
    assert spectrum is not None and spectrum.std() > 10
    modes = cv2.imread(render_modes(au_model, tmp_path / "modes.png", modes=2))
    assert modes is not None and modes.shape[0] > 300
    image = render_mesh(au_model.reconstruct(np.zeros(1)), au_model.faces, size_px=96)
    face = image < 1.0
    assert 0.3 < face.mean() < 0.95  # the face fills the window, with a margin
    assert image[face].std() > 0.05  # shaded, not flat
    # Faces turned away from the camera are culled.
    empty = render_mesh(au_model.reconstruct(np.zeros(1)), au_model.faces[:, ::-1], size_px=96)
    assert (empty == 1.0).all()
