"""The fused rasterise-and-encode path of Step 1 (issue 15).

Two oracles: a brute-force per-triangle, per-pixel barycentric rasteriser
(weights evaluated directly at each pixel centre, winding from the (s, t)
cross product), which the int16 codes must match within the encoding's
bound; and the float path the stored codes were made with before (the
float kernel, ``check_image3d_range`` and ``FixedPointArray``'s encoder),
which they must match bit for bit.
"""
from __future__ import annotations

import numpy as np
import pytest

from d3dfacs.errors import ParameterError
from d3dfacs.geometry.image3d import (check_image3d_range, fixed_point_offset_mm,
                                      image3d_error_bound_mm, mesh_to_image3d,
                                      mesh_to_image3d_fixed_point)
from d3dfacs.geometry.raster import (FIXED_POINT_MISSING_CODE, FixedPointRangeError,
                                     fixed_point_fits, fixed_point_int16,
                                     rasterise_fixed_point, uv_to_px)

from test_image3d import face_surface, grid_faces, jittered_uvs


def brute_force(vertices, uvs, faces_v, faces_vt, shape, eps=1e-9):
    """Per face in order (later faces win), every pixel centre of the image
    tested with barycentric weights computed from scratch; float64 xyz."""
    rows, cols = shape
    yy, xx = np.mgrid[0:rows, 0:cols].astype(np.float64)
    px = np.stack([uvs[:, 0] * cols - 0.5, (1 - uvs[:, 1]) * rows - 0.5], 1)
    mask = np.zeros(shape, bool)
    xyz = np.zeros(shape + (3,))
    n_ccw = n_cw = n_degenerate = 0
    for fv, ft in zip(faces_v, faces_vt):
        (ax, ay), (bx, by), (cx, cy) = px[ft]
        st = uvs[ft]
        cross = ((st[1, 0] - st[0, 0]) * (st[2, 1] - st[0, 1])
                 - (st[1, 1] - st[0, 1]) * (st[2, 0] - st[0, 0]))
        area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
        if not (abs(area) > 1e-12 and np.isfinite(area)):
            n_degenerate += 1
            continue
        n_ccw, n_cw = n_ccw + (cross > 0), n_cw + (cross < 0)
        wa = ((bx - xx) * (cy - yy) - (by - yy) * (cx - xx)) / area
        wb = ((cx - xx) * (ay - yy) - (cy - yy) * (ax - xx)) / area
        wc = 1 - wa - wb
        inside = (wa >= -eps) & (wb >= -eps) & (wc >= -eps)
        mask |= inside
        xyz[inside] = (wa[inside, None] * vertices[fv[0]] + wb[inside, None] * vertices[fv[1]]
                       + wc[inside, None] * vertices[fv[2]])
    return mask, xyz, n_degenerate, min(n_ccw, n_cw) if n_cw != n_ccw else n_cw


def float_path(vertices, uvs, faces_v, faces_vt, shape, precision_mm, offset_mm=0.0):
    """What Step 1 stored before the fused kernel: float image, range
    check, then FixedPointArray's encoding; uncovered pixels then take the
    missing code (rasterise version 2)."""
    image = mesh_to_image3d(vertices, uvs, faces_v, faces_vt, shape)
    check_image3d_range(image.xyz_mm, precision_mm, offset_mm)
    codes = fixed_point_int16(image.xyz_mm, offset_mm, 1.0 / precision_mm)
    codes[~image.mask] = FIXED_POINT_MISSING_CODE
    return image, codes


def seamed_folded_mesh(seed=3, n_rows=9, n_cols=11):
    """A head-like grid mesh with its own vt per face corner on one column
    (a seam), three faces flipped, two degenerate and one with a NaN corner, one
    partly off the image and one fold (two faces overlapping in UV)."""
    uvs = jittered_uvs(n_rows, n_cols, 0.3, seed=seed)
    vertices = face_surface(uvs)
    faces_v = grid_faces(n_rows, n_cols)
    faces_vt = faces_v.copy()
    # The seam: the faces of column 4 use duplicated, coincident vts.
    column = np.flatnonzero((faces_v % n_cols).min(1) == 4)
    dup = np.unique(faces_vt[column])
    remap = dict(zip(dup, len(uvs) + np.arange(len(dup))))
    faces_vt[column] = np.vectorize(remap.get)(faces_vt[column])
    uvs = np.concatenate([uvs, uvs[dup]])
    flip = [2, 17, 40]
    faces_v[flip], faces_vt[flip] = faces_v[flip, ::-1], faces_vt[flip, ::-1]
    n = len(uvs)
    uvs = np.concatenate([uvs, [[0.3, 0.3], [0.5, 0.5], [np.nan, 0.4], [-0.2, 0.5],
                                [0.62, 0.31]]])
    extra_vt = np.array([[n, n + 1, n], [0, 0, 1], [n + 2, 3, 4], [n + 3, 1, 12],
                         [n + 4, 30, 52]])
    extra_v = np.array([[0, 1, 2], [0, 0, 1], [2, 3, 4], [5, 1, 12], [7, 30, 52]])
    return (vertices, uvs, np.concatenate([faces_v, extra_v]),
            np.concatenate([faces_vt, extra_vt]))


