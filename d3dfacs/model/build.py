"""Building a morphable model by streaming PCA (the paper's Step 6), with the
provenance record (a fingerprint of parameters, training rows and data)."""
from __future__ import annotations

import hashlib
import json
import logging
from typing import Any, Mapping

import numpy as np
import pandas as pd

from .. import __version__
from ..errors import ParameterError
from ..geometry.pca import PCAResult, streaming_pca
from ..runtime.progress import bar_callback, progress_bar
from .linear import LinearModel
from .morphable import MorphableModel, trained_on_frame

__all__ = ["build_model", "jsonable"]

log = logging.getLogger(__name__)


def jsonable(value: Any) -> Any:
    """``value`` as JSON-able data (mappings, lists, arrays, numpy scalars;
    anything else as its ``str``), for provenance written into attributes."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def _fingerprint(params: Mapping, trained_on: pd.DataFrame, *results: PCAResult) -> str:
    digest = hashlib.sha256()
    digest.update(json.dumps(jsonable(params), sort_keys=True).encode())
    digest.update(pd.util.hash_pandas_object(trained_on, index=False).to_numpy().tobytes())
    # The means and total variances are deterministic functions of every
    # training sample, so they stand in for hashing the data itself.
    for result in results:
        digest.update(np.ascontiguousarray(result.mean).tobytes())
        digest.update(np.float64(result.total_variance).tobytes())
    return digest.hexdigest()


def _pca(label: str, blocks, n_components, common: Mapping, progress: bool) -> PCAResult:
    """:func:`streaming_pca` with a progress bar over its block reads, logged."""
    with progress_bar(label, unit="block", enabled=progress) as bar:
        result = streaming_pca(blocks, n_components=n_components, on_block=bar_callback(bar),
                               **common)
    log.info("%s (%s): %d samples x %d values, %d component(s) kept of %.1f%% variance",
             label, result.method, result.n_samples, result.mean.shape[0], result.n_components,
             100 * float(result.explained_variance_ratio.sum()))
    return result


def build_model(shape_blocks, texture_blocks, faces: np.ndarray, uv_grid: np.ndarray,
                trained_on=None, *, n_components: int | None = None,
                n_texture_components: int | None = None,
                variance_kept: float | None = 0.98, name: str = "model",
                method: str = "auto", block_size: int = 256, seed: int = 0,
                max_components: int = 256, texture_shape: tuple | None = None,
                provenance: Mapping | None = None, progress: bool = False) -> MorphableModel:
    """Build a morphable model by streaming PCA (the paper's Step 6).

    Parameters
    ----------
    shape_blocks : callable or (frames, n, 3) array-like
        Aligned meshes in mm: a numpy/Zarr array read ``block_size`` frames
        at a time, or a callable returning a fresh iterator of
        ``(b, n, 3)`` (or ``(b, 3n)``) blocks at each call.
    texture_blocks : callable, array-like or None
        Texture samples, blocked the same way; None for a shape-only model.
    faces : (f, 3) int array
    uv_grid : (n, 2) float array
    trained_on : DataFrame or iterable of (sequence_id, frame), optional
        One row per training frame, in block order.
    n_components, n_texture_components : int, optional
        Components to keep; otherwise chosen by ``variance_kept``.
    variance_kept : float, optional
        Share of variance to keep when the count is not given.
    name : str
    method, block_size, seed, max_components
        Passed to :func:`d3dfacs.geometry.pca.streaming_pca`.
    texture_shape : tuple, optional
        Shape of one texture sample (default ``(n, 3)``).
    provenance : mapping, optional
        Extra provenance (for example the input store's fingerprint).
    progress : bool
        A bar per PCA (shape, texture) counting the blocks read over every
        pass (:func:`d3dfacs.runtime.progress.progress_bar`).

    Returns
    -------
    MorphableModel
    """
    uv_grid = np.asarray(uv_grid, dtype=np.float64)
    trained = trained_on_frame(trained_on)
    common = dict(method=method, block_size=block_size, seed=seed,
                  max_components=max_components, variance_kept=variance_kept)
    shape_pca = _pca(f"build_model {name}: shape PCA", shape_blocks, n_components, common,
                     progress)
    if shape_pca.mean.shape[0] != 3 * uv_grid.shape[0]:
        raise ParameterError(f"shape blocks have {shape_pca.mean.shape[0]} values per frame "
                             f"but uv_grid has {uv_grid.shape[0]} vertices")
    if len(trained) and len(trained) != shape_pca.n_samples:
        raise ParameterError(f"trained_on has {len(trained)} rows but the shape blocks hold "
                             f"{shape_pca.n_samples} frames")
    texture = None
    texture_pca = None
    if texture_blocks is not None:
        texture_pca = _pca(f"build_model {name}: texture PCA", texture_blocks,
                           n_texture_components, common, progress)
        if texture_pca.n_samples != shape_pca.n_samples:
            raise ParameterError(f"{texture_pca.n_samples} texture samples but "
                                 f"{shape_pca.n_samples} meshes")
        texture = LinearModel.from_pca(texture_pca)
    params = dict(common, n_components=n_components,
                  n_texture_components=n_texture_components,
                  pca_method=shape_pca.method, n_samples=shape_pca.n_samples)
    record = {"fingerprint": _fingerprint(params, trained, shape_pca,
                                            *([texture_pca] if texture_pca else [])), "params": params,
              "code_version": __version__}
    record.update(jsonable(dict(provenance or {})))
    return MorphableModel(name=name, shape=LinearModel.from_pca(shape_pca), texture=texture,
                          faces=faces, uv_grid=uv_grid, trained_on=trained,
                          provenance=jsonable(record), texture_shape=texture_shape)
