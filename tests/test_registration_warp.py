"""Warp fields: identity, composition, inversion, resampling and fold counting."""
import numpy as np
import pytest

from d3dfacs.errors import ParameterError
from d3dfacs.registration.warp import (compose, count_folds, fold_mask, identity_warp,
                                       invert_warp, jacobian_determinant, resample,
                                       resample_masked)


def smooth_warp(shape, amplitude=3.0):
    grid = identity_warp(shape)
    rows, cols = shape
    x, y = grid[..., 0], grid[..., 1]
    dx = amplitude * np.sin(2 * np.pi * y / rows) * np.cos(np.pi * x / cols)
    dy = amplitude * np.cos(2 * np.pi * x / cols)
    return grid + np.stack([dx, dy], -1).astype(np.float32)


def test_identity_layout():
    w = identity_warp((3, 4))
    assert w.shape == (3, 4, 2) and w.dtype == np.float32
    assert w[2, 3, 0] == 3 and w[2, 3, 1] == 2


def test_compose_with_identity_is_exact():
    shape = (40, 50)
    w = smooth_warp(shape)
    ident = identity_warp(shape)
    assert np.abs(compose(w, ident) - w).max() < 1e-4
    assert np.abs(compose(ident, w) - w).max() < 1e-4


def test_compose_translations_adds_them():
    shape = (30, 30)
    a = identity_warp(shape) + np.float32([1.5, -2.0])
    b = identity_warp(shape) + np.float32([0.25, 0.75])
    ab = compose(a, b)
    assert np.abs(ab - (identity_warp(shape) + np.float32([1.75, -1.25]))).max() < 1e-4


def test_compose_of_a_displacement_agrees_with_the_analytic_chain():
    """compose_displacement(d, w) = w + d(w): against the analytic value for a
    linear displacement (bilinear interpolation is exact on linear fields),
    from a warp and from its planes, and at a few points alone."""
    from d3dfacs.registration.warp import compose_displacement
    shape = (40, 60)
    grid = identity_warp(shape).astype(np.float64)
    d = np.stack([0.02 * grid[..., 0] - 0.5, 0.01 * grid[..., 1] + 0.03 * grid[..., 0]], -1)
    w = smooth_warp(shape, 2.0)
    inside = (w[..., 0] >= 0) & (w[..., 0] <= 59) & (w[..., 1] >= 0) & (w[..., 1] <= 39)
    wx, wy = w[..., 0].astype(np.float64), w[..., 1].astype(np.float64)
    expected = w + np.stack([0.02 * wx - 0.5, 0.01 * wy + 0.03 * wx], -1)
    out = compose_displacement(d.astype(np.float32), w)
    assert np.abs(out - expected)[inside].max() < 2e-3          # cv2's 1/32-px weights at most
    planes = (np.ascontiguousarray(w[..., 0]), np.ascontiguousarray(w[..., 1]))
    np.testing.assert_array_equal(compose_displacement(d.astype(np.float32), planes), out)
    np.testing.assert_allclose(compose(grid.astype(np.float32) + d.astype(np.float32), w), out,
                               atol=1e-4)
    points = tuple(p[5:9, 7:8].reshape(-1, 1).copy() for p in planes)
    np.testing.assert_array_equal(compose_displacement(d.astype(np.float32), points)[:, 0],
                                  out[5:9, 7])


def test_invert_then_compose_gives_identity():
    shape = (60, 80)
    w = smooth_warp(shape, 2.0)
    inv = invert_warp(w)
    round_trip = compose(inv, w)  # over w's grid, positions via w then inverse
    interior = (slice(5, -5), slice(5, -5))
    assert np.abs(round_trip - identity_warp(shape))[interior].max() < 0.05


