"""Data by name (xarray), CF units on every array, the catalogue's current view,
and portable arrays read by another Zarr implementation (tensorstore)."""
from __future__ import annotations

import glob
import hashlib
import json
import os
from pathlib import Path

import numpy as np
import pytest

import d3dfacs
from d3dfacs.errors import ParameterError
from d3dfacs.store import Store
from d3dfacs.names import DEFAULT_METHOD, STEP2_METHODS

SEQUENCE = "Joe/12+10"
#: The stages the pipeline_store fixture computes for every sequence (planted):
#: the demo's pipeline (Steps 3-6 with the default method), plus
#: register_global/sample_meshes with lk.
EXPECTED_STAGES = {"raw", "rasterise", *STEP2_METHODS,
                   f"global:{DEFAULT_METHOD}", "global:lk", f"meshes:{DEFAULT_METHOD}",
                   "meshes:lk", f"procrustes:{DEFAULT_METHOD}", "model:default"}
CF_UNITS = {"mm", "mm2", "s", "1", "px"}


def zarr_json(store, path: str) -> dict:
    return json.loads(Path(store.root, "zarr", path, "zarr.json").read_text())


def decoded_from_disk(store, path: str) -> np.ndarray:
    """A fixed-point array decoded from its int16 values and CF attributes,
    through zarr directly (not the Store API)."""
    import zarr
    stored = zarr.open_array(os.path.join(store.root, "zarr", path), mode="r")[...]
    attrs = zarr_json(store, path)["attributes"]
    assert stored.dtype == np.int16
    return (stored * attrs["scale_factor"] + attrs["add_offset"]).astype(np.float32)


def test_open_store_by_name_lists_stages_and_refuses_unknown_names(pipeline_store):
    store = d3dfacs.open_store(pipeline_store.url)
    sequence = store.sequence(SEQUENCE)
    assert set(sequence.stages) == EXPECTED_STAGES
    with pytest.raises(ParameterError, match="no stage 'meshes:aam_flow'.*rasterise"):
        sequence.stage("meshes:aam_flow")
    with pytest.raises(ParameterError, match="no sequence 'Joe/99'"):
        store.sequence("Joe/99")


def test_stage_as_xarray_has_coordinates_units_and_nan_outside_the_mask(pipeline_store):
    import dask.array as da
    store = pipeline_store
    sequence = store.sequence(SEQUENCE)
    ds = sequence.stage("rasterise")
    assert isinstance(ds["image3d"].data, da.Array)             # lazy
    frames = store.table("frames")
    frames = frames[frames["sequence_id"] == SEQUENCE].sort_values("frame_index")
    np.testing.assert_array_equal(ds["frame"], frames["frame"])
    np.testing.assert_allclose(ds["time_s"], (frames["frame"] - frames["frame"].iloc[0]) / 60.0)
    rows, cols = ds.sizes["v"], ds.sizes["u"]
    np.testing.assert_array_equal(ds["u"], np.arange(cols))
    np.testing.assert_allclose(ds["t"], 1 - (np.arange(rows) + 0.5) / rows)
    for name, variable in {**ds.data_vars, **ds.coords}.items():
        assert variable.attrs.get("units") in CF_UNITS, name
    assert ds["image3d"].attrs["units"] == "mm" and ds["time_s"].attrs["units"] == "s"

    # Oracle: the int16 values and the mask read with zarr, decoded by hand.
    import zarr
    prefix = sequence.prefixes["rasterise"]
    xyz = decoded_from_disk(store, f"{prefix}/image3d")
    mask = zarr.open_array(os.path.join(store.root, "zarr", prefix, "mask"), mode="r")[...]
    image = ds["image3d"].values
    np.testing.assert_array_equal(np.isnan(image[..., 2]), ~mask)
    np.testing.assert_array_equal(image[mask], xyz[mask])
    mean_z = float(ds["image3d"].sel(xyz="z").mean())
    assert mean_z == pytest.approx(float(xyz[..., 2][mask].mean()), rel=1e-6)
    assert float(xyz[..., 2].mean()) < mean_z - 1.0   # zeros would have pulled it down

    lk = sequence.stage("lk")
    from d3dfacs.synth import LANDMARK_NAMES
    assert list(lk["landmark"].values) == list(LANDMARK_NAMES)
    np.testing.assert_array_equal(
        lk["landmarks"].values, store.open_array(f"{sequence.prefixes['lk']}/landmarks")[...])
    raw = sequence.stage("raw")
    np.testing.assert_array_equal(raw["texture"].isel(frame=3).values,
                                  store.open_array(f"{sequence.prefixes['raw']}/texture")[3])


