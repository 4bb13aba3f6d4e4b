"""PNG figures of a morphable model: its variance spectrum and its modes.

Renders are orthographic, frontal (looking down -z at the face, x to the
subject's left shown on the image's right as a camera sees it), shaded by a
headlight with Lambert's law. Faces are rasterised with
:func:`d3dfacs.geometry.raster.rasterise_faces`; occlusion is resolved by drawing
back-to-front (the painter's algorithm: the rasteriser keeps the last face
to cover a pixel) after culling faces that look away from the camera.
"""
from __future__ import annotations

import os
from typing import Sequence

import numpy as np

from ..errors import ParameterError
from ..geometry.raster import interpolate, rasterise_faces

__all__ = ["plot_variance_explained", "render_modes", "render_mesh", "vertex_normals"]


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) unit normals: area-weighted sums of the adjacent face normals."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    face_normals = np.cross(b - a, c - a)  # length = 2 x area
    normals = np.zeros_like(vertices)
    for i in range(3):
        np.add.at(normals, faces[:, i], face_normals)
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.where(length > 0, length, 1.0)


def render_mesh(vertices: np.ndarray, faces: np.ndarray, *, size_px: int = 256,
                bounds: tuple[float, float, float, float] | None = None,
                light: Sequence[float] = (0.3, 0.4, 1.0)) -> np.ndarray:
    """Shaded frontal render of a mesh.

    Parameters
    ----------
    vertices : (n, 3) float array, mm
    faces : (f, 3) int array, counter-clockwise from outside
    size_px : int
        Image height and width.
    bounds : (x_min, x_max, y_min, y_max), mm, optional
        The window shown; defaults to the mesh's extent plus 5%. Pass the
        same bounds to compare renders.
    light : (3,) direction towards the light

    Returns
    -------
    (size_px, size_px) float32 in [0, 1]; background is 1 (white)
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if bounds is None:
        lo, hi = vertices[:, :2].min(axis=0), vertices[:, :2].max(axis=0)
        centre, half = (lo + hi) / 2, (hi - lo).max() * 0.525
        bounds = (centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half)
    x_min, x_max, y_min, y_max = bounds
    scale = (size_px - 1) / max(x_max - x_min, y_max - y_min)
    # A camera facing the subject sees the subject's left (+x) on its right.
    px = np.stack([(vertices[:, 0] - x_min) * scale,
                   (y_max - vertices[:, 1]) * scale], axis=1)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    facing = np.cross(b - a, c - a)[:, 2] > 0
    visible = faces[facing]
    depth = vertices[visible].mean(axis=1)[:, 2]
    ordered = visible[np.argsort(depth, kind="stable")]
    face_index, bary = rasterise_faces(px, ordered, (size_px, size_px))
    normals = interpolate(face_index, bary, ordered, vertex_normals(vertices, faces),
                          dtype=np.float64)
    light = np.asarray(light, dtype=np.float64)
    light = light / np.linalg.norm(light)
    length = np.linalg.norm(normals, axis=2)
    shade = np.einsum("hwc,c->hw", normals, light) / np.where(length > 0, length, 1.0)
    image = 0.15 + 0.85 * np.clip(shade, 0, 1)
    return np.where(face_index >= 0, image, 1.0).astype(np.float32)


def plot_variance_explained(model, path: str | os.PathLike, *, max_components: int = 50) -> str:
    """Bar chart of each shape component's variance share, with the cumulative curve.

    Parameters
    ----------
    model : MorphableModel or LinearModel
    path : path-like, PNG
    max_components : int
        Components drawn.

    Returns
    -------
    str, the path written
    """
    plt = _pyplot()
    shape = getattr(model, "shape", model)
    ratio = shape.variance_explained[:max_components] * 100
    k = np.arange(1, len(ratio) + 1)
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    ax.bar(k, ratio, color="#4c72b0", label="per component")
    ax.set_xlabel("component")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_ylabel("variance explained (%)")
    twin = ax.twinx()
    twin.plot(k, np.cumsum(ratio), color="#c44e52", marker=".", label="cumulative")
    twin.set_ylim(0, 101)
    twin.set_ylabel("cumulative (%)")
    name = getattr(model, "name", "shape model")
    ax.set_title(f"{name}: {shape.n_components} components, "
                 f"{shape.cumulative_variance[-1] * 100:.1f}% kept")
    fig.legend(loc="center right", bbox_to_anchor=(0.85, 0.5), fontsize=8)
    fig.tight_layout()
    fig.savefig(os.fspath(path))
    plt.close(fig)
    return os.fspath(path)


def render_modes(model, path: str | os.PathLike, modes: int = 3,
                 sigmas: Sequence[float] = (-3, 0, 3), *, size_px: int = 200) -> str:
    """Grid of renders along the first shape modes: mean ± sigma·sqrt(eigenvalue).

    Rows are modes, columns the ``sigmas``; all panels share one window so
    that motion is visible.

    Parameters
    ----------
    model : MorphableModel
    path : path-like, PNG
    modes : int
        Leading modes drawn (at most the model's components).
    sigmas : sequence of float
        Standard deviations along each mode.
    size_px : int
        Pixels per panel side.

    Returns
    -------
    str, the path written
    """
    plt = _pyplot()
    shape = model.shape
    modes = int(min(modes, shape.n_components))
    if modes < 1 or len(sigmas) < 1:
        raise ParameterError("render_modes needs at least one mode and one sigma")
    meshes = []
    for m in range(modes):
        row = []
        for s in sigmas:
            b = np.zeros(m + 1)
            b[m] = s * shape.sigma[m]
            row.append(model.reconstruct(b))
        meshes.append(row)
    stacked = np.concatenate([mesh for row in meshes for mesh in row])
    lo, hi = stacked[:, :2].min(axis=0), stacked[:, :2].max(axis=0)
    centre, half = (lo + hi) / 2, (hi - lo).max() * 0.525
    bounds = (centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half)
    fig, axes = plt.subplots(modes, len(sigmas), figsize=(2.2 * len(sigmas), 2.3 * modes),
                             dpi=100, squeeze=False)
    for m, row in enumerate(meshes):
        for j, mesh in enumerate(row):
            ax = axes[m, j]
            ax.imshow(render_mesh(mesh, model.faces, size_px=size_px, bounds=bounds),
                      cmap="gray", vmin=0, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
            label = "mean" if sigmas[j] == 0 else f"{sigmas[j]:+g}σ"
            ax.set_title(f"mode {m + 1}: {label}", fontsize=9)
    fig.suptitle(getattr(model, "name", ""), fontsize=10)
    fig.tight_layout()
    fig.savefig(os.fspath(path))
    plt.close(fig)
    return os.fspath(path)
