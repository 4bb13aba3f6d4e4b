"""Wavefront OBJ meshes, as the 3dMD capture system writes them.

The reader is a two-pass numba byte parser over the whole file: the first
pass counts ``v``/``vt``/``vn`` lines and face triangles so that every
output array is allocated once at its final size, the second pass parses.
Numbers are parsed exactly (see :func:`._obj_kernels._parse_float`) and any
token outside the exact fast path is re-parsed by Python's ``float``, so the
result is bit for bit what ``float(token)`` gives.

The kernels live in :mod:`d3dfacs.io._obj_kernels`, imported by the first
:func:`read_obj`: the writer and the input helpers that the other readers
share come without numba (issue 15, cold start).
"""
from __future__ import annotations

import io
import os
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

# --------------------------------------------------------------------------
# Input helpers shared by the raw-format readers
# --------------------------------------------------------------------------


def _input_bytes(path_or_bytes, source: str | None) -> tuple[bytes, str]:
    """The whole input as bytes, and a label for error messages."""
    if isinstance(path_or_bytes, (bytes, bytearray, memoryview)):
        return bytes(path_or_bytes), source or "<bytes>"
    if hasattr(path_or_bytes, "read"):
        data = path_or_bytes.read()
        if isinstance(data, str):
            data = data.encode("utf-8")
        label = source or str(getattr(path_or_bytes, "name", "<stream>"))
        return bytes(data), label
    label = source or os.fspath(path_or_bytes)
    try:
        with open(path_or_bytes, "rb") as f:
            return f.read(), str(label)
    except OSError as exc:
        raise InputError(f"cannot read file: {exc.strerror or exc}", source=label) from exc


# --------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------


def _rows(fmt: str, array: np.ndarray) -> bytes:
    # One %-format over the whole block: the same bytes as np.savetxt, ~6x
    # faster, because savetxt formats row by row in Python.
    if len(array) == 0:
        return b""
    return (((fmt + "\n") * len(array)) % tuple(array.ravel().tolist())).encode()


def write_obj(path: str | os.PathLike, vertices_mm: np.ndarray, uvs: np.ndarray,
              faces_v: np.ndarray, faces_vt: np.ndarray | None = None,
              *, header: str = "", mtllib: str | None = None, material: str | None = None,
              colours: np.ndarray | None = None) -> None:
    """Write a textured triangle mesh.

    Parameters
    ----------
    path : path-like
    vertices_mm : (n_vertices, 3) float array
        Positions in millimetres.
    uvs : (n_uvs, 2) float array
        Texture coordinates in [0, 1]; v runs upward (OBJ convention).
    faces_v : (n_faces, 3) int array
        0-based vertex indices.
    faces_vt : (n_faces, 3) int array, optional
        0-based texture-coordinate indices; defaults to ``faces_v`` (which
        requires ``n_uvs == n_vertices``). Differ from ``faces_v`` at seams.
    header : str
        Comment lines written at the top.
    mtllib : str, optional
        Material library name to reference.
    material : str, optional
        ``usemtl`` name (of a material in ``mtllib``) for every face.
    colours : (n_vertices, 3) uint8, optional
        Vertex colours, written as ``v x y z r g b`` with r, g, b in [0, 1]
        (the extension MeshLab, Blender and trimesh read).
    """
    faces_v = np.asarray(faces_v, dtype=np.int64)
    faces_vt = faces_v if faces_vt is None else np.asarray(faces_vt, dtype=np.int64)
    if faces_vt.shape != faces_v.shape:
        raise ValueError("faces_vt must have the shape of faces_v")
    face_table = np.empty((faces_v.shape[0], 6), dtype=np.int64)
    face_table[:, 0::2] = faces_v + 1
    face_table[:, 1::2] = faces_vt + 1
    parts = [b"".join(f"# {line}\n".encode() for line in header.splitlines())]
    if mtllib:
        parts.append(f"mtllib {mtllib}\n".encode())
    vertices = np.asarray(vertices_mm, dtype=np.float64)
    if colours is None:
        parts.append(_rows("v %.4f %.4f %.4f", vertices))
    else:
        # 6 decimals keep every 8-bit level: round(255 * c) recovers it.
        parts.append(_rows("v %.4f %.4f %.4f %.6f %.6f %.6f", np.hstack(
            [vertices, np.asarray(colours, dtype=np.float64).reshape(-1, 3) / 255.0])))
    parts.append(_rows("vt %.6f %.6f", np.asarray(uvs, dtype=np.float64)))
    if material:
        parts.append(f"usemtl {material}\n".encode())
    parts.append(_rows("f %d/%d %d/%d %d/%d", face_table))
    with open(path, "wb") as f:
        f.write(b"".join(parts))


