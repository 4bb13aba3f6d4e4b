"""Issue 26, item 1: the selection-wide outputs (a model's arrays, Procrustes'
``mean_mm`` and ``vertex_weight``) carry the crc32c codec like every other
stored array, and ``check --deep`` finds every flipped bit in them; arrays
of older stores without the codec are still decoded by ``check --deep``.

Before the fix: of the flips below none was detected, and most read back
silently wrong (a model loaded with other values)."""
from __future__ import annotations

import json
import random

import numpy as np
import pytest
import zarr

from d3dfacs.store.check import check_store
from d3dfacs.errors import StoreError
from d3dfacs.store import Store
from d3dfacs.transforms.build_model import open_model


@pytest.fixture(scope="module")
def reference(lk_model_store):
    """The session's 2 x 2 x 4-frame store through d3dfacs.testing.LK_MODEL_CHAIN
    (the cheapest chain to a model: LK's registration only)."""
    url = lk_model_store
    assert check_store(url, deep=True).ok
    return url


def _aggregate(path, step: str) -> str:
    derived = Store.open(path).table("derived")
    return derived[(derived["sequence_id"] == "*") & (derived["step"] == step)]["array_path"].iloc[0]


def _chunk_files(path, prefix: str) -> list:
    base = path / "zarr" / prefix
    objects = json.loads((base / "zarr.json").read_text())["attributes"]["objects"]
    return [base / key for key in objects if not key.endswith("zarr.json")]


@pytest.mark.slow
def test_model_and_procrustes_arrays_end_with_crc32c(reference):
    for step in ("procrustes_lk", "model_default"):
        base = reference / "zarr" / _aggregate(reference, step)
        metas = [json.loads(p.read_text()) for p in base.rglob("zarr.json")]
        arrays = [m for m in metas if m["node_type"] == "array"]
        assert len(arrays) >= 2
        assert all(m["codecs"][-1]["name"] == "crc32c" for m in arrays), step
        # Every chunk's CRC is recorded (the swap test of check --deep).
        recorded = json.loads((base / "zarr.json").read_text())["attributes"]["crc32c"]
        assert sorted(str(c.relative_to(base)) for c in _chunk_files(reference, str(
            base.relative_to(reference / "zarr")))) == sorted(recorded)


@pytest.mark.slow
def test_every_bit_flip_in_model_and_procrustes_chunks_is_detected(store_copy):
    """Main: 0 of these flips detected, most read back silently wrong."""
    rng = random.Random(26)
    chunks = [(step, c) for step in ("procrustes_lk", "model_default")
              for c in _chunk_files(store_copy, _aggregate(store_copy, step))]
    assert len(chunks) >= 16
    model_prefix = _aggregate(store_copy, "model_default")
    for step, chunk in chunks:
        original = chunk.read_bytes()
        for _ in range(3):
            data = bytearray(original)
            bit = rng.randrange(len(data) * 8)
            data[bit // 8] ^= 1 << (bit % 8)
            chunk.write_bytes(bytes(data))
            problems = check_store(store_copy, deep=True).problems
            relative = chunk.relative_to(store_copy).as_posix()
            assert [p.kind for p in problems] == ["unreadable_chunk"], (relative, bit)
            assert problems[0].path == relative, (problems[0].path, relative)
            # Reading it is an error, never silently wrong values.
            if step == "model_default":
                with pytest.raises(StoreError) as raised:
                    open_model(Store.open(store_copy), "default")
                message = str(raised.value)
                assert "\n" not in message and chunk.relative_to(
                    store_copy / "zarr" / model_prefix).as_posix() in message, message
            else:
                name = chunk.relative_to(store_copy / "zarr" / _aggregate(
                    store_copy, step)).as_posix().split("/c/")[0]
                with pytest.raises(ValueError, match="checksum"):
                    Store.open(store_copy).open_array(f"{_aggregate(store_copy, step)}/{name}")[...]
        chunk.write_bytes(original)
    assert check_store(store_copy, deep=True).ok


@pytest.mark.slow
def test_arrays_of_an_older_store_without_crc32c_are_decoded(store_copy):
    """An array written before its transform used crc32c (what procrustes and
    build_model wrote before issue 26): its chunks' last 4 bytes were recorded
    as if they were a CRC. check --deep decodes it (main: skipped it, OK)."""
    prefix = _aggregate(store_copy, "procrustes_lk")
    base = store_copy / "zarr" / prefix
    values = np.asarray(zarr.open_array(base / "mean_mm", mode="r")[...])
    old = zarr.create_array(zarr.storage.LocalStore(base), name="mean_mm", shape=values.shape,
                            dtype=values.dtype, chunks=values.shape, overwrite=True,
                            compressors=[zarr.codecs.ZstdCodec()],
                            dimension_names=("vertex", "xyz"), attributes={"units": "mm"})
    old[...] = values
    group = json.loads((base / "zarr.json").read_text())
    chunk = base / "mean_mm" / "c" / "0" / "0"
    group["attributes"]["crc32c"]["mean_mm/c/0/0"] = int.from_bytes(chunk.read_bytes()[-4:], "little")
    (base / "zarr.json").write_text(json.dumps(group))
    assert check_store(store_copy, deep=True).ok
    data = bytearray(chunk.read_bytes())
    data[0] ^= 0xFF  # the zstd frame's magic number: it no longer decodes
    chunk.write_bytes(bytes(data))
    problems = check_store(store_copy, deep=True).problems
    assert {p.kind for p in problems} == {"unreadable_chunk"}
    assert any(p.path == f"zarr/{prefix}/mean_mm" for p in problems), problems
