"""The fused fixed-point encoder (issue 15) against NumPy's arithmetic, the
oracle the stored 3D images were written with before it."""
from __future__ import annotations

import numpy as np
import pytest

from d3dfacs.geometry.image3d import check_image3d_range
from d3dfacs.geometry.raster import fixed_point_int16


def _numpy_encode(values, offset, scale):
    return np.around((np.asarray(values, dtype=np.float32) - offset) * scale).astype(np.int16)


@pytest.mark.parametrize("offset, scale", [(0.0, 100.0), (12.3, 100.0), (-5.0, 50.0),
                                           (0.0, 1 / 0.003)])
def test_fused_encoder_is_bit_identical_to_numpy(offset, scale):
    rng = np.random.default_rng(7)
    limit = 32767 / scale
    values = rng.uniform(offset - limit, offset + limit, (64, 80, 3)).astype(np.float32)
    flat = values.reshape(-1)
    # Exact half steps: round-half-to-even must agree, not round-half-up.
    flat[:200] = offset + (np.arange(200) - 100 + 0.5) / scale
    flat[200] = np.nextafter(np.float32(offset + limit), np.float32(0))
    check_image3d_range(values, 1 / scale, offset)
    assert np.array_equal(fixed_point_int16(values, offset, scale),
                          _numpy_encode(values, offset, scale))


def test_fused_encoder_keeps_shape_and_takes_strided_input():
    values = np.linspace(-300, 300, 2 * 5 * 7 * 3, dtype=np.float32).reshape(2, 5, 7, 3)
    strided = values[:, ::2]
    out = fixed_point_int16(strided, 0.0, 100.0)
    assert out.shape == strided.shape and out.dtype == np.int16
    assert np.array_equal(out, _numpy_encode(strided, 0.0, 100.0))


def test_range_check_fast_path_still_refuses_what_the_masks_refuse():
    values = np.zeros((4, 4, 3), np.float32)
    check_image3d_range(values, 0.01)
    for bad in (np.nan, np.inf, -np.inf, 327.68, -327.68):
        values[1, 2, 0] = bad
        with pytest.raises(Exception, match=r"\[1, 2, 0\]"):
            check_image3d_range(values, 0.01)
        values[1, 2, 0] = 0.0
    values[3, 3, 2] = 327.66
    check_image3d_range(values, 0.01)
    values[3, 3, 2] = np.nan
    with pytest.raises(Exception, match="finite"):
        check_image3d_range(values, None)


@pytest.mark.parametrize("scale, offset", [(100.0, 0.0), (100.0, 12.3), (1 / 0.003, -7.5)])
def test_fused_decoder_is_bit_identical_to_numpy(scale, offset):
    from d3dfacs.geometry.raster import from_fixed_point_int16
    stored = np.arange(-32768, 32768, dtype=np.int16).reshape(64, 512, 2)
    expected = (stored / scale + offset).astype(np.float32)
    expected[stored == -32768] = 0.0  # the missing code (an uncovered pixel) reads 0 mm
    got = from_fixed_point_int16(stored[:, ::3], scale, offset)
    assert got.dtype == np.float32
    assert np.array_equal(got, expected[:, ::3])
    assert np.array_equal(from_fixed_point_int16(stored, scale, offset), expected)


@pytest.mark.parametrize("scale, offset", [(100.0, 0.0), (1 / 0.003, -7.5)])
def test_decoder_into_a_box_of_a_frame_is_bit_identical_and_leaves_the_rest(scale, offset):
    """The views' path: codes decoded straight into a covered box of a frame."""
    from d3dfacs.errors import ParameterError
    from d3dfacs.geometry.raster import from_fixed_point_int16
    rng = np.random.default_rng(0)
    codes = rng.integers(-32768, 32768, size=(37, 51, 3)).astype(np.int16)
    frame = np.full((64, 80, 3), -1.0, np.float32)
    box = (slice(10, 47), slice(20, 71))
    assert from_fixed_point_int16(codes, scale, offset, out=frame, box=box) is frame
    assert np.array_equal(frame[box], (codes / scale + offset).astype(np.float32))
    outside = np.ones(frame.shape[:2], bool)
    outside[box] = False
    assert (frame[outside] == -1.0).all()
    plane = np.zeros((64, 80), np.float32)  # a 2D frame, the box at its corner
    from_fixed_point_int16(codes[..., 0], scale, offset, out=plane, box=(slice(27, None),
                                                                           slice(None, 51)))
    assert np.array_equal(plane[27:, :51], (codes[..., 0] / scale + offset).astype(np.float32))
    with pytest.raises(ParameterError, match="does not fit"):
        from_fixed_point_int16(codes, scale, offset, out=frame, box=(slice(0, 5), box[1]))
    with pytest.raises(ParameterError, match="C-contiguous"):
        from_fixed_point_int16(codes, scale, offset, out=frame[:, ::2])
