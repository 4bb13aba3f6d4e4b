"""Dynamic parameterisation (Section 5): a sequence's meshes as a shape-parameter
trajectory ``b_X(t)`` (eq. 4), meshes again from it (eq. 3), and the storage
saved against the error made."""
from __future__ import annotations

from typing import Iterable

import numpy as np
import pandas as pd

from ..errors import ParameterError
from .morphable import MorphableModel

__all__ = ["parameterise_sequence", "resynthesise", "resynthesis_report"]


def parameterise_sequence(model: MorphableModel, meshes: np.ndarray, *,
                          n_components: int | None = None) -> np.ndarray:
    """Shape parameters ``b_X(t)`` of every frame of a sequence (eq. 4).

    Parameters
    ----------
    model : MorphableModel
    meshes : (frames, n, 3) float array, mm, aligned
    n_components : int, optional
        Keep only the first parameters.

    Returns
    -------
    (frames, k) float32
    """
    meshes, single = model._mesh_batch(meshes)
    if single:
        meshes = meshes[None]
    b = model.project(meshes)
    if n_components is not None:
        b = b[:, :int(n_components)]
    return b.astype(np.float32)


def resynthesise(model: MorphableModel, b_t: np.ndarray) -> np.ndarray:
    """Meshes from a parameter trajectory (eq. 3): ``(frames, n, 3)`` float32 mm."""
    b_t = np.asarray(b_t)
    if b_t.ndim != 2:
        raise ParameterError(f"b_t must be (frames, k), got {b_t.shape}")
    return model.reconstruct(b_t)


def resynthesis_report(model: MorphableModel, meshes: np.ndarray,
                       n_components: Iterable[int] | None = None) -> pd.DataFrame:
    """Storage saved and error made by parameterising a sequence.

    Parameters
    ----------
    model : MorphableModel
    meshes : (frames, n, 3) float array, mm, aligned
    n_components : iterable of int, optional
        Model sizes to try; default 1, 2, 4, ... up to all components.

    Returns
    -------
    DataFrame
        One row per size: ``n_components``, ``variance_kept`` (training
        share), ``mean_error_mm``, ``rms_error_mm``, ``max_error_mm``
        (per-vertex Euclidean distances), ``param_bytes`` (float32
        ``b(t)``), ``mesh_bytes`` (float32 meshes) and ``storage_ratio``
        (``mesh_bytes / param_bytes``; the shared model itself is not
        counted).
    """
    meshes, single = model._mesh_batch(meshes)
    if single:
        meshes = meshes[None]
    k_all = model.shape.n_components
    if n_components is None:
        sizes = sorted({min(2 ** i, k_all) for i in range(int(np.log2(k_all)) + 2)})
    else:
        sizes = sorted({int(k) for k in n_components})
        if sizes[0] < 1 or sizes[-1] > k_all:
            raise ParameterError(f"n_components must lie in 1..{k_all}, got {sizes}")
    b = model.project(meshes)
    flat = meshes.reshape(meshes.shape[0], -1).astype(np.float64)
    mesh_bytes = meshes.shape[0] * model.n_vertices * 3 * 4
    rows = []
    for k in sizes:
        recon = model.shape.reconstruct(b[:, :k])
        error = np.linalg.norm((recon - flat).reshape(-1, 3), axis=1)
        param_bytes = meshes.shape[0] * k * 4
        rows.append({"n_components": k, "variance_kept": float(model.shape.cumulative_variance[k - 1]),
                     "mean_error_mm": float(error.mean()),
                     "rms_error_mm": float(np.sqrt(np.mean(error ** 2))),
                     "max_error_mm": float(error.max()), "param_bytes": param_bytes,
                     "mesh_bytes": mesh_bytes, "storage_ratio": mesh_bytes / param_bytes})
    return pd.DataFrame(rows)
