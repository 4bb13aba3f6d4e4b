"""One frame of a one-frame-per-chunk array, read and decoded in this thread.

Why not ``array[i]``: zarr 3.1 sends every read through its event-loop
thread, and each blosc decode through ``asyncio.to_thread``; that round
trip costs ~1.3 ms of CPU per read whatever the chunk's size
(``benchmarks/bench_views.py``, "chunk reads" lines), and a view of a
registration reads 4-5 chunks a frame. Here the chunk's file is read and
decoded by the array's own zarr codecs, through the synchronous
``_decode_sync`` that zarr's pipeline runs on its worker threads: the same
bytes, checksum test and values as ``array[i]`` (tested against it). Later
zarr releases add such a synchronous path themselves (zarr-python #3725,
#3885); until this package can require one, this is it.

Only where it applies: a local ``zarr.storage.LocalStore`` array of two or
more dimensions whose chunks are whole frames, no sharding, read at an
integer frame; anything else is read by zarr.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import zarr

from ..errors import StoreError


def _plan(array: zarr.Array):
    """``(folder, (codec, spec) in decoding order, buffer prototype)`` of a
    frame-chunked local array, or None where zarr must read it."""
    # Kept on the array object (the Store caches those per path): worked out
    # once, not per frame; again if its metadata changed (a resize).
    # zarr.Array is a frozen dataclass, hence __dict__.
    kept = array.__dict__.get("_d3dfacs_chunk_plan")
    if kept is not None and kept[0] is array.metadata:
        return kept[1]
    plan = None
    try:
        from zarr.codecs import ShardingCodec
        from zarr.core.buffer import default_buffer_prototype
        meta, store = array.metadata, array.store_path.store
        codecs = tuple(meta.codecs)
        if isinstance(store, zarr.storage.LocalStore) and meta.zarr_format == 3 and \
                array.ndim >= 2 and tuple(array.chunks) == (1,) + tuple(array.shape[1:]) and \
                not any(isinstance(c, ShardingCodec) for c in codecs) and \
                all(hasattr(c, "_decode_sync") for c in codecs):
            prototype = default_buffer_prototype()
            spec = meta.get_chunk_spec((0,) * array.ndim, array.config, prototype)
            steps = []
            for codec in codecs:  # each codec decodes with the spec it was encoded under
                steps.append((codec, spec))
                spec = codec.resolve_metadata(spec)  # as zarr's pipeline resolves them
            plan = (Path(store.root) / array.store_path.path, tuple(reversed(steps)), prototype)
    except (AttributeError, TypeError, ValueError, ImportError):
        plan = None  # another zarr: its own read path
    array.__dict__["_d3dfacs_chunk_plan"] = (array.metadata, plan)
    return plan


def read_frame(array, index: int) -> np.ndarray:
    """``array[index]`` (``index`` an integer frame, ``0 <= index <
    len(array)``), decoded in the calling thread where :mod:`this module
    <.chunk_read>` applies; any other array (or index) is read by
    ``array[index]``. Same values, dtype and shape as ``array[index]``; the
    result may be read-only (the decoded buffer itself, where no copy was
    needed): copy it to write.

    Raises
    ------
    StoreError
        The chunk's file fails its checksum or does not decode (naming it).
    """
    plan = _plan(array) if isinstance(array, zarr.Array) else None
    if plan is None or isinstance(index, (bool, np.bool_)) or \
            not isinstance(index, (int, np.integer)) or not 0 <= index < array.shape[0]:
        return np.asarray(array[index])
    folder, steps, prototype = plan
    key = array.metadata.encode_chunk_key((int(index),) + (0,) * (array.ndim - 1))
    path = folder / key
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        # Never written (all fill value), or deleted: zarr's read asks the
        # store, which judges by the prefix's inventory (store.arrays).
        return np.asarray(array[index])
    value = prototype.buffer.from_bytes(data)
    try:
        for codec, spec in steps:
            value = codec._decode_sync(value, spec)
    except (ValueError, RuntimeError, TypeError) as error:
        raise StoreError(f"{path}: {error}") from None
    frame = value.as_numpy_array()[0]
    if frame.dtype != array.dtype:  # a codec's byte order other than the array's
        frame = frame.astype(array.dtype)
    return _contiguous(frame)


#: What ``cv2.merge`` keeps as it is (native byte order; no int64, complex, ...).
_MERGED = tuple(np.dtype(t) for t in ("u1", "i1", "u2", "i2", "i4", "f4", "f8"))


def _contiguous(frame: np.ndarray) -> np.ndarray:
    """``frame`` C-contiguous, as zarr returns it: a planar chunk (a
    ``transpose`` codec's channels-first planes) interleaved by
    ``cv2.merge``, ~4x faster than NumPy's strided copy of 1024x1280x3."""
    if frame.flags.c_contiguous:
        return frame
    planes = np.moveaxis(frame, -1, 0)
    if frame.ndim == 3 and frame.shape[2] <= 4 and planes.flags.c_contiguous and \
            frame.dtype in _MERGED:
        import cv2
        return cv2.merge(list(planes)).reshape(frame.shape)
    return np.ascontiguousarray(frame)


def read_array(array: zarr.Array, where: str | None = None) -> np.ndarray:
    """``array[...]``, with a chunk that fails its CRC-32C or does not decode
    reported as a :class:`StoreError` naming its file (``where``, default the
    array's store path, then the chunk key), never as zarr's bare codec error."""
    try:
        return np.asarray(array[...])
    except (ValueError, RuntimeError, TypeError) as error:
        key = _bad_chunk(array)
        place = where or str(array.store_path)
        raise StoreError(f"{place}/{key or ''}".rstrip("/") + f": chunk does not decode or "
                         f"fails its checksum ({error})") from None


def _bad_chunk(array: zarr.Array) -> str | None:
    """The key of the first chunk of ``array`` that does not read, if one is found."""
    import itertools
    grid = [range(-(-s // c)) for s, c in zip(array.shape, array.chunks)]
    for coords in itertools.product(*grid):
        region = tuple(slice(i * c, (i + 1) * c) for i, c in zip(coords, array.chunks))
        try:
            array[region] if region else array[...]
        except (ValueError, RuntimeError, TypeError):
            return array.metadata.encode_chunk_key(coords)
    return None
