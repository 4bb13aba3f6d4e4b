"""Triangle rasterisation in image space, with barycentric interpolation.

This is the core of the paper's Step 1 (a 3D image ``I3D(u) = x``) and is
also used to render synthetic textures and to sample piecewise-affine warps.
Pixel centres follow ``schemas/conventions.md``: pixel ``[row, col]`` is
centred on ``(x, y) = (col, row)``.
"""
from __future__ import annotations

import numba
import numpy as np

from ..errors import ParameterError

# Pixels exactly on a shared edge belong to both triangles; the later face
# wins. A small tolerance keeps pixels on an edge from falling through the
# crack between two triangles because of rounding (the weights are
# normalised, so the tolerance is relative to the triangle's size).
_EDGE_EPS = 1e-9

# Twice the signed area (px^2) at or below which a triangle is degenerate.
DEGENERATE_AREA_PX2 = 1e-12


@numba.njit(cache=True, nogil=True, inline="always")
def _setup(points, faces, f, height, width):
    """Corner coordinates, 1 / (2 * signed area) and the clipped pixel bbox.

    Returns ``ok = False`` for degenerate, non-finite or off-image faces.
    """
    a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
    ax, ay = points[a, 0], points[a, 1]
    bx, by = points[b, 0], points[b, 1]
    cx, cy = points[c, 0], points[c, 1]
    area = (bx - ax) * (cy - ay) - (by - ay) * (cx - ax)
    # Written so that NaN or infinite corners also fail the test.
    ok = abs(area) > DEGENERATE_AREA_PX2 and abs(area) < np.inf
    inv_area = 1.0 / area if ok else 0.0
    # Clip both ends in floating point before converting: a float beyond
    # the integer range converts to an undefined value (LLVM's fptosi), so a
    # face far off the image must become an empty box, not a wrapped one.
    x0 = int(np.ceil(min(max(min(ax, bx, cx), 0.0), float(width)))) if ok else 0
    x1 = int(np.floor(max(min(max(ax, bx, cx), width - 1.0), -1.0))) if ok else -1
    y0 = int(np.ceil(min(max(min(ay, by, cy), 0.0), float(height)))) if ok else 0
    y1 = int(np.floor(max(min(max(ay, by, cy), height - 1.0), -1.0))) if ok else -1
    return ok, ax, ay, bx, by, cx, cy, inv_area, x0, x1, y0, y1


@numba.njit(cache=True, nogil=True)
def _rasterise(points, faces, height, width, face_index, barycentric):
    for f in range(faces.shape[0]):
        ok, ax, ay, bx, by, cx, cy, inv_area, x0, x1, y0, y1 = _setup(
            points, faces, f, height, width)
        if not ok or x0 > x1 or y0 > y1:
            continue
        # Edge functions are affine in x: step them along each row instead
        # of re-evaluating, and restart from an exact value on every row.
        dwa = (by - cy) * inv_area
        dwb = (cy - ay) * inv_area
        for y in range(y0, y1 + 1):
            fx, fy = float(x0), float(y)
            wa = ((bx - fx) * (cy - fy) - (by - fy) * (cx - fx)) * inv_area
            wb = ((cx - fx) * (ay - fy) - (cy - fy) * (ax - fx)) * inv_area
            inside = False
            for x in range(x0, x1 + 1):
                wc = 1.0 - wa - wb
                if wa >= -_EDGE_EPS and wb >= -_EDGE_EPS and wc >= -_EDGE_EPS:
                    inside = True
                    face_index[y, x] = f
                    barycentric[y, x, 0] = wa
                    barycentric[y, x, 1] = wb
                    barycentric[y, x, 2] = wc
                elif inside:
                    break  # a triangle's row is one run of pixels
                wa += dwa
                wb += dwb


