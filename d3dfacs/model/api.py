"""Store-level operations on built models (the CLI's ``resynthesise`` and ``synthesise``)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..errors import ParameterError
from ..names import DONE, model_step, procrustes_step
from .linear import resynthesis_report, resynthesise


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
                          n_components: int | None = None, fmt: str = "obj"
                          ) -> tuple[list[Path], pd.DataFrame]:
    """Write a sequence re-synthesised from its parameters (eq. 3).

    Returns
    -------
    (paths written, report)
        The report (see :func:`d3dfacs.model.resynthesis_report`) compares
        the re-synthesis with the sequence's aligned registered meshes: error
        in mm and storage ratio against the number of components.
    """
    from ..io.obj import write_obj
    from ..io.ply import write_ply
    from ..transforms.build_model import open_model
    full_model = open_model(store, model_name)
    b_t, aligned_step = sequence_parameters(store, model_name, sequence_id)
    model = full_model
    if n_components is not None:
        model = full_model.truncate(n_components)
        b_t = b_t[:, :n_components]
    meshes = resynthesise(model, b_t)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    frames = store.table("frames")
    frames = frames[frames["sequence_id"] == sequence_id].sort_values("frame_index")["frame"]
    stem = sequence_id.split("/", 1)[1]
    written = []
    for frame, mesh in zip(frames, meshes):
        path = out / f"{stem}_{int(frame):03d}.{fmt}"
        if fmt == "obj":
            write_obj(path, mesh, model.uv_grid, model.faces)
        else:
            write_ply(path, mesh, model.faces)
        written.append(path)
    derived = store.table("derived")
    row = derived[(derived["sequence_id"] == sequence_id) & (derived["step"] == aligned_step)
                  & (derived["status"] == DONE)]
    aligned = store.open_array(f"{row.iloc[0]['array_path']}/vertices_mm")[...]
    return written, resynthesis_report(full_model, aligned)


def synthesise_obj(store, model_name: str, facs, out_path, *, intensity: float = 1.0,
                   texture: str = "model") -> tuple[dict, bool]:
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
        Scale of every AU's learnt displacement.
    texture : {"model", "checkerboard"}
        The PNG: the texture model's mean UV image (eq. 3's ``I_mean``), or
        a checkerboard showing the surface's stretch.

    Returns
    -------
    (paths, textured)
        ``paths`` as :func:`d3dfacs.model.export_textured_obj`; ``textured``
        is False when ``texture="model"`` fell back to the checkerboard (the
        model has no UV texture model).
    """
    from .linear import export_textured_obj, model_texture_image
    from ..transforms.build_model import open_model
    if texture not in ("model", "checkerboard"):
        raise ParameterError(f"texture must be 'model' or 'checkerboard', got {texture!r}")
    model = open_model(store, model_name)
    mesh = model.synthesise(facs, intensity=intensity)
    image = model_texture_image(model) if texture == "model" else None
    paths = export_textured_obj(mesh, model.faces, model.uv_grid, out_path,
                                "checkerboard" if image is None else image)
    return paths, image is not None or texture != "model"
