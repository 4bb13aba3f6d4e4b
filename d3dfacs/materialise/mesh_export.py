"""Mesh files with their appearance: OBJ + MTL + PNG, PLY with colours, GLB.

One frame of a stage becomes files that common viewers (MeshLab, Blender,
Open3D, trimesh, three.js) open with its look:

``obj``
    ``<frame>.obj`` with ``vt`` texture coordinates and, where the stage has
    per-vertex colours, ``v x y z r g b``; where the frame has a texture
    (raw frames; the registered texture for ``meshes:``), ``<frame>.mtl``
    (``map_Kd``) and ``<frame>.png``. A registered mesh's texture is made to
    agree with its vertex colours (:func:`texture_for_vertex_colours`): the
    pixels its frame's scan does not cover are painted with the filled
    vertex colours, never left black under a filled vertex.
``ply``
    Binary PLY with per-vertex ``red green blue`` (uchar), the vertices and
    faces of the OBJ: the standard colour properties, which trimesh reads
    as ``visual.vertex_colors`` and Open3D and MeshLab as vertex colours.
    Raw frames' colours are the texture's pixel at each vertex's UV
    (nearest pixel centre; a seam vertex's UV is that of its first face
    corner, :func:`vertex_uvs`). Texture coordinates ``s t`` are written
    only for a mesh without colours: a PLY with both is read by trimesh as
    a texture with a placeholder image, its colours put aside; use the OBJ
    for texturing.
``glb``
    glTF binary (through trimesh) with vertex colours, for registered meshes
    (``meshes:<method>``): one topology for every frame.

Colours are 8-bit sRGB as stored; texture PNGs are the stored RGB pixels,
row 0 at the top (``schemas/conventions.md``).
"""
from __future__ import annotations

import os

import numpy as np

from ..errors import ParameterError
from ..geometry.raster import rasterise_interpolate, uv_to_px

MESH_FORMATS = ("obj", "ply", "glb")


def vertex_uvs(n_vertices: int, faces_v: np.ndarray, faces_vt: np.ndarray | None,
               uvs: np.ndarray) -> np.ndarray:
    """One texture coordinate per vertex: that of the first face corner using it.

    Away from seams a vertex has one ``vt``; at a seam its ``vt`` differ but
    show the same skin point, so any one gives the vertex's colour. Vertices
    no face uses get NaN.

    Returns
    -------
    (n_vertices, 2) float32
    """
    faces_v = np.asarray(faces_v, dtype=np.int64).ravel()
    faces_vt = faces_v if faces_vt is None else np.asarray(faces_vt, dtype=np.int64).ravel()
    out = np.full((n_vertices, 2), np.nan, np.float32)
    # Reversed, so that the first corner's vt is written last and kept.
    out[faces_v[::-1]] = np.asarray(uvs, dtype=np.float32)[faces_vt[::-1]]
    return out


def texture_colours(texture: np.ndarray, uvs: np.ndarray) -> np.ndarray:
    """(n, 3) uint8: the texture pixel whose centre is nearest each UV; a UV
    off the image takes the nearest edge pixel, a non-finite one pixel
    [0, 0]. Clipped as floats before the cast, which is undefined for a
    float past int64 (a finite ``vt`` of 1e20 is valid OBJ)."""
    rows, cols = _nearest_pixels(uvs, texture.shape[:2])
    return texture[rows, cols]