@numba.njit(cache=True, nogil=True)
def _rasterise_interpolate(points, faces, faces_attr, attributes, height, width,
                           face_index, out):
    # The same arithmetic as _rasterise followed by _interpolate, so the two
    # paths agree bit for bit, but with no barycentric buffer.
    channels = attributes.shape[1]
    for f in range(faces.shape[0]):
        ok, ax, ay, bx, by, cx, cy, inv_area, x0, x1, y0, y1 = _setup(
            points, faces, f, height, width)
        if not ok or x0 > x1 or y0 > y1:
            continue
        ia, ib, ic = faces_attr[f, 0], faces_attr[f, 1], faces_attr[f, 2]
        dwa = (by - cy) * inv_area
        dwb = (cy - ay) * inv_area
        for y in range(y0, y1 + 1):
            fx, fy = float(x0), float(y)
            wa = ((bx - fx) * (cy - fy) - (by - fy) * (cx - fx)) * inv_area
            wb = ((cx - fx) * (ay - fy) - (cy - fy) * (ax - fx)) * inv_area
            inside = False
            for x in range(x0, x1 + 1):
                wc = 1.0 - wa - wb
                if wa >= -_EDGE_EPS and wb >= -_EDGE_EPS and wc >= -_EDGE_EPS:
                    inside = True
                    face_index[y, x] = f
                    for k in range(channels):
                        out[y, x, k] = (wa * attributes[ia, k] + wb * attributes[ib, k]
                                        + wc * attributes[ic, k])
                elif inside:
                    break
                wa += dwa
                wb += dwb


@numba.njit(cache=True, nogil=True, inline="always")
def _code(value, offset, scale):
    """_fixed_point's encoding of one float64 value rounded to float32."""
    return np.int16(np.rint((np.float32(value) - offset) * scale))


@numba.njit(cache=True, nogil=True)
def _rasterise_fixed_point(points, faces, faces_xyz, xyz, height, width, offset, scale,
                           planes, mask):
    # _rasterise_interpolate's arithmetic for three channels, each value
    # rounded to float32 and encoded with _fixed_point's float32 arithmetic,
    # so the codes are bit-identical to fixed_point_int16 of that kernel's
    # output; but no float32 image is written and read back. planes is
    # (3, height, width): x, y, z as the stored chunks hold them.
    n_ccw = n_cw = 0
    for f in range(faces.shape[0]):
        ok, ax, ay, bx, by, cx, cy, inv_area, x0, x1, y0, y1 = _setup(
            points, faces, f, height, width)
        if not ok:
            continue
        # Pixel y runs down while t runs up: a negative pixel-space area is
        # counter-clockwise in (s, t), as in d3dfacs.geometry.image3d._winding.
        if inv_area < 0:
            n_ccw += 1
        else:
            n_cw += 1
        if x0 > x1 or y0 > y1:
            continue
        ia, ib, ic = faces_xyz[f, 0], faces_xyz[f, 1], faces_xyz[f, 2]
        # Loaded once per face: the compiler cannot tell that the stores to
        # planes never change xyz, so it would reload them at every pixel.
        ax0, ax1, ax2 = np.float64(xyz[ia, 0]), np.float64(xyz[ia, 1]), np.float64(xyz[ia, 2])
        bx0, bx1, bx2 = np.float64(xyz[ib, 0]), np.float64(xyz[ib, 1]), np.float64(xyz[ib, 2])
        cx0, cx1, cx2 = np.float64(xyz[ic, 0]), np.float64(xyz[ic, 1]), np.float64(xyz[ic, 2])
        dwa = (by - cy) * inv_area
        dwb = (cy - ay) * inv_area
        for y in range(y0, y1 + 1):
            fx, fy = float(x0), float(y)
            wa = ((bx - fx) * (cy - fy) - (by - fy) * (cx - fx)) * inv_area
            wb = ((cx - fx) * (ay - fy) - (cy - fy) * (ax - fx)) * inv_area
            inside = False
            for x in range(x0, x1 + 1):
                wc = 1.0 - wa - wb
                if wa >= -_EDGE_EPS and wb >= -_EDGE_EPS and wc >= -_EDGE_EPS:
                    inside = True
                    mask[y, x] = True
                    planes[0, y, x] = _code(wa * ax0 + wb * bx0 + wc * cx0, offset, scale)
                    planes[1, y, x] = _code(wa * ax1 + wb * bx1 + wc * cx1, offset, scale)
                    planes[2, y, x] = _code(wa * ax2 + wb * bx2 + wc * cx2, offset, scale)
                elif inside:
                    break
                wa += dwa
                wb += dwb
    return n_ccw, n_cw