# --------------------------------------------------------------------------
# Reader
# --------------------------------------------------------------------------


@dataclass(frozen=True)
class ObjMesh:
    """A triangulated OBJ mesh, with 0-based index arrays.

    Attributes
    ----------
    vertices : (n_vertices, 3) float64
        ``v`` positions, in the file's unit (millimetres for 3dMD).
    uvs : (n_uvs, 2) float64
        The first two columns of ``vt``; ``t`` runs upward.
    faces_v : (n_faces, 3) int32
        Vertex indices of each triangle (polygons are fan-triangulated).
    faces_vt : (n_faces, 3) int32 or None
        Texture-coordinate indices, or None if the faces have none.
    normals : (n_normals, 3) float64 or None
        ``vn`` vectors, or None if the file has none.
    faces_vn : (n_faces, 3) int32 or None
        Normal indices, or None if the faces have none.
    source : str
        The file the mesh was read from.
    """

    vertices: np.ndarray
    uvs: np.ndarray
    faces_v: np.ndarray
    faces_vt: np.ndarray | None
    normals: np.ndarray | None = None
    faces_vn: np.ndarray | None = None
    source: str = ""


# Face index forms: v, v/vt, v/vt/vn, v//vn
_FORM_NAMES = ("v", "v/vt", "v/vt/vn", "v//vn")

# Error codes returned by the parser (the Python side words them)
from ._obj_codes import (_E_CORNER, _E_FEW_COORDS, _E_FEW_CORNERS, _E_INDEX_HIGH,  # noqa: E402
                         _E_INDEX_LOW, _E_INDEX_TOKEN, _E_INDEX_ZERO, _E_MIXED_FILE,
                         _E_MIXED_LINE, _E_NUMBER, _E_STATEMENT)

_KIND_NAMES = ("v", "vt", "vn")
_NEEDED = (3, 2, 3)


def _token_text(data: bytes, start: int, stop: int) -> str:
    text = data[start:stop].decode("utf-8", "replace")
    return text if len(text) <= 40 else text[:37] + "..."


def _is_non_finite(token: str) -> bool:
    try:
        return not np.isfinite(float(token))
    except ValueError:
        return False


def _raise_parse_error(err: np.ndarray, data: bytes, label: str) -> None:
    code, line, start, stop, a, b, c = (int(x) for x in err[:7])
    token = _token_text(data, start, stop)
    truncated = stop >= len(data) and not data.endswith((b"\n", b"\r"))
    if code == _E_NUMBER:
        kind = _KIND_NAMES[c]
        if _is_non_finite(token):
            reason = f"non-finite {kind} coordinate {token!r}"
        else:
            reason = f"bad number {token!r} in '{kind}' statement (coordinate {a + 1})"
    elif code == _E_FEW_COORDS:
        kind = _KIND_NAMES[c]
        reason = f"'{kind}' statement has {a} coordinates, needs at least {b}"
    elif code == _E_FEW_CORNERS:
        reason = f"face has {a} corners, needs at least 3"
    elif code == _E_INDEX_TOKEN:
        reason = f"bad face corner {token!r} (expected v, v/vt, v/vt/vn or v//vn)"
    elif code == _E_INDEX_ZERO:
        reason = f"face index 0 in {token!r} (OBJ indices start at 1)"
    elif code == _E_INDEX_HIGH:
        reason = (f"face corner {token!r} refers to {_KIND_NAMES[a]} beyond the "
                  f"{b} in the file")
    elif code == _E_INDEX_LOW:
        reason = (f"relative face corner {token!r} reaches before the first "
                  f"{_KIND_NAMES[a]} ({b} defined so far)")
    elif code == _E_MIXED_LINE:
        reason = (f"face mixes index forms: {token!r} is {_FORM_NAMES[b]}, earlier "
                  f"corners are {_FORM_NAMES[a]}")
    elif code == _E_MIXED_FILE:
        reason = (f"face corner {token!r} is {_FORM_NAMES[b]} but the faces from "
                  f"line {c} on are {_FORM_NAMES[a]}")
    elif code == _E_STATEMENT:
        reason = f"unrecognised statement {token!r}"
    else:
        reason = "inconsistent line counts (internal error)"
    if truncated and code in (_E_NUMBER, _E_FEW_COORDS, _E_FEW_CORNERS, _E_INDEX_TOKEN):
        reason += " (file truncated?)"
    raise InputError(reason, source=label, line=line)


