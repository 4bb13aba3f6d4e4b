"""Steps 4-6 as transforms on the reduced small corpus, against ground truth."""
import shutil

import numpy as np
import pytest
import trimesh

from d3dfacs.cli import main
from d3dfacs.geometry.image3d import mesh_to_image3d, sample_image3d
from d3dfacs.model.resynthesis import resynthesis_report
from d3dfacs.geometry.procrustes import rotation_angle_deg
from d3dfacs.store import Store
from d3dfacs.transforms import run
from d3dfacs.model.api import open_model
from d3dfacs.transforms.views import open_output

#: Documented bound (schemas/pipeline.md): how far the true surface point of
#: a registered vertex wanders over a sequence, at 256x320 (about 1 mm per
#: pixel). Measured with aam_tps: mean 1.7, p95 5.9 mm (LK: 3.8 and 15.5 mm);
#: the default method is now aam_dense, which only lowers the drift.
CORRESPONDENCE_MEAN_MM = 2.5
CORRESPONDENCE_P95_MM = 8.0


def _row(store, sequence_id, step):
    derived = store.table("derived").set_index(["sequence_id", "step"])
    return derived.loc[(sequence_id, step)]


def _raw(store, sequence_id, name):
    prefix = store.table("sequences").set_index("sequence_id").loc[sequence_id, "array_prefix"]
    return store.open_array(f"{prefix}/{name}")


def _canonical_image(store, sequence_id, index, shape):
    """Frame ``index``'s ground-truth canonical surface point at every pixel."""
    def span(name):
        offsets = _raw(store, sequence_id, name)
        return slice(*[int(v) for v in offsets[index:index + 2]])
    canonical = _raw(store, sequence_id, "groundtruth/canonical_mm")[span("vertex_offsets")]
    uvs = _raw(store, sequence_id, "uvs")[span("uv_offsets")]
    faces = span("face_offsets")
    image = mesh_to_image3d(canonical, uvs, _raw(store, sequence_id, "faces_v")[faces],
                            _raw(store, sequence_id, "faces_vt")[faces], shape)
    return image.xyz_mm, image.mask


def _vertex_drift_mm(store, sequence_id, method):
    """Per vertex and frame: distance of the true surface point under the
    registered vertex from that of the neutral frame, over unfilled vertices."""
    meshes = _row(store, sequence_id, f"meshes_{method}")["array_path"]
    glob = _row(store, sequence_id, f"global_{method}")["array_path"]
    grid = store.open_array(f"{meshes}/grid_px")[...]
    filled = store.open_array(f"{meshes}/filled")[...]
    warp = open_output(store, glob, "warp")
    shape = warp.shape[1:3]
    points = []
    for t in range(warp.shape[0]):
        positions = warp[t][grid[:, 1], grid[:, 0]]
        canonical, mask = _canonical_image(store, sequence_id, t, shape)
        values, weight = sample_image3d(canonical, mask, positions)
        values[(weight < 0.99) | filled[t]] = np.nan
        points.append(values)
    points = np.stack(points)
    neutral = int(store.open_array(f"{meshes}/neutral_index")[0])
    return np.linalg.norm(points - points[neutral], axis=-1)


def test_registered_meshes_share_one_topology_and_are_in_correspondence(pipeline_store):
    derived = pipeline_store.table("derived")
    rows = derived[derived["step"] == "meshes_aam_dense"]
    faces = [pipeline_store.open_array(f"{p}/faces")[...] for p in rows["array_path"]]
    assert all(np.array_equal(faces[0], f) for f in faces)
    vertices = pipeline_store.open_array(f"{rows.iloc[0]['array_path']}/vertices_mm")
    assert vertices.shape[1] >= 5000 and vertices.shape[2] == 3
    def drift(method):
        values = np.concatenate([_vertex_drift_mm(pipeline_store, s, method).ravel()
                                 for s in rows["sequence_id"]])
        return values[np.isfinite(values)]
    aam, lk = drift("aam_dense"), drift("lk")
    assert np.mean(aam) < CORRESPONDENCE_MEAN_MM, np.mean(aam)
    assert np.percentile(aam, 95) < CORRESPONDENCE_P95_MM, np.percentile(aam, 95)
    # the measure tells methods apart: LK's vertices slide over the skin
    assert np.mean(aam) < 0.7 * np.mean(lk) and np.percentile(aam, 95) < np.percentile(lk, 95)


