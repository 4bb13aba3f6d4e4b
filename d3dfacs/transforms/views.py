"""A registration's renderings, computed on read from what it stores.

A Step-2 method or ``register_global`` stores its warp compactly
(``warp_field``: coarse displacement nodes, int16 fixed point;
:mod:`d3dfacs.registration.warp_codec`) and not the frames resampled by it.
The arrays a reader asks for are computed per frame:

- ``warp (frame, v, u, xy) float32`` px: :func:`~d3dfacs.registration.warp_codec.decode_warp`;
- ``texture``, ``image3d``, ``mask``: the raw texture and Step 1's 3D image
  and mask of the same frame resampled by that warp from covered pixels only
  (:func:`~d3dfacs.registration.warp.resample_masked`, as the transforms
  wrote them before; the 3D image's int16 codes are resampled and rounded,
  as storing it rounded them, then decoded as a read of stored codes is
  (:meth:`~d3dfacs.geometry.image3d.FixedPointArray.decode`): within 1e-5 mm).

``register_global`` stores only its one template warp (``template_warp_field``,
whose ``sources`` attribute names the Step-2 output it chains, ``frame_warps``): a frame's
global warp is computed on read as ``compose(step2_warp[i], template_warp)``
(:class:`ComposedRenderings`), the renderings from it as above.

Where those arrays are stored (an output of the previous layout, or one run
with ``cache_views=true``), :func:`open_output` returns the stored array.
Every reader of a registration's arrays goes through :func:`open_output`
(``SequenceInputs.array``, the evaluation, ``materialise``, the Store API,
the viewer, features).
"""
from __future__ import annotations

import threading

import numpy as np

from ..errors import StoreError
from ..registration.warp import MaskedResampler, compose_planes, identity_planes
from ..registration.warp_codec import decode_planes, decode_warp
from ..store.chunk_read import read_frame

#: The compact warp a registration stores (and its residual, :func:`residual_name`).
WARP_FIELD = "warp_field"


def residual_name(name: str = WARP_FIELD) -> str:
    """``warp_field`` -> ``warp_residual``: the residual stored beside a field."""
    return name.replace("_field", "_residual")
#: The arrays computed from it on read.
RENDERINGS = ("warp", "texture", "image3d", "mask")
#: ``register_global``'s one template warp, stored as ``template_warp_field``.
TEMPLATE_WARP = "template_warp"
_RESAMPLED = ("texture", "image3d", "mask")


def _stored(store, path: str):
    try:
        return store.open_array(path)
    except StoreError:
        return None


def open_output(store, prefix: str, name: str):
    """Array ``name`` of the output at ``prefix``: stored, or a view.

    Parameters
    ----------
    store : d3dfacs.store.Store
    prefix : str
        A catalogued array prefix.
    name : str

    Returns
    -------
    zarr.Array, FixedPointArray or RenderedArray
        All read as arrays: ``[i]``, ``[a:b]``, ``[...]``, ``shape``, ``dtype``.

    Raises
    ------
    StoreError
        Neither stored nor computable (no ``warp_field`` there).
    """
    prefix = prefix.rstrip("/")
    try:
        return store.open_array(f"{prefix}/{name}")
    except StoreError as missing:
        computed = ((f"{TEMPLATE_WARP}_field",) if name == TEMPLATE_WARP
                    else (WARP_FIELD, f"{TEMPLATE_WARP}_field"))
        if name not in RENDERINGS + (TEMPLATE_WARP,) or all(
                _stored(store, f"{prefix}/{c}") is None for c in computed):
            raise missing from None  # what is wrong with the path, or that nothing is there
    if name == TEMPLATE_WARP:
        return template_warp(store, prefix)
    return renderings(store, prefix).array(name)


def template_warp(store, prefix: str) -> np.ndarray:
    """``register_global``'s template warp, (rows, cols, 2) float32 px, decoded."""
    field = store.open_array(f"{prefix}/{TEMPLATE_WARP}_field")
    residual = store.open_array(f"{prefix}/{TEMPLATE_WARP}_residual")
    attrs = field.attrs
    return decode_warp(getattr(field, "array", field)[0], getattr(residual, "array", residual)[0],
                       tuple(attrs["shape"]), int(attrs["factor"]), float(attrs["scale_factor"]))


