"""Registered subsets as self-contained stores or plain files.

:func:`materialise` takes the sequences a query selects, at one *stage* of
the pipeline, and writes them where the next tool opens them directly:

``format="store"``
    A new d3dfacs store (``Store.open`` reads it; queries and transforms run
    on it) holding the catalogue rows of those sequences, the ``derived``
    rows the stage needs (fingerprints kept) and the arrays they point to,
    under the same paths. It records its parent store and the query that
    made it (:func:`parent_of`).
``format="npz"``
    One ``<subject>/<folder>.npz`` per sequence, arrays named
    ``<step>/<array>`` (``raw/texture``, ``rasterise/image3d``).
``format="obj"`` / ``"ply"`` / ``"glb"``
    One mesh per frame, ``<subject>/<folder>/<step>/<frame>.obj``, with its
    appearance (:mod:`d3dfacs.materialise.mesh_export`: OBJ + MTL + PNG texture or
    vertex colours, PLY with UVs and colours, GLB with colours).

File formats get a ``manifest.csv`` (one row per file, with its SHA-256)
and a ``lineage.json``. ``schemas/materialise.md`` describes the layouts.

How it stays safe and small:

- everything is written into a sibling folder ``OUT.partial-<token>`` that
  is renamed to ``OUT`` only when complete, and removed on any failure, so
  a half-materialised subset is never left behind
  (:func:`d3dfacs.runtime.outdir.staged_out`);
- arrays are copied file by file (Zarr chunk objects, through a 1 MiB
  buffer) and every copied chunk is then decoded once, so a damaged source
  chunk fails the copy instead of being passed on; no array is ever held
  whole in memory (npz and meshes are written block by block, frame by
  frame);
- what the stage needs is checked before anything is written; with
  ``compute=True`` the missing transforms run first.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import time
import zipfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from .. import __version__
from ..errors import D3dfacsError, ParameterError, StoreError
from ..names import (DEFAULT_METHOD, DONE, MISSING, RAW as RAW_STEP, STEP2_METHODS as METHODS,
                     global_step, meshes_step, procrustes_step)
from ..geometry.image3d import fixed_point_view
from ..runtime.outdir import check_out, confined, staged_out
# parent_of and holds_raw are re-exported: the subset record is part of this API.
from ..store.subset import LINEAGE_FILE, LINEAGE_FORMAT, PARENT_ATTR, holds_raw, parent_of
from ..transforms.views import open_output, open_path, view_names

FORMATS = ("store", "npz", "obj", "ply", "glb")
MANIFEST_COLUMNS = ["sequence_id", "subject", "combo", "frame", "frame_index", "path",
                    "sha256", "bytes", "stage", "step", "source_array_path"]
COPY_BUFFER_BYTES = 1 << 20


class MissingStepsError(D3dfacsError):
    """The stage needs outputs that have not been computed (or are stale).

    Attributes
    ----------
    missing : pandas.DataFrame
        ``sequence_id``, ``step``, ``state``, ``detail`` of each missing output.
    """

    def __init__(self, message: str, missing: pd.DataFrame):
        self.missing = missing
        super().__init__(message)


# -- stages -----------------------------------------------------------------

@dataclass(frozen=True)
class Stage:
    """What a stage copies.

    Attributes
    ----------
    text : str
        As given (``"meshes:aam_tps"``).
    kind : {"raw", "rasterised", "registered", "meshes"}
    method : str or None
        The registration method of ``registered``/``meshes``.
    raw : bool
        Whether the raw arrays (textures, ragged meshes) are included.
    steps : tuple of str
        ``derived`` steps whose outputs must exist for every sequence.
    optional_steps : tuple of str
        Steps included where present (``procrustes_<method>``).
    """

    text: str
    kind: str
    method: str | None
    raw: bool
    steps: tuple[str, ...]
    optional_steps: tuple[str, ...] = ()

    @property
    def mesh_steps(self) -> tuple[str, ...]:
        """Steps whose outputs are written as OBJ/PLY meshes."""
        return (RAW_STEP,) if self.kind == "raw" else self.steps + self.optional_steps


def parse_stage(text: str) -> Stage:
    """``raw``, ``rasterised``, ``registered:<method>`` or ``meshes:<method>``.

    Raises
    ------
    ParameterError
        For another stage name or an unknown method.
    """
    kind, _, method = str(text).strip().partition(":")
    if kind in ("raw", "rasterised") and not method:
        return Stage(text, kind, None, True, () if kind == "raw" else ("rasterise",))
    if kind in ("registered", "meshes"):
        if method not in METHODS:
            raise ParameterError(f"stage {text!r}: unknown method {method!r}; choose from "
                                 f"{', '.join(METHODS)} (e.g. {kind}:{DEFAULT_METHOD})")
        if kind == "registered":
            return Stage(text, kind, method, True, ("rasterise", method))
        return Stage(text, kind, method, False, (meshes_step(method),),
                     (procrustes_step(method),))
    raise ParameterError(f"stage {text!r}: expected raw, rasterised, registered:<method> "
                         f"or meshes:<method> (methods {', '.join(METHODS)})")


# -- the report -----------------------------------------------------------------

@dataclass
class MaterialiseReport:
    """What :func:`materialise` wrote."""

    out: str
    format: str
    stage: str
    sequences: list[str]
    steps: list[str]
    parent: dict
    files: int = 0
    arrays: int = 0
    bytes_written: int = 0
    seconds: float = 0.0
    computed: list[str] = field(default_factory=list)
    manifest: pd.DataFrame | None = None

    def summary_line(self) -> str:
        rate = self.bytes_written / 1e6 / self.seconds if self.seconds > 0 else 0.0
        what = f"{self.arrays} arrays" if self.format == "store" else f"{self.files} files"
        return (f"materialised {len(self.sequences)} sequence(s) at stage {self.stage} as "
                f"{self.format} into {self.out}: {what}, {self.bytes_written / 1e6:.1f} MB in "
                f"{self.seconds:.1f} s ({rate:.0f} MB/s)")

    def parent_line(self) -> str:
        p = self.parent
        return (f"parent: {p['url']} (catalogue v{p['catalog_version']}, "
                f"{p['catalog_fingerprint'][:16]}), query {json.dumps(p['query'])}")


# -- the parent link -----------------------------------------------------------

def catalog_fingerprint(store) -> str:
    """SHA-256 over a store's current table checksums: names one catalogue state."""
    tables = {name: entry["sha256"] for name, entry in sorted(store.manifest["tables"].items())}
    return hashlib.sha256(json.dumps(tables, sort_keys=True).encode()).hexdigest()