#: Documented bound: the head rotation Procrustes recovers, relative to the
#: sequence's first frame, is within this of the planted one (measured with
#: the rigid-vertex fit: 0.2-0.65 deg; plain GPA: 0.35-1.3 deg).
POSE_ERROR_DEG = 0.8


def test_procrustes_removes_the_planted_head_motion(pipeline_store):
    derived = pipeline_store.table("derived")
    rows = derived[(derived["step"] == "procrustes_aam_dense") & (derived["sequence_id"] != "*")]
    errors, planted = [], []
    for row in rows.itertuples():
        poses = pipeline_store.open_array(f"{row.array_path}/pose")[...]
        truth = _raw(pipeline_store, row.sequence_id, "groundtruth/head_pose")[...]
        # relative motion within the sequence: recovered vs planted
        rel = poses @ np.linalg.inv(poses[0])
        rel_true = truth @ np.linalg.inv(truth[0])
        planted_deg = rotation_angle_deg(rel_true[:, :3, :3])
        error_deg = rotation_angle_deg(rel[:, :3, :3] @ np.transpose(rel_true[:, :3, :3], (0, 2, 1)))
        errors.append(error_deg.max())
        planted.append(planted_deg.max())
        before = pipeline_store.open_array(f"{row.array_path}/rms_before_mm")[...]
        after = pipeline_store.open_array(f"{row.array_path}/rms_after_mm")[...]
        assert np.all(after <= before + 1e-6) and after.mean() < before.mean()
    assert max(errors) < POSE_ERROR_DEG, errors
    assert np.mean(errors) < 0.5 * np.mean(planted), (errors, planted)


@pytest.fixture(scope="module")
def full_model_store(pipeline_store, tmp_path_factory):
    copy = shutil.copytree(pipeline_store.url, tmp_path_factory.mktemp("full") / "store")
    store = Store.open(copy, mode="r+")
    report = run(store, "build_model", params={"name": "full", "variance_kept": 1.0},
                 progress=False)
    assert not report.failed
    return store.refresh()


def test_projection_and_reconstruction_with_all_components_is_exact(full_model_store):
    model = open_model(full_model_store, "full")
    derived = full_model_store.table("derived")
    row = derived[(derived["step"] == "procrustes_aam_dense") & (derived["sequence_id"] != "*")].iloc[0]
    mesh = full_model_store.open_array(f"{row['array_path']}/vertices_mm")[3]
    error = np.linalg.norm(model.reconstruct(model.project(mesh)) - mesh, axis=-1)
    assert error.max() < 1e-3, error.max()
    # and reconstruction error falls monotonically with the components kept
    aligned = full_model_store.open_array(f"{row['array_path']}/vertices_mm")[...]
    report = resynthesis_report(model, aligned)
    errors = report["mean_error_mm"].to_numpy()
    assert np.all(np.diff(errors) <= 1e-6) and errors[0] > 10 * errors[-1]
    b_t = full_model_store.open_array(
        f"{derived[(derived['step'] == 'model_full') & (derived['sequence_id'] == row['sequence_id'])].iloc[0]['array_path']}/b_shape")
    assert b_t.shape == (aligned.shape[0], model.shape.n_components)


def test_au26_synthesis_moves_the_chin_most(pipeline_store):
    model = open_model(pipeline_store, "default")
    neutral = model.synthesise("26", intensity=0.0)
    jaw = model.synthesise("26", intensity=1.0)
    moved = np.linalg.norm(jaw - neutral, axis=1)
    t = model.uv_grid[:, 1]                        # OBJ t runs upward
    chin = t < np.quantile(t, 0.2)
    brow = t > np.quantile(t, 0.8)
    # The truth moves the chin only (the synth's AU 26 field is 0 above the
    # nose). Measured with aam_dense: chin ~2.5 mm, brow 1.17 mm (Procrustes
    # and basis noise). aam_tps gave a ratio > 3 by exaggerating the chin: on
    # a 2-subject "26" corpus its registered chin moved 5.1-6.0 mm between
    # neutral and peak where the ground truth moves 2.9 mm (aam_dense 2.7-3.0;
    # within-subject vertex error vs ground truth 1.45 vs 0.80 mm).
    assert moved[chin].mean() > 1.5 * moved[brow].mean(), (moved[chin].mean(), moved[brow].mean())
    assert moved.max() > 2.0                       # mm: a visible jaw drop
    # The vertex that moves most is on the chin (measured: at the 0.1% t
    # quantile, 5.4 mm).
    assert chin[np.argmax(moved)], t[np.argmax(moved)]


