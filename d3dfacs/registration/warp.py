"""Dense warp fields: resampling, composition, inversion and fold detection.

A warp field from frame ``a`` to frame ``b`` is a ``(rows, cols, 2)``
float32 array over the pixels of ``b``: ``warp[row, col] = (x, y)`` is the
position in ``a`` showing the same skin point as pixel ``(col, row)`` of
``b``. ``cv2.remap(image_a, warp[..., 0], warp[..., 1])`` therefore
resamples ``a`` into ``b``'s pixel grid. Pixel centres sit at integer
``(x, y) = (col, row)`` (``schemas/conventions.md``).
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from ..errors import ParameterError

_INTERPOLATION = {"nearest": cv2.INTER_NEAREST, "linear": cv2.INTER_LINEAR,
                  "cubic": cv2.INTER_CUBIC}
_BORDER = {"constant": cv2.BORDER_CONSTANT, "replicate": cv2.BORDER_REPLICATE,
           "reflect": cv2.BORDER_REFLECT_101}
# cv2.remap takes at most 4 channels and these depths.
_REMAP_DTYPES = (np.uint8, np.uint16, np.int16, np.float32, np.float64)


def check_warp(warp: np.ndarray, name: str = "warp") -> np.ndarray:
    """Return ``warp`` as a float32 ``(rows, cols, 2)`` array or raise."""
    warp = np.asarray(warp)
    if warp.ndim != 3 or warp.shape[2] != 2:
        raise ParameterError(f"{name}: expected a (rows, cols, 2) warp field, "
                             f"got shape {warp.shape}")
    return np.ascontiguousarray(warp, dtype=np.float32)


def identity_warp(shape: tuple[int, int]) -> np.ndarray:
    """The warp that maps every pixel onto itself.

    Parameters
    ----------
    shape : (rows, cols)

    Returns
    -------
    (rows, cols, 2) float32
        ``warp[r, c] = (c, r)``.
    """
    rows, cols = int(shape[0]), int(shape[1])
    y, x = np.mgrid[0:rows, 0:cols].astype(np.float32)
    return np.stack([x, y], axis=-1)


def warp_planes(warp, name: str = "warp") -> tuple[np.ndarray, np.ndarray]:
    """A warp's ``x`` and ``y`` planes, each ``(rows, cols)`` float32 and
    C-contiguous (what ``cv2.remap`` takes without a copy): split from a
    ``(rows, cols, 2)`` warp, or a pair of planes taken as they are."""
    if isinstance(warp, tuple):
        x, y = warp
        return np.ascontiguousarray(x, np.float32), np.ascontiguousarray(y, np.float32)
    warp = check_warp(warp, name)
    return np.ascontiguousarray(warp[..., 0]), np.ascontiguousarray(warp[..., 1])


@lru_cache(maxsize=4)
def identity_planes(rows: int, cols: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`identity_warp`'s ``x`` and ``y`` planes, (rows, cols) float32
    each: read-only broadcasts, shared by every caller of this shape."""
    x = np.broadcast_to(np.arange(cols, dtype=np.float32)[None, :], (rows, cols))
    y = np.broadcast_to(np.arange(rows, dtype=np.float32)[:, None], (rows, cols))
    return x, y