def _absolute_url(store) -> str:
    return os.path.abspath(store.root) if store.is_local else store.fs.unstrip_protocol(store.root)


def _lineage_record(parent, query: Mapping, stage: Stage, fmt: str, sequence_ids,
                    steps, computed) -> dict:
    return {"format": LINEAGE_FORMAT, "format_version": 1,
            "url": _absolute_url(parent), "catalog_version": parent.catalog_version,
            "catalog_fingerprint": catalog_fingerprint(parent),
            "query": dict(query), "stage": stage.text, "steps": list(steps),
            "output_format": fmt, "sequences": list(sequence_ids),
            "computed": list(computed), "code_version": __version__,
            "created_at": datetime.now(timezone.utc).isoformat()}


def lineage(store, array_path: str, *, follow_parent: bool = True) -> list[dict]:
    """:func:`d3dfacs.transforms.provenance.lineage`, continued into the parent.

    The chain of a materialised store's array starts with a
    ``materialise`` entry (the parent link). Entries the subset does not
    catalogue (upstream steps a ``meshes:`` subset did not copy) are looked
    up in the parent store, when it can be opened, by fingerprint.

    Returns
    -------
    list of dict
        Newest first; each entry has a ``store`` key naming where it was found.
    """
    from ..store import Store
    from ..transforms.provenance import lineage as store_lineage

    chain = []
    parent = parent_of(store)
    if parent:
        chain.append({"step": "materialise", "store": store.url, "array_path": array_path,
                      "parent": parent["url"], "parent_catalog_version": parent["catalog_version"],
                      "query": parent["query"], "stage": parent["stage"],
                      "created_at": parent["created_at"]})
    entries = [dict(e, store=store.url) for e in store_lineage(store, array_path)]
    if follow_parent and parent and entries and entries[-1].get("missing"):
        try:
            upstream = Store.open(parent["url"])
        except D3dfacsError:
            upstream = None
        if upstream is not None:
            gap = entries[-1]
            derived = upstream.table("derived")
            hit = derived[(derived["fingerprint"] == gap["fingerprint"])
                          & (derived["step"] == gap["step"])]
            if not hit.empty:
                entries = entries[:-1] + lineage(upstream, hit.iloc[0]["array_path"])
    return chain + entries


# -- selection and readiness ------------------------------------------------------

def _open(store):
    from ..store import Store
    if isinstance(store, Store):
        return store
    return Store.open(store, mode="r")


def _query(where, any_of, none_of, subject) -> dict:
    def text(value):
        if value is None or (isinstance(value, str) and not value.strip()):
            return None
        if isinstance(value, (list, tuple)):
            return [str(v) for v in value]
        return str(value)
    return {k: v for k, v in (("all_of", text(where)), ("any_of", text(any_of)),
                              ("none_of", text(none_of)), ("subject", text(subject)))
            if v is not None}