def test_model_commands_write_tables_figures_and_meshes(pipeline_store, tmp_path, capsys):
    url = pipeline_store.url
    assert main(["model", url, "default", "--info", "--png", str(tmp_path / "var.png"),
                 "--figures", str(tmp_path / "fig")]) == 0
    out = capsys.readouterr().out
    assert "explained" in out and "cumulative" in out
    assert (tmp_path / "var.png").stat().st_size > 5000
    assert (tmp_path / "fig" / "default_modes.png").stat().st_size > 5000
    assert main(["synthesise", url, "default", "12+10", "--out", str(tmp_path / "face.obj")]) == 0
    mesh = trimesh.load(tmp_path / "face.obj", process=False)
    model = open_model(pipeline_store, "default")
    assert len(mesh.vertices) == model.n_vertices and mesh.visual.uv.shape == (model.n_vertices, 2)
    sequence_id = pipeline_store.table("sequences")["sequence_id"].iloc[0]
    assert main(["resynthesise", url, "default", sequence_id, "--out", str(tmp_path / "re")]) == 0
    n_frames = int(pipeline_store.table("sequences").set_index("sequence_id").loc[sequence_id, "n_frames"])
    assert len(list((tmp_path / "re").glob("*.obj"))) == n_frames
    assert "storage_ratio" in capsys.readouterr().out


def test_resynthesise_failing_after_its_first_mesh_leaves_the_folder_as_it_was(
        pipeline_store, tmp_path, monkeypatch, capsys):
    """A full disk after the first mesh: the earlier output stays whole and no
    temporary sibling is left (the fault is injected into the file layer)."""
    import hashlib

    import d3dfacs.io.obj
    url, out = pipeline_store.url, tmp_path / "re"
    sequence_id = pipeline_store.table("sequences")["sequence_id"].iloc[0]
    argv = ["resynthesise", url, "default", sequence_id, "--out", str(out), "--quiet"]
    assert main(argv + ["--components", "2"]) == 0
    digest = lambda: {p.name: hashlib.sha256(p.read_bytes()).hexdigest()  # noqa: E731
                      for p in sorted(out.iterdir())}
    before = digest()
    assert main(argv) == 1 and "--overwrite" in capsys.readouterr().err
    opened = []

    def full_disk(path, *args, **kwargs):
        opened.append(path)
        if len(opened) > 1:
            raise OSError(28, "No space left on device (injected)")
        return open(path, *args, **kwargs)
    monkeypatch.setattr(d3dfacs.io.obj, "open", full_disk, raising=False)
    assert main(argv + ["--overwrite"]) == 4
    assert len(opened) == 2 and digest() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["re"]


def test_lineage_of_a_model_trajectory_stays_with_its_sequence(pipeline_store):
    from d3dfacs.transforms.provenance import lineage
    derived = pipeline_store.table("derived")
    row = derived[(derived["step"] == "model_default") & (derived["sequence_id"] != "*")].iloc[-1]
    chain = lineage(pipeline_store, row["array_path"] + "/b_shape")
    steps = [entry["step"] for entry in chain]
    # the model reads the aligned meshes and, for its UV texture model, Step 3's
    # registered textures; lineage follows one parent (the first by name)
    assert steps[:4] == ["model_default", "global_aam_dense", "aam_dense", "rasterise"]
    assert steps.count("raw") == 1 and steps[-1] == "raw"
    assert {entry["sequence_id"] for entry in chain} == {row["sequence_id"]}
