"""Fuzzing: every raw-format reader either parses or raises the project's own
error with a message -- never an IndexError, MemoryError, numpy ValueError,
numba error or a hang.

Inputs are mutations of small valid files (truncation, byte flips, inserted
garbage, deleted runs, huge claimed counts) and, for the FACS parser,
arbitrary text. ``D3DFACS_FUZZ_EXAMPLES`` sets the examples per target
(default 200; try 5000).
"""
from __future__ import annotations

import os
import struct
import tempfile
import tracemalloc

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from d3dfacs.errors import D3dfacsError, InputError
from d3dfacs.facs import parse_facs
from d3dfacs.io.bmp import read_bmp, write_bmp
from d3dfacs.io.coding_sheet import read_coding_sheet
from d3dfacs.io.landmarks import read_pts, write_pts
from d3dfacs.io.obj import read_obj, write_obj
from d3dfacs.io.ply import read_ply, write_ply

EXAMPLES = int(os.environ.get("D3DFACS_FUZZ_EXAMPLES", "200"))
FUZZ = settings(max_examples=EXAMPLES, deadline=2000, derandomize=False,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

HUGE_TEXT = [b"0", b"-1", b"99999999999999999999999", b"4294967296", b"2147483648",
             b"1e309", b"-0", b"nan", b"inf"]
HUGE_WORDS = [0, 1, 0xFFFFFFFF, 0x7FFFFFFF, 0x80000000, 100000, 65536]


def _file_bytes(write, name, *args) -> bytes:
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, name)
        write(path, *args)
        with open(path, "rb") as f:
            return f.read()


def _valid_files() -> dict[str, list[bytes]]:
    rng = np.random.default_rng(11)
    vertices = rng.normal(0, 50, (9, 3))
    uvs = rng.uniform(0, 1, (11, 2))
    faces_v = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8], [8, 0, 4]])
    faces_vt = np.array([[0, 1, 2], [2, 3, 4], [4, 5, 6], [6, 7, 8], [9, 10, 4]])
    obj = _file_bytes(write_obj, "m.obj", vertices, uvs, faces_v, faces_vt)
    obj_forms = (b"mtllib m.mtl\r\nv 1 2 3 1\r\nv 4 5 6\r\nv 7 8 9\r\nv 1 0 0\r\n"
                 b"vn 0 0 1\r\nvt 0 0\r\nvt 1 0\r\nvt 1 1\r\ng a\r\ns 1\r\n"
                 b"f 1/1/1 2/2/1 3/3/1 4/1/1\r\nf -1/-1/-1 -2/-2/-1 -3/-3/-1\r\n")
    image = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    bmp24 = _file_bytes(write_bmp, "t.bmp", image)
    # a top-down 32-bit BI_BITFIELDS V4 file
    pixels = np.concatenate([image[..., ::-1], np.full((5, 7, 1), 255, np.uint8)], -1).tobytes()
    info = struct.pack("<IiiHHIIiiII", 108, 7, -5, 1, 32, 3, len(pixels), 0, 0, 0, 0)
    info += struct.pack("<IIII", 0xFF0000, 0xFF00, 0xFF, 0xFF000000) + bytes(52)
    bmp32 = struct.pack("<2sIHHI", b"BM", 14 + 108 + len(pixels), 0, 0, 122) + info + pixels
    ply = _file_bytes(write_ply, "m.ply", vertices, faces_v)
    ply_ascii = (b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\n"
                 b"property float y\nproperty float z\nelement face 2\n"
                 b"property list uchar int vertex_indices\nend_header\n"
                 b"0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n4 0 1 2 3\n")
    pts = _file_bytes(write_pts, "p.pts", rng.uniform(0, 100, (5, 2)))
    sheet = (b"\xef\xbb\xbfsubject,sequence,peak_frame,codes\r\n"
             b"Subject01,20+16+25+26,52,20C+16B+25C+26B\r\n"
             b"Subject01,1+2+4+5+20+25,47,1C+2C+4B+5B+20B+25C\r\n"
             b"Subject02,12,40,L12B\r\n")
    return {"obj": [obj, obj_forms], "bmp": [bmp24, bmp32], "ply": [ply, ply_ascii],
            "pts": [pts], "sheet": [sheet]}


