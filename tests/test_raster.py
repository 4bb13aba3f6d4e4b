"""Triangle rasteriser: coverage rules, exactness, and the fused kernel."""
import numpy as np
import pytest

from d3dfacs.errors import ParameterError
from d3dfacs.geometry.raster import (interpolate, px_to_uv, rasterise_faces,
                                     rasterise_interpolate, uv_to_px)


def grid_mesh(n_rows, n_cols, x_range, y_range, jitter=0.0, seed=0):
    """A triangulated grid of (x, y) pixel points, interior points jittered."""
    rng = np.random.default_rng(seed)
    xs = np.linspace(*x_range, n_cols)
    ys = np.linspace(*y_range, n_rows)
    xx, yy = np.meshgrid(xs, ys)
    inner = np.zeros(xx.shape, bool)
    inner[1:-1, 1:-1] = True
    xx = xx + inner * rng.uniform(-jitter, jitter, xx.shape) * (xs[1] - xs[0])
    yy = yy + inner * rng.uniform(-jitter, jitter, yy.shape) * (ys[1] - ys[0])
    idx = np.arange(n_rows * n_cols).reshape(n_rows, n_cols)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(),
                  idx[1:, :-1].ravel())
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return np.stack([xx.ravel(), yy.ravel()], 1), faces


def test_square_covers_exactly_its_pixel_centres():
    # Corners on pixel centres: the closed square holds 9 x 6 centres, and
    # the diagonal shared by the two triangles leaves no crack.
    points = np.array([[2, 3], [10, 3], [10, 8], [2, 8]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    face_index, bary = rasterise_faces(points, faces, (12, 14))
    covered = face_index >= 0
    assert covered.sum() == 9 * 6
    assert covered[3:9, 2:11].all()
    # Weights are a partition of unity where covered, zero elsewhere.
    np.testing.assert_allclose(bary[covered].sum(axis=1), 1.0, atol=1e-12)
    assert not bary[~covered].any()


def test_jittered_mesh_is_watertight():
    # The boundary runs through pixel centres, interior vertices are
    # anywhere: every centre of the rectangle must be covered, once a face.
    points, faces = grid_mesh(9, 11, (3.0, 53.0), (2.0, 42.0), jitter=0.4, seed=3)
    face_index, _ = rasterise_faces(points, faces, (48, 60))
    covered = face_index >= 0
    assert covered[2:43, 3:54].all()
    assert covered.sum() == 41 * 51


@pytest.mark.slow
def test_affine_attribute_is_exact_at_pixel_centres():
    points, faces = grid_mesh(6, 7, (0.3, 40.7), (-3.2, 30.9), jitter=0.4, seed=1)
    A = np.array([[0.7, -1.3], [2.1, 0.4], [-0.2, 0.9]])
    b = np.array([5.0, -7.0, 11.0])
    attributes = points @ A.T + b
    face_index, values = rasterise_interpolate(points, faces, faces, attributes, (32, 45),
                                               dtype=np.float64)
    rows, cols = np.nonzero(face_index >= 0)
    expected = np.stack([cols, rows], 1) @ A.T + b
    np.testing.assert_allclose(values[rows, cols], expected, atol=1e-9)
    assert len(rows) > 0.8 * 31 * 40


def test_fused_kernel_equals_two_pass():
    # A mesh with overlaps, flipped and degenerate faces and faces off the
    # image: the fused kernel must reproduce rasterise_faces + interpolate.
    rng = np.random.default_rng(7)
    points, faces = grid_mesh(12, 15, (-5.0, 70.0), (-4.0, 50.0), jitter=0.45, seed=2)
    extra = rng.integers(0, len(points), (40, 3))
    faces = np.concatenate([faces, extra, faces[:10, ::-1], [[0, 0, 1], [5, 6, 5]]])
    attributes = rng.normal(0, 50, (len(points), 3))
    face_index, bary = rasterise_faces(points, faces, (48, 64))
    expected = interpolate(face_index, bary, faces, attributes, fill=-1.0)
    fused_index, fused = rasterise_interpolate(points, faces, faces, attributes, (48, 64),
                                               fill=-1.0)
    np.testing.assert_array_equal(fused_index, face_index)
    np.testing.assert_array_equal(fused, expected)
    assert fused.dtype == np.float32 and (fused_index >= 0).sum() > 2000


def test_fused_kernel_uses_separate_attribute_faces():
    # Rasterise one set of faces, interpolate through another indexing.
    points = np.array([[0, 0], [8, 0], [0, 8]], float)
    attributes = np.array([[0.0], [0.0], [0.0], [1.0], [2.0], [3.0]])
    face_index, values = rasterise_interpolate(points, [[0, 1, 2]], [[3, 4, 5]], attributes,
                                               (10, 10), dtype=np.float64)
    assert values[0, 0, 0] == 1.0 and values[0, 8, 0] == 2.0 and values[8, 0, 0] == 3.0
    assert values[4, 4, 0] == pytest.approx(0.0 * 1 + 0.5 * 2 + 0.5 * 3)


def test_degenerate_nan_and_huge_faces_cover_nothing_or_clip():
    points = np.array([[1, 1], [5, 5], [9, 9], [np.nan, 2], [3, 7], [-1e30, -1e30],
                       [1e30, -1e30], [0, 1e30]], float)
    faces = np.array([[0, 1, 2], [3, 4, 0]])
    face_index, _ = rasterise_faces(points, faces, (12, 12))
    assert (face_index < 0).all()
    # Corners at +-1e30 around the image: huge finite area, clipped, covers all.
    face_index, _ = rasterise_faces(points, np.array([[5, 6, 7]]), (12, 12))
    assert (face_index == 0).all()


def test_faces_partly_off_image_are_clipped():
    points = np.array([[-10.0, -10.0], [30.0, -10.0], [-10.0, 30.0]])
    face_index, _ = rasterise_faces(points, np.array([[0, 1, 2]]), (8, 9))
    rows, cols = np.mgrid[0:8, 0:9]
    assert ((face_index >= 0) == (rows + cols <= 20)).all()


def test_bad_indices_and_shapes_raise():
    points = np.zeros((3, 2))
    with pytest.raises(ParameterError, match=r"faces\[1\]"):
        rasterise_faces(points, np.array([[0, 1, 2], [0, 1, 3]]), (4, 4))
    with pytest.raises(ParameterError, match="faces_attr"):
        rasterise_interpolate(points, [[0, 1, 2]], [[0, 1, -1]], np.zeros((3, 1)), (4, 4))
    with pytest.raises(ParameterError, match="shape"):
        rasterise_faces(points, np.array([[0, 1, 2]]), (0, 4))
    face_index = np.full((4, 4), 5, np.int32)
    with pytest.raises(ParameterError, match="only 1 faces"):
        interpolate(face_index, np.zeros((4, 4, 3)), np.array([[0, 1, 2]]), np.zeros((3, 1)))


def test_uv_pixel_convention():
    shape = (4, 10)  # rows, cols
    corners = np.array([[0.0, 1.0], [1.0, 0.0], [0.05, 0.875]])
    px = uv_to_px(corners, shape)
    # s = 0 is the left edge of column 0, t = 1 the top edge of row 0; the
    # centre of pixel [0, 0] is (s, t) = (0.5 / cols, 1 - 0.5 / rows).
    np.testing.assert_allclose(px, [[-0.5, -0.5], [9.5, 3.5], [0.0, 0.0]])
    rng = np.random.default_rng(0)
    uvs = rng.uniform(0, 1, (50, 2))
    np.testing.assert_allclose(px_to_uv(uv_to_px(uvs, shape), shape), uvs, atol=1e-15)