def test_every_array_in_the_store_has_cf_units(pipeline_store):
    """Read from the zarr.json files themselves, every array of every prefix."""
    found = 0
    for path in glob.glob(os.path.join(pipeline_store.root, "zarr", "**", "zarr.json"),
                          recursive=True):
        meta = json.loads(Path(path).read_text())
        if meta.get("node_type") != "array":
            continue
        found += 1
        assert meta["attributes"].get("units") in CF_UNITS, (path, meta["attributes"])
    assert found > 200


def test_tensorstore_reads_texture_3d_image_and_mesh_with_the_same_values(pipeline_store):
    ts = pytest.importorskip("tensorstore")
    store = pipeline_store
    sequence = store.sequence(SEQUENCE)
    paths = {"texture": f"{sequence.prefixes['raw']}/texture",
             "image3d": f"{sequence.prefixes['rasterise']}/image3d",
             "mesh": f"{sequence.prefixes[f'meshes:{DEFAULT_METHOD}']}/vertices_mm",
             "faces": f"{sequence.prefixes['raw']}/faces_v"}
    for label, path in paths.items():
        array = ts.open({"driver": "zarr3", "kvstore": {
            "driver": "file", "path": os.path.join(store.root, "zarr", path)}},
            read=True).result()
        values = array.read().result()
        expected = store.open_array(path)[...]
        if label == "image3d":
            attrs = zarr_json(store, path)["attributes"]
            assert values.dtype == np.int16
            values = (values * attrs["scale_factor"] + attrs["add_offset"]).astype(np.float32)
            # CF decoding by tensorstore's reader equals the store's, to within 1 float32 ulp.
            np.testing.assert_array_max_ulp(values, expected, maxulp=1)
        else:
            np.testing.assert_array_equal(values, expected)
    # Every codec of every array is a Zarr v3 specification codec.
    for path in glob.glob(os.path.join(store.root, "zarr", "**", "zarr.json"), recursive=True):
        meta = json.loads(Path(path).read_text())
        if meta.get("node_type") == "array":
            assert {c["name"] for c in meta["codecs"]} <= {"bytes", "blosc", "transpose",
                                                           "zstd", "gzip", "crc32c",
                                                           "sharding_indexed"}, path


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def test_current_view_is_what_plain_tools_read_and_heals_after_an_interrupted_publish(
        tiny_corpus, tmp_path):
    import duckdb
    import pandas as pd
    import pyarrow.parquet as pq
    from d3dfacs.ingest.ingest_raw import ingest
    url = tmp_path / "store"
    ingest(tiny_corpus, url, workers=1, progress=False, batch_size=2)
    store = Store.open(url, mode="r+")
    n = len(store.table("sequences"))
    catalog = url / "catalog"
    # A plain glob over the versions sees superseded rows; the current view does not.
    globbed = duckdb.sql(f"SELECT count(*) FROM read_parquet('{catalog}/v*/sequences.parquet')")
    assert globbed.fetchall()[0][0] > n
    current = catalog / "current"
    assert duckdb.sql(f"SELECT count(*) FROM '{current}/sequences.parquet'").fetchall()[0][0] == n
    assert pd.read_parquet(current / "frames.parquet").equals(store.table("frames"))
    assert pq.read_table(current / "au_codes.parquet").equals(store.arrow_table("au_codes"))
    manifest = json.loads((current / "MANIFEST.json").read_text())
    assert manifest == json.loads((catalog / "CURRENT").read_text())
    for name, entry in manifest["tables"].items():
        assert sha256(current / f"{name}.parquet") == entry["sha256"], name

    # A publish killed half-way: an old table file and no MANIFEST.json.
    old = sorted(catalog.glob("v*/sequences.parquet"))[0]
    (current / "sequences.parquet").write_bytes(old.read_bytes())
    (current / "MANIFEST.json").unlink()
    store.commit({"ingest_errors": store.arrow_table("ingest_errors")}, message="touch")
    manifest = json.loads((current / "MANIFEST.json").read_text())
    assert manifest["version"] == store.catalog_version
    for name, entry in manifest["tables"].items():
        assert sha256(current / f"{name}.parquet") == entry["sha256"], name
    assert Store.open(url).history()["version"].max() == store.catalog_version


def test_readme_notebook_example_runs(pipeline_store, monkeypatch):
    """The README's Python example, verbatim but for the store's path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    start = text.index("The same data from Python")
    block = text[text.index("```python\n", start) + 10:]
    block = block[:block.index("```")]
    assert "store.sequence(" in block and ".stage(" in block
    namespace: dict = {}
    exec(block.replace('"d3dfacs-demo/store"', repr(str(pipeline_store.url))), namespace)
    z = namespace["z"]
    assert z.dims == ("v", "u") and z.attrs["units"] == "mm"
    assert np.isnan(z.values).any() and np.isfinite(z.values).any()
    plt.close("all")
