"""Thin-plate splines (Bookstein 1989) and fast dense TPS warp fields.

The spline maps source points ``p`` to ``f(p) = A [1, x, y] + sum_i w_i
U(|p - c_i|)`` with the kernel ``U(r) = r^2 log r^2``; fitting solves the
``(n + 3)`` linear system of Bookstein's paper in float64. Coordinates are
centred and scaled to unit RMS radius before fitting (the interpolant is
invariant to this, see Notes of :func:`fit_tps`), which keeps the system well
conditioned at image sizes of 1000+ px.

:func:`dense_tps_warp` evaluates the exact spline only on a coarse grid
(every ``grid_step`` px) and interpolates the *non-affine* part with
separable Catmull-Rom cubics; the affine part is added exactly at every
pixel. Its
error against the exact spline is measured in ``schemas/registration.md``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.spatial.distance import cdist

from ..errors import ParameterError

# Rows of the evaluation matrix per chunk (bounds memory at ~ chunk * n * 8 B).
_CHUNK = 16384


@dataclass(frozen=True)
class TpsModel:
    """A fitted thin-plate spline from source to destination ``(x, y)`` px.

    Attributes
    ----------
    control_px : (n, 2) float64
        Source control points.
    weights : (n, 2) float64
        Kernel weights, in normalised coordinates.
    affine : (3, 2) float64
        Affine part in normalised coordinates: rows for 1, x, y.
    centre_px : (2,) float64
    scale_px : float
        Normalisation ``q = (p - centre_px) / scale_px`` of source and
        destination points.
    smoothing : float
    """

    control_px: np.ndarray
    weights: np.ndarray
    affine: np.ndarray
    centre_px: np.ndarray
    scale_px: float
    smoothing: float = 0.0


def _kernel(r2: np.ndarray) -> np.ndarray:
    # U = r^2 log r^2, with U(0) = 0 (its limit).
    with np.errstate(divide="ignore", invalid="ignore"):
        out = r2 * np.log(r2)
    out[r2 <= 0.0] = 0.0
    return out


def _check_points(points, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 2:
        raise ParameterError(f"{name}: expected (n, 2) (x, y) points, got shape {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ParameterError(f"{name}: points must be finite")
    return points


def fit_tps(src_pts: np.ndarray, dst_pts: np.ndarray, smoothing: float = 0.0) -> TpsModel:
    """Fit the thin-plate spline taking ``src_pts`` to ``dst_pts``.

    Parameters
    ----------
    src_pts, dst_pts : (n, 2) float
        Corresponding ``(x, y)`` px, ``n >= 3`` and not all collinear.
    smoothing : float
        Non-negative regulariser ``lambda`` added to the kernel diagonal
        (in the normalised coordinates: points scaled to unit RMS radius);
        0 interpolates exactly, larger values trade fidelity at the control
        points for lower bending energy.

    Returns
    -------
    TpsModel

    Notes
    -----
    For ``s > 0``, ``U(s r) = s^2 U(r) + s^2 log(s^2) r^2``; the extra
    ``r^2`` term sums to an affine function because the weights satisfy
    ``sum w = 0`` and ``sum w c = 0``, so normalising coordinates changes
    no interpolated value (with ``smoothing=0``).
    """
    src = _check_points(src_pts, "src_pts")
    dst = _check_points(dst_pts, "dst_pts")
    if src.shape != dst.shape:
        raise ParameterError(f"src_pts {src.shape} and dst_pts {dst.shape} differ in shape")
    n = src.shape[0]
    if n < 3:
        raise ParameterError(f"a thin-plate spline needs at least 3 control points, got {n}")
    if smoothing < 0:
        raise ParameterError(f"smoothing must be >= 0, got {smoothing}")
    centre = src.mean(axis=0)
    scale = float(np.sqrt(np.mean(np.sum((src - centre) ** 2, axis=1))))
    if scale <= 0:
        raise ParameterError("src_pts are all the same point")
    q_src = (src - centre) / scale
    q_dst = (dst - centre) / scale
    system = np.zeros((n + 3, n + 3))
    system[:n, :n] = _kernel(cdist(q_src, q_src, "sqeuclidean")) + smoothing * np.eye(n)
    system[:n, n] = 1.0
    system[:n, n + 1:] = q_src
    system[n, :n] = 1.0
    system[n + 1:, :n] = q_src.T
    rhs = np.zeros((n + 3, 2))
    rhs[:n] = q_dst
    try:
        solution = scipy.linalg.solve(system, rhs, assume_a="sym")
    except (np.linalg.LinAlgError, scipy.linalg.LinAlgError) as error:
        raise ParameterError(f"thin-plate spline system is singular ({error}); "
                             "are the control points collinear or duplicated?") from None
    if not np.all(np.isfinite(solution)):
        raise ParameterError("thin-plate spline system is singular: control points "
                             "collinear or duplicated")
    return TpsModel(control_px=src, weights=solution[:n], affine=solution[n:],
                    centre_px=centre, scale_px=scale, smoothing=float(smoothing))


def _normalise(model: TpsModel, points: np.ndarray) -> np.ndarray:
    return (points - model.centre_px) / model.scale_px


def evaluate_affine(model: TpsModel, points: np.ndarray) -> np.ndarray:
    """The affine part of the spline at ``points`` ((m, 2) px -> (m, 2) px)."""
    q = _normalise(model, _check_points(points, "points"))
    out = model.affine[0] + q @ model.affine[1:]
    return out * model.scale_px + model.centre_px


def evaluate_bending(model: TpsModel, points: np.ndarray) -> np.ndarray:
    """The non-affine (kernel) part of the spline at ``points``, in px."""
    q = _normalise(model, _check_points(points, "points"))
    q_control = _normalise(model, model.control_px)
    out = np.empty_like(q)
    for start in range(0, q.shape[0], _CHUNK):
        block = q[start:start + _CHUNK]
        out[start:start + _CHUNK] = _kernel(cdist(block, q_control, "sqeuclidean")) @ model.weights
    return out * model.scale_px


def evaluate_tps(model: TpsModel, points: np.ndarray) -> np.ndarray:
    """Evaluate the exact spline.

    Parameters
    ----------
    model : TpsModel
    points : (m, 2) float
        Source ``(x, y)`` px.

    Returns
    -------
    (m, 2) float64
        Destination ``(x, y)`` px.
    """
    return evaluate_affine(model, points) + evaluate_bending(model, points)


def _dense_affine(model: TpsModel, rows: int, cols: int) -> np.ndarray:
    # The affine part is separable in x and y: out = origin + x * col_axis +
    # y * row_axis, built by broadcasting (float32 keeps ~1e-4 px at 1280).
    origin = evaluate_affine(model, np.zeros((1, 2)))[0]
    col_axis = evaluate_affine(model, np.array([[1.0, 0.0]]))[0] - origin
    row_axis = evaluate_affine(model, np.array([[0.0, 1.0]]))[0] - origin
    out = np.empty((rows, cols, 2), dtype=np.float32)
    x = np.arange(cols, dtype=np.float64)
    y = np.arange(rows, dtype=np.float64)
    for k in range(2):
        out[..., k] = (origin[k] + y[:, None] * row_axis[k]) + (x * col_axis[k])[None, :]
    return out


def _grid_nodes(length: int, step: int, pad: int) -> np.ndarray:
    # Nodes every ``step`` px, offset so that they tile the image
    # symmetrically, with ``pad`` extra nodes each side so that the cubic
    # stencil stays inside the grid at the image edge.
    n_inner = max(int(np.ceil(length / step)), 1)
    k = np.arange(-pad, n_inner + pad)
    return (k + 0.5) * step - 0.5


def _upsample_matrix(length: int, nodes: np.ndarray, step: int, cubic: bool) -> np.ndarray:
    """(length, n_nodes) interpolation weights from grid nodes to every pixel.

    Catmull-Rom (Keys a = -0.5) reproduces quadratics, so the error falls
    as step^3; OpenCV's bicubic ``resize`` uses a = -0.75, which is only
    first-order accurate and was measured at 0.1 px error per 8 px step.
    """
    u = (np.arange(length) - nodes[0]) / step
    base = np.floor(u).astype(int)
    t = u - base
    out = np.zeros((length, nodes.size), dtype=np.float32)
    rows = np.arange(length)
    if cubic:
        t2, t3 = t * t, t * t * t
        weights = (0.5 * (-t3 + 2 * t2 - t), 0.5 * (3 * t3 - 5 * t2 + 2),
                   0.5 * (-3 * t3 + 4 * t2 + t), 0.5 * (t3 - t2))
        offsets = (-1, 0, 1, 2)
    else:
        weights, offsets = (1 - t, t), (0, 1)
    for offset, weight in zip(offsets, weights):
        np.add.at(out, (rows, base + offset), weight)
    return out


def default_grid_step(shape: tuple[int, int]) -> int:
    """Grid spacing that keeps the grid error under the documented bound.

    Facial deformation scales with the UV map, so the spacing does too:
    ``min(rows, cols) // 64`` clipped to 2..8 (2 at 128x160, 4 at 256x320,
    8 at 512x640 and above).
    """
    return int(np.clip(min(int(shape[0]), int(shape[1])) // 64, 2, 8))


def dense_tps_warp(src_pts: np.ndarray, dst_pts: np.ndarray, shape: tuple[int, int], *,
                   grid_step: int | None = None, smoothing: float = 0.0,
                   interpolation: str = "cubic", exact_at_controls: bool = True) -> np.ndarray:
    """Dense warp field of the spline from ``src_pts`` to ``dst_pts``.

    Parameters
    ----------
    src_pts : (n, 2) float
        Control points in the output grid's space (e.g. the neutral frame).
    dst_pts : (n, 2) float
        The same points in the image to be sampled (e.g. frame t).
    shape : (rows, cols)
        Output grid.
    grid_step : int, optional
        Spacing in px of the coarse grid where the spline is evaluated
        exactly; 1 evaluates every pixel exactly (slow). Default
        :func:`default_grid_step`.
    smoothing : float
        See :func:`fit_tps`.
    interpolation : {"cubic", "linear"}
        How the non-affine part is interpolated between grid nodes.
    exact_at_controls : bool
        Also evaluate the exact spline at the 2x2 pixels around every
        source control point, so that the field interpolated bilinearly at
        a control point is the exact spline's bilinear interpolant there
        (the kernel's log singularity makes the grid error largest next to
        control points). Costs ``4 n^2`` kernel evaluations.

    Returns
    -------
    (rows, cols, 2) float32
        ``warp[r, c]`` = spline image of ``(c, r)``; so
        ``resample(image_dst, warp)`` brings the destination image into the
        source frame. A warp from frame t to the neutral frame is
        ``dense_tps_warp(neutral_landmarks, frame_t_landmarks, shape)``.
    """
    rows, cols = int(shape[0]), int(shape[1])
    if rows < 1 or cols < 1:
        raise ParameterError(f"shape must be positive, got {shape}")
    if grid_step is None:
        grid_step = default_grid_step((rows, cols))
    grid_step = int(grid_step)
    if grid_step < 1:
        raise ParameterError(f"grid_step must be >= 1, got {grid_step}")
    if interpolation not in ("cubic", "linear"):
        raise ParameterError(f"interpolation must be 'cubic' or 'linear', got {interpolation!r}")
    model = fit_tps(src_pts, dst_pts, smoothing=smoothing)
    affine = _dense_affine(model, rows, cols)
    if grid_step == 1:
        y, x = np.mgrid[0:rows, 0:cols]
        pixels = np.stack([x.ravel(), y.ravel()], axis=1).astype(np.float64)
        return affine + evaluate_bending(model, pixels).reshape(rows, cols, 2).astype(np.float32)
    pad = 2
    xs = _grid_nodes(cols, grid_step, pad)
    ys = _grid_nodes(rows, grid_step, pad)
    gx, gy = np.meshgrid(xs, ys)
    nodes = np.stack([gx.ravel(), gy.ravel()], axis=1)
    coarse = evaluate_bending(model, nodes).reshape(len(ys), len(xs), 2).astype(np.float32)
    cubic = interpolation == "cubic"
    along_rows = _upsample_matrix(rows, ys, grid_step, cubic)
    along_cols = _upsample_matrix(cols, xs, grid_step, cubic)
    # Separable upsampling as two small matrix products per component.
    bending = np.stack([along_rows @ coarse[..., k] @ along_cols.T for k in range(2)], axis=-1)
    if exact_at_controls:
        # Clipped as floats first: a control point far off the image must
        # not reach an undefined cast; -2 and max + 1 stay outside.
        corners = np.floor(np.clip(model.control_px, -2.0, max(rows, cols) + 1.0)).astype(np.int64)
        near = (corners[:, None, :] + np.array([[0, 0], [1, 0], [0, 1], [1, 1]])).reshape(-1, 2)
        inside = ((near[:, 0] >= 0) & (near[:, 0] < cols)
                  & (near[:, 1] >= 0) & (near[:, 1] < rows))
        near = np.unique(near[inside], axis=0)
        bending[near[:, 1], near[:, 0]] = evaluate_bending(model, near.astype(np.float64))
    affine += bending
    return affine