def sample_frames(store, prefix: str, frames, rows: np.ndarray, cols: np.ndarray,
                  names=("texture", "image3d")):
    """Frames ``frames`` of an output's renderings at pixels ``(rows, cols)``,
    one after another: ``frame[rows, cols]`` of the stored arrays, or the
    views computed at those points only (:meth:`Renderings.sample`).

    Yields
    ------
    dict
        ``mask`` (n,) bool and each of ``names``, (n, channels).
    """
    prefix = prefix.rstrip("/")
    stored = not view_names(store, prefix)  # decided once, not per frame
    arrays = {name: open_output(store, prefix, name) for name in ("mask",) + tuple(names)} \
        if stored else None
    for index in frames:
        if stored:
            yield {name: np.asarray(array[index])[rows, cols] for name, array in arrays.items()}
        else:
            yield renderings(store, prefix).sample(index, rows, cols, names)


def sample_frame(store, prefix: str, index: int, rows: np.ndarray, cols: np.ndarray,
                 names=("texture", "image3d")) -> dict:
    """Frame ``index`` of :func:`sample_frames`."""
    return next(sample_frames(store, prefix, [index], rows, cols, names))


def displacement_planes(store, prefix: str, frames):
    """Frames ``frames``' warps minus the identity, one after another, as
    ``x``/``y`` planes, (rows, cols) float32 px: decoded straight from a
    compact warp, or from a stored one."""
    prefix = prefix.rstrip("/")
    if "warp" in view_names(store, prefix):
        views = renderings(store, prefix)
        for index in frames:
            yield views.planes(index, identity=False)
        return
    warps = store.open_array(f"{prefix}/warp")
    for index in frames:
        warp = np.asarray(warps[index], np.float32)
        ix, iy = identity_planes(*warp.shape[:2])
        yield warp[..., 0] - ix, warp[..., 1] - iy


def open_path(store, path: str):
    """:func:`open_output` of an array path ``<prefix>/<name>``."""
    prefix, _, name = str(path).rstrip("/").rpartition("/")
    return open_output(store, prefix, name)


def has_output(store, prefix: str, name: str) -> bool:
    """Whether :func:`open_output` finds ``name`` at ``prefix``."""
    try:
        open_output(store, prefix, name)
    except StoreError:
        return False
    return True


def view_names(store, prefix: str) -> list[str]:
    """The renderings of ``prefix`` that are computed, not stored (empty
    for an output that stores them, or is no registration)."""
    prefix = prefix.rstrip("/")
    if _stored(store, f"{prefix}/{WARP_FIELD}") is None and _composed_from(store, prefix) is None:
        return []
    return [n for n in RENDERINGS if _stored(store, f"{prefix}/{n}") is None]


def _composed_from(store, prefix: str):
    """The template warp field of a ``register_global`` output that stores no
    per-frame warps (it names the Step-2 output it chains), else None."""
    field = _stored(store, f"{prefix}/{TEMPLATE_WARP}_field")
    sources = field.attrs.get("sources") if field is not None else None
    return field if isinstance(sources, dict) and "frame_warps" in sources else None


#: Outputs whose last rendered frame a store object keeps (a reader of one
#: sequence and its template needs two; more would only hold memory).
_KEPT = 4


def renderings(store, prefix: str) -> "Renderings":
    """The (per store object, per prefix) :class:`Renderings` of an output."""
    cache = store.__dict__.setdefault("_renderings", {})
    found = cache.pop(prefix, None)
    if found is None:
        field = _stored(store, f"{prefix}/{WARP_FIELD}")
        composed = _composed_from(store, prefix) if field is None else None
        if field is None and composed is None:
            raise StoreError(f"{store.url}: {prefix!r} stores neither the renderings nor a "
                             f"{WARP_FIELD!r} to compute them from")
        found = Renderings(store, prefix, field) if composed is None else \
            ComposedRenderings(store, prefix, composed)
    cache[prefix] = found  # most recently used last
    while len(cache) > _KEPT:
        cache.pop(next(iter(cache)))
    return found