def _reparse_rows(array: np.ndarray, offsets: np.ndarray, kind: int,
                  data: bytes, buffer: np.ndarray, label: str) -> None:
    """Re-parse with Python ``float`` the rows whose tokens left the fast path."""
    from ._obj_kernels import _line_number
    rows = np.flatnonzero(np.isnan(array).any(axis=1))
    needed = _NEEDED[kind]
    for row in rows:
        start = int(offsets[row])
        end = data.find(b"\n", start)
        text = data[start:None if end < 0 else end].split(b"#", 1)[0].decode("ascii")
        tokens = text.split()[1:needed + 1]
        for col, token in enumerate(tokens):
            value = float(token)
            if not np.isfinite(value):
                raise InputError(f"non-finite {_KIND_NAMES[kind]} coordinate {token!r}",
                                 source=label, line=int(_line_number(buffer, start)))
            array[row, col] = value


def read_obj(path_or_bytes, *, source: str | None = None) -> ObjMesh:
    """Read a Wavefront OBJ mesh.

    Parameters
    ----------
    path_or_bytes : path-like, bytes or binary file object
    source : str, optional
        Label for error messages (defaults to the path).

    Returns
    -------
    ObjMesh
        Polygons fan-triangulated, indices 0-based, relative (negative)
        indices resolved.

    Raises
    ------
    InputError
        Naming the file and line, for a bad number, a non-finite coordinate,
        too few coordinates or face corners, a bad or out-of-range face
        index, mixed face index forms, an unrecognised statement, or a file
        without vertices. See ``schemas/raw_formats.md``.
    """
    from ._obj_kernels import _parse, _scan
    data, label = _input_bytes(path_or_bytes, source)
    buffer = np.frombuffer(data, dtype=np.uint8)
    nv, nvt, nvn, ntri = (int(x) for x in _scan(buffer))
    vertices = np.empty((nv, 3), dtype=np.float64)
    uvs = np.empty((nvt, 2), dtype=np.float64)
    normals = np.empty((nvn, 3), dtype=np.float64)
    faces = np.empty((3, ntri, 3), dtype=np.int32)
    offsets = np.empty((3, max(nv, nvt, nvn)), dtype=np.int64)
    err = np.zeros(8, dtype=np.int64)
    form = int(_parse(buffer, vertices, uvs, normals, faces[0], faces[1], faces[2],
                      err, offsets))
    if err[0] == _E_CORNER:
        from ._obj_corner import word_corner_error
        word_corner_error(buffer, err, (nv, nvt, nvn))
    if err[0]:
        _raise_parse_error(err, data, label)
    if nv == 0:
        raise InputError("no vertices ('v' statements) in the file", source=label)
    for kind, array in enumerate((vertices, uvs, normals)):
        _reparse_rows(array, offsets[kind], kind, data, buffer, label)
    has_vt = form in (1, 2)
    has_vn = form in (2, 3)
    return ObjMesh(
        vertices=vertices,
        uvs=uvs,
        faces_v=faces[0],
        faces_vt=faces[1] if has_vt else None,
        normals=normals if nvn else None,
        faces_vn=faces[2] if has_vn else None,
        source=label,
    )
