"""read_ply: binary/ASCII, property and list types, polygons, errors."""
from __future__ import annotations

import os
import tempfile
import tracemalloc

import numpy as np
import pytest
import trimesh

from d3dfacs.errors import InputError
from d3dfacs.io.ply import PlyMesh, read_ply, write_ply


@pytest.fixture
def mesh():
    rng = np.random.default_rng(5)
    vertices = rng.normal(0, 0.1, (50, 3))  # metres, as in the FLAME release
    faces = rng.integers(0, 50, (80, 3))
    return vertices, faces


def test_round_trip_with_write_ply(tmp_path, mesh):
    vertices, faces = mesh
    path = tmp_path / "flame.ply"
    write_ply(path, vertices, faces)
    read = read_ply(path)
    assert isinstance(read, PlyMesh) and read.source == str(path)
    assert read.vertices.dtype == np.float64 and read.faces.dtype == np.int32
    np.testing.assert_array_equal(read.vertices, vertices.astype(np.float32))
    np.testing.assert_array_equal(read.faces, faces)


def test_same_as_trimesh(tmp_path, mesh):
    vertices, faces = mesh
    path = tmp_path / "flame.ply"
    write_ply(path, vertices, faces)
    reference = trimesh.load(path, process=False)
    read = read_ply(path)
    np.testing.assert_array_equal(read.vertices, reference.vertices)
    np.testing.assert_array_equal(read.faces, reference.faces)


def _header(fmt, n_vertex, n_face, vertex_props, face_prop, extra=""):
    lines = ["ply", f"format {fmt} 1.0", "comment made by a test", f"element vertex {n_vertex}"]
    lines += [f"property {t} {n}" for t, n in vertex_props]
    lines += [extra] if extra else []
    lines += [f"element face {n_face}", f"property list {face_prop} vertex_indices",
              "end_header"]
    return ("\n".join(l for l in lines if l) + "\n").encode()


def test_binary_types_polygons_and_extra_elements():
    vertices = np.arange(15, dtype=np.float64).reshape(5, 3) / 7
    record = np.dtype([("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("red", "u1"),
                       ("confidence", ">f4")])
    table = np.zeros(5, record)
    table["x"], table["y"], table["z"] = vertices.T
    header = _header("binary_big_endian", 5, 3,
                     [("double", "x"), ("double", "y"), ("double", "z"), ("uchar", "red"),
                      ("float", "confidence")], "ushort uint",
                     extra="element camera 1\nproperty float focal\nproperty int id")
    camera = np.zeros(1, [("focal", ">f4"), ("id", ">i4")]).tobytes()
    faces = b""
    for polygon in ([0, 1, 2], [0, 1, 2, 3], [4, 3, 2, 1, 0]):
        faces += np.array([len(polygon)], ">u2").tobytes() + np.array(polygon, ">u4").tobytes()
    read = read_ply(header + table.tobytes() + camera + faces)
    np.testing.assert_array_equal(read.vertices, vertices)
    np.testing.assert_array_equal(read.faces, [[0, 1, 2], [0, 1, 2], [0, 2, 3],
                                               [4, 3, 2], [4, 2, 1], [4, 1, 0]])


def test_ascii_with_crlf_and_polygons():
    text = (b"ply\r\nformat ascii 1.0\r\nelement vertex 4\r\nproperty float x\r\n"
            b"property float y\r\nproperty float z\r\nproperty uchar red\r\n"
            b"element face 2\r\nproperty list uchar int vertex_indices\r\nend_header\r\n"
            b"0 0 0 255\r\n1 0 0 0\r\n1 1 0 0\r\n0 1 1.5e-3 0\r\n"
            b"3 0 1 2\r\n4 0 1 2 3\r\n")
    read = read_ply(text)
    np.testing.assert_array_equal(read.vertices, [[0, 0, 0], [1, 0, 0], [1, 1, 0],
                                                  [0, 1, 1.5e-3]])
    np.testing.assert_array_equal(read.faces, [[0, 1, 2], [0, 1, 2], [0, 2, 3]])


def test_point_cloud_has_no_faces():
    text = b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n" \
           b"property float z\nend_header\n1 2 3\n"
    read = read_ply(text)
    assert read.faces.shape == (0, 3)
    np.testing.assert_array_equal(read.vertices, [[1, 2, 3]])


def _binary(mesh):
    vertices, faces = mesh
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "mesh.ply")
        write_ply(path, vertices, faces)
        return open(path, "rb").read()


