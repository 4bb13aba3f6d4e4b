"""Step 6, ``build_model``: the dynamic 3D morphable model (equations 3-4).

Builds the PCA shape model X' = X̄ + P_X b_X over the Procrustes-aligned
registered meshes of the selection, and the texture model I' = Ī + P_I b_I
over the registered UV textures of Step 3 (``texture_source="uv"``, the
default: each frame's texture in the template's UV frame, reduced to
``texture_rows`` rows, see :func:`d3dfacs.model.uv_texture_samples`) or
over the meshes' per-vertex colours (``"vertex"``), by streaming PCA from
Zarr (memory bounded however many frames). The texture PCA treats the
pixels a frame's scan does not cover (UV) or the vertices Step 4 filled
(``filled``, per-vertex) as missing data, by EM-PCA
(:func:`d3dfacs.geometry.missing_pca.em_pca`), not as the fill's colours. The model is named (several coexist: one per subject
or AU subset); it is catalogued as the step ``model_<name>``. Per sequence it
writes the parameter trajectories b_X(t) and b_I(t) (the paper's Section 5
dynamic parameterisation), and for the model an AU basis learnt from each
sequence's FACS-coded peak frame against its neutral frame, in shape and
texture parameters (so synthesis drives wrinkles and lip colour too).
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import tempfile

import numpy as np

from ..store.schema import peak_position
from ..errors import ParameterError
from ..model.au_basis import learn_au_displacements
from ..model.build import build_model
from ..model.storage import load_model, save_model
from ..model.linear import LinearModel
from ..model.texture import texture_region, texture_size, uv_texture_missing, uv_texture_samples
from ..runtime.progress import bar_callback, progress_bar
from ..geometry.missing_pca import em_pca, impute_rows, missing_flags
from ..geometry.pca import concatenated_blocks
from ..model.api import open_model  # noqa: F401 (re-exported: its old home)
from .base import (AGGREGATE_ID, AggregateTransform, OutputSpec, Param,
                   whole_array_chunks)
from ..names import (DEFAULT_METHOD, DEFAULT_MODEL, DONE, MODEL_PREFIX,
                     STEP2_METHODS as METHODS, check_name, global_step, meshes_step,
                     model_step, procrustes_step)


def _au_basis(model, inputs, b_shape_per_sequence, b_texture_per_sequence):
    """The AU basis from each sequence's peak against its neutral frame, in
    shape and (when the model has one) texture parameters."""
    peaks, neutrals, au_sets, peaks_i, neutrals_i = [], [], [], [], []
    for source, b, b_i in zip(inputs, b_shape_per_sequence, b_texture_per_sequence):
        neutral = int(source.array(procrustes_step(source.spec.params["method"]),
                                   "neutral_index")[0])
        peak = peak_position(source.sequence, source.frames)
        peaks.append(b[peak])
        neutrals.append(b[neutral])
        if b_i is not None:
            peaks_i.append(b_i[peak])
            neutrals_i.append(b_i[neutral])
        au_sets.append([int(a) for a in source.sequence["aus"]])
    texture = {}
    if model.texture is not None:
        texture = {"peak_texture": np.stack(peaks_i), "neutral_texture": np.stack(neutrals_i)}
    return learn_au_displacements(model, np.stack(peaks), np.stack(neutrals), au_sets,
                                  **texture)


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
        self._cache = self._missing = None

    def _fill(self):
        handle, path = tempfile.mkstemp(suffix=".npy", dir=self.scratch.name)
        os.close(handle)
        cache = np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=self.shape)
        missing = np.zeros(self.shape[:3], bool)  # 1 bit-ish per pixel: small beside the cache
        for i in range(self.shape[0]):
            # Texture then mask of one frame: a rendered view computes both at once.
            mask = self.mask[i][None]
            cache[i] = np.rint(uv_texture_samples(self.texture[i][None], mask,
                                                  self.region, self.rows)[0])
            missing[i] = uv_texture_missing(mask, self.region)[0]
        self._cache, self._missing = cache, missing

    def __getitem__(self, frames: slice) -> np.ndarray:
        if self._cache is None:
            self._fill()
        return np.asarray(self._cache[frames], np.float32)

    @property
    def missing(self) -> "_Missing":
        """The uncovered face pixels, sliceable like the samples."""
        return _Missing(self)


class _Missing:
    """``(frames, rows_t, cols_t)`` missing flags of a :class:`_UVSamples`."""

    def __init__(self, samples: _UVSamples):
        self.samples, self.shape = samples, samples.shape[:3]

    def __getitem__(self, frames) -> np.ndarray:
        if self.samples._missing is None:
            self.samples._fill()
        return self.samples._missing[frames]


def _texture_sources(inputs, params):
    """Per-sequence texture samples, their missing flags (None without a
    texture model) and the shape of one sample (None: per-vertex colours)."""
    step = procrustes_step(params["method"])
    if not params["texture"]:
        return [i.array(step, "colours") for i in inputs], None, None
    if params["texture_source"] == "vertex":
        return ([i.array(step, "colours") for i in inputs],
                [i.array(meshes_step(params["method"]), "filled") for i in inputs], None)
    registered = global_step(params["method"])
    neutral_masks = np.stack([
        i.array(registered, "mask")[int(i.array(registered, "neutral_index")[0])]
        for i in inputs])
    region = texture_region(neutral_masks, params["texture_rows"])
    scratch = tempfile.TemporaryDirectory(prefix="d3dfacs-texture-")  # removed with the samples
    samples = [_UVSamples(i, registered, region, params["texture_rows"], scratch) for i in inputs]
    size = texture_size(neutral_masks.shape[1:3], params["texture_rows"])
    return samples, [sample.missing for sample in samples], size + (3,)


def _texture_model(model, colours, missing, texture_shape, params, progress):
    """``model`` with the EM-PCA texture model (missing entries as unknowns).

    Built here rather than in :func:`d3dfacs.model.build_model` because it
    needs the missing flags; the provenance records it and its fingerprint
    folds in the texture model's mean and total variance as build_model's does.
    """
    count = params["n_components"] or None
    label = f"build_model {params['name']}: texture EM-PCA"
    with progress_bar(label, unit="block", enabled=progress) as bar:
        fit = em_pca(concatenated_blocks(colours), concatenated_blocks(missing),
                     n_components=count, max_components=256,
                     variance_kept=None if count else params["texture_variance_kept"],
                     n_em=params["texture_em_iterations"], on_block=bar_callback(bar))
        # EM's pass count is known only at the end: the bar ends at what it read
        bar.total = bar.n
        bar.refresh()
    digest = hashlib.sha256(str(model.provenance.get("fingerprint", "")).encode())
    digest.update(np.ascontiguousarray(fit.pca.mean).tobytes())
    digest.update(np.float64(fit.pca.total_variance).tobytes())
    provenance = dict(model.provenance, fingerprint=digest.hexdigest(), texture_pca={
        "method": f"em-{fit.pca.method}", "em_iterations": fit.n_iter,
        "em_changes": [float(c) for c in fit.changes], "missing_share": fit.missing_share,
        "n_components": fit.pca.n_components})
    model = dataclasses.replace(model, texture=LinearModel.from_pca(fit.pca),
                                texture_shape=texture_shape, provenance=provenance)
    return model, fit.pca


def _texture_parameters(model, pca, colours, missing) -> np.ndarray:
    """``b_I`` of one sequence's frames from their observed entries only
    (missing ones imputed by the model, then projected: eq. 4)."""
    rows = np.asarray(colours[:], np.float32)
    rows = rows.reshape(len(rows), -1)
    flags = missing_flags(missing[:], len(rows), rows.shape[1])
    return model.texture.project_rows(impute_rows(rows, flags, pca, pca.mean))


class BuildModel(AggregateTransform):
    def step_name(self, params):
        return model_step(params["name"])

    def input_steps(self, params):
        if params["texture"] and params["texture_source"] == "uv":
            return (procrustes_step(params["method"]), global_step(params["method"]))
        if params["texture"]:  # the filled flags are Step 4's, not carried by Procrustes
            return (procrustes_step(params["method"]), meshes_step(params["method"]))
        return (procrustes_step(params["method"]),)

    def compute_all(self, store, inputs, outputs, group, params, progress=False):
        step = procrustes_step(params["method"])
        shapes = [i.array(step, "vertices_mm") for i in inputs]
        colours, missing, texture_shape = _texture_sources(inputs, params)
        first = inputs[0]
        trained_on = [(i.spec.sequence_id, int(f)) for i in inputs for f in i.frames]
        model = build_model(
            concatenated_blocks(shapes), None,
            first.array(step, "faces")[...], first.array(step, "uv_grid")[...].astype(np.float64),
            trained_on, n_components=params["n_components"] or None,
            variance_kept=None if params["n_components"] else params["variance_kept"],
            name=params["name"],
            provenance={"store_fingerprints": [i.spec.fingerprint for i in inputs]},
            progress=progress)
        pca = None
        if params["texture"]:
            model, pca = _texture_model(model, colours, missing, texture_shape, params, progress)
        summaries, trajectories, textures = [], [], []
        for k, (source, sink, shape_array, colour_array) in enumerate(progress_bar(
                f"build_model {params['name']}: parameterise", unit="seq", enabled=progress,
                iterable=list(zip(inputs, outputs, shapes, colours)))):
            b_shape = model.project(np.asarray(shape_array[...], np.float32))
            trajectories.append(b_shape)
            sink.create("b_shape", b_shape.shape)[...] = b_shape
            b_texture = None
            if model.texture is not None:
                b_texture = _texture_parameters(model, pca, colour_array, missing[k])
                sink.create("b_texture", b_texture.shape)[...] = b_texture
            else:
                sink.create("b_texture", (len(b_shape), 0))
            textures.append(b_texture)
            summaries.append({"n_frames": int(len(b_shape))})
        if len(inputs) >= 2:
            model = model.with_au_basis(_au_basis(model, inputs, trajectories, textures))
        save_model(model, group)
        overall = {"n_frames": len(trained_on), "n_sequences": len(inputs),
                   "n_vertices": model.n_vertices, "shape_components": model.shape.n_components,
                   "texture_components": 0 if model.texture is None else model.texture.n_components}
        return summaries, overall


TRANSFORM = BuildModel(
    # 3: the model's arrays with crc32c; 4: b_shape in mm, b_texture in colour levels;
    # 5: texture EM-PCA (uncovered/filled entries missing), AU texture displacements,
    # texture_variance_kept
    name="build_model", version="5",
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
        # Identity (skin, hair) holds ~90% of the texture variance, so keeping 98%
        # left 4 components on the pipeline corpus and lost the AUs' wrinkles
        # (synthesised textures barely moved); 99.9% kept 83 and halved the error
        # of the synthesised peak-minus-neutral texture change.
        Param("texture_variance_kept", float, 0.999, minimum=0.01, maximum=1.0,
              help="with n_components=0: share of the texture variance to keep"),
        Param("texture_em_iterations", int, 8, minimum=1, maximum=100,
              help="most EM-PCA iterations of the texture model (each one PCA; uncovered "
                   "pixels or filled vertices are missing data)"),
    ),
    writes=(
        # b_X are coordinates along orthonormal components of shapes in mm, so mm;
        # b_I along components of 8-bit colour levels, dimensionless.
        OutputSpec("b_shape", "float32", ("frame", "component"), "mm", whole_array_chunks),
        OutputSpec("b_texture", "float32", ("frame", "texture_component"),
                   "8-bit colour levels", whole_array_chunks),
    ),
    extra={"order": 9, "step_prefix": MODEL_PREFIX})
