"""``d3dfacs materialise``: subsets as stores and as npz/obj/ply files, on an
ingested tiny corpus (pipeline steps run serially in module fixtures)."""
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import zarr

from d3dfacs.geometry.image3d import fixed_point_view

from d3dfacs.store.schema import au_code_rows, sequence_record
from d3dfacs.store.check import check_store, repair_store
from d3dfacs.cli import main
from d3dfacs.errors import ParameterError, StoreError
from d3dfacs.facs import parse_facs
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.materialise import (MissingStepsError, lineage, materialise, parent_of,
                                 read_manifest)
from d3dfacs.store import Store
from d3dfacs.transforms import run
from d3dfacs.transforms.provenance import status

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


@pytest.fixture(scope="module")
def ingested(tiny_corpus, tmp_path_factory):
    url = tmp_path_factory.mktemp("materialise") / "ingested"
    ingest(tiny_corpus, url, with_groundtruth=True, workers=1, progress=False)
    return url


@pytest.fixture(scope="module")
def parent(ingested, tmp_path_factory):
    """A store with ``rasterise`` run on the AU25 sequences and, through
    ``materialise(..., compute=True)``, the ``meshes:lk`` chain for AU12."""
    root = tmp_path_factory.mktemp("parent")
    url = root / "store"
    shutil.copytree(ingested, url)
    store = Store.open(url, mode="r+")
    run(store, "rasterise", where={"all_of": "25"}, executor="serial", progress=False)
    report = materialise(store, where="12", stage="meshes:lk", out=root / "meshes12",
                         compute=True, executor="serial", progress=False)
    return {"url": url, "root": root, "meshes_report": report}


def _derived(store, step):
    d = store.table("derived")
    return d[d["step"] == step].set_index("sequence_id")


def _arrays(store, prefix):
    group = zarr.open_group(store.zarr_root.store, path=prefix, mode="r")
    out = {}
    for name, node in group.members(max_depth=None):
        if isinstance(node, zarr.Array):
            out[name] = node
    return out


def _assert_prefix_identical(a, b, prefix):
    left, right = _arrays(a, prefix), _arrays(b, prefix)
    assert sorted(left) == sorted(right) and left, prefix
    for name in left:
        x, y = left[name], right[name]
        assert x.metadata.to_dict() == y.metadata.to_dict(), f"{prefix}/{name} metadata"
        np.testing.assert_array_equal(x[...], y[...], err_msg=f"{prefix}/{name}")


def _no_partials(out: Path):
    return [p.name for p in out.parent.iterdir() if p.name.startswith(out.name + ".partial-")]


# -- store format --------------------------------------------------------------