@numba.njit(cache=True, nogil=True)
def _interpolate(face_index, barycentric, faces, attributes, fill, out):
    height, width = face_index.shape
    channels = attributes.shape[1]
    for y in range(height):
        for x in range(width):
            f = face_index[y, x]
            if f < 0:
                for k in range(channels):
                    out[y, x, k] = fill
                continue
            a, b, c = faces[f, 0], faces[f, 1], faces[f, 2]
            wa, wb, wc = barycentric[y, x, 0], barycentric[y, x, 1], barycentric[y, x, 2]
            for k in range(channels):
                out[y, x, k] = (wa * attributes[a, k] + wb * attributes[b, k]
                                + wc * attributes[c, k])


#: The largest code magnitude a fixed-point write stores. The range is
#: symmetric, ``offset +- 32767 * step``: -32768 is never a value's code.
FIXED_POINT_MAX_CODE = 32767
#: The code of "no value here" (a 3D image's uncovered pixels): the CF
#: ``_FillValue`` of the stored arrays, so that plain xarray decodes it to
#: NaN, and what :func:`from_fixed_point_int16` decodes to 0.0.
FIXED_POINT_MISSING_CODE = -32768


@numba.njit(cache=True, nogil=True)
def _fixed_point(values, offset, scale, out):
    # The range is tested on the rounded float before the cast: converting
    # a float outside int16 (or NaN) is undefined behaviour (LLVM's fptosi;
    # C and NumPy alike), and its result differs between CPUs.
    for i in range(values.shape[0]):
        q = np.rint((values[i] - offset) * scale)
        if not (q >= -32767.0 and q <= 32767.0):
            return i
        out[i] = np.int16(q)
    return -1


def fixed_point_range_mm(offset: float, scale: float) -> tuple[float, float]:
    """The storable values ``offset +- 32767 / scale`` of a fixed-point encoding."""
    half = FIXED_POINT_MAX_CODE / float(scale)
    return float(offset) - half, float(offset) + half


class FixedPointRangeError(ParameterError):
    """A value a fixed-point write cannot store; nothing was written."""


def fixed_point_range_error(source: str, where, value, offset: float,
                            scale: float) -> FixedPointRangeError:
    """The one-line error for ``source[where] = value`` outside the range."""
    lo, hi = fixed_point_range_mm(offset, scale)
    return FixedPointRangeError(
        f"{source}{list(where)} = {float(value)!r} is outside the storable range "
        f"[{lo:.2f}, {hi:.2f}] (offset {float(offset):g} +- {FIXED_POINT_MAX_CODE} x "
        f"{1.0 / float(scale):g}); nothing was written: store with a larger step or an "
        f"offset near the data")


def fixed_point_int16(values: np.ndarray, offset: float, scale: float, *,
                      source: str = "values") -> np.ndarray:
    """``round_half_even((values - offset) * scale)`` as int16, in one pass.

    Bit-identical to NumPy's ``np.around((v - offset) * scale).astype(int16)``
    on a float32 array with Python-float ``offset``/``scale`` (NumPy does
    that arithmetic in float32, so this does too), without its three
    temporaries: at 1024x1280x3 it is the difference between ~45 ms and a
    few ms per frame, for every value whose code is within
    +-:data:`FIXED_POINT_MAX_CODE`. Any other value (or NaN) is refused: a
    cast would give an undefined, machine-dependent code.

    Parameters
    ----------
    values : float32 array, any shape
    offset, scale : float
        Stored integer = round((value - offset) * scale).
    source : str
        Name of the array, for the error message.

    Returns
    -------
    int16 array of ``values``' shape.

    Raises
    ------
    FixedPointRangeError
        (a ``ParameterError``) naming the first value outside
        :func:`fixed_point_range_mm` (or not finite), its index and the range.
    """
    values = np.ascontiguousarray(values, dtype=np.float32)
    out = np.empty(values.shape, dtype=np.int16)
    bad = _fixed_point(values.reshape(-1), np.float32(offset), np.float32(scale),
                       out.reshape(-1))
    if bad >= 0:
        where = np.unravel_index(int(bad), values.shape) if values.ndim else ()
        raise fixed_point_range_error(source, [int(i) for i in where],
                                      values.reshape(-1)[bad], offset, scale)
    return out


