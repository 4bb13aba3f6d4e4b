"""read_obj: round trips, every syntax form, exact floats, seams, errors."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from d3dfacs.errors import InputError
from d3dfacs.io.obj import ObjMesh, read_obj, write_obj


def cylinder(rows: int, cols: int, seed: int = 0, seam: bool = True):
    """A cylinder grid whose last column wraps onto the first; with ``seam``
    the wrap uses its own texture coordinates (u = 1), so one ``v`` is used
    with two ``vt`` as at the back of a 3dMD head."""
    rng = np.random.default_rng(seed)
    angle = np.linspace(0, 2 * np.pi, cols, endpoint=False)
    height = np.linspace(0, 200, rows)
    a, h = np.meshgrid(angle, height)
    vertices = np.stack([100 * np.cos(a), h, 100 * np.sin(a)], -1).reshape(-1, 3)
    vertices += rng.normal(0, 0.5, vertices.shape)
    grid = np.arange(rows * cols).reshape(rows, cols)
    wrapped = np.concatenate([grid, grid[:, :1]], axis=1)  # v index per uv column
    u, v = np.meshgrid(np.linspace(0, 1, cols + 1), np.linspace(0, 1, rows))
    uvs = np.stack([u, v], -1).reshape(-1, 2)
    uv_grid = np.arange(rows * (cols + 1)).reshape(rows, cols + 1)

    def quads_to_tris(g):
        a, b = g[:-1, :-1].ravel(), g[:-1, 1:].ravel()
        c, d = g[1:, 1:].ravel(), g[1:, :-1].ravel()
        return np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])

    faces_v = quads_to_tris(wrapped)
    faces_vt = quads_to_tris(uv_grid)
    if not seam:
        faces_v = quads_to_tris(grid)
        uvs = np.stack([u[:, :cols], v[:, :cols]], -1).reshape(-1, 2)
        faces_vt = faces_v
    return vertices, uvs, faces_v, faces_vt


def parse_text(path):
    """The expected arrays, from the file text with Python's float()."""
    v, vt, fv, ft = [], [], [], []
    for line in open(path):
        parts = line.split()
        if parts and parts[0] == "v":
            v.append([float(t) for t in parts[1:4]])
        elif parts and parts[0] == "vt":
            vt.append([float(t) for t in parts[1:3]])
        elif parts and parts[0] == "f":
            corners = [c.split("/") for c in parts[1:]]
            fv.append([int(c[0]) - 1 for c in corners])
            ft.append([int(c[1]) - 1 for c in corners])
    return np.array(v), np.array(vt), np.array(fv), np.array(ft)


def test_round_trip_with_seams(tmp_path):
    vertices, uvs, faces_v, faces_vt = cylinder(12, 16)
    path = tmp_path / "frame.obj"
    write_obj(path, vertices, uvs, faces_v, faces_vt, header="3dMD\nframe 1",
              mtllib="frame.mtl")
    mesh = read_obj(path)
    assert isinstance(mesh, ObjMesh)
    assert mesh.source == str(path)
    assert mesh.vertices.dtype == np.float64 and mesh.vertices.shape == (12 * 16, 3)
    assert mesh.uvs.shape == (12 * 17, 2)
    assert mesh.faces_v.dtype == np.int32 and mesh.faces_v.shape == faces_v.shape
    np.testing.assert_array_equal(mesh.faces_v, faces_v)
    np.testing.assert_array_equal(mesh.faces_vt, faces_vt)
    # %.4f rounding: within half a unit of the last written digit
    assert np.abs(mesh.vertices - vertices).max() <= 0.5e-4 + 1e-12
    assert np.abs(mesh.uvs - uvs).max() <= 0.5e-6 + 1e-12
    assert mesh.normals is None and mesh.faces_vn is None


def test_seams_match_file_text(tmp_path):
    vertices, uvs, faces_v, faces_vt = cylinder(6, 9)
    path = tmp_path / "seam.obj"
    write_obj(path, vertices, uvs, faces_v, faces_vt)
    v, vt, fv, ft = parse_text(path)
    mesh = read_obj(path)
    np.testing.assert_array_equal(mesh.vertices, v)  # bit for bit
    np.testing.assert_array_equal(mesh.uvs, vt)
    np.testing.assert_array_equal(mesh.faces_v, fv)
    np.testing.assert_array_equal(mesh.faces_vt, ft)
    # the seam is real: some v is used with two different vt
    pairs = np.unique(np.stack([mesh.faces_v.ravel(), mesh.faces_vt.ravel()], 1), axis=0)
    assert len(pairs) > len(np.unique(pairs[:, 0]))
    seam_uvs = mesh.uvs[mesh.faces_vt[mesh.faces_v == 0]]
    assert {0.0, 1.0} <= set(seam_uvs[:, 0].tolist())


