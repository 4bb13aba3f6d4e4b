"""Step 1, ``rasterise``: the paper's 2D-to-3D mapping I3D(u) = x (Section 4.1).

For every frame, each mesh triangle is rasterised in UV space and every
covered pixel gets its 3D position by barycentric interpolation. The UV
faces are rasterised and xyz is interpolated through the matching vertex
faces, so seams (one vertex, several texture coordinates) are handled.
"""
from __future__ import annotations

import numpy as np

from ..geometry.image3d import (FixedPointArray, check_image3d_range, fixed_point_attrs,
                                fixed_point_offset_mm, image3d_array_kwargs, mask_array_kwargs,
                                mesh_to_image3d, mesh_to_image3d_fixed_point)
from .base import RAW_STEP, OutputSpec, Param, Transform


class _RaggedMeshes:
    """Frame ``i``'s mesh from the ragged raw arrays (frame-local faces).

    The arrays are opened and the offsets read once per sequence, not per
    frame (opening a zarr array reads its metadata), and rows are read in
    blocks of several frames, about ``BLOCK_CHUNKS`` stored chunks each, so
    that a chunk shared by consecutive frames is decompressed once, not
    once per frame; memory stays at ~16 MB per array whatever the
    sequence's length. 16 chunks, not 4 (issue 15): on the paper-size
    store reading cost 6.5 ms/frame instead of 7.4 (reading whole arrays
    at once, 5.4).
    """

    _ROWS = {"vertices_mm": "vertex_offsets", "uvs": "uv_offsets",
             "faces_v": "face_offsets", "faces_vt": "face_offsets"}
    BLOCK_CHUNKS = 16

    def __init__(self, inputs):
        self.arrays = {name: inputs.array(RAW_STEP, name) for name in self._ROWS}
        self.offsets = {name: np.asarray(inputs.array(RAW_STEP, name)[:], dtype=np.int64)
                        for name in set(self._ROWS.values())}
        self.blocks: dict[str, tuple[int, int, np.ndarray]] = {}

    def _rows(self, name: str, index: int) -> np.ndarray:
        offsets = self.offsets[self._ROWS[name]]
        first, stop, data = self.blocks.get(name, (0, 0, None))
        if not first <= index < stop:
            budget = self.BLOCK_CHUNKS * int(self.arrays[name].chunks[0])
            # Frames index..stop-1: as many as fit the budget, at least one.
            stop = max(index + 1, int(np.searchsorted(offsets, offsets[index] + budget,
                                                      side="right")) - 1)
            stop = min(stop, len(offsets) - 1)
            first = index
            data = self.arrays[name][int(offsets[first]):int(offsets[stop])]
            self.blocks[name] = (first, stop, data)
        base = offsets[first]
        return data[int(offsets[index] - base):int(offsets[index + 1] - base)]

    def __call__(self, index: int):
        return tuple(self._rows(name, index) for name in self._ROWS)

    def bounds_mm(self) -> tuple[float, float]:
        """The smallest and largest vertex coordinate of every frame, mm
        (one read of the sequence's vertices; inf, -inf when it has none)."""
        offsets = self.offsets["vertex_offsets"]
        vertices = self.arrays["vertices_mm"][int(offsets[0]):int(offsets[-1])]
        if not vertices.size:
            return np.inf, -np.inf
        return float(vertices.min()), float(vertices.max())


def _frame_mesh(inputs, index: int):
    """Frame ``index``'s mesh (one frame; :class:`_RaggedMeshes` for many)."""
    return _RaggedMeshes(inputs)(index)


def _image3d_kwargs(shape, params):
    return image3d_array_kwargs(precision_mm=params["precision_mm"] or None, shape=shape)


