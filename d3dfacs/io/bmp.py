"""Windows BMP texture maps (uncompressed 24- and 32-bit)."""
from __future__ import annotations

import os
import struct

import numpy as np

_FILE_HEADER = struct.Struct("<2sIHHI")
_INFO_HEADER = struct.Struct("<IiiHHIIiiII")


def write_bmp(path: str | os.PathLike, rgb: np.ndarray) -> None:
    """Write an RGB image as a 24-bit bottom-up BMP.

    Parameters
    ----------
    path : path-like
    rgb : (height, width, 3) uint8 array
        Row 0 is the top of the image.
    """
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError("rgb must be a (height, width, 3) uint8 array")
    height, width = rgb.shape[:2]
    row_bytes = (width * 3 + 3) & ~3
    pixels = np.zeros((height, row_bytes), dtype=np.uint8)
    pixels[:, : width * 3] = rgb[::-1, :, ::-1].reshape(height, width * 3)
    offset = _FILE_HEADER.size + _INFO_HEADER.size
    size = offset + pixels.nbytes
    with open(path, "wb") as f:
        f.write(_FILE_HEADER.pack(b"BM", size, 0, 0, offset))
        f.write(_INFO_HEADER.pack(_INFO_HEADER.size, width, height, 1, 24, 0,
                                  pixels.nbytes, 2835, 2835, 0, 0))
        f.write(pixels.tobytes())