@pytest.mark.slow
def test_codes_match_a_brute_force_rasteriser_within_the_bound():
    shape = (40, 52)
    vertices, uvs, faces_v, faces_vt = seamed_folded_mesh()
    result = mesh_to_image3d_fixed_point(vertices, uvs, faces_v, faces_vt, shape, 0.01)
    mask, xyz, n_degenerate, n_flipped = brute_force(vertices, uvs, faces_v, faces_vt, shape)
    np.testing.assert_array_equal(result.mask, mask)
    assert mask.any() and not mask.all()
    decoded = result.codes.astype(np.float64) * 0.01
    assert np.abs(decoded[mask] - xyz[mask]).max() <= image3d_error_bound_mm(0.01)
    assert (result.codes[~mask] == FIXED_POINT_MISSING_CODE).all()  # the CF _FillValue
    assert (result.n_degenerate_faces, result.n_flipped_faces) == (n_degenerate, n_flipped)
    assert (n_degenerate, n_flipped) == (3, 3)
    assert result.coverage == mask.mean()


@pytest.mark.parametrize("precision_mm, offset_mm", [(0.01, 0.0), (0.005, 12.3), (0.05, -40.0)])
@pytest.mark.parametrize("raw_dtypes", [True, False])
def test_codes_are_bit_identical_to_the_float_path(precision_mm, offset_mm, raw_dtypes):
    shape = (61, 77)
    vertices, uvs, faces_v, faces_vt = seamed_folded_mesh(seed=5)
    if raw_dtypes:  # as the store holds them: float32 and int32, used without copies
        vertices, uvs = vertices.astype(np.float32), uvs.astype(np.float32)
        faces_v, faces_vt = faces_v.astype(np.int32), faces_vt.astype(np.int32)
    # The fused kernel's case, not the float path it falls back to.
    assert fixed_point_fits(vertices, offset_mm, 1 / precision_mm)
    image, codes = float_path(vertices, uvs, faces_v, faces_vt, shape, precision_mm, offset_mm)
    result = mesh_to_image3d_fixed_point(vertices, uvs, faces_v, faces_vt, shape, precision_mm,
                                         offset_mm)
    assert result.codes.dtype == np.int16 and result.codes.shape == shape + (3,)
    np.testing.assert_array_equal(result.codes, codes)
    np.testing.assert_array_equal(result.mask, image.mask)
    assert (result.n_degenerate_faces, result.n_flipped_faces, result.coverage) == \
        (image.n_degenerate_faces, image.n_flipped_faces, image.coverage)


def test_reused_buffers_hold_only_the_new_frame():
    shape = (40, 52)
    first = seamed_folded_mesh(seed=1)
    second = seamed_folded_mesh(seed=2)
    second = (second[0] + 5.0, second[1] * 0.5 + 0.25, second[2], second[3])
    previous = mesh_to_image3d_fixed_point(*first, shape, 0.01)
    reused = mesh_to_image3d_fixed_point(*second, shape, 0.01, out=previous)
    assert np.shares_memory(reused.codes, previous.codes) and reused.mask is previous.mask
    # x, y, z planes in memory, as the stored chunks hold them.
    assert reused.codes.transpose(2, 0, 1).flags.c_contiguous
    fresh = mesh_to_image3d_fixed_point(*second, shape, 0.01)
    np.testing.assert_array_equal(reused.codes, fresh.codes)
    np.testing.assert_array_equal(reused.mask, fresh.mask)
    np.testing.assert_array_equal(reused.codes, float_path(*second, shape, 0.01)[1])


