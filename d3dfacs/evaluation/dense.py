"""Dense correspondence error: what the paper could not measure.

Every raw vertex of the synthetic corpus carries its ground-truth canonical
face-surface point (``groundtruth/canonical_mm``). Rasterising those points
in UV space, like the 3D image of Step 1, gives a frame's **canonical
image**: for each UV pixel, the point of the face it truly shows.

A registration warp ``w_t`` (``(rows, cols, 2)`` over the neutral frame's
pixels, positions in frame t) claims that neutral pixel ``p`` and frame-t
position ``w_t(p)`` show the same skin point. The dense error at ``p`` is::

    e_t(p) = || C_t(w_t(p)) - C_n(p) ||   (mm, on the canonical face)

with ``C_n`` the neutral frame's canonical image and ``C_t(w_t(p))`` frame
t's canonical image sampled bilinearly. It is measured where the neutral
frame covers ``p`` and all four bilinear neighbours of ``w_t(p)`` are
covered in frame t; elsewhere it is undefined (NaN). A perfect registration
scores 0 everywhere, whatever the expression.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Mapping

import numpy as np
import pandas as pd

from ..store.schema import peak_position
from ..errors import ParameterError
from ..geometry.image3d import mesh_to_image3d
from ..registration.warp import check_warp, identity_warp, resample_masked
from ..transforms.views import open_output
from .sources import frame_canonical_mesh, frame_numbers
from .tracking import IDENTITY, SIMILARITY_ORACLE, fit_similarity

#: Errors above this (mm) count as a gross failure in the headline table.
THRESHOLD_MM = 1.0

#: Bilinear weight of covered neighbours a sample needs (1 = all four).
FULL_WEIGHT = 0.999

DENSE_FRAME_COLUMNS = ["sequence_id", "method", "frame", "frame_index", "is_neutral",
                       "is_peak", "n_pixels", "coverage", "mean_mm", "median_mm", "p95_mm",
                       "max_mm", "share_over_1mm", "folds"]


def canonical_image(canonical_mm: np.ndarray, uvs: np.ndarray, faces_v: np.ndarray,
                    faces_vt: np.ndarray, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A frame's canonical image: the true face point shown at every UV pixel.

    Parameters
    ----------
    canonical_mm : (n, 3) float array
        Canonical point of each vertex, mm.
    uvs : (m, 2) float array
        OBJ texture coordinates.
    faces_v, faces_vt : (f, 3) int arrays
    shape : (rows, cols)

    Returns
    -------
    xyz_mm : (rows, cols, 3) float32
        0 where not covered.
    mask : (rows, cols) bool
    """
    image = mesh_to_image3d(canonical_mm, uvs, faces_v, faces_vt, shape)
    return image.xyz_mm.astype(np.float32, copy=False), image.mask


