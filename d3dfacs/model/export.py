"""A mesh as a textured OBJ + MTL + PNG (the paper's Figure 5), with a
checkerboard that shows how the surface stretches as it deforms."""
from __future__ import annotations

import os

import numpy as np

from ..errors import ParameterError
from ..runtime.outdir import staged_files

__all__ = ["checkerboard", "textured_obj_paths", "export_textured_obj", "vertex_colour_texture"]


def checkerboard(shape: tuple[int, int] = (512, 512), squares: int = 16) -> np.ndarray:
    """A black-and-white checkerboard ``(rows, cols, 3)`` uint8 RGB image."""
    rows, cols = int(shape[0]), int(shape[1])
    if rows < 1 or cols < 1 or squares < 1:
        raise ParameterError(f"checkerboard needs positive sizes, got {shape}, {squares}")
    r = (np.arange(rows) * squares // rows)[:, None]
    c = (np.arange(cols) * squares // cols)[None, :]
    board = np.where((r + c) % 2 == 0, 235, 20).astype(np.uint8)
    return np.repeat(board[:, :, None], 3, axis=2)


def vertex_colour_texture(uv: np.ndarray, faces: np.ndarray, colours: np.ndarray,
                          shape: tuple[int, int] = (512, 512)) -> np.ndarray:
    """Per-vertex colours baked into a UV texture image, for the OBJ's PNG.

    Each pixel inside a UV triangle takes the barycentric blend of its
    corners' colours; pixels outside every triangle take the nearest
    inside one, so bilinear lookups at the mesh's edge never sample black.

    Parameters
    ----------
    uv : (n, 2) float array, OBJ ``s, t`` (t upward)
    faces : (f, 3) int array
    colours : (n, 3) float array, 0-255
    shape : (rows, cols)

    Returns
    -------
    (rows, cols, 3) uint8 RGB
    """
    from ..geometry.raster import interpolate, rasterise_faces
    from .texture import fill_outside_region

    rows, cols = int(shape[0]), int(shape[1])
    uv = np.asarray(uv, np.float64)
    px = np.stack([uv[:, 0] * cols - 0.5, (1.0 - uv[:, 1]) * rows - 0.5], axis=1)
    face_index, bary = rasterise_faces(px, faces, (rows, cols))
    if not (face_index >= 0).any():
        raise ParameterError("vertex_colour_texture: no UV triangle covers a pixel")
    image = interpolate(face_index, bary, faces, np.asarray(colours, np.float64),
                        dtype=np.float64)
    image = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    return fill_outside_region(image, face_index >= 0)


def textured_obj_paths(out_path: "str | os.PathLike") -> dict[str, str]:
    """The ``obj``, ``mtl`` and ``png`` paths :func:`export_textured_obj` writes."""
    out_path = os.fspath(out_path)
    stem, _ = os.path.splitext(out_path)
    return {"obj": out_path, "mtl": stem + ".mtl", "png": stem + ".png"}


def export_textured_obj(mesh: np.ndarray, faces: np.ndarray, uv: np.ndarray,
                        out_path: str | os.PathLike, texture="checkerboard", *,
                        faces_uv: np.ndarray | None = None, squares: int = 16,
                        texture_shape: tuple[int, int] = (512, 512),
                        overwrite: bool = False) -> dict[str, str]:
    """Write a mesh as OBJ + MTL + PNG texture (the paper's Figure 5).

    Parameters
    ----------
    mesh : (n, 3) float array, mm
    faces : (f, 3) int array
    uv : (n_uv, 2) float array
        OBJ texture coordinates (t upward).
    out_path : path-like
        The ``.obj`` path; the ``.mtl`` and ``.png`` go beside it, same stem.
    texture : "checkerboard" or (rows, cols, 3) uint8 RGB array
        A checkerboard shows how the surface stretches as it deforms.
    faces_uv : (f, 3) int array, optional
        Texture-coordinate faces where they differ from ``faces`` (seams).
    squares, texture_shape
        Checkerboard squares per side and image size.
    overwrite : bool
        Replace existing files of these three names; without it they are an
        error. The three are written all-or-nothing
        (:func:`d3dfacs.runtime.outdir.staged_files`): a failure replaces none, and
        no other file beside them is touched.

    Returns
    -------
    dict
        Paths written: ``obj``, ``mtl``, ``png``.

    Raises
    ------
    OutFolderError
        The folder is missing, or a file exists and not ``overwrite``.
    """
    import cv2

    from ..io.obj import write_obj

    paths = textured_obj_paths(out_path)
    base = os.path.splitext(os.path.basename(paths["obj"]))[0]
    if isinstance(texture, str):
        if texture != "checkerboard":
            raise ParameterError(f"texture must be 'checkerboard' or an image, got {texture!r}")
        image = checkerboard(texture_shape, squares)
    else:
        image = np.asarray(texture)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ParameterError(f"texture image must be (rows, cols, 3), got {image.shape}")
        image = np.clip(image, 0, 255).astype(np.uint8)
    with staged_files(list(paths.values()), overwrite=overwrite) as (obj, mtl, png):
        if not cv2.imwrite(str(png), image[:, :, ::-1]):
            raise ParameterError(f"{paths['png']}: OpenCV could not write the texture")
        mtl.write_text(f"newmtl {base}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
                       f"map_Kd {base}.png\n")
        # write_obj has no usemtl option yet; OBJ readers (trimesh among them)
        # only bind a material to faces after a usemtl line, so it rides on the
        # mtllib statement's line.
        write_obj(obj, mesh, uv, faces, faces_uv, header="d3dfacs morphable model export",
                  mtllib=f"{base}.mtl\nusemtl {base}")
    return paths
