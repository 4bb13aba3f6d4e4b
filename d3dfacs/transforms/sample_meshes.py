"""Step 4, ``sample_meshes``: registered meshes of one topology.

The registered, global UV space is sampled on a regular grid. The grid's
points are the template's pixels every ``step_px`` inside the template's
neutral-frame coverage with its holes filled (a scan hole in the template's
neutral frame is face all the same), eroded by ``margin_px``; of the grid
cells whose four corners are inside, the enclosed gaps are filled and the
largest 4-connected piece kept, so the topology is one disc: one connected
surface with exactly one boundary loop (version 4 and earlier eroded the
holes wider and had see-through holes). This fixes one vertex set and one
face set F for every frame of every sequence. Each frame is sampled at the
grid's pixels only (:func:`~d3dfacs.transforms.views.sample_frames`: the
values the full registered frame has there, without rendering it). The
per-frame fill rule: where a frame's registered surface does not cover a
vertex (a hole or the edge of the scan), ``filled`` marks it and the covered
vertices of that frame are its Dirichlet boundary: its 3D position is the
biharmonic fill over the mesh's grid graph (:class:`~d3dfacs.geometry.fill.
MeshFill`, order 2: the surface continues with its curvature), its colour
the membrane (Laplace) fill (order 1: within the range of the border's
colours), rounded. (Versions 2-4 copied the nearest covered vertex, which
leaves flat, stepped plateaus across a hole.)
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import ParameterError
from ..geometry.fill import MeshFill
from ..geometry.raster import px_to_uv
from .base import (OutputSpec, Param, Transform, frame_block_chunks, frame_blocks,
                   whole_array_chunks)
from ..names import DEFAULT_METHOD, STEP2_METHODS as METHODS, global_step, meshes_step
from .register_global import bind_template, template_input
from .views import open_output, sample_frames


def face_region(template_mask: np.ndarray, margin_px: int) -> np.ndarray:
    """The template's coverage with its holes filled, then eroded by ``margin_px``.

    Filling comes first: eroding a scan hole would widen it by the margin on
    every side.
    """
    mask = ndimage.binary_fill_holes(template_mask)
    return ndimage.binary_erosion(mask, iterations=margin_px) if margin_px else mask


def _one_disc(cells: np.ndarray) -> np.ndarray:
    """The largest 4-connected piece of a cell mask, its enclosed gaps filled.

    Filling treats the background as 4-connected, so a gap touching the
    outside only at a corner is filled too; the piece then has one boundary
    loop and no vertex where two parts of it touch at a corner only.
    """
    labels, n = ndimage.label(ndimage.binary_fill_holes(cells))
    if n == 0:
        return cells & False
    sizes = np.bincount(labels.ravel())[1:]
    return labels == 1 + int(np.argmax(sizes))


def grid_topology(template_mask: np.ndarray, step_px: int, margin_px: int):
    """Vertices on a regular grid inside a mask, and their quad-split faces.

    The grid cells are those whose four corners lie in
    :func:`face_region`, reduced to one disc (:func:`_one_disc`): the
    faces form one connected surface with exactly one boundary loop.

    Returns
    -------
    grid_px : (n, 2) int32
        ``(x, y)`` pixel of each vertex (every vertex belongs to a face), in
        row-major order.
    faces : (f, 3) int32
        Two triangles per grid cell, counter-clockwise in the image (x
        right, y down) seen from the camera.
    """
    mask = face_region(template_mask, margin_px)
    rows, cols = mask.shape
    ys = np.arange(0, rows, step_px)
    xs = np.arange(0, cols, step_px)
    inside = mask[np.ix_(ys, xs)]
    cells = _one_disc(inside[:-1, :-1] & inside[:-1, 1:] & inside[1:, :-1] & inside[1:, 1:])
    # the vertices are the corners of the kept cells (isolated points make no surface)
    keep = np.zeros_like(inside)
    for dy in (0, 1):
        for dx in (0, 1):
            keep[dy:dy + cells.shape[0], dx:dx + cells.shape[1]] |= cells
    index = np.full(keep.shape, -1, np.int64)
    index[keep] = np.arange(int(keep.sum()))
    gy, gx = np.nonzero(keep)
    grid_px = np.stack([xs[gx], ys[gy]], axis=1).astype(np.int32)
    a, b = index[:-1, :-1][cells], index[:-1, 1:][cells]
    c, d = index[1:, :-1][cells], index[1:, 1:][cells]
    faces = np.concatenate([np.stack([a, c, b], 1), np.stack([b, c, d], 1)])
    return grid_px, faces.astype(np.int32)


def grid_step_for(template_mask: np.ndarray, margin_px: int, n_vertices: int) -> int:
    """The finest grid spacing (px) that gives at most about ``n_vertices`` inside the mask."""
    inside = face_region(template_mask, margin_px).sum()
    return max(1, int(np.ceil(np.sqrt(inside / max(n_vertices, 1)))))


def nearest_covered_vertices(grid_px: np.ndarray, step_px: int, covered: np.ndarray,
                             shape: tuple[int, int]) -> np.ndarray:
    """For every vertex, the index of the nearest covered vertex.

    Parameters
    ----------
    grid_px : (n, 2) int
        ``(x, y)`` pixel of each vertex, on a lattice of spacing ``step_px``.
    covered : (n,) bool
    shape : (rows, cols)
        The UV image the lattice lies in.

    Returns
    -------
    (n,) int64
        Itself where covered; else the covered vertex nearest in UV pixels
        (the Euclidean distance transform on the lattice).
    """
    if not covered.any():
        raise ParameterError("a frame has no registered surface at all")
    lattice = (-(-shape[0] // step_px), -(-shape[1] // step_px))
    ly, lx = grid_px[:, 1] // step_px, grid_px[:, 0] // step_px
    holder = np.full(lattice, -1, np.int64)
    holder[ly[covered], lx[covered]] = np.flatnonzero(covered)
    near_y, near_x = ndimage.distance_transform_edt(holder < 0, return_distances=False,
                                                   return_indices=True)
    return holder[near_y[ly, lx], near_x[ly, lx]]


def fill_frame(smooth: MeshFill, sampled) -> tuple[np.ndarray, np.ndarray]:
    """One frame's vertex positions (mm) and colours, uncovered vertices filled.

    Parameters
    ----------
    smooth : MeshFill
        Of the grid topology.
    sampled : mapping
        ``mask`` (n,) bool (covered), ``image3d`` (n, 3) mm and ``texture``
        (n, 3) uint8 at the grid vertices (:func:`~d3dfacs.transforms.views.
        sample_frames`).

    Returns
    -------
    positions : (n, 3) float64
        Biharmonic fill (order 2) of the uncovered vertices.
    colours : (n, 3) uint8
        Membrane fill (order 1), rounded: within the covered colours' range.
    """
    covered = np.asarray(sampled["mask"], bool)
    if not covered.any():
        raise ParameterError("a frame has no registered surface at all")
    positions = smooth.fill(sampled["image3d"], covered, order=2)
    colours = smooth.fill(sampled["texture"], covered, order=1)
    return positions, np.clip(np.rint(colours), 0, 255).astype(np.uint8)


class SampleMeshes(Transform):
    def step_name(self, params):
        return meshes_step(params["method"])

    def input_steps(self, params):
        return (global_step(params["method"]),)

    def bind_params(self, store, params):
        return bind_template(store, params)

    def extra_inputs(self, store, sequence, params, derived):
        return template_input(store, params, derived, global_step(params["method"]))

    def compute(self, inputs, outputs, params):
        store = inputs._store
        template = inputs.spec.input_prefixes["template"]
        t_neutral = int(store.open_array(f"{template}/neutral_index")[0])
        template_mask = open_output(store, template, "mask")[t_neutral]
        margin = params["margin_px"] or max(2, template_mask.shape[0] // 48)
        step_px = params["step_px"] or grid_step_for(template_mask, margin, params["n_vertices"])
        grid_px, faces = grid_topology(template_mask, step_px, margin)
        if len(grid_px) < 3:
            raise ParameterError(f"step_px={params['step_px']} leaves {len(grid_px)} vertices")
        step = global_step(params["method"])
        prefix = inputs.spec.input_prefixes[step]
        n = inputs.array(step, "mask").shape[0]
        rows, cols = template_mask.shape
        gx, gy = grid_px[:, 0], grid_px[:, 1]
        vertices = outputs.create("vertices_mm", (n, len(grid_px), 3))
        colours = outputs.create("colours", (n, len(grid_px), 3))
        filled = np.zeros((n, len(grid_px)), bool)
        samples = sample_frames(store, prefix, range(n), gy, gx)
        smooth = MeshFill(faces, len(grid_px))
        for block in frame_blocks(n):
            frames = range(block.start, block.stop)
            block_vertices = np.empty((len(frames), len(grid_px), 3), vertices.dtype)
            block_colours = np.empty((len(frames), len(grid_px), 3), colours.dtype)
            for j, i in enumerate(frames):
                sampled = next(samples)
                block_vertices[j], block_colours[j] = fill_frame(smooth, sampled)
                filled[i] = ~sampled["mask"]
            vertices[block] = block_vertices
            colours[block] = block_colours
        outputs.create("filled", filled.shape)[...] = filled
        outputs.create("faces", faces.shape)[...] = faces
        outputs.create("grid_px", grid_px.shape)[...] = grid_px
        outputs.create("uv_grid", grid_px.shape)[...] = px_to_uv(grid_px, (rows, cols))
        outputs.create("neutral_index", (1,))[...] = inputs.array(step, "neutral_index")[...]
        return {"n_frames": int(n), "n_vertices": int(len(grid_px)), "n_faces": int(len(faces)),
                "filled_fraction": float(filled.mean())}




TRANSFORM = SampleMeshes(
    name="sample_meshes", version="5",  # 5: hole-free one-disc topology; smooth per-frame fill
    description="Sample the globally registered UV space into meshes of one topology (mm).",
    params=(
        Param("method", str, DEFAULT_METHOD, choices=METHODS, help="whose registration to sample"),
        Param("n_vertices", int, 20000, minimum=100, maximum=2_000_000,
              help="about how many vertices the meshes get (sets the grid spacing; "
                   "30000 at 1024x1280 gives the paper's density)"),
        Param("step_px", int, 0, minimum=0, maximum=64,
              help="grid spacing in template pixels (0: from n_vertices)"),
        Param("margin_px", int, 0, minimum=0, maximum=128,
              help="erode the template's coverage by this much first (0: 1/48 of the "
                   "rows, at least 2; the scan's edge moves from frame to frame)"),
        Param("template", str, "", help="template sequence id (as register_global's)"),
    ),
    writes=(
        OutputSpec("vertices_mm", "float32", ("frame", "vertex", "xyz"), "mm", frame_block_chunks),
        OutputSpec("colours", "uint8", ("frame", "vertex", "rgb"), "", frame_block_chunks),
        OutputSpec("filled", "bool", ("frame", "vertex"), "", whole_array_chunks),
        OutputSpec("faces", "int32", ("face", "corner"), "", whole_array_chunks),
        OutputSpec("grid_px", "int32", ("vertex", "xy"), "px", whole_array_chunks),
        OutputSpec("uv_grid", "float32", ("vertex", "st"), "", whole_array_chunks),
        OutputSpec("neutral_index", "int32", ("one",), "", whole_array_chunks),
    ),
    extra={"order": 7, "step_prefix": "meshes_"})
