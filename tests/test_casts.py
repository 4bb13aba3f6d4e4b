"""Float-to-integer casts on values with no integer of the target type.

Such a cast (NaN, or past the type's range) is undefined behaviour in numba's
LLVM and in C, and NumPy's result differs between CPUs, so each audited cast
either clips as a float first (a documented saturation) or refuses the
value. Oracles: the saturated value worked out by hand, and the finite
in-range result the same call gives.
"""
from __future__ import annotations

import numpy as np
import pytest

from d3dfacs.materialise.mesh_export import texture_colours
from d3dfacs.geometry.raster import rasterise_faces
from d3dfacs.registration.aam import sample_bilinear
from d3dfacs.registration.dense_flow import _constraint_weight
from d3dfacs.registration.track import residual_flow
from d3dfacs.registration.warp import _cast_like, identity_warp, resample


def test_texture_colours_saturate_at_the_edge_for_huge_and_nan_uvs():
    texture = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    uvs = np.array([[1e20, 0.5], [-1e20, 1e20], [np.nan, -np.inf], [0.1, 0.9]])
    got = texture_colours(texture, uvs)
    # s = 1e20 -> last column; t = 1e20 -> first row (t runs up); NaN -> 0.
    np.testing.assert_array_equal(got[0], texture[2, 4])  # row (1 - 0.5) * 4 - 0.5 = 1.5 -> 2
    np.testing.assert_array_equal(got[1], texture[0, 0])
    np.testing.assert_array_equal(got[2], texture[3, 0])
    np.testing.assert_array_equal(got[3], texture[0, 0])


def test_constraint_points_that_are_nan_or_huge_are_dropped():
    points = np.array([[np.nan, 0.0], [1e30, 2.0], [-1e30, 2.0], [4.0, 2.0]])
    weight = _constraint_weight(points, (3, 4), 2, 1.5)
    expected = np.zeros((3, 4), np.float32)
    expected[1, 2] = 1.5
    np.testing.assert_array_equal(weight, expected)


def test_bilinear_samples_of_non_finite_points_are_nan():
    image = np.arange(4 * 5 * 2, dtype=np.float32).reshape(4, 5, 2)
    points = np.array([[np.nan, 1.0], [1.0, np.inf], [1.5, 2.0]])
    out = sample_bilinear(image, points)
    assert np.isnan(out[:2]).all()
    np.testing.assert_allclose(out[2], (image[2, 1] + image[2, 2]) / 2)


def test_residual_flow_of_an_empty_region_is_zero():
    image = np.full((16, 16, 3), 128, np.uint8)
    flow = residual_flow(image, image, np.zeros((16, 16), bool))
    assert flow.shape == (16, 16, 2) and not flow.any()


def test_integer_casts_saturate_at_the_type_bounds():
    values = np.array([2147483647.0, -3e9, 3e9, np.nan, 2.5], np.float32)
    got = _cast_like(values, np.int32)
    np.testing.assert_array_equal(got, [2147483647, -2147483648, 2147483647, 0, 2])
    assert _cast_like(np.array([1e30]), np.int64)[0] == np.iinfo(np.int64).max - 1023
    # An int32 image through a non-OpenCV dtype path keeps its extreme values.
    image = np.array([[2147483647, -2147483648], [5, -7]], np.int32)
    np.testing.assert_array_equal(resample(image, identity_warp((2, 2))), image)


def test_a_face_far_off_the_image_covers_nothing():
    points = np.array([[1.0, 1.0], [3.0, 1.0], [2.0, 3.0], [1e30, 1.0], [2e30, 1.0],
                       [1e30, -1e30]])
    faces = np.array([[0, 1, 2], [3, 4, 5]])
    face_index, _ = rasterise_faces(points, faces, (5, 5))
    assert set(np.unique(face_index)) == {-1, 0}


def test_masked_resampling_of_non_finite_and_far_positions_is_uncovered():
    """Step 4's path (a few sample points, each from its four neighbours)."""
    from d3dfacs.registration.warp import MaskedResampler
    mask = np.ones((8, 8), bool)
    warp = np.array([[[np.nan, 1.0], [1e30, 1.0], [-1e30, 2.0], [2.5, 3.5]]], np.float32)
    resampler = MaskedResampler(mask, warp)
    assert resampler._points  # the gathering path, which casts positions to indices
    np.testing.assert_array_equal(resampler.covered, [[False, False, False, True]])


def test_gray_conversion_and_histogram_bins_clip_as_floats():
    from d3dfacs.evaluation.dense import ErrorHistogram
    from d3dfacs.registration.flow import to_gray_u8
    gray = to_gray_u8(np.array([[np.nan, 0.5, 2.0, -1.0]]))
    np.testing.assert_array_equal(gray, [[0, 128, 255, 0]])
    histogram = ErrorHistogram().add(np.array([0.0, 1e30, np.inf]))
    assert histogram.n == 2 and histogram.counts[-1] == 1 and histogram.counts[0] == 1
