"""How well AU-driven synthesis reproduces the peaks it should show.

For every AU combination coded at a sequence's peak frame, the model's
synthesis (:meth:`d3dfacs.model.MorphableModel.synthesise` and
:meth:`~d3dfacs.model.MorphableModel.synthesise_texture`) is compared with
that peak, beside a "mean face" reference (the model's mean shape and mean
texture: what a synthesis that ignored the AUs would show).

The truth is the pipeline's own registration of the peak frame, not the
generator's canonical surface (which has no vertex-to-vertex correspondence
with the model's mesh):

- shape: the Procrustes-aligned registered mesh of the peak frame (Steps
  4-5, in the model's frame); the synthesised mesh is rigidly aligned to it
  (residual pose removed) and the error is the mean per-vertex Euclidean
  distance in mm;
- texture: the registered texture of the peak frame at the model's size
  (UV model: Step 3's registered UV texture, covered face pixels only;
  per-vertex model: the mesh colours, vertices Step 4 did not fill), RMS
  over the covered entries in 8-bit grey levels.

The model is usually trained on these very sequences, so the scores are
in-sample: they tell whether synthesis shows what the AU basis learnt, not
how it generalises.
"""
from __future__ import annotations

import json
import os
from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from ..errors import ParameterError
from ..facs import as_combo
from ..geometry.procrustes import align_rigid
from ..model.api import open_model
from ..model.texture import uv_texture_missing, uv_texture_samples
from ..names import AGGREGATE_ID, DEFAULT_METHOD, DONE, global_step, meshes_step, model_step, \
    procrustes_step
from ..store.schema import peak_position
from ..transforms.views import open_output
from .sources import frame_numbers, step_outputs

__all__ = ["SYNTHESIS_COLUMNS", "peak_truths", "synthesis_scores", "synthesis_figure",
           "MEAN_FACE", "SYNTHESISED"]

SYNTHESISED = "synthesised"
MEAN_FACE = "mean face"
#: Columns of the per-combination table.
SYNTHESIS_COLUMNS = ["combination", "face", "n_sequences", "mesh_error_mm", "texture_rms_grey",
                     "mesh_change_error_mm", "texture_change_rms_grey"]


def _model_params(store, name: str) -> dict:
    derived = store.table("derived")
    row = derived[(derived["sequence_id"] == AGGREGATE_ID) & (derived["step"] == model_step(name))
                  & (derived["status"] == DONE)]
    return json.loads(row.iloc[0]["params_json"] or "{}") if len(row) else {}


def _combination(aus) -> str:
    """The peak's AU numbers as a bare FACS string ("12+25")."""
    return "+".join(str(n) for n in sorted({int(a) for a in aus}))


def peak_truths(store, model, sequences: pd.DataFrame, method: str) -> list[dict]:
    """Each sequence's peak frame as the scoring truth.

    Returns
    -------
    list of dict
        ``sequence_id``, ``combination``, ``mesh`` (n, 3) float64 mm (aligned),
        ``texture`` (``model.texture_shape``) float64 grey levels or None,
        ``observed`` (same shape, bool) or None. Sequences without the
        model's aligned meshes are left out.
    """
    aligned = step_outputs(store, procrustes_step(method))
    registered = step_outputs(store, global_step(method))
    filled = step_outputs(store, meshes_step(method))
    uv = model.texture is not None and len(model.texture_shape) == 3
    region = (np.any(model.texture.mean.reshape(model.texture_shape) != 0, axis=2)
              if uv else None)
    truths = []
    for sequence in sequences.to_dict("records"):
        sid = sequence["sequence_id"]
        if sid not in aligned or not len(sequence.get("aus", [])):
            continue
        peak = peak_position(sequence, frame_numbers(store, sequence))
        neutral = int(store.open_array(f"{aligned[sid]}/neutral_index")[0])
        truth = {"sequence_id": sid, "combination": _combination(sequence["aus"])}
        for key, frame in (("", peak), ("neutral_", neutral)):
            mesh = np.asarray(store.open_array(f"{aligned[sid]}/vertices_mm")[frame], np.float64)
            texture, observed = _frame_texture(store, model, sid, frame, registered.get(sid),
                                               aligned[sid], filled.get(sid), region)
            truth.update({f"{key}mesh": mesh, f"{key}texture": texture,
                          f"{key}observed": observed})
        truths.append(truth)
    return truths


def _frame_texture(store, model, sid, frame, registered, aligned, filled, region):
    """(texture, observed) of one frame at the model's texture shape, or (None, None)."""
    if model.texture is None:
        return None, None
    if region is not None:
        if registered is None:
            return None, None
        # Registered textures may be views rendered on demand, not stored arrays.
        image = open_output(store, registered, "texture")[frame][None]
        mask = open_output(store, registered, "mask")[frame][None]
        texture = uv_texture_samples(image, mask, region, model.texture_shape[0])[0]
        observed = np.repeat((region & ~uv_texture_missing(mask, region)[0])[..., None], 3,
                             axis=2)
        return np.asarray(texture, np.float64), observed
    texture = store.open_array(f"{aligned}/colours")[frame].astype(np.float64)
    observed = np.ones(texture.shape, bool)
    if filled is not None:
        observed &= ~store.open_array(f"{filled}/filled")[frame][:, None]
    return texture, observed