def _needed(parent, stage: Stage, selection: pd.DataFrame) -> pd.DataFrame:
    """The stage's required outputs that are not ``done`` for the selection."""
    from ..transforms.provenance import status

    ids = list(selection["sequence_id"])
    if not stage.steps:
        return pd.DataFrame(columns=["sequence_id", "step", "state", "detail"])
    states = status(parent, steps=list(stage.steps))
    states = states.set_index(["sequence_id", "step"])
    rows = []
    for step in stage.steps:
        for sequence_id in ids:
            key = (sequence_id, step)
            if key in states.index:
                state, detail = states.loc[key, "state"], states.loc[key, "detail"]
            else:
                state, detail = MISSING, "never computed"
            if state != DONE:
                rows.append({"sequence_id": sequence_id, "step": step, "state": state,
                             "detail": detail or ""})
    return pd.DataFrame(rows, columns=["sequence_id", "step", "state", "detail"])


def _missing_message(parent, stage: Stage, missing: pd.DataFrame) -> str:
    lines = [f"{parent.url}: stage {stage.text} needs {len(missing)} output(s) that are not "
             "up to date (run them, or pass --compute / compute=True):"]
    for row in missing.head(20).itertuples():
        lines.append(f"  {row.sequence_id}: {row.step} {row.state}"
                     + (f" ({row.detail})" if row.detail else ""))
    if len(missing) > 20:
        lines.append(f"  ... and {len(missing) - 20} more")
    return "\n".join(lines)


def _compute_plan(parent, stage: Stage, selection: pd.DataFrame) -> list[tuple]:
    """(transform, params, rows) to run, in order, to produce the stage."""
    from ..registration.template import default_template

    if stage.kind == "rasterised":
        return [("rasterise", {}, selection)]
    if stage.kind == "registered":
        return [("rasterise", {}, selection), (stage.method, {}, selection)]
    # Global registration and mesh sampling read the template sequence's
    # outputs too; it is computed, not copied, when outside the selection.
    sequences = parent.table("sequences")
    template = default_template(sequences)
    upstream = selection if template in set(selection["sequence_id"]) else pd.concat(
        [selection, sequences[sequences["sequence_id"] == template]], ignore_index=True)
    method = {"method": stage.method}
    return [("rasterise", {}, upstream), (stage.method, {}, upstream),
            ("register_global", method, upstream), ("sample_meshes", method, selection)]


def _compute(parent, stage: Stage, selection: pd.DataFrame, *, executor: str, workers: int,
             progress: bool) -> list[str]:
    from ..transforms import run

    writable = parent if parent.mode == "r+" else _reopen(parent, "r+")
    lines = []
    for name, params, rows in _compute_plan(writable, stage, selection):
        report = run(writable, name, where=rows, params=params, executor=executor,
                     workers=workers, progress=progress)
        lines.append(report.summary_line())
    parent.refresh()
    return lines


def _reopen(store, mode: str):
    from ..store import Store
    return Store.open(store.url, storage_options=store.storage_options or None, mode=mode)


# -- what to copy -------------------------------------------------------------

@dataclass
class _Item:
    """One array prefix to copy: a sequence's output of one step."""

    sequence_id: str
    step: str
    prefix: str


def _plan_items(parent, stage: Stage, selection: pd.DataFrame) -> tuple[list[_Item], pa.Table]:
    """The prefixes to copy, per sequence, and the ``derived`` rows that go with them."""
    derived = parent.arrow_table("derived")
    ids = list(selection["sequence_id"])
    steps = list(stage.steps) + list(stage.optional_steps)
    keep = pc.and_(pc.is_in(derived["sequence_id"], value_set=pa.array(ids, pa.string())),
                   pc.is_in(derived["step"], value_set=pa.array(steps, pa.string())))
    keep = pc.and_(keep, pc.equal(derived["status"], DONE))
    rows = derived.filter(keep)
    by_key = {(r["sequence_id"], r["step"]): r["array_path"] for r in rows.to_pylist()}
    items = []
    for sequence in selection.itertuples():
        if stage.raw:
            items.append(_Item(sequence.sequence_id, RAW_STEP, str(sequence.array_prefix)))
        for step in steps:
            prefix = by_key.get((sequence.sequence_id, step))
            if prefix:
                items.append(_Item(sequence.sequence_id, step, prefix))
    # A selection-wide output (the Procrustes mean) goes with its per-sequence rows.
    present = {step for _, step in by_key}
    aggregate = derived.filter(pc.and_(pc.equal(derived["sequence_id"], "*"),
                                       pc.is_in(derived["step"], value_set=pa.array(
                                           sorted(present & set(stage.optional_steps)),
                                           pa.string()))))
    aggregate = aggregate.filter(pc.equal(aggregate["status"], DONE))
    for row in aggregate.to_pylist():
        items.append(_Item("*", row["step"], row["array_path"]))
    return items, pa.concat_tables([rows, aggregate])


