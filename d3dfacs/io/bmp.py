"""Windows BMP texture maps (uncompressed 24- and 32-bit).

The reader checks the whole header against the file size before it
allocates anything, then converts BGR(A) to RGB and bottom-up to top-down
with OpenCV's SIMD kernels on a zero-copy view of the pixel array (one
colour pass, one in-place row flip: about 0.5 ms for a 1024x1280 frame,
where a negative-stride numpy copy costs over 6 ms).
"""
from __future__ import annotations

import mmap
import os
import struct
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import InputError
from .obj import _input_bytes

_FILE_HEADER = struct.Struct("<2sIHHI")
_INFO_HEADER = struct.Struct("<IiiHHIIiiII")
# File header, the longest info header and the masks after a 40-byte one
_HEAD_BYTES = 14 + 124 + 16

BI_RGB, BI_BITFIELDS, BI_ALPHABITFIELDS = 0, 3, 6
# BITMAPINFOHEADER, BITMAPV2INFOHEADER, V3, BITMAPV4HEADER, BITMAPV5HEADER
_INFO_SIZES = {40: "BITMAPINFOHEADER", 52: "BITMAPV2INFOHEADER",
               56: "BITMAPV3INFOHEADER", 108: "BITMAPV4HEADER", 124: "BITMAPV5HEADER"}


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


@dataclass(frozen=True)
class BmpHeader:
    """What a BMP header says, checked against the file size.

    Attributes
    ----------
    width, height : int
        Image size in pixels (``height`` always positive).
    top_down : bool
        True if the file stores row 0 first (negative height on disk).
    bits : int
        Bits per pixel, 24 or 32.
    compression : int
        0 (BI_RGB), 3 (BI_BITFIELDS) or 6 (BI_ALPHABITFIELDS).
    channel_bytes : tuple of int
        Byte position of red, green and blue within a pixel.
    header_size : int
        Size of the info header (40, 52, 56, 108 or 124).
    pixel_offset : int
        Byte offset of the pixel array.
    row_bytes : int
        Bytes per stored row, padding included.
    file_size : int
        Bytes in the file.
    """

    width: int
    height: int
    top_down: bool
    bits: int
    compression: int
    channel_bytes: tuple[int, int, int]
    header_size: int
    pixel_offset: int
    row_bytes: int
    file_size: int

    @property
    def shape(self) -> tuple[int, int, int]:
        """``(height, width, 3)`` of the decoded RGB array."""
        return (self.height, self.width, 3)


def _mask_byte(mask: int, name: str, label: str, byte: int) -> int:
    for k in range(4):
        if mask == 0xFF << (8 * k):
            return k
    raise InputError(f"unsupported {name} bit mask 0x{mask:08X} (only whole-byte "
                     "8-bit channels are read)", source=label, byte=byte)


