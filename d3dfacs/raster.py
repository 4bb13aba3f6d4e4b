"""Triangle rasterisation in image space, with barycentric interpolation.

This is the core of the paper's Step 1 (a 3D image ``I3D(u) = x``) and is
also used to render synthetic textures and to sample piecewise-affine warps.
Pixel centres follow ``schemas/conventions.md``: pixel ``[row, col]`` is
centred on ``(x, y) = (col, row)``.
"""
from __future__ import annotations

import numba
import numpy as np

# Pixels exactly on a shared edge belong to both triangles; the later face
# wins. A small tolerance keeps pixels on an edge from falling through the
# crack between two triangles because of rounding.
_EDGE_EPS = 1e-9


@numba.njit(cache=True, nogil=True)
def _rasterise(points, faces, height, width, face_index, barycentric):
    for f in range(faces.shape[0]):
        a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
        ax, ay = points[a, 0], points[a, 1]
        bx, by = points[b, 0], points[b, 1]
        cx, cy = points[c, 0], points[c, 1]
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if not (abs(area) > 1e-12):  # degenerate, or NaN coordinates
            continue
        inv_area = 1.0 / area
        x0 = max(int(np.ceil(min(ax, bx, cx))), 0)
        x1 = min(int(np.floor(max(ax, bx, cx))), width - 1)
        y0 = max(int(np.ceil(min(ay, by, cy))), 0)
        y1 = min(int(np.floor(max(ay, by, cy))), height - 1)
        for y in range(y0, y1 + 1):
            for x in range(x0, x1 + 1):
                wa = ((bx - x) * (cy - y) - (by - y) * (cx - x)) * inv_area
                wb = ((cx - x) * (ay - y) - (cy - y) * (ax - x)) * inv_area
                wc = 1.0 - wa - wb
                if wa >= -_EDGE_EPS and wb >= -_EDGE_EPS and wc >= -_EDGE_EPS:
                    face_index[y, x] = f
                    barycentric[y, x, 0] = wa
                    barycentric[y, x, 1] = wb
                    barycentric[y, x, 2] = wc


@numba.njit(cache=True, nogil=True)
def _interpolate(face_index, barycentric, faces, attributes, fill, out):
    height, width = face_index.shape
    channels = attributes.shape[1]
    for y in range(height):
        for x in range(width):
            f = face_index[y, x]
            if f < 0:
                for k in range(channels):
                    out[y, x, k] = fill
                continue
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            wa, wb, wc = barycentric[y, x, 0], barycentric[y, x, 1], barycentric[y, x, 2]
            for k in range(channels):
                out[y, x, k] = (wa * attributes[a, k] + wb * attributes[b, k]
                                + wc * attributes[c, k])


def rasterise_faces(points_px: np.ndarray, faces: np.ndarray,
                    shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Find which triangle covers each pixel centre, and where within it.

    Parameters
    ----------
    points_px : (n_points, 2) float array
        Triangle corners as ``(x, y)`` pixels.
    faces : (n_faces, 3) int array
        0-based indices into ``points_px``. Either winding is accepted;
        degenerate (zero-area) triangles and those with NaN corners cover
        nothing.
    shape : (height, width)

    Returns
    -------
    face_index : (height, width) int32
        Covering face, or -1.
    barycentric : (height, width, 3) float64
        Weights of the face's three corners at the pixel centre (zero where
        ``face_index`` is -1).
    """
    height, width = int(shape[0]), int(shape[1])
    face_index = np.full((height, width), -1, dtype=np.int32)
    barycentric = np.zeros((height, width, 3), dtype=np.float64)
    _rasterise(np.ascontiguousarray(points_px, dtype=np.float64),
               np.ascontiguousarray(faces, dtype=np.int64),
               height, width, face_index, barycentric)
    return face_index, barycentric


def interpolate(face_index: np.ndarray, barycentric: np.ndarray, faces: np.ndarray,
                attributes: np.ndarray, *, fill: float = 0.0,
                dtype=np.float32) -> np.ndarray:
    """Interpolate per-corner attributes at every rasterised pixel.

    Parameters
    ----------
    face_index, barycentric
        From :func:`rasterise_faces`.
    faces : (n_faces, 3) int array
        Indices into ``attributes`` of each face's corners. This may differ
        from the faces that were rasterised (for example, rasterise the
        texture-coordinate faces and interpolate xyz through the vertex
        faces), but must have the same number of rows.
    attributes : (n, channels) float array
    fill : float
        Value where no face covers the pixel.

    Returns
    -------
    (height, width, channels) array of ``dtype``
    """
    attributes = np.ascontiguousarray(attributes, dtype=np.float64)
    if attributes.ndim == 1:
        attributes = attributes[:, None]
    out = np.empty(face_index.shape + (attributes.shape[1],), dtype=dtype)
    _interpolate(face_index, barycentric, np.ascontiguousarray(faces, dtype=np.int64),
                 attributes, fill, out)
    return out


def uv_to_px(uvs: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """OBJ texture coordinates (t upward, in [0, 1]) to ``(x, y)`` pixels."""
    height, width = shape
    uvs = np.asarray(uvs, dtype=np.float64)
    return np.stack([uvs[:, 0] * width - 0.5, (1.0 - uvs[:, 1]) * height - 0.5], axis=1)


def px_to_uv(points_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`uv_to_px`."""
    height, width = shape
    points_px = np.asarray(points_px, dtype=np.float64)
    return np.stack([(points_px[:, 0] + 0.5) / width,
                     1.0 - (points_px[:, 1] + 0.5) / height], axis=1)