def _subset_tables(parent, selection: pd.DataFrame, derived_rows: pa.Table) -> dict[str, pa.Table]:
    """The catalogue of the subset: every table filtered to its sequences."""
    ids = pa.array(list(selection["sequence_id"]), pa.string())

    def rows_of(name):
        table = parent.arrow_table(name)
        return table.filter(pc.fill_null(pc.is_in(table["sequence_id"], value_set=ids), False))

    tables = {name: rows_of(name) for name in ("sequences", "au_codes", "frames",
                                                "annotations", "ingest_errors")}
    subjects = parent.table("subjects")
    subjects = subjects[subjects["subject"].isin(set(selection["subject"]))].copy()
    # Subject totals describe this store, as an ingest of these sequences would.
    counts = selection.groupby("subject")["n_frames"].agg(["size", "sum"])
    subjects["n_sequences"] = subjects["subject"].map(counts["size"]).astype("int64")
    subjects["n_frames"] = subjects["subject"].map(counts["sum"]).astype("int64")
    tables["subjects"] = subjects
    tables["derived"] = derived_rows
    return tables


# -- copying arrays ----------------------------------------------------------------

def _zarr_path(store, prefix: str) -> str:
    return f"{store.root}/zarr/{prefix.strip('/')}"


def _list_files(store, prefix: str) -> dict[str, int]:
    """Files under an array prefix (relative path -> bytes), by listing."""
    base = _zarr_path(store, prefix)
    if not store.fs.isdir(base):
        raise StoreError(f"{store.url}: the catalogue refers to {prefix!r} but zarr/{prefix} "
                         "does not exist")
    found = store.fs.find(base, detail=True)
    out = {}
    for path, info in found.items():
        path = path.rstrip("/")
        relative = path[len(base.rstrip("/")):].lstrip("/") if path.startswith(base.rstrip("/")) \
            else path.split(f"/zarr/{prefix.strip('/')}/", 1)[-1]
        out[relative] = int(info.get("size") or 0)
    return out


def _copy_file(fs, source: str, target: str) -> None:
    os.makedirs(os.path.dirname(target), exist_ok=True)
    with fs.open(source, "rb") as src, open(target, "wb") as dst:
        shutil.copyfileobj(src, dst, COPY_BUFFER_BYTES)


def _ancestor_groups(parent, prefix: str, dst_zarr: str) -> None:
    """Copy the group metadata above a prefix (``sequences/<subject>/...``)."""
    parts = prefix.strip("/").split("/")
    for depth in range(1, len(parts)):
        relative = "/".join(parts[:depth]) + "/zarr.json"
        target = os.path.join(dst_zarr, relative)
        if os.path.exists(target):
            continue
        source = f"{parent.root}/zarr/{relative}"
        if parent.fs.exists(source):
            _copy_file(parent.fs, source, target)
        else:  # implicit in the parent: an empty group is equivalent
            os.makedirs(os.path.dirname(target), exist_ok=True)
            with open(target, "w") as f:
                json.dump({"zarr_format": 3, "node_type": "group", "attributes": {}}, f)


def _walk_arrays(group, base: str = "") -> Iterator[tuple[str, Any]]:
    """``(relative name, zarr.Array)`` of every array under a group, sorted."""
    import zarr
    for name, node in sorted(group.members(), key=lambda kv: kv[0]):
        path = f"{base}/{name}" if base else name
        if isinstance(node, zarr.Array):
            yield path, node
        else:
            yield from _walk_arrays(node, path)


def _blocks(array) -> Iterator[tuple[slice, ...]]:
    """Regions of one stored chunk (or shard) each, in C order."""
    block = array.shards or array.chunks
    grid = [range(0, s, b) for s, b in zip(array.shape, block)]
    for starts in np.ndindex(*[len(g) for g in grid]):
        yield tuple(slice(g[i], min(g[i] + b, s))
                    for g, i, b, s in zip(grid, starts, block, array.shape))


def _decode_all(array, label: str) -> None:
    """Read every chunk of ``array`` once (catches damaged chunks)."""
    if array.size == 0:
        return
    for region in _blocks(array):
        try:
            array[region]
        except Exception as error:  # a codec error of any kind: name the chunk
            raise StoreError(f"{label}: chunk at {[s.start for s in region]} cannot be "
                             f"decoded ({type(error).__name__}: {error})") from None


