"""Data by name: a store's sequences and their stages as ``xarray`` Datasets.

::

    import d3dfacs
    store = d3dfacs.open_store("d3dfacs-demo/store")
    seq = store.sequence("Joe/12+25")
    seq.stages                     # ['raw', 'rasterise', 'lk', ..., 'global:aam_tps', ...]
    ds = seq.stage("rasterise")    # xarray.Dataset, lazy (dask)
    ds.image3d.sel(xyz="z").mean().compute()     # over covered pixels: masked are NaN

Stages are named as the catalogue's ``derived.step`` with the method or
model after a colon: ``raw``, ``rasterise``, each Step-2 method (``lk``,
``aam_tps``, ...), ``global:<method>``, ``meshes:<method>``,
``procrustes:<method>``, ``model:<name>``; only those the current catalogue
holds for the sequence are listed (no ``raw`` in a ``meshes:`` subset, which
left the raw arrays in its parent: :func:`d3dfacs.store.subset.holds_raw`).

Every Dataset has

- coordinates ``frame`` (frame numbers from the file names), ``frame_index``
  and ``time_s`` (seconds since the sequence's first frame at
  :data:`FRAME_RATE_HZ`) along ``frame``; ``v``/``u`` pixel centres (px,
  pixel ``[row, col]`` centred at ``y = row``, ``x = col``) with the texture
  coordinates ``t``/``s`` of those centres; ``landmark`` names for the 47
  landmarks; ``xyz``, ``xy``, ``rgb`` component labels;
- CF ``units`` on every variable and coordinate (:mod:`d3dfacs.units`);
- NaN at masked pixels in every floating-point image with a ``mask`` beside
  it (3D images): a pixel no triangle covers has no surface point, and 0 mm
  would be a valid coordinate;
- int16 fixed-point 3D images decoded to float32 mm, lazily;
- a registration's ``warp``, ``texture``, ``image3d`` and ``mask``, which
  it stores as a compact ``warp_field``: computed per frame on read
  (:mod:`d3dfacs.transforms.views`; ``attrs["view_of"]`` says so).

Arrays are read through ``dask.array.from_zarr``: nothing is loaded until
``.compute()``/``.values``.
"""
from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..errors import ParameterError
from ..names import DONE, stage_name, step_of
from ..units import cf_attrs
from ..store import Store

#: D3DFACS capture rate (Cosker et al. 2011, Section 3: 60 frames per second).
FRAME_RATE_HZ = 60.0


_LABELS = {"xyz": ["x", "y", "z"], "xy": ["x", "y"], "rgb": ["r", "g", "b"],
           "st": ["s", "t"]}


class StoreReader(Store):
    """A :class:`~d3dfacs.store.Store` that also reads its sequences' stages
    by name, as xarray (:meth:`sequence`). The store itself knows nothing of
    xarray: the reading side is built on it, not into it."""

    def sequence(self, sequence_id: str) -> "Sequence":
        """One sequence's stages by name; see :class:`Sequence`."""
        return Sequence(self, sequence_id)


def open_store(url, *, storage_options: Mapping | None = None, mode: str = "r") -> StoreReader:
    """Open a store for reading by name: ``open_store(url).sequence("Joe/12+25")``.

    :meth:`d3dfacs.store.Store.open`'s arguments; the result is a
    :class:`StoreReader`, a ``Store`` with :meth:`StoreReader.sequence`.
    """
    return StoreReader.open(url, storage_options=storage_options, mode=mode)


