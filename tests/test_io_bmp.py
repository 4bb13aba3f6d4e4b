"""read_bmp: 24/32-bit, both row orders, every header kind, against PIL/OpenCV."""
from __future__ import annotations

import struct
import tracemalloc

import cv2
import numpy as np
import pytest
from PIL import Image

from d3dfacs.errors import InputError
from d3dfacs.io.bmp import read_bmp, read_bmp_header, write_bmp

STANDARD_MASKS = (0x00FF0000, 0x0000FF00, 0x000000FF, 0xFF000000)


def make_bmp(rgb, *, bits=24, top_down=False, info_size=40, bitfields=False,
             masks=STANDARD_MASKS, drop_last_padding=False) -> bytes:
    """Encode ``rgb`` (row 0 = top) as a BMP with the given layout.

    ``masks`` are the (red, green, blue, alpha) bit masks; each selects the
    byte of a little-endian pixel word that holds that channel."""
    rgb = np.asarray(rgb, dtype=np.uint8)
    height, width = rgb.shape[:2]
    pixel = bits // 8
    word = np.zeros((height, width, pixel), dtype=np.uint8)
    for channel, mask in enumerate(masks[:3]):
        word[..., mask.bit_length() // 8 - 1] = rgb[..., channel]
    if pixel == 4:
        word[..., masks[3].bit_length() // 8 - 1 if masks[3] else 3] = 255
    row_bytes = (width * bits + 31) // 32 * 4
    rows = np.zeros((height, row_bytes), dtype=np.uint8)
    rows[:, : width * pixel] = word.reshape(height, -1)
    if not top_down:
        rows = rows[::-1]
    pixels = rows.tobytes()
    if drop_last_padding:
        pixels = pixels[: len(pixels) - (row_bytes - width * pixel)]
    compression = 3 if bitfields else 0
    info = struct.pack("<IiiHHIIiiII", info_size, width, -height if top_down else height,
                       1, bits, compression, len(pixels), 2835, 2835, 0, 0)
    extra = b""
    if info_size > 40:
        info += struct.pack("<IIII", *masks) + bytes(info_size - 56)
    elif bitfields:
        extra = struct.pack("<III", *masks[:3])
    offset = 14 + len(info) + len(extra)
    head = struct.pack("<2sIHHI", b"BM", offset + len(pixels), 0, 0, offset)
    return head + info + extra + pixels


@pytest.fixture
def image():
    return np.random.default_rng(3).integers(0, 256, (13, 21, 3), dtype=np.uint8)


def test_round_trip_with_write_bmp(tmp_path, image):
    path = tmp_path / "texture.bmp"
    write_bmp(path, image)
    decoded = read_bmp(path)
    assert decoded.dtype == np.uint8 and decoded.flags.c_contiguous
    np.testing.assert_array_equal(decoded, image)
    header = read_bmp_header(path)
    assert (header.width, header.height, header.bits, header.top_down) == (21, 13, 24, False)
    assert header.row_bytes == 64  # 21 * 3 = 63, padded to 4


LAYOUTS = [
    dict(bits=24),
    dict(bits=24, top_down=True),
    dict(bits=32),
    dict(bits=32, top_down=True),
    dict(bits=32, bitfields=True),
    dict(bits=32, bitfields=True, info_size=108),
    dict(bits=32, bitfields=True, info_size=124, top_down=True),
    dict(bits=24, info_size=108),
    dict(bits=24, info_size=124),
]


@pytest.mark.parametrize("layout", LAYOUTS, ids=lambda d: "-".join(f"{k}{v}" for k, v in d.items()))
def test_layouts_match_pil_and_opencv(tmp_path, image, layout):
    path = tmp_path / "layout.bmp"
    path.write_bytes(make_bmp(image, **layout))
    decoded = read_bmp(path)
    np.testing.assert_array_equal(decoded, image)
    np.testing.assert_array_equal(decoded, np.asarray(Image.open(path).convert("RGB")))
    opencv = cv2.imread(str(path), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(decoded, cv2.cvtColor(opencv, cv2.COLOR_BGR2RGB))
    assert read_bmp_header(path).top_down == layout.get("top_down", False)


def test_non_standard_byte_masks(image):
    # red in the low byte, blue in the third: RGBA order in memory
    masks = (0x000000FF, 0x0000FF00, 0x00FF0000, 0xFF000000)
    data = make_bmp(image, bits=32, bitfields=True, masks=masks)
    np.testing.assert_array_equal(read_bmp(data), image)
    assert read_bmp_header(data).channel_bytes == (0, 1, 2)


def test_last_row_padding_may_be_missing(image):
    data = make_bmp(image, drop_last_padding=True)
    np.testing.assert_array_equal(read_bmp(data), image)


def test_expected_shape(tmp_path):
    path = tmp_path / "small.bmp"
    write_bmp(path, np.zeros((100, 120, 3), dtype=np.uint8))
    assert read_bmp(path, expected_shape=(100, 120)).shape == (100, 120, 3)
    with pytest.raises(InputError) as info:
        read_bmp(path, expected_shape=(128, 160))
    assert "small.bmp" in str(info.value)
    assert "texture is 100x120, expected 128x160" in str(info.value)


def _patch(data: bytes, offset: int, fmt: str, value) -> bytes:
    out = bytearray(data)
    struct.pack_into(fmt, out, offset, value)
    return bytes(out)


def _malformed(image):
    good = make_bmp(image)
    bitfields = make_bmp(image, bits=32, bitfields=True)
    return [
        ("magic", b"PN" + good[2:], 0, "bad magic"),
        ("short_file_header", good[:9], 9, "truncated file header"),
        ("short_info_header", good[:30], 30, "truncated BITMAPINFOHEADER"),
        ("info_size", _patch(good, 14, "<I", 64), 14, "unsupported info header size"),
        ("bits", _patch(good, 28, "<H", 8), 28, "unsupported bit depth 8"),
        ("compression", _patch(good, 30, "<I", 1), 30, "unsupported compression 1"),
        ("planes", _patch(good, 26, "<H", 2), 26, "planes is 2"),
        ("width", _patch(good, 18, "<i", -4), 18, "width is -4"),
        ("height", _patch(good, 22, "<i", 0), 22, "height is 0"),
        ("offset", _patch(good, 10, "<I", 10 ** 9), 10, "outside the file"),
        ("pixels", good[:-100], len(good) - 100, "truncated pixel data"),
        ("mask", _patch(bitfields, 54, "<I", 0x00F0F000), 54, "unsupported red bit mask"),
        ("overlap", _patch(bitfields, 58, "<I", 0x00FF0000), 54, "overlap"),
        ("absurd", _patch(_patch(good, 18, "<i", 100000), 22, "<i", 100000),
         len(good), "truncated pixel data"),
    ]


@pytest.mark.parametrize("case", range(14))
def test_malformed_files_raise_input_error(tmp_path, image, case):
    name, data, byte, reason = _malformed(image)[case]
    path = tmp_path / f"{name}.bmp"
    path.write_bytes(data)
    for read in (read_bmp, read_bmp_header):
        with pytest.raises(InputError) as info:
            read(path)
        assert info.value.byte == byte
        assert info.value.source == str(path)
        assert f"{name}.bmp (byte {byte})" in str(info.value)
        assert reason in str(info.value)


def test_absurd_dimensions_refused_before_allocation():
    data = _patch(_patch(make_bmp(np.zeros((4, 4, 3), np.uint8)), 18, "<i", 100000),
                  22, "<i", -100000)
    tracemalloc.start()
    try:
        with pytest.raises(InputError, match="100000x100000"):
            read_bmp(data, source="absurd.bmp")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000  # a 100000x100000 RGB array would be 30 GB


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="nothere.bmp"):
        read_bmp(tmp_path / "nothere.bmp")


def test_empty_file(tmp_path):
    path = tmp_path / "empty.bmp"
    path.write_bytes(b"")
    with pytest.raises(InputError, match=r"empty.bmp \(byte 0\): truncated file header"):
        read_bmp(path)


def test_file_object_and_bytes_inputs(tmp_path, image):
    data = make_bmp(image, bits=32)
    path = tmp_path / "t.bmp"
    path.write_bytes(data)
    with open(path, "rb") as f:
        np.testing.assert_array_equal(read_bmp(f), image)
    np.testing.assert_array_equal(read_bmp(bytearray(data)), image)
