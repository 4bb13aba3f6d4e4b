"""Dense pyramidal Lucas-Kanade flow and the paper's concatenated flow.

:func:`dense_lk` tracks a regular grid of points (every ``step`` px) with
OpenCV's pyramidal LK (``calcOpticalFlowPyrLK``, Bouguet's implementation),
fills untrackable points from their neighbours (normalised convolution),
smooths the field and interpolates it bilinearly to every pixel.
:func:`concatenated_flow` is the paper's "Optical Flow" method (Section
4.2): flow between consecutive frames, smoothed in space and time, and
chained from each frame back to the neutral frame. Chaining accumulates
error, which is the drift of the paper's Figure 3.
"""
from __future__ import annotations

import cv2
import numpy as np

from ..errors import ParameterError
from .warp import compose, identity_warp, invert_warp


def to_gray_u8(image: np.ndarray) -> np.ndarray:
    """Grey-level uint8 version of an image for OpenCV's LK.

    Parameters
    ----------
    image : (rows, cols[, 3]) uint8, or float in [0, 1]

    Returns
    -------
    (rows, cols) uint8
    """
    image = np.asarray(image)
    if image.ndim == 3:
        if image.shape[2] == 1:
            image = image[..., 0]
        elif image.shape[2] == 3:
            image = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
        else:
            raise ParameterError(f"image: expected 1 or 3 channels, got shape {image.shape}")
    elif image.ndim != 2:
        raise ParameterError(f"image: expected (rows, cols[, 3]), got shape {image.shape}")
    if image.dtype == np.uint8:
        return np.ascontiguousarray(image)
    if np.issubdtype(image.dtype, np.floating):
        # NaN to 0 before the cast: clip keeps NaN, and its uint8 cast is undefined.
        return np.clip(np.round(np.nan_to_num(image * 255.0)), 0, 255).astype(np.uint8)
    return np.clip(image, 0, 255).astype(np.uint8)


def _grid_nodes(length: int, step: int) -> np.ndarray:
    # Nodes at (k + 0.5) step - 0.5 so that cv2.resize by the integer factor
    # ``step`` (INTER_LINEAR) puts them back exactly where they were.
    return (np.arange(max(int(np.ceil(length / step)), 1)) + 0.5) * step - 0.5