class Sequence:
    """One catalogued sequence, its stages by name.

    Attributes
    ----------
    id : str
        ``subject/folder``.
    row : dict
        Its ``sequences`` catalogue row.
    prefixes : dict
        Stage name -> array prefix in the current catalogue.
    """

    def __init__(self, store, sequence_id: str):
        sequences = store.table("sequences")
        hit = sequences[sequences["sequence_id"] == sequence_id]
        if hit.empty:
            raise ParameterError(f"{store.url}: no sequence {sequence_id!r}; sequences are "
                                 f"e.g. {', '.join(sequences['sequence_id'].head(5))}")
        self.store = store
        self.id = sequence_id
        self.row = hit.iloc[0].to_dict()
        derived = store.table("derived")
        mine = derived[(derived["sequence_id"] == sequence_id) & (derived["status"] == DONE)]
        from ..store.subset import holds_raw, parent_of
        self._parent = parent_of(store)  # {} unless the store is a materialised subset
        # A meshes: subset catalogues the raw prefix but left its arrays in the parent.
        self.prefixes = {"raw": self.row["array_prefix"]} if holds_raw(self._parent) else {}
        self.prefixes.update({stage_name(s): p for s, p in zip(mine["step"], mine["array_path"])
                              if p})

    @property
    def stages(self) -> list[str]:
        return list(self.prefixes)

    def __repr__(self) -> str:
        return (f"Sequence({self.id!r}, combo={self.row['combo']!r}, "
                f"n_frames={self.row['n_frames']}, stages={self.stages})")

    def __getitem__(self, stage: str):
        return self.stage(stage)

    def frames(self) -> np.ndarray:
        """Frame numbers (from the file names), in order: the raw ``frames``
        array, or, in a subset without raw arrays, the catalogue's ``frames``
        rows (ingest writes both from the same file names)."""
        if "raw" in self.prefixes:
            return np.asarray(self.store.open_array(f"{self.prefixes['raw']}/frames")[...])
        frames = self.store.table("frames")
        mine = frames[frames["sequence_id"] == self.id].sort_values("frame_index")
        return mine["frame"].to_numpy(np.int32)

    def stage(self, stage: str):
        """Stage ``stage`` as a lazy ``xarray.Dataset`` (see the module docstring).

        Raises
        ------
        ParameterError
            A stage this sequence does not have, naming those it has.
        """
        if stage not in self.prefixes:
            left = (f" (a {self._parent['stage']} subset: the rest stays in its parent "
                    f"{self._parent['url']})" if self._parent else "")
            raise ParameterError(f"{self.store.url}: {self.id}: no stage {stage!r}; it has "
                                 f"{', '.join(self.stages)}{left}")
        return stage_dataset(self.store, self.prefixes[stage], self.frames(),
                             attrs={"sequence_id": self.id, "stage": stage,
                                    "combo": self.row["combo"], "store": self.store.url})


def sequence(store, sequence_id: str) -> Sequence:
    """``store.sequence(id)``: see :class:`Sequence`."""
    return Sequence(store, sequence_id)


def _lazy(array):
    """A dask array of a stored array, fixed point decoded to float32."""
    import dask.array as da
    data = da.from_zarr(array)
    attrs = array.attrs
    if "scale_factor" in attrs and np.dtype(array.dtype).kind == "i":
        # FixedPointArray's arithmetic, so values equal the store API's;
        # the CF _FillValue (an uncovered pixel) is NaN, as xarray reads it.
        scale = 1.0 / float(attrs["scale_factor"])
        decoded = (data / scale + float(attrs.get("add_offset", 0.0))).astype(np.float32)
        if "_FillValue" in attrs:
            decoded = da.where(data == int(attrs["_FillValue"]), np.float32(np.nan), decoded)
        data = decoded
    return data


def _view_variable(array):
    """A registration's rendering (:mod:`d3dfacs.transforms.views`), lazily,
    one dask chunk per frame (each computed when read)."""
    import dask.array as da
    import xarray as xr
    data = da.from_array(array, chunks=array.chunks, asarray=False, fancy=False,
                         name=f"view-{array.path}")
    return xr.Variable(array.dimension_names, data, dict(array.attrs, store_path=array.path))