VALID = _valid_files()


@st.composite
def mutated(draw, bases: list[bytes], binary_fields: tuple[int, ...] = ()):
    """A valid file with 1-4 random mutations."""
    data = bytearray(draw(st.sampled_from(bases)))
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "huge", "huge"]))
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if kind == "truncate":
            del data[at:]
        elif kind == "flip" and data:
            data[at] = draw(st.integers(0, 255))
        elif kind == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=12))
        elif kind == "delete":
            del data[at:at + draw(st.integers(1, 16))]
        elif kind == "huge" and binary_fields:
            field = draw(st.sampled_from(binary_fields))
            if field + 4 <= len(data):
                struct.pack_into("<I", data, field, draw(st.sampled_from(HUGE_WORDS)))
        elif kind == "huge":
            # replace the run of digits at or after `at` with an extreme number
            start = next((k for k in range(at, len(data)) if 48 <= data[k] <= 57), None)
            if start is not None:
                stop = start
                while stop < len(data) and 48 <= data[stop] <= 57:
                    stop += 1
                data[start:stop] = draw(st.sampled_from(HUGE_TEXT))
    return bytes(data)


def parses_or_raises_own_error(read, data) -> None:
    try:
        read(data)
    except D3dfacsError as exc:
        assert str(exc).strip(), "error without a message"


# Compile the numba code once, outside the deadline.
read_obj(VALID["obj"][0])


@FUZZ
@given(mutated(VALID["obj"]))
def test_fuzz_read_obj(data):
    parses_or_raises_own_error(lambda d: read_obj(d, source="fuzz.obj"), data)


# BMP header fields: file size, pixel offset, info size, width, height,
# planes+bits, compression, image size, masks
BMP_FIELDS = (2, 10, 14, 18, 22, 26, 30, 34, 54, 58, 62)


@FUZZ
@given(mutated(VALID["bmp"], BMP_FIELDS))
def test_fuzz_read_bmp(data):
    parses_or_raises_own_error(lambda d: read_bmp(d, source="fuzz.bmp"), data)


@FUZZ
@given(mutated(VALID["ply"]))
def test_fuzz_read_ply(data):
    parses_or_raises_own_error(lambda d: read_ply(d, source="fuzz.ply"), data)


@FUZZ
@given(mutated(VALID["pts"]))
def test_fuzz_read_pts(data):
    parses_or_raises_own_error(lambda d: read_pts(d, source="fuzz.pts", expected_points=5), data)


def _read_sheet_bytes(data: bytes):
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "sheet.csv")
        with open(path, "wb") as f:
            f.write(data)
        rows, errors = read_coding_sheet(path)
        assert all(isinstance(e, InputError) and str(e) for e in errors)
        assert rows["peak_frame"].dtype == np.int64
        for combo in rows["combo"]:
            assert parse_facs(combo).canonical == combo


@FUZZ
@given(st.one_of(mutated(VALID["sheet"]), st.text(max_size=200).map(str.encode)))
def test_fuzz_read_coding_sheet(data):
    parses_or_raises_own_error(_read_sheet_bytes, data)


FACS_ALPHABET = st.sampled_from(list("0123456789+ LRUTBAabcdeCDE-_\t\n\x00é١"))


@FUZZ
@given(st.one_of(st.text(max_size=60), st.text(FACS_ALPHABET, max_size=30)))
def test_fuzz_parse_facs(text):
    try:
        combo = parse_facs(text, source="fuzz", line=1)
    except D3dfacsError as exc:
        assert str(exc).strip()
    else:
        # canonical strings parse to themselves
        assert parse_facs(combo.canonical).canonical == combo.canonical


def test_bmp_header_claiming_100000_squared_refused_before_allocation(tmp_path):
    header = bytearray(VALID["bmp"][0])
    struct.pack_into("<ii", header, 18, 100000, 100000)
    path = tmp_path / "absurd.bmp"
    path.write_bytes(bytes(header))
    tracemalloc.start()
    try:
        with pytest.raises(InputError) as info:
            read_bmp(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert "absurd.bmp" in str(info.value) and "100000x100000" in str(info.value)
    assert peak < 1_000_000  # the decoded image would be 30 GB
