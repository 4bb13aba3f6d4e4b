"""Store-level operations on built models (the CLI's ``resynthesise`` and ``synthesise``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import ParameterError, StoreError
from ..runtime.outdir import check_files, check_out, confined, staged_out
from ..names import AGGREGATE_ID, DONE, MODEL_PREFIX, model_step, procrustes_step
from .morphable import MorphableModel
from .resynthesis import resynthesis_report, resynthesise
from .storage import load_model


def open_model(store, name: str) -> "MorphableModel":
    """The model ``name`` built in ``store`` (a :class:`~d3dfacs.model.MorphableModel`)."""
    derived = store.table("derived")
    row = derived[(derived["sequence_id"] == AGGREGATE_ID) & (derived["step"] == model_step(name))
                  & (derived["status"] == DONE)]
    if row.empty:
        built = sorted(s[len(MODEL_PREFIX):] for s in derived["step"].unique()
                       if s.startswith(MODEL_PREFIX))
        raise ParameterError(f"no model {name!r} in {store.url}; built: {built or 'none'} "
                             f"(run 'd3dfacs run STORE build_model --param name={name}')")
    return load_model(store.zarr_root[row.iloc[0]["array_path"]], name)


def sequence_parameters(store, model_name: str, sequence_id: str) -> tuple[np.ndarray, str]:
    """``b_X(t)`` of a sequence under a model, and the model's aligned-mesh step."""
    derived = store.table("derived")
    row = derived[(derived["sequence_id"] == sequence_id)
                  & (derived["step"] == model_step(model_name)) & (derived["status"] == DONE)]
    if row.empty:
        raise ParameterError(f"{sequence_id} has no parameters under model {model_name!r}")
    import json
    method = json.loads(row.iloc[0]["params_json"])["method"]
    return store.open_array(f"{row.iloc[0]['array_path']}/b_shape")[...], procrustes_step(method)


def resynthesise_sequence(store, model_name: str, sequence_id: str, out_dir, *,
                          n_components: int | None = None, fmt: str = "obj",
                          overwrite: bool = False) -> tuple[list[Path], pd.DataFrame]:
    """Write a sequence re-synthesised from its parameters (eq. 3).

    ``out_dir`` is written all-or-nothing (:func:`d3dfacs.runtime.outdir.staged_out`):
    new, empty or, with ``overwrite``, an earlier d3dfacs output, replaced
    only once every mesh is written; a failure leaves it as it was.

    Returns
    -------
    (paths written, report)
        The report (see :func:`d3dfacs.model.resynthesis_report`) compares
        the re-synthesis with the sequence's aligned registered meshes: error
        in mm and storage ratio against the number of components.

    Raises
    ------
    OutFolderError
        ``out_dir`` holds files d3dfacs did not write, or is an earlier
        output and not ``overwrite`` (raised before any work).
    """
    target = check_out(out_dir, overwrite=overwrite)
    from ..io.obj import write_obj
    from ..io.ply import write_ply
    full_model = open_model(store, model_name)
    stem = _file_stem(store, sequence_id)  # before any mesh: a tampered id is refused
    b_t, aligned_step = sequence_parameters(store, model_name, sequence_id)
    model = full_model
    if n_components is not None:
        model = full_model.truncate(n_components)
        b_t = b_t[:, :n_components]
    meshes = resynthesise(model, b_t)
    frames = store.table("frames")
    frames = frames[frames["sequence_id"] == sequence_id].sort_values("frame_index")["frame"]
    derived = store.table("derived")
    row = derived[(derived["sequence_id"] == sequence_id) & (derived["step"] == aligned_step)
                  & (derived["status"] == DONE)]
    aligned = store.open_array(f"{row.iloc[0]['array_path']}/vertices_mm")[...]
    report = resynthesis_report(full_model, aligned)
    names = [f"{stem}_{int(frame):03d}.{fmt}" for frame in frames]
    with staged_out(target, overwrite=overwrite) as work:
        for name, mesh in zip(names, meshes):
            path = confined(work, name, what="re-synthesised file name")
            if fmt == "obj":
                write_obj(path, mesh, model.uv_grid, model.faces)
            else:
                write_ply(path, mesh, model.faces)
    return [target / name for name in names[:len(meshes)]], report


