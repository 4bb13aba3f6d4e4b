"""Wavefront OBJ meshes, as the 3dMD capture system writes them."""
from __future__ import annotations

import io
import os

import numpy as np


def _rows(fmt: str, array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.savetxt(buffer, array, fmt=fmt)
    return buffer.getvalue()


def write_obj(path: str | os.PathLike, vertices_mm: np.ndarray, uvs: np.ndarray,
              faces_v: np.ndarray, faces_vt: np.ndarray | None = None,
              *, header: str = "", mtllib: str | None = None) -> None:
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
    parts.append(_rows("v %.4f %.4f %.4f", np.asarray(vertices_mm, dtype=np.float64)))
    parts.append(_rows("vt %.6f %.6f", np.asarray(uvs, dtype=np.float64)))
    parts.append(_rows("f %d/%d %d/%d %d/%d", face_table))
    with open(path, "wb") as f:
        f.write(b"".join(parts))
