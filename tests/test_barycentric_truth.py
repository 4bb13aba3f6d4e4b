"""Step 4's ground truth locates each point in the raw triangle that holds it.

Oracles: planted meshes whose posed surface is a known affine map of the
key surface (so the piecewise-linear truth is the map itself), brute force
over every triangle for the closest point, and an identity registration of
a generated frame (its own posed surface, rasterised through its UVs).
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import Delaunay, cKDTree

from d3dfacs.evaluation.groundtruth_steps import _Truth, barycentric_truth, locate_on_mesh
from d3dfacs.testing import REFERENCE_CORPUS


def idw_truth(key, posed, points):
    """The rule before: inverse-distance weighting of the 4 nearest vertices."""
    distance, nearest = cKDTree(key).query(points, k=4)
    weight = 1.0 / np.maximum(distance, 1e-6)
    weight /= weight.sum(axis=1, keepdims=True)
    return np.einsum("nk,nkd->nd", weight, posed[nearest])


def planted_surface(seed=0, n=400):
    """A curved, irregularly triangulated key surface (mm) and an affine pose of it."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-60, 60, (n, 2))
    faces = Delaunay(uv).simplices
    key = np.column_stack([uv, 0.01 * uv[:, 0] ** 2 - 0.008 * uv[:, 1] ** 2 + 20])
    a = np.array([[0.9, -0.3, 0.1], [0.35, 0.95, 0.0], [-0.05, 0.1, 1.1]])
    posed = key @ a.T + [4.0, -7.0, 30.0]
    return key, faces, posed, (a, np.array([4.0, -7.0, 30.0])), rng


def test_barycentric_truth_is_exact_on_a_planted_affine_pose_and_idw_is_not():
    key, faces, posed, (a, b), rng = planted_surface()
    pick = rng.integers(0, len(faces), 2000)
    w = rng.dirichlet(np.ones(3), len(pick))
    points = np.einsum("nk,nkd->nd", w, key[faces[pick]])
    truth = points @ a.T + b
    error = np.linalg.norm(barycentric_truth(key, faces, posed, points) - truth, axis=1)
    assert error.max() < 1e-6
    idw = np.linalg.norm(idw_truth(key, posed, points) - truth, axis=1)
    assert idw.mean() > 0.05


def test_locate_on_mesh_finds_the_brute_force_closest_point():
    from trimesh.triangles import closest_point
    key, faces, _, _, rng = planted_surface(seed=1, n=150)
    points = np.column_stack([rng.uniform(-70, 70, (300, 2)), rng.uniform(0, 80, 300)])
    triangle, weights, distance = locate_on_mesh(key, faces, points, k=4)
    corners = key[faces]
    brute = np.stack([np.linalg.norm(closest_point(corners, np.repeat(p[None], len(faces), 0))
                                     - p, axis=1).min() for p in points])
    np.testing.assert_allclose(distance, brute, rtol=0, atol=1e-9)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-9)
    assert (weights > -1e-9).all()
    on_surface = np.einsum("nk,nkd->nd", weights, corners[triangle])
    np.testing.assert_allclose(np.linalg.norm(on_surface - points, axis=1), brute, atol=1e-9)


@pytest.fixture(scope="module")
def truth_store(store_family):
    from d3dfacs.store import Store
    return Store.open(store_family.store(REFERENCE_CORPUS, [], with_groundtruth=True))


def test_an_identity_registration_scores_float_rounding(truth_store):
    """The frame's own posed surface sampled at template pixels: each pixel
    shows one canonical point, and the truth puts it where that pixel's
    posed point is. The old IDW rule had a floor there."""
    from d3dfacs.evaluation.sources import frame_canonical_mesh
    from d3dfacs.geometry.image3d import mesh_to_image3d
    row = truth_store.table("sequences").iloc[0].to_dict()
    truth = _Truth(truth_store, row)
    index = 1
    canonical, mask = truth.image(index, False)
    _, uvs, faces_v, faces_vt = frame_canonical_mesh(truth.raw, index)
    span = truth._span("vertex_offsets", index)
    posed = np.asarray(truth.raw["vertices_mm"][span], np.float64)
    posed_image = mesh_to_image3d(posed, uvs, faces_v, faces_vt, truth.shape)
    ys, xs = np.nonzero(mask & posed_image.mask)
    ys, xs = ys[::7], xs[::7]
    assert len(ys) > 500
    points = canonical[ys, xs].astype(np.float64)
    identity = posed_image.xyz_mm[ys, xs].astype(np.float64)
    error = np.linalg.norm(truth.true_positions(index, points, False) - identity, axis=1)
    assert error.mean() < 0.01 and error.max() < 1e-3
    key = np.asarray(truth.raw["groundtruth/canonical_mm"][span], np.float64)
    old = np.linalg.norm(idw_truth(key, posed, points) - identity, axis=1)
    assert old.mean() > 0.5  # about 0.95 mm on this coarse mesh
