"""The transform framework and Step 1 (rasterise) on an ingested tiny corpus."""
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from d3dfacs.cli import main
from d3dfacs.errors import ParameterError
from d3dfacs.geometry.image3d import image3d_error_bound_mm, mesh_to_image3d
from d3dfacs.ingest.ingest_raw import ingest
from d3dfacs.geometry.raster import FIXED_POINT_MISSING_CODE, fixed_point_int16
from d3dfacs.store import Store
from d3dfacs.transforms import get_transform, run
from d3dfacs.transforms.provenance import lineage, status
from d3dfacs.transforms.rasterise import _frame_mesh


@pytest.fixture(scope="module")
def ingested(tiny_corpus, tmp_path_factory):
    url = tmp_path_factory.mktemp("transforms") / "store"
    ingest(tiny_corpus, url, with_groundtruth=True, workers=1, progress=False)
    return url


@pytest.fixture
def store(ingested, tmp_path):
    copy = tmp_path / "store"
    shutil.copytree(ingested, copy)
    return Store.open(copy, mode="r+")


def _outputs(store, step="rasterise", names=("image3d", "mask")):
    derived = store.table("derived")
    done = derived[(derived["step"] == step) & (derived["status"] == "done")]
    return {row.sequence_id: {n: store.open_array(f"{row.array_path}/{n}")[...] for n in names}
            for row in done.itertuples()}


def _assert_same_outputs(a, b):
    assert sorted(a) == sorted(b)
    for sequence_id in a:
        for name in a[sequence_id]:
            np.testing.assert_array_equal(a[sequence_id][name], b[sequence_id][name],
                                          err_msg=f"{sequence_id} {name}")


def test_bad_parameters_fail_before_any_work(store):
    with pytest.raises(ParameterError, match="precision_mm"):
        run(store, "rasterise", params={"precision_mm": -1}, executor="serial", progress=False)
    with pytest.raises(ParameterError, match="unknown parameter"):
        run(store, "rasterise", params={"precison_mm": 0.01}, executor="serial", progress=False)
    with pytest.raises(ParameterError, match="not a valid float"):
        get_transform("rasterise").resolve_params({"precision_mm": "fine"})
    assert len(store.refresh().table("derived")) == 0


@pytest.mark.slow
def test_rasterise_stores_the_3d_image_within_the_encoding_bound(store):
    report = run(store, "rasterise", executor="serial", progress=False)
    sequences = store.table("sequences")
    assert sorted(report.computed) == sorted(sequences["sequence_id"])
    assert report.frames == int(sequences["n_frames"].sum())
    bound = image3d_error_bound_mm(0.01)
    derived = store.refresh().table("derived").set_index("sequence_id")
    for sequence in sequences.itertuples():
        prefix = derived.loc[sequence.sequence_id, "array_path"]
        image3d = store.open_array(f"{prefix}/image3d")
        mask = store.open_array(f"{prefix}/mask")
        texture = store.open_array(f"{sequence.array_prefix}/texture")
        assert image3d.shape == texture.shape[:3] + (3,)
        assert tuple(image3d.metadata.dimension_names) == ("frame", "v", "u", "xyz")
        assert image3d.attrs["fingerprint"] == derived.loc[sequence.sequence_id, "fingerprint"]

        class Inputs:  # the raw arrays as the transform sees them
            def array(self, step, name):
                return store.open_array(f"{sequence.array_prefix}/{name}")
        for index in (0, sequence.n_frames - 1):
            expected = mesh_to_image3d(*_frame_mesh(Inputs(), index), texture.shape[1:3])
            np.testing.assert_array_equal(mask[index], expected.mask)
            error = np.abs(image3d[index][expected.mask] - expected.xyz_mm[expected.mask])
            assert error.max() <= bound
            # The stored codes are the float path's, bit for bit (the
            # transform encodes inside its kernel; issue 15).
            codes = fixed_point_int16(expected.xyz_mm, 0.0, 1 / 0.01)
            codes[~expected.mask] = FIXED_POINT_MISSING_CODE  # uncovered: the CF _FillValue
            np.testing.assert_array_equal(image3d.array[index], codes)
            counts = [store.open_array(f"{prefix}/{name}")[index] for name in
                      ("degenerate_faces", "flipped_faces", "coverage")]
            assert counts == [expected.n_degenerate_faces, expected.n_flipped_faces,
                              np.float32(expected.coverage)]
            # the face covers a good part of the UV map
            assert 0.2 < expected.mask.mean() < 0.95


