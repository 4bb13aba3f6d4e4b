"""Step 6, ``build_model``: the dynamic 3D morphable model (equations 3-4).

Builds the PCA shape model X' = X̄ + P_X b_X over the Procrustes-aligned
registered meshes of the selection, and the texture model I' = Ī + P_I b_I
over their per-vertex colours, by streaming PCA from Zarr (memory bounded
however many frames). The model is named (several coexist: one per subject
or AU subset); it is catalogued as the step ``model_<name>``. Per sequence it
writes the parameter trajectories b_X(t) and b_I(t) (the paper's Section 5
dynamic parameterisation), and for the model an AU basis learnt from each
sequence's FACS-coded peak frame against its neutral frame.
"""
from __future__ import annotations

import numpy as np

from ..catalogue import peak_position
from ..errors import ParameterError
from ..model import build_model, learn_au_displacements, load_model, save_model
from ..pca import concatenated_blocks
from .base import AGGREGATE_ID, AggregateTransform, OutputSpec, Param, whole_array_chunks
from .procrustes import procrustes_step
from .register_global import METHODS

MODEL_PREFIX = "model_"


def model_step(name: str) -> str:
    return f"{MODEL_PREFIX}{name}"


def _au_basis(model, inputs, b_shape_per_sequence):
    peaks, neutrals, au_sets = [], [], []
    for source, b in zip(inputs, b_shape_per_sequence):
        neutral = int(source.array(procrustes_step(source.spec.params["method"]),
                                   "neutral_index")[0])
        peaks.append(b[peak_position(source.sequence, source.frames)])
        neutrals.append(b[neutral])
        au_sets.append([int(a) for a in source.sequence["aus"]])
    return learn_au_displacements(model, np.stack(peaks), np.stack(neutrals), au_sets)


class BuildModel(AggregateTransform):
    def step_name(self, params):
        return model_step(params["name"])

    def input_steps(self, params):
        return (procrustes_step(params["method"]),)

    def compute_all(self, store, inputs, outputs, group, params):
        step = procrustes_step(params["method"])
        shapes = [i.array(step, "vertices_mm") for i in inputs]
        colours = [i.array(step, "colours") for i in inputs]
        first = inputs[0]
        trained_on = [(i.spec.sequence_id, int(f)) for i in inputs for f in i.frames]
        model = build_model(
            concatenated_blocks(shapes), concatenated_blocks(colours) if params["texture"] else None,
            first.array(step, "faces")[...], first.array(step, "uv_grid")[...].astype(np.float64),
            trained_on, n_components=params["n_components"] or None,
            n_texture_components=params["n_components"] or None,
            variance_kept=None if params["n_components"] else params["variance_kept"],
            name=params["name"], provenance={"store_fingerprints": [i.spec.fingerprint for i in inputs]})
        summaries, trajectories = [], []
        for source, sink, shape_array, colour_array in zip(inputs, outputs, shapes, colours):
            b_shape = model.project(np.asarray(shape_array[...], np.float32))
            trajectories.append(b_shape)
            sink.create("b_shape", b_shape.shape)[...] = b_shape
            if model.texture is not None:
                b_texture = model.project_texture(np.asarray(colour_array[...], np.float32))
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


def open_model(store, name: str):
    """The model ``name`` built in ``store`` (a :class:`~d3dfacs.model.MorphableModel`)."""
    derived = store.table("derived")
    row = derived[(derived["sequence_id"] == AGGREGATE_ID) & (derived["step"] == model_step(name))
                  & (derived["status"] == "done")]
    if row.empty:
        built = sorted(s[len(MODEL_PREFIX):] for s in derived["step"].unique()
                       if s.startswith(MODEL_PREFIX))
        raise ParameterError(f"no model {name!r} in {store.url}; built: {built or 'none'} "
                             f"(run 'd3dfacs run STORE build_model --param name={name}')")
    return load_model(store.zarr_root[row.iloc[0]["array_path"]], name)



TRANSFORM = BuildModel(
    name="build_model", version="1",
    description="Build the named PCA shape and texture model; parameterise every sequence.",
    params=(
        Param("name", str, "default", help="model name (several can coexist)"),
        Param("method", str, "aam_tps", choices=METHODS, help="whose aligned meshes"),
        Param("n_components", int, 0, minimum=0, maximum=4096,
              help="components to keep (0: by variance_kept)"),
        Param("variance_kept", float, 0.98, minimum=0.01, maximum=1.0),
        Param("texture", bool, True, help="also build the texture model"),
    ),
    writes=(
        OutputSpec("b_shape", "float32", ("frame", "component"), "", whole_array_chunks),
        OutputSpec("b_texture", "float32", ("frame", "texture_component"), "", whole_array_chunks),
    ),
    extra={"order": 9, "step_prefix": MODEL_PREFIX})