def _variable(name: str, array, n_frames: int):
    import xarray as xr
    dims = list(array.metadata.dimension_names or [f"dim_{i}" for i in range(array.ndim)])
    # Annotation/ground-truth arrays of every frame have a frame axis of the
    # sequence's length; other leading axes keep their own names.
    if dims and dims[0] == "frame" and array.shape[0] != n_frames:
        dims[0] = f"{name.replace('/', '_')}_frame"
    attrs = {k: v for k, v in cf_attrs(array.attrs.asdict()).items()
             if k not in ("scale_factor", "add_offset", "_FillValue") and _plain(v)}
    attrs["store_path"] = str(array.path)
    return xr.Variable(dims, _lazy(array), attrs)


def _plain(value: Any) -> bool:
    return isinstance(value, (str, int, float, bool)) and not isinstance(value, dict)


def stage_dataset(store, prefix: str, frames: np.ndarray, attrs: Mapping | None = None):
    """Every array under ``prefix`` as one ``xarray.Dataset`` with coordinates.

    Parameters
    ----------
    store : Store
    prefix : str
        A catalogued array prefix.
    frames : (n_frames,) int
        The sequence's frame numbers.
    attrs : dict, optional
        Dataset attributes.
    """
    import dask.array as da
    import xarray as xr

    group = store.zarr_root[prefix]
    frames = np.asarray(frames)
    variables = {path.replace("/", "_"): _variable(path, node, len(frames))
                 for path, node in sorted(group.members(max_depth=None))
                 if not hasattr(node, "members")}
    from ..transforms.views import open_output, view_names  # renderings computed on read
    for name in view_names(store, prefix):
        variables[name] = _view_variable(open_output(store, prefix, name))
    mask = variables.get("mask")
    for name, variable in list(variables.items()):
        if (mask is not None and mask.dims == ("frame", "v", "u") and variable.ndim == 4
                and variable.dtype.kind == "f" and variable.dims[:3] == mask.dims):
            data = da.where(mask.data[..., None], variable.data, np.float32(np.nan))
            variables[name] = xr.Variable(variable.dims, data, dict(
                variable.attrs, comment="NaN where mask is False (no surface there)"))
    dataset = xr.Dataset(variables, attrs=dict(attrs or {}))
    return dataset.assign_coords(_coordinates(dataset, frames))


def _coordinates(dataset, frames: np.ndarray) -> dict:
    import xarray as xr
    coords: dict = {}
    sizes = dataset.sizes
    if sizes.get("frame") == len(frames):
        coords["frame"] = xr.Variable("frame", frames.astype(np.int32),
                                      {"units": "1", "long_name": "frame number (file name)"})
        coords["frame_index"] = xr.Variable("frame", np.arange(len(frames), dtype=np.int32),
                                            {"units": "1", "long_name": "0-based frame position"})
        coords["time_s"] = xr.Variable(
            "frame", (frames - frames[0]) / FRAME_RATE_HZ if len(frames) else frames * 0.0,
            {"units": "s", "long_name": f"time since the first frame at {FRAME_RATE_HZ:g} Hz"})
    for dim, texture, along in (("u", "s", "column"), ("v", "t", "row")):
        if dim in sizes:
            n = sizes[dim]
            centres = np.arange(n, dtype=np.float64)
            coords[dim] = xr.Variable(dim, centres, {
                "units": "px", "long_name": f"pixel centre ({'x' if dim == 'u' else 'y'} = {along})"})
            value = (centres + 0.5) / n
            coords[texture] = xr.Variable(dim, value if dim == "u" else 1.0 - value, {
                "units": "1", "long_name": f"OBJ texture coordinate {texture} of the pixel centre"})
    if "landmark" in sizes:
        from ..synth.face import LANDMARK_NAMES
        if sizes["landmark"] == len(LANDMARK_NAMES):
            coords["landmark"] = xr.Variable("landmark", list(LANDMARK_NAMES), {"units": "1"})
    for dim, labels in _LABELS.items():
        if sizes.get(dim) == len(labels):
            coords[dim] = xr.Variable(dim, labels, {"units": "1"})
    return coords


__all__ = ["FRAME_RATE_HZ", "Sequence", "StoreReader", "open_store", "sequence", "stage_dataset",
           "stage_name", "step_of"]