def sample_canonical(frame_mm: np.ndarray, frame_mask: np.ndarray,
                     warp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frame t's canonical image sampled bilinearly at the warp's positions.

    Parameters
    ----------
    frame_mm : (rows_t, cols_t, 3) float array
        Frame t's canonical image, mm.
    frame_mask : (rows_t, cols_t) bool
    warp : (rows, cols, 2) float array
        ``(x, y)`` px positions in frame t.

    Returns
    -------
    sampled_mm : (rows, cols, 3) float32
        Bilinear average of the covered neighbours, renormalised.
    full : (rows, cols) bool
        Where all four bilinear neighbours are covered.

    Notes
    -----
    Sampling uses ``cv2.remap`` (through
    :func:`d3dfacs.registration.warp.resample`) in float32. With the OpenCV
    5.1 used here it agrees with scipy's exact bilinear ``map_coordinates``
    to float32 rounding (measured < 1e-4 mm, ``benchmarks/bench_evaluation.py``);
    OpenCV versions that round float map positions to 1/32 px would add at
    most 1/64 px times the canonical gradient (~0.005 mm at 1024x1280).
    Integer positions (the identity) are exact.
    """
    warp = check_warp(warp)
    if np.shape(frame_mm)[:2] != np.shape(frame_mask) or np.shape(frame_mm)[2:] != (3,):
        raise ParameterError(f"frame canonical image {np.shape(frame_mm)} and mask "
                             f"{np.shape(frame_mask)} do not match")
    sampled, full = resample_masked(np.asarray(frame_mm, np.float32), frame_mask, warp,
                                    min_weight=FULL_WEIGHT)
    sampled[~full] = np.nan
    return sampled, full


def dense_error_map(reference_mm: np.ndarray, reference_mask: np.ndarray,
                    frame_mm: np.ndarray, frame_mask: np.ndarray,
                    warp: np.ndarray) -> np.ndarray:
    """Per-pixel dense correspondence error of one registered frame.

    Parameters
    ----------
    reference_mm : (rows, cols, 3) float array
        The neutral frame's canonical image, mm.
    reference_mask : (rows, cols) bool
        Where the neutral frame covers the UV map.
    frame_mm : (rows_t, cols_t, 3) float array
        Frame t's canonical image, mm.
    frame_mask : (rows_t, cols_t) bool
    warp : (rows, cols, 2) float array
        Over the neutral pixels, ``(x, y)`` px positions in frame t.

    Returns
    -------
    (rows, cols) float32, mm
        NaN where the error is undefined (see the module docstring). The
        sampling precision is that of :func:`sample_canonical`.
    """
    warp = check_warp(warp)
    reference_mask = np.asarray(reference_mask, bool)
    if reference_mask.shape != warp.shape[:2] or np.shape(reference_mm) != warp.shape[:2] + (3,):
        raise ParameterError(f"dense_error_map: reference {np.shape(reference_mm)} / mask "
                             f"{reference_mask.shape} do not match the warp {warp.shape}")
    sampled, full = sample_canonical(frame_mm, frame_mask, warp)
    squared = np.zeros(warp.shape[:2], np.float32)
    for k in range(3):
        squared += (sampled[..., k] - reference_mm[..., k]) ** 2
    return np.where(reference_mask & full, np.sqrt(squared), np.nan).astype(np.float32)


def error_stats(error_mm: np.ndarray, threshold_mm: float = THRESHOLD_MM) -> dict:
    """Summary of the defined values of an error map.

    Returns
    -------
    dict
        ``n_pixels, mean_mm, median_mm, p95_mm, max_mm, share_over_1mm``
        (NaN statistics when nothing is defined).
    """
    values = np.asarray(error_mm, np.float64)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return {"n_pixels": 0, "mean_mm": np.nan, "median_mm": np.nan, "p95_mm": np.nan,
                "max_mm": np.nan, "share_over_1mm": np.nan}
    return {"n_pixels": int(values.size), "mean_mm": float(values.mean()),
            "median_mm": float(np.median(values)), "p95_mm": float(np.percentile(values, 95)),
            "max_mm": float(values.max()),
            "share_over_1mm": float(np.mean(values > threshold_mm))}


@dataclass
class ErrorHistogram:
    """Pooled error distribution over many frames, in bounded memory.

    Errors fall in bins of ``bin_mm`` from 0 to ``range_mm`` plus one
    overflow bin; the mean, maximum and share above the threshold are exact;
    a percentile is interpolated inside the bin holding the empirical
    (inverted-CDF) percentile, so it is within ``bin_mm`` of it (beyond
    ``range_mm`` it reports ``max_mm``).
    """

    bin_mm: float = 0.005
    range_mm: float = 400.0
    counts: np.ndarray = field(default=None)
    n: int = 0
    total_mm: float = 0.0
    max_mm: float = 0.0
    over_threshold: int = 0
    threshold_mm: float = THRESHOLD_MM

    def __post_init__(self):
        if self.counts is None:
            self.counts = np.zeros(int(round(self.range_mm / self.bin_mm)) + 1, np.int64)

    def add(self, error_mm: np.ndarray) -> "ErrorHistogram":
        """Add the defined values of an error map; returns ``self``."""
        values = np.asarray(error_mm, np.float64)
        values = values[np.isfinite(values)]
        if values.size:
            # The last bin taken as a float, then cast: casting a huge error first is undefined.
            bins = np.minimum(values / self.bin_mm, len(self.counts) - 1).astype(np.int64)
            self.counts += np.bincount(bins, minlength=len(self.counts))
            self.n += int(values.size)
            self.total_mm += float(values.sum())
            self.max_mm = max(self.max_mm, float(values.max()))
            self.over_threshold += int(np.count_nonzero(values > self.threshold_mm))
        return self

    def percentile(self, q: float) -> float:
        if self.n == 0:
            return float("nan")
        target = q / 100.0 * self.n
        cumulative = np.cumsum(self.counts)
        k = int(np.searchsorted(cumulative, target, side="left"))
        if k >= len(self.counts) - 1:
            return self.max_mm
        before = cumulative[k - 1] if k else 0
        inside = (target - before) / max(self.counts[k], 1)
        return float(min((k + inside) * self.bin_mm, self.max_mm))

    def summary(self) -> dict:
        """``n_pixels, mean_mm, median_mm, p95_mm, max_mm, share_over_1mm``."""
        if self.n == 0:
            return error_stats(np.empty(0))
        return {"n_pixels": self.n, "mean_mm": self.total_mm / self.n,
                "median_mm": self.percentile(50), "p95_mm": self.percentile(95),
                "max_mm": self.max_mm, "share_over_1mm": self.over_threshold / self.n}


@dataclass
class ReferenceWarps:
    """The warps of a reference row, made on demand (never stored).

    ``transforms`` is None for no registration (the identity warp), else one
    (2, 3) similarity per frame taking neutral-frame px to frame px; indexing
    gives frame ``i``'s ``(rows, cols, 2)`` warp. Similarity warps never fold.
    """

    neutral: int
    shape: tuple
    n_frames: int
    transforms: list | None = None

    def __getitem__(self, index: int) -> np.ndarray:
        grid = identity_warp(self.shape)
        if self.transforms is None:
            return grid
        a = self.transforms[int(index)]
        return (grid @ a[:, :2].T.astype(np.float32) + a[:, 2].astype(np.float32)).astype(np.float32)

    @property
    def folds(self) -> np.ndarray:
        return np.zeros(self.n_frames, np.int64)


def reference_warps(store, sequence: Mapping, neutral: int) -> dict[str, ReferenceWarps]:
    """The two reference rows' warps of one sequence: no registration, and the
    similarity oracle (fitted to the ground-truth landmarks, neutral -> frame)."""
    raw = sequence["array_prefix"]
    truth = np.asarray(store.open_array(f"{raw}/groundtruth/landmarks_px")[...], np.float64)
    shape = tuple(store.open_array(f"{raw}/texture").shape[1:3])
    fits = [fit_similarity(truth[neutral], t) for t in truth]
    return {IDENTITY: ReferenceWarps(neutral, shape, len(truth)),
            SIMILARITY_ORACLE: ReferenceWarps(neutral, shape, len(truth), fits)}


@dataclass
class SequenceDense:
    """Dense errors of one sequence under several methods.

    Attributes
    ----------
    per_frame : DataFrame
        :data:`DENSE_FRAME_COLUMNS`.
    pooled : dict method -> ErrorHistogram
        Over every frame but the method's neutral frame.
    maps : dict (method, frame_index) -> (rows, cols) float32 error map, mm
        For the frames asked for with ``keep_frames``.
    reference : dict frame_index -> (canonical image, mask)
        The neutral canonical images used.
    """

    per_frame: pd.DataFrame
    pooled: dict
    maps: dict
    reference: dict


def sequence_dense_errors(store, sequence: Mapping, prefixes: Mapping[str, str], *,
                          keep_frames: Iterable[int] = (), frame_step: int = 1) -> SequenceDense:
    """Dense correspondence error of each method on one sequence, frame by frame.

    Parameters
    ----------
    store : d3dfacs.store.Store
    sequence : mapping
        A ``sequences`` row, ingested with ground truth.
    prefixes : mapping method -> array_path or ReferenceWarps
        The methods' Step-2 outputs for this sequence (``warp``,
        ``neutral_index``, ``folds``), or a reference row's warps
        (:func:`reference_warps`).
    keep_frames : iterable of int
        Frame positions whose error maps to return (for figures).
    frame_step : int
        Evaluate every ``frame_step``-th frame (plus the neutral and kept ones).

    Returns
    -------
    SequenceDense

    Notes
    -----
    Each frame's canonical image is made once and shared by the methods;
    memory holds one frame per method plus the neutral canonical images.
    """
    if frame_step < 1:
        raise ParameterError(f"frame_step must be >= 1, got {frame_step}")
    raw = store.zarr_root[sequence["array_prefix"]]
    frames = frame_numbers(store, sequence)
    rows, cols = raw["texture"].shape[1:3]
    peak = peak_position(sequence, frames)
    keep = {int(k) for k in keep_frames}
    stored = {m: p for m, p in prefixes.items() if not isinstance(p, ReferenceWarps)}
    made = {m: p for m, p in prefixes.items() if isinstance(p, ReferenceWarps)}
    warps = {m: open_output(store, p, "warp") for m, p in stored.items()} | made
    neutral = ({m: int(store.open_array(f"{p}/neutral_index")[0]) for m, p in stored.items()}
               | {m: p.neutral for m, p in made.items()})
    folds = ({m: np.asarray(store.open_array(f"{p}/folds")[...]) for m, p in stored.items()}
             | {m: p.folds for m, p in made.items()})
    canonical = {}

    def canonical_at(index: int):
        if index not in canonical:
            image = canonical_image(*frame_canonical_mesh(raw, index), (rows, cols))
            if index not in neutral.values():
                return image
            canonical[index] = image
        return canonical[index]

    chosen = sorted(set(range(0, len(frames), frame_step)) | set(neutral.values()) | keep)
    records, maps = [], {}
    pooled = {m: ErrorHistogram() for m in prefixes}
    for index in chosen:
        frame_mm, frame_mask = canonical_at(index)
        for method in prefixes:
            reference_mm, reference_mask = canonical_at(neutral[method])
            error = dense_error_map(reference_mm, reference_mask, frame_mm, frame_mask,
                                    warps[method][index])
            stats = error_stats(error)
            stats["coverage"] = stats["n_pixels"] / max(int(reference_mask.sum()), 1)
            records.append({"sequence_id": sequence["sequence_id"], "method": method,
                            "frame": int(frames[index]), "frame_index": index,
                            "is_neutral": index == neutral[method], "is_peak": index == peak,
                            "folds": int(folds[method][index]), **stats})
            if index != neutral[method]:
                pooled[method].add(error)
            if index in keep:
                maps[(method, index)] = error
    per_frame = pd.DataFrame(records, columns=DENSE_FRAME_COLUMNS)
    return SequenceDense(per_frame, pooled, maps, dict(canonical))


def pooled_table(pooled: Mapping[tuple[str, str], ErrorHistogram],
                 per_frame: pd.DataFrame) -> pd.DataFrame:
    """Per (sequence, method) pooled dense error and folds.

    Parameters
    ----------
    pooled : mapping (sequence_id, method) -> ErrorHistogram
    per_frame : DataFrame
        :data:`DENSE_FRAME_COLUMNS` rows (for folds and frame counts).

    Returns
    -------
    DataFrame
        ``sequence_id, method, n_frames, n_pixels, mean_mm, median_mm, p95_mm,
        max_mm, share_over_1mm, folds_total, folds_per_frame``.
    """
    rows = []
    for (sid, method), hist in sorted(pooled.items()):
        frames = per_frame[(per_frame["sequence_id"] == sid) & (per_frame["method"] == method)
                           & ~per_frame["is_neutral"]]
        rows.append({"sequence_id": sid, "method": method, "n_frames": int(len(frames)),
                     **hist.summary(), "folds_total": int(frames["folds"].sum()),
                     "folds_per_frame": float(frames["folds"].mean()) if len(frames) else np.nan})
    return pd.DataFrame(rows, columns=["sequence_id", "method", "n_frames", "n_pixels",
                                       "mean_mm", "median_mm", "p95_mm", "max_mm",
                                       "share_over_1mm", "folds_total", "folds_per_frame"])


def merge_histograms(histograms: Iterable[ErrorHistogram]) -> ErrorHistogram:
    """One histogram pooling several (same bins)."""
    histograms = list(histograms)
    out = ErrorHistogram()
    for h in histograms:
        if len(h.counts) != len(out.counts) or h.bin_mm != out.bin_mm:
            raise ParameterError("merge_histograms: histograms with different bins")
        out.counts += h.counts
        out.n += h.n
        out.total_mm += h.total_mm
        out.max_mm = max(out.max_mm, h.max_mm)
        out.over_threshold += h.over_threshold
    return out
