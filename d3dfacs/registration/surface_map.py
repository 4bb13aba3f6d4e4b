"""UV warps induced by 3D correspondences between two 3D images.

Step 3 puts a sequence's neutral frame into the template's UV frame. When
the two were captured in different head poses, or are different people, the
cylindrical UV maps do not differ by a smooth 2D warp that 47 landmarks pin
down: a head turned by 15 degrees shifts and shears the unwrap non-linearly,
most of all outside the landmarks' hull. This module works in 3D instead:
given, for every template pixel, the 3D point of the *other* surface it
corresponds to (after a rigid alignment, or a non-rigid registration), it
finds the pixel of the other 3D image that shows that point, which is a UV
warp in the convention of :mod:`.warp` (over the template's pixels, ``(x, y)``
positions in the other image).

3D images are ``(rows, cols, 3)`` mm with a ``(rows, cols)`` coverage mask
(:mod:`d3dfacs.geometry.image3d`); pixel ``[row, col]`` is centred at
``(x, y) = (col, row)``.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ParameterError
from ..geometry.image3d import sample_image3d


def lift_points(image3d: np.ndarray, mask: np.ndarray, points_px: np.ndarray) -> np.ndarray:
    """The 3D points (mm) a 3D image shows at sub-pixel positions.

    Parameters
    ----------
    image3d : (rows, cols, 3) float, mm
    mask : (rows, cols) bool
    points_px : (n, 2) float, ``(x, y)`` px

    Returns
    -------
    (n, 3) float64 mm; NaN where no neighbouring pixel is covered.
    """
    return sample_image3d(image3d, mask, points_px)[0]


def _jacobian(image3d: np.ndarray, mask: np.ndarray, rows: np.ndarray, cols: np.ndarray):
    """dX/dx and dX/dy (mm/px) at pixels, by central differences where both
    neighbours are covered, one-sided otherwise, 0 where neither is."""
    h, w = mask.shape

    def diff(dr, dc):
        r1, c1 = np.clip(rows + dr, 0, h - 1), np.clip(cols + dc, 0, w - 1)
        r0, c0 = np.clip(rows - dr, 0, h - 1), np.clip(cols - dc, 0, w - 1)
        ok1, ok0 = mask[r1, c1], mask[r0, c0]
        centre = image3d[rows, cols].astype(np.float64)
        ahead = np.where(ok1[:, None], image3d[r1, c1], centre)
        behind = np.where(ok0[:, None], image3d[r0, c0], centre)
        span = ok1.astype(np.float64) + ok0.astype(np.float64)
        return (ahead - behind) / np.maximum(span, 1.0)[:, None]

    return diff(0, 1), diff(1, 0)


def closest_pixels(points_mm: np.ndarray, image3d: np.ndarray, mask: np.ndarray, *,
                   max_distance_mm: float = np.inf, refine_steps: int = 2):
    """The sub-pixel position of a 3D image nearest each 3D point.

    The nearest covered pixel (a k-d tree over the covered pixels' points),
    then Gauss-Newton steps on the image's local linearisation
    ``X(p + d) ~ X(p) + J d``, each clipped to one pixel, so that the position
    is not limited to the pixel lattice (at 1024x1280 a pixel is ~0.3 mm of
    skin; at the tests' 256x320, ~1.2 mm).

    Parameters
    ----------
    points_mm : (n, 3) float, mm, in the image's frame
    image3d : (rows, cols, 3) float, mm
    mask : (rows, cols) bool
    max_distance_mm : float
        Points farther than this from every covered pixel get NaN.
    refine_steps : int

    Returns
    -------
    px : (n, 2) float64, ``(x, y)``; NaN where rejected
    distance_mm : (n,) float64, from each point to the image's surface there
    """
    points_mm = np.asarray(points_mm, np.float64)
    if points_mm.ndim != 2 or points_mm.shape[1] != 3:
        raise ParameterError(f"points_mm: expected (n, 3), got {points_mm.shape}")
    rows, cols = np.nonzero(mask)
    if rows.size == 0:
        raise ParameterError("closest_pixels: the 3D image covers no pixel")
    tree = cKDTree(image3d[rows, cols].astype(np.float64))
    finite = np.all(np.isfinite(points_mm), axis=1)
    distance = np.full(len(points_mm), np.inf)
    nearest = np.zeros(len(points_mm), np.int64)
    distance[finite], nearest[finite] = tree.query(points_mm[finite])
    px = np.stack([cols[nearest], rows[nearest]], axis=1).astype(np.float64)
    for _ in range(refine_steps):
        r = np.clip(np.rint(px[:, 1]).astype(np.int64), 0, mask.shape[0] - 1)
        c = np.clip(np.rint(px[:, 0]).astype(np.int64), 0, mask.shape[1] - 1)
        at, _ = sample_image3d(image3d, mask, px)
        jx, jy = _jacobian(image3d, mask, r, c)
        j = np.stack([jx, jy], axis=2)                        # (n, 3, 2)
        jtj = np.einsum("nki,nkj->nij", j, j) + 1e-9 * np.eye(2)
        residual = np.nan_to_num(points_mm - at)
        step = np.linalg.solve(jtj, np.einsum("nki,nk->ni", j, residual)[..., None])[..., 0]
        px += np.clip(step, -1.0, 1.0)
    at, weight = sample_image3d(image3d, mask, px)
    distance = np.where(weight > 0, np.linalg.norm(points_mm - at, axis=1), distance)
    px[~finite | (distance > max_distance_mm)] = np.nan
    return px, distance


def correspondence_warp(points_mm: np.ndarray, valid: np.ndarray, image3d: np.ndarray,
                        mask: np.ndarray, fallback: np.ndarray, *,
                        max_distance_mm: float = 5.0) -> np.ndarray:
    """A UV warp from per-pixel 3D correspondences.

    Parameters
    ----------
    points_mm : (rows_t, cols_t, 3) float, mm
        For each template pixel, the corresponding point of the other
        surface, in the other 3D image's frame.
    valid : (rows_t, cols_t) bool
        Template pixels whose correspondence is known (covered, registered).
    image3d, mask : the other surface's 3D image and coverage
    fallback : (rows_t, cols_t, 2) float
        The warp used where no correspondence is found (a landmark TPS, say):
        outside ``valid``, or where the point is farther than
        ``max_distance_mm`` from the other surface (a hole in it).

    Returns
    -------
    (rows_t, cols_t, 2) float32 warp: template pixels -> ``(x, y)`` in the
    other image.
    """
    warp = np.array(fallback, np.float32, copy=True)
    if warp.shape[:2] != valid.shape or points_mm.shape[:2] != valid.shape:
        raise ParameterError(f"correspondence_warp: shapes {points_mm.shape}, {valid.shape}, "
                             f"{warp.shape} disagree")
    where = np.nonzero(valid)
    px, _ = closest_pixels(points_mm[where], image3d, mask, max_distance_mm=max_distance_mm)
    found = np.all(np.isfinite(px), axis=1)
    warp[where[0][found], where[1][found]] = px[found]
    return warp


def rigid_warp(template_image3d: np.ndarray, template_mask: np.ndarray, image3d: np.ndarray,
               mask: np.ndarray, rotation: np.ndarray, translation: np.ndarray,
               fallback: np.ndarray, *, max_distance_mm: float = 5.0) -> np.ndarray:
    """The UV warp of a rigid motion between two 3D images of one surface.

    ``rotation`` and ``translation`` take the *other* image's points into the
    template's frame (``x_T = x @ R.T + t``); each template pixel's point is
    taken back (``x = (x_T - t) @ R``) and found in the other image.

    Returns
    -------
    (rows_t, cols_t, 2) float32 warp (see :func:`correspondence_warp`).
    """
    points = (template_image3d.astype(np.float64) - np.asarray(translation)) @ np.asarray(rotation)
    return correspondence_warp(points, template_mask, image3d, mask, fallback,
                               max_distance_mm=max_distance_mm)