def resample(image: np.ndarray, warp: np.ndarray, *, interpolation: str = "linear",
             border: str = "constant", fill: float = 0.0) -> np.ndarray:
    """Resample ``image`` (frame ``a``) into the pixel grid of ``warp`` (frame ``b``).

    Parameters
    ----------
    image : (rows_a, cols_a[, channels]) array
        uint8 RGB, float32 xyz (mm), bool masks, or any numeric array.
    warp : (rows_b, cols_b, 2) float
        Positions in ``image`` (``(x, y)`` px) of every output pixel.
    interpolation : {"linear", "nearest", "cubic"}
    border : {"constant", "replicate", "reflect"}
        What lies outside ``image``; ``"constant"`` uses ``fill``.
    fill : float
        Outside value for ``border="constant"`` (ignored for masks, which
        are False outside).

    Returns
    -------
    (rows_b, cols_b[, channels]) array of ``image``'s dtype
        A bool mask comes back as the pixels whose linearly interpolated
        mask value is at least 0.5.

    Notes
    -----
    ``cv2.remap`` quantises sub-pixel positions to 1/32 px for the linear
    and cubic kernels; intensities therefore carry up to ~1/64 px of
    position error, far below the registration errors measured here.
    """
    warp = check_warp(warp)
    if interpolation not in _INTERPOLATION:
        raise ParameterError(f"interpolation must be one of {sorted(_INTERPOLATION)}, "
                             f"got {interpolation!r}")
    if border not in _BORDER:
        raise ParameterError(f"border must be one of {sorted(_BORDER)}, got {border!r}")
    image = np.asarray(image)
    if image.ndim not in (2, 3):
        raise ParameterError(f"image: expected (rows, cols[, channels]), got shape {image.shape}")
    if image.dtype == bool:
        values = resample(image.astype(np.float32), warp, interpolation=interpolation,
                          border=border, fill=0.0)
        return values >= 0.5
    dtype = image.dtype
    work = image if dtype.type in _REMAP_DTYPES else image.astype(np.float64)
    flags = dict(interpolation=_INTERPOLATION[interpolation], borderMode=_BORDER[border],
                 borderValue=(fill, fill, fill, fill))
    if work.ndim == 3 and work.shape[2] > 4:
        out = np.stack([cv2.remap(np.ascontiguousarray(work[..., k]), warp[..., 0],
                                  warp[..., 1], **flags)
                        for k in range(work.shape[2])], axis=-1)
    else:
        out = cv2.remap(np.ascontiguousarray(work), warp[..., 0], warp[..., 1], **flags)
        if work.ndim == 3 and out.ndim == 2:  # OpenCV drops a singleton channel axis
            out = out[..., None]
    if out.dtype != dtype and np.issubdtype(dtype, np.integer):
        return _cast_like(out, dtype)  # rounded and clipped: a bare cast is undefined out of range
    return out.astype(dtype, copy=False)


def _cast_like(values: np.ndarray, dtype) -> np.ndarray:
    """Float ``values`` as ``dtype``: integers rounded (half to even) and
    clipped, in float64, to the largest float below the type's bounds
    (float32 cannot hold int32's maximum, and a cast past it is undefined);
    NaN becomes 0."""
    dtype = np.dtype(dtype)
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        hi = np.nextafter(float(info.max) + 1.0, 0.0)
        values = np.clip(np.rint(np.nan_to_num(np.asarray(values, np.float64))),
                         float(info.min), hi)
    elif dtype == np.bool_:
        values = values >= 0.5
    return values.astype(dtype, copy=False)


def resample_masked(image, mask: np.ndarray, warp: np.ndarray, *,
                    min_weight: float = 0.5):
    """Resample only the covered pixels of ``image``; uncovered ones carry no weight.

    Plain bilinear resampling of a 3D image mixes the 0 stored at uncovered
    pixels into samples at a hole's or the scan's edge, pulling them toward
    the origin by up to half their distance from it (tens of mm). Here each
    sample is the bilinear average of its *covered* neighbours only
    (normalised convolution).

    Parameters
    ----------
    image : (rows_a, cols_a[, channels]) array, or a tuple of them
        Frame ``a``'s values (float32 xyz in mm, uint8 RGB, ...). A tuple
        resamples several images that share ``mask`` (the covered weights
        are computed once).
    mask : (rows_a, cols_a) bool
        Where ``image`` holds a value.
    warp : (rows_b, cols_b, 2) float
        Positions in ``a`` (``(x, y)`` px) of every output pixel.
    min_weight : float
        Covered bilinear weight (0-1] an output pixel needs to count as
        covered: 0.5 keeps the coverage of :func:`resample` on a mask,
        ``0.999`` demands all four neighbours.

    Returns
    -------
    values : (rows_b, cols_b[, channels]) array of ``image``'s dtype
        0 where not covered; a tuple of them for a tuple ``image``.
    covered : (rows_b, cols_b) bool
    """
    mask = np.asarray(mask, bool)
    images = tuple(np.asarray(i) for i in image) if isinstance(image, tuple) \
        else (np.asarray(image),)
    for one in images:
        if one.shape[:2] != mask.shape:
            raise ParameterError(f"image {one.shape} and mask {mask.shape} do not match")
    if not 0.0 < min_weight <= 1.0:
        raise ParameterError(f"min_weight must be in (0, 1], got {min_weight}")
    resampler = MaskedResampler(mask, warp, min_weight=min_weight)
    values = tuple(resampler(one) for one in images)
    return (values if isinstance(image, tuple) else values[0]), resampler.covered