def _nearest_pixels(uvs: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of the pixel whose centre is nearest each UV (as texture_colours)."""
    rows, cols = shape
    px = np.nan_to_num(uv_to_px(np.asarray(uvs, dtype=np.float64), (rows, cols)),
                       nan=0.0, posinf=np.inf, neginf=-np.inf)
    px = np.rint(np.clip(px, 0.0, [cols - 1.0, rows - 1.0])).astype(np.int64)
    return px[:, 1], px[:, 0]


def texture_for_vertex_colours(texture: np.ndarray, covered: np.ndarray, uvs: np.ndarray,
                               faces: np.ndarray, colours: np.ndarray) -> np.ndarray:
    """A registered frame's texture made to agree with its mesh's vertex colours.

    Where the frame's scan covers the texture, its pixels are kept. The
    uncovered pixels inside the mesh's UV triangles take the vertex colours
    interpolated across the triangle (the filled colours of filled
    vertices); the uncovered pixels beyond the mesh take the nearest such
    pixel, so a renderer's filtering never blends in black. Last, the pixel
    nearest each vertex's UV takes the vertex's colour, so that sampling
    the texture at a vertex gives its colour (where covered they already
    agree up to the sampling's rounding, :func:`~d3dfacs.transforms.views.
    sample_frames`).

    Parameters
    ----------
    texture : (rows, cols, 3) uint8
    covered : (rows, cols) bool
        The texture's pixels the frame's registered scan covers.
    uvs : (n, 2) float
        Per-vertex OBJ texture coordinates into ``texture``.
    faces : (f, 3) int
    colours : (n, 3) uint8

    Returns
    -------
    (rows, cols, 3) uint8
    """
    shape = texture.shape[:2]
    covered = np.asarray(covered, bool)
    if covered.shape != shape:
        raise ParameterError(f"texture mask has shape {covered.shape}, the texture {shape}")
    out = np.array(texture, dtype=np.uint8, copy=True)
    face_index, painted = rasterise_interpolate(uv_to_px(uvs, shape), faces, faces,
                                                np.asarray(colours, np.float64), shape)
    hole = ~covered & (face_index >= 0)
    out[hole] = np.clip(np.rint(painted[hole]), 0, 255).astype(np.uint8)
    known = covered | hole
    if known.any() and not known.all():
        from scipy import ndimage
        near_y, near_x = ndimage.distance_transform_edt(~known, return_distances=False,
                                                       return_indices=True)
        out[~known] = out[near_y[~known], near_x[~known]]
    rows, cols = _nearest_pixels(uvs, shape)
    out[rows, cols] = colours
    return out


def _write_png(path: str, rgb: np.ndarray) -> None:
    import cv2
    if not cv2.imwrite(path, np.ascontiguousarray(np.asarray(rgb, np.uint8)[..., ::-1])):
        raise OSError(f"{path}: could not write the PNG")


def export_frame(path_stem: str, fmt: str, vertices_mm, uvs, faces_v, faces_vt=None, *,
                 texture=None, colours=None, texture_mask=None,
                 header: str = "") -> list[str]:
    """Write one frame's mesh as ``fmt``; returns the paths written.

    Parameters
    ----------
    path_stem : str
        Path without extension (``OUT/Joe/12+25/raw/000123``).
    fmt : {"obj", "ply", "glb"}
    vertices_mm : (n, 3) float
    uvs : (m, 2) float or None
        OBJ ``(s, t)``, ``t`` upward.
    faces_v, faces_vt : (n_faces, 3) int
        ``faces_vt`` indexes ``uvs``; ``None`` when ``uvs`` are per vertex.
    texture : (rows, cols, 3) uint8, optional
        The frame's UV texture.
    colours : (n, 3) uint8, optional
        Per-vertex colours.
    texture_mask : (rows, cols) bool, optional
        The texture's pixels the frame's scan covers. Given with per-vertex
        ``uvs`` and ``colours`` (a registered mesh), the OBJ's texture is
        :func:`texture_for_vertex_colours`.
    header : str
        A comment for formats that have comments.
    """
    if fmt not in MESH_FORMATS:
        raise ParameterError(f"mesh format must be one of {', '.join(MESH_FORMATS)}, not {fmt!r}")
    vertices = np.asarray(vertices_mm)
    if fmt == "obj":
        if (texture is not None and texture_mask is not None and colours is not None
                and uvs is not None and faces_vt is None):
            texture = texture_for_vertex_colours(texture, texture_mask, uvs, faces_v, colours)
        return _export_obj(path_stem, vertices, uvs, faces_v, faces_vt, texture, colours, header)
    if fmt == "glb":
        return _export_glb(path_stem, vertices, faces_v, colours)
    from ..io.ply import write_ply
    per_vertex = None if uvs is None else vertex_uvs(len(vertices), faces_v, faces_vt, uvs)
    if colours is None and texture is not None and per_vertex is not None:
        colours = texture_colours(texture, np.nan_to_num(per_vertex))
    # s t only without colours: with both, trimesh reads a placeholder texture
    write_ply(f"{path_stem}.ply", vertices, faces_v, colours=colours,
              uvs=per_vertex if colours is None else None)
    return [f"{path_stem}.ply"]


def _export_obj(stem, vertices, uvs, faces_v, faces_vt, texture, colours, header) -> list[str]:
    from ..io.obj import write_obj
    name = os.path.basename(stem)
    written = []
    material = None
    if texture is not None:
        _write_png(f"{stem}.png", texture)
        with open(f"{stem}.mtl", "w") as f:
            f.write(f"# {header}\nnewmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\n"
                    f"illum 1\nmap_Kd {name}.png\n")
        written += [f"{stem}.png", f"{stem}.mtl"]
        material = name
    write_obj(f"{stem}.obj", vertices, uvs, faces_v, faces_vt, header=header,
              mtllib=f"{name}.mtl" if material else None, material=material, colours=colours)
    return [f"{stem}.obj"] + written


def _export_glb(stem, vertices, faces, colours) -> list[str]:
    import trimesh
    rgba = None
    if colours is not None:
        rgba = np.concatenate([np.asarray(colours, np.uint8),
                               np.full((len(colours), 1), 255, np.uint8)], axis=1)
    mesh = trimesh.Trimesh(vertices=np.asarray(vertices, np.float32),
                           faces=np.asarray(faces, np.int64), vertex_colors=rgba, process=False)
    mesh.export(f"{stem}.glb", file_type="glb")
    return [f"{stem}.glb"]
