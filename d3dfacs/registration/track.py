"""Sequence drivers: every frame of a UV sequence registered to its neutral frame.

All four trackers return a :class:`TrackResult` with warps in the
convention of :mod:`d3dfacs.registration.warp` (over the neutral frame's
pixels, positions in frame t):

- :func:`track_lk` -- the paper's concatenated LK flow (drifts).
- :func:`track_lk_tps` -- sparse points tracked frame to frame by pyramidal
  LK, in-between pixels by a thin-plate spline (the paper's "Optical Flow
  and Regularization"; still drifts, but cannot overlap pixels as easily).
- :func:`track_aam_tps` -- the paper's method: an AAM trained on a few
  annotated frames tracks the 47 landmarks, a TPS from each frame's
  landmarks to the neutral's gives the dense warp.
- :func:`track_aam_flow` -- beyond the paper: aam_tps plus a smoothed,
  clamped residual flow between each TPS-registered frame and the neutral
  frame directly (never chained, so it cannot drift).

:func:`select_neutral` picks the neutral frame, and
:func:`register_to_template` / :func:`chain_to_template` are Step 3, the
single global warp per sequence into the template's UV frame.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import ParameterError
from .aam import (_Pyramid, build_aam, fit_aam, is_diverged, params_from_landmarks)
from .flow import (concatenated_flow, follow_points, pairwise_flows, sample_warp, to_gray_u8,
                   track_points)
from .tps import dense_tps_warp
from .warp import compose, count_folds, identity_warp, resample


@dataclass(frozen=True)
class TrackResult:
    """Registration of one sequence to its neutral frame.

    Attributes
    ----------
    warps : (n_frames, rows, cols, 2) float32
        Warp of each frame to the neutral frame.
    landmarks : (n_frames, n_landmarks, 2) float32 or None
        Tracked landmarks in each frame, px.
    residual : (n_frames,) float32
        RMS grey-level difference (in [0, 1] units) between the neutral
        frame and each frame resampled by its warp, over pixels that the
        warp takes inside the frame.
    folds : (n_frames,) int32
        Folded pixels of each warp (:func:`~.warp.count_folds`).
    converged : (n_frames,) bool
        The frame's fit converged (always True for the flow trackers).
    reinitialised : (n_frames,) bool
        The AAM fit diverged and was restarted from the last good frame.
    neutral_index : int
    method : str
    fit_residual : (n_frames,) float32 or None
        AAM texture residual (eq. 2, RMS of normalised grey levels).
    """

    warps: np.ndarray
    landmarks: np.ndarray | None
    residual: np.ndarray
    folds: np.ndarray
    converged: np.ndarray
    reinitialised: np.ndarray
    neutral_index: int
    method: str
    fit_residual: np.ndarray | None = None


def _check_frames(frames, neutral_index: int) -> tuple[int, tuple[int, int]]:
    n = len(frames)
    if n == 0:
        raise ParameterError("the sequence has no frames")
    shape = np.asarray(frames[0]).shape[:2]
    for i, frame in enumerate(frames):
        if np.asarray(frame).shape[:2] != shape:
            raise ParameterError(f"frame {i} has shape {np.asarray(frame).shape[:2]}, "
                                 f"frame 0 has {shape}")
    if not 0 <= int(neutral_index) < n:
        raise ParameterError(f"neutral_index {neutral_index} outside 0..{n - 1}")
    return n, tuple(int(v) for v in shape)


def _check_landmarks(landmarks, name: str) -> np.ndarray:
    landmarks = np.asarray(landmarks, np.float64)
    if landmarks.ndim != 2 or landmarks.shape[1] != 2 or not np.all(np.isfinite(landmarks)):
        raise ParameterError(f"{name}: expected finite (n_landmarks, 2) (x, y) px, "
                             f"got shape {landmarks.shape}")
    return landmarks


def registration_residual(neutral: np.ndarray, frame: np.ndarray, warp: np.ndarray) -> float:
    """RMS grey difference between ``neutral`` and ``frame`` resampled by ``warp``.

    Grey levels in [0, 1]; only pixels whose warp lands inside ``frame``.
    """
    rows, cols = np.asarray(frame).shape[:2]
    inside = ((warp[..., 0] >= 0) & (warp[..., 0] <= cols - 1)
              & (warp[..., 1] >= 0) & (warp[..., 1] <= rows - 1))
    if not inside.any():
        return float("nan")
    a = to_gray_u8(neutral).astype(np.float32) / 255.0
    b = resample(to_gray_u8(frame).astype(np.float32) / 255.0, warp, border="replicate")
    return float(np.sqrt(np.mean((a[inside] - b[inside]) ** 2)))


def _finish(frames, neutral_index, warps, landmarks, method, converged=None,
            reinitialised=None, fit_residual=None, fold_region=None) -> TrackResult:
    n = len(frames)
    residual = np.array([registration_residual(frames[neutral_index], frames[i], warps[i])
                         for i in range(n)], np.float32)
    folds = np.array([count_folds(w, mask=fold_region) for w in warps], np.int32)
    return TrackResult(
        warps=warps, landmarks=None if landmarks is None else np.asarray(landmarks, np.float32),
        residual=residual, folds=folds,
        converged=np.ones(n, bool) if converged is None else np.asarray(converged, bool),
        reinitialised=np.zeros(n, bool) if reinitialised is None else np.asarray(reinitialised, bool),
        neutral_index=int(neutral_index), method=method,
        fit_residual=None if fit_residual is None else np.asarray(fit_residual, np.float32))


# --- optical flow trackers --------------------------------------------------

def track_lk(frames, neutral_index: int = 0, initial_landmarks: np.ndarray | None = None, *,
             landmarks_index: int = 0, step: int = 4, window: int = 15, levels: int = 3,
             smooth_px: float = 4.0, temporal_radius: int = 1,
             min_eigenvalue: float = 1e-4, fold_region: np.ndarray | None = None,
             masks=None, fb_max_px: float | None = 1.0,
             robust_k: float | None = 4.0) -> TrackResult:
    """The paper's concatenated LK method, tracking covered skin only.

    Parameters
    ----------
    frames : sequence of (rows, cols[, 3]) images
    neutral_index : int
    initial_landmarks : (n_landmarks, 2) float, optional
        Landmarks in frame ``landmarks_index``, carried through the
        sequence along the pairwise flow.
    step, window, levels, smooth_px, temporal_radius, min_eigenvalue
        See :func:`~.flow.dense_lk` and :func:`~.flow.pairwise_flows`.
    fold_region : (rows, cols) bool, optional
        Count ``TrackResult.folds`` inside this region of the neutral frame
        only (default: everywhere); outside the face a warp is extrapolated.
    masks : sequence of (rows, cols) bool, optional
        Each frame's scan coverage: only covered skin is tracked (holes and
        background are never followed), as :func:`track_lk_tps` does.
    fb_max_px, robust_k : float or None
        Forward-backward check and robust rejection of :func:`~.flow.dense_lk`
        (None switches each off).

    Returns
    -------
    TrackResult
    """
    n, shape = _check_frames(frames, neutral_index)
    if masks is not None and (len(masks) != n or np.asarray(masks[0]).shape != shape):
        raise ParameterError(f"masks: expected {n} masks of shape {shape}")
    pairs = pairwise_flows(frames, neutral_index, step=step, window=window, levels=levels,
                           smooth_px=smooth_px, temporal_radius=temporal_radius,
                           min_eigenvalue=min_eigenvalue, masks=masks, fb_max_px=fb_max_px,
                           robust_k=robust_k)
    warps = concatenated_flow(frames, neutral_index, pairs=pairs)
    landmarks = None
    if initial_landmarks is not None:
        start = _check_landmarks(initial_landmarks, "initial_landmarks")
        if not 0 <= landmarks_index < n:
            raise ParameterError(f"landmarks_index {landmarks_index} outside 0..{n - 1}")
        landmarks = follow_points(pairs, neutral_index, start, landmarks_index)
    return _finish(frames, neutral_index, warps, landmarks, "lk", fold_region=fold_region)


def _track_sequence(frames, start_index: int, points: np.ndarray, *,
                    fb_max_px: float | None = None, **lk):
    """Track points frame to frame outward from ``start_index``.

    Returns positions (n_frames, n, 2) and a valid mask (n_frames, n):
    a point lost once stays lost further from the start. With
    ``fb_max_px``, a point whose backward track misses its start by more
    than that is lost too.
    """
    n = len(frames)
    positions = np.empty((n,) + points.shape, np.float32)
    valid = np.zeros((n, len(points)), bool)
    positions[start_index] = points
    valid[start_index] = True
    for direction in (1, -1):
        i = start_index + direction
        while 0 <= i < n:
            prev = i - direction
            moved, found = track_points(frames[prev], frames[i], positions[prev], **lk)
            if fb_max_px is not None:
                # forward-backward check: a point that does not track back to
                # where it came from has slipped, and stays lost
                back, found_back = track_points(frames[i], frames[prev], moved, **lk)
                found &= found_back & (np.linalg.norm(back - positions[prev], axis=1)
                                       <= fb_max_px)
            positions[i] = moved
            valid[i] = valid[prev] & found
            i += direction
    return positions, valid


def _feature_points(image: np.ndarray, n_points: int, mask: np.ndarray | None,
                    min_distance_px: float) -> np.ndarray:
    gray = to_gray_u8(image)
    corners = cv2.goodFeaturesToTrack(
        gray, maxCorners=int(n_points), qualityLevel=0.01, minDistance=float(min_distance_px),
        mask=None if mask is None else mask.astype(np.uint8), blockSize=7)
    if corners is None:
        return np.zeros((0, 2), np.float32)
    return corners.reshape(-1, 2).astype(np.float32)


def track_lk_tps(frames, neutral_index: int = 0, initial_landmarks: np.ndarray | None = None,
                 *, landmarks_index: int = 0, n_points: int = 150, mask: np.ndarray | None = None,
                 min_distance_px: float | None = None, window: int = 15, levels: int = 3,
                 min_eigenvalue: float = 1e-4, grid_step: int | None = None,
                 smoothing: float = 0.0, fb_max_px: float | None = 1.0,
                 fold_region: np.ndarray | None = None) -> TrackResult:
    """Sparse LK tracking regularised by a thin-plate spline.

    Up to ``n_points`` well-textured points (Shi-Tomasi corners, at least
    ``min_distance_px`` apart, inside ``mask``) of the neutral frame, plus
    the landmarks, are tracked frame to frame with pyramidal LK; each
    frame's warp is the TPS through the points still tracked.

    Parameters
    ----------
    frames : sequence of images
    neutral_index : int
    initial_landmarks : (n_landmarks, 2) float, optional
        Landmarks in frame ``landmarks_index``.
    n_points : int
    mask : (rows, cols) bool, optional
        Where to look for points (e.g. the face region).
    min_distance_px : float, optional
        Default ``min(rows, cols) / 20``.
    window, levels, min_eigenvalue
        See :func:`~.flow.track_points`.
    grid_step, smoothing
        See :func:`~.tps.dense_tps_warp`.
    fold_region : (rows, cols) bool, optional
        As :func:`track_lk`.

    Returns
    -------
    TrackResult
    """
    n, shape = _check_frames(frames, neutral_index)
    lk = dict(window=window, levels=levels, min_eigenvalue=min_eigenvalue)
    if min_distance_px is None:
        min_distance_px = min(shape) / 20.0
    if mask is not None and np.asarray(mask).shape != shape:
        raise ParameterError(f"mask shape {np.asarray(mask).shape} does not match frames {shape}")
    points = _feature_points(frames[neutral_index], n_points, mask, min_distance_px)
    landmarks = None
    if initial_landmarks is not None:
        start = _check_landmarks(initial_landmarks, "initial_landmarks").astype(np.float32)
        if not 0 <= landmarks_index < n:
            raise ParameterError(f"landmarks_index {landmarks_index} outside 0..{n - 1}")
        landmarks, _ = _track_sequence(frames, landmarks_index, start, **lk)
    if landmarks is not None:
        points = np.concatenate([points, landmarks[neutral_index]])
    if len(points) < 3:
        raise ParameterError("lk_tps found fewer than 3 trackable points in the neutral frame")
    positions, valid = _track_sequence(frames, neutral_index, points, fb_max_px=fb_max_px, **lk)
    warps = np.empty((n,) + shape + (2,), np.float32)
    for i in range(n):
        keep = valid[i]
        if i == neutral_index or keep.sum() < 3:
            warps[i] = identity_warp(shape) if i == neutral_index else warps[i - 1 if i > neutral_index else i + 1]
            continue
        warps[i] = dense_tps_warp(points[keep], positions[i][keep], shape,
                                  grid_step=grid_step, smoothing=smoothing)
    if landmarks is not None:
        # the landmarks this method reports are where its own warp takes the
        # neutral frame's landmarks, not a separate track the warp ignores
        landmarks = np.stack([sample_warp(w, landmarks[neutral_index]) for w in warps])
    return _finish(frames, neutral_index, warps, landmarks, "lk_tps", fold_region=fold_region)


# --- AAM trackers -----------------------------------------------------------

def _check_annotated(annotated, n_frames: int) -> dict[int, np.ndarray]:
    if not isinstance(annotated, dict) or len(annotated) < 2:
        count = len(annotated) if isinstance(annotated, dict) else 0
        raise ParameterError(f"aam tracking needs landmark annotations of at least 2 frames "
                             f"(the paper uses 3: start, middle, end); got {count}")
    out = {}
    n_landmarks = None
    for index, points in annotated.items():
        index = int(index)
        if not 0 <= index < n_frames:
            raise ParameterError(f"annotated frame {index} outside 0..{n_frames - 1}")
        points = _check_landmarks(points, f"annotation of frame {index}")
        if n_landmarks is None:
            n_landmarks = points.shape[0]
        elif points.shape[0] != n_landmarks:
            raise ParameterError(f"annotation of frame {index} has {points.shape[0]} landmarks, "
                                 f"others have {n_landmarks}")
        out[index] = points
    return dict(sorted(out.items()))


def track_aam_landmarks(frames, annotated: dict, *, reference_scale: float = 64.0,
                        shape_variance: float = 0.98, appearance_variance: float = 0.98,
                        max_nfev: int = 40, prior_weight: float = 1.0,
                        texture_noise: float = 0.1, residual_jump: float = 2.0,
                        residual_floor: float = 0.15, sigma_limit: float = 3.0,
                        use_annotations: bool = True):
    """Track landmarks through a sequence with an AAM trained on ``annotated``.

    The fit of each frame starts from the previous frame's solution,
    beginning at the first annotated frame and going forward, then backward
    from it to frame 0. A fit flagged by :func:`~.aam.is_diverged` is
    restarted from the last good frame's landmarks; if that also diverges,
    the last good landmarks are kept and the frame is marked not converged.

    Returns
    -------
    landmarks : (n_frames, n_landmarks, 2) float64
    fit_residual : (n_frames,) float64
    converged, reinitialised : (n_frames,) bool
    aam : AAM
    """
    n = len(frames)
    annotated = _check_annotated(annotated, n)
    indices = list(annotated)
    aam = build_aam([frames[i] for i in indices], np.stack([annotated[i] for i in indices]),
                    shape_variance=shape_variance, appearance_variance=appearance_variance,
                    reference_scale=reference_scale)
    n_landmarks = aam.n_landmarks
    landmarks = np.zeros((n, n_landmarks, 2))
    fit_residual = np.zeros(n)
    converged = np.zeros(n, bool)
    reinitialised = np.zeros(n, bool)
    fit_kw = dict(max_nfev=max_nfev, prior_weight=prior_weight, texture_noise=texture_noise)
    div_kw = dict(residual_jump=residual_jump, residual_floor=residual_floor,
                  sigma_limit=sigma_limit)
    first = indices[0]
    for order in (range(first, n), range(first - 1, -1, -1)):
        good = None  # (params, pose, landmarks, residual) of the last good frame
        if order.start != first:
            good = state_at_first
        for i in order:
            pyramid = _Pyramid(frames[i])
            shape = pyramid.shape
            if good is None:
                result = fit_aam(aam, pyramid, annotated[i], **fit_kw)
                bad = False
            else:
                result = fit_aam(aam, pyramid, initial_params=good[0], initial_pose=good[1],
                                 **fit_kw)
                bad, _ = is_diverged(result, shape, previous_residual=good[3], **div_kw)
                if bad:
                    reinitialised[i] = True
                    params, pose = params_from_landmarks(aam, good[2])
                    result = fit_aam(aam, pyramid, initial_params=params, initial_pose=pose,
                                     **fit_kw)
                    bad, _ = is_diverged(result, shape, previous_residual=good[3], **div_kw)
            if bad:
                landmarks[i] = good[2]
                fit_residual[i] = result.residual
                converged[i] = False
                continue
            points = result.landmarks
            if use_annotations and i in annotated:
                points = annotated[i]
            landmarks[i] = points
            fit_residual[i] = result.residual
            converged[i] = result.converged
            good = (result.params, result.pose, points, result.residual)
            if i == first:
                state_at_first = good
    return landmarks, fit_residual, converged, reinitialised, aam


def _tps_warps(landmarks: np.ndarray, neutral_index: int, shape, grid_step,
               smoothing: float) -> np.ndarray:
    n = len(landmarks)
    warps = np.empty((n,) + tuple(shape) + (2,), np.float32)
    for i in range(n):
        if i == neutral_index:
            warps[i] = identity_warp(shape)
        else:
            warps[i] = dense_tps_warp(landmarks[neutral_index], landmarks[i], shape,
                                      grid_step=grid_step, smoothing=smoothing)
    return warps


def track_aam_tps(frames, neutral_index: int = 0, annotated: dict | None = None, *,
                  grid_step: int | None = None, smoothing: float = 0.0,
                  fold_region: np.ndarray | None = None, **aam_params) -> TrackResult:
    """The paper's AAM + TPS method.

    Parameters
    ----------
    frames : sequence of images
    neutral_index : int
    annotated : dict of frame index -> (n_landmarks, 2) px
        At least 2 annotated frames (the paper uses 3).
    grid_step, smoothing
        See :func:`~.tps.dense_tps_warp`.
    fold_region : (rows, cols) bool, optional
        As :func:`track_lk`.
    **aam_params
        See :func:`track_aam_landmarks`.

    Returns
    -------
    TrackResult

    Raises
    ------
    ParameterError
        Missing or malformed annotations.
    """
    n, shape = _check_frames(frames, neutral_index)
    if annotated is None:
        raise ParameterError("aam_tps needs landmark annotations of at least 2 frames; got none")
    landmarks, fit_residual, converged, reinit, _ = track_aam_landmarks(frames, annotated,
                                                                        **aam_params)
    warps = _tps_warps(landmarks, neutral_index, shape, grid_step, smoothing)
    return _finish(frames, neutral_index, warps, landmarks, "aam_tps", converged, reinit,
                   fit_residual, fold_region)


def _match_photometry(image: np.ndarray, reference: np.ndarray, valid: np.ndarray) -> np.ndarray:
    # Gain and offset so that image matches reference over ``valid``.
    a = image[valid]
    b = reference[valid]
    gain = b.std() / max(a.std(), 1e-6)
    return np.clip((image - a.mean()) * gain + b.mean(), 0, 255)


def _farneback(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Farneback flow from ``a`` to ``b``; at half resolution from 256 rows up.

    The residual flow is smoothed over several pixels afterwards, so the
    half-resolution field loses nothing that is kept, at a quarter of the cost.
    """
    rows, cols = a.shape[:2]
    half = rows >= 256
    if half:
        a, b = cv2.pyrDown(a), cv2.pyrDown(b)
    flow = cv2.calcOpticalFlowFarneback(a, b, None, pyr_scale=0.5, levels=3, winsize=15,
                                        iterations=3, poly_n=5, poly_sigma=1.1, flags=0)
    if not half:
        return flow
    return 2.0 * cv2.resize(flow, (cols, rows), interpolation=cv2.INTER_LINEAR)