def test_same_as_trimesh_on_seamless_mesh(tmp_path):
    vertices, uvs, faces_v, _ = cylinder(10, 14, seam=False)
    path = tmp_path / "seamless.obj"
    write_obj(path, vertices, uvs, faces_v)
    mesh = read_obj(path)
    reference = trimesh.load(path, process=False, maintain_order=True)
    np.testing.assert_array_equal(mesh.vertices, reference.vertices)
    np.testing.assert_array_equal(mesh.faces_v, reference.faces)
    np.testing.assert_array_equal(mesh.uvs, reference.visual.uv)


def test_every_syntax_form():
    text = (
        b"# comment line\r\n"
        b"mtllib head.mtl\r\n"
        b"o head\r\n"
        b"\r\n"
        b"v 1 2 3 1.0\r\n"                 # w column
        b"v  4.5\t-5e-1 6E+2 0.1 0.2 0.3\r\n"  # colours, tab, exponents
        b"v +0.25 .5 7. # inline comment\r\n"
        b"v -1 -2 -3\r\n"
        b"vt 0.5 0.25 0\r\n"               # 3-column vt
        b"vt 1 1\r\n"
        b"vt 0 0\r\n"
        b"vt 0.75 0.5\r\n"
        b"vn 0 0 1\r\n"
        b"vn 0 1 0\r\n"
        b"g front\r\n"
        b"usemtl skin\r\n"
        b"s 1\r\n"
        b"f 1/1/1 2/2/1 3/3/2 4/4/2\r\n"   # quad -> 2 triangles
        b"f -4/-4/-2 -3/-3/-2 -1/-1/-1\r\n"  # relative indices
        b"s off\r\n"
        b"l 1 2\r\n"
    )
    mesh = read_obj(text, source="forms.obj")
    np.testing.assert_array_equal(
        mesh.vertices, [[1, 2, 3], [4.5, -0.5, 600], [0.25, 0.5, 7], [-1, -2, -3]])
    np.testing.assert_array_equal(mesh.uvs, [[0.5, 0.25], [1, 1], [0, 0], [0.75, 0.5]])
    np.testing.assert_array_equal(mesh.normals, [[0, 0, 1], [0, 1, 0]])
    np.testing.assert_array_equal(mesh.faces_v, [[0, 1, 2], [0, 2, 3], [0, 1, 3]])
    np.testing.assert_array_equal(mesh.faces_vt, [[0, 1, 2], [0, 2, 3], [0, 1, 3]])
    np.testing.assert_array_equal(mesh.faces_vn, [[0, 0, 1], [0, 1, 1], [0, 0, 1]])
    assert mesh.source == "forms.obj"


@pytest.mark.parametrize("face, expect_vt, expect_vn", [
    (b"f 1 2 3", False, False),
    (b"f 1/1 2/2 3/3", True, False),
    (b"f 1/1/1 2/2/1 3/3/1", True, True),
    (b"f 1//1 2//1 3//1", False, True),
])
def test_face_index_forms(face, expect_vt, expect_vn):
    text = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nvt 1 0\nvt 0 1\nvn 0 0 1\n" + face + b"\n"
    mesh = read_obj(text)
    np.testing.assert_array_equal(mesh.faces_v, [[0, 1, 2]])
    assert (mesh.faces_vt is not None) == expect_vt
    assert (mesh.faces_vn is not None) == expect_vn
    if expect_vt:
        np.testing.assert_array_equal(mesh.faces_vt, [[0, 1, 2]])


def test_polygon_fan_triangulation():
    text = b"".join(b"v %d 0 0\n" % k for k in range(6)) + b"f 1 2 3 4 5 6\n"
    mesh = read_obj(text)
    np.testing.assert_array_equal(
        mesh.faces_v, [[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5]])
    assert mesh.faces_vt is None


def test_floats_equal_python_float_bit_for_bit():
    rng = np.random.default_rng(7)
    values = np.concatenate([
        rng.normal(0, 100, 400), rng.uniform(-1, 1, 200) * 10.0 ** rng.integers(-30, 30, 200),
        [0.0, -0.0, 1e22, 1e-22, 9007199254740993.0, 5e-324, 1.7976931348623157e308],
    ])
    formats = ["%.4f", "%.6f", "%.15g", "%.17g", "%.6e", "%.3E", "%r"]
    tokens = []
    for k, value in enumerate(values):
        fmt = formats[k % len(formats)]
        tokens.append(repr(float(value)) if fmt == "%r" else fmt % value)
    tokens += ["1e-3", "1.5E+02", "+7", "-.5", "5.", "0.000000000000000000001234",
               "123456789012345678901234567890", "1" * 30 + ".5", "2.5e-400"]
    while len(tokens) % 3:
        tokens.append("0")
    lines = [f"v {a} {b} {c}" for a, b, c in zip(*[iter(tokens)] * 3)]
    mesh = read_obj("\n".join(lines).encode())
    expected = np.array([float(t) for t in tokens]).reshape(-1, 3)
    assert mesh.vertices.tobytes() == expected.tobytes()


