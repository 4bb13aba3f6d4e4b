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


def image_mesh(image3d: np.ndarray, mask: np.ndarray, step_px: int):
    """A triangle mesh of a 3D image's surface, on its pixel lattice.

    Vertices are the covered pixels every ``step_px``; each lattice cell whose
    four corners are covered gives two triangles.

    Returns
    -------
    vertices_mm : (n, 3) float64
    faces : (f, 3) int64
    px : (n, 2) int64, the ``(x, y)`` pixel of each vertex
    """
    ys, xs = np.arange(0, mask.shape[0], step_px), np.arange(0, mask.shape[1], step_px)
    keep = mask[np.ix_(ys, xs)]
    index = np.full(keep.shape, -1, np.int64)
    index[keep] = np.arange(int(keep.sum()))
    a, b, c, d = index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]
    full = (a >= 0) & (b >= 0) & (c >= 0) & (d >= 0)
    faces = np.concatenate([np.stack([a[full], c[full], b[full]], 1),
                            np.stack([b[full], c[full], d[full]], 1)])
    gy, gx = np.nonzero(keep)
    px = np.stack([xs[gx], ys[gy]], axis=1)
    return image3d[px[:, 1], px[:, 0]].astype(np.float64), faces, px


def _lifted_landmarks(target_image3d, target_mask, target_px, source_image3d, source_mask,
                      source_px):
    """Both images' landmarks in 3D, where both images cover them."""
    target = lift_points(target_image3d, target_mask, target_px)
    source = lift_points(source_image3d, source_mask, source_px)
    used = np.all(np.isfinite(target), axis=1) & np.all(np.isfinite(source), axis=1)
    if used.sum() < 3:
        raise ParameterError(f"only {int(used.sum())} landmarks lie on both surfaces; "
                             "a 3D alignment needs 3")
    return target[used], source[used]


def surface_rigid(target_image3d, target_mask, target_px, source_image3d, source_mask,
                  source_px, *, step_px: int):
    """The rigid motion (R, t) taking the source surface onto the target's:
    landmarks lifted to 3D and fitted by Kabsch, then refined by robust
    point-to-plane ICP between the two surfaces (lattice meshes every
    ``step_px``; :func:`d3dfacs.registration.rigid.rigid_align`).

    Returns
    -------
    RigidResult: ``R (3, 3)``, ``t (3,)`` with ``x_target ~ x_source @ R.T + t``.
    """
    from .rigid import rigid_align
    target_l, source_l = _lifted_landmarks(target_image3d, target_mask, target_px,
                                           source_image3d, source_mask, source_px)
    source, source_faces, _ = image_mesh(source_image3d, source_mask, step_px)
    target, target_faces, _ = image_mesh(target_image3d, target_mask, step_px)
    return rigid_align(source, source_faces, target, target_faces, source_landmarks=source_l,
                       target_landmarks=target_l)


def nonrigid_warp(template_image3d, template_mask, template_px, image3d, mask, landmarks_px,
                  fallback, *, step_px: int, max_distance_mm: float = 5.0, **nicp_params):
    """The UV warp of a non-rigid 3D registration between two people's surfaces.

    The template's surface (a lattice mesh every ``step_px``) is deformed onto
    the other's by :func:`d3dfacs.registration.nicp.nicp`, with the landmarks
    lifted to 3D; the deformation is interpolated bilinearly between lattice
    vertices to every template pixel, and each deformed point is found in the
    other 3D image (:func:`correspondence_warp`).

    Parameters
    ----------
    template_image3d, template_mask : (rows, cols, 3) mm, (rows, cols) bool
    template_px, landmarks_px : (L, 2) px, the landmarks in each image
    image3d, mask : the other surface's 3D image and coverage
    fallback : (rows, cols, 2) warp where no correspondence is found
    step_px : int, the lattice spacing of the meshes
    nicp_params : passed on to ``nicp``

    Returns
    -------
    (rows, cols, 2) float32 warp: template pixels -> ``(x, y)`` in the other image.
    """
    from .nicp import nicp
    source, source_faces, source_px = image_mesh(template_image3d, template_mask, step_px)
    target, target_faces, _ = image_mesh(image3d, mask, step_px)
    target_l, source_l = _lifted_landmarks(image3d, mask, landmarks_px, template_image3d,
                                           template_mask, template_px)
    result = nicp(source, source_faces, target, target_faces, source_landmarks=source_l,
                  target_landmarks=target_l, **nicp_params)
    lattice = (-(-template_mask.shape[0] // step_px), -(-template_mask.shape[1] // step_px), 3)
    moved = np.zeros(lattice)
    known = np.zeros(lattice[:2], bool)
    ly, lx = source_px[:, 1] // step_px, source_px[:, 0] // step_px
    moved[ly, lx] = result[0] - source
    known[ly, lx] = result[1]
    rows, cols = np.nonzero(template_mask)
    shift, weight = sample_image3d(moved, known, np.column_stack([cols, rows]) / step_px)
    points = np.full(template_image3d.shape, np.nan)
    points[rows, cols] = template_image3d[rows, cols] + shift
    valid = np.zeros(template_mask.shape, bool)
    valid[rows, cols] = weight > 0
    return correspondence_warp(points, valid, image3d, mask, fallback,
                               max_distance_mm=max_distance_mm)