def _offset_attrs(meshes: _RaggedMeshes, params) -> dict:
    """The fixed-point image's ``add_offset`` chosen from the sequence's own
    coordinates (:func:`fixed_point_offset_mm`: 0 for centred scans, whose
    codes are those of earlier stores; the middle of the data for scans far
    from the origin), as ``outputs.create`` overrides; none for float32."""
    precision_mm = params["precision_mm"] or None
    if precision_mm is None:
        return {}
    offset_mm = fixed_point_offset_mm(*meshes.bounds_mm(), precision_mm)
    if offset_mm == 0.0:
        return {}
    return {"attributes": fixed_point_attrs(precision_mm, offset_mm)}


def _mask_kwargs(shape, params):
    return mask_array_kwargs(shape[1:3])


class Rasterise(Transform):
    def compute(self, inputs, outputs, params):
        texture = inputs.array(RAW_STEP, "texture")
        n_frames, rows, cols = texture.shape[:3]
        meshes = _RaggedMeshes(inputs)
        image3d = outputs.create("image3d", (n_frames, rows, cols, 3),
                                 **_offset_attrs(meshes, params))
        mask = outputs.create("mask", (n_frames, rows, cols))
        degenerate = np.zeros(n_frames, np.int32)
        flipped = np.zeros(n_frames, np.int32)
        coverage = np.zeros(n_frames, np.float32)
        result = None
        for index in range(n_frames):
            source = f"{inputs.sequence['sequence_id']} frame {index} xyz_mm"
            if isinstance(image3d, FixedPointArray):
                # The kernel writes the stored int16 codes (and reuses the
                # previous frame's buffers), so there is no float32 image
                # to check and encode.
                result = mesh_to_image3d_fixed_point(
                    *meshes(index), (rows, cols), float(image3d.attrs["scale_factor"]),
                    image3d.offset, source=source, out=result)
                # A whole chunk, in the chunk's shape: zarr then encodes the
                # codes' x, y, z planes as they lie in memory, with no copy
                # into a fresh chunk and no transposing copy (6 ms a frame).
                image3d.array[index:index + 1] = result.codes[None]
            else:
                result = mesh_to_image3d(*meshes(index), (rows, cols))
                check_image3d_range(result.xyz_mm, None, source=source)
                image3d[index] = result.xyz_mm
            mask[index:index + 1] = result.mask[None]
            degenerate[index] = result.n_degenerate_faces
            flipped[index] = result.n_flipped_faces
            coverage[index] = result.coverage
        for name, values in (("degenerate_faces", degenerate), ("flipped_faces", flipped),
                             ("coverage", coverage)):
            outputs.create(name, values.shape, chunks=values.shape)[:] = values
        return {"n_frames": int(n_frames), "degenerate_faces": int(degenerate.sum()),
                "flipped_faces": int(flipped.sum()),
                "mean_coverage": float(coverage.mean()) if n_frames else 0.0}


TRANSFORM = Rasterise(
    # The planar blosc-lz4 layout (d3dfacs.geometry.image3d.DEFAULT_ENCODING)
    # left version 1 as it was: values unchanged and zarr.json names the codecs.
    # 2: an uncovered pixel stores the CF _FillValue code (-32768), not the
    # code of 0 mm, so that plain xarray reads NaN there (values unchanged).
    name="rasterise", version="2",
    description="UV-to-3D images: the 3D position of every covered UV pixel, in mm.",
    params=(Param("precision_mm", float, 0.01, minimum=0.0, maximum=1.0,
                  help="fixed-point step of the stored 3D image in mm "
                       "(max error is half of it); 0 stores lossless float32"),),
    reads=(RAW_STEP,),
    writes=(
        OutputSpec("image3d", "float32", ("frame", "v", "u", "xyz"), "mm", _image3d_kwargs),
        OutputSpec("mask", "bool", ("frame", "v", "u"), array_kwargs=_mask_kwargs),
        OutputSpec("degenerate_faces", "int32", ("frame",), "faces"),
        OutputSpec("flipped_faces", "int32", ("frame",), "faces"),
        OutputSpec("coverage", "float32", ("frame",), "fraction of pixels"),
    ),
    examples="d3dfacs run STORE rasterise\nd3dfacs run STORE rasterise --where 12+25 "
             "--param precision_mm=0",
    extra={"order": 1},
)
