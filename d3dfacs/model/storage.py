"""Models persisted in a Zarr v3 group, several under their names
(``schemas/model.md``): :func:`save_model`, :func:`load_model`, :func:`list_models`."""
from __future__ import annotations

import numpy as np
import pandas as pd

from ..errors import ParameterError, SchemaError, StoreError
from .au_basis import AUBasis
from .build import jsonable
from .linear import LinearModel
from .morphable import MorphableModel

__all__ = ["save_model", "load_model", "list_models", "MODEL_KIND", "SCHEMA_VERSION",
           "READABLE_VERSIONS"]

MODEL_KIND = "d3dfacs.morphable_model"
#: 2: optional ``au_basis/texture_displacements`` and ``au_basis/texture_neutral``.
SCHEMA_VERSION = 2
#: Versions :func:`load_model` reads (a version-1 model has a shape-only AU basis).
READABLE_VERSIONS = (1, 2)


def _open_group(group, mode: str):
    import zarr

    if isinstance(group, zarr.Group):
        return group
    try:
        return zarr.open_group(group, mode=mode)
    except (FileNotFoundError, zarr.errors.GroupNotFoundError) as exc:
        raise StoreError(f"{group}: no Zarr group to read a model from ({exc})") from exc


#: Elements per chunk of a model array (4 MB of float32).
_CHUNK_ELEMENTS = 1 << 20