class MaskedResampler:
    """:func:`resample_masked` of any number of images under one mask and warp.

    Output pixel ``p`` is the bilinear average of its *covered* neighbours,
    ``sum_k w_k c_k v_k / sum_k w_k c_k`` (``w_k`` bilinear weights at
    ``warp[p]``, ``c_k`` the 0/1 coverage), and 0 where the covered weight
    ``W = sum_k w_k c_k`` is below ``min_weight``.

    Where ``W = 1`` (every neighbour with weight is covered: all of a face
    but its edges) this is the plain bilinear sample, taken by one
    ``cv2.remap`` in the image's own dtype (int16 as offset uint16, the
    same integers): for uint8 and int16 ~2x faster than in float32, and rounded to the nearest level as the float average
    would be (cv2's fixed-point weights: a result may differ by 1 level at
    a half-level tie). Only the edge pixels (``min_weight <= W < 1``,
    ~1% of a face) are averaged in float32 and divided by ``W``.

    Parameters
    ----------
    mask : (rows_a, cols_a) bool
        Where the images hold a value.
    warp : (rows_b, cols_b, 2) float, or its ``(x, y)`` planes
        Positions in ``a`` (``(x, y)`` px) of every output pixel; a
        ``(n, 1, 2)`` warp samples ``n`` points. Planes (each ``(rows_b,
        cols_b)`` float32, C-contiguous) are used as they are.
    min_weight : float
        As :func:`resample_masked`.

    Attributes
    ----------
    covered : (rows_b, cols_b) bool
        ``W >= min_weight``.
    box : (slice, slice) or None
        The rows and columns of ``covered``'s bounding box (None: nothing covered).
    """

    def __init__(self, mask: np.ndarray, warp: np.ndarray, *, min_weight: float = 0.5):
        self.x, self.y = warp_planes(warp)
        self.coverage = np.asarray(mask, bool).astype(np.uint8)
        # A few points (Step 4's grid): every one averaged by gathering its four
        # neighbours, nothing done at the source's size.
        self._points = self.x.size * 8 <= self.coverage.size
        if self._points:
            indices, weights = self._neighbours(np.arange(self.x.size))
            weight = weights.sum(axis=0).reshape(self.x.shape)
        else:
            weight = self._remap(self.coverage.astype(np.float32))
        self.covered = weight >= min_weight
        self._weight, self._inverse = weight, None
        self._covered_u8 = self.covered.view(np.uint8)
        # Integer images are remapped only over the covered pixels' bounding
        # box (a face: ~2/3 of its UV map); all else is 0 anyway.
        rows, cols = np.flatnonzero(self.covered.any(1)), np.flatnonzero(self.covered.any(0))
        self.box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1)) \
            if len(rows) else None
        # W short of 1 by less than 1e-4: float rounding of a full weight, or an
        # uncovered neighbour whose weight the fixed-point (1/32 px) remap of
        # the interior rounds to 0 anyway; plain bilinear is exact there.
        edge = self.covered if self._points else self.covered & (weight < 1.0 - 1e-4)
        self._edge = np.flatnonzero(edge)
        self._edge_inverse = (1.0 / weight.reshape(-1)[self._edge]).astype(np.float32)
        self._edge_in_box = None
        # The edge pixels' neighbours, found once for every image.
        self._edge_neighbours = (indices[:, self._edge], weights[:, self._edge]) \
            if self._points else None

    def _remap(self, image: np.ndarray, box=(slice(None), slice(None)),
               scratch: bool = False) -> np.ndarray:
        """``image`` sampled at the warp's positions over the output pixels
        ``box``; with ``scratch`` an int16 ``image`` is flipped in place (and
        back) rather than copied."""
        # Float maps for every dtype: cv2 quantises them to 1/32 px for integer
        # images itself, and its int16 and fixed-point-map paths are the slow
        # ones (1024x1280x3 int16: 14 ms, as offset uint16 from float maps: 9).
        x, y = self.x[box], self.y[box]
        if image.dtype != np.int16:
            return cv2.remap(image, x, y, interpolation=cv2.INTER_LINEAR,
                             borderMode=cv2.BORDER_CONSTANT, borderValue=(0, 0, 0, 0))
        # Flipping the sign bit: int16 + 32768 as uint16, the same integers.
        sign, in_place = np.uint16(0x8000), scratch and image.flags.writeable
        if in_place:
            offset = image.view(np.uint16)
            offset ^= sign
        else:
            offset = image.view(np.uint16) ^ sign
        try:
            flipped = cv2.remap(offset, x, y, interpolation=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=(32768,) * 4)
        finally:
            if in_place:
                offset ^= sign  # the caller's values back
        flipped ^= sign
        return flipped.view(np.int16)

    def __call__(self, image: np.ndarray, *, overwrite_input: bool = False) -> np.ndarray:
        """``image (rows_a, cols_a[, channels])`` resampled: ``(rows_b, cols_b[,
        channels])`` of its dtype, 0 where not covered. ``overwrite_input``:
        ``image`` may serve as scratch space while this runs (an int16 image
        holds other values meanwhile, and its own after), saving a copy."""
        image = np.ascontiguousarray(image)
        if image.shape[:2] != self.coverage.shape:
            raise ParameterError(f"image {image.shape} and mask {self.coverage.shape} do not match")
        if image.dtype.type not in _REMAP_DTYPES:  # bool, int32, ...: via float32
            return _cast_like(self(image.astype(np.float32)), image.dtype)
        if image.ndim == 3 and image.shape[2] > 4:  # cv2.remap takes at most 4 channels
            return np.stack([self(image[..., k]) for k in range(image.shape[2])], axis=-1)
        channels = 1 if image.ndim == 2 else image.shape[2]
        shape = self.covered.shape + image.shape[2:]
        if image.dtype.kind == "f" and not self._points:
            return self._normalised(image, shape, channels)
        out = np.zeros(shape, image.dtype)
        if not self._points:
            if self.box is not None:
                out[self.box] = self.inside(image, overwrite_input=overwrite_input)
            return out
        if len(self._edge):
            out.reshape(-1, channels)[self._edge] = self._edge_values(image, channels)
        return out

    def inside(self, image: np.ndarray, *, overwrite_input: bool = False) -> np.ndarray:
        """An integer image resampled over :attr:`box` only: ``out[box]`` of
        :meth:`__call__`, ``(box_rows, box_cols[, channels])``, without
        making (or later copying) the whole frame (a few points: gathered
        as :meth:`__call__` does, then cut)."""
        if self._points and self.box is not None:
            return self(image)[self.box]
        image = np.ascontiguousarray(image)
        if self._points or self.box is None or image.dtype.kind not in "iu" or \
                image.dtype.type not in _REMAP_DTYPES or image.shape[:2] != self.coverage.shape:
            raise ParameterError("MaskedResampler.inside: an integer image of the mask's shape "
                                 "resampled over a covered frame")
        channels = 1 if image.ndim == 2 else image.shape[2]
        # Where W = 1 no uncovered neighbour has a weight (one below 1e-4 is 0
        # at cv2's 1/32 px): no need to zero them first; after, the uncovered
        # pixels are zeroed by a masked copy.
        values = self._remap(image, self.box, scratch=overwrite_input)
        covered = np.ascontiguousarray(self._covered_u8[self.box])
        rows, cols = (s.stop - s.start for s in self.box)
        values = cv2.bitwise_and(values, values, mask=covered).reshape(
            (rows, cols) + image.shape[2:])
        if len(self._edge):
            if self._edge_in_box is None:  # the edge pixels' flat indices in the box
                r, c = np.divmod(self._edge, self.covered.shape[1])
                self._edge_in_box = (r - self.box[0].start) * cols + (c - self.box[1].start)
            values.reshape(-1, channels)[self._edge_in_box] = self._edge_values(image, channels)
        return values

    def _edge_values(self, image: np.ndarray, channels: int) -> np.ndarray:
        """The normalised average at the edge pixels, in ``image``'s dtype."""
        edges = self._gather(image.reshape(image.shape[:2] + (channels,)))
        edges *= self._edge_inverse[:, None]
        return _cast_like(edges, image.dtype)

    def _normalised(self, image: np.ndarray, shape, channels: int) -> np.ndarray:
        """A float image: every pixel's remapped covered sum times ``1 / W``
        (0 where not covered), as the transforms computed it before the
        integer fast path (so the float results, and what the registrations
        derive from them, are unchanged)."""
        if self._inverse is None:
            self._inverse = np.zeros_like(self._weight)
            np.divide(1.0, self._weight, out=self._inverse, where=self.covered)
        zeroed = cv2.bitwise_and(image, image, mask=self.coverage).reshape(image.shape)
        summed = self._remap(zeroed.astype(np.float32, copy=False)).reshape(shape)
        inverse = self._inverse if channels == 1 else cv2.merge([self._inverse] * channels)
        values = cv2.multiply(summed, inverse.reshape(shape).astype(summed.dtype, copy=False))
        return values.reshape(shape).astype(image.dtype, copy=False)

    def _neighbours(self, where: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The four bilinear neighbours of output pixels ``where`` (flat
        indices): their flat source indices and weights ``w_k c_k`` (0 off
        the image or uncovered), each ``(4, len(where))``."""
        x, y = self.x.reshape(-1)[where], self.y.reshape(-1)[where]
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
        rows, cols = self.coverage.shape
        # Off-image (or non-finite) positions become -2 as floats, then cast:
        # casting NaN or a huge float is undefined; -2 is outside either way.
        x0, y0 = (np.where(np.isfinite(v), np.clip(v, -2.0, n + 1.0), -2.0).astype(np.intp)
                  for v, n in ((x0, cols), (y0, rows)))
        indices = np.empty((4, len(x)), np.intp)
        weights = np.empty((4, len(x)), np.float32)
        for k, (dx, dy, w) in enumerate(((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                                         (0, 1, (1 - fx) * fy), (1, 1, fx * fy))):
            xs, ys = x0 + dx, y0 + dy
            inside = (xs >= 0) & (xs < cols) & (ys >= 0) & (ys < rows)
            indices[k] = np.clip(ys, 0, rows - 1) * cols + np.clip(xs, 0, cols - 1)
            weights[k] = np.where(inside, w * self.coverage.reshape(-1)[indices[k]], 0)
        return indices, weights

    def _gather(self, image: np.ndarray) -> np.ndarray:
        """``sum_k w_k c_k v_k`` at the edge pixels, ``(n_edge, channels)``
        float32, from their four neighbours."""
        if self._edge_neighbours is None:
            self._edge_neighbours = self._neighbours(self._edge)
        indices, weights = self._edge_neighbours
        flat = image.reshape(-1, image.shape[2])
        total = weights[0][:, None] * flat[indices[0]]
        for k in range(1, 4):
            total += weights[k][:, None] * flat[indices[k]]
        return total


def compose(warp_a_to_b: np.ndarray, warp_b_to_c: np.ndarray) -> np.ndarray:
    """Chain two warps into the warp from ``a`` to ``c``.

    Parameters
    ----------
    warp_a_to_b : (rows_b, cols_b, 2) float
        Over ``b``'s pixels, positions in ``a``.
    warp_b_to_c : (rows_c, cols_c, 2) float
        Over ``c``'s pixels, positions in ``b``.

    Returns
    -------
    (rows_c, cols_c, 2) float32
        ``out[p] = warp_a_to_b(warp_b_to_c[p])``, interpolated bilinearly.
        Beyond ``b``'s edge the displacement of ``warp_a_to_b`` is held
        constant (replicated), so composing with the identity is exact and
        points just outside do not collapse to zero.
    """
    x, y = warp_planes(warp_a_to_b, "warp_a_to_b")
    ix, iy = identity_planes(*x.shape)
    return np.stack(compose_planes((x - ix, y - iy), warp_b_to_c), axis=-1)


def compose_displacement(displacement_a_to_b: np.ndarray, warp_b_to_c) -> np.ndarray:
    """:func:`compose` given ``warp_a_to_b - identity`` (what a compact warp
    decodes to first), or with ``warp_b_to_c`` as its ``(x, y)`` planes.

    Parameters
    ----------
    displacement_a_to_b : (rows_b, cols_b, 2) float32
        px.
    warp_b_to_c : (rows_c, cols_c, 2) float, or a pair of (rows_c, cols_c)
        float32 C-contiguous planes (``x``, ``y``: reused for many frames,
        cv2 copies strided maps on every call)

    Returns
    -------
    (rows_c, cols_c, 2) float32
    """
    planes = compose_planes(tuple(np.moveaxis(np.asarray(displacement_a_to_b, np.float32), -1, 0)),
                            warp_b_to_c)
    return np.stack(planes, axis=-1)


def compose_planes(displacement_a_to_b: tuple[np.ndarray, np.ndarray], warp_b_to_c):
    """:func:`compose_displacement` with the displacement as its ``x`` and
    ``y`` planes, returning the composed warp's planes (each ``(rows_c,
    cols_c)`` float32, C-contiguous: ready for another remap)."""
    x, y = warp_planes(warp_b_to_c, "warp_b_to_c")
    planes = []
    for base, d in zip((x, y), displacement_a_to_b):
        # Beyond b's edge the displacement is held (replicated), as compose()
        # documents; added in place (a new array would cost its page faults).
        moved = cv2.remap(np.ascontiguousarray(d), x, y, interpolation=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE).reshape(base.shape)
        moved += base
        planes.append(moved)
    return tuple(planes)


def invert_warp(warp: np.ndarray, *, iterations: int = 20) -> np.ndarray:
    """Approximate inverse of a smooth warp by fixed-point iteration.

    If ``warp`` maps ``b``'s pixels into ``a`` (``w(p) = p + d(p)``), the
    result maps ``a``'s pixels (same grid size) into ``b``: ``v(q)`` with
    ``w(v(q)) = q``, found by ``v <- q - d(v)``. This converges when the
    displacement's Jacobian has norm below 1 (no folds, moderate strain).

    Parameters
    ----------
    warp : (rows, cols, 2) float
    iterations : int

    Returns
    -------
    (rows, cols, 2) float32
    """
    warp = check_warp(warp)
    grid = identity_warp(warp.shape[:2])
    displacement = warp - grid
    inverse = grid - displacement
    for _ in range(int(iterations)):
        inverse = grid - resample(displacement, inverse, border="replicate")
    return inverse


def jacobian_determinant(warp: np.ndarray) -> np.ndarray:
    """Jacobian determinant of the mapping ``p -> warp[p]`` by forward differences.

    Parameters
    ----------
    warp : (rows, cols, 2) float

    Returns
    -------
    (rows, cols) float64
        ``det [[dX/dx, dX/dy], [dY/dx, dY/dy]]`` at each pixel, using the
        difference to the next column/row (the last column/row repeats the
        previous difference). 1 for the identity; <= 0 where the mapping
        folds over itself.
    """
    warp = np.asarray(check_warp(warp), dtype=np.float64)
    if warp.shape[0] < 2 or warp.shape[1] < 2:
        return np.ones(warp.shape[:2])
    # Differences by slicing (the last column/row repeats the one before; float32
    # inputs make these float64 differences exact, as np.diff's were).
    d_dx = np.empty_like(warp)
    np.subtract(warp[:, 1:], warp[:, :-1], out=d_dx[:, :-1])
    d_dx[:, -1] = d_dx[:, -2]
    d_dy = np.empty_like(warp)
    np.subtract(warp[1:], warp[:-1], out=d_dy[:-1])
    d_dy[-1] = d_dy[-2]
    return d_dx[..., 0] * d_dy[..., 1] - d_dy[..., 0] * d_dx[..., 1]


def fold_mask(warp) -> np.ndarray:
    """Pixels where the warp folds (Jacobian determinant <= 0).

    ``warp``: ``(rows, cols, 2)``, or its ``(x, y)`` planes.

    Returns
    -------
    (rows, cols) bool
        ``jacobian_determinant(warp) <= 0``, computed in one pass (the
        same float64 arithmetic, without its six full-size temporaries:
        every registered frame is checked, 25 ms -> ~3 ms at 1024x1280).
    """
    if isinstance(warp, tuple):
        x, y = warp_planes(warp)
    else:  # strided views: the kernel reads them in place, no copies
        warp = check_warp(warp)
        x, y = warp[..., 0], warp[..., 1]
    if x.shape[0] < 2 or x.shape[1] < 2:
        return np.zeros(x.shape, bool)
    from ._folds import fold_mask_kernel
    return fold_mask_kernel(x, y)


def count_folds(warp: np.ndarray, mask: np.ndarray | None = None) -> int:
    """Number of folded pixels, optionally only inside ``mask``.

    Parameters
    ----------
    warp : (rows, cols, 2) float, or its ``(x, y)`` planes
    mask : (rows, cols) bool, optional

    Returns
    -------
    int
    """
    folds = fold_mask(warp)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != folds.shape:
            raise ParameterError(f"mask shape {mask.shape} does not match warp "
                                 f"shape {folds.shape}")
        folds &= mask
    return int(np.count_nonzero(folds))
