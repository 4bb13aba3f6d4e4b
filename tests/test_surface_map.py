"""UV warps from 3D correspondences (registration/surface_map.py), on planted truth.

A face-like surface (an ellipsoid cap with a nose bump) is meshed on a
parameter grid ``(a, h)``. Two captures of it differ by a head rotation; each
capture's UVs are the cylindrical unwrap of its own posed points, as a 3dMD
scanner's are. The truth of the warp is the parameter itself: the warp is
right where the other image shows the same ``(a, h)`` as the template pixel.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay
from scipy.spatial.transform import Rotation

from d3dfacs.errors import ParameterError
from d3dfacs.geometry.image3d import mesh_to_image3d
from d3dfacs.geometry.raster import rasterise_interpolate, uv_to_px
from d3dfacs.registration.surface_map import (closest_pixels, lift_points, nonrigid_warp,
                                               rigid_warp, surface_rigid)
from d3dfacs.registration.tps import dense_tps_warp
from d3dfacs.transforms.register_global import ACROSS_NICP

SHAPE = (160, 200)


def _surface(n=70, width=75.0, nose=18.0):
    a, h = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    a, h = a.ravel(), h.ravel()
    theta, phi = a * 1.1, h * 0.9
    x = width * np.sin(theta) * np.cos(phi)
    y = 100 * np.sin(phi)
    z = 80 * np.cos(theta) * np.cos(phi) + nose * np.exp(-(a ** 2 + (h + 0.1) ** 2) / 0.02)
    faces = Delaunay(np.column_stack([a, h])).simplices
    return np.column_stack([x, y, z]), np.column_stack([a, h]), faces


def _cylinder_uv(points):
    theta = np.arctan2(points[:, 0], points[:, 2])
    return np.column_stack([(theta + 1.6) / 3.2, (points[:, 1] + 120) / 240])


def _capture(rotation_deg, translation, **person):
    vertices, params, faces = _surface(**person)
    r = Rotation.from_euler("yxz", rotation_deg, degrees=True).as_matrix()
    posed = vertices @ r.T + translation
    uvs = _cylinder_uv(posed)
    image = mesh_to_image3d(posed, uvs, faces, None, SHAPE)
    _, param_image = rasterise_interpolate(uv_to_px(uvs, SHAPE), faces, faces, params, SHAPE,
                                           dtype=np.float64)
    return posed, image, param_image, r


def _param_error(warp, template_mask, other_params, other_mask, template_params):
    from d3dfacs.geometry.image3d import sample_image3d
    ab = np.dstack([other_params, np.zeros(other_params.shape[:2])])
    sampled, weight = sample_image3d(ab, other_mask, warp[template_mask].astype(np.float64))
    good = weight > 0.999
    return np.abs(sampled[good, :2] - template_params[template_mask][good]).max(axis=1), good


def test_rigid_warp_undoes_a_head_turn_that_a_landmark_tps_cannot():
    _, tpl, tpl_params, _ = _capture((0, 0, 0), np.zeros(3))
    _, other, other_params, r = _capture((15, 5, 3), np.array([4.0, -3.0, 2.0]))
    # the other capture's points are template points moved by (r, t): its
    # points map back into the template's frame by the inverse motion
    rotation, translation = r.T, -np.array([4.0, -3.0, 2.0]) @ r
    identity = np.dstack(np.meshgrid(np.arange(SHAPE[1]), np.arange(SHAPE[0]))).astype(np.float32)
    warp = rigid_warp(tpl.xyz_mm, tpl.mask, other.xyz_mm, other.mask, rotation, translation,
                      identity)
    error, good = _param_error(warp, tpl.mask, other_params, other.mask, tpl_params)
    assert good.mean() > 0.8
    # A grid cell spans 2/69 in (a, h); the warp's error is a small part of it
    # (the piecewise-linear surface and bilinear sampling, not the pose).
    assert np.percentile(error, 99) < 0.25 * (2 / 69)

    # Seven scattered landmarks and a TPS (the UV-only way) leave a large error
    # outside their hull: the head turn is not a smooth 2D warp of the unwrap.
    pick = np.flatnonzero(tpl.mask.ravel())[:: tpl.mask.sum() // 7][:7]
    tpl_px = np.column_stack([pick % SHAPE[1], pick // SHAPE[1]]).astype(np.float64)
    other_px = warp.reshape(-1, 2)[pick].astype(np.float64)
    tps = dense_tps_warp(tpl_px, other_px, SHAPE)
    tps_error, _ = _param_error(tps, tpl.mask, other_params, other.mask, tpl_params)
    assert tps_error.mean() > 4 * error.mean()


def test_closest_pixels_is_subpixel_and_rejects_far_points():
    _, img, _, _ = _capture((0, 0, 0), np.zeros(3))
    rows, cols = np.nonzero(img.mask)
    rng = np.random.default_rng(1)
    pick = rng.choice(rows.size, 200, replace=False)
    true_px = np.column_stack([cols[pick], rows[pick]]) + rng.uniform(-0.4, 0.4, (200, 2))
    points = lift_points(img.xyz_mm, img.mask, true_px)
    ok = np.all(np.isfinite(points), axis=1)
    px, distance = closest_pixels(points[ok], img.xyz_mm, img.mask)
    assert np.median(np.linalg.norm(px - true_px[ok], axis=1)) < 0.1
    assert np.percentile(distance, 95) < 0.05
    far, _ = closest_pixels(np.array([[0.0, 0.0, 500.0]]), img.xyz_mm, img.mask,
                            max_distance_mm=5.0)
    assert np.isnan(far).all()
    with pytest.raises(ParameterError, match="points_mm"):
        closest_pixels(np.zeros((3, 2)), img.xyz_mm, img.mask)


def _landmarks_px(image, params, where):
    """Pixels of an image showing the parameter points ``where`` (a planted
    annotation: the nearest covered pixel in parameter space)."""
    rows, cols = np.nonzero(image.mask)
    from scipy.spatial import cKDTree
    _, k = cKDTree(params[rows, cols]).query(where)
    return np.column_stack([cols[k], rows[k]]).astype(np.float64)


LANDMARK_PARAMS = np.array([[0.0, -0.1], [-0.5, 0.3], [0.5, 0.3], [-0.4, -0.5], [0.4, -0.5],
                            [0.0, -0.6], [0.0, 0.5], [-0.7, 0.0], [0.7, 0.0]])


def test_surface_rigid_recovers_a_planted_head_pose():
    from d3dfacs.geometry.procrustes import rotation_angle_deg
    _, tpl, tpl_params, _ = _capture((0, 0, 0), np.zeros(3))
    _, other, other_params, r = _capture((15, 5, 3), np.array([4.0, -3.0, 2.0]))
    motion = surface_rigid(tpl.xyz_mm, tpl.mask, _landmarks_px(tpl, tpl_params, LANDMARK_PARAMS),
                           other.xyz_mm, other.mask,
                           _landmarks_px(other, other_params, LANDMARK_PARAMS), step_px=3)
    # truth: other = template @ r.T + t0, so other -> template is r.T, -t0 @ r
    assert rotation_angle_deg(motion.R @ r)[()] < 0.1
    assert np.linalg.norm(motion.t + np.array([4.0, -3.0, 2.0]) @ r) < 0.1


def test_nonrigid_warp_follows_a_different_face_better_than_the_landmark_tps():
    # Another person, in another head pose: a wider face and a bigger nose;
    # the truth is the parameter.
    _, tpl, tpl_params, _ = _capture((0, 0, 0), np.zeros(3))
    _, other, other_params, _ = _capture((12, 4, 0), np.array([3.0, 2.0, -2.0]), width=82.0,
                                         nose=24.0)
    tpl_lm = _landmarks_px(tpl, tpl_params, LANDMARK_PARAMS)
    other_lm = _landmarks_px(other, other_params, LANDMARK_PARAMS)
    tps = dense_tps_warp(tpl_lm, other_lm, SHAPE)
    warp = nonrigid_warp(tpl.xyz_mm, tpl.mask, tpl_lm, other.xyz_mm, other.mask, other_lm, tps,
                         step_px=4, **ACROSS_NICP)
    error, good = _param_error(warp, tpl.mask, other_params, other.mask, tpl_params)
    tps_error, _ = _param_error(tps, tpl.mask, other_params, other.mask, tpl_params)
    assert good.mean() > 0.8
    # NICP slides along a surface where nothing pins it, so it need not find
    # the planted (proportional) parameter exactly; it must beat the 2D TPS
    # from the same landmarks (by 10%: the pose here is mild, 12 degrees) and
    # stay within two grid cells on average.
    assert error.mean() < 0.9 * tps_error.mean() and error.mean() < 2 * (2 / 69), \
        (error.mean(), tps_error.mean())
