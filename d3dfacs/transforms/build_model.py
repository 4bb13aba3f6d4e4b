"""Step 6, ``build_model``: the dynamic 3D morphable model (equations 3-4).

Builds the PCA shape model X' = X̄ + P_X b_X over the Procrustes-aligned
registered meshes of the selection, and the texture model I' = Ī + P_I b_I
over the registered UV textures of Step 3 (``texture_source="uv"``, the
default: each frame's texture in the template's UV frame, reduced to
``texture_rows`` rows, covered pixels only, see
:func:`d3dfacs.model.uv_texture_samples`) or over the meshes' per-vertex
colours (``"vertex"``), by streaming PCA from Zarr (memory bounded
however many frames). The model is named (several coexist: one per subject
or AU subset); it is catalogued as the step ``model_<name>``. Per sequence it
writes the parameter trajectories b_X(t) and b_I(t) (the paper's Section 5
dynamic parameterisation), and for the model an AU basis learnt from each
sequence's FACS-coded peak frame against its neutral frame.
"""
from __future__ import annotations

import os
import tempfile

import numpy as np

from ..store.schema import peak_position
from ..errors import ParameterError
from ..model.au_basis import learn_au_displacements
from ..model.build import build_model
from ..model.storage import load_model, save_model
from ..model.texture import texture_region, texture_size, uv_texture_samples
from ..runtime.progress import progress_bar
from ..geometry.pca import concatenated_blocks
from ..model.api import open_model  # noqa: F401 (re-exported: its old home)
from .base import (AGGREGATE_ID, AggregateTransform, OutputSpec, Param,
                   whole_array_chunks)
from ..names import (DEFAULT_METHOD, DEFAULT_MODEL, DONE, MODEL_PREFIX,
                     STEP2_METHODS as METHODS, check_name, global_step, model_step,
                     procrustes_step)


def _au_basis(model, inputs, b_shape_per_sequence):
    peaks, neutrals, au_sets = [], [], []
    for source, b in zip(inputs, b_shape_per_sequence):
        neutral = int(source.array(procrustes_step(source.spec.params["method"]),
                                   "neutral_index")[0])
        peaks.append(b[peak_position(source.sequence, source.frames)])
        neutrals.append(b[neutral])
        au_sets.append([int(a) for a in source.sequence["aus"]])
    return learn_au_displacements(model, np.stack(peaks), np.stack(neutrals), au_sets)


class _UVSamples:
    """One sequence's registered UV textures as texture-model samples
    (sliceable along frames like an array).

    The streaming PCA reads every sample once per pass (8 passes for the
    randomized method), so the samples are made once, rounded to uint8 grey
    levels (the textures' own precision), into a scratch ``.npy`` memory map
    in ``scratch`` (memory stays one block; disk ~60 KB per frame at 128 rows).
    """

    def __init__(self, source, step: str, region: np.ndarray, rows: int, scratch):
        self.texture = source.array(step, "texture")
        self.mask = source.array(step, "mask")
        self.region, self.rows, self.scratch = region, rows, scratch
        self.shape = (self.texture.shape[0],) + region.shape + (3,)
        self._cache = None

    def _fill(self):
        handle, path = tempfile.mkstemp(suffix=".npy", dir=self.scratch.name)
        os.close(handle)
        cache = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=self.shape)
        for i in range(self.shape[0]):
            # Texture then mask of one frame: a rendered view computes both at once.
            cache[i] = np.rint(uv_texture_samples(self.texture[i][None], self.mask[i][None],
                                                  self.region, self.rows)[0])
        self._cache = cache

    def __getitem__(self, frames: slice) -> np.ndarray:
        if self._cache is None:
            self._fill()
        return np.asarray(self._cache[frames], np.float32)


def _texture_sources(inputs, params):
    """Per-sequence texture samples and the shape of one (None: per-vertex colours)."""
    step = procrustes_step(params["method"])
    if not params["texture"] or params["texture_source"] == "vertex":
        return [i.array(step, "colours") for i in inputs], None
    registered = global_step(params["method"])
    neutral_masks = np.stack([
        i.array(registered, "mask")[int(i.array(registered, "neutral_index")[0])]
        for i in inputs])
    region = texture_region(neutral_masks, params["texture_rows"])
    scratch = tempfile.TemporaryDirectory(prefix="d3dfacs-texture-")  # removed with the samples
    samples = [_UVSamples(i, registered, region, params["texture_rows"], scratch) for i in inputs]
    size = texture_size(neutral_masks.shape[1:3], params["texture_rows"])
    return samples, size + (3,)


