"""PLY meshes, as in the public FLAME-registered D3DFACS release."""
from __future__ import annotations

import os

import numpy as np


def write_ply(path: str | os.PathLike, vertices: np.ndarray, faces: np.ndarray) -> None:
    """Write a binary little-endian PLY triangle mesh.

    Parameters
    ----------
    path : path-like
    vertices : (n_vertices, 3) float array
        Positions, written as float32 in whatever unit they are in (the
        FLAME release uses metres).
    faces : (n_faces, 3) int array
        0-based vertex indices.
    """
    vertices = np.ascontiguousarray(vertices, dtype="<f4")
    faces = np.asarray(faces, dtype="<i4")
    header = (
        "ply\nformat binary_little_endian 1.0\n"
        f"element vertex {len(vertices)}\n"
        "property float x\nproperty float y\nproperty float z\n"
        f"element face {len(faces)}\n"
        "property list uchar int vertex_indices\nend_header\n"
    ).encode("ascii")
    face_records = np.empty(len(faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    face_records["n"] = 3
    face_records["idx"] = faces
    with open(path, "wb") as f:
        f.write(header)
        f.write(vertices.tobytes())
        f.write(face_records.tobytes())
