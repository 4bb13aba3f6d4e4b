"""Chunking and the codec chain of every array the store writes, in one place.

Every chain ends with zarr v3's standard ``crc32c`` codec: it appends the
CRC-32C (Castagnoli) of the encoded chunk as 4 little-endian bytes, and
zarr verifies it on every read. A CRC detects every single-bit error (and
every burst up to 32 bits) with certainty, so a flipped bit in a stored
chunk is an error on read, never silently wrong data. Swapped or replayed
chunks carry valid CRCs; :mod:`d3dfacs.store.arrays` therefore records each
chunk's CRC in its prefix's inventory at write time, which ``check --deep``
compares key by key. Cost: ``benchmarks/bench_checksums.py``.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import zarr

#: Array compression, chosen by ``benchmarks/bench_ingest.py`` (numbers in
#: ``schemas/store.md``): blosc-zstd with bit-shuffle stores photo-like
#: textures 1.35x and mesh floats 1.45x smaller, where plain zstd-3 gets
#: 1.19x/1.11x and blosc-lz4 1.00x/1.32x. Level 1, not 3 (issue 15): on
#: paper-size synthetic frames level 3 cost 30.6 ms of CPU per texture frame
#: for 1.73 MB, level 1 15.5 ms for 1.79 MB (+3.5%), a sixth of ingest's
#: CPU; the stored values are the same (lossless either way). In 256 KiB
#: blocks, not blosc's automatic (smaller) ones: about 5% smaller and read
#: ~1.7x faster, which every view of a registration pays; 1 MiB blocks read
#: no faster and need more memory per concurrent chunk write (rows
#: ``blosc-zstd1-bitshuffle-256k``/``-1m`` of ``benchmarks/bench_ingest.py``).
TEXTURE_CODEC = {"cname": "zstd", "clevel": 1, "shuffle": "bitshuffle", "blocksize": 1 << 18}
MESH_CODEC = {"cname": "zstd", "clevel": 1, "shuffle": "bitshuffle"}
TARGET_CHUNK_BYTES = 1 << 20
CRC_BYTES = 4


def default_chunks(shape: Sequence[int], dtype: np.dtype) -> tuple[int, ...]:
    """Chunk shape of the store's arrays: whole rows of the leading axis.

    A chunk holds as many leading-axis rows (frames, vertices, faces) as fit
    in :data:`TARGET_CHUNK_BYTES` (~1 MiB), at least one, all of the other
    axes. A 1024x1280 texture frame (3.9 MB) is thus one chunk, a 30K-vertex
    float32 frame ~3 chunks' worth of 87K rows, a head-pose array one chunk.
    """
    shape = tuple(int(s) for s in shape)
    if not shape:
        return ()
    row_bytes = int(np.dtype(dtype).itemsize * int(np.prod(shape[1:], dtype=np.int64)))
    rows = max(1, TARGET_CHUNK_BYTES // max(1, row_bytes))
    return (max(1, min(shape[0], rows)),) + tuple(max(1, s) for s in shape[1:])


def with_checksum(compressors) -> list:
    """``compressors`` (a codec, a list or None) with ``crc32c`` appended last
    (unless it already ends with it)."""
    if compressors is None:
        chain = []
    elif isinstance(compressors, (list, tuple)):
        chain = list(compressors)
    else:
        chain = [compressors]
    if not chain or not isinstance(chain[-1], zarr.codecs.Crc32cCodec):
        chain.append(zarr.codecs.Crc32cCodec())
    return chain


def default_compressor(dtype: np.dtype, dimension_names: Sequence[str]) -> list:
    """Zarr v3 bytes-to-bytes codecs of a raw array (see :data:`TEXTURE_CODEC`)."""
    spec = TEXTURE_CODEC if "rgb" in tuple(dimension_names or ()) else MESH_CODEC
    return with_checksum(zarr.codecs.BloscCodec(**spec))


def ends_with_crc32c(metadata: "bytes | str | dict") -> bool:
    """Whether an array's ``zarr.json`` (bytes, text or parsed) ends its
    codec chain with ``crc32c`` (its chunks then end with their CRC)."""
    import json
    try:
        meta = metadata if isinstance(metadata, dict) else json.loads(metadata)
        codecs = meta.get("codecs") or []
    except (ValueError, UnicodeDecodeError, AttributeError, TypeError):
        return False
    if meta.get("node_type") != "array" or not isinstance(codecs, list) or not codecs:
        return False
    last = codecs[-1]
    return isinstance(last, dict) and last.get("name") == "crc32c"


def chunk_crc(data: bytes) -> int | None:
    """The CRC a checksummed chunk carries (its last 4 bytes), or None if short."""
    if len(data) < CRC_BYTES:
        return None
    return int.from_bytes(data[-CRC_BYTES:], "little")


def crc_matches(data: bytes) -> bool:
    """Whether a checksummed chunk's bytes agree with the CRC they end with."""
    import google_crc32c  # what zarr's crc32c codec computes with
    return len(data) >= CRC_BYTES and google_crc32c.value(bytes(data[:-CRC_BYTES])) == chunk_crc(data)
