"""A streaming ``.npz`` writer: zarr (or numpy) arrays into a NumPy archive
block by block, never holding an array whole.

``numpy.savez`` needs every array in memory; a sequence's 3D images do not
fit. This writes the same archive (uncompressed members, ``.npy`` format 1.0
headers, Zip64 when large) one stored chunk row at a time.
"""
from __future__ import annotations

import zipfile
from typing import Any, Iterator, Sequence

import numpy as np

from ..errors import StoreError


def _leading_blocks(array, label: str) -> Iterator[np.ndarray]:
    """The array as consecutive C-order pieces along its first axis, one
    stored chunk (or shard) row at a time."""
    if array.ndim == 0:
        yield np.asarray(array[...])
        return
    stored = getattr(array, "shards", None) or getattr(array, "chunks", None) or array.shape
    step = max(1, int(stored[0]))
    for start in range(0, array.shape[0], step):
        try:
            block = np.ascontiguousarray(array[start:start + step])
        except Exception as error:  # a codec error of any kind: name the rows
            raise StoreError(f"{label}: rows {start}..{start + step - 1} cannot be read "
                             f"({type(error).__name__}: {error})") from None
        yield block


def write_npz_streaming(path: str, arrays: Sequence[tuple[str, Any]], bar=None) -> int:
    """Write zarr (or numpy) arrays into an ``.npz`` without loading any whole.

    Each member is a ``.npy`` (format 1.0 header) whose data are written
    block by block along the first axis; ``numpy.load`` reads the result as
    it reads ``numpy.savez`` output (uncompressed, Zip64 when large).

    Parameters
    ----------
    path : str
    arrays : list of (name, array)
        ``name`` may contain ``/``; arrays need ``shape``, ``dtype`` and
        slicing along axis 0 (``zarr.Array``, ``numpy.ndarray``).
    bar : tqdm, optional
        Updated with the bytes written.

    Returns
    -------
    int
        Array bytes written.
    """
    written = 0
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
        for name, array in arrays:
            header = {"descr": np.lib.format.dtype_to_descr(np.dtype(array.dtype)),
                      "fortran_order": False, "shape": tuple(int(s) for s in array.shape)}
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array_header_1_0(member, header)
                label = f"zarr/{array.path}" if hasattr(array, "path") else name
                for block in _leading_blocks(array, label):
                    member.write(block.tobytes())
                    written += block.nbytes
                    if bar is not None:
                        bar.update(block.nbytes)
    return written


__all__ = ["write_npz_streaming"]