def residual_flow(neutral: np.ndarray, registered: np.ndarray, valid: np.ndarray, *,
                  smooth_px: float = 6.0, max_px: float = 3.0) -> np.ndarray:
    """Smoothed, clamped Farneback flow from ``registered`` to ``neutral``.

    Returns
    -------
    (rows, cols, 2) float32
        Displacement (not a warp): ``neutral(p) ~ registered(p + d(p))``.
        Zero outside ``valid``; magnitudes clamped to ``max_px``.
    """
    if not valid.any():  # nothing to match: the photometry would be all NaN
        return np.zeros(valid.shape + (2,), np.float32)
    a = to_gray_u8(neutral).astype(np.float32)
    b = _match_photometry(to_gray_u8(registered).astype(np.float32), a, valid)
    # Clipped as floats: casting NaN or values past uint8 is undefined.
    b = np.clip(np.nan_to_num(b), 0.0, 255.0)
    flow = _farneback(a.astype(np.uint8), b.astype(np.uint8))
    weight = valid.astype(np.float32)
    sigma = max(smooth_px, 0.5)
    num = cv2.GaussianBlur(flow * weight[..., None], (0, 0), sigma)
    den = cv2.GaussianBlur(weight, (0, 0), sigma)
    flow = np.where(den[..., None] > 0.2, num / np.maximum(den, 1e-6)[..., None], 0.0)
    flow *= np.clip(den[..., None] / 0.5, 0, 1)  # fade out toward the region's edge
    magnitude = np.linalg.norm(flow, axis=-1, keepdims=True)
    flow *= np.minimum(1.0, max_px / np.maximum(magnitude, 1e-9))
    return flow.astype(np.float32)


