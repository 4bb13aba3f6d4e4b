"""Landmark-constrained dense flow on covered pixels: the ``aam_dense`` method.

The paper's AAM + TPS gets the 47 landmarks right but interpolates the rest
of the face, and about 85% of the face lies outside the landmarks' hull,
where the TPS only extrapolates. Here the TPS through the landmarks is a
*starting* warp ``W0`` (over the reference's pixels, positions in the
moving image). The moving image resampled by ``W0`` is compared with the
reference by a dense optical flow, and the final warp is::

    W(p) = W0(p + d(p))

with the residual displacement ``d`` estimated from image evidence:

1. **covered pixels only**: both images are contrast-normalised over the
   pixels their scans cover (local mean and standard deviation within
   ``contrast_sigma``), so shading and the 0 at holes do not move the flow;
2. **flow** by DIS (Kroeger et al. 2016, ``cv2.DISOpticalFlow``) in both
   directions; a pixel is *reliable* when covered in both images and the
   forward-backward round trip ``|f(p) + b(p + f(p))|`` is below
   ``fb_max_px`` -- occluded and disoccluded skin (lids closing, lips
   parting) fails that test;
3. **landmark constraints**: at each reference landmark the residual is
   pinned to 0 (the TPS already maps it onto the tracked landmark) with
   weight ``landmark_weight`` (in pixels' worth of flow evidence), so where
   the flow is unreliable the landmarks decide;
4. **filling and extrapolation from image evidence**: ``d`` is the
   normalised convolution (Knutsson & Westin 1993) of the reliable flow
   and the landmark constraints, at the finest of ``fill_sigmas`` (a
   fraction of the map's rows) whose support reaches the pixel. Beyond the
   landmarks' hull it is the nearby flow, not the TPS, that moves the warp;
   there is no clamp on its magnitude;
5. **fold-free**: where the Jacobian determinant of ``W`` is <= 0 inside
   ``fold_region``, ``d`` is blended toward a smoother version of itself
   around the folds, up to ``unfold_rounds`` times, and finally toward 0
   (the TPS) there.

Warp representation: the same dense ``(rows, cols, 2)`` float32 field of
positions as every other method (:mod:`.warp`); ``d`` is smooth at the
scale of ``fill_sigmas[0]`` and could be stored on a grid of that spacing.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import ParameterError
from .flow import to_gray_u8
from .track import _check_frames, _finish, _tps_warps, track_aam_landmarks
from .warp import compose, fold_mask, identity_warp, resample, resample_masked

#: Grey-level spread after contrast normalisation (uint8 units per std).
_CONTRAST_GAIN = 40.0
#: Work at most this many rows for the flow (the residual is smooth).
FLOW_MAX_ROWS = 512
#: Normalised-convolution support below which a pixel is not filled.
_MIN_SUPPORT = 0.05


def normalise_contrast(gray: np.ndarray, mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """Local mean/std normalisation over the covered pixels, as uint8.

    ``out = 128 + 40 (g - mu) / max(sd, 0.02)`` with ``mu``, ``sd`` the
    Gaussian-weighted (``sigma_px``) mean and deviation of the covered grey
    levels ``g`` in [0, 1]; uncovered pixels are 128. Removes slowly
    varying shading and gain, which the DIS flow's brightness constancy
    would otherwise read as motion.
    """
    weight = mask.astype(np.float32)
    support = np.maximum(_blur_at(weight, sigma_px), 1e-3)
    mean = _blur_at(gray * weight, sigma_px) / support
    centred = (gray - mean) * weight
    deviation = np.sqrt(_blur_at(centred * centred, sigma_px) / support)
    out = np.clip(centred / np.maximum(deviation, 0.02) * _CONTRAST_GAIN + 128.0, 0, 255)
    return np.where(mask, out, 128.0).astype(np.uint8)


def _dis(a: np.ndarray, b: np.ndarray, preset: int) -> np.ndarray:
    return cv2.DISOpticalFlow_create(preset).calc(a, b, None)


def reliable_flow(reference: np.ndarray, moving: np.ndarray, covered: np.ndarray, *,
                  contrast_sigma_px: float, fb_max_px: float,
                  preset: int = cv2.DISOPTICAL_FLOW_PRESET_MEDIUM):
    """Flow from ``reference`` to ``moving`` and where it can be trusted.

    Parameters
    ----------
    reference, moving : (rows, cols) float32 grey levels in [0, 1]
    covered : (rows, cols) bool
        Pixels both scans cover.
    contrast_sigma_px, fb_max_px : float
        See the module docstring.

    Returns
    -------
    flow : (rows, cols, 2) float32
        ``reference(p) ~ moving(p + flow(p))``.
    reliable : (rows, cols) bool
        Covered and forward-backward consistent (eroded by 1 px).
    """
    a = normalise_contrast(reference, covered, contrast_sigma_px)
    b = normalise_contrast(moving, covered, contrast_sigma_px)
    forward = _dis(a, b, preset)
    backward = _dis(b, a, preset)
    grid = identity_warp(covered.shape)
    round_trip = forward + resample(backward, grid + forward, border="replicate")
    reliable = covered & (np.linalg.norm(round_trip, axis=-1) < fb_max_px)
    reliable = cv2.erode(reliable.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    return forward, reliable


def _blur_at(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """Gaussian blur, computed on a pyramid level where sigma is ~4 px."""
    rows, cols = image.shape[:2]
    factor = max(1, int(sigma_px // 4))
    if factor == 1:
        return cv2.GaussianBlur(image, (0, 0), sigma_px)
    small = cv2.resize(image, (max(1, cols // factor), max(1, rows // factor)),
                       interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma_px / factor)
    out = cv2.resize(small, (cols, rows), interpolation=cv2.INTER_LINEAR)
    return out.reshape(image.shape)


def fill_displacement(flow: np.ndarray, weight: np.ndarray, sigmas_px,
                      zero_weight: np.ndarray | None = None) -> np.ndarray:
    """Normalised convolution of ``flow`` with ``weight``, finest scale first.

    ``zero_weight`` adds evidence that the displacement is 0 (constraints).
    Each pixel takes the value at the finest sigma whose weight support
    there exceeds 5%; pixels no scale reaches get 0.

    Returns
    -------
    (rows, cols, 2) float32
    """
    out = np.zeros(flow.shape, np.float32)
    done = np.zeros(flow.shape[:2], bool)
    weighted = (flow * weight[..., None]).astype(np.float32)
    total = weight if zero_weight is None else weight + zero_weight
    for sigma in sigmas_px:
        support = _blur_at(total.astype(np.float32), sigma)
        value = _blur_at(weighted, sigma) / np.maximum(support, 1e-6)[..., None]
        take = (support > _MIN_SUPPORT) & ~done
        out[take] = value[take]
        done |= take
    return out


def unfold(base: np.ndarray, warp: np.ndarray, region: np.ndarray, *, rounds: int,
           sigma_px: float) -> np.ndarray:
    """Remove folds of ``warp`` inside ``region`` by smoothing its residual there.

    The residual ``warp - base`` is blended toward its Gaussian-smoothed
    (``sigma_px``) self in a soft neighbourhood of the folded pixels, up to
    ``rounds`` times; pixels still folded then fall back to ``base`` around
    them.
    """
    residual = warp - base
    kernel = np.ones((2 * int(sigma_px) + 1,) * 2, np.uint8)
    for attempt in range(rounds + 1):
        folds = fold_mask(base + residual) & region
        if not folds.any():
            break
        near = _blur_at(cv2.dilate(folds.astype(np.uint8), kernel).astype(np.float32),
                        sigma_px)[..., None]
        target = 0.0 if attempt == rounds else _blur_at(residual, sigma_px)
        residual = residual * (1.0 - near) + target * near
    return (base + residual).astype(np.float32)


def _working_scale(rows: int) -> int:
    return max(1, int(np.ceil(rows / FLOW_MAX_ROWS)))


def _shrink(image: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return image
    rows, cols = image.shape[:2]
    return cv2.resize(image, (cols // factor, rows // factor), interpolation=cv2.INTER_AREA)


def _constraint_weight(points, shape, factor: int, weight: float) -> np.ndarray | None:
    """Weight image with ``weight`` at each constraint point (working scale)."""
    if points is None or not len(points) or weight <= 0:
        return None
    out = np.zeros(shape, np.float32)
    # Kept or dropped as floats, then cast: casting NaN or a huge value
    # first is undefined (a NaN point landed in cell (0, 0) on some CPUs).
    cells = np.rint(np.asarray(points, np.float64) / factor)
    with np.errstate(invalid="ignore"):
        keep = ((cells[:, 0] >= 0) & (cells[:, 0] < shape[1])
                & (cells[:, 1] >= 0) & (cells[:, 1] < shape[0]))
    cells = cells[keep].astype(np.int64)
    np.add.at(out, (cells[:, 1], cells[:, 0]), weight)
    return out


def refine_warp(reference: np.ndarray, reference_mask: np.ndarray, moving: np.ndarray,
                moving_mask: np.ndarray, base: np.ndarray, constraints=None, *,
                landmark_weight: float = 100.0, contrast_sigma: float = 1 / 32,
                fb_max_px: float = 1.0, fill_sigmas=(1 / 64, 1 / 16, 1 / 4),
                unfold_rounds: int = 6, fold_region: np.ndarray | None = None,
                iterations: int = 1) -> tuple[np.ndarray, float]:
    """Refine ``base`` by the landmark-constrained dense flow (module docstring).

    Parameters
    ----------
    reference : (rows, cols[, 3]) image
        The image the warp is over (the neutral frame, or the template).
    reference_mask : (rows, cols) bool
        Its covered pixels.
    moving : (rows_m, cols_m[, 3]) image, moving_mask : (rows_m, cols_m) bool
        The image the warp points into, and its covered pixels.
    base : (rows, cols, 2) float
        Starting warp (positions in ``moving``), e.g. the landmark TPS.
    constraints : (n, 2) float, optional
        Reference-frame points (px) where the residual is pinned to 0.
    landmark_weight : float
        Weight of each constraint, in pixels of flow evidence.
    contrast_sigma, fill_sigmas : float
        Fractions of ``rows`` (so the method behaves alike at every size).
    fb_max_px : float
        Forward-backward threshold at the working resolution (px).
    unfold_rounds : int
    fold_region : (rows, cols) bool, optional
        Where the warp must not fold (default ``reference_mask``).
    iterations : int
        Flow passes (each starts from the previous warp).

    Returns
    -------
    warp : (rows, cols, 2) float32
    reliable_share : float
        Share of the reference's covered pixels where the last pass's flow was
        reliable (a quality figure).
    """
    base = np.asarray(base, np.float32)
    rows, cols = base.shape[:2]
    if np.shape(reference_mask) != (rows, cols):
        raise ParameterError(f"reference mask {np.shape(reference_mask)} does not match the "
                             f"warp {base.shape}")
    region = reference_mask if fold_region is None else np.asarray(fold_region, bool)
    factor = _working_scale(rows)
    ref_gray = _shrink(to_gray_u8(reference).astype(np.float32) / 255.0, factor)
    ref_mask = _shrink(reference_mask.astype(np.float32), factor) > 0.5
    region_small = _shrink(region.astype(np.float32), factor) > 0.5
    mov_gray = to_gray_u8(moving).astype(np.float32) / 255.0
    small_rows = ref_gray.shape[0]
    warp, share = base, 0.0
    for _ in range(max(1, int(iterations))):
        (registered,), covered = resample_masked((mov_gray,), moving_mask, warp)
        covered_small = ref_mask & (_shrink(covered.astype(np.float32), factor) > 0.5)
        flow, reliable = reliable_flow(ref_gray, _shrink(registered, factor), covered_small,
                                       contrast_sigma_px=contrast_sigma * small_rows,
                                       fb_max_px=fb_max_px)
        pinned = _constraint_weight(constraints, reliable.shape, factor, landmark_weight)
        residual = fill_displacement(flow, reliable.astype(np.float32),
                                     [s * small_rows for s in fill_sigmas], pinned)
        # W = W0 o (id + d): with W0 fold-free, W folds only where id + d does,
        # so the residual is unfolded here, at the working scale (cheap)
        grid_small = identity_warp(residual.shape[:2])
        residual = unfold(grid_small, grid_small + residual, region_small, rounds=unfold_rounds,
                          sigma_px=max(2.0, fill_sigmas[0] * small_rows)) - grid_small
        if factor > 1:
            residual = factor * cv2.resize(residual, (cols, rows), interpolation=cv2.INTER_LINEAR)
        share = float(reliable[ref_mask].mean()) if ref_mask.any() else 0.0
        warp = compose(warp, identity_warp((rows, cols)) + residual)
    # the TPS itself may fold: checked on the working grid (folds wider than
    # ``factor`` px), since a full-size Jacobian costs as much as the flow
    if fold_mask(_shrink(warp, factor) / factor)[region_small].any():
        warp = unfold(base, warp, region, rounds=unfold_rounds,
                      sigma_px=max(2.0, fill_sigmas[0] * rows))
    return warp, share


def warp_points(warp: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The warp's value at sub-pixel ``points`` (n, 2) px (bilinear, edge held)."""
    points = np.asarray(points, np.float32)
    out = cv2.remap(np.asarray(warp, np.float32), points[None, :, 0], points[None, :, 1],
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return out[0].astype(np.float64)


def track_aam_dense(frames, neutral_index: int = 0, annotated: dict | None = None, *,
                    masks=None, grid_step: int | None = None,
                    landmark_weight: float = 100.0, fb_max_px: float = 1.0,
                    iterations: int = 1, fold_region: np.ndarray | None = None,
                    **aam_params):
    """``aam_dense``: AAM landmarks, TPS, then the constrained dense flow to the neutral.

    Every frame is refined against the neutral frame directly (never
    chained, so it cannot drift). The reported landmarks are the ones the
    final warp implies, ``W_t(L_neutral)``, so landmarks and dense warp
    agree.

    Parameters
    ----------
    frames : sequence of (rows, cols[, 3]) images
    neutral_index : int
    annotated : dict frame index -> (n_landmarks, 2) px
        At least 2 annotated frames (for the AAM).
    masks : (n_frames, rows, cols) bool
        Each frame's covered pixels (Step 1's masks).
    grid_step : int, optional
        TPS evaluation grid (:func:`~.tps.dense_tps_warp`).
    landmark_weight, fb_max_px, iterations
        See :func:`refine_warp`.
    fold_region : (rows, cols) bool, optional
        Where warps must be fold-free and folds are counted (default the
        neutral frame's mask).
    **aam_params
        See :func:`~.track.track_aam_landmarks`.

    Returns
    -------
    TrackResult
    """
    n, shape = _check_frames(frames, neutral_index)
    if annotated is None:
        raise ParameterError("aam_dense needs landmark annotations of at least 2 frames; got none")
    if masks is None or np.shape(masks) != (n,) + tuple(shape):
        raise ParameterError(f"aam_dense needs one coverage mask per frame, shape "
                             f"{(n,) + tuple(shape)}; got {np.shape(masks)}")
    landmarks, fit_residual, converged, reinit, _ = track_aam_landmarks(frames, annotated,
                                                                        **aam_params)
    warps = _tps_warps(landmarks, neutral_index, shape, grid_step, 0.0)
    region = masks[neutral_index] if fold_region is None else np.asarray(fold_region, bool)
    anchors = landmarks[neutral_index]
    implied = np.array(landmarks, np.float64)
    for i in range(n):
        if i == neutral_index:
            continue
        warps[i], _ = refine_warp(frames[neutral_index], masks[neutral_index], frames[i],
                                  masks[i], warps[i], anchors, landmark_weight=landmark_weight,
                                  fb_max_px=fb_max_px, iterations=iterations,
                                  fold_region=region)
        implied[i] = warp_points(warps[i], anchors)
    return _finish(frames, neutral_index, warps, implied, "aam_dense", converged, reinit,
                   fit_residual, region)
