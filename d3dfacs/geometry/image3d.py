"""UV-to-3D images, the paper's Step 1 (Section 4.1): ``I3D(u) = x``.

A 3D image has the shape of the UV texture map and holds, at every pixel
the mesh covers, the 3D point (mm) that the texture pixel is glued to. It is
made by rasterising the mesh's *texture-coordinate* triangles in the image
and interpolating the matching *vertex* triangles' positions
barycentrically, so it is exact for the mesh's piecewise-linear surface.

The module also fixes how 3D images are stored (:func:`image3d_array_kwargs`;
the measurements behind the choice are in ``schemas/image3d.md``) and
samples them back at sub-pixel positions (:func:`sample_image3d`).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

from ..errors import ParameterError
from .raster import (DEGENERATE_AREA_PX2, FIXED_POINT_MAX_CODE, FIXED_POINT_MISSING_CODE,
                     fixed_point_fits, fixed_point_int16, from_fixed_point_int16,
                     rasterise_fixed_point, rasterise_interpolate, uv_to_px)

#: The default storage precision of 3D images (mm per int16 step).
DEFAULT_PRECISION_MM = 0.01

#: Names of the default bounded-error and lossless encodings in
#: :func:`encoding_candidates`.
DEFAULT_ENCODING = "int16-planar-lz4"
LOSSLESS_ENCODING = "float32-planar-lz4"

_INT16_MAX = FIXED_POINT_MAX_CODE


@dataclass(frozen=True)
class Image3D:
    """A UV-to-3D image of one mesh.

    Attributes
    ----------
    xyz_mm : (rows, cols, 3) float32
        Surface point at each pixel centre, mm; 0 where ``mask`` is False.
    mask : (rows, cols) bool
        Pixels whose centre some non-degenerate UV triangle covers.
    face_index : (rows, cols) int32
        The covering face (index into ``faces_v``), or -1.
    n_degenerate_faces : int
        Faces of zero (or non-finite) area in UV; they cover nothing.
    n_flipped_faces : int
        Non-degenerate faces wound against the majority in UV (folds in the
        parameterisation); they are rasterised like the others.
    coverage : float
        Fraction of pixels covered, ``mask.mean()``.
    """

    xyz_mm: np.ndarray
    mask: np.ndarray
    face_index: np.ndarray
    n_degenerate_faces: int
    n_flipped_faces: int
    coverage: float


def uv_face_orientation(uvs: np.ndarray, faces_vt: np.ndarray,
                        shape: tuple[int, int]) -> np.ndarray:
    """Winding of each texture-coordinate triangle.

    Parameters
    ----------
    uvs : (m, 2) float array
        OBJ texture coordinates ``(s, t)``, ``t`` upward.
    faces_vt : (n_faces, 3) int array
    shape : (rows, cols)
        The image the triangles will be rasterised in; the degenerate test
        is made in its pixels, as the rasteriser makes it.

    Returns
    -------
    (n_faces,) int8
        +1 for counter-clockwise in ``(s, t)`` (the OBJ convention for a face
        seen from outside), -1 for clockwise, 0 for degenerate (twice the
        area at most ``DEGENERATE_AREA_PX2`` px^2, or a non-finite corner).
    """
    return _winding(uv_to_px(uvs, shape), faces_vt)


def _winding(points_px: np.ndarray, faces: np.ndarray) -> np.ndarray:
    p = points_px[np.asarray(faces, dtype=np.int64)]
    area2_px = ((p[:, 1, 0] - p[:, 0, 0]) * (p[:, 2, 1] - p[:, 0, 1])
                - (p[:, 1, 1] - p[:, 0, 1]) * (p[:, 2, 0] - p[:, 0, 0]))
    ok = (np.abs(area2_px) > DEGENERATE_AREA_PX2) & np.isfinite(area2_px)
    # Pixel y runs down while t runs up, so the pixel-space sign is reversed.
    return np.where(ok, -np.sign(area2_px), 0).astype(np.int8)


def mesh_to_image3d(vertices_mm: np.ndarray, uvs: np.ndarray, faces_v: np.ndarray,
                    faces_vt: np.ndarray | None, shape: tuple[int, int]) -> Image3D:
    """Make the UV-to-3D image of a textured triangle mesh.

    Parameters
    ----------
    vertices_mm : (n, 3) float array
        Vertex positions, mm.
    uvs : (m, 2) float array
        OBJ texture coordinates ``(s, t)`` in [0, 1], ``t`` upward. Pixel
        ``[row, col]`` samples ``s = (col + 0.5) / cols``,
        ``t = 1 - (row + 0.5) / rows`` (``schemas/conventions.md``).
    faces_v : (n_faces, 3) int array
        Vertex indices of each triangle.
    faces_vt : (n_faces, 3) int array or None
        Texture-coordinate indices of the same triangles; they differ from
        ``faces_v`` at seams, where one vertex has several ``vt``. ``None``
        means the OBJ has one ``vt`` per vertex (``faces_vt = faces_v``).
    shape : (rows, cols)
        UV image size, e.g. ``(1024, 1280)``.

    Returns
    -------
    Image3D

    Notes
    -----
    A pixel centre on an edge shared by two triangles belongs to both and
    the later face is kept; both give the same point when the edge's
    vertices are shared in ``faces_v``. Where UV triangles overlap (flipped
    faces fold the parameterisation over itself) the later face wins, too.
    """
    vertices_mm, uvs, faces_v, faces_vt = _mesh_arrays(
        np.asarray(vertices_mm, dtype=np.float64), np.asarray(uvs, dtype=np.float64),
        np.asarray(faces_v, dtype=np.int64),
        None if faces_vt is None else np.asarray(faces_vt, dtype=np.int64))
    points_px = uv_to_px(uvs, shape)
    face_index, xyz_mm = rasterise_interpolate(points_px, faces_vt, faces_v, vertices_mm,
                                               shape)
    winding = _winding(points_px, faces_vt)
    n_ccw, n_cw = int((winding > 0).sum()), int((winding < 0).sum())
    mask = face_index >= 0
    return Image3D(
        xyz_mm=xyz_mm,
        mask=mask,
        face_index=face_index,
        n_degenerate_faces=int((winding == 0).sum()),
        n_flipped_faces=_n_flipped(n_ccw, n_cw),
        coverage=float(mask.mean()),
    )


def _mesh_arrays(vertices_mm, uvs, faces_v, faces_vt):
    """The mesh arrays as arrays of checked shapes (``faces_vt`` None means
    ``faces_v``); dtypes are left as they are."""
    vertices_mm, uvs, faces_v = np.asarray(vertices_mm), np.asarray(uvs), np.asarray(faces_v)
    if vertices_mm.ndim != 2 or vertices_mm.shape[1] != 3:
        raise ParameterError(f"vertices_mm must have shape (n, 3), got {vertices_mm.shape}")
    if uvs.ndim != 2 or uvs.shape[1] != 2:
        raise ParameterError(f"uvs must have shape (m, 2), got {uvs.shape}")
    faces_vt = faces_v if faces_vt is None else np.asarray(faces_vt)
    if faces_vt.shape != faces_v.shape:
        raise ParameterError(f"faces_vt has shape {faces_vt.shape} but faces_v has shape "
                             f"{faces_v.shape}; they must list the same triangles")
    return vertices_mm, uvs, faces_v, faces_vt


def _n_flipped(n_ccw: int, n_cw: int) -> int:
    """Faces wound against the majority; on a tie the OBJ convention
    (counter-clockwise) counts as correct."""
    return n_ccw if n_cw > n_ccw else n_cw


@dataclass(frozen=True)
class FixedPointImage3D:
    """A UV-to-3D image of one mesh, already in its stored int16 encoding.

    Attributes
    ----------
    codes : (rows, cols, 3) int16
        ``round((xyz_mm - offset_mm) / precision_mm)``, the stored values of
        :func:`image3d_array_kwargs`; uncovered pixels hold
        :data:`~d3dfacs.geometry.raster.FIXED_POINT_MISSING_CODE`, the
        arrays' CF ``_FillValue`` (plain xarray reads NaN there).
    mask, n_degenerate_faces, n_flipped_faces, coverage
        As in :class:`Image3D`.
    """

    codes: np.ndarray
    mask: np.ndarray
    n_degenerate_faces: int
    n_flipped_faces: int
    coverage: float


def mesh_to_image3d_fixed_point(vertices_mm: np.ndarray, uvs: np.ndarray, faces_v: np.ndarray,
                                faces_vt: np.ndarray | None, shape: tuple[int, int],
                                precision_mm: float = DEFAULT_PRECISION_MM,
                                offset_mm: float = 0.0, *, source: str = "xyz_mm",
                                out: FixedPointImage3D | None = None) -> FixedPointImage3D:
    """:func:`mesh_to_image3d`, :func:`check_image3d_range` and the int16
    encoding of :class:`FixedPointArray`, in one pass over the image.

    ``codes`` is bit-identical to ``FixedPointArray.encode(mesh_to_image3d(
    ...).xyz_mm)`` for an array of ``precision_mm``/``offset_mm``, and the
    other fields equal :func:`mesh_to_image3d`'s; at 1024x1280 it costs
    about half as much CPU, as no float32 image is made and scanned twice.

    Parameters
    ----------
    vertices_mm, uvs, faces_v, faces_vt, shape
        As for :func:`mesh_to_image3d` (float32 vertices and int32 faces are
        used without copies).
    precision_mm : float
        Fixed-point step, mm (> 0).
    offset_mm : float
        Centre of the storable range, mm.
    source : str
        Name used in the range error's message.
    out : FixedPointImage3D, optional
        An earlier result of the same shape whose arrays are reused (and
        overwritten): saves allocating two images per frame.

    Returns
    -------
    FixedPointImage3D

    Raises
    ------
    ParameterError
        As :func:`check_image3d_range` would, for a value outside the
        storable range or not finite.
    """
    if not precision_mm or not precision_mm > 0:
        raise ParameterError(f"precision_mm must be > 0, got {precision_mm!r}")
    vertices_mm, uvs, faces_v, faces_vt = _mesh_arrays(vertices_mm, uvs, faces_v, faces_vt)
    if fixed_point_fits(vertices_mm, offset_mm, 1.0 / precision_mm):
        points_px = uv_to_px(uvs, shape)
        codes, mask, n_ccw, n_cw = rasterise_fixed_point(
            points_px, faces_vt, faces_v, vertices_mm, shape, offset_mm, 1.0 / precision_mm,
            codes=None if out is None else out.codes, mask=None if out is None else out.mask)
        n_faces = len(faces_v)
        return FixedPointImage3D(codes=codes, mask=mask,
                                 n_degenerate_faces=n_faces - n_ccw - n_cw,
                                 n_flipped_faces=_n_flipped(n_ccw, n_cw),
                                 coverage=np.count_nonzero(mask) / mask.size)
    # Near or past the edge of the range: the float path, so that
    # check_image3d_range decides and words the error exactly as before.
    image = mesh_to_image3d(vertices_mm, uvs, faces_v, faces_vt, shape)
    # Uncovered pixels are tested and encoded as the offset, then given the
    # fill: 0 mm may lie outside an offset array's range.
    covered = np.where(image.mask[..., None], image.xyz_mm, np.float32(offset_mm))
    check_image3d_range(covered, precision_mm, offset_mm, source=source)
    codes = fixed_point_int16(covered, offset_mm, 1.0 / precision_mm, source=source)
    codes[~image.mask] = FIXED_POINT_MISSING_CODE
    return FixedPointImage3D(
        codes=codes, mask=image.mask,
        n_degenerate_faces=image.n_degenerate_faces, n_flipped_faces=image.n_flipped_faces,
        coverage=image.coverage)


def fixed_point_offset_mm(lo_mm: float, hi_mm: float,
                          precision_mm: float = DEFAULT_PRECISION_MM) -> float:
    """The ``offset_mm`` of an array whose values lie in ``[lo_mm, hi_mm]``.

    0 when the values fit around the origin (every synthetic and centred
    scan: their stored codes are those of earlier stores), else the
    middle of the values rounded to whole mm, so that a scan whose
    coordinates sit far from the scanner's origin (a real capture rig's
    frame) still fits the +-32767 steps. Values wider than the whole range
    fit nowhere; the write then names the first that does not.
    """
    if not (np.isfinite(lo_mm) and np.isfinite(hi_mm)) or \
            fixed_point_fits(np.array([lo_mm, hi_mm]), 0.0, 1.0 / precision_mm):
        return 0.0
    return float(np.round((lo_mm + hi_mm) / 2))


def meshes_to_image3d(meshes: Iterable[Sequence[np.ndarray]], shape: tuple[int, int],
                      *, n_threads: int = 1) -> list[Image3D]:
    """:func:`mesh_to_image3d` over many frames, on ``n_threads`` threads.

    The kernel releases the GIL, so threads share one process's memory and
    scale with cores.

    Parameters
    ----------
    meshes : iterable of (vertices_mm, uvs, faces_v, faces_vt)
        One tuple per frame (raw D3DFACS frames each have their own mesh).
    shape : (rows, cols)
    n_threads : int

    Returns
    -------
    list of Image3D, in the order of ``meshes``.
    """
    if n_threads < 1:
        raise ParameterError(f"n_threads must be >= 1, got {n_threads}")
    if n_threads == 1:
        return [mesh_to_image3d(*mesh, shape) for mesh in meshes]
    with ThreadPoolExecutor(n_threads) as pool:
        return list(pool.map(lambda mesh: mesh_to_image3d(*mesh, shape), meshes))


def sample_image3d(xyz_mm: np.ndarray, mask: np.ndarray,
                   points_px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear samples of a 3D image at sub-pixel positions.

    Only covered pixels contribute: the result is the bilinear average of
    the covered neighbours, renormalised, so points near the mesh boundary
    are not pulled toward the 0 fill.

    Parameters
    ----------
    xyz_mm : (rows, cols, 3) float array
    mask : (rows, cols) bool
    points_px : (n, 2) float array
        ``(x, y)`` pixel positions (pixel ``[row, col]`` centred at
        ``(col, row)``).

    Returns
    -------
    xyz_mm : (n, 3) float64
        NaN where no neighbour is covered.
    weight : (n,) float64
        Bilinear weight of the covered neighbours, in [0, 1]; 1 means all
        four were covered, and only then does the bound of
        ``schemas/image3d.md`` apply.
    """
    from scipy.ndimage import map_coordinates

    points_px = np.asarray(points_px, dtype=np.float64)
    coords = [points_px[:, 1], points_px[:, 0]]  # (row, col) order
    mask_f = np.asarray(mask, dtype=np.float64)
    weight = map_coordinates(mask_f, coords, order=1, mode="constant", cval=0.0)
    out = np.empty((len(points_px), 3))
    for k in range(3):
        out[:, k] = map_coordinates(np.where(mask, xyz_mm[..., k], 0.0), coords,
                                    order=1, mode="constant", cval=0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = np.where(weight[:, None] > 1e-12, out / weight[:, None], np.nan)
    return out, np.clip(weight, 0.0, 1.0)


# --- Storage -----------------------------------------------------------------

def image3d_error_bound_mm(precision_mm: float | None, max_abs_mm: float = 327.67) -> float:
    """Worst-case error (mm) of a stored 3D image read back.

    Rounding to the nearest int16 step loses at most half a step; the
    float32 arithmetic of encoding and decoding adds at most two units in
    the last place of the largest value (6e-5 mm at 327 mm). ``None`` or 0
    (lossless float32) gives 0.

    Parameters
    ----------
    precision_mm : float or None
    max_abs_mm : float
        Largest ``|value|`` stored (default: the whole int16 range at
        0.01 mm).
    """
    if not precision_mm:
        return 0.0
    return precision_mm / 2 + 2 * float(np.spacing(np.float32(max_abs_mm)))


def check_image3d_range(xyz_mm: np.ndarray, precision_mm: float | None = DEFAULT_PRECISION_MM,
                        offset_mm: float = 0.0, *, source: str = "xyz_mm") -> None:
    """Raise unless every value fits the int16 fixed-point encoding.

    ``numcodecs.FixedScaleOffset`` casts with NumPy, whose result out of
    range is undefined (it wrapped 400 mm to -255.36 mm on one machine);
    :func:`d3dfacs.geometry.raster.fixed_point_int16` refuses such values itself, and
    this tests a whole image before any of it is encoded.

    Parameters
    ----------
    xyz_mm : array
    precision_mm : float or None
        ``None`` (lossless float32) accepts any finite value.
    offset_mm : float
        The encoding's offset; the range is ``offset_mm +- 32767 *
        precision_mm``.
    source : str
        Name used in the error message.

    Raises
    ------
    ParameterError
        Naming the first offending element and the allowed range.
    """
    xyz_mm = np.asarray(xyz_mm)
    limit = np.inf if precision_mm is None else _INT16_MAX * precision_mm
    if xyz_mm.size:
        # Fast path (two reductions, ~5x cheaper than the masks below): NaN
        # propagates through min/max and fails the comparisons, an infinity
        # fails them too, so passing here means every value is storable.
        lo, hi = xyz_mm.min(), xyz_mm.max()
        if np.isfinite(lo) and np.isfinite(hi) and hi - offset_mm <= limit \
                and offset_mm - lo <= limit:
            return
    bad = ~np.isfinite(xyz_mm)
    if precision_mm is not None:
        with np.errstate(invalid="ignore"):
            bad |= np.abs(xyz_mm - offset_mm) > limit
    if bad.any():
        where = tuple(int(i) for i in np.unravel_index(np.argmax(bad), xyz_mm.shape))
        allowed = ("finite values" if precision_mm is None else
                   f"[{offset_mm - limit:.2f}, {offset_mm + limit:.2f}] mm at "
                   f"{precision_mm} mm steps")
        raise ParameterError(f"{source}{list(where)} = {xyz_mm[where]!r} is outside the "
                             f"storable range {allowed}; store with a larger "
                             f"precision_mm or an offset_mm near the data")


#: How a 3D image is stored, decided in one place. Only codecs of the Zarr v3
#: specification (``transpose``, ``bytes``, ``blosc``), so that any Zarr v3
#: reader (tensorstore, zarr-js, zarrs) reads the arrays. The bounded-error
#: fixed point is the stored dtype itself (int16) plus the CF attributes
#: ``scale_factor``/``add_offset`` (value = stored * scale_factor +
#: add_offset, in mm), which xarray's CF decoding and
#: :class:`FixedPointArray` apply; ``schemas/image3d.md`` has the numbers.
#: Level 1 with 1 MiB Blosc blocks, not level 3 with Blosc's automatic
#: blocks (issue 15): on a paper-size store (2 x 6 frames, 1024x1280;
#: benchmarks/bench_rasterise_step.py) level 3 took 27 ms of CPU per
#: frame to encode for 1.29 MB, level 1 with 1 MiB
#: blocks 10.5 ms for 1.26 MB (bigger blocks give zstd more context, which
#: more than makes up for the lower level) and decodes in 7.7 ms, not 8.6.
#: ``blocksize`` is a parameter of the specification's blosc codec.
FIXED_POINT_DTYPE = "int16"
FIXED_POINT_CODEC = dict(cname="zstd", clevel=1, shuffle="bitshuffle", typesize=2,
                         blocksize=1 << 20)
LOSSLESS_CODEC = dict(cname="lz4", clevel=5, shuffle="shuffle", typesize=4)


def image3d_array_kwargs(precision_mm: float | None = DEFAULT_PRECISION_MM,
                         shape: tuple[int, ...] = (1024, 1280), *,
                         offset_mm: float = 0.0) -> dict:
    """Keyword arguments of ``zarr.create_array`` for a sequence of 3D images.

    The array is ``(frame, v, u, xyz)`` mm with one chunk per frame. Inside
    a chunk the int16 codes are stored as planes (``TransposeCodec``, each
    plane a smooth image) compressed with Blosc-LZ4 and byte shuffle
    (``int16-planar-lz4``): every view of a registration reads its frame's
    3D image, and this reads ~2.5x faster than bit-shuffled zstd
    (:data:`FIXED_POINT_CODEC`, ``int16-planar-bitshuffle-zstd``, the
    default until the views), which stores ~1.3x smaller, and writes faster
    than the zstd planes; interleaved codes would cost ``rasterise``, whose
    kernel writes planes, a strided copy a frame (``schemas/image3d.md``).
    float32 stays planar (:data:`LOSSLESS_CODEC`).
    With ``precision_mm`` the array's dtype is int16 holding
    ``round((x - offset_mm) / precision_mm)``, with the CF attributes
    ``scale_factor = precision_mm`` and ``add_offset = offset_mm``; write
    and read it through :func:`fixed_point_view`, which returns float32 mm
    within :func:`image3d_error_bound_mm` of what was written.
    ``precision_mm=None`` (or 0) stores float32 losslessly.

    Parameters
    ----------
    precision_mm : float or None
        Step of the fixed-point encoding; the storable range is
        ``offset_mm +- 32767 * precision_mm`` (+-327.67 mm at 0.01 mm).
        A write through :func:`fixed_point_view` refuses values outside it
        (:class:`d3dfacs.geometry.raster.FixedPointRangeError`), before anything is
        written; :func:`check_image3d_range` tests data beforehand.
    shape : (rows, cols) or (frames, rows, cols, 3)
        Frame size, or the whole array's shape.
    offset_mm : float
        Centre of the storable range (one per array, all three axes).

    Returns
    -------
    dict
        ``dtype, attributes, chunks, filters, serializer, compressors,
        fill_value, dimension_names``; the caller gives ``shape``::

            array = zarr.create_array(store, name="image3d", shape=(n, rows, cols, 3),
                                      **image3d_array_kwargs(0.01, (rows, cols)))
            fixed_point_view(array)[0] = xyz_mm      # float32 mm in and out
    """
    if precision_mm is not None and precision_mm == 0:
        precision_mm = None
    name = DEFAULT_ENCODING if precision_mm is not None else LOSSLESS_ENCODING
    return encoding_candidates(shape, precision_mm, offset_mm=offset_mm)[name]


def mask_array_kwargs(shape: tuple[int, ...] = (1024, 1280)) -> dict:
    """``zarr.create_array`` keyword arguments for ``(frame, v, u)`` bool masks.

    blosc-lz4 unshuffled: a face mask's bytes are long runs of 0 and 1, which
    lz4 takes as they are (1024x1280: ~15 KB, decoded in ~0.1 ms); bit-shuffled
    it was ~11 KB but ~0.5 ms, paid by every view of every frame
    (``benchmarks/bench_views.py``, "mask codecs")."""
    from zarr.codecs import BloscCodec

    rows, cols = _frame_shape(shape)
    return dict(chunks=(1, rows, cols), filters=None, serializer="auto",
                compressors=[BloscCodec(cname="lz4", clevel=5, shuffle="noshuffle",
                                        typesize=1)],
                fill_value=False, dimension_names=("frame", "v", "u"),
                attributes={"units": "1"})


def fixed_point_attrs(precision_mm: float, offset_mm: float = 0.0) -> dict:
    """The CF attributes of an int16 fixed-point 3D image: value (mm) =
    stored * ``scale_factor`` + ``add_offset``, and ``_FillValue`` the code of
    an uncovered pixel, so that plain ``xarray.open_zarr`` decodes the codes
    to mm with NaN where there is no surface. (xarray takes the decoded
    float type from ``scale_factor``'s; JSON attributes carry no float
    width, so it decodes to float64; d3dfacs' own readers give float32.)"""
    return {"units": "mm", "scale_factor": float(precision_mm), "add_offset": float(offset_mm),
            "_FillValue": FIXED_POINT_MISSING_CODE}


def encoding_candidates(shape: tuple[int, ...] = (1024, 1280),
                        precision_mm: float | None = DEFAULT_PRECISION_MM, *,
                        offset_mm: float = 0.0, n_tiles: int = 4) -> dict[str, dict]:
    """Every encoding measured for ``schemas/image3d.md``, by name.

    Each value is ``zarr.create_array`` keyword arguments for a
    ``(frame, v, u, xyz)`` array (``shape`` not included; ``dtype`` and
    ``attributes`` are). Names: ``float32-*`` are lossless; ``int16-*``
    store ``round((x - offset_mm) / precision_mm)`` as int16 with CF
    ``scale_factor``/``add_offset`` attributes (read them through
    :func:`fixed_point_view`); ``planar`` stores each chunk's x, y, z as
    planes; ``tiles`` cut each frame into ``n_tiles`` x ``n_tiles`` chunks
    (where the frame divides evenly); ``sharded`` puts those tiles in one
    shard per frame. Every other layout has one chunk per frame. Only Zarr
    v3 specification codecs are used. :data:`DEFAULT_ENCODING` and
    :data:`LOSSLESS_ENCODING` are the defaults.
    """
    from zarr.codecs import BloscCodec, TransposeCodec

    rows, cols = _frame_shape(shape)
    frame = (1, rows, cols, 3)
    # Shards must be whole multiples of their chunks.
    tiles = (1, rows // n_tiles if rows % n_tiles == 0 else rows,
             cols // n_tiles if cols % n_tiles == 0 else cols, 3)
    lossless = dict(dtype="float32", attributes={"units": "mm"}, fill_value=0.0,
                    serializer="auto", dimension_names=("frame", "v", "u", "xyz"))

    # typesize is the width of the stored words, so that shuffle groups the
    # right bytes.
    def blosc(cname, typesize):
        level = 3 if cname == "zstd" else 5
        return [BloscCodec(cname=cname, clevel=level, shuffle="shuffle", typesize=typesize)]

    def planar():
        return [TransposeCodec(order=(0, 3, 1, 2))]

    out = {
        "float32-lz4": dict(lossless, chunks=frame, filters=None, compressors=blosc("lz4", 4)),
        "float32-zstd": dict(lossless, chunks=frame, filters=None, compressors=blosc("zstd", 4)),
        "float32-planar-lz4": dict(lossless, chunks=frame, filters=planar(),
                                   compressors=[BloscCodec(**LOSSLESS_CODEC)]),
        "float32-planar-zstd": dict(lossless, chunks=frame, filters=planar(),
                                    compressors=blosc("zstd", 4)),
        "float32-planar-lz4-tiles": dict(lossless, chunks=tiles, filters=planar(),
                                         compressors=blosc("lz4", 4)),
        "float32-planar-lz4-sharded": dict(lossless, chunks=tiles, shards=frame,
                                           filters=planar(), compressors=blosc("lz4", 4)),
    }
    if precision_mm is not None:
        if not precision_mm > 0:
            raise ParameterError(f"precision_mm must be > 0 or None, got {precision_mm!r}")
        fixed = dict(lossless, dtype=FIXED_POINT_DTYPE, fill_value=FIXED_POINT_MISSING_CODE,
                     attributes=fixed_point_attrs(precision_mm, offset_mm))
        out.update({
            "int16-lz4": dict(fixed, chunks=frame, filters=None, compressors=blosc("lz4", 2)),
            "int16-planar-lz4": dict(fixed, chunks=frame, filters=planar(),
                                     compressors=blosc("lz4", 2)),
            "int16-planar-zstd": dict(fixed, chunks=frame, filters=planar(),
                                      compressors=blosc("zstd", 2)),
            "int16-planar-bitshuffle-zstd": dict(fixed, chunks=frame, filters=planar(),
                                                 compressors=[BloscCodec(**FIXED_POINT_CODEC)]),
            "int16-planar-lz4-tiles": dict(fixed, chunks=tiles, filters=planar(),
                                           compressors=blosc("lz4", 2)),
            "int16-planar-lz4-sharded": dict(fixed, chunks=tiles, shards=frame,
                                             filters=planar(), compressors=blosc("lz4", 2)),
        })
    return out


class FixedPointArray:
    """An int16 fixed-point 3D image read and written as float32 mm.

    ``view[...] = x`` stores ``round((x - add_offset) * scale)`` with
    ``scale = 1 / scale_factor``; ``view[...]`` returns
    ``float32(stored / scale + add_offset)``: the arithmetic of numcodecs'
    ``FixedScaleOffset`` (which earlier stores used as a codec), so values
    are bit-identical to theirs. Wraps a ``zarr.Array``; ``array`` is the
    stored int16 array.
    """

    dtype = np.dtype("float32")

    def __init__(self, array):
        self.array = array
        self.attrs = array.attrs
        self.scale = 1.0 / float(array.attrs["scale_factor"])
        self.offset = float(array.attrs.get("add_offset", 0.0))
        self.shape, self.ndim, self.chunks = array.shape, array.ndim, array.chunks

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def decode(self, stored: np.ndarray, *, out: np.ndarray | None = None,
               box=None) -> np.ndarray:
        """float32 mm of integer codes ``stored`` (any shape): a new array, or
        written into ``out[box]`` of a C-contiguous float32 frame (see
        :func:`d3dfacs.geometry.raster.from_fixed_point_int16`)."""
        stored = np.asarray(stored)
        if stored.dtype.kind not in "iu":
            decoded = (stored / self.scale + self.offset).astype(np.float32)
            if out is None:
                return decoded
            out[box if box is not None else ...] = decoded
            return out
        # float32(stored / scale + offset) in float64, fused into one pass
        # (d3dfacs.geometry.raster.from_fixed_point_int16: bit-identical, ~30x faster).
        return from_fixed_point_int16(stored, self.scale, self.offset, out=out, box=box)

    def encode(self, xyz_mm) -> np.ndarray:
        """The int16 codes of ``xyz_mm`` (float32 arithmetic, as NumPy's; fused
        into one pass by :func:`d3dfacs.geometry.raster.fixed_point_int16`, which
        refuses, naming this array, any value outside ``offset +- 32767``
        steps: a cast would give a machine-dependent code)."""
        return fixed_point_int16(np.asarray(xyz_mm, dtype=np.float32), self.offset, self.scale,
                                 source=_array_name(self.array))

    def __getitem__(self, key):
        return self.decode(self.array[key])

    def __setitem__(self, key, value) -> None:
        self.array[key] = self.encode(value)

    def __getattr__(self, name):
        # metadata, path, store, ...: those of the stored array.
        array = self.__dict__.get("array")
        if array is None:
            raise AttributeError(name)
        return getattr(array, name)

    def __array__(self, dtype=None, copy=None):
        data = self[...]
        return data if dtype is None else data.astype(dtype)


def _array_name(array) -> str:
    """Where a zarr array lives (its store URL and path), for messages."""
    return str(getattr(array, "store_path", "") or getattr(array, "path", "") or "array")


def fixed_point_view(array):
    """``array`` as float32 mm: a :class:`FixedPointArray` for an int16 array
    with a CF ``scale_factor``, else ``array`` itself (float32 3D images of
    lossless or older stores, every other array)."""
    attrs = getattr(array, "attrs", {})
    if "scale_factor" in attrs and np.dtype(array.dtype).kind == "i":
        return FixedPointArray(array)
    return array


def _frame_shape(shape) -> tuple[int, int]:
    """``(rows, cols)`` from a frame shape or a ``(frames, rows, cols, 3)`` shape."""
    shape = tuple(int(n) for n in shape)
    if len(shape) == 4 and shape[3] == 3:
        shape = shape[1:3]
    if len(shape) != 2 or shape[0] < 1 or shape[1] < 1:
        raise ParameterError(f"shape must be (rows, cols) or (frames, rows, cols, 3), "
                             f"got {shape!r}")
    return shape