def test_resample_dtypes_and_translation():
    shape = (20, 24)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, shape + (3,), dtype=np.uint8)
    xyz = rng.normal(size=shape + (3,)).astype(np.float32)
    mask = np.zeros(shape, bool)
    mask[5:10, 6:12] = True
    shift = identity_warp(shape) + np.float32([2.0, 1.0])  # sample 2 right, 1 down
    out = resample(rgb, shift)
    assert out.dtype == np.uint8 and out.shape == rgb.shape
    assert np.array_equal(out[:-1, :-2], rgb[1:, 2:])
    out_xyz = resample(xyz, shift)
    assert out_xyz.dtype == np.float32
    assert np.abs(out_xyz[:-1, :-2] - xyz[1:, 2:]).max() < 1e-6
    out_mask = resample(mask, shift)
    assert out_mask.dtype == bool and out_mask.sum() == mask.sum()
    assert out_mask[4:9, 4:10].all()
    many = rng.normal(size=shape + (7,)).astype(np.float32)
    assert np.abs(resample(many, shift)[:-1, :-2] - many[1:, 2:]).max() < 1e-6


def test_masked_resample_never_mixes_uncovered_zeros_into_3d_samples():
    # A slanted plane 400-500 mm from the origin with a square hole and an edge.
    rows, cols = 40, 50
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float32)
    xyz = np.stack([x, y, 400 + 2 * x], -1).astype(np.float32)
    mask = np.ones((rows, cols), bool)
    mask[15:22, 20:28] = False
    mask[:, 40:] = False
    xyz[~mask] = 0
    warp = identity_warp((rows, cols)) + np.float32([0.4, 0.3])
    plain = resample(xyz, warp)
    plain_covered = resample(mask, warp)
    values, covered = resample_masked(xyz, mask, warp)
    assert np.array_equal(covered, plain_covered)   # same coverage as resampling the mask
    truth_z = 400 + 2 * warp[..., 0]
    # Plain bilinear drags samples beside the hole toward the origin by
    # tens of mm; the masked samples stay on the plane (within its slope
    # times the sub-pixel offset, 2 x 0.4 px = 0.8 mm).
    assert np.abs(plain[..., 2] - truth_z)[covered].max() > 100
    assert np.abs(values[..., 2] - truth_z)[covered].max() < 0.81
    assert np.all(values[~covered] == 0)
    rgb = np.full((rows, cols, 3), 200, np.uint8)
    rgb_values, _ = resample_masked(rgb, mask, warp)
    assert rgb_values.dtype == np.uint8 and np.all(rgb_values[covered] == 200)
    # Several images sharing the mask: the same as one call each.
    (both_rgb, both_xyz), both_covered = resample_masked((rgb, xyz), mask, warp)
    assert np.array_equal(both_rgb, rgb_values) and np.array_equal(both_xyz, values)
    assert np.array_equal(both_covered, covered)
    with pytest.raises(ParameterError, match="min_weight"):
        resample_masked(xyz, mask, warp, min_weight=0)


def test_fold_counting_zero_on_smooth_and_finds_planted_fold():
    shape = (64, 64)
    smooth = smooth_warp(shape, 3.0)
    assert count_folds(smooth) == 0
    assert np.abs(jacobian_determinant(identity_warp(shape)) - 1).max() < 1e-9
    folded = identity_warp(shape)
    # Columns 20..29 mapped in reverse order: a 10-px-wide fold.
    folded[:, 20:30, 0] = folded[:, 20:30, 0][:, ::-1]
    mask = fold_mask(folded)
    assert count_folds(folded) == mask.sum()
    assert mask[:, 20:29].all()
    assert not mask[:, :19].any() and not mask[:, 31:].any()
    region = np.zeros(shape, bool)
    region[:32] = True
    assert count_folds(folded, region) == mask[:32].sum()


@pytest.mark.parametrize("shape", [(2, 2), (3, 7), (50, 2), (97, 131)])
def test_fold_mask_equals_the_determinant_sign_on_noisy_fields(shape):
    """The one-pass kernel against the determinant computed with NumPy
    (forward differences) on fields noisy enough to fold in many places."""
    rng = np.random.default_rng(shape[0] * 1000 + shape[1])
    warp = identity_warp(shape) + rng.normal(0, 0.6, shape + (2,)).astype(np.float32)
    expected = jacobian_determinant(warp) <= 0
    assert expected.any() or shape == (2, 2)
    np.testing.assert_array_equal(fold_mask(warp), expected)