def _mesh_error_mm(mesh: np.ndarray, truth: np.ndarray) -> float:
    """Mean per-vertex distance after the best rigid alignment onto the truth."""
    R, t, _ = align_rigid(np.asarray(mesh, np.float64), truth)
    return float(np.linalg.norm(mesh @ R.T + t - truth, axis=1).mean())


def _texture_rms(texture, truth: Mapping) -> float:
    if texture is None or truth["texture"] is None or not truth["observed"].any():
        return float("nan")
    # Clipped as the exported PNG is: what a viewer sees.
    shown = np.clip(np.rint(texture), 0, 255)
    diff = (shown - truth["texture"])[truth["observed"]]
    return float(np.sqrt(np.mean(diff ** 2)))


def _change_errors(change: tuple, truth: Mapping) -> tuple[float, float]:
    """Errors of a predicted peak-minus-neutral change against the sequence's own.

    Identity (who the subject is) cancels in the truth's change, so this
    isolates what the AUs do; the mean face predicts no change at all.
    """
    mesh_change, texture_change = change
    true_mesh = truth["mesh"] - truth["neutral_mesh"]
    mesh_error = float(np.linalg.norm(mesh_change - true_mesh, axis=1).mean())
    if truth["texture"] is None or texture_change is None:
        return mesh_error, float("nan")
    both = truth["observed"] & truth["neutral_observed"]
    if not both.any():
        return mesh_error, float("nan")
    diff = texture_change - (truth["texture"] - truth["neutral_texture"])
    return mesh_error, float(np.sqrt(np.mean(diff[both] ** 2)))


def _faces(model, combination: str) -> dict[str, tuple]:
    """Synthesised and mean-face ``(mesh, texture, (mesh change, texture change))``
    for one combination; changes are peak minus the synthesis's neutral base."""
    mean_texture = (None if model.texture is None
                    else model.texture.mean.reshape(model.texture_shape))
    basis = model.au_basis
    mesh = model.synthesise(combination).astype(np.float64)
    mesh_change = mesh - model.reconstruct(basis.neutral).astype(np.float64)
    texture = texture_change = None
    if basis.has_texture:
        texture = model.synthesise_texture(combination).astype(np.float64)
        texture_change = texture - model.reconstruct_texture(basis.texture_neutral)
    mean_mesh = model.shape.mean.reshape(-1, 3)
    no_texture_change = None if mean_texture is None else np.zeros(mean_texture.shape)
    return {SYNTHESISED: (mesh, texture, (mesh_change, texture_change)),
            MEAN_FACE: (mean_mesh, mean_texture, (np.zeros(mean_mesh.shape),
                                                  no_texture_change))}


def synthesis_scores(store, model_name: str, sequences: pd.DataFrame | None = None
                     ) -> tuple[pd.DataFrame, list[dict]]:
    """Per-combination errors of AU-driven synthesis and of the mean face.

    Parameters
    ----------
    store : d3dfacs.store.Store
    model_name : str
        A built model with an AU basis.
    sequences : DataFrame, optional
        ``sequences`` rows to score (default: all).

    Returns
    -------
    (table, truths)
        ``table``: :data:`SYNTHESIS_COLUMNS`, two rows per combination
        (``face`` = "synthesised" and "mean face"), errors averaged over
        the combination's sequences; a synthesis from a basis without
        texture displacements has NaN texture error. ``mesh_error_mm`` and
        ``texture_rms_grey`` compare the faces themselves (the subject's
        identity, which no AU code carries, dominates them);
        ``*_change_*`` compare the peak-minus-neutral change (the synthesis
        against its own neutral base, the truth against the sequence's
        neutral frame; the mean face predicts no change), which is what
        the AUs should explain. ``truths`` as
        :func:`peak_truths` (for figures).

    Raises
    ------
    ParameterError
        The model has no AU basis.
    """
    model = open_model(store, model_name)
    if model.au_basis is None:
        raise ParameterError(f"model {model_name!r} has no AU basis (built from fewer than "
                             "2 sequences)")
    method = _model_params(store, model_name).get("method", DEFAULT_METHOD)
    if sequences is None:
        sequences = store.table("sequences")
    known = set(model.au_basis.codes.tolist())
    truths = [t for t in peak_truths(store, model, sequences, method)
              if set(as_combo(t["combination"]).numbers) <= known]
    rows = []
    for combination in sorted({t["combination"] for t in truths}, key=_combo_order):
        group = [t for t in truths if t["combination"] == combination]
        for face, (mesh, texture, change) in _faces(model, combination).items():
            changes = np.array([_change_errors(change, t) for t in group])
            rows.append({"combination": combination, "face": face, "n_sequences": len(group),
                         "mesh_error_mm": float(np.mean([_mesh_error_mm(mesh, t["mesh"])
                                                         for t in group])),
                         "texture_rms_grey": float(np.mean([_texture_rms(texture, t)
                                                            for t in group])),
                         "mesh_change_error_mm": float(changes[:, 0].mean()),
                         "texture_change_rms_grey": float(changes[:, 1].mean())})
    return pd.DataFrame(rows, columns=SYNTHESIS_COLUMNS), truths


