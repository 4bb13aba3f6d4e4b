"""Morphable-model quality: compactness, generalisation and specificity.

The standard measures of statistical shape models (Styner et al. 2003;
Booth et al., LSFM 2016), as functions of the number of components k:

- **compactness**: share of the training variance the first k components
  explain;
- **generalisation**: mean per-vertex Euclidean error (mm) of reconstructing
  *held-out* meshes from their first k parameters (eq. 4 then eq. 3), with
  models trained in memory on subject-exclusive folds (leave one subject
  out) when the selection has several subjects, otherwise sequence-exclusive
  folds (leave one sequence out);
- **specificity**: for random shapes ``b ~ N(0, diag(lambda_1..k))`` of the
  model trained on every selected sequence, the mean per-vertex distance
  (mm) to the nearest training mesh (nearest in the Euclidean norm of the
  stacked coordinates, i.e. by RMS vertex distance).

Low generalisation error means the model describes unseen faces; low
specificity error means what it generates looks like real data.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import pandas as pd

from ..errors import ParameterError
from ..model.build import build_model
from ..model.morphable import MorphableModel

QUALITY_COLUMNS = ["n_components", "compactness", "generalisation_mm",
                   "generalisation_std_mm", "specificity_mm", "specificity_std_mm",
                   "train_reconstruction_mm"]


def holdout_folds(sequence_ids: Sequence[str], subjects: Sequence[str],
                  max_folds: int = 8) -> tuple[str, list[list[str]]]:
    """Held-out groups: one subject each when possible, else one sequence each.

    Parameters
    ----------
    sequence_ids, subjects : sequences of str, same length
    max_folds : int
        At most this many folds, spread evenly over the groups.

    Returns
    -------
    kind : {"subject", "sequence"}
    folds : list of lists of sequence ids
        The held-out sequences of each fold.
    """
    if len(sequence_ids) != len(subjects):
        raise ParameterError("holdout_folds: sequence_ids and subjects differ in length")
    if len(sequence_ids) < 2:
        raise ParameterError("holdout_folds: need at least 2 sequences to hold one out")
    by_subject: dict[str, list[str]] = {}
    for sid, subject in zip(sequence_ids, subjects):
        by_subject.setdefault(subject, []).append(sid)
    if len(by_subject) >= 2:
        kind, groups = "subject", [by_subject[s] for s in sorted(by_subject)]
    else:
        kind, groups = "sequence", [[s] for s in sorted(sequence_ids)]
    if len(groups) > max_folds:
        pick = np.unique(np.linspace(0, len(groups) - 1, max_folds).round().astype(int))
        groups = [groups[i] for i in pick]
    return kind, groups


def mean_vertex_error_mm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Mean per-vertex Euclidean distance of each pair of meshes.

    Parameters
    ----------
    a, b : (m, n, 3) float arrays, mm

    Returns
    -------
    (m,) float64, mm
    """
    return np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64),
                          axis=-1).mean(axis=-1)


def reconstruction_errors(model: MorphableModel, meshes: np.ndarray,
                          ks: Sequence[int]) -> np.ndarray:
    """Per-mesh reconstruction error from the first k parameters, for each k.

    Returns
    -------
    (len(ks), m) float64, mm
    """
    b = model.project(meshes)
    return np.stack([mean_vertex_error_mm(model.reconstruct(b[:, :k]), meshes) for k in ks])


def _fit(meshes: np.ndarray, max_components: int) -> MorphableModel:
    """A shape-only PCA model of ``meshes`` (no topology: only vertices matter)."""
    k = max(1, min(max_components, len(meshes) - 1))
    n = meshes.shape[1]
    return build_model(np.asarray(meshes, np.float32), None, np.zeros((0, 3), np.int32),
                       np.zeros((n, 2)),
                       n_components=k, variance_kept=None, name="evaluation",
                       max_components=max(k, 1))


def specificity(model: MorphableModel, training: np.ndarray, ks: Sequence[int], *,
                n_samples: int = 100, seed: int = 0) -> np.ndarray:
    """Specificity samples: distance of random model shapes to the training set.

    Parameters
    ----------
    model : MorphableModel
    training : (m, n, 3) float array, mm
        The meshes the model was trained on.
    ks : sequence of int
    n_samples : int
    seed : int
        The same seed gives the same samples.

    Returns
    -------
    (len(ks), n_samples) float64, mm
        Mean per-vertex distance of each sample to its nearest training mesh.
    """
    rng = np.random.default_rng(seed)
    flat = np.asarray(training, np.float64).reshape(len(training), -1)
    squared = (flat ** 2).sum(axis=1)
    sigma = model.shape.sigma
    out = np.empty((len(ks), n_samples))
    for i, k in enumerate(ks):
        b = rng.standard_normal((n_samples, k)) * sigma[:k]
        samples = model.reconstruct(b).reshape(n_samples, -1).astype(np.float64)
        distance2 = squared[None, :] - 2 * samples @ flat.T + (samples ** 2).sum(1)[:, None]
        nearest = np.argmin(distance2, axis=1)
        out[i] = mean_vertex_error_mm(samples.reshape(n_samples, -1, 3),
                                      flat[nearest].reshape(n_samples, -1, 3))
    return out