def _parse_header(data: bytes, file_size: int, label: str) -> BmpHeader:
    """Check a header; ``data`` is the file or its first bytes (at least the
    longest header), ``file_size`` the file's length."""
    size = min(len(data), file_size)
    if size < _FILE_HEADER.size:
        raise InputError(f"truncated file header ({size} of 14 bytes)",
                         source=label, byte=size)
    magic, _, _, _, pixel_offset = _FILE_HEADER.unpack_from(data, 0)
    if magic != b"BM":
        raise InputError(f"bad magic {magic!r}, expected b'BM' (not a BMP file)",
                         source=label, byte=0)
    if size < 18:
        raise InputError("truncated info header", source=label, byte=size)
    (info_size,) = struct.unpack_from("<I", data, 14)
    if info_size not in _INFO_SIZES:
        raise InputError(f"unsupported info header size {info_size} (expected one of "
                         f"{sorted(_INFO_SIZES)})", source=label, byte=14)
    if size < 14 + info_size:
        raise InputError(f"truncated {_INFO_SIZES[info_size]} ({size - 14} of "
                         f"{info_size} bytes)", source=label, byte=size)
    (_, width, height, planes, bits, compression,
     _, _, _, _, _) = _INFO_HEADER.unpack_from(data, 14)
    if planes != 1:
        raise InputError(f"planes is {planes}, must be 1", source=label, byte=26)
    if bits not in (24, 32):
        raise InputError(f"unsupported bit depth {bits} (only 24 and 32 are read)",
                         source=label, byte=28)
    if compression not in (BI_RGB, BI_BITFIELDS, BI_ALPHABITFIELDS):
        raise InputError(f"unsupported compression {compression} (only BI_RGB and "
                         "BI_BITFIELDS are read)", source=label, byte=30)
    if width <= 0:
        raise InputError(f"width is {width}, must be positive", source=label, byte=18)
    if height == 0:
        raise InputError("height is 0", source=label, byte=22)
    channel_bytes = (2, 1, 0)
    masks_end = 14 + info_size
    if compression != BI_RGB:
        # In a 40-byte header the masks follow it; V2+ headers hold them.
        masks_at = 54
        if info_size == 40:
            masks_end = 54 + (16 if compression == BI_ALPHABITFIELDS else 12)
        if size < masks_at + 12:
            raise InputError("truncated colour masks", source=label, byte=size)
        red, green, blue = struct.unpack_from("<III", data, masks_at)
        channel_bytes = (_mask_byte(red, "red", label, masks_at),
                         _mask_byte(green, "green", label, masks_at + 4),
                         _mask_byte(blue, "blue", label, masks_at + 8))
        if len(set(channel_bytes)) != 3 or max(channel_bytes) >= bits // 8:
            raise InputError(f"colour masks 0x{red:08X} 0x{green:08X} 0x{blue:08X} "
                             f"overlap or exceed {bits} bits", source=label, byte=masks_at)
    if pixel_offset < masks_end or pixel_offset > size:
        raise InputError(f"pixel data offset {pixel_offset} is outside the file "
                         f"({masks_end}..{size})", source=label, byte=10)
    size = file_size
    rows = abs(height)
    row_bytes = (width * bits + 31) // 32 * 4
    # The last row's padding is sometimes left out; the pixels must be there.
    needed = row_bytes * (rows - 1) + width * (bits // 8)
    if pixel_offset + needed > size:
        raise InputError(f"truncated pixel data: a {width}x{rows} {bits}-bit image needs "
                         f"{needed} bytes from offset {pixel_offset}, the file has "
                         f"{size - pixel_offset}", source=label, byte=size)
    return BmpHeader(width=width, height=rows, top_down=height < 0, bits=bits,
                     compression=compression, channel_bytes=channel_bytes,
                     header_size=info_size, pixel_offset=pixel_offset,
                     row_bytes=row_bytes, file_size=size)


def _read_header_bytes(path_or_bytes, source):
    """Header bytes and the file size, without reading a path's pixels."""
    if isinstance(path_or_bytes, (bytes, bytearray, memoryview)) or hasattr(
            path_or_bytes, "read"):
        data, label = _input_bytes(path_or_bytes, source)
        return data, len(data), label
    label = str(source or os.fspath(path_or_bytes))
    try:
        with open(path_or_bytes, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            return f.read(_HEAD_BYTES), size, label
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror or exc}", source=label) from exc


def read_bmp_header(path_or_bytes, *, source: str | None = None) -> BmpHeader:
    """Read and check a BMP header (only the header is read from a path).

    Raises
    ------
    InputError
        As :func:`read_bmp`, with the byte offset of the bad field.
    """
    head, size, label = _read_header_bytes(path_or_bytes, source)
    return _parse_header(head, size, label)


def read_bmp(path_or_bytes, *, source: str | None = None,
             expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read an uncompressed 24- or 32-bit BMP as RGB.

    Parameters
    ----------
    path_or_bytes : path-like, bytes or binary file object
    source : str, optional
        Label for error messages (defaults to the path).
    expected_shape : (height, width), optional
        Refuse a texture of any other size.

    Returns
    -------
    (height, width, 3) uint8 array
        C-contiguous, row 0 the top of the image, channels RGB (alpha, if
        any, is dropped).

    Raises
    ------
    InputError
        Naming the file and byte offset: bad magic, a truncated header or
        pixel array, an unsupported header, bit depth, compression or mask,
        dimensions the file is too small to hold (refused before any
        allocation), or a size other than ``expected_shape``.
    """
    if isinstance(path_or_bytes, (bytes, bytearray, memoryview)) or hasattr(
            path_or_bytes, "read"):
        data, label = _input_bytes(path_or_bytes, source)
        return _checked_decode(data, label, expected_shape)
    label = str(source or os.fspath(path_or_bytes))
    try:
        with open(path_or_bytes, "rb") as f:
            if os.fstat(f.fileno()).st_size == 0:
                raise InputError("truncated file header (0 of 14 bytes)", source=label, byte=0)
            try:
                # Decoding straight from the page cache saves a 4 MB copy
                # (half the time of a 1024x1280 frame).
                mapped = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
            except (OSError, ValueError):  # not a regular file
                return _checked_decode(f.read(), label, expected_shape)
            with mapped:
                return _checked_decode(mapped, label, expected_shape)
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror or exc}", source=label) from exc


def _checked_decode(data, label: str, expected_shape) -> np.ndarray:
    header = _parse_header(data, len(data), label)
    if expected_shape is not None and tuple(expected_shape[:2]) != header.shape[:2]:
        raise InputError(f"texture is {header.height}x{header.width}, expected "
                         f"{expected_shape[0]}x{expected_shape[1]}", source=label, byte=18)
    return _decode(data, header)


def _decode(data: bytes, header: BmpHeader) -> np.ndarray:
    height, width, pixel = header.height, header.width, header.bits // 8
    stored = np.lib.stride_tricks.as_strided(
        np.frombuffer(data, dtype=np.uint8, offset=header.pixel_offset),
        shape=(height, width, pixel), strides=(header.row_bytes, pixel, 1),
        writeable=False)
    red, green, blue = header.channel_bytes
    if (red, green, blue) == (2, 1, 0):
        code = cv2.COLOR_BGR2RGB if pixel == 3 else cv2.COLOR_BGRA2RGB
        rgb = cv2.cvtColor(stored, code)
    else:
        rgb = np.empty((height, width, 3), dtype=np.uint8)
        cv2.mixChannels([stored], [rgb], [red, 0, green, 1, blue, 2])
    if not header.top_down:
        cv2.flip(rgb, 0, dst=rgb)
    return rgb