def _open_group(zarr_store, prefix: str, label: str):
    import zarr
    try:
        return zarr.open_group(zarr_store, path=prefix, mode="r")
    except Exception as error:
        raise StoreError(f"{label}: cannot open the array group ({type(error).__name__}: "
                         f"{error})") from None


def _verified_arrays(zarr_store, prefix: str, label: str) -> list[tuple[str, Any]]:
    group = _open_group(zarr_store, prefix, label)
    try:
        return list(_walk_arrays(group))
    except Exception as error:
        raise StoreError(f"{label}: damaged array metadata ({type(error).__name__}: "
                         f"{error})") from None


def _copy_prefix(parent, item: _Item, files: Mapping[str, int], dst_zarr: str, dst_store,
                 bar) -> int:
    """Copy one prefix's files, then decode every copied chunk. Returns arrays copied."""
    if not parent.prefix_is_complete(item.prefix):
        raise StoreError(f"{parent.url}: zarr/{item.prefix} is not marked complete; the "
                         "catalogue should not refer to it")
    _ancestor_groups(parent, item.prefix, dst_zarr)
    base = _zarr_path(parent, item.prefix)
    for relative, size in sorted(files.items()):
        _copy_file(parent.fs, f"{base}/{relative}",
                   os.path.join(dst_zarr, item.prefix, relative))
        bar.update(size)
    label = f"{parent.url}: zarr/{item.prefix}"
    arrays = _verified_arrays(dst_store, item.prefix, label)
    for name, array in arrays:
        _decode_all(array, f"{label}/{name}")
    return len(arrays)


# -- plain files ------------------------------------------------------------------

def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in ``COPY_BUFFER_BYTES`` blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(COPY_BUFFER_BYTES), b""):
            digest.update(block)
    return digest.hexdigest()


def _leading_blocks(array, label: str) -> Iterator[np.ndarray]:
    """The array as consecutive C-order pieces along its first axis, one
    stored chunk (or shard) row at a time."""
    if array.ndim == 0:
        yield np.asarray(array[...])
        return
    stored = getattr(array, "shards", None) or getattr(array, "chunks", None) or array.shape
    step = max(1, int(stored[0]))
    for start in range(0, array.shape[0], step):
        try:
            block = np.ascontiguousarray(array[start:start + step])
        except Exception as error:  # a codec error of any kind: name the rows
            raise StoreError(f"{label}: rows {start}..{start + step - 1} cannot be read "
                             f"({type(error).__name__}: {error})") from None
        yield block


def write_npz_streaming(path: str, arrays: Sequence[tuple[str, Any]], bar=None) -> int:
    """Write zarr (or numpy) arrays into an ``.npz`` without loading any whole.

    Each member is a ``.npy`` (format 1.0 header) whose data are written
    block by block along the first axis; ``numpy.load`` reads the result as
    it reads ``numpy.savez`` output (uncompressed, Zip64 when large).

    Parameters
    ----------
    path : str
    arrays : list of (name, array)
        ``name`` may contain ``/``; arrays need ``shape``, ``dtype`` and
        slicing along axis 0 (``zarr.Array``, ``numpy.ndarray``).
    bar : tqdm, optional
        Updated with the bytes written.

    Returns
    -------
    int
        Array bytes written.
    """
    written = 0
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as archive:
        for name, array in arrays:
            header = {"descr": np.lib.format.dtype_to_descr(np.dtype(array.dtype)),
                      "fortran_order": False, "shape": tuple(int(s) for s in array.shape)}
            with archive.open(f"{name}.npy", "w", force_zip64=True) as member:
                np.lib.format.write_array_header_1_0(member, header)
                label = f"zarr/{array.path}" if hasattr(array, "path") else name
                for block in _leading_blocks(array, label):
                    member.write(block.tobytes())
                    written += block.nbytes
                    if bar is not None:
                        bar.update(block.nbytes)
    return written


def _sequence_arrays(parent, items: Sequence[_Item]) -> list[tuple[str, Any]]:
    arrays = []
    for item in items:
        label = f"{parent.url}: zarr/{item.prefix}"
        for name, array in _verified_arrays(parent.zarr_root.store, item.prefix, label):
            # Fixed-point 3D images as float32 mm, as the Store API reads them.
            arrays.append((f"{item.step}/{name}", fixed_point_view(array)))
        # A registration's renderings, computed frame by frame as they are written.
        arrays += [(f"{item.step}/{name}", open_output(parent, item.prefix, name))
                   for name in view_names(parent, item.prefix)]
    return arrays


