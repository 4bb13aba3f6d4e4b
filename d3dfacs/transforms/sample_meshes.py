"""Step 4, ``sample_meshes``: registered meshes of one topology.

The registered, global UV space is sampled on a regular grid. The grid's
points are the template's pixels every ``step_px`` inside the template's
neutral-frame coverage, eroded by ``margin_px``; this fixes one vertex set
and one face set F for every frame of every sequence. Each frame is sampled
at the grid's pixels only (:func:`~d3dfacs.transforms.views.sample_frames`:
the values the full registered frame has there, without rendering it). The
per-frame fill rule: where a frame's registered surface does not cover a
vertex (a hole or the edge of the scan), the vertex takes the 3D position
and colour of the nearest covered vertex of that frame (Euclidean distance
in template UV pixels; ties to the first in row order), and ``filled`` marks
it. (Version 2 took the nearest covered *pixel*, which needs the whole
registered mask; the two differ by at most ``step_px / sqrt(2)`` in UV.)
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from ..errors import ParameterError
from ..geometry.raster import px_to_uv
from .base import (OutputSpec, Param, Transform, frame_block_chunks, frame_blocks,
                   whole_array_chunks)
from ..names import DEFAULT_METHOD, STEP2_METHODS as METHODS, global_step, meshes_step
from .register_global import bind_template, template_input
from .views import open_output, sample_frames


def grid_topology(template_mask: np.ndarray, step_px: int, margin_px: int):
    """Vertices on a regular grid inside a mask, and their quad-split faces.

    Returns
    -------
    grid_px : (n, 2) int32
        ``(x, y)`` pixel of each vertex (every vertex belongs to a face).
    faces : (f, 3) int32
        Two triangles per grid cell whose four corners are all vertices,
        counter-clockwise in the image (x right, y down) seen from the camera.
    """
    mask = ndimage.binary_erosion(template_mask, iterations=margin_px) if margin_px else template_mask
    rows, cols = mask.shape
    ys = np.arange(0, rows, step_px)
    xs = np.arange(0, cols, step_px)
    keep = mask[np.ix_(ys, xs)]
    index = np.full(keep.shape, -1, np.int64)
    index[keep] = np.arange(int(keep.sum()))
    gy, gx = np.nonzero(keep)
    grid_px = np.stack([xs[gx], ys[gy]], axis=1).astype(np.int32)
    a, b = index[:-1, :-1], index[:-1, 1:]
    c, d = index[1:, :-1], index[1:, 1:]
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    faces = np.concatenate([np.stack([a[full], c[full], b[full]], 1),
                            np.stack([b[full], c[full], d[full]], 1)])
    # keep only vertices some face uses: isolated points make no surface
    used, faces = np.unique(faces, return_inverse=True)
    return grid_px[used], faces.reshape(-1, 3).astype(np.int32)


def grid_step_for(template_mask: np.ndarray, margin_px: int, n_vertices: int) -> int:
    """The finest grid spacing (px) that gives at most about ``n_vertices`` inside the mask."""
    inside = ndimage.binary_erosion(template_mask, iterations=margin_px).sum() if margin_px \
        else template_mask.sum()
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
        for block in frame_blocks(n):
            frames = range(block.start, block.stop)
            block_vertices = np.empty((len(frames), len(grid_px), 3), vertices.dtype)
            block_colours = np.empty((len(frames), len(grid_px), 3), colours.dtype)
            for j, i in enumerate(frames):
                sampled = next(samples)
                near = nearest_covered_vertices(grid_px, step_px, sampled["mask"], (rows, cols))
                filled[i] = ~sampled["mask"]
                block_vertices[j] = sampled["image3d"][near]
                block_colours[j] = sampled["texture"][near]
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
    name="sample_meshes", version="4",  # 4: 3D image views decoded as stored codes read (<=1 ulp)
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
