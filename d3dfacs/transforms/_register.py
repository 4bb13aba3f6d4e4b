"""What the Step 2 registration transforms share: inputs, outputs, writing.

Every method (``lk``, ``lk_tps``, ``aam_tps``, ``aam_flow``, ``aam_dense``) writes the same
arrays, so they can be compared on equal terms:

- ``warp_field (frame, node_v, node_u, xy)`` and ``warp_residual (frame,
  xy, v, u)``, int16 with CF ``scale_factor`` (px): the warp, over the
  neutral frame's UV pixels the position in frame t showing the same skin
  point, stored compactly as coarse displacement nodes plus a mostly-0
  residual (:mod:`d3dfacs.registration.warp_codec`: within 1/16 px);
- ``landmarks (frame, landmark, xy) float32`` px, tracked in each frame;
- computed on read (:mod:`d3dfacs.transforms.views`), or stored with
  ``cache_views=true``: ``warp (frame, v, u, 2) float32`` px, and
  ``texture``, ``image3d`` and ``mask``: each frame resampled into the
  neutral frame's UV space from its covered pixels only (0 elsewhere);
- per-frame quality: ``residual`` (RMS grey difference to the neutral),
  ``folds`` (folded warp pixels), ``converged``, ``reinitialised``, and,
  when ground truth was ingested, ``landmark_error_px`` (mean Euclidean
  distance of the tracked to the true landmarks);
- ``neutral_index (1,) int32``, the neutral frame's position.
"""
from __future__ import annotations


import numpy as np

from ..geometry.image3d import image3d_array_kwargs, mask_array_kwargs
from ..registration.track import select_neutral
from ..registration.warp import resample_masked
from ..registration.warp_codec import (DEFAULT_FACTOR, DEFAULT_STEP_PX, DEFAULT_TOLERANCE_PX,
                                       encode_warp, node_count)
from .base import RAW_STEP, OutputSpec, Param, one_frame_chunks, whole_array_chunks
from .views import WARP_FIELD, residual_name
from ..names import RASTERISE as RASTERISE_STEP  # re-exported

NEUTRAL_PARAMS = (
    Param("neutral", str, "first", choices=("first", "index", "least_deformed"),
          help="the neutral frame: the first, a given index, or the least deformed "
               "(closest to the sequence's per-pixel median texture over the face)"),
    Param("neutral_index", int, 0, minimum=0, help="with neutral=index: its 0-based position"),
)


def _image3d_kwargs(shape, params):
    return image3d_array_kwargs(precision_mm=0.01, shape=shape)


def _mask_kwargs(shape, params):
    return mask_array_kwargs(shape[1:3])




#: Store the renderings too (today's arrays), not only the compact warp.
CACHE_VIEWS = Param("cache_views", bool, False,
                    help="also store the full-resolution warp and the resampled texture, "
                         "image3d and mask (about 10 MB per 1024x1280 frame; by default "
                         "they are computed on read from the compact warp_field)")


def _field_kwargs(shape, params):
    from zarr.codecs import BloscCodec
    # The nodes and the mostly-0 residual planes, read by every view of every
    # frame: zstd-1 in 1 MiB blocks, unshuffled (the residual's long runs of 0
    # are what it compresses): 0.9-1.1x the bytes of bit-shuffled zstd-1
    # (lk's 90-frame sequences 0.34 against 0.30 MB a frame) and read 1.6-3x
    # faster; blosc-lz4 stores 2-6x the bytes, which put lk's 90-frame
    # sequences over 0.5 MB a frame (bench_views.py, "warp_residual codecs";
    # bench_pipeline.py --frames 90).
    return {"chunks": (1,) + tuple(shape[1:]),
            "compressors": [BloscCodec(cname="zstd", clevel=1, shuffle="noshuffle",
                                       typesize=2, blocksize=1 << 20)]}