def test_values_at_the_edge_of_the_range_take_the_float_path():
    shape = (20, 24)
    vertices, uvs, faces_v, faces_vt = seamed_folded_mesh()
    # Within the last step of the int16 range (storable), and an unused NaN
    # vertex: the float path decides, with the same codes as before.
    edge = vertices.copy()
    edge[:, :2] = [327.665, -327.665]
    edge = np.concatenate([edge, [[np.nan, 0, 0]]])
    assert not fixed_point_fits(edge, 0.0, 100.0)
    result = mesh_to_image3d_fixed_point(edge, uvs, faces_v, faces_vt, shape, 0.01)
    np.testing.assert_array_equal(result.codes, float_path(edge, uvs, faces_v, faces_vt,
                                                           shape, 0.01)[1])
    # The edge values are stored, not wrapped.
    assert result.codes.max() >= 32766 and result.codes.min() <= -32766


@pytest.mark.parametrize("bad", [400.0, np.nan, np.inf])
def test_unstorable_values_raise_as_the_range_check_does(bad):
    shape = (40, 52)
    vertices, uvs, faces_v, faces_vt = seamed_folded_mesh()
    vertices = vertices.copy()
    vertices[faces_v[40, 1]] = [0.0, bad, 0.0]
    image = mesh_to_image3d(vertices, uvs, faces_v, faces_vt, shape)
    with pytest.raises(ParameterError) as expected:
        check_image3d_range(image.xyz_mm, 0.01, source="frame 7")
    with pytest.raises(ParameterError) as got:
        mesh_to_image3d_fixed_point(vertices, uvs, faces_v, faces_vt, shape, 0.01,
                                    source="frame 7")
    assert str(got.value) == str(expected.value)


def test_a_scan_far_from_the_origin_is_stored_around_its_own_offset():
    """A scan 400 mm from the origin (a capture rig's frame) does not fit
    around 0, fits around the offset chosen from its data, and reads back
    within the bound; uncovered pixels hold the missing code, as always."""
    shape = (40, 52)
    vertices, uvs, faces_v, faces_vt = seamed_folded_mesh()
    far = vertices + 400.0
    with pytest.raises(ParameterError, match="storable range"):
        mesh_to_image3d_fixed_point(far, uvs, faces_v, faces_vt, shape, 0.01, 0.0)
    offset = fixed_point_offset_mm(float(far.min()), float(far.max()), 0.01)
    assert offset == np.round((far.min() + far.max()) / 2) and offset != 0
    assert fixed_point_offset_mm(float(vertices.min()), float(vertices.max()), 0.01) == 0.0
    result = mesh_to_image3d_fixed_point(far, uvs, faces_v, faces_vt, shape, 0.01, offset)
    truth = mesh_to_image3d(far, uvs, faces_v, faces_vt, shape)
    np.testing.assert_array_equal(result.mask, truth.mask)
    decoded = result.codes * np.float64(0.01) + offset
    assert np.abs(decoded[truth.mask] - truth.xyz_mm[truth.mask]).max() <= \
        image3d_error_bound_mm(0.01, float(np.abs(far).max()))
    assert (result.codes[~truth.mask] == FIXED_POINT_MISSING_CODE).all()
    with pytest.raises(ParameterError, match="precision_mm"):
        mesh_to_image3d_fixed_point(vertices, uvs, faces_v, faces_vt, shape, 0.0)


@pytest.mark.parametrize("value", [-327.0, 340.5, np.nan, np.inf])
def test_the_fused_encoder_refuses_values_without_a_code(value):
    """-327 mm at offset 12.5 is code -33950, outside int16: the cast was
    undefined behaviour (NumPy wrapped it to 328.36 mm, numba gave -315.18
    on one CPU); now it is a one-line error naming array, index and range."""
    values = np.zeros((2, 3, 4), np.float32)
    values[1, 2, 3] = value
    with pytest.raises(FixedPointRangeError) as error:
        fixed_point_int16(values, 12.5, 100.0, source="frames")
    message = str(error.value)
    assert "\n" not in message and "frames[1, 2, 3]" in message
    assert "[-315.17, 340.17]" in message


def test_the_rasteriser_refuses_vertices_without_a_code_before_writing():
    shape = (20, 24)
    vertices, uvs, faces_v, faces_vt = seamed_folded_mesh()
    codes = np.full(shape + (3,), 7, np.int16)
    codes_before = codes.copy()
    bad = vertices.copy()
    bad[5, 2] = -340.0
    with pytest.raises(FixedPointRangeError, match=r"xyz\[5\] = -340.0"):
        rasterise_fixed_point(uv_to_px(uvs, shape), faces_vt, faces_v, bad, shape, 0.0, 100.0)
    np.testing.assert_array_equal(codes, codes_before)
