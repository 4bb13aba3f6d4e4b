"""Per-frame feature sources for AU recognition: where a frame's features live.

A *feature source* names arrays in a store that hold one row per frame of a
sequence (the frame axis is the ``frame_index`` of the ``frames`` table):

======================  ==========================================  =========
source                  array (per sequence)                        row shape
======================  ==========================================  =========
``landmarks:<step>``    ``<derived array_path>/landmarks``          (47, 2) px
``model:<name>``        ``<derived model_<name>>/b_shape``          (k,)
                        (the shape parameters b_X)
``groundtruth-          ``<array_prefix>/groundtruth/landmarks_mm`` (47, 3) mm
landmarks``             (stored by ``ingest --with-groundtruth``)
``meshes:<method>``     ``<derived meshes_<method>>/vertices_mm``   (vertex, 3) mm
``textures``            ``<array_prefix>/texture``                  (v, u, 3) uint8
======================  ==========================================  =========

Any vector source may end in ``@neutral``: each row then becomes its
frame's *change from the sequence's first frame* (the corpus's sequences
start at a neutral face, so this is the expression without the identity).
3D point arrays (``(..., n, 3)``) are first aligned rigidly (Umeyama, no
scale) onto that first frame, which also removes head motion; 2D points
are centred on their centroid; model parameters are simply differenced.
Only the sequence's own (unlabelled) first frame is used, so a test
sequence needs nothing from training.

The first three are *vector* sources: each frame becomes one flattened
float32 row of ``features.npy``. Meshes and textures are too large to copy
(a full corpus of textures is ~180 GB), so they are *reference* sources:
``features.parquet`` lists ``array_path`` and ``frame_index`` per row and the
loader reads the frames from the store when asked.

Derived arrays are found through the ``derived`` table: the row of
``(sequence_id, step)`` whose ``status`` is ``done``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np
import pandas as pd

from ..errors import ParameterError, SchemaError
from ..names import DONE, meshes_step, model_step
from ..transforms.views import open_path

KINDS = ("landmarks", "model", "meshes", "textures", "groundtruth-landmarks")
VECTOR_KINDS = ("landmarks", "model", "groundtruth-landmarks")


@dataclass(frozen=True)
class FeatureSource:
    """A parsed ``--features`` value.

    Attributes
    ----------
    kind : str
        One of :data:`KINDS`.
    name : str
        The derived step (``landmarks``, ``meshes``), the model name
        (``model``), or empty.
    """

    kind: str
    name: str = ""
    relative: bool = False

    def __str__(self) -> str:
        text = f"{self.kind}:{self.name}" if self.name else self.kind
        return text + ("@neutral" if self.relative else "")

    @property
    def is_reference(self) -> bool:
        """True for sources stored as references (meshes, textures)."""
        return self.kind not in VECTOR_KINDS

    @property
    def step(self) -> str | None:
        """The ``derived`` step holding the arrays, None for raw arrays."""
        if self.kind == "model":
            return model_step(self.name)
        if self.kind == "meshes":
            return self.name if self.name.startswith(meshes_step("")) else meshes_step(self.name)
        if self.kind == "landmarks":
            return self.name
        return None


def parse_feature_source(text: "str | FeatureSource") -> FeatureSource:
    """``"landmarks:lk_tps"`` -> ``FeatureSource("landmarks", "lk_tps")``.

    Raises
    ------
    ParameterError
        An unknown kind, a missing step/model name, or a name given to a
        source that takes none.
    """
    if isinstance(text, FeatureSource):
        return text
    body, at, modifier = str(text).strip().partition("@")
    if at and modifier != "neutral":
        raise ParameterError(f"--features {text!r}: the only modifier is '@neutral'")
    kind, sep, name = body.partition(":")
    if kind not in KINDS:
        raise ParameterError(f"--features {text!r}: unknown source {kind!r}; use "
                             "landmarks:<step>, model:<name>, meshes:<step>, textures "
                             "or groundtruth-landmarks")
    needs_name = kind in ("landmarks", "model", "meshes")
    if needs_name and not name:
        raise ParameterError(f"--features {text!r}: {kind} needs a "
                             f"{'model name' if kind == 'model' else 'derived step'} "
                             f"after ':' (e.g. {kind}:{'default' if kind == 'model' else 'lk_tps'})")
    if not needs_name and sep:
        raise ParameterError(f"--features {text!r}: {kind} takes no ':<name>'")
    if at and kind not in VECTOR_KINDS:
        raise ParameterError(f"--features {text!r}: '@neutral' applies to landmarks, model "
                             "and groundtruth-landmarks sources")
    return FeatureSource(kind, name, relative=bool(at))


def _derived_paths(store, step: str, sequence_ids) -> dict[str, str]:
    derived = store.table("derived")
    done = derived[(derived["step"] == step) & (derived["status"] == DONE)
                   & derived["array_path"].notna()]
    paths = dict(zip(done["sequence_id"], done["array_path"]))
    missing = sorted(set(sequence_ids) - set(paths))
    if missing:
        raise ParameterError(
            f"features: {len(missing)} of {len(set(sequence_ids))} sequences have no done "
            f"'{step}' row in the derived table (e.g. {', '.join(missing[:3])}); run "
            "that step first or choose another --features source")
    return paths


def array_paths(store, source: FeatureSource, sequence_ids) -> dict[str, list[str]]:
    """Sequence id -> the zarr array paths whose rows are its frames' features.

    Parameters
    ----------
    store : d3dfacs.store.Store
    source : FeatureSource
    sequence_ids : iterable of str

    Returns
    -------
    dict of str -> list of str
        One path per sequence.
    """
    sequence_ids = sorted(set(sequence_ids))
    if source.step is not None:
        prefixes = _derived_paths(store, source.step, sequence_ids)
    else:
        sequences = store.table("sequences")
        prefixes = dict(zip(sequences["sequence_id"], sequences["array_prefix"]))
    names = {"landmarks": ["landmarks"], "model": ["b_shape"],
             "meshes": ["vertices_mm"], "textures": ["texture"],
             "groundtruth-landmarks": ["groundtruth/landmarks_mm"]}[source.kind]
    return {s: [f"{prefixes[s].rstrip('/')}/{n}" for n in names] for s in sequence_ids}


def _open(store, path: str, n_frames: int, sequence_id: str):
    array = open_path(store, path)
    if array.ndim < 1 or array.shape[0] != n_frames:
        raise SchemaError(f"{store.url}: array {path!r} (sequence {sequence_id}) has shape "
                          f"{array.shape}; expected {n_frames} rows, one per frame")
    return array


def _take(array, rows: np.ndarray) -> np.ndarray:
    # One contiguous read covering the wanted frames, then a numpy take: zarr
    # chunks are whole frames, so this reads each needed chunk once.
    lo, hi = int(rows.min()), int(rows.max()) + 1
    return np.asarray(array[lo:hi])[rows - lo]


def frame_counts(store) -> dict[str, int]:
    """Sequence id -> number of frames (the length of its frame axis)."""
    sequences = store.table("sequences")
    return dict(zip(sequences["sequence_id"], sequences["n_frames"].astype(int)))


def vector_width(store, source: FeatureSource, paths: dict[str, list[str]]) -> int:
    """Length of one flattened feature row (checked equal across sequences)."""
    widths = {}
    for sequence_id, sequence_paths in paths.items():
        width = 0
        for path in sequence_paths:
            shape = open_path(store, path).shape
            width += int(np.prod(shape[1:], dtype=np.int64))
        widths.setdefault(width, sequence_id)
    if len(widths) > 1:
        detail = ", ".join(f"{w} ({s})" for w, s in sorted(widths.items())[:4])
        raise SchemaError(f"features {source}: sequences have different feature widths: "
                          f"{detail}")
    return next(iter(widths)) if widths else 0


def iter_vector_blocks(store, source: FeatureSource, labels: pd.DataFrame,
                       paths: dict[str, list[str]] | None = None
                       ) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Feature rows of ``labels``, one sequence at a time.

    Parameters
    ----------
    store : Store
    source : FeatureSource
        A vector source.
    labels : DataFrame
        With ``sequence_id`` and ``frame_index``; its row order is the order
        of the output rows.
    paths : dict, optional
        ``array_paths(store, source, ...)`` for the sequences of ``labels``,
        if the caller already has them.

    Yields
    ------
    rows : (m,) int64 array
        Positions in ``labels``.
    block : (m, d) float32 array
        Their flattened features.
    """
    if source.is_reference:
        raise ParameterError(f"features {source}: a reference source has no vector rows")
    counts = frame_counts(store)
    if paths is None:
        paths = array_paths(store, source, labels["sequence_id"].unique())
    frame_indices = labels["frame_index"].to_numpy()
    for sequence_id, rows in labels.groupby("sequence_id", sort=True).indices.items():
        rows = rows.astype(np.int64, copy=False)
        frame_index = frame_indices[rows].astype(np.int64)
        parts = []
        for path in paths[sequence_id]:
            array = _open(store, path, counts[sequence_id], sequence_id)
            block = _take(array, frame_index)
            if source.relative:
                block = relative_to_first(block, np.asarray(array[0:1])[0])
            parts.append(block.reshape(len(rows), -1).astype(np.float32))
        yield rows, np.concatenate(parts, axis=1)