def field_outputs(name: str = WARP_FIELD, frame_dim: str = "frame"
                  ) -> tuple[OutputSpec, OutputSpec]:
    """The compact warp: coarse nodes and the residual (``warp_codec``).

    ``frame_dim`` names the leading axis: an output beside the sequence's
    per-frame arrays whose frames are others (the template's one warp)
    needs its own name, or plain xarray finds two lengths for ``frame``.
    """
    return (OutputSpec(name, "int16", (frame_dim, "node_v", "node_u", "xy"), "px",
                       _field_kwargs),
            OutputSpec(residual_name(name), "int16", (frame_dim, "xy", "v", "u"), "px",
                       _field_kwargs))


def rendering_outputs() -> tuple[OutputSpec, ...]:
    """The arrays written with ``cache_views`` (the previous layout's)."""
    return (
        OutputSpec("warp", "float32", ("frame", "v", "u", "xy"), "px", one_frame_chunks),
        OutputSpec("texture", "uint8", ("frame", "v", "u", "rgb"), "", one_frame_chunks),
        OutputSpec("image3d", "float32", ("frame", "v", "u", "xyz"), "mm", _image3d_kwargs),
        OutputSpec("mask", "bool", ("frame", "v", "u"), "", _mask_kwargs),
    )


def registration_outputs() -> tuple[OutputSpec, ...]:
    return field_outputs() + (
        OutputSpec("landmarks", "float32", ("frame", "landmark", "xy"), "px", whole_array_chunks),
        OutputSpec("residual", "float32", ("frame",), "grey level in [0, 1]", whole_array_chunks),
        OutputSpec("folds", "int32", ("frame",), "pixels", whole_array_chunks),
        OutputSpec("converged", "bool", ("frame",), "", whole_array_chunks),
        OutputSpec("reinitialised", "bool", ("frame",), "", whole_array_chunks),
        OutputSpec("landmark_error_px", "float32", ("frame",), "px", whole_array_chunks),
        OutputSpec("neutral_index", "int32", ("one",), "", whole_array_chunks),
    )


def annotated_frames(inputs) -> dict[int, np.ndarray]:
    """The sequence's landmark annotations, keyed by frame position."""
    if not inputs.has(RAW_STEP, "annotations/landmarks_px"):
        return {}
    points = inputs.array(RAW_STEP, "annotations/landmarks_px")[...]
    numbers = inputs.array(RAW_STEP, "annotations/frames")[...]
    position = {int(f): i for i, f in enumerate(inputs.frames)}
    return {position[int(f)]: p.astype(np.float64) for f, p in zip(numbers, points)
            if int(f) in position}


def first_annotation(inputs) -> tuple[int, np.ndarray | None]:
    """The earliest annotated frame, where the paper initialises the tracked
    points; ``(0, None)`` when the sequence has no annotations (the flow
    methods then register without landmarks)."""
    annotated = annotated_frames(inputs)
    if not annotated:
        return 0, None
    index = min(annotated)
    return index, annotated[index]


def choose_neutral(textures: np.ndarray, masks: np.ndarray, params) -> int:
    if params["neutral"] == "least_deformed":
        return select_neutral(textures, "least_deformed", mask=masks.all(axis=0))
    return select_neutral(textures, params["neutral"], index=params["neutral_index"])


def landmark_error_px(inputs, landmarks: np.ndarray | None) -> np.ndarray:
    n = len(inputs.frames)
    if landmarks is None or not inputs.has(RAW_STEP, "groundtruth/landmarks_px"):
        return np.full(n, np.nan, np.float32)
    truth = inputs.array(RAW_STEP, "groundtruth/landmarks_px")[...]
    return np.linalg.norm(landmarks - truth, axis=-1).mean(axis=1).astype(np.float32)


def view_sources(inputs) -> dict:
    """The arrays a registration's renderings are computed from."""
    raw, rasterised = inputs.spec.input_prefixes[RAW_STEP], inputs.spec.input_prefixes[
        RASTERISE_STEP]
    return {"texture": f"{raw}/texture", "image3d": f"{rasterised}/image3d",
            "mask": f"{rasterised}/mask"}