def _chunks(shape: tuple[int, ...]) -> tuple[int, ...]:
    # Component rows are read a few at a time (truncation, rendering modes):
    # at least 16 rows x d per chunk, a few MB for the full 90K-coordinate
    # model. Narrow tables (faces, uv_grid: d = 2 or 3) take as many rows as
    # fill a chunk; 16 rows there made thousands of tiny chunks (seconds to write).
    if len(shape) == 2:
        cols = max(1, min(shape[1], 1 << 18))
        rows = max(16, _CHUNK_ELEMENTS // cols)
        return (max(1, min(shape[0], rows)), cols)
    return tuple(max(1, min(s, _CHUNK_ELEMENTS)) for s in shape)


def _write(group, path: str, data: np.ndarray, dims: list[str], units: str = "1") -> None:
    from ..store.codecs import default_compressor  # the store's chain: ends with crc32c
    data = np.asarray(data)
    array = group.create_array(path, shape=data.shape, dtype=data.dtype,
                               chunks=_chunks(data.shape), dimension_names=dims,
                               compressors=default_compressor(data.dtype, dims),
                               attributes={"units": units})
    if data.size:
        array[...] = data


def _write_linear(group, path: str, model: LinearModel, coordinate: str,
                  units: str = "1") -> None:
    sub = group.create_group(path)
    sub.attrs["total_variance"] = float(model.total_variance)
    _write(group, f"{path}/mean", model.mean, [coordinate], units)
    _write(group, f"{path}/components", model.components, ["component", coordinate])
    _write(group, f"{path}/eigenvalues", model.eigenvalues, ["component"],
           "1" if units == "1" else f"{units}2")  # variances: units squared


def save_model(model: MorphableModel, group, *, overwrite: bool = False):
    """Write a model into ``group[model.name]`` (a Zarr v3 group).

    Parameters
    ----------
    model : MorphableModel
    group : zarr.Group, path or store
        The parent group; several models coexist under their names.
    overwrite : bool
        Replace a model of the same name (otherwise :class:`StoreError`).

    Returns
    -------
    zarr.Group
        The model's group. The layout is ``schemas/model.md``.
    """
    from ..names import check_name
    check_name(model.name, "model name")  # a Zarr key, a derived.step, the viewer's text
    parent = _open_group(group, "a")
    if model.name in parent:
        if not overwrite:
            raise StoreError(f"{parent.store_path}: model {model.name!r} exists "
                             "(pass overwrite=True to replace it)")
        del parent[model.name]
    g = parent.create_group(model.name)
    _write_linear(g, "shape", model.shape, "coordinate", "mm")
    if model.texture is not None:
        _write_linear(g, "texture", model.texture, "texture_value")
    _write(g, "faces", model.faces.astype(np.int32), ["face", "corner"])
    _write(g, "uv_grid", model.uv_grid, ["vertex", "uv"])
    codes, ids = pd.factorize(model.trained_on["sequence_id"], sort=True)
    _write(g, "trained_on_sequence", codes.astype(np.int32), ["sample"])
    _write(g, "trained_on_frame", model.trained_on["frame"].to_numpy(np.int32), ["sample"])
    if model.au_basis is not None:
        basis = model.au_basis
        sub = g.create_group("au_basis")
        sub.attrs.update({"ridge": basis.ridge, "residual_rms": basis.residual_rms})
        _write(g, "au_basis/codes", basis.codes.astype(np.int32), ["au"])
        _write(g, "au_basis/displacements", basis.displacements, ["au", "component"])
        _write(g, "au_basis/neutral", basis.neutral, ["component"])
        _write(g, "au_basis/counts", basis.counts.astype(np.int32), ["au"])
        if basis.has_texture:
            _write(g, "au_basis/texture_displacements", basis.texture_displacements,
                   ["au", "texture_component"])
            _write(g, "au_basis/texture_neutral", basis.texture_neutral, ["texture_component"])
    # Attributes last: a group without them is an interrupted write.
    g.attrs.update({
        "kind": MODEL_KIND, "schema_version": SCHEMA_VERSION, "name": model.name,
        "n_vertices": model.n_vertices,
        "texture_shape": None if model.texture_shape is None else list(model.texture_shape),
        "trained_on_sequence_ids": [str(s) for s in ids],
        "provenance": jsonable(model.provenance),
    })
    return g


def list_models(group) -> list[str]:
    """Names of the complete models stored in a group."""
    parent = _open_group(group, "r")
    return sorted(name for name, sub in parent.groups()
                  if sub.attrs.get("kind") == MODEL_KIND)


def _read(g, path: str) -> np.ndarray:
    from ..store.chunk_read import read_array
    try:
        array = g[path]
    except KeyError as exc:
        raise StoreError(f"{g.store_path}: model array {path!r} is missing") from exc
    return read_array(array)  # a damaged chunk: a StoreError naming its file


def _read_linear(g, path: str) -> LinearModel:
    try:
        model = LinearModel(_read(g, f"{path}/mean"), _read(g, f"{path}/components"),
                            _read(g, f"{path}/eigenvalues"),
                            g[path].attrs.get("total_variance"))
    except ParameterError as exc:
        raise SchemaError(f"{g.store_path}/{path}: {exc}") from exc
    return model


def load_model(group, name: str | None = None) -> MorphableModel:
    """Read a model written by :func:`save_model`.

    Parameters
    ----------
    group : zarr.Group, path or store
        The parent group, or the model's own group.
    name : str, optional
        Which model; may be omitted when ``group`` is a model or holds one.

    Raises
    ------
    StoreError
        No such model, an ambiguous choice, or a missing array.
    SchemaError
        Arrays that do not fit together.
    """
    parent = _open_group(group, "r")
    if name is None and parent.attrs.get("kind") == MODEL_KIND:
        g = parent
    else:
        if name is None:
            names = list_models(parent)
            if len(names) != 1:
                raise StoreError(f"{parent.store_path}: holds models {names}; pass name=")
            name = names[0]
        if name not in parent:
            raise StoreError(f"{parent.store_path}: no model {name!r} "
                             f"(models: {list_models(parent)})")
        g = parent[name]
    attrs = dict(g.attrs)
    if attrs.get("kind") != MODEL_KIND:
        raise StoreError(f"{g.store_path}: not a complete d3dfacs model (kind="
                         f"{attrs.get('kind')!r}; an interrupted save?)")
    if attrs.get("schema_version") not in READABLE_VERSIONS:
        raise SchemaError(f"{g.store_path}: schema_version {attrs.get('schema_version')!r}, "
                          f"this code reads {', '.join(map(str, READABLE_VERSIONS))}")
    ids = np.asarray(attrs.get("trained_on_sequence_ids", []), dtype=object)
    codes = _read(g, "trained_on_sequence")
    frames = _read(g, "trained_on_frame")
    if codes.shape != frames.shape or (codes.size and (codes.min() < 0 or codes.max() >= len(ids))):
        raise SchemaError(f"{g.store_path}: trained_on arrays disagree with "
                          "trained_on_sequence_ids")
    trained = pd.DataFrame({"sequence_id": ids[codes].astype(str) if codes.size else
                            np.array([], dtype=str), "frame": frames.astype(np.int64)})
    basis = None
    if "au_basis" in g:
        sub = g["au_basis"]
        texture = {}
        if "texture_displacements" in sub:
            texture = {"texture_displacements": _read(g, "au_basis/texture_displacements"),
                       "texture_neutral": _read(g, "au_basis/texture_neutral")}
        basis = AUBasis(codes=_read(g, "au_basis/codes"),
                        displacements=_read(g, "au_basis/displacements"),
                        neutral=_read(g, "au_basis/neutral"), counts=_read(g, "au_basis/counts"),
                        ridge=float(sub.attrs.get("ridge", 0.0)),
                        residual_rms=float(sub.attrs.get("residual_rms", float("nan"))),
                        **texture)
    texture_shape = attrs.get("texture_shape")
    try:
        return MorphableModel(
            name=attrs.get("name", g.basename), shape=_read_linear(g, "shape"),
            texture=_read_linear(g, "texture") if "texture" in g else None,
            faces=_read(g, "faces"), uv_grid=_read(g, "uv_grid"), trained_on=trained,
            provenance=dict(attrs.get("provenance") or {}),
            texture_shape=None if texture_shape is None else tuple(texture_shape),
            au_basis=basis)
    except ParameterError as exc:
        raise SchemaError(f"{g.store_path}: {exc}") from exc