def _frame_meshes(parent, item: _Item) -> Iterator[tuple[int, np.ndarray, np.ndarray | None,
                                                         np.ndarray, np.ndarray | None, str]]:
    """``(index, vertices_mm, uvs, faces_v, faces_vt, source)`` per frame of a prefix."""
    def get(name):
        return parent.open_array(f"{item.prefix}/{name}")
    if item.step == RAW_STEP:
        vertex, uv, face = (get(n)[...] for n in ("vertex_offsets", "uv_offsets", "face_offsets"))
        vertices, uvs, faces_v, faces_vt = (get(n) for n in ("vertices_mm", "uvs", "faces_v",
                                                              "faces_vt"))
        for i in range(len(vertex) - 1):
            yield (i, vertices[int(vertex[i]):int(vertex[i + 1])], uvs[int(uv[i]):int(uv[i + 1])],
                   faces_v[int(face[i]):int(face[i + 1])], faces_vt[int(face[i]):int(face[i + 1])],
                   f"{item.prefix}/vertices_mm")
        return
    vertices = get("vertices_mm")
    faces = get("faces")[...]
    uv_grid = get("uv_grid")[...]
    for i in range(vertices.shape[0]):
        yield i, vertices[i], uv_grid, faces, None, f"{item.prefix}/vertices_mm"


def _appearance(parent, item: _Item):
    """``index -> (texture, colours)`` of a prefix's frames (either may be None).

    Raw frames have their texture; registered meshes their colours and, as
    texture, the frame's globally registered texture, the UV space their
    ``uv_grid`` points into.
    """
    def optional(path):
        try:
            return open_path(parent, path)
        except StoreError:
            return None
    if item.step == RAW_STEP:
        texture, colours = optional(f"{item.prefix}/texture"), None
    else:
        colours = optional(f"{item.prefix}/colours")
        derived = parent.table("derived")
        method = item.step.split("_", 1)[1]
        hit = derived[(derived["sequence_id"] == item.sequence_id)
                      & (derived["step"] == global_step(method))]
        texture = optional(f"{hit.iloc[0]['array_path']}/texture") if len(hit) else None
    return lambda index: (None if texture is None else texture[index],
                          None if colours is None else colours[index])


def _write_meshes(parent, fmt: str, stage: Stage, sequence, items, frames, root: str,
                  bar) -> list[dict]:
    from .mesh_export import export_frame

    numbers = dict(zip(frames["frame_index"], frames["frame"]))
    rows = []
    for item in items:
        if item.step not in stage.mesh_steps:
            continue
        folder = confined("", sequence.subject, sequence.folder, item.step)
        os.makedirs(os.path.join(root, folder), exist_ok=True)
        appearance = _appearance(parent, item)
        for index, vertices, uvs, faces_v, faces_vt, source in _guarded(
                _frame_meshes(parent, item), f"{parent.url}: zarr/{item.prefix}"):
            frame = int(numbers.get(index, index))
            texture, colours = appearance(index)
            for target in export_frame(
                    os.path.join(root, folder, f"{frame:06d}"), fmt, vertices, uvs, faces_v,
                    faces_vt, texture=texture, colours=colours,
                    header=f"d3dfacs {sequence.sequence_id} frame {frame} ({item.step})"):
                rows.append(_manifest_row(sequence, stage, item.step,
                                          os.path.relpath(target, root), target, source,
                                          frame=frame, frame_index=index))
            bar.update(int(np.asarray(vertices).nbytes))
    return rows


def _guarded(frames: Iterator, label: str) -> Iterator:
    """Re-raise a failed read (a damaged chunk) as a StoreError naming the prefix."""
    while True:
        try:
            value = next(frames)
        except StopIteration:
            return
        except D3dfacsError:
            raise
        except Exception as error:
            raise StoreError(f"{label}: cannot be read ({type(error).__name__}: "
                             f"{error})") from None
        yield value


def _manifest_row(sequence, stage: Stage, step: str, relative: str, target: str, source: str,
                  frame=None, frame_index=None) -> dict:
    return {"sequence_id": sequence.sequence_id, "subject": sequence.subject,
            "combo": sequence.combo, "frame": frame, "frame_index": frame_index,
            "path": relative.replace(os.sep, "/"), "sha256": sha256_file(target),
            "bytes": os.path.getsize(target), "stage": stage.text, "step": step,
            "source_array_path": source}


# -- the entry point -----------------------------------------------------------------

def _check_out(out, parent, overwrite: bool) -> Path:
    text = os.fspath(out)
    if "://" in text and not text.startswith("file://"):
        raise ParameterError(f"--out {text!r}: only local folders are supported as targets "
                             "for now (the all-or-nothing rename needs a file system)")
    path = check_out(text.removeprefix("file://"), overwrite=overwrite)
    if parent.is_local:
        root = Path(parent.root).absolute()
        if path == root or root in path.parents or path in root.parents:
            raise ParameterError(f"--out {path}: must not be the parent store {root}, "
                                 "inside it or above it")
    return path