def _fill_and_smooth(values: np.ndarray, valid: np.ndarray, sigma_nodes: float) -> np.ndarray:
    # Normalised convolution: a Gaussian-weighted mean over valid nodes only,
    # which both fills lost points and smooths (local averaging).
    weights = valid.astype(np.float32)
    sigma = max(float(sigma_nodes), 0.5)
    num = cv2.GaussianBlur(values * weights[..., None], (0, 0), sigma,
                           borderType=cv2.BORDER_REPLICATE)
    den = cv2.GaussianBlur(weights, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
    out = np.zeros_like(values)
    ok = den > 1e-3
    out[ok] = num[ok] / den[ok][:, None]
    return out


def track_points(reference: np.ndarray, moving: np.ndarray, points_px: np.ndarray, *,
                 window: int = 15, levels: int = 3, min_eigenvalue: float = 1e-4,
                 iterations: int = 30, epsilon: float = 0.01,
                 initial_px: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Track sparse points from ``reference`` to ``moving`` with pyramidal LK.

    Parameters
    ----------
    reference, moving : (rows, cols[, 3]) images
    points_px : (n, 2) float ``(x, y)`` px in ``reference``
    window : int
        LK window side in px (at every pyramid level).
    levels : int
        Pyramid levels (1 = no pyramid).
    min_eigenvalue : float
        Points whose structure tensor's smaller eigenvalue (OpenCV's
        normalised measure) is below this are reported lost.
    initial_px : (n, 2) float, optional
        Starting guesses in ``moving`` (default: the same positions).

    Returns
    -------
    positions : (n, 2) float32
        Positions in ``moving`` (the start position where lost).
    found : (n,) bool
    """
    if window < 3 or levels < 1:
        raise ParameterError(f"window must be >= 3 and levels >= 1, got {window}, {levels}")
    a, b = to_gray_u8(reference), to_gray_u8(moving)
    points = np.ascontiguousarray(points_px, dtype=np.float32).reshape(-1, 1, 2)
    if points.shape[0] == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    flags = cv2.OPTFLOW_LK_GET_MIN_EIGENVALS
    guess = None
    if initial_px is not None:
        guess = np.ascontiguousarray(initial_px, dtype=np.float32).reshape(-1, 1, 2).copy()
        flags |= cv2.OPTFLOW_USE_INITIAL_FLOW
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, int(iterations), float(epsilon))
    moved, status, _ = cv2.calcOpticalFlowPyrLK(
        a, b, points, guess, winSize=(int(window), int(window)), maxLevel=int(levels) - 1,
        criteria=criteria, flags=flags, minEigThreshold=float(min_eigenvalue))
    found = status.reshape(-1).astype(bool)
    moved = moved.reshape(-1, 2)
    rows, cols = a.shape
    found &= np.all(np.isfinite(moved), axis=1)
    found &= ((moved[:, 0] >= -0.5) & (moved[:, 0] <= cols - 0.5)
              & (moved[:, 1] >= -0.5) & (moved[:, 1] <= rows - 0.5))
    moved = np.where(found[:, None], moved, points.reshape(-1, 2))
    return moved.astype(np.float32), found


def _covered_windows(mask: np.ndarray | None, window: int) -> np.ndarray | None:
    # Pixels whose whole LK window lies on the scan: a window that overlaps a
    # hole or the background tracks the hole's edge, not the skin.
    if mask is None:
        return None
    size = 2 * (int(window) // 2) + 1
    kernel = np.ones((size, size), np.uint8)
    return cv2.erode(np.asarray(mask, np.uint8), kernel, borderValue=0).astype(bool)


def _at(mask: np.ndarray, points: np.ndarray) -> np.ndarray:
    rows, cols = mask.shape
    # Clipped as floats, then cast (a cast of a huge float is undefined).
    x = np.clip(np.round(points[:, 0]), 0, cols - 1).astype(int)
    y = np.clip(np.round(points[:, 1]), 0, rows - 1).astype(int)
    return mask[y, x]


def _reject_outliers(displacement: np.ndarray, valid: np.ndarray, sigma_nodes: float,
                     k: float) -> np.ndarray:
    """Valid nodes whose displacement agrees with its neighbours' (robust
    rejection: off the local weighted mean by at most ``k`` times the median
    such deviation, and never less than 0.5 px)."""
    if valid.sum() < 4:
        return valid
    local = _fill_and_smooth(displacement, valid, max(2.0 * sigma_nodes, 1.5))
    off = np.linalg.norm(displacement - local, axis=-1)
    limit = max(k * float(np.median(off[valid])), 0.5)
    return valid & (off <= limit)


def dense_lk(reference: np.ndarray, moving: np.ndarray, *, step: int = 4, window: int = 15,
             levels: int = 3, smooth_px: float = 4.0,
             min_eigenvalue: float = 1e-4, reference_mask: np.ndarray | None = None,
             moving_mask: np.ndarray | None = None, fb_max_px: float | None = None,
             robust_k: float | None = None) -> np.ndarray:
    """Dense pyramidal Lucas-Kanade flow as a warp from ``moving`` to ``reference``.

    Parameters
    ----------
    reference, moving : (rows, cols[, 3]) images of the same shape
    step : int
        Spacing in px of the tracked grid.
    window : int
        LK window side in px.
    levels : int
        Pyramid levels.
    smooth_px : float
        Standard deviation in px of the Gaussian local averaging of the
        field (spatial smoothing); also the fill radius for lost points.
    min_eigenvalue : float
        See :func:`track_points`.
    reference_mask, moving_mask : (rows, cols) bool, optional
        Scan coverage of each frame. A grid point is tracked only where its
        whole LK window is covered in ``reference``, and kept only if it
        lands where the whole window is covered in ``moving``; holes and the
        background are never tracked.
    fb_max_px : float, optional
        Forward-backward check: a point tracked back from ``moving`` must
        return within this many px of where it started.
    robust_k : float, optional
        Robust rejection: drop points whose displacement is more than
        ``robust_k`` times the median deviation off their neighbours' mean.

    Rejected points are filled from their neighbours (normalised
    convolution) like untrackable ones.

    Returns
    -------
    (rows, cols, 2) float32
        Over ``reference``'s pixels, the positions in ``moving`` of the same
        scene point: ``resample(moving, warp)`` looks like ``reference``.
    """
    reference = np.asarray(reference)
    moving = np.asarray(moving)
    if reference.shape[:2] != moving.shape[:2]:
        raise ParameterError(f"reference {reference.shape} and moving {moving.shape} "
                             "differ in size")
    if step < 1:
        raise ParameterError(f"step must be >= 1, got {step}")
    rows, cols = reference.shape[:2]
    xs, ys = _grid_nodes(cols, step), _grid_nodes(rows, step)
    gx, gy = np.meshgrid(xs, ys)
    nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)
    # Nodes past the far edge (when step does not divide the size) are
    # clamped for tracking; their displacement is still meaningful.
    tracked = np.stack([np.clip(nodes[:, 0], 0, cols - 1), np.clip(nodes[:, 1], 0, rows - 1)], 1)
    moved, found = track_points(reference, moving, tracked, window=window, levels=levels,
                                min_eigenvalue=min_eigenvalue)
    ref_ok = _covered_windows(reference_mask, window)
    mov_ok = _covered_windows(moving_mask, window)
    if ref_ok is not None:
        found &= _at(ref_ok, tracked)
    if mov_ok is not None:
        found &= _at(mov_ok, moved)
    if fb_max_px is not None:
        back, found_back = track_points(moving, reference, moved, window=window, levels=levels,
                                        min_eigenvalue=min_eigenvalue)
        found &= found_back & (np.linalg.norm(back - tracked, axis=1) <= fb_max_px)
    displacement = (moved - tracked).reshape(len(ys), len(xs), 2).astype(np.float32)
    valid = found.reshape(len(ys), len(xs))
    if robust_k is not None:
        valid = _reject_outliers(displacement, valid, smooth_px / step, robust_k)
    displacement = _fill_and_smooth(displacement, valid, smooth_px / step)
    fine = cv2.resize(displacement, (len(xs) * step, len(ys) * step),
                      interpolation=cv2.INTER_LINEAR)[:rows, :cols]
    return identity_warp((rows, cols)) + fine


def _temporal_smooth(displacements: list[np.ndarray], radius: int) -> list[np.ndarray]:
    # Triangular weights over neighbouring pairs (renormalised at the ends).
    if radius <= 0 or len(displacements) < 2:
        return displacements
    stack = np.stack(displacements)
    weights = np.array([radius + 1 - abs(k) for k in range(-radius, radius + 1)], np.float64)
    out = []
    for i in range(len(stack)):
        lo, hi = max(0, i - radius), min(len(stack), i + radius + 1)
        w = weights[lo - i + radius:hi - i + radius]
        out.append(np.tensordot(w / w.sum(), stack[lo:hi], axes=1).astype(np.float32))
    return out


def pairwise_flows(frames, neutral_index: int, *, step: int = 4, window: int = 15,
                   levels: int = 3, smooth_px: float = 4.0, temporal_radius: int = 1,
                   min_eigenvalue: float = 1e-4, masks=None, fb_max_px: float | None = None,
                   robust_k: float | None = None) -> list[np.ndarray | None]:
    """Flow between consecutive frames, each pointing toward the neutral frame.

    ``masks`` (one coverage mask per frame), ``fb_max_px`` and ``robust_k``
    are :func:`dense_lk`'s.

    Returns
    -------
    list of (rows, cols, 2) float32 or None
        Entry ``i`` is the warp from frame ``i`` to its neighbour one step
        nearer the neutral frame (``i - 1`` after it, ``i + 1`` before it),
        temporally smoothed by triangular averaging of the displacements of
        up to ``temporal_radius`` neighbouring pairs on the same side;
        ``None`` at the neutral frame.
    """
    n = len(frames)
    if not 0 <= neutral_index < n:
        raise ParameterError(f"neutral_index {neutral_index} outside 0..{n - 1}")
    kwargs = dict(step=step, window=window, levels=levels, smooth_px=smooth_px,
                  min_eigenvalue=min_eigenvalue)
    shape = np.asarray(frames[0]).shape[:2]
    grid = identity_warp(shape)
    out: list[np.ndarray | None] = [None] * n
    for side in (range(neutral_index + 1, n), range(neutral_index - 1, -1, -1)):
        indices = list(side)
        displacements = []
        for i in indices:
            nearer = i - 1 if i > neutral_index else i + 1
            coverage = {} if masks is None else dict(reference_mask=masks[nearer],
                                                     moving_mask=masks[i])
            displacements.append(dense_lk(frames[nearer], frames[i], fb_max_px=fb_max_px,
                                          robust_k=robust_k, **coverage, **kwargs) - grid)
        for i, d in zip(indices, _temporal_smooth(displacements, int(temporal_radius))):
            out[i] = grid + d
    return out


def concatenated_flow(frames, neutral_index: int, *, step: int = 4, window: int = 15,
                      levels: int = 3, smooth_px: float = 4.0, temporal_radius: int = 1,
                      min_eigenvalue: float = 1e-4,
                      pairs: list | None = None) -> np.ndarray:
    """The paper's concatenated LK flow from every frame to the neutral frame.

    Parameters
    ----------
    frames : sequence of (rows, cols[, 3]) images
    neutral_index : int
    step, window, levels, smooth_px, min_eigenvalue
        See :func:`dense_lk`.
    temporal_radius : int
        See :func:`pairwise_flows`.
    pairs : list, optional
        Precomputed :func:`pairwise_flows` output.

    Returns
    -------
    (n_frames, rows, cols, 2) float32
        Warp of each frame to the neutral frame; identity at the neutral.

    Notes
    -----
    The paper "sums" the flow between the frames; summing displacements
    defined on different frames' grids is only right for tiny motion, so
    the fields are composed (each pair's field is resampled at the
    positions reached so far), which is the exact version of that sum.
    """
    if pairs is None:
        pairs = pairwise_flows(frames, neutral_index, step=step, window=window,
                               levels=levels, smooth_px=smooth_px,
                               temporal_radius=temporal_radius,
                               min_eigenvalue=min_eigenvalue)
    n = len(frames)
    shape = np.asarray(frames[0]).shape[:2]
    warps = np.empty((n,) + tuple(shape) + (2,), np.float32)
    warps[neutral_index] = identity_warp(shape)
    for i in range(neutral_index + 1, n):
        warps[i] = compose(pairs[i], warps[i - 1])
    for i in range(neutral_index - 1, -1, -1):
        warps[i] = compose(pairs[i], warps[i + 1])
    return warps


def sample_warp(warp: np.ndarray, points_px: np.ndarray) -> np.ndarray:
    """Where a warp takes points: bilinear ``warp(p)`` for ``(n, 2)`` px ``p``.

    Outside the grid the warp's edge displacement is kept (a point past the
    edge moves as the nearest edge pixel does).
    """
    pts = np.asarray(points_px, np.float32)
    warp = np.asarray(warp, np.float32)
    out = cv2.remap(warp, pts[None, :, 0], pts[None, :, 1], cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)[0]
    edge = identity_warp(warp.shape[:2])
    base = cv2.remap(edge, pts[None, :, 0], pts[None, :, 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)[0]
    return out + (pts - base)


def follow_points(pairs: list, neutral_index: int, points_px: np.ndarray,
                  points_index: int = 0) -> np.ndarray:
    """Carry points through a sequence along :func:`pairwise_flows`.

    Parameters
    ----------
    pairs : list from :func:`pairwise_flows`
    neutral_index : int
    points_px : (n, 2) float
        Positions in frame ``points_index``.
    points_index : int

    Returns
    -------
    (n_frames, n, 2) float32
        Positions in every frame. Pair fields point toward the neutral
        frame, so moving away from it samples them directly and moving
        toward it uses their inverse (:func:`invert_warp`).
    """
    n = len(pairs)
    positions = np.empty((n,) + np.shape(points_px), np.float32)
    positions[points_index] = points_px
    sample = sample_warp

    # Walk from points_index to the neutral frame (inverse fields) ...
    step = 1 if neutral_index > points_index else -1
    for i in range(points_index, neutral_index, step):
        positions[i + step] = sample(invert_warp(pairs[i]), positions[i])
    # ... then outward from the neutral frame in both directions.
    for i in range(max(neutral_index, points_index) + 1, n):
        positions[i] = sample(pairs[i], positions[i - 1])
    for i in range(min(neutral_index, points_index) - 1, -1, -1):
        positions[i] = sample(pairs[i], positions[i + 1])
    return positions