def test_store_subset_reopens_with_exactly_the_selection_and_identical_arrays(parent, tmp_path):
    out = tmp_path / "au25"
    source = Store.open(parent["url"])
    report = materialise(source, where="25", stage="rasterised", out=out, progress=False)
    expected = sorted(source.sequences(all_of="25")["sequence_id"])
    assert len(expected) == 2 and sorted(report.sequences) == expected

    sub = Store.open(out)
    assert sorted(sub.table("sequences")["sequence_id"]) == expected
    # Re-queries on the subset see only its own sequences.
    assert sorted(sub.sequences(any_of="16")["sequence_id"]) == sorted(
        source.sequences(all_of="25", any_of="16")["sequence_id"])
    assert sub.sequences(all_of="12").empty
    frames = source.table("frames")
    assert len(sub.table("frames")) == int(frames["sequence_id"].isin(expected).sum())
    au = source.table("au_codes")
    assert len(sub.table("au_codes")) == int(au["sequence_id"].isin(expected).sum())
    subjects = sub.table("subjects").set_index("subject")
    per_subject = sub.table("sequences").groupby("subject")["n_frames"].agg(["size", "sum"])
    assert subjects["n_sequences"].to_dict() == per_subject["size"].to_dict()
    assert subjects["n_frames"].to_dict() == per_subject["sum"].to_dict()

    # Derived rows keep their fingerprints and point at copied, identical arrays.
    sub_rows, parent_rows = _derived(sub, "rasterise"), _derived(source, "rasterise")
    assert sorted(sub_rows.index) == expected and set(sub.table("derived")["step"]) == {"rasterise"}
    for sequence_id, row in sub_rows.iterrows():
        assert row["fingerprint"] == parent_rows.loc[sequence_id, "fingerprint"]
        assert row["array_path"] == parent_rows.loc[sequence_id, "array_path"]
        _assert_prefix_identical(source, sub, row["array_path"])
    for prefix in sub.table("sequences")["array_prefix"]:
        _assert_prefix_identical(source, sub, prefix)

    # Status sees the copied outputs as done; the parent link names store and query.
    states = status(sub, steps=["rasterise"])
    assert sorted(states["sequence_id"]) == expected and set(states["state"]) == {"done"}
    link = parent_of(sub)
    assert link["url"] == os.path.abspath(parent["url"])
    assert link["query"] == {"all_of": "25"} and link["stage"] == "rasterised"
    assert link["catalog_version"] == source.catalog_version
    assert link["sequences"] == report.sequences
    assert parent_of(out) == link  # also from catalog/LINEAGE.json, without opening
    chain = lineage(sub, f"{sub_rows.iloc[0]['array_path']}/image3d")
    assert [e["step"] for e in chain] == ["materialise", "rasterise", "raw"]
    assert chain[0]["parent"] == link["url"] and chain[2]["current"]
    assert not _no_partials(out)


@pytest.mark.slow
def test_a_transform_on_a_raw_subset_reproduces_the_parent(parent, tmp_path):
    out = tmp_path / "raw25"
    materialise(parent["url"], where="25", stage="raw", out=out, progress=False)
    sub = Store.open(out, mode="r+")
    assert sub.table("derived").empty
    report = run(sub, "rasterise", executor="serial", progress=False)
    assert sorted(report.computed) == sorted(sub.table("sequences")["sequence_id"])
    source = Store.open(parent["url"])
    mine, theirs = _derived(sub, "rasterise"), _derived(source, "rasterise")
    for sequence_id, row in mine.iterrows():
        assert row["fingerprint"] == theirs.loc[sequence_id, "fingerprint"]
        for name in ("image3d", "mask", "coverage"):
            np.testing.assert_array_equal(
                sub.open_array(f"{row['array_path']}/{name}")[...],
                source.open_array(f"{theirs.loc[sequence_id, 'array_path']}/{name}")[...])


def test_missing_stage_is_an_error_that_writes_nothing_and_compute_fixes_it(ingested, tmp_path):
    url = tmp_path / "store"
    shutil.copytree(ingested, url)
    out = tmp_path / "au12"
    store = Store.open(url)
    version = store.catalog_version
    with pytest.raises(MissingStepsError, match=r"rasterise missing") as error:
        materialise(store, where="12", stage="rasterised", out=out, progress=False)
    assert list(error.value.missing["step"]) == ["rasterise"]
    assert list(error.value.missing["sequence_id"]) == ["Joe/12"]
    assert not out.exists() and not _no_partials(out)
    assert Store.open(url).catalog_version == version  # the parent is untouched too

    report = materialise(url, where="12", stage="rasterised", out=out, compute=True,
                         executor="serial", progress=False)
    assert report.computed and "1 computed" in report.computed[0]
    source, sub = Store.open(url), Store.open(out)
    row = _derived(source, "rasterise")
    assert list(row.index) == ["Joe/12"]  # only the selection was computed
    _assert_prefix_identical(source, sub, row.loc["Joe/12", "array_path"])
    assert parent_of(sub)["computed"] == report.computed