def materialise(store, *, where=None, any_of=None, none_of=None, subject=None,
                stage: str = "raw", out, format: str = "store", compute: bool = False,
                overwrite: bool = False, executor: str = "process", workers: int = 2,
                progress: bool = True) -> MaterialiseReport:
    """Write the sequences a query selects, at one pipeline stage, to ``out``.

    Parameters
    ----------
    store : Store or str
        The parent store (opened read-only unless ``compute`` must write).
    where : str, optional
        FACS codes every selected sequence has (``"12+25"``).
    any_of, none_of : str, optional
        Codes of which a sequence has at least one / none.
    subject : str or list of str, optional
    stage : str
        ``raw`` (textures and raw ragged meshes), ``rasterised`` (plus the
        ``rasterise`` 3D images), ``registered:<method>`` (plus the method's
        registered texture/image3d/mask/warp/landmarks) or
        ``meshes:<method>`` (the one-topology ``meshes_<method>`` meshes and
        ``procrustes_<method>`` aligned ones where present).
    out : path
        A local folder that must not exist (unless ``overwrite``).
    format : {"store", "npz", "obj", "ply", "glb"}
        ``obj``/``ply`` need a mesh stage (``raw`` or ``meshes:*``).
    compute : bool
        Run the transforms the stage needs that are missing or stale
        first; otherwise they are an error (nothing is written).
    overwrite : bool
        Replace an existing ``out`` (only after the new one is complete).
    executor, workers
        For ``compute``: passed to :func:`d3dfacs.transforms.run`.
    progress : bool
        A tqdm bar in MB, with sequences done.

    Returns
    -------
    MaterialiseReport

    Raises
    ------
    MissingStepsError
        The stage needs outputs that are not up to date and not ``compute``.
    ParameterError
        A bad stage, format, query or target.
    StoreError
        ``out`` exists, or a source array cannot be read (nothing is left
        behind).
    """
    started = time.perf_counter()
    if format not in FORMATS:
        raise ParameterError(f"format must be one of {', '.join(FORMATS)}, not {format!r}")
    parsed = parse_stage(stage)
    if format in ("obj", "ply", "glb") and parsed.kind not in ("raw", "meshes"):
        raise ParameterError(f"format {format} writes meshes: use stage raw or "
                             f"meshes:<method>, not {stage!r}")
    if format == "glb" and parsed.kind != "meshes":
        raise ParameterError(f"format glb writes registered meshes (one topology): use "
                             f"stage meshes:<method>, not {stage!r}")
    parent = _open(store)
    target = _check_out(out, parent, overwrite)
    query = _query(where, any_of, none_of, subject)
    selection = parent.sequences(**query)
    if selection.empty:
        raise ParameterError(f"{parent.url}: no sequences match {json.dumps(query)}")

    computed: list[str] = []
    missing = _needed(parent, parsed, selection)
    if not missing.empty:
        if not compute:
            raise MissingStepsError(_missing_message(parent, parsed, missing), missing)
        computed = _compute(parent, parsed, selection, executor=executor, workers=workers,
                            progress=progress)
        selection = parent.sequences(**query)
        missing = _needed(parent, parsed, selection)
        if not missing.empty:
            raise MissingStepsError(_missing_message(parent, parsed, missing)
                                    + "\n(after computing: see the errors above)", missing)

    items, derived_rows = _plan_items(parent, parsed, selection)
    steps = sorted({i.step for i in items}, key=[RAW_STEP, *parsed.steps,
                                                 *parsed.optional_steps].index)
    record = _lineage_record(parent, query, parsed, format, selection["sequence_id"], steps,
                             computed)
    report = MaterialiseReport(str(target), format, parsed.text,
                               list(selection["sequence_id"]), steps, record, computed=computed)
    with staged_out(target, overwrite=overwrite) as partial:
        if format == "store":
            _write_store(parent, parsed, selection, items, derived_rows, record, partial,
                         report, progress)
        else:
            _write_files(parent, parsed, selection, items, record, partial, format, report,
                         progress)
    report.bytes_written = _folder_bytes(target)
    report.seconds = time.perf_counter() - started
    return report


def _folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def _progress(total: int, label: str, enabled: bool):
    from tqdm.auto import tqdm
    return tqdm(total=total, desc=label, unit="B", unit_scale=True, unit_divisor=1024,
                disable=not enabled, dynamic_ncols=True)


