"""Fuzzing: every raw-format reader either parses or raises the project's own
error with a message -- never an IndexError, MemoryError, numpy ValueError,
numba error or a hang -- and what it parses agrees with an independent
decoding where one exists: Pillow for BMP, trimesh for PLY (vertices and
the vertices faces use; every face index in range), a plain line reading
for OBJ (vertices, UVs, faces and UV faces, fan-triangulated) and a plain
number reading for ``.pts``; ``test_planted_face_bug_is_caught`` shows the
face oracles fail a reader whose faces are off by one. File names are fuzzed too (arbitrary bytes, huge frame numbers)
against a bytes-level regular expression.

Inputs are mutations of small valid files (truncation, byte flips, inserted
garbage, deleted runs, huge claimed counts) and, for the FACS parser,
arbitrary text. Examples are deterministic (``derandomize``: the same
inputs every run). ``D3DFACS_FUZZ_EXAMPLES`` sets the examples per target
(default 200 for CI; ``benchmarks/fuzz_readers.py`` runs 10000).
"""
from __future__ import annotations

import io
import os
import re
import struct
import tempfile
import time
import tracemalloc
from pathlib import Path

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
#: Seconds one parse may take. Judged by :func:`parses_or_raises_own_error`,
#: not by Hypothesis' deadline: the first input reaching a numba kernel (an
#: error path, say) compiles it, seconds on a cold cache, which Hypothesis
#: would call a DeadlineExceeded. A slow parse is therefore timed again; only
#: one that is slow twice (a real hang or blow-up, not a compile) fails.
DEADLINE_S = 2.0
FUZZ = settings(max_examples=EXAMPLES, deadline=None, derandomize=True, database=None,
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


def parses_or_raises_own_error(read, data, **kwargs):
    """What ``read`` returns, or None when it refused with our own error
    (which must carry a message); any other exception fails the test."""
    for attempt in range(2):
        started = time.perf_counter()
        try:
            result = read(data, **kwargs)
        except D3dfacsError as exc:
            assert str(exc).strip(), "error without a message"
            result = None
        took = time.perf_counter() - started
        if took <= DEADLINE_S:
            return result
    raise AssertionError(f"{getattr(read, '__name__', read)} took {took:.1f} s on this input "
                         f"twice (over {DEADLINE_S} s even once compiled)")


# Compile the numba code and import the oracles once, outside the deadline.
read_obj(VALID["obj"][0])
import PIL.Image  # noqa: E402,F401
import trimesh  # noqa: E402,F401


def _obj_vertices_plainly(data: bytes) -> np.ndarray:
    """Independent decoding of an OBJ's vertices: every ``v`` line's first
    three numbers, in file order (a line's 4th number is a weight)."""
    rows = [line.split()[1:4] for line in data.decode("utf-8", "replace").splitlines()
            if line.split()[:1] == ["v"]]
    return np.array([[float(x) for x in row] for row in rows], dtype=np.float64).reshape(-1, 3)


def _obj_plainly(data: bytes) -> dict:
    """Independent decoding of an OBJ: ``vt`` rows (first two numbers) and
    each face's corners resolved to 0-based ``v``/``vt`` indices (negative
    ones relative to the rows defined so far), fan-triangulated."""
    counts = {"v": 0, "vt": 0}
    uvs, faces_v, faces_vt = [], [], []
    for line in data.decode("utf-8", "replace").splitlines():
        words = line.split()
        if words[:1] == ["vt"]:
            uvs.append([float(x) for x in words[1:3]])
        if words[:1] in (["v"], ["vt"]):
            counts[words[0]] += 1
        if words[:1] != ["f"]:
            continue
        corners = []
        for token in words[1:]:
            parts = token.split("/")
            refs = [(int(parts[k]), kind) for k, kind in ((0, "v"), (1, "vt"))
                    if k < len(parts) and parts[k]]
            corners.append({kind: i - 1 if i > 0 else counts[kind] + i for i, kind in refs})
        for k in range(1, len(corners) - 1):
            fan = (corners[0], corners[k], corners[k + 1])
            faces_v.append([c["v"] for c in fan])
            if all("vt" in c for c in fan):
                faces_vt.append([c["vt"] for c in fan])
    return {"uvs": np.array(uvs, dtype=np.float64).reshape(-1, 2),
            "faces_v": np.array(faces_v, dtype=np.int64).reshape(-1, 3),
            "faces_vt": np.array(faces_vt, dtype=np.int64).reshape(-1, 3) if faces_vt else None}


def check_obj_against_oracle(mesh, data: bytes) -> None:
    """Vertices, UVs, faces and UV faces of a parsed OBJ against the plain
    decoding, and every face index inside its table."""
    plain = _obj_plainly(data)
    np.testing.assert_allclose(np.asarray(mesh.vertices, dtype=np.float64),
                               _obj_vertices_plainly(data), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(mesh.uvs, dtype=np.float64), plain["uvs"], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(mesh.faces_v, dtype=np.int64), plain["faces_v"])
    if mesh.faces_vt is None:
        assert plain["faces_vt"] is None or len(mesh.faces_v) == 0
    else:
        np.testing.assert_array_equal(np.asarray(mesh.faces_vt, dtype=np.int64), plain["faces_vt"])
        assert mesh.faces_vt.size == 0 or 0 <= mesh.faces_vt.min() <= mesh.faces_vt.max() < len(mesh.uvs)
    assert mesh.faces_v.size == 0 or 0 <= mesh.faces_v.min() <= mesh.faces_v.max() < len(mesh.vertices)


@pytest.mark.slow
@FUZZ
@given(mutated(VALID["obj"]))
def test_fuzz_read_obj(data):
    mesh = parses_or_raises_own_error(read_obj, data, source="fuzz.obj")
    if mesh is None:
        return
    check_obj_against_oracle(mesh, data)


# BMP header fields: file size, pixel offset, info size, width, height,
# planes+bits, compression, image size, masks
BMP_FIELDS = (2, 10, 14, 18, 22, 26, 30, 34, 54, 58, 62)


def _pillow_rgb(data: bytes) -> np.ndarray | None:
    """Pillow's decoding of the same bytes (None where Pillow refuses them)."""
    from PIL import Image
    try:
        with Image.open(io.BytesIO(data)) as image:
            return np.asarray(image.convert("RGB"))
    except Exception:  # noqa: BLE001 - any refusal: nothing to compare with
        return None


@FUZZ
@given(mutated(VALID["bmp"], BMP_FIELDS))
def test_fuzz_read_bmp(data):
    image = parses_or_raises_own_error(read_bmp, data, source="fuzz.bmp")
    if image is None:
        return
    other = _pillow_rgb(data)
    if other is not None and other.shape == image.shape:
        np.testing.assert_array_equal(image, other)


def _trimesh_ply(data: bytes):
    import trimesh
    try:
        return trimesh.load(io.BytesIO(data), file_type="ply", process=False)
    except Exception:  # noqa: BLE001 - trimesh refuses it: nothing to compare with
        return None


@FUZZ
@given(mutated(VALID["ply"]))
def test_fuzz_read_ply(data):
    mesh = parses_or_raises_own_error(read_ply, data, source="fuzz.ply")
    if mesh is None:
        return
    check_ply_against_oracle(mesh, data)


def check_ply_against_oracle(mesh, data: bytes) -> None:
    """Every face index inside the vertex table, and vertices (and the
    vertices the faces use) equal to trimesh's decoding where trimesh reads
    the same counts."""
    faces = np.asarray(mesh.faces, dtype=np.int64)
    assert faces.size == 0 or 0 <= faces.min() <= faces.max() < len(mesh.vertices)
    other = _trimesh_ply(data)
    vertices = getattr(other, "vertices", None)
    if vertices is not None and len(vertices) == len(mesh.vertices):
        np.testing.assert_allclose(np.asarray(mesh.vertices, dtype=np.float64),
                                   np.asarray(vertices, dtype=np.float64), rtol=1e-6)
        # trimesh triangulates polygons its own way (a quad's other diagonal):
        # the vertices the faces use are compared, not the triangles.
        other_faces = np.asarray(getattr(other, "faces", np.zeros((0, 3))), dtype=np.int64)
        if len(other_faces) == len(faces):
            np.testing.assert_array_equal(np.unique(faces), np.unique(other_faces))


def _pts_plainly(data: bytes) -> np.ndarray:
    """Independent decoding of ``.pts``: the number pairs between ``{`` and ``}``."""
    text = data.decode("utf-8", "replace")
    body = text[text.index("{") + 1:text.index("}")]
    return np.array([float(x) for x in body.split()], dtype=np.float64).reshape(-1, 2)


@FUZZ
@given(mutated(VALID["pts"]))
def test_fuzz_read_pts(data):
    points = parses_or_raises_own_error(read_pts, data, source="fuzz.pts", expected_points=5)
    if points is None:
        return
    # The file is IBUG 1-based; read_pts returns 0-based pixels.
    np.testing.assert_allclose(np.asarray(points, dtype=np.float64), _pts_plainly(data) - 1,
                               rtol=1e-6, atol=1e-9)


NAME_BYTES = st.binary(min_size=1, max_size=40).filter(lambda b: b"/" not in b and b"\x00" not in b
                                                       and b not in (b".", b".."))
FRAME_NAMES = st.builds(lambda stem, digits, ext: stem + b"_" + digits + b"." + ext,
                        st.sampled_from([b"12", b"1+2", b"x\xff", b"\xe9t\xe9", b"a\nb"]),
                        st.one_of(st.from_regex(rb"\A[0-9]{1,14}\Z"),
                                  st.sampled_from(["\u0661\u0662".encode(), "\uff11".encode()]),
                                  st.sampled_from([b"2147483647", b"2147483648", b"9" * 200])),
                        st.sampled_from([b"obj", b"bmp", b"OBJ", b"txt", b"\xff"]))
#: The documented default pattern (schemas/raw_formats.md), on decoded names.
NAME_RE = re.compile(r"(?P<stem>.+)_(?P<frame>\d+)\.(?P<ext>[A-Za-z0-9]+)")


def _expected_by_bytes(names: list[bytes]) -> tuple[dict, set]:
    """Brute-force oracle over raw bytes: ``({ext: {frame: name}}, rejected)``."""
    found: dict[str, dict[int, bytes]] = {"obj": {}, "bmp": {}}
    rejected = set()
    for name in sorted(names, key=os.fsdecode):
        try:
            text = name.decode("utf-8")
        except UnicodeDecodeError:
            rejected.add(name)
            continue
        match = NAME_RE.fullmatch(text)
        if match is None or match["ext"].lower() not in found:
            continue
        digits = match["frame"]
        ascii_ok = all("0" <= c <= "9" for c in digits)
        frame = int(digits) if ascii_ok and len(digits.lstrip("0")) <= 10 else None
        if frame is None or frame > 2 ** 31 - 1:
            rejected.add(name)
        elif frame not in found[match["ext"].lower()]:
            found[match["ext"].lower()][frame] = name
    return found, rejected


@pytest.mark.slow
@FUZZ
@given(st.lists(st.one_of(FRAME_NAMES, NAME_BYTES), min_size=1, max_size=6, unique=True))
def test_fuzz_file_names(names):
    """Scanning a folder of arbitrary byte names: every name is matched, or
    reported (non-UTF-8, frame number out of range) with printable text, or
    ignored, exactly as a bytes-level oracle says; nothing raises."""
    from d3dfacs.ingest.scan import DEFAULT_PATTERN, _files_by_frame, compile_pattern
    with tempfile.TemporaryDirectory() as folder:
        base = os.fsencode(folder)
        for name in names:
            with open(base + b"/" + name, "wb"):
                pass
        rejected: list = []
        files, _ = _files_by_frame(Path(folder), compile_pattern(DEFAULT_PATTERN), {"obj", "bmp"},
                                   Path(folder), [], rejected)
    expected, bad = _expected_by_bytes(names)
    got = {ext: {frame: os.fsencode(path.name) for frame, path in by.items()}
           for ext, by in files.items()}
    assert got == expected
    assert len(rejected) == len(bad)
    for shown, reason in rejected:
        shown.encode("utf-8")  # printable: never a surrogate
        assert reason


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


@pytest.mark.slow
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


@pytest.mark.parametrize("fmt", ["obj", "ply"])
def test_planted_face_bug_is_caught(fmt):
    """Fault injection of the oracle: a reader returning every face index
    plus one (what the vertex-only oracles let pass) fails the check."""
    import dataclasses
    reader, check = {"obj": (read_obj, check_obj_against_oracle),
                     "ply": (read_ply, check_ply_against_oracle)}[fmt]
    for data in VALID[fmt]:
        mesh = reader(data)
        check(mesh, data)  # the real reader passes
        field = "faces_v" if fmt == "obj" else "faces"
        broken = dataclasses.replace(mesh, **{field: getattr(mesh, field) + 1})
        with pytest.raises(AssertionError):
            check(broken, data)