def test_meshes_subset_computed_with_its_template_and_lineage_reaches_the_parent(parent):
    report = parent["meshes_report"]
    source = Store.open(parent["url"])
    # sample_meshes reads the template sequence's global registration, so
    # the chain was computed for the template (Eva/1) too, but only Joe/12 copied.
    assert sorted(_derived(source, "global_lk").index) == ["Eva/1", "Joe/12"]
    assert report.sequences == ["Joe/12"] and report.steps == ["meshes_lk"]
    sub = Store.open(report.out)
    assert list(sub.table("derived")["step"]) == ["meshes_lk"]
    path = _derived(sub, "meshes_lk").loc["Joe/12", "array_path"]
    _assert_prefix_identical(source, sub, path)
    chain = lineage(sub, f"{path}/vertices_mm")
    steps = [e["step"] for e in chain]
    assert steps[:3] == ["materialise", "meshes_lk", "global_lk"]
    assert {"lk", "rasterise", "raw"} <= set(steps)
    assert chain[1]["store"] == sub.url and chain[2]["store"] == os.path.abspath(parent["url"])


@pytest.mark.slow
def test_meshes_stage_takes_procrustes_outputs_and_their_mean_when_present(parent, tmp_path):
    url = tmp_path / "store"
    shutil.copytree(parent["url"], url)
    store = Store.open(url, mode="r+")
    run(store, "procrustes", where={"all_of": "12"}, params={"method": "lk"}, progress=False)
    sub = Store.open(materialise(store, where="12", stage="meshes:lk", out=tmp_path / "s",
                                 progress=False).out)
    derived = sub.table("derived")
    assert sorted(zip(derived["sequence_id"], derived["step"])) == [
        ("*", "procrustes_lk"), ("Joe/12", "meshes_lk"), ("Joe/12", "procrustes_lk")]
    for row in derived.itertuples():
        _assert_prefix_identical(store, sub, row.array_path)
    mean = derived[derived["sequence_id"] == "*"].iloc[0]["array_path"]
    assert sub.open_array(f"{mean}/mean_mm").shape[1] == 3
    assert set(status(sub, steps=["procrustes_lk"])["state"]) == {"done"}
    files = materialise(store, where="12", stage="meshes:lk", format="ply",
                        out=tmp_path / "ply", progress=False)
    n_frames = int(sub.table("sequences")["n_frames"].iloc[0])
    assert files.files == 2 * n_frames
    assert files.manifest["step"].value_counts().to_dict() == {"meshes_lk": n_frames,
                                                              "procrustes_lk": n_frames}