def track_aam_flow(frames, neutral_index: int = 0, annotated: dict | None = None, *,
                   grid_step: int | None = None, smoothing: float = 0.0, flow_smooth_px: float = 6.0,
                   max_flow_px: float = 3.0, mask: np.ndarray | None = None,
                   fold_region: np.ndarray | None = None, **aam_params) -> TrackResult:
    """AAM + TPS, refined by a residual flow straight to the neutral frame.

    After the aam_tps warp, each frame is resampled into the neutral frame
    and a dense Farneback flow between it and the neutral frame is computed
    (after matching gain and offset), Gaussian-smoothed (``flow_smooth_px``)
    and clamped to ``max_flow_px``. The flow is never chained across frames,
    so it cannot drift. It is halved (up to 4 times, then dropped) while
    the composed warp has more folds than the TPS warp alone.

    Parameters
    ----------
    mask : (rows, cols) bool, optional
        Region of the neutral frame where the residual flow is trusted
        (default: the whole frame).
    Other parameters as :func:`track_aam_tps`.

    Returns
    -------
    TrackResult
    """
    n, shape = _check_frames(frames, neutral_index)
    if annotated is None:
        raise ParameterError("aam_flow needs landmark annotations of at least 2 frames; got none")
    landmarks, fit_residual, converged, reinit, _ = track_aam_landmarks(frames, annotated,
                                                                        **aam_params)
    warps = _tps_warps(landmarks, neutral_index, shape, grid_step, smoothing)
    grid = identity_warp(shape)
    region = np.ones(shape, bool) if mask is None else np.asarray(mask, bool)
    for i in range(n):
        if i == neutral_index:
            continue
        rows, cols = shape
        w = warps[i]
        inside = region & (w[..., 0] >= 0) & (w[..., 0] <= cols - 1) \
            & (w[..., 1] >= 0) & (w[..., 1] <= rows - 1)
        registered = resample(frames[i], w, border="replicate")
        flow = residual_flow(frames[neutral_index], registered, inside,
                             smooth_px=flow_smooth_px, max_px=max_flow_px)
        base_folds = count_folds(w)
        for _ in range(5):
            refined = compose(w, grid + flow)
            if count_folds(refined) <= base_folds:
                warps[i] = refined
                break
            flow *= 0.5
    return _finish(frames, neutral_index, warps, landmarks, "aam_flow", converged, reinit,
                   fit_residual, fold_region)