def _combo_order(combination: str) -> tuple:
    return tuple(int(n) for n in combination.split("+"))


def _vertex_colours(model, texture: np.ndarray) -> np.ndarray:
    """(n, 3) colours in [0, 1]: a UV texture sampled at the vertices' UVs."""
    texture = np.clip(np.asarray(texture, np.float64), 0, 255) / 255.0
    if texture.ndim == 2:
        return texture
    rows, cols = texture.shape[:2]
    s, t = model.uv_grid[:, 0], model.uv_grid[:, 1]
    r = np.clip(np.rint((1 - t) * rows - 0.5), 0, rows - 1).astype(int)  # t upward
    c = np.clip(np.rint(s * cols - 0.5), 0, cols - 1).astype(int)
    return texture[r, c]


def _draw_face(ax, model, mesh: np.ndarray, colours: np.ndarray | None, bounds) -> None:
    """A frontal, Lambert-shaded, painter's-order render of a coloured mesh."""
    from matplotlib.collections import PolyCollection

    faces = model.faces
    corners = mesh[faces]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    facing = normal[:, 2] > 0
    length = np.linalg.norm(normal, axis=1)
    light = np.array([0.3, 0.4, 1.0]) / np.linalg.norm([0.3, 0.4, 1.0])
    shade = 0.35 + 0.65 * np.clip(normal @ light / np.where(length > 0, length, 1), 0, 1)
    base = (np.full((len(faces), 3), 0.8) if colours is None
            else colours[faces].mean(axis=1))
    order = np.argsort(corners[:, :, 2].mean(axis=1))
    order = order[facing[order]]
    polygons = corners[order][:, :, :2]
    ax.add_collection(PolyCollection(polygons, facecolors=np.clip(base[order] * shade[order,
                                                                  None], 0, 1),
                                     edgecolors="none", antialiased=False))
    ax.set_xlim(bounds[0], bounds[1])
    ax.set_ylim(bounds[2], bounds[3])
    ax.set_aspect("equal")
    ax.axis("off")


def synthesis_figure(store, model_name: str, truths: Sequence[dict], path, *,
                     combinations: int = 4) -> str | None:
    """PNG: synthesised faces for up to ``combinations`` AU combinations beside
    their ground-truth (registered) peaks; None when there is nothing to draw.

    Rows are combinations (the most often coded first); columns the
    synthesised face and one true peak of that combination, rendered
    frontally with their textures, then the two UV textures.
    """
    from ..model.figures import _pyplot

    if not truths:
        return None
    model = open_model(store, model_name)
    counts = pd.Series([t["combination"] for t in truths]).value_counts(sort=False)
    chosen = sorted(counts.index, key=lambda c: (-counts[c], _combo_order(c)))[:combinations]
    plt = _pyplot()
    uv = model.texture is not None and len(model.texture_shape) == 3
    columns = 4 if uv else 2
    fig, axes = plt.subplots(len(chosen), columns, figsize=(3 * columns, 3 * len(chosen)),
                             squeeze=False)
    for row, combination in zip(axes, chosen):
        truth = next(t for t in truths if t["combination"] == combination)
        mesh, texture, _ = _faces(model, combination)[SYNTHESISED]
        if texture is None and model.texture is not None:
            texture = model.texture.mean.reshape(model.texture_shape)
        R, t, _ = align_rigid(mesh, truth["mesh"])
        mesh = mesh @ R.T + t
        both = np.vstack([mesh, truth["mesh"]])
        lo, hi = both[:, :2].min(axis=0), both[:, :2].max(axis=0)
        half = (hi - lo).max() * 0.53
        centre = (lo + hi) / 2
        bounds = (centre[0] - half, centre[0] + half, centre[1] - half, centre[1] + half)
        for ax, (face, tex, title) in zip(row, [
                (mesh, texture, f"synthesised {combination}"),
                (truth["mesh"], truth["texture"], f"peak of {truth['sequence_id']}")]):
            _draw_face(ax, model, face, None if tex is None else _vertex_colours(model, tex),
                       bounds)
            ax.set_title(title, fontsize=8)
        if uv:
            for ax, tex, title in ((row[2], texture, "synthesised UV texture"),
                                   (row[3], truth["texture"], "registered peak UV texture")):
                ax.imshow(np.clip(np.rint(tex), 0, 255).astype(np.uint8))
                ax.set_title(title, fontsize=8)
                ax.axis("off")
    fig.tight_layout()
    fig.savefig(os.fspath(path), dpi=100)
    plt.close(fig)
    return os.fspath(path)