def _by_sequence(items: Sequence[_Item]) -> dict[str, list[_Item]]:
    groups: dict[str, list[_Item]] = {}
    for item in items:
        groups.setdefault(item.sequence_id, []).append(item)
    return groups


def _write_store(parent, stage: Stage, selection, items, derived_rows, record, partial: Path,
                 report: MaterialiseReport, progress: bool) -> None:
    import zarr
    from ..store import Store

    listings = [(item, _list_files(parent, item.prefix)) for item in items]
    total = sum(sum(files.values()) for _, files in listings)
    sub = Store.create(partial)
    dst_zarr = os.path.join(partial, "zarr")
    dst_store = zarr.storage.LocalStore(dst_zarr, read_only=False)
    last = {item.sequence_id: index for index, item in enumerate(items)}
    done = 0
    with _progress(total, f"materialise {stage.text}", progress) as bar:
        for index, (item, files) in enumerate(listings):
            report.arrays += _copy_prefix(parent, item, files, dst_zarr, dst_store, bar)
            if item.sequence_id != "*" and last[item.sequence_id] == index:
                done += 1
                bar.set_postfix_str(f"{done}/{len(selection)} seq")
    tables = _subset_tables(parent, selection, derived_rows)
    sub.commit(tables, message=f"materialise {stage.text} of {len(selection)} sequence(s) "
                               f"from {record['url']} v{record['catalog_version']} "
                               f"({json.dumps(record['query'])})")
    sub.zarr_root.attrs[PARENT_ATTR] = record
    with open(os.path.join(partial, "catalog", LINEAGE_FILE), "w") as f:
        json.dump(record, f, indent=1, sort_keys=True)
    report.files = sum(len(files) for _, files in listings)


def _write_files(parent, stage: Stage, selection, items, record, partial: Path, fmt: str,
                 report: MaterialiseReport, progress: bool) -> None:
    groups = _by_sequence(items)
    frames = parent.table("frames")
    total = 0
    # npz: each sequence's arrays are opened once, to size the bar and to write.
    npz_arrays: dict[str, list[tuple[str, Any]]] = {}
    if fmt == "npz":
        for sequence_id in dict.fromkeys(selection["sequence_id"]):
            npz_arrays[sequence_id] = _sequence_arrays(parent, groups.get(sequence_id, []))
            total += sum(a.nbytes for _, a in npz_arrays[sequence_id])
    else:
        for item in items:
            if item.sequence_id != "*" and item.step in stage.mesh_steps:
                total += parent.open_array(f"{item.prefix}/vertices_mm").nbytes
    rows: list[dict] = []
    with _progress(total, f"materialise {stage.text} as {fmt}", progress) as bar:
        for done, sequence in enumerate(selection.itertuples(), start=1):
            mine = groups.get(sequence.sequence_id, [])
            if fmt == "npz":
                relative = confined("", sequence.subject, f"{sequence.folder}.npz")
                target = os.path.join(partial, relative)
                os.makedirs(os.path.dirname(target), exist_ok=True)
                arrays = npz_arrays[sequence.sequence_id]
                write_npz_streaming(target, arrays, bar)
                report.arrays += len(arrays)
                rows.append(_manifest_row(sequence, stage, ";".join(i.step for i in mine),
                                          relative, target,
                                          ";".join(i.prefix for i in mine)))
            else:
                these = frames[frames["sequence_id"] == sequence.sequence_id]
                rows += _write_meshes(parent, fmt, stage, sequence, mine, these, str(partial),
                                      bar)
            bar.set_postfix_str(f"{done}/{len(selection)} seq")
    manifest = pd.DataFrame(rows, columns=MANIFEST_COLUMNS)
    manifest["frame"] = manifest["frame"].astype("Int64")
    manifest["frame_index"] = manifest["frame_index"].astype("Int64")
    manifest.to_csv(os.path.join(partial, "manifest.csv"), index=False)
    with open(os.path.join(partial, "lineage.json"), "w") as f:
        json.dump(record, f, indent=1, sort_keys=True)
    report.files = len(manifest)
    report.manifest = manifest


def read_manifest(folder) -> pd.DataFrame:
    """The ``manifest.csv`` of a file-format subset (frames as nullable ints)."""
    path = Path(folder) / "manifest.csv"
    try:
        return pd.read_csv(path, dtype={"frame": "Int64", "frame_index": "Int64",
                                        "sha256": str, "path": str})
    except FileNotFoundError:
        raise StoreError(f"{path}: no manifest; not a materialised file folder") from None


__all__ = ["FORMATS", "MaterialiseReport", "MissingStepsError", "Stage", "catalog_fingerprint",
           "holds_raw", "lineage", "materialise", "parent_of", "parse_stage", "read_manifest",
           "write_npz_streaming"]