def _file_stem(store, sequence_id: str) -> str:
    """The sequence's folder name, the stem of its files, once the catalogue
    row checks out (a tampered ``sequence_id`` such as ``a/../../x`` must
    never become a path: :func:`d3dfacs.store.schema.sequence_name_problem`)."""
    from ..store.schema import sequence_name_problem
    sequences = store.table("sequences")
    row = sequences[sequences["sequence_id"] == sequence_id]
    if row.empty:
        raise ParameterError(f"no sequence {sequence_id!r} in {store.url}")
    problem = sequence_name_problem(sequence_id, row.iloc[0]["subject"], row.iloc[0]["folder"])
    if problem is not None:
        raise StoreError(f"{store.url}: catalog sequences: {problem}")
    return str(row.iloc[0]["folder"])


def synthesised_appearance(model: MorphableModel, facs, *, intensity: float = 1.0):
    """Mesh and UV texture image showing ``facs`` (both driven by the AU basis).

    Returns
    -------
    (mesh, image, driven)
        ``mesh`` (n, 3) float32 mm; ``image`` a (rows, cols, 3) uint8 UV image
        or None (no UV texture model); ``driven`` is True when the image was
        synthesised from the AUs, False when it is the mean texture (a model
        built before AU texture displacements were learnt).
    """
    from .export import vertex_colour_texture
    from .texture import fill_outside_region
    mesh = model.synthesise(facs, intensity=intensity)
    if model.texture is None:
        return mesh, None, False
    driven = model.au_basis is not None and model.au_basis.has_texture
    texture = (model.synthesise_texture(facs, intensity=intensity) if driven
               else model.texture.mean.reshape(model.texture_shape))
    if not np.isfinite(texture).all():
        raise ParameterError(f"synthesised texture of {str(facs)!r} is not finite")
    if len(model.texture_shape) != 3:  # per-vertex colours: baked into a UV image
        return mesh, vertex_colour_texture(model.uv_grid, model.faces, texture), driven
    region = np.any(model.texture.mean.reshape(model.texture_shape) != 0, axis=2)
    image = np.clip(np.rint(texture), 0, 255).astype(np.uint8)
    # Outside the model's face the texture is 0: give those pixels the nearest
    # face colour so no triangle at the face's edge samples black.
    return mesh, fill_outside_region(image, region), driven


def synthesise_obj(store, model_name: str, facs, out_path, *, intensity: float = 1.0,
                   texture: str = "model", overwrite: bool = False) -> tuple[dict, bool]:
    """Write a face showing ``facs`` as OBJ + MTL + PNG (the CLI's ``synthesise``).

    Parameters
    ----------
    store : d3dfacs.store.Store
    model_name : str
    facs : str
        FACS combination, e.g. ``"12+25"``.
    out_path : path-like
        The ``.obj``; the ``.mtl`` and ``.png`` go beside it.
    intensity : float
        Scale of every AU's learnt displacement (shape and texture).
    texture : {"model", "checkerboard"}
        The PNG: the texture synthesised from the AUs (the model's AU texture
        displacements on its mean neutral texture: wrinkles, lip colour; the
        mean texture ``I_mean`` for a model built without them), or a
        checkerboard showing the surface's stretch.
    overwrite : bool
        Replace existing files of the three names; otherwise they are an
        error, raised before any work. Written all-or-nothing; no other file
        beside them is touched.

    Returns
    -------
    (paths, textured)
        ``paths`` as :func:`d3dfacs.model.export_textured_obj`; ``textured``
        is False when ``texture="model"`` fell back to the checkerboard (the
        model has no texture model).
    """
    from .export import export_textured_obj, textured_obj_paths
    if texture not in ("model", "checkerboard"):
        raise ParameterError(f"texture must be 'model' or 'checkerboard', got {texture!r}")
    check_files(list(textured_obj_paths(out_path).values()), overwrite=overwrite)
    model = open_model(store, model_name)
    mesh, image, _ = synthesised_appearance(model, facs, intensity=intensity)
    if texture == "checkerboard":
        image = None
    paths = export_textured_obj(mesh, model.faces, model.uv_grid, out_path,
                                "checkerboard" if image is None else image, overwrite=overwrite)
    return paths, image is not None or texture != "model"