@numba.njit(cache=True, nogil=True)
def _from_fixed_point(stored, scale, offset, out, row0, col0):
    """``out[row0 + i, col0 + j] = float32(stored[i, j] / scale + offset)``
    (float64 arithmetic); each row a contiguous slice, so the loop vectorises."""
    n = stored.shape[1]
    for i in range(stored.shape[0]):
        row = out[row0 + i, col0:col0 + n]
        src = stored[i]
        for j in range(n):
            value = np.float32(np.float64(src[j]) / scale + offset)
            # FIXED_POINT_MISSING_CODE (no surface): 0.0, as a select, not a branch.
            row[j] = np.float32(0.0) if src[j] == -32768 else value


def from_fixed_point_int16(stored: np.ndarray, scale: float, offset: float, *,
                           out: np.ndarray | None = None, box=None) -> np.ndarray:
    """``float32(stored / scale + offset)`` (the division and sum in float64),
    in one pass: the package's one fixed-point decoder.

    Bit-identical to NumPy's ``(stored / scale + offset).astype(float32)``
    on an integer array with Python-float ``scale``/``offset`` (NumPy does
    that arithmetic in float64), without its two float64 temporaries;
    :data:`FIXED_POINT_MISSING_CODE` (an uncovered pixel) decodes to 0.0,
    the value the reading API documents there.
    :class:`d3dfacs.geometry.image3d.FixedPointArray` reads with it, and so
    do the 3D image views (``transforms/views``), straight into a frame.

    Parameters
    ----------
    stored : integer array, any shape
    scale, offset : float
        ``value = stored / scale + offset`` (``scale = 1 / scale_factor``).
    out : C-contiguous float32 array, optional
        Decode into ``out[box]`` (or all of ``out``) rather than a new array;
        the rest of ``out`` is left as it is.
    box : (slice, slice), optional
        Step-1 slices of ``out``'s first two axes with ``out[box].shape ==
        stored.shape`` (a covered box of a frame).

    Returns
    -------
    float32 array: ``out`` if given, else a new array of ``stored``'s shape.
    """
    stored = np.ascontiguousarray(stored)
    if out is None:
        out = np.empty(stored.shape, dtype=np.float32)
    if out.dtype != np.float32 or not out.flags.c_contiguous:
        raise ParameterError(f"out must be a C-contiguous float32 array, got {out.dtype}"
                             f"{'' if out.flags.c_contiguous else ' (strided)'}")
    row0 = col0 = 0
    if box is not None:
        if out.ndim < 2 or len(box) != 2 or any(s.step not in (None, 1) for s in box):
            raise ParameterError(f"box must be two step-1 slices of out {out.shape}")
        row0, col0 = (s.indices(n)[0] for s, n in zip(box, out.shape))
        target = out[box].shape
    else:
        target = out.shape
    if tuple(target) != stored.shape:
        raise ParameterError(f"stored {stored.shape} does not fit out {out.shape}"
                             f"{'' if box is None else f' at {box}'}")
    if stored.ndim < 2:
        rows, cols = out.reshape(1, -1), stored.reshape(1, -1)
    else:
        inner = int(np.prod(out.shape[2:], dtype=np.int64))
        rows, cols, col0 = out.reshape(out.shape[0], -1), \
            stored.reshape(stored.shape[0], -1), col0 * inner
    if stored.size:
        _from_fixed_point(cols, float(scale), float(offset), rows, row0, col0)
    return out