class BuildModel(AggregateTransform):
    def step_name(self, params):
        return model_step(params["name"])

    def input_steps(self, params):
        if params["texture"] and params["texture_source"] == "uv":
            return (procrustes_step(params["method"]), global_step(params["method"]))
        return (procrustes_step(params["method"]),)

    def compute_all(self, store, inputs, outputs, group, params, progress=False):
        step = procrustes_step(params["method"])
        shapes = [i.array(step, "vertices_mm") for i in inputs]
        colours, texture_shape = _texture_sources(inputs, params)
        first = inputs[0]
        trained_on = [(i.spec.sequence_id, int(f)) for i in inputs for f in i.frames]
        model = build_model(
            concatenated_blocks(shapes), concatenated_blocks(colours) if params["texture"] else None,
            first.array(step, "faces")[...], first.array(step, "uv_grid")[...].astype(np.float64),
            trained_on, n_components=params["n_components"] or None,
            n_texture_components=params["n_components"] or None,
            variance_kept=None if params["n_components"] else params["variance_kept"],
            name=params["name"], texture_shape=texture_shape,
            provenance={"store_fingerprints": [i.spec.fingerprint for i in inputs]},
            progress=progress)
        summaries, trajectories = [], []
        for source, sink, shape_array, colour_array in progress_bar(
                f"build_model {params['name']}: parameterise", unit="seq", enabled=progress,
                iterable=list(zip(inputs, outputs, shapes, colours))):
            b_shape = model.project(np.asarray(shape_array[...], np.float32))
            trajectories.append(b_shape)
            sink.create("b_shape", b_shape.shape)[...] = b_shape
            if model.texture is not None:
                b_texture = model.project_texture(np.asarray(colour_array[:], np.float32))
                sink.create("b_texture", b_texture.shape)[...] = b_texture
            else:
                sink.create("b_texture", (len(b_shape), 0))
            summaries.append({"n_frames": int(len(b_shape))})
        if len(inputs) >= 2:
            model = model.with_au_basis(_au_basis(model, inputs, trajectories))
        save_model(model, group)
        overall = {"n_frames": len(trained_on), "n_sequences": len(inputs),
                   "n_vertices": model.n_vertices, "shape_components": model.shape.n_components,
                   "texture_components": 0 if model.texture is None else model.texture.n_components}
        return summaries, overall


TRANSFORM = BuildModel(
    # 3: the model's arrays with crc32c; 4: b_shape in mm, b_texture in colour levels
    name="build_model", version="4",
    description="Build the named PCA shape and texture model; parameterise every sequence.",
    params=(
        Param("name", str, DEFAULT_MODEL, check=check_name,
              help="model name (several can coexist): letters, digits, _ . -"),
        Param("method", str, DEFAULT_METHOD, choices=METHODS, help="whose aligned meshes"),
        Param("n_components", int, 0, minimum=0, maximum=4096,
              help="components to keep (0: by variance_kept)"),
        Param("variance_kept", float, 0.98, minimum=0.01, maximum=1.0),
        Param("texture", bool, True, help="also build the texture model"),
        Param("texture_source", str, "uv", choices=("uv", "vertex"),
              help="the registered UV texture image (eq. 3) or the meshes' per-vertex colours"),
        Param("texture_rows", int, 128, minimum=8, maximum=4096,
              help="with texture_source=uv: rows of the texture model's UV image"),
    ),
    writes=(
        # b_X are coordinates along orthonormal components of shapes in mm, so mm;
        # b_I along components of 8-bit colour levels, dimensionless.
        OutputSpec("b_shape", "float32", ("frame", "component"), "mm", whole_array_chunks),
        OutputSpec("b_texture", "float32", ("frame", "texture_component"),
                   "8-bit colour levels", whole_array_chunks),
    ),
    extra={"order": 9, "step_prefix": MODEL_PREFIX})