def relative_to_first(rows: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Change of each row from a sequence's first frame (the ``@neutral`` rule).

    Parameters
    ----------
    rows : (m, ...) array
        Frames' features: ``(m, n, 3)`` points (mm), ``(m, n, 2)`` points
        (px) or ``(m, k)`` parameters.
    first : (...) array
        The first frame's features.

    Returns
    -------
    (m, ...) float64
        3D points: rigidly aligned onto ``first`` (rotation + translation),
        minus ``first``. 2D points: centred, minus centred ``first``.
        Others: ``rows - first``.
    """
    rows = np.asarray(rows, dtype=np.float64)
    first = np.asarray(first, dtype=np.float64)
    if rows.ndim == 3 and rows.shape[-1] == 3:
        from ..geometry.procrustes import align_batch
        R, t, _ = align_batch(rows, first)
        aligned = np.einsum("fij,fnj->fni", R, rows) + t[:, None, :]
        return aligned - first[None]
    if rows.ndim == 3 and rows.shape[-1] == 2:
        return (rows - rows.mean(axis=1, keepdims=True)) - (first - first.mean(axis=0))[None]
    return rows - first[None]


def reference_table(store, source: FeatureSource, labels: pd.DataFrame) -> pd.DataFrame:
    """``features.parquet`` for a reference source: ``array_path``, ``frame_index``.

    Rows are aligned with ``labels``; array shapes are checked against each
    sequence's frame count.
    """
    counts = frame_counts(store)
    paths = array_paths(store, source, labels["sequence_id"].unique())
    for sequence_id, sequence_paths in paths.items():
        _open(store, sequence_paths[0], counts[sequence_id], sequence_id)
    return pd.DataFrame({
        "array_path": labels["sequence_id"].map(lambda s: paths[s][0]).astype(str).to_numpy(),
        "frame_index": labels["frame_index"].to_numpy().astype(np.int32)})


def read_references(store, references: pd.DataFrame) -> np.ndarray:
    """Read the frames a ``features.parquet`` lists.

    Parameters
    ----------
    store : Store
    references : DataFrame
        ``array_path``, ``frame_index`` (any subset of rows, any order).

    Returns
    -------
    (n, ...) array
        Frame ``i`` is ``store.open_array(array_path[i])[frame_index[i]]``,
        in the arrays' own dtype (uint8 textures, float32 meshes).
    """
    if len(references) == 0:
        return np.zeros((0,), dtype=np.float32)
    out = None
    frame_indices = references["frame_index"].to_numpy()
    for path, index in references.groupby("array_path", sort=True).indices.items():
        array = open_path(store, path)
        block = _take(array, frame_indices[index].astype(np.int64))
        if out is None:
            out = np.empty((len(references),) + block.shape[1:], dtype=block.dtype)
        elif block.shape[1:] != out.shape[1:]:
            raise SchemaError(f"features: {path!r} frames are {block.shape[1:]}, other "
                              f"sequences' {out.shape[1:]}; stack them per sequence instead")
        out[index] = block
    return out
