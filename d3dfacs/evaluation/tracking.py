"""Landmark tracking error: the paper's Table 2 and Figure 3.

The paper's protocol (Section 5): 47 landmarks, an AAM per sequence trained
on 3 annotated frames, points initialised on frame 1 for both the AAM and
LK; the error of a frame is the mean Euclidean distance between tracked and
ground-truth points, in pixels of the 1024x1280 UV map, and Table 2 gives
its mean over a sequence's frames. Here the ground truth is exact (the
synthetic corpus' landmarks), and errors measured on a smaller UV map are
scaled by ``1024 / rows`` so they compare with the paper's numbers.
"""
from __future__ import annotations

from importlib import resources
from typing import Mapping

import numpy as np
import pandas as pd

from ..store.schema import peak_position
from ..errors import FacsParseError, ParameterError, SchemaError
from ..facs import as_combo
from ..geometry.pca import dense_pca
from ..geometry.procrustes import align_rigid
from ..names import PAPER_METHODS, STEP2_METHODS
from .sources import PAPER_ROWS, frame_numbers

TRACKING_COLUMNS = ["sequence_id", "subject", "folder", "method", "frame", "frame_index",
                    "is_neutral", "is_peak", "is_annotated", "error_px", "error_px_1024"]

#: Reference rows of every landmark and dense table: what no registration
#: scores, and what the best similarity transform fitted to the *ground-truth*
#: landmarks scores (an oracle no method can use: it needs the truth).
IDENTITY = "identity"
SIMILARITY_ORACLE = "similarity_oracle"
REFERENCES: tuple[str, ...] = (IDENTITY, SIMILARITY_ORACLE)
REFERENCE_LABELS: dict[str, str] = {IDENTITY: "no registration (reference)",
                                    SIMILARITY_ORACLE: "similarity oracle (reference, uses GT)"}