def rasterise_faces(points_px: np.ndarray, faces: np.ndarray,
                    shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Find which triangle covers each pixel centre, and where within it.

    Parameters
    ----------
    points_px : (n_points, 2) float array
        Triangle corners as ``(x, y)`` pixels.
    faces : (n_faces, 3) int array
        0-based indices into ``points_px``. Either winding is accepted;
        degenerate (zero-area) triangles and those with NaN corners cover
        nothing.
    shape : (height, width)

    Returns
    -------
    face_index : (height, width) int32
        Covering face, or -1.
    barycentric : (height, width, 3) float64
        Weights of the face's three corners at the pixel centre (zero where
        ``face_index`` is -1).
    """
    height, width = _shape(shape)
    points_px = _points(points_px)
    faces = _faces(faces, len(points_px), "faces")
    face_index = np.full((height, width), -1, dtype=np.int32)
    barycentric = np.zeros((height, width, 3), dtype=np.float64)
    _rasterise(points_px, faces, height, width, face_index, barycentric)
    return face_index, barycentric


def interpolate(face_index: np.ndarray, barycentric: np.ndarray, faces: np.ndarray,
                attributes: np.ndarray, *, fill: float = 0.0,
                dtype=np.float32) -> np.ndarray:
    """Interpolate per-corner attributes at every rasterised pixel.

    Parameters
    ----------
    face_index, barycentric
        From :func:`rasterise_faces`.
    faces : (n_faces, 3) int array
        Indices into ``attributes`` of each face's corners. This may differ
        from the faces that were rasterised (for example, rasterise the
        texture-coordinate faces and interpolate xyz through the vertex
        faces), but must have the same number of rows.
    attributes : (n, channels) float array
    fill : float
        Value where no face covers the pixel.

    Returns
    -------
    (height, width, channels) array of ``dtype``
    """
    attributes = np.ascontiguousarray(attributes, dtype=np.float64)
    if attributes.ndim == 1:
        attributes = attributes[:, None]
    faces = _faces(faces, len(attributes), "faces")
    if len(faces) <= int(face_index.max(initial=-1)):
        raise ParameterError(f"face_index refers to face {int(face_index.max())} "
                             f"but there are only {len(faces)} faces")
    out = np.empty(face_index.shape + (attributes.shape[1],), dtype=dtype)
    _interpolate(face_index, barycentric, faces, attributes, fill, out)
    return out


def rasterise_interpolate(points_px: np.ndarray, faces: np.ndarray,
                          faces_attr: np.ndarray, attributes: np.ndarray,
                          shape: tuple[int, int], *, fill: float = 0.0,
                          dtype=np.float32) -> tuple[np.ndarray, np.ndarray]:
    """Rasterise triangles and interpolate attributes in one pass.

    Equal, value for value, to :func:`rasterise_faces` followed by
    :func:`interpolate`, but without the ``(height, width, 3)`` float64
    barycentric buffer, so about twice as fast on paper-size frames.

    Parameters
    ----------
    points_px : (n_points, 2) float array
        Triangle corners as ``(x, y)`` pixels.
    faces : (n_faces, 3) int array
        Indices into ``points_px`` of the triangles to rasterise. Either
        winding is accepted; degenerate triangles cover nothing.
    faces_attr : (n_faces, 3) int array
        Indices into ``attributes`` of the same triangles' corners (for
        example vertex faces, when ``faces`` are texture-coordinate faces).
    attributes : (n, channels) float array
        Interpolated in float64 and rounded to ``dtype`` once.
    shape : (height, width)
    fill : float
        Value where no face covers the pixel.

    Returns
    -------
    face_index : (height, width) int32
        Covering face, or -1. Where faces overlap, the later one wins.
    values : (height, width, channels) array of ``dtype``
    """
    height, width = _shape(shape)
    points_px = _points(points_px)
    faces = _faces(faces, len(points_px), "faces")
    attributes = np.ascontiguousarray(attributes, dtype=np.float64)
    if attributes.ndim == 1:
        attributes = attributes[:, None]
    faces_attr = _faces(faces_attr, len(attributes), "faces_attr")
    if faces_attr.shape != faces.shape:
        raise ParameterError(f"faces_attr has shape {faces_attr.shape} but faces has "
                             f"shape {faces.shape}; they must describe the same triangles")
    face_index = np.full((height, width), -1, dtype=np.int32)
    shape_out = (height, width, attributes.shape[1])
    values = np.zeros(shape_out, dtype=dtype) if fill == 0 else np.full(shape_out, fill, dtype=dtype)
    _rasterise_interpolate(points_px, faces, faces_attr, attributes, height, width,
                           face_index, values)
    return face_index, values


def rasterise_fixed_point(points_px: np.ndarray, faces: np.ndarray, faces_xyz: np.ndarray,
                          xyz: np.ndarray, shape: tuple[int, int], offset: float, scale: float,
                          *, codes: np.ndarray | None = None, mask: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """:func:`rasterise_interpolate` of xyz and :func:`fixed_point_int16`, in one pass.

    ``codes`` is bit-identical to ``fixed_point_int16(rasterise_interpolate(
    points_px, faces, faces_xyz, xyz, shape)[1], offset, scale)`` and
    ``mask`` to that ``face_index >= 0``, at the cost of the float kernel
    alone: no float32 image is made, then read back to be encoded.

    Interpolated values lie between their corners' (up to the edge
    tolerance), so every code fits int16 if every row of ``xyz`` is finite
    and within ``32766 / scale`` of ``offset``; callers must check that
    (:func:`d3dfacs.geometry.image3d.mesh_to_image3d_fixed_point` does), as a value
    outside the range would wrap.

    Parameters
    ----------
    points_px : (n_points, 2) float array
        Triangle corners as ``(x, y)`` pixels.
    faces, faces_xyz : (n_faces, 3) int arrays
        As ``faces``/``faces_attr`` of :func:`rasterise_interpolate`; int32
        is used without a copy.
    xyz : (n, 3) float array
        Interpolated in float64 (float32 is used without a copy and widened
        exactly), rounded to float32, then encoded.
    shape : (height, width)
    offset, scale : float
        Stored integer = round((value - offset) * scale), in float32.
        Every row of ``xyz`` must pass :func:`fixed_point_fits`, else
        :class:`FixedPointRangeError` is raised before anything is written.
    codes : (height, width, 3) int16 array, optional
        A ``codes`` this function returned, reused for the output (filled
        first), to save allocating and faulting in a fresh image per frame.
    mask : (height, width) bool array, optional
        Reused likewise.

    Returns
    -------
    codes : (height, width, 3) int16
        Uncovered pixels hold :data:`FIXED_POINT_MISSING_CODE`. A view of x, y, z planes
        (``codes.transpose(2, 0, 1)`` is C-contiguous), the order of the
        stored chunks (:func:`d3dfacs.geometry.image3d.image3d_array_kwargs`), so
        that zarr writes ``codes[None]`` as a whole chunk without a
        transposing copy.
    mask : (height, width) bool
        Pixels some non-degenerate face covers.
    n_ccw, n_cw : int
        Non-degenerate faces counter-clockwise and clockwise in OBJ
        ``(s, t)`` (:func:`d3dfacs.geometry.image3d.uv_face_orientation` > 0, < 0).
    """
    height, width = _shape(shape)
    points_px = _points(points_px)
    faces = _faces(faces, len(points_px), "faces", keep_int32=True)
    xyz = np.asarray(xyz)
    xyz = np.ascontiguousarray(xyz, dtype=xyz.dtype if xyz.dtype == np.float32 else np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ParameterError(f"xyz must have shape (n, 3), got {xyz.shape}")
    faces_xyz = _faces(faces_xyz, len(xyz), "faces_xyz", keep_int32=True)
    if faces_xyz.shape != faces.shape:
        raise ParameterError(f"faces_xyz has shape {faces_xyz.shape} but faces has "
                             f"shape {faces.shape}; they must describe the same triangles")
    if not fixed_point_fits(xyz, offset, scale):
        # The kernel casts without a test (it runs per pixel), so a value
        # outside the range would be undefined behaviour, not an error.
        bad = ~(np.abs(xyz.astype(np.float64) - offset) <= (FIXED_POINT_MAX_CODE - 1) / scale)
        row = int(np.argmax(bad.any(axis=1)))
        raise fixed_point_range_error("xyz", [row], xyz[row][bad[row]][0], offset, scale)
    offset32, scale32 = np.float32(offset), np.float32(scale)
    fill = np.int16(FIXED_POINT_MISSING_CODE)
    planes = _reuse(None if codes is None else codes.transpose(2, 0, 1), (3, height, width),
                    np.int16, fill)
    mask = _reuse(mask, (height, width), np.bool_, False)
    n_ccw, n_cw = _rasterise_fixed_point(points_px, faces, faces_xyz, xyz, height, width,
                                         offset32, scale32, planes, mask)
    return planes.transpose(1, 2, 0), mask, int(n_ccw), int(n_cw)


def fixed_point_fits(xyz: np.ndarray, offset: float, scale: float) -> bool:
    """Whether every value interpolated between rows of ``xyz`` surely encodes.

    Interpolated values lie between their corners' (barycentric weights
    are >= -1e-9 and sum to 1), so finite values within one step less than
    the range keep every interpolated value at least half a step inside
    it, whatever the float rounding. NaN fails both comparisons.
    """
    if not xyz.size:
        return True
    safe = (FIXED_POINT_MAX_CODE - 1) / float(scale)
    lo, hi = float(xyz.min()), float(xyz.max())
    return bool(hi - offset <= safe and offset - lo <= safe)


def _reuse(buffer, shape, dtype, fill) -> np.ndarray:
    """``buffer`` (a new array if None) filled with ``fill``; one of another
    shape, dtype or memory layout is refused, as the kernels index it raw."""
    if buffer is None:
        return np.full(shape, fill, dtype=dtype)
    if buffer.shape != shape or buffer.dtype != dtype or not buffer.flags.c_contiguous:
        raise ParameterError(f"output buffer must be a C-contiguous {np.dtype(dtype)} array "
                             f"of shape {shape}, got {buffer.dtype} {buffer.shape}")
    buffer.fill(fill)
    return buffer


def _shape(shape) -> tuple[int, int]:
    if len(shape) != 2 or int(shape[0]) < 1 or int(shape[1]) < 1:
        raise ParameterError(f"shape must be (height, width) with both >= 1, got {shape!r}")
    return int(shape[0]), int(shape[1])


def _points(points_px) -> np.ndarray:
    points_px = np.ascontiguousarray(points_px, dtype=np.float64)
    if points_px.ndim != 2 or points_px.shape[1] != 2:
        raise ParameterError(f"points_px must have shape (n, 2), got {points_px.shape}")
    return points_px


def _faces(faces, n_points: int, name: str, *, keep_int32: bool = False) -> np.ndarray:
    """Contiguous int64 faces (or int32 ones as they are, with ``keep_int32``),
    checked to index ``n_points`` points.

    The kernels do not bounds-check, so a bad index must be caught here.
    """
    faces = np.asarray(faces)
    keep = keep_int32 and faces.dtype == np.int32
    faces = np.ascontiguousarray(faces, dtype=np.int32 if keep else np.int64)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ParameterError(f"{name} must have shape (n_faces, 3), got {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= n_points):
        bad = int(np.flatnonzero((faces < 0).any(1) | (faces >= n_points).any(1))[0])
        raise ParameterError(f"{name}[{bad}] = {faces[bad].tolist()} indexes outside "
                             f"0..{n_points - 1}")
    return faces


def uv_to_px(uvs: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """OBJ texture coordinates (t upward, in [0, 1]) to ``(x, y)`` pixels."""
    height, width = shape
    uvs = np.asarray(uvs, dtype=np.float64)
    return np.stack([uvs[:, 0] * width - 0.5, (1.0 - uvs[:, 1]) * height - 0.5], axis=1)


def px_to_uv(points_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Inverse of :func:`uv_to_px`."""
    height, width = shape
    points_px = np.asarray(points_px, dtype=np.float64)
    return np.stack([(points_px[:, 0] + 0.5) / width,
                     1.0 - (points_px[:, 1] + 0.5) / height], axis=1)