class Renderings:
    """One registration output's frames rendered on demand.

    The last frame's warp and covered weights are kept, and each rendering
    of it once made, so reading texture, 3D image and mask of a frame costs
    one decode and one weight map; a rendering nobody reads is not made.

    Parameters
    ----------
    store : Store
    prefix : str
    field : array
        ``warp_field (frame, node_v, node_u, xy)`` int16, with attributes
        ``scale_factor`` (px per step), ``shape`` (rows, cols), ``factor``
        and ``sources`` (the raw ``texture`` and Step 1 ``image3d``/``mask``
        paths its renderings are computed from); ``warp_residual`` beside it.
    """

    def __init__(self, store, prefix: str, field, name: str = WARP_FIELD):
        self.store, self.prefix = store, prefix
        # The int16 codes, not the fixed-point float view: decode_warp scales them.
        self.field = getattr(field, "array", field)
        residual = store.open_array(f"{prefix}/{residual_name(name)}")
        self.residual = getattr(residual, "array", residual)
        attrs = field.attrs
        try:
            self.rows, self.cols = (int(n) for n in attrs["shape"])
            self.factor, self.step_px = int(attrs["factor"]), float(attrs["scale_factor"])
            self.sources = {k: str(attrs["sources"][k]) for k in _RESAMPLED}
        except (KeyError, TypeError, ValueError) as error:
            raise StoreError(f"{store.url}: {prefix}/{name}: attributes lack {error}; "
                             "it cannot be decoded") from None
        self.n_frames = int(field.shape[0])
        self.field_name = name
        self._source_arrays = None
        self._lock = threading.Lock()
        self._last: tuple[int, dict] | None = None

    def array(self, name: str) -> "RenderedArray":
        return RenderedArray(self, name)

    def _sources(self):
        if self._source_arrays is None:
            try:
                self._source_arrays = {k: self.store.open_array(p) for k, p in self.sources.items()}
            except StoreError as error:
                raise StoreError(f"{self.prefix}: its renderings need {error}") from None
        return self._source_arrays

    def warp(self, index: int) -> np.ndarray:
        """Frame ``index``'s decoded warp, (rows, cols, 2) float32 px."""
        return np.stack(self.planes(index), axis=-1)

    def planes(self, index: int, identity: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``index``'s warp as ``x`` and ``y`` planes, (rows, cols)
        float32 px each (with ``identity=False`` its displacement's)."""
        return decode_planes(read_frame(self.field, index), read_frame(self.residual, index),
                             (self.rows, self.cols), self.factor, self.step_px,
                             identity=identity)

    def warp_at(self, index: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        """Frame ``index``'s warp at pixels ``(rows, cols)``, (n, 2) float32 px."""
        x, y = self.planes(index)
        return np.stack([x[rows, cols], y[rows, cols]], axis=-1)

    def frame(self, index: int, name: str) -> np.ndarray:
        """Frame ``index`` of rendering ``name``."""
        if name == "warp":
            return self.warp(index)
        with self._lock:
            if self._last is None or self._last[0] != index:
                self._last = (index, self._weights(index))
            done = self._last[1]
            if name not in done:
                done[name] = self._render(index, name, done)
            return done[name]

    def sample(self, index: int, rows: np.ndarray, cols: np.ndarray,
               names=("texture", "image3d")) -> dict:
        """The renderings of frame ``index`` at pixels ``(rows, cols)`` only.

        The same average as the full-resolution frame's (each output pixel
        of a resampling depends only on its own warp position), at the cost
        of the points rather than the image: ``frame(index, name)[rows,
        cols]`` but for the whole frame's cv2 rounding of positions to
        1/32 px (tested).

        Returns
        -------
        dict
            ``mask`` (n,) bool and each of ``names``, (n, channels).
        """
        points = self.warp_at(index, rows, cols).reshape(-1, 1, 2)
        resampler = MaskedResampler(read_frame(self._sources()["mask"], index), points)
        done = {"_resampler": resampler}
        out = {"mask": resampler.covered[:, 0]}
        for name in names:
            out[name] = self._render(index, name, done)[:, 0]
        return out

    def _weights(self, index: int) -> dict:
        resampler = MaskedResampler(read_frame(self._sources()["mask"], index), self.planes(index))
        return {"_resampler": resampler, "mask": resampler.covered}

    def _render(self, index: int, name: str, done: dict) -> np.ndarray:
        # Only covered pixels contribute: the 0 stored at holes and past the
        # scan's edge must not be averaged into the samples beside them.
        source = self._sources()[name]
        stored = getattr(source, "array", None)
        if stored is None:
            return done["_resampler"](read_frame(source, index))
        # A fixed-point 3D image: resample its int16 codes (the normalised
        # average is linear) and decode once, where covered, straight into the
        # frame's covered box by the one decoder (FixedPointArray.decode: the
        # values a read of the stored codes gives, bit for bit).
        resampler, codes = done["_resampler"], read_frame(stored, index)
        out = np.zeros(resampler.covered.shape + codes.shape[2:], np.float32)
        if resampler.box is None:
            return out
        source.decode(resampler.inside(codes, overwrite_input=True),  # a fresh read: ours
                      out=out, box=resampler.box)
        if source.offset:
            out[~resampler.covered] = 0.0
        return out


class ComposedRenderings(Renderings):
    """``register_global``'s frames: each frame's Step-2 warp chained with
    the one template warp, ``w_i = compose(step2_i, template)`` px (bilinear;
    :func:`~d3dfacs.registration.warp.compose`), then rendered as
    :class:`Renderings` does. Each of the two stored warps is within the
    codec's bound; composing adds at most the Step-2 warp's local slope times
    the template warp's error (both ~1/16 px), and cv2's 1/32-px position
    quantisation."""

    def __init__(self, store, prefix: str, template_field):
        super().__init__(store, prefix, template_field, f"{TEMPLATE_WARP}_field")
        step2 = str(template_field.attrs["sources"]["frame_warps"])
        try:
            self.frame_warps = renderings(store, step2)
        except StoreError as error:
            raise StoreError(f"{prefix}: its frames chain {step2!r}: {error}") from None
        if (self.frame_warps.rows, self.frame_warps.cols) != (self.rows, self.cols):
            raise StoreError(f"{prefix}: the template warp is {self.rows}x{self.cols}, the "
                             f"frame warps of {step2!r} {self.frame_warps.rows}x"
                             f"{self.frame_warps.cols}")
        self.n_frames = self.frame_warps.n_frames
        self._template = None

    def template(self) -> tuple[np.ndarray, np.ndarray]:
        """The decoded template warp's ``x`` and ``y`` planes, (rows, cols)
        float32 px each (decoded once)."""
        if self._template is None:
            self._template = super().planes(0)
        return self._template

    def planes(self, index: int, identity: bool = True) -> tuple[np.ndarray, np.ndarray]:
        x, y = compose_planes(self.frame_warps.planes(index, identity=False), self.template())
        if not identity:
            ix, iy = identity_planes(self.rows, self.cols)
            x, y = x - ix, y - iy
        return x, y

    def warp_at(self, index: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        # compose() at those pixels only: the Step-2 warp where the template sends them.
        x, y = self.template()
        points = (x[rows, cols].reshape(-1, 1), y[rows, cols].reshape(-1, 1))
        planes = compose_planes(self.frame_warps.planes(index, identity=False), points)
        return np.stack([p[:, 0] for p in planes], axis=-1)


_DTYPES = {"warp": np.float32, "texture": np.uint8, "image3d": np.float32, "mask": np.bool_}
_DIMS = {"warp": ("frame", "v", "u", "xy"), "texture": ("frame", "v", "u", "rgb"),
         "image3d": ("frame", "v", "u", "xyz"), "mask": ("frame", "v", "u")}
_UNITS = {"warp": "px", "texture": "1", "image3d": "mm", "mask": "1"}


class RenderedArray:
    """A read-only array of one rendering, computed frame by frame.

    Indexing: the first key (an int, a slice or ``...``) picks frames, the
    rest applies to each frame; ``np.asarray`` reads it whole.
    """

    def __init__(self, renderings: Renderings, name: str):
        self._renderings, self.name = renderings, name
        r = renderings
        tail = {"warp": (2,), "texture": (3,), "image3d": (3,), "mask": ()}[name]
        self.shape = (r.n_frames, r.rows, r.cols) + tail
        self.ndim = len(self.shape)
        self.dtype = np.dtype(_DTYPES[name])
        self.chunks = (1,) + self.shape[1:]
        self.path = f"{r.prefix}/{name}"
        self.dimension_names = _DIMS[name]
        self.attrs = {"units": _UNITS[name], "view_of": f"{r.prefix}/{r.field_name}",
                      "comment": f"computed on read from the {r.field_name} and its sources"}

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * self.dtype.itemsize

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"<RenderedArray {self.path} shape={self.shape} dtype={self.dtype}>"

    def __getitem__(self, key):
        key = key if isinstance(key, tuple) else (key,)
        if key and key[0] is Ellipsis and len(key) > 1:
            key = (slice(None),) + (Ellipsis,) + key[1:]
        first, rest = (key[0], key[1:]) if key else (slice(None), ())
        if first is Ellipsis:
            first, rest = slice(None), (Ellipsis,)
        if isinstance(first, (int, np.integer)):
            index = int(first) + (self.shape[0] if first < 0 else 0)
            if not 0 <= index < self.shape[0]:
                raise IndexError(f"{self.path}: frame {first} out of range {self.shape[0]}")
            return self._renderings.frame(index, self.name)[rest] if rest else \
                self._renderings.frame(index, self.name)
        if not isinstance(first, slice):
            indices = np.arange(self.shape[0])[first]
        else:
            indices = range(*first.indices(self.shape[0]))
        out = np.empty((len(indices),) + self.shape[1:], self.dtype)
        for j, index in enumerate(indices):
            out[j] = self._renderings.frame(int(index), self.name)
        return out[(slice(None),) + rest] if rest else out

    def __array__(self, dtype=None, copy=None):
        data = self[...]
        return data if dtype is None else data.astype(dtype)