def _write(tmp_path, name, text: bytes):
    path = tmp_path / name
    path.write_bytes(text)
    return path


BAD_OBJ = [
    ("truncated_number.obj", b"v 1 2 3\nv 4 5 6\nv 7 8 9.5e", 3, "bad number"),
    ("truncated_coords.obj", b"v 1 2 3\nv 4 5", 2, "needs at least 3"),
    ("two_corners.obj", b"v 1 2 3\nv 4 5 6\nf 1 2\n", 3, "needs at least 3"),
    ("garbage.obj", b"v 1 2 3\nv 1 x2 3\n", 2, "bad number 'x2'"),
    ("garbage_face.obj", b"v 1 2 3\nf 1 1 a\n", 2, "bad face corner 'a'"),
    ("binary.obj", b"v 1 2 3\n\x89PNG\x00\n", 2, "unrecognised statement"),
    ("zero_index.obj", b"v 1 2 3\nv 1 2 3\nf 0 1 2\n", 3, "index 0"),
    ("high_index.obj", b"v 1 2 3\nv 1 2 3\nf 1 2 3\n", 3, "beyond the 2"),
    ("huge_index.obj", b"v 1 2 3\nf 1 1 99999999999999999999999\n", 2, "beyond"),
    ("high_vt.obj", b"v 1 2 3\nvt 0 0\nf 1/1 1/2 1/1\n", 3, "vt beyond"),
    ("low_relative.obj", b"v 1 2 3\nv 1 2 3\nf -1 -2 -3\n", 3, "before the first v"),
    ("nan.obj", b"v 1 2 3\nv nan 2 3\n", 2, "non-finite"),
    ("inf.obj", b"v 1 2 3\nv 1 -inf 3\n", 2, "non-finite"),
    ("overflow.obj", b"v 1 2 3\nv 1 2 1e999\n", 2, "non-finite"),
    ("mixed_line.obj", b"v 1 2 3\nvt 0 0\nf 1/1 1 1/1\n", 3, "mixes index forms"),
    ("mixed_file.obj", b"v 1 2 3\nvt 0 0\nf 1/1 1/1 1/1\nf 1 1 1\n", 4, "from line 3"),
    ("few_vt.obj", b"v 1 2 3\nvt 0.5\n", 2, "needs at least 2"),
]


@pytest.mark.parametrize("name, text, line, reason", BAD_OBJ)
def test_malformed_files_raise_input_error(tmp_path, name, text, line, reason):
    path = _write(tmp_path, name, text)
    with pytest.raises(InputError) as info:
        read_obj(path)
    assert info.value.line == line
    assert info.value.source == str(path)
    message = str(info.value)
    assert f"{name}:{line}:" in message
    assert reason in message


@pytest.mark.parametrize("text", [b"", b"# only a comment\n", b"vt 0 0\nvt 1 1\n"])
def test_no_vertices(tmp_path, text):
    path = _write(tmp_path, "empty.obj", text)
    with pytest.raises(InputError, match="empty.obj: no vertices"):
        read_obj(path)


def test_missing_file_is_input_error(tmp_path):
    with pytest.raises(InputError, match="missing.obj"):
        read_obj(tmp_path / "missing.obj")


def test_every_truncation_of_a_file_parses_or_raises_input_error(tmp_path):
    vertices, uvs, faces_v, faces_vt = cylinder(3, 4)
    path = tmp_path / "small.obj"
    write_obj(path, vertices, uvs, faces_v, faces_vt)
    data = path.read_bytes()
    outcomes = {"parsed": 0, "error": 0}
    for cut in range(len(data)):
        try:
            mesh = read_obj(data[:cut], source="cut.obj")
        except InputError as exc:
            assert str(exc).startswith("cut.obj")
            outcomes["error"] += 1
        else:
            assert np.isfinite(mesh.vertices).all()
            assert mesh.faces_v.max(initial=-1) < len(mesh.vertices)
            outcomes["parsed"] += 1
    assert outcomes["error"] > 0 and outcomes["parsed"] > 0
