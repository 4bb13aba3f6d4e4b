"""read_frame: one frame decoded in the calling thread, against zarr's own read."""
from __future__ import annotations

import re

import numpy as np
import pytest
import zarr

from d3dfacs.errors import StoreError
from d3dfacs.geometry.image3d import image3d_array_kwargs, mask_array_kwargs
from d3dfacs.store.chunk_read import _plan, read_frame
from d3dfacs.store.codecs import default_compressor, with_checksum
from d3dfacs.transforms._register import _field_kwargs

SHAPE = (24, 40)


def _checksummed(kwargs: dict) -> dict:
    """``kwargs`` with the crc32c codec the store's writers append."""
    return {**kwargs, "compressors": with_checksum(kwargs["compressors"])}


def _arrays(root):
    """One array per codec chain the store writes frames with, 3 frames each."""
    rng = np.random.default_rng(0)
    rows, cols = SHAPE
    image3d = _checksummed(image3d_array_kwargs(0.01, SHAPE))
    image3d.pop("attributes", None)
    made = {
        "texture": (zarr.create_array(
            f"{root}/texture", shape=(3, rows, cols, 3), dtype="uint8", chunks=(1, rows, cols, 3),
            compressors=default_compressor(np.uint8, ("frame", "v", "u", "rgb"))),
            rng.integers(0, 256, (3, rows, cols, 3), dtype=np.uint8)),
        "mask": (zarr.create_array(f"{root}/mask", shape=(3, rows, cols), dtype="bool",
                                   **_checksummed(mask_array_kwargs(SHAPE))),
                 rng.random((3, rows, cols)) < 0.6),
        # planar: the transpose codec, whose decoded planes must come back interleaved
        "image3d": (zarr.create_array(f"{root}/image3d", shape=(3, rows, cols, 3), **image3d),
                    rng.integers(-30000, 30000, (3, rows, cols, 3), dtype=np.int16)),
        "residual": (zarr.create_array(f"{root}/residual", shape=(3, 2, rows, cols), dtype="int16",
                                       **_checksummed(_field_kwargs((3, 2, rows, cols), {}))),
                     np.where(rng.random((3, 2, rows, cols)) < 0.05,
                              rng.integers(-500, 500, (3, 2, rows, cols)), 0).astype(np.int16)),
    }
    for array, values in made.values():
        array[...] = values
    return made


def test_read_frame_equals_zarr_for_every_codec_chain(tmp_path):
    for name, (array, values) in _arrays(tmp_path).items():
        assert _plan(array) is not None, name  # read here, not by zarr
        with pytest.raises(IndexError):
            read_frame(array, array.shape[0])
        for i in range(array.shape[0]):
            frame = read_frame(array, i)
            assert frame.dtype == array.dtype and frame.shape == array.shape[1:], name
            assert frame.flags.c_contiguous, name
            np.testing.assert_array_equal(frame, values[i], err_msg=name)
            np.testing.assert_array_equal(frame, array[i], err_msg=name)
        np.testing.assert_array_equal(read_frame(array, -1), values[-1], err_msg=name)


def test_a_chunk_never_written_reads_as_the_fill_value(tmp_path):
    array = zarr.create_array(f"{tmp_path}/a", shape=(3, 4, 5), dtype="int16",
                              chunks=(1, 4, 5), fill_value=7)
    array[1] = np.arange(20, dtype=np.int16).reshape(4, 5)
    assert not (tmp_path / "a" / "c" / "0").exists()  # zarr wrote frame 1 only
    np.testing.assert_array_equal(read_frame(array, 0), np.full((4, 5), 7, np.int16))
    np.testing.assert_array_equal(read_frame(array, 0), array[0])
    np.testing.assert_array_equal(read_frame(array, 1), array[1])


def test_a_corrupted_chunk_is_an_error_naming_its_file(tmp_path):
    array, _ = _arrays(tmp_path)["texture"]
    chunk = tmp_path / "texture" / "c" / "1" / "0" / "0" / "0"
    data = bytearray(chunk.read_bytes())
    data[len(data) // 2] ^= 0x10  # one flipped bit inside the compressed bytes
    chunk.write_bytes(bytes(data))
    with pytest.raises(ValueError):
        array[1]  # zarr's own read refuses it too (its crc32c codec)
    with pytest.raises(StoreError, match=re.escape(str(chunk)) + ".*checksum"):
        read_frame(array, 1)
    read_frame(array, 0)  # the other frames still read


def test_what_it_does_not_handle_is_read_by_zarr(tmp_path):
    values = np.arange(4 * 3 * 5, dtype=np.float32).reshape(4, 3, 5)
    several = zarr.create_array(f"{tmp_path}/b", shape=values.shape, dtype="float32",
                                chunks=(2, 3, 5))  # two frames a chunk
    memory = zarr.create_array(zarr.storage.MemoryStore(), shape=values.shape,
                               dtype="float32", chunks=(1, 3, 5))
    sharded = zarr.create_array(f"{tmp_path}/s", shape=values.shape, dtype="float32",
                                shards=(1, 3, 5), chunks=(1, 3, 5))  # a shard per frame
    for array in (several, memory, sharded):
        array[...] = values
        for i in range(4):
            np.testing.assert_array_equal(read_frame(array, i), values[i])
    np.testing.assert_array_equal(read_frame(sharded, -1), values[-1])
    with pytest.raises(IndexError):
        read_frame(sharded, 4)
    np.testing.assert_array_equal(read_frame(values, 2), values[2])  # not zarr at all


def test_byte_order_and_dtype_are_the_arrays(tmp_path):
    """A big-endian chunk (planar, so interleaved on read) and planar int64
    come back in the array's dtype, as zarr returns them."""
    from zarr.codecs import BytesCodec, TransposeCodec
    rng = np.random.default_rng(1)
    for dtype, endian in (("int16", "big"), ("int64", "little"), ("float32", "big")):
        values = rng.integers(-2**14, 2**14, (2, 4, 6, 3)).astype(dtype)
        array = zarr.create_array(f"{tmp_path}/{dtype}-{endian}", shape=values.shape,
                                  dtype=dtype, chunks=(1, 4, 6, 3),
                                  filters=[TransposeCodec(order=(0, 3, 1, 2))],
                                  serializer=BytesCodec(endian=endian))
        array[...] = values
        assert _plan(array) is not None
        for i in range(2):
            frame = read_frame(array, i)
            assert frame.dtype == array[i].dtype == array.dtype, (dtype, endian)
            np.testing.assert_array_equal(frame, values[i])


def test_other_keys_go_to_zarr(tmp_path):
    array, values = _arrays(tmp_path)["texture"]
    np.testing.assert_array_equal(read_frame(array, slice(0, 2)), values[:2])
    np.testing.assert_array_equal(read_frame(array, np.int64(2)), values[2])