def test_existing_out_is_refused_and_overwrite_replaces_it(parent, tmp_path):
    out = tmp_path / "joe"
    materialise(parent["url"], subject="Joe", stage="raw", out=out, progress=False)
    with pytest.raises(StoreError, match="already exists"):
        materialise(parent["url"], subject="Eva", stage="raw", out=out, progress=False)
    assert set(Store.open(out).table("sequences")["subject"]) == {"Joe"}
    materialise(parent["url"], subject="Eva", stage="raw", out=out, overwrite=True,
                progress=False)
    assert set(Store.open(out).table("sequences")["subject"]) == {"Eva"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["joe"]  # no .old / .partial left


def test_bad_requests_fail_before_writing(parent, tmp_path):
    out = tmp_path / "x"
    with pytest.raises(ParameterError, match="stage"):
        materialise(parent["url"], stage="registered:nope", out=out, progress=False)
    with pytest.raises(ParameterError, match="meshes"):
        materialise(parent["url"], stage="rasterised", format="obj", out=out, progress=False)
    with pytest.raises(ParameterError, match="no sequences match"):
        materialise(parent["url"], where="9", stage="raw", out=out, progress=False)
    with pytest.raises(ParameterError, match="parent store"):
        materialise(parent["url"], stage="raw", out=Path(parent["url"]) / "inside",
                    progress=False)
    assert not out.exists()


# -- every store subset opens by name and checks clean ----------------------------

#: Every ``--stage`` kind (one method each): query, stage, the stages the subset holds.
SUBSET_STAGES = [("25", "raw", ["raw"]),
                 ("25", "rasterised", ["raw", "rasterise"]),
                 ("12", "registered:lk", ["raw", "rasterise", "lk"]),
                 ("12", "meshes:lk", ["meshes:lk", "procrustes:lk"])]


@pytest.fixture(scope="module")
def full_parent(parent, tmp_path_factory):
    """The parent with ``procrustes_lk`` run too, so ``meshes:lk`` takes it."""
    url = tmp_path_factory.mktemp("full_parent") / "store"
    shutil.copytree(parent["url"], url)
    run(Store.open(url, mode="r+"), "procrustes", where={"all_of": "12"},
        params={"method": "lk"}, executor="serial", progress=False)
    return url


@pytest.fixture(scope="module", params=SUBSET_STAGES, ids=[s for _, s, _ in SUBSET_STAGES])
def subset(request, full_parent, tmp_path_factory):
    where, stage, held = request.param
    out = tmp_path_factory.mktemp("subset") / stage.replace(":", "_")
    materialise(full_parent, where=where, stage=stage, out=out, progress=False)
    return {"out": out, "stage": stage, "held": held, "parent": full_parent}


@pytest.mark.slow
def test_every_subset_lists_exactly_its_stages_with_the_parents_values(subset):
    import d3dfacs
    import xarray as xr
    sub, source = d3dfacs.open_store(subset["out"]), d3dfacs.open_store(subset["parent"])
    ids = list(sub.table("sequences")["sequence_id"])
    assert ids
    for sequence_id in ids:
        mine, theirs = sub.sequence(sequence_id), source.sequence(sequence_id)
        assert mine.stages == subset["held"], sequence_id
        np.testing.assert_array_equal(mine.frames(), theirs.frames())
        for stage in mine.stages:  # the parent is the oracle, value for value
            left, right = mine.stage(stage), theirs.stage(stage)
            assert (left.attrs.pop("store"), right.attrs.pop("store")) == (sub.url, source.url)
            xr.testing.assert_identical(left, right)
    if "raw" not in subset["held"]:
        with pytest.raises(ParameterError, match=r"no stage 'raw'.*stays in its parent"):
            sub.sequence(ids[0]).stage("raw")


def test_every_subset_checks_clean_and_its_repair_plan_is_empty(subset, capsys):
    report = check_store(subset["out"], deep=True)
    assert report.ok, report.summary()
    assert report.checked["prefixes"] == len(Store.open(subset["out"]).table("derived")) + (
        len(Store.open(subset["out"]).table("sequences")) if "raw" in subset["held"] else 0)
    assert repair_store(subset["out"], deep=True, plan_only=True).planned == []
    assert main(["check", str(subset["out"]), "--deep"]) == 0
    assert main(["check", str(subset["out"]), "--repair", "--plan", "--deep"]) == 0
    printed = capsys.readouterr().out
    assert "DAMAGED" not in printed and "plan:" not in printed


def test_a_flipped_byte_in_a_held_chunk_of_a_subset_is_still_found(subset, tmp_path):
    out = tmp_path / "subset"
    shutil.copytree(subset["out"], out)
    sub = Store.open(out)
    derived = sub.table("derived")
    sequence_id = sub.table("sequences")["sequence_id"].iloc[0]
    if subset["held"] == ["raw"]:
        prefix, step = sub.table("sequences")["array_prefix"].iloc[0], None
    else:  # the last held step of a real sequence
        row = derived[derived["sequence_id"] == sequence_id].iloc[-1]
        prefix, step = row["array_path"], row["step"]
    chunk = sorted(p for p in (out / "zarr" / prefix).rglob("c/*") if p.is_file())[0]
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0xFF
    chunk.write_bytes(bytes(data))
    report = check_store(out, deep=True)
    assert [(p.kind, p.prefix, p.step) for p in report.problems] == [
        ("unreadable_chunk", prefix, step)], report.summary()
    assert main(["check", str(out), "--deep"]) == 1
    plan = " ".join(repair_store(out, deep=True, plan_only=True).planned)
    # Only what is damaged leaves: the sequence itself only if its raw arrays are.
    dropped = f"without sequences {sequence_id}" if step is None else "without sequences -"
    assert dropped in plan and f"zarr/{prefix} to" in plan


@pytest.mark.parametrize("record, held", [({}, True), ({"steps": ["raw", "rasterise"]}, True),
                                          ({"steps": ["meshes_lk"]}, False),
                                          ({"steps": "meshes_lk"}, True), (None, True)])
def test_holds_raw_only_believes_a_steps_list_without_raw(record, held):
    from d3dfacs.materialise import holds_raw
    assert holds_raw(record) is held


# -- plain files -----------------------------------------------------------------

def _check_manifest(folder, expected_rows):
    manifest = read_manifest(folder)
    assert len(manifest) == expected_rows
    files = sorted(str(p.relative_to(folder)).replace(os.sep, "/") for p in Path(folder).rglob("*")
                   if p.is_file() and p.name not in ("manifest.csv", "lineage.json", ".d3dfacs-output"))
    assert sorted(manifest["path"]) == files
    for row in manifest.itertuples():
        data = (Path(folder) / row.path).read_bytes()
        assert hashlib.sha256(data).hexdigest() == row.sha256 and len(data) == row.bytes
    assert json.loads((Path(folder) / "lineage.json").read_text())["url"] == \
        parent_of(folder)["url"]
    return manifest


def test_npz_files_hold_the_store_arrays(parent, tmp_path):
    out = tmp_path / "npz"
    report = materialise(parent["url"], where="25", stage="rasterised", format="npz", out=out,
                         progress=False)
    manifest = _check_manifest(out, 2)
    source = Store.open(parent["url"])
    sequences = source.sequences(all_of="25").set_index("sequence_id")
    raster = _derived(source, "rasterise")
    assert sorted(manifest["sequence_id"]) == sorted(sequences.index)
    for row in manifest.itertuples():
        assert row.stage == "rasterised" and row.step == "raw;rasterise"
        assert pd.isna(row.frame) and row.combo == sequences.loc[row.sequence_id, "combo"]
        with np.load(out / row.path) as npz:
            names = set(npz.files)
            expected = {f"raw/{n}" for n in _arrays(source, sequences.loc[row.sequence_id,
                                                                            "array_prefix"])}
            expected |= {f"rasterise/{n}" for n in _arrays(
                source, raster.loc[row.sequence_id, "array_path"])}
            assert names == expected
            for step, prefix in (("raw", sequences.loc[row.sequence_id, "array_prefix"]),
                                 ("rasterise", raster.loc[row.sequence_id, "array_path"])):
                for name, array in _arrays(source, prefix).items():
                    array = fixed_point_view(array)   # npz holds 3D images in mm
                    value = npz[f"{step}/{name}"]
                    assert value.dtype == array.dtype
                    np.testing.assert_array_equal(value, array[...], err_msg=f"{step}/{name}")
    assert report.files == 2


@pytest.mark.slow
@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_mesh_files_load_in_trimesh_with_the_registered_vertices(parent, tmp_path, fmt):
    import trimesh
    out = tmp_path / fmt
    materialise(parent["url"], where="12", stage="meshes:lk", format=fmt, out=out,
                progress=False)
    source = Store.open(parent["url"])
    prefix = _derived(source, "meshes_lk").loc["Joe/12", "array_path"]
    vertices = source.open_array(f"{prefix}/vertices_mm")
    faces = source.open_array(f"{prefix}/faces")[...]
    frames = source.table("frames")
    frames = frames[frames["sequence_id"] == "Joe/12"].sort_values("frame_index")
    # OBJ frames come with their texture: .obj, .mtl and .png each.
    manifest = _check_manifest(out, vertices.shape[0] * (3 if fmt == "obj" else 1))
    manifest = manifest[manifest["path"].str.endswith(f".{fmt}")]
    assert list(manifest["frame"]) == list(frames["frame"])
    assert list(manifest["frame_index"]) == list(range(vertices.shape[0]))
    assert set(manifest["source_array_path"]) == {f"{prefix}/vertices_mm"}
    for row in manifest.itertuples():
        mesh = trimesh.load(out / row.path, process=False, force="mesh")
        frame = vertices[row.frame_index]
        tolerance = 5.1e-5 if fmt == "obj" else 0  # OBJ keeps 4 decimals of a mm
        if fmt == "obj":
            # The file has every grid vertex; trimesh keeps those faces use.
            text = (out / row.path).read_text().splitlines()
            assert sum(line.startswith("v ") for line in text) == vertices.shape[1]
            assert sum(line.startswith("vt ") for line in text) == vertices.shape[1]
            assert len(mesh.vertices) == len(np.unique(faces))
            assert mesh.visual.uv.shape == (len(mesh.vertices), 2)
        else:
            assert len(mesh.vertices) == vertices.shape[1]
            np.testing.assert_array_equal(mesh.faces, faces)
        assert len(mesh.faces) == len(faces)
        # Corner by corner, whatever order the loader gives the vertices.
        np.testing.assert_allclose(mesh.vertices[mesh.faces], frame[faces], rtol=0,
                                   atol=tolerance)


def test_raw_meshes_as_ply_have_each_frames_vertex_count(parent, tmp_path):
    import trimesh
    out = tmp_path / "rawply"
    materialise(parent["url"], where="25", stage="raw", format="ply", out=out, progress=False)
    frames = Store.open(parent["url"]).table("frames").set_index(["sequence_id", "frame"])
    manifest = _check_manifest(out, int(Store.open(parent["url"]).sequences(all_of="25")
                                        ["n_frames"].sum()))
    for row in manifest.itertuples():
        mesh = trimesh.load(out / row.path, process=False, force="mesh")
        expected = frames.loc[(row.sequence_id, row.frame)]
        assert len(mesh.vertices) == expected["n_vertices"]
        assert len(mesh.faces) == expected["n_faces"]


# -- failure half-way ----------------------------------------------------------------

@pytest.mark.parametrize("fmt", ["store", "npz"])
def test_a_damaged_source_chunk_leaves_neither_out_nor_partial(parent, tmp_path, fmt):
    url = tmp_path / "damaged"
    shutil.copytree(parent["url"], url)
    store = Store.open(url)
    selection = store.sequences(all_of="25")
    last = selection.iloc[-1]["array_prefix"]  # the first sequence copies fine
    chunk = next((url / "zarr" / last / "texture" / "c").rglob("*"))
    while chunk.is_dir():
        chunk = next(chunk.iterdir())
    chunk.write_bytes(b"\x00garbage" * 64)
    out = tmp_path / "out"
    with pytest.raises(StoreError, match="texture"):
        materialise(store, where="25", stage="rasterised", format=fmt, out=out,
                    progress=False)
    assert not out.exists() and not _no_partials(out)


# -- the command line ------------------------------------------------------------------

def test_cli_materialise_prints_the_parent_link(parent, tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["materialise", str(parent["url"]), "--where", "25", "--subject", "Joe",
                 "--stage", "rasterised", "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "Joe/26+25" in printed and f"parent: {os.path.abspath(parent['url'])}" in printed
    assert list(Store.open(out).table("sequences")["sequence_id"]) == ["Joe/26+25"]
    assert main(["materialise", str(parent["url"]), "--stage", "raw", "--out", str(out),
                 "--quiet"]) == 1
    assert "already exists" in capsys.readouterr().err


# -- bounded memory ------------------------------------------------------------------------

def make_texture_store(url, n_sequences, n_frames, rows, cols, seed=0):
    """A store of AU12 sequences holding large raw textures (and no meshes)."""
    store = Store.create(url)
    combo = parse_facs("12")
    rng = np.random.default_rng(seed)
    sequences, frames, codes = [], [], []
    for k in range(n_sequences):
        subject, folder = f"S{k:02d}", "12"
        sequence_id = f"{subject}/{folder}"
        prefix = store.new_array_prefix(sequence_id, "raw", f"{k:016x}")
        group = store.begin_prefix(prefix, {"sequence_id": sequence_id, "step": "raw"})
        texture = store.create_array(group, "texture", (n_frames, rows, cols, 3), np.uint8,
                                     ("frame", "v", "u", "rgb"), chunks=(1, rows, cols, 3))
        for i in range(n_frames):  # a few grey levels: realistic decoded size, fast to write
            texture[i] = rng.integers(0, 4, (rows, cols, 3), dtype=np.uint8)
        store.put_arrays(prefix, {"frames": (np.arange(n_frames, dtype=np.int32), ("frame",), {})})
        store.finish_prefix(group)
        sequences.append(sequence_record(subject, folder, combo, frame_numbers=range(n_frames),
                                         array_prefix=prefix, content_hash=f"{k:064x}"))
        codes += au_code_rows(sequence_id, combo)
        frames += [{"sequence_id": sequence_id, "frame": i, "frame_index": i,
                    "obj_path": f"{sequence_id}/{i}.obj", "n_vertices": 0, "n_uvs": 0,
                    "n_faces": 0, "obj_sha256": "0" * 64, "is_peak": i == n_frames - 1}
                   for i in range(n_frames)]
    subjects = [{"subject_id": k, "subject": f"S{k:02d}", "n_sequences": 1,
                 "n_frames": n_frames} for k in range(n_sequences)]
    store.commit({"sequences": pd.DataFrame(sequences), "frames": pd.DataFrame(frames),
                  "au_codes": pd.DataFrame(codes), "subjects": pd.DataFrame(subjects)})
    return store


_PEAK_SCRIPT = """
import json, sys
from d3dfacs.materialise import materialise
from d3dfacs.store import Store
from d3dfacs.transforms.provenance import status

def kib(key):
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith(key))

store = Store.open(sys.argv[1])
status(store)  # imports every transform module: code, not data
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")  # resets the peak-RSS mark (VmHWM) to the current RSS
before = kib("VmHWM")
report = materialise(store, where="12", stage="raw", out=sys.argv[2], format=sys.argv[3],
                     progress=False)
print(json.dumps({"before_kib": before, "peak_kib": kib("VmHWM"), "files": report.files,
                  "arrays": report.arrays}))
"""


def _can_reset_peak_rss() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(not _can_reset_peak_rss(), reason="needs Linux /proc/self/clear_refs")
def test_memory_stays_bounded_for_a_subset_larger_than_the_cap(tmp_path):
    cap_mb = 48
    n_sequences, n_frames, rows, cols = 3, 72, 512, 640
    make_texture_store(tmp_path / "big", n_sequences, n_frames, rows, cols)
    per_array_mb = n_frames * rows * cols * 3 / 2**20
    total_mb = n_sequences * per_array_mb
    assert per_array_mb > cap_mb and total_mb > 200  # one whole texture would not fit
    for fmt in ("store", "npz"):
        out = tmp_path / f"out_{fmt}"
        result = subprocess.run([sys.executable, "-c", _PEAK_SCRIPT, str(tmp_path / "big"),
                                 str(out), fmt], capture_output=True, text=True, check=True)
        figures = json.loads(result.stdout.strip().splitlines()[-1])
        growth_mb = (figures["peak_kib"] - figures["before_kib"]) / 1024
        print(f"{fmt}: {total_mb:.0f} MB of textures, peak RSS growth {growth_mb:.1f} MB")
        assert growth_mb < cap_mb, (fmt, growth_mb)
        assert figures["arrays"] == 2 * n_sequences if fmt == "store" else figures["files"] == 3
    sub = Store.open(tmp_path / "out_store")
    source = Store.open(tmp_path / "big")
    prefix = source.table("sequences")["array_prefix"].iloc[-1]
    np.testing.assert_array_equal(sub.open_array(f"{prefix}/texture")[-1],
                                  source.open_array(f"{prefix}/texture")[-1])
    with np.load(tmp_path / "out_npz" / "S02" / "12.npz") as npz:
        assert npz["raw/texture"].shape == (n_frames, rows, cols, 3)
        np.testing.assert_array_equal(npz["raw/texture"][-1],
                                      source.open_array(f"{prefix}/texture")[-1])