def component_counts(k_max: int, n_points: int = 12) -> list[int]:
    """About ``n_points`` component counts from 1 to ``k_max``, denser at the start."""
    if k_max < 1:
        raise ParameterError(f"k_max must be >= 1, got {k_max}")
    ks = np.unique(np.round(np.geomspace(1, k_max, n_points)).astype(int))
    return [int(k) for k in ks]


def model_quality(meshes: Mapping[str, np.ndarray], subjects: Mapping[str, str], *,
                  max_components: int = 64, n_samples: int = 100, max_folds: int = 8,
                  seed: int = 0) -> tuple[pd.DataFrame, dict]:
    """Compactness, generalisation and specificity curves.

    Parameters
    ----------
    meshes : mapping sequence_id -> (frames, n, 3) float array, mm
        Procrustes-aligned registered meshes of one topology (any subset
        of their vertices, the same for every mesh: the measures are means
        over vertices).
    subjects : mapping sequence_id -> subject
    max_components : int
        Largest k evaluated (also bounded by the training frames - 1).
    n_samples : int
        Specificity samples per k.
    max_folds : int
    seed : int

    Returns
    -------
    curves : DataFrame
        :data:`QUALITY_COLUMNS` but ``train_reconstruction_mm``, one row per k.
    info : dict
        ``fold_kind``, ``folds`` (held-out ids), ``n_training_frames``,
        ``n_vertices``.
    """
    ids = sorted(meshes)
    kind, folds = holdout_folds(ids, [subjects[s] for s in ids], max_folds)
    everything = np.concatenate([np.asarray(meshes[s], np.float32) for s in ids])
    full = _fit(everything, max_components)
    per_fold = []
    k_limit = full.shape.n_components
    for held in folds:
        train = np.concatenate([np.asarray(meshes[s], np.float32) for s in ids if s not in held])
        fold_model = _fit(train, max_components)
        per_fold.append((fold_model, np.concatenate([np.asarray(meshes[s], np.float32)
                                                     for s in held])))
        k_limit = min(k_limit, fold_model.shape.n_components)
    ks = component_counts(k_limit)
    general = np.concatenate([reconstruction_errors(m, held, ks) for m, held in per_fold], axis=1)
    specific = specificity(full, everything, ks, n_samples=n_samples, seed=seed)
    curves = pd.DataFrame({
        "n_components": ks,
        "compactness": [float(full.shape.cumulative_variance[k - 1]) for k in ks],
        "generalisation_mm": general.mean(axis=1), "generalisation_std_mm": general.std(axis=1),
        "specificity_mm": specific.mean(axis=1), "specificity_std_mm": specific.std(axis=1)})
    info = {"fold_kind": kind, "folds": folds, "n_training_frames": int(len(everything)),
            "n_vertices": int(everything.shape[1])}
    return curves, info


def stored_model_errors(model: MorphableModel, sequences_meshes, ks: Sequence[int]) -> np.ndarray:
    """In-sample reconstruction error of a stored model, mean over frames.

    Parameters
    ----------
    model : MorphableModel
    sequences_meshes : iterable of (frames, n, 3) arrays, mm
        The model's own (full-resolution) training meshes, one sequence at a
        time (memory holds one sequence).
    ks : sequence of int
        Clipped to the model's component count.

    Returns
    -------
    (len(ks),) float64, mm
    """
    ks = [min(int(k), model.shape.n_components) for k in ks]
    total, frames = np.zeros(len(ks)), 0
    for meshes in sequences_meshes:
        errors = reconstruction_errors(model, np.asarray(meshes, np.float32), ks)
        total += errors.sum(axis=1)
        frames += errors.shape[1]
    return total / max(frames, 1)


def subsample_vertices(n_vertices: int, max_vertices: int) -> np.ndarray:
    """Evenly spaced vertex indices, at most ``max_vertices`` of them."""
    if n_vertices <= max_vertices:
        return np.arange(n_vertices)
    return np.unique(np.linspace(0, n_vertices - 1, max_vertices).round().astype(np.int64))