@pytest.mark.slow
def test_rerun_skips_param_change_recomputes_reingest_recomputes_one(store, tiny_corpus, tmp_path):
    first = run(store, "rasterise", executor="serial", progress=False)
    n = len(first.computed)
    again = run(store, "rasterise", executor="serial", progress=False)
    assert (len(again.computed), len(again.up_to_date)) == (0, n)
    changed = run(store, "rasterise", params={"precision_mm": 0.02}, executor="serial",
                  progress=False)
    assert len(changed.computed) == n
    state = status(store.refresh(), steps=["rasterise"])
    assert set(state["state"]) == {"done"}

    # re-ingest one sequence whose source changed: only it goes stale
    raw = tmp_path / "raw"
    shutil.copytree(tiny_corpus, raw)
    target = sorted(p for p in raw.glob("*/*") if p.is_dir() and p.parent.name != "annotations"
                    and p.parent.name != "groundtruth")[0]
    obj = sorted(target.glob("*.obj"))[0]
    text = obj.read_text().splitlines()
    first_v = next(i for i, line in enumerate(text) if line.startswith("v "))
    x, y, z = map(float, text[first_v].split()[1:4])
    text[first_v] = f"v {x + 0.5:.4f} {y:.4f} {z:.4f}"
    obj.write_text("\n".join(text) + "\n")
    ingest(raw, store.url, with_groundtruth=True, workers=1, progress=False)
    store = store.refresh()
    changed_id = f"{target.parent.name}/{target.name}"
    state = status(store, steps=["rasterise"]).set_index("sequence_id")
    assert state.loc[changed_id, "state"] == "stale"
    assert (state["state"] == "done").sum() == n - 1
    rerun = run(store, "rasterise", params={"precision_mm": 0.02}, executor="serial",
                progress=False)
    assert rerun.computed == [changed_id]


def test_a_failing_sequence_is_recorded_and_the_others_finish(store):
    sequences = store.table("sequences").sort_values("sequence_id")
    broken = sequences.iloc[0]
    vertices = Path(store.url) / "zarr" / broken["array_prefix"] / "vertices_mm" / "zarr.json"
    vertices.unlink()
    report = run(store, "rasterise", executor="serial", progress=False)
    assert list(report.failed) == [broken["sequence_id"]]
    assert len(report.computed) == len(sequences) - 1
    state = status(store.refresh(), steps=["rasterise"]).set_index("sequence_id")
    assert state.loc[broken["sequence_id"], "state"] == "failed"
    assert "vertices_mm" in state.loc[broken["sequence_id"], "detail"]
    assert (state["state"] == "done").sum() == len(sequences) - 1


def _cli(*args, env=None):
    return [sys.executable, "-m", "d3dfacs.cli", *map(str, args)]


@pytest.mark.slow
def test_a_killed_run_leaves_nothing_half_visible_and_resumes_identically(store, ingested, tmp_path):
    reference = Store.open(shutil.copytree(ingested, tmp_path / "reference"), mode="r+")
    run(reference, "rasterise", executor="serial", progress=False)
    expected = _outputs(reference.refresh())

    env = {**os.environ, "D3DFACS_TASK_DELAY_S": "0.6"}
    process = subprocess.Popen(_cli("run", store.url, "rasterise", "--serial", "--quiet",
                                    "--commit-every", "0"), env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    done = 0
    while time.monotonic() < deadline and process.poll() is None:
        done = (store.refresh().table("derived")["status"] == "done").sum()
        if done >= 1:
            break
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    assert 1 <= done < len(expected), "the kill must land mid-run"

    partial = Store.open(store.url, mode="r+")
    visible = _outputs(partial)
    assert 1 <= len(visible) < len(expected)
    for row in partial.table("derived").itertuples():
        assert partial.prefix_is_complete(row.array_path)
    _assert_same_outputs(visible, {k: expected[k] for k in visible})

    resumed = run(partial, "rasterise", executor="serial", progress=False)
    assert len(resumed.up_to_date) == len(visible)
    _assert_same_outputs(_outputs(partial.refresh()), expected)


@pytest.mark.slow
def test_executors_give_bit_identical_outputs(store, ingested, tmp_path):
    run(store, "rasterise", executor="serial", progress=False)
    serial = _outputs(store.refresh())
    for label, kwargs in (("process", dict(executor="process", workers=2)),
                          ("dask", dict(dask_local=2))):
        other = Store.open(shutil.copytree(ingested, tmp_path / label), mode="r+")
        report = run(other, "rasterise", progress=False, **kwargs)
        assert not report.failed, report.failed
        _assert_same_outputs(serial, _outputs(other.refresh()))
        fingerprints = other.table("derived").set_index("sequence_id")["fingerprint"]
        assert fingerprints.equals(store.table("derived").set_index("sequence_id")["fingerprint"]
                                   .loc[fingerprints.index])


@pytest.mark.slow
def test_status_and_lineage_commands(store, tiny_corpus, capsys):
    run(store, "rasterise", executor="serial", progress=False)
    derived = store.refresh().table("derived")
    path = derived.iloc[0]["array_path"] + "/image3d"
    chain = lineage(store, path)
    assert [entry["step"] for entry in chain] == ["rasterise", "raw"]
    files = chain[-1]["files"]
    assert len(files) == store.table("sequences").set_index("sequence_id").loc[
        derived.iloc[0]["sequence_id"], "n_frames"]
    assert all((tiny_corpus / f["obj_path"]).exists() for f in files)

    assert main(["status", store.url]) == 0
    out = capsys.readouterr().out
    assert "rasterise" in out and "done" in out
    assert main(["lineage", store.url, path]) == 0
    out = capsys.readouterr().out
    assert "rasterise" in out and "raw" in out and ".obj" in out