def _malformed(mesh):
    good = _binary(mesh)
    body = good.index(b"end_header\n") + len(b"end_header\n")
    faces_at = body + 50 * 12
    bad_index = bytearray(good)
    bad_index[faces_at + 13 * 5 + 1: faces_at + 13 * 5 + 5] = np.array([50], "<i4").tobytes()
    two_corners = bytearray(good)
    two_corners[faces_at + 13 * 2] = 2
    nan_vertex = bytearray(good)
    nan_vertex[body + 12 * 3: body + 12 * 3 + 4] = np.array([np.nan], "<f4").tobytes()
    ascii_good = (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"
                  b"property float y\nproperty float z\nelement face 1\n"
                  b"property list uchar int vertex_indices\nend_header\n"
                  b"0 0 0\n1 1 1\n3 0 1 1\n")
    return [
        ("magic", b"PLY\n" + good[4:], dict(line=1), "bad magic"),
        ("no_end", good[:60], dict(byte=60), "truncated header"),
        ("format", good.replace(b"binary_little_endian", b"binary_middle_endian"),
         dict(line=2), "unsupported format"),
        ("element", good.replace(b"element vertex 50", b"element vertex lots"),
         dict(line=3), "bad element line"),
        ("type", good.replace(b"property float y", b"property quad y"),
         dict(line=5), "bad property line"),
        ("truncated", good[:-7], dict(byte=len(good) - 7), "truncated face"),
        ("huge_count", good.replace(b"element face 80", b"element face 999999999999"),
         dict(line=7), "999999999999 face records"),
        ("index", bytes(bad_index), dict(byte=faces_at + 13 * 5), "vertex index 50"),
        ("two_corners", bytes(two_corners), dict(byte=faces_at + 13 * 2), "2 vertices"),
        ("nan", bytes(nan_vertex), dict(byte=body + 12 * 3), "non-finite"),
        ("ascii_index", ascii_good.replace(b"3 0 1 1", b"3 0 1 2"), dict(line=12),
         "vertex index 2"),
        ("ascii_number", ascii_good.replace(b"1 1 1", b"1 x 1"), dict(line=11), "bad number"),
        ("ascii_short", ascii_good.replace(b"1 1 1", b"1 1"), dict(line=11), "2 values"),
        ("ascii_lines", ascii_good.replace(b"element face 1", b"element face 5"),
         dict(byte=len(ascii_good)), "body has 3 lines"),
        ("no_x", good.replace(b"property float x", b"property float q"), dict(line=3),
         "no 'x' property"),
    ]


@pytest.mark.parametrize("case", range(15))
def test_malformed_files_raise_input_error(tmp_path, mesh, case):
    name, data, where, reason = _malformed(mesh)[case]
    path = tmp_path / f"{name}.ply"
    path.write_bytes(data)
    with pytest.raises(InputError) as info:
        read_ply(path)
    error = info.value
    assert error.source == str(path)
    assert reason in str(error)
    for key, value in where.items():
        assert getattr(error, key) == value
    if "line" in where:
        assert f"{name}.ply:{where['line']}:" in str(error)
    else:
        assert f"{name}.ply (byte {where['byte']})" in str(error)


def test_huge_claimed_counts_refused_before_allocation(mesh):
    data = _binary(mesh).replace(b"element vertex 50", b"element vertex 4000000000")
    tracemalloc.start()
    try:
        with pytest.raises(InputError, match="4000000000 vertex records"):
            read_ply(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000