# --- neutral frame and template ---------------------------------------------

def select_neutral(images, method: str = "first", *, index: int | None = None,
                   mask: np.ndarray | None = None, landmarks: np.ndarray | None = None) -> int:
    """Choose a sequence's neutral frame.

    Parameters
    ----------
    images : sequence of (rows, cols[, channels]) arrays
        UV textures or 3D images.
    method : {"first", "index", "least_deformed"}
        ``"first"``: frame 0. ``"index"``: ``index``. ``"least_deformed"``:
        with ``landmarks`` (n_frames, n_landmarks, 2), the frame whose
        landmarks are nearest (mean Euclidean distance) to the per-landmark
        median over the sequence; otherwise the frame with the smallest mean
        absolute difference to the sequence's per-pixel median image over
        ``mask``. An AU sequence spends most of its frames near neutral
        onset/offset, so the median is close to the neutral face.

    Returns
    -------
    int
    """
    n = len(images) if landmarks is None else len(landmarks)
    if n == 0:
        raise ParameterError("select_neutral: empty sequence")
    if method == "first":
        return 0
    if method == "index":
        if index is None or not 0 <= int(index) < n:
            raise ParameterError(f"select_neutral: index must be in 0..{n - 1}, got {index}")
        return int(index)
    if method != "least_deformed":
        raise ParameterError(f"select_neutral: method must be 'first', 'index' or "
                             f"'least_deformed', got {method!r}")
    if landmarks is not None:
        landmarks = np.asarray(landmarks, np.float64)
        median = np.median(landmarks, axis=0)
        return int(np.argmin(np.linalg.norm(landmarks - median, axis=-1).mean(axis=1)))
    stack = np.stack([np.asarray(im, np.float32) for im in images])
    median = np.median(stack, axis=0)
    diff = np.abs(stack - median)
    if diff.ndim == 4:
        diff = diff.mean(axis=-1)
    if mask is not None:
        diff = diff[:, np.asarray(mask, bool)]
    return int(np.argmin(diff.reshape(n, -1).mean(axis=1)))


