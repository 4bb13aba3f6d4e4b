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
from d3dfacs.registration.surface_map import closest_pixels, lift_points, rigid_warp
from d3dfacs.registration.tps import dense_tps_warp

SHAPE = (160, 200)


def _surface(n=70):
    a, h = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    a, h = a.ravel(), h.ravel()
    theta, phi = a * 1.1, h * 0.9
    x = 75 * np.sin(theta) * np.cos(phi)
    y = 100 * np.sin(phi)
    z = 80 * np.cos(theta) * np.cos(phi) + 18 * np.exp(-(a ** 2 + (h + 0.1) ** 2) / 0.02)
    faces = Delaunay(np.column_stack([a, h])).simplices
    return np.column_stack([x, y, z]), np.column_stack([a, h]), faces


def _cylinder_uv(points):
    theta = np.arctan2(points[:, 0], points[:, 2])
    return np.column_stack([(theta + 1.6) / 3.2, (points[:, 1] + 120) / 240])


def _capture(rotation_deg, translation):
    vertices, params, faces = _surface()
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