def fit_similarity(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Least-squares 2D similarity taking ``source`` to ``target`` (Umeyama 1991),
    as a matrix: :func:`d3dfacs.geometry.procrustes.align_rigid` with scale.

    Parameters
    ----------
    source, target : (n, 2) float arrays, px

    Returns
    -------
    (2, 3) float64 ``[s R | t]`` with ``target ~ source @ (s R).T + t``.
    """
    R, t, s = align_rigid(source, target, scaling=True)
    return np.hstack([s * R, t[:, None]])


def apply_similarity(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """``points @ A.T + t`` for a (2, 3) transform."""
    return np.asarray(points, np.float64) @ transform[:, :2].T + transform[:, 2]


def reference_landmarks(truth_px: np.ndarray, neutral: int) -> dict[str, np.ndarray]:
    """Landmarks the two reference rows imply, ``(frames, landmarks, 2)`` px.

    ``identity``: every frame's landmarks stay where the neutral frame's
    true landmarks are. ``similarity_oracle``: the neutral's true landmarks
    moved by the similarity best fitted to that frame's true landmarks.
    """
    truth_px = np.asarray(truth_px, np.float64)
    base = truth_px[neutral]
    oracle = np.stack([apply_similarity(fit_similarity(base, t), base) for t in truth_px])
    return {IDENTITY: np.broadcast_to(base, truth_px.shape).copy(), SIMILARITY_ORACLE: oracle}


def annotated_positions(store, sequence: Mapping, frames: np.ndarray) -> np.ndarray:
    """0-based positions of the sequence's annotated frames (maybe none)."""
    try:
        numbers = store.open_array(f"{sequence['array_prefix']}/annotations/frames")[...]
    except Exception:  # no annotations ingested: nothing to exclude
        return np.zeros(0, np.int64)
    position = {int(f): i for i, f in enumerate(frames)}
    return np.array(sorted(position[int(f)] for f in numbers if int(f) in position), np.int64)


def landmark_errors_px(tracked_px: np.ndarray, truth_px: np.ndarray) -> np.ndarray:
    """Mean Euclidean landmark error of each frame.

    Parameters
    ----------
    tracked_px, truth_px : (frames, landmarks, 2) float arrays, px

    Returns
    -------
    (frames,) float64, px
        NaN for a frame with any non-finite tracked point.
    """
    tracked_px = np.asarray(tracked_px, np.float64)
    truth_px = np.asarray(truth_px, np.float64)
    if tracked_px.shape != truth_px.shape or tracked_px.ndim != 3 or tracked_px.shape[2] != 2:
        raise ParameterError(f"tracked {tracked_px.shape} and truth {truth_px.shape} must both "
                             "be (frames, landmarks, 2)")
    return np.linalg.norm(tracked_px - truth_px, axis=-1).mean(axis=1)


def paper_scale(rows: int) -> float:
    """Factor taking px of a UV map with ``rows`` rows to px at 1024x1280."""
    if int(rows) < 1:
        raise ParameterError(f"rows must be positive, got {rows}")
    return PAPER_ROWS / float(rows)


def tracking_errors(store, sequences: pd.DataFrame,
                    outputs: Mapping[str, Mapping[str, str]], *,
                    references: bool = True) -> pd.DataFrame:
    """Per-frame landmark error of every method on every sequence.

    Parameters
    ----------
    store : d3dfacs.store.Store
    sequences : DataFrame
        ``sequences`` rows (with ground truth).
    outputs : mapping method -> {sequence_id: array_path}
        Step-2 outputs (``landmarks``, ``neutral_index``).

    Returns
    -------
    DataFrame
        :data:`TRACKING_COLUMNS`; ``error_px`` at the store's resolution,
        ``error_px_1024`` scaled to 1024 rows; ``is_annotated`` marks the
        frames whose landmarks were annotated (the AAM's training frames).
        With ``references`` the two reference rows (:data:`REFERENCES`) are
        added for every sequence, at the neutral frame the methods used.
    """
    parts = []
    for sequence in sequences.to_dict("records"):
        sid = sequence["sequence_id"]
        raw = sequence["array_prefix"]
        truth = store.open_array(f"{raw}/groundtruth/landmarks_px")[...]
        rows = store.open_array(f"{raw}/texture").shape[1]
        frames = frame_numbers(store, sequence)
        peak = peak_position(sequence, frames)
        index = np.arange(len(frames))
        annotated = np.isin(index, annotated_positions(store, sequence, frames))
        tracks, neutrals = {}, {}
        for method, prefixes in outputs.items():
            if sid not in prefixes:
                continue
            tracked = store.open_array(f"{prefixes[sid]}/landmarks")[...]
            if not np.isfinite(tracked).any():
                continue  # a method that tracks no landmarks (none annotated)
            tracks[method] = tracked
            neutrals[method] = int(store.open_array(f"{prefixes[sid]}/neutral_index")[0])
        if references and tracks:
            neutral = next(iter(neutrals.values()))
            for name, points in reference_landmarks(truth, neutral).items():
                tracks[name], neutrals[name] = points, neutral
        for method, tracked in tracks.items():
            error = landmark_errors_px(tracked, truth)
            parts.append(pd.DataFrame({
                "sequence_id": sid, "subject": sequence["subject"], "folder": sequence["folder"],
                "method": method, "frame": frames, "frame_index": index,
                "is_neutral": index == neutrals[method], "is_peak": index == peak,
                "is_annotated": annotated,
                "error_px": error, "error_px_1024": error * paper_scale(rows)}))
    if not parts:
        return pd.DataFrame({c: pd.Series(dtype=t) for c, t in zip(
            TRACKING_COLUMNS, ["str", "str", "str", "str", "int64", "int64", "bool", "bool",
                               "bool", "float64", "float64"])})
    return pd.concat(parts, ignore_index=True)[TRACKING_COLUMNS]


def sequence_means(per_frame: pd.DataFrame) -> pd.DataFrame:
    """Table-2 style means: one row per (sequence, method).

    The means are over the frames that were **not annotated**: at the
    annotated frames the AAM's landmarks are the annotations themselves
    (its training data), so including them flatters it. Those frames are
    reported separately (``annotated_error_px_1024``).

    Returns
    -------
    DataFrame
        ``sequence_id, subject, folder, method, n_frames`` (non-annotated
        frames), ``mean_error_px, mean_error_px_1024, last_error_px_1024,
        max_error_px_1024, n_annotated, annotated_error_px_1024``.
    """
    keys = ["sequence_id", "subject", "folder", "method"]
    if "is_annotated" not in per_frame:
        per_frame = per_frame.assign(is_annotated=False)
    ordered = per_frame.sort_values("frame_index")
    free = ordered[~ordered["is_annotated"].astype(bool)]
    out = free.groupby(keys, sort=True).agg(
        n_frames=("error_px", "size"), mean_error_px=("error_px", "mean"),
        mean_error_px_1024=("error_px_1024", "mean"),
        last_error_px_1024=("error_px_1024", "last"),
        max_error_px_1024=("error_px_1024", "max"))
    marked = ordered[ordered["is_annotated"].astype(bool)].groupby(keys, sort=True).agg(
        n_annotated=("error_px", "size"), annotated_error_px_1024=("error_px_1024", "mean"))
    out = out.join(marked, how="outer")
    out["n_frames"] = out["n_frames"].fillna(0).astype(int)
    out["n_annotated"] = out["n_annotated"].fillna(0).astype(int)
    return out.reset_index()


def paper_table2() -> pd.DataFrame:
    """The paper's Table 2 (``catalog/table2_tracking_error.csv``).

    Returns
    -------
    DataFrame
        ``sequence`` (AU folder as printed), ``aam_tps_px``, ``lk_px``.
    """
    with resources.files("d3dfacs.catalog").joinpath("table2_tracking_error.csv").open() as f:
        table = pd.read_csv(f, dtype={"sequence": str})
    expected = ["sequence", "aam_tps_px", "lk_px"]
    if list(table.columns) != expected:
        raise SchemaError(f"catalog/table2_tracking_error.csv: columns {list(table.columns)}, "
                          f"expected {expected}")
    return table


def code_set(text: str) -> frozenset[int] | None:
    """The AU numbers of a folder or combo string; None when it does not parse."""
    try:
        return frozenset(as_combo(text).numbers)
    except FacsParseError:
        return None


#: Table 2's columns of ours: the paper's two methods first (its column order),
#: then the other Step-2 methods, then the two reference rows.
TABLE2_METHODS: tuple[str, ...] = (
    PAPER_METHODS + tuple(m for m in STEP2_METHODS if m not in PAPER_METHODS) + REFERENCES)


def table2(means: pd.DataFrame, reference: pd.DataFrame | None = None) -> pd.DataFrame:
    """Our Table 2 beside the paper's, for the combos the store holds.

    A store sequence matches a Table-2 row when its folder has the same set
    of AU numbers (folder order does not matter). Several subjects may hold
    the same combo: each is a row.

    Parameters
    ----------
    means : DataFrame
        :func:`sequence_means` output.
    reference : DataFrame, optional
        :func:`paper_table2` (the default).

    Returns
    -------
    DataFrame
        ``combo, sequence_id, aam_tps_px_1024, lk_px_1024, lk_tps_px_1024,
        aam_flow_px_1024, aam_dense_px_1024`` (ours, NaN where a method did not run), the
        reference rows ``identity_px_1024, similarity_oracle_px_1024``,
        ``paper_aam_tps_px, paper_lk_px``, and the LK/AAM-TPS error ratio,
        ours and the paper's. Means exclude the annotated frames.
    """
    reference = paper_table2() if reference is None else reference
    wide = means.pivot_table(index=["sequence_id", "folder"], columns="method",
                             values="mean_error_px_1024").reset_index()
    rows = []
    for ref in reference.itertuples():
        codes = code_set(ref.sequence)
        for row in wide.itertuples():
            if code_set(row.folder) != codes:
                continue
            ours = {m: float(getattr(row, m)) if hasattr(row, m) else np.nan
                    for m in TABLE2_METHODS}
            rows.append({"combo": ref.sequence, "sequence_id": row.sequence_id,
                         **{f"{m}_px_1024": v for m, v in ours.items()},
                         "paper_aam_tps_px": float(ref.aam_tps_px),
                         "paper_lk_px": float(ref.lk_px),
                         "lk_over_aam_tps": ours["lk"] / ours["aam_tps"],
                         "paper_lk_over_aam_tps": float(ref.lk_px) / float(ref.aam_tps_px)})
    columns = (["combo", "sequence_id"] + [f"{m}_px_1024" for m in TABLE2_METHODS]
               + ["paper_aam_tps_px", "paper_lk_px", "lk_over_aam_tps", "paper_lk_over_aam_tps"])
    return pd.DataFrame(rows, columns=columns)


def difficulty_measures(truth_px: np.ndarray, annotated: np.ndarray, neutral: int,
                        scale: float) -> dict:
    """How hard a sequence is to track, from its true landmarks (px@1024).

    Parameters
    ----------
    truth_px : (frames, landmarks, 2) float array, px
    annotated : (k,) int array
        Annotated frame positions (the AAM's training shapes).
    neutral : int
    scale : float
        Factor to px at 1024 rows.

    Returns
    -------
    dict
        ``rigid_px_1024``: mean over frames of how far the best similarity
        (neutral -> frame) moves the neutral landmarks; ``nonrigid_px_1024``:
        mean landmark distance left after that similarity (the expression);
        ``outside_span_share``: the share of the similarity-free landmark
        variance (about the annotated shapes' mean) outside the span of the
        annotated frames' shapes, i.e. what a shape model trained on them
        cannot represent (0 when every shape is a combination of them).
    """
    truth = np.asarray(truth_px, np.float64)
    base = truth[neutral]
    rigid, nonrigid, aligned = [], [], []
    for t in truth:
        forward = fit_similarity(base, t)
        rigid.append(np.linalg.norm(apply_similarity(forward, base) - base, axis=1).mean())
        nonrigid.append(np.linalg.norm(t - apply_similarity(forward, base), axis=1).mean())
        aligned.append(apply_similarity(fit_similarity(t, base), t).ravel())
    aligned = np.asarray(aligned)
    share = np.nan
    if len(annotated) >= 2:
        train = aligned[np.asarray(annotated, int)]
        pca = dense_pca(train)
        # Axes with a singular value above 1e-9 of the largest (variance 1e-18).
        strong = pca.eigenvalues > 1e-18 * max(pca.eigenvalues.max(initial=0.0), 1e-24)
        basis = pca.components[strong].T
        centred = aligned - pca.mean
        residual = centred - (centred @ basis) @ basis.T
        total = float((centred ** 2).sum())
        share = float((residual ** 2).sum() / total) if total > 0 else 0.0
    return {"rigid_px_1024": float(np.mean(rigid)) * scale,
            "nonrigid_px_1024": float(np.mean(nonrigid)) * scale,
            "outside_span_share": share}


def sequence_difficulty(store, sequences: pd.DataFrame) -> pd.DataFrame:
    """:func:`difficulty_measures` of every sequence (neutral = frame 0).

    Returns
    -------
    DataFrame
        ``sequence_id, folder, rigid_px_1024, nonrigid_px_1024,
        outside_span_share``.
    """
    rows = []
    for sequence in sequences.to_dict("records"):
        raw = sequence["array_prefix"]
        truth = store.open_array(f"{raw}/groundtruth/landmarks_px")[...]
        frames = frame_numbers(store, sequence)
        scale = paper_scale(store.open_array(f"{raw}/texture").shape[1])
        rows.append({"sequence_id": sequence["sequence_id"], "folder": sequence["folder"],
                     **difficulty_measures(truth, annotated_positions(store, sequence, frames),
                                           0, scale)})
    return pd.DataFrame(rows, columns=["sequence_id", "folder", "rigid_px_1024",
                                       "nonrigid_px_1024", "outside_span_share"])