def write_warp_field(outputs, warps, sources: dict, name: str = WARP_FIELD) -> None:
    """Write ``warps (frame, rows, cols, 2)`` px compactly (``name`` and its
    residual), with what decodes them and what the renderings are computed
    from in the nodes' attributes."""
    n, rows, cols = warps.shape[:3]
    shape = (node_count(rows, DEFAULT_FACTOR), node_count(cols, DEFAULT_FACTOR), 2)
    fixed = {"scale_factor": DEFAULT_STEP_PX, "add_offset": 0.0}
    nodes = outputs.create(name, (n,) + shape, attributes={
        **fixed, "shape": [int(rows), int(cols)], "factor": DEFAULT_FACTOR,
        "tolerance_px": DEFAULT_TOLERANCE_PX, "sources": sources,
        "encoding": "d3dfacs.registration.warp_codec: coarse displacement nodes + residual"})
    residual = outputs.create(residual_name(name), (n, 2, rows, cols), attributes=fixed)
    for i, warp in enumerate(warps):
        coarse, missed = encode_warp(warp, DEFAULT_FACTOR, DEFAULT_TOLERANCE_PX, DEFAULT_STEP_PX)
        # The int16 arrays under the fixed-point views: the codes as they are.
        getattr(nodes, "array", nodes)[i] = coarse
        getattr(residual, "array", residual)[i] = missed


def write_resampled(outputs, warps, textures, image3d, masks, *, sources: dict,
                    cache: bool) -> None:
    """Write the warps compactly and, with ``cache``, also ``warp`` and each
    frame's texture, 3D image and mask resampled by it (the renderings)."""
    write_warp_field(outputs, warps, sources)
    if not cache:
        return
    n = len(warps)
    rows, cols = warps.shape[1:3]
    warp_out = outputs.create("warp", (n, rows, cols, 2))
    texture_out = outputs.create("texture", (n, rows, cols, 3))
    image3d_out = outputs.create("image3d", (n, rows, cols, 3))
    mask_out = outputs.create("mask", (n, rows, cols))
    for i in range(n):
        warp = warps[i]
        warp_out[i] = warp
        # Only covered pixels contribute: the 0 stored at holes and past the
        # scan's edge must not be averaged into the samples beside them.
        (texture_out[i], image3d_out[i]), mask_out[i] = resample_masked(
            (textures[i], image3d[i]), masks[i], warp)


def write_registration(inputs, outputs, result, textures, image3d, masks) -> dict:
    """Write a :class:`~d3dfacs.registration.track.TrackResult` and the
    frames resampled by it; returns the summary figures. The methods track
    with ``fold_region`` = the neutral frame's face, so ``folds`` counts
    only there: outside it a warp is extrapolated and no pixel of it is used."""
    n = len(textures)
    write_resampled(outputs, result.warps, textures, image3d, masks,
                    sources=view_sources(inputs), cache=inputs.spec.params["cache_views"])
    landmarks = (result.landmarks if result.landmarks is not None
                 else np.full((n, 47, 2), np.nan, np.float32))
    errors = landmark_error_px(inputs, result.landmarks)
    for name, values in (("landmarks", landmarks), ("residual", result.residual),
                         ("folds", result.folds), ("converged", result.converged),
                         ("reinitialised", result.reinitialised),
                         ("landmark_error_px", errors),
                         ("neutral_index", np.array([result.neutral_index], np.int32))):
        outputs.create(name, np.shape(values))[...] = values
    return {"n_frames": int(n), "neutral_index": int(result.neutral_index),
            "mean_residual": float(np.nanmean(result.residual)),
            "folds": int(np.sum(result.folds)),
            "not_converged": int(np.sum(~np.asarray(result.converged))),
            "reinitialised": int(np.sum(result.reinitialised)),
            "mean_landmark_error_px": float(np.nanmean(errors)) if np.isfinite(errors).any() else None}


def load_sequence(inputs):
    """Raw textures and Step 1's masks, whole, in memory, and Step 1's 3D
    images as the stored array (read frame by frame, and only by the
    ``cache_views`` path: the tracking never looks at them)."""
    textures = inputs.array(RAW_STEP, "texture")[...]
    image3d = inputs.array(RASTERISE_STEP, "image3d")
    masks = inputs.array(RASTERISE_STEP, "mask")[...]
    return textures, image3d, masks