def _brute_normalised(image, mask, warp):
    """Per output pixel: the covered-weighted bilinear average, by loops."""
    rows, cols = mask.shape
    out = np.zeros(warp.shape[:2] + image.shape[2:])
    weight = np.zeros(warp.shape[:2])
    for (r, c), (x, y) in zip(np.ndindex(warp.shape[:2]), warp.reshape(-1, 2)):
        x0, y0 = int(np.floor(x)), int(np.floor(y))
        for dy in (0, 1):
            for dx in (0, 1):
                xx, yy = x0 + dx, y0 + dy
                if 0 <= xx < cols and 0 <= yy < rows and mask[yy, xx]:
                    w = (x - x0 if dx else 1 - (x - x0)) * (y - y0 if dy else 1 - (y - y0))
                    out[r, c] += w * image[yy, xx]
                    weight[r, c] += w
    covered = weight >= 0.5
    out[covered] /= weight[covered][:, None]
    out[~covered] = 0
    return out, covered


@pytest.mark.parametrize("dtype", [np.uint8, np.int16, np.float32])
def test_masked_resampling_equals_the_brute_force_average(dtype):
    """The integer fast path (plain remap where every neighbour is covered,
    float only at edges), the float path and the point path against loops:
    within cv2's 1/32-px position rounding times the image's slope, plus
    rounding to the integer type."""
    from d3dfacs.registration.warp import MaskedResampler
    rng = np.random.default_rng(7)
    rows, cols = 24, 30
    y, x = np.mgrid[0:rows, 0:cols]
    image = np.stack([40 + 3 * x + 2 * y, 200 - 4 * y, 90 + 2 * x], -1)
    # int16 across 0: its remap runs as offset uint16 (the sign bit flipped).
    image = (image - (150 if dtype == np.int16 else 0)).astype(dtype)
    assert dtype != np.int16 or (image.min() < 0 < image.max())
    mask = np.ones((rows, cols), bool)
    mask[8:13, 10:16] = False                     # a hole
    mask[:, -3:] = False                          # the scan's edge
    warp = identity_warp((rows, cols)) + rng.uniform(-1.5, 1.5, (rows, cols, 2)).astype(np.float32)
    expected, covered = _brute_normalised(image.astype(np.float64), mask, warp)
    slope = 4.0                                   # grey levels per px, at most
    for label, resampler, got_shape in (
            ("image", MaskedResampler(mask, warp), None),
            ("points", MaskedResampler(mask, warp.reshape(-1, 1, 2)), (rows, cols))):
        values = resampler(image)
        values = values.reshape(rows, cols, 3) if got_shape else values
        hit = resampler.covered.reshape(rows, cols)
        assert (hit == covered).mean() > 0.98, label
        both = hit & covered
        limit = slope * 2 / 64 + (0.5 if np.issubdtype(dtype, np.integer) else 0) + 1e-4
        assert np.abs(values[both] - expected[both]).max() <= limit, label
        assert not values[~hit].any(), label
    assert covered.mean() < 0.95                  # the hole and edge were exercised
    # With the input as scratch space: the same values out, and the input's back.
    scratch = image.copy()
    np.testing.assert_array_equal(MaskedResampler(mask, warp)(scratch, overwrite_input=True),
                                  MaskedResampler(mask, warp)(image))
    np.testing.assert_array_equal(scratch, image)
    if np.issubdtype(dtype, np.integer):  # the box alone: the whole frame's values there
        whole = MaskedResampler(mask, warp)
        frame = whole(image)
        np.testing.assert_array_equal(whole.inside(image), frame[whole.box])
        outside = np.ones(frame.shape[:2], bool)
        outside[whole.box] = False
        assert not frame[outside].any() and not whole.covered[outside].any()


def test_bad_warp_shape_raises():
    with pytest.raises(ParameterError):
        resample(np.zeros((4, 4)), np.zeros((4, 4, 3)))