def register_to_template(neutral_landmarks: np.ndarray, template_landmarks: np.ndarray,
                         shape: tuple[int, int], *, grid_step: int | None = None,
                         smoothing: float = 0.0) -> np.ndarray:
    """Step 3: the global warp of a sequence's neutral frame to the template.

    Parameters
    ----------
    neutral_landmarks : (n_landmarks, 2) px in the sequence's neutral frame
    template_landmarks : (n_landmarks, 2) px in the template
    shape : (rows, cols) of the template's UV space

    Returns
    -------
    (rows, cols, 2) float32
        Over the template's pixels, positions in the neutral frame.
    """
    neutral_landmarks = _check_landmarks(neutral_landmarks, "neutral_landmarks")
    template_landmarks = _check_landmarks(template_landmarks, "template_landmarks")
    return dense_tps_warp(template_landmarks, neutral_landmarks, shape,
                          grid_step=grid_step, smoothing=smoothing)


def chain_to_template(frame_warps: np.ndarray, template_warp: np.ndarray) -> np.ndarray:
    """Compose per-frame warps (frame -> neutral) with the neutral -> template warp.

    Returns
    -------
    (n_frames, rows_t, cols_t, 2) float32
        Warps of every frame into the template's UV space.
    """
    return np.stack([compose(w, template_warp) for w in frame_warps])
