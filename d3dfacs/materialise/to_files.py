"""Writing a subset as plain files: one ``.npz`` per sequence, or one mesh
per frame (OBJ, PLY, GLB), with a ``manifest.csv`` and a ``lineage.json``.

The manifest lists every file with its SHA-256 (:func:`d3dfacs.store.
fingerprint.sha256_file`, the one file hash) and the array it came from;
``schemas/materialise.md`` describes the layouts. Arrays are read block by
block and meshes frame by frame, so memory stays bounded.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np
import pandas as pd

from ..errors import StoreError
from ..geometry.image3d import fixed_point_view
from ..names import RAW as RAW_STEP, global_step
from ..runtime.outdir import confined
from ..store.fingerprint import sha256_file
from ..transforms.views import open_output, open_path, view_names
from .npz import write_npz_streaming
from .plan import Item, by_sequence, byte_bar
from .source import guarded, verified_arrays
from .stages import Stage

MANIFEST_COLUMNS = ["sequence_id", "subject", "combo", "frame", "frame_index", "path",
                    "sha256", "bytes", "stage", "step", "source_array_path"]


def _sequence_arrays(parent, items: Sequence[Item]) -> list[tuple[str, Any]]:
    arrays = []
    for item in items:
        label = f"{parent.url}: zarr/{item.prefix}"
        for name, array in verified_arrays(parent.zarr_root.store, item.prefix, label):
            # Fixed-point 3D images as float32 mm, as the Store API reads them.
            arrays.append((f"{item.step}/{name}", fixed_point_view(array)))
        # A registration's renderings, computed frame by frame as they are written.
        arrays += [(f"{item.step}/{name}", open_output(parent, item.prefix, name))
                   for name in view_names(parent, item.prefix)]
    return arrays


def _frame_meshes(parent, item: Item) -> Iterator[tuple[int, np.ndarray, np.ndarray | None,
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


def _appearance(parent, item: Item):
    """``index -> (texture, colours, texture_mask)`` of a prefix's frames (any may be None).

    Raw frames have their texture; registered meshes their colours and, as
    texture, the frame's globally registered texture, the UV space their
    ``uv_grid`` points into, with its coverage mask (the export paints the
    uncovered pixels with the filled vertex colours).
    """
    def optional(path):
        try:
            return open_path(parent, path)
        except StoreError:
            return None
    mask = None
    if item.step == RAW_STEP:
        texture, colours = optional(f"{item.prefix}/texture"), None
    else:
        colours = optional(f"{item.prefix}/colours")
        derived = parent.table("derived")
        method = item.step.split("_", 1)[1]
        hit = derived[(derived["sequence_id"] == item.sequence_id)
                      & (derived["step"] == global_step(method))]
        texture = optional(f"{hit.iloc[0]['array_path']}/texture") if len(hit) else None
        mask = optional(f"{hit.iloc[0]['array_path']}/mask") if len(hit) else None
    return lambda index: tuple(None if a is None else a[index] for a in (texture, colours, mask))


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
        for index, vertices, uvs, faces_v, faces_vt, source in guarded(
                _frame_meshes(parent, item), f"{parent.url}: zarr/{item.prefix}"):
            frame = int(numbers.get(index, index))
            texture, colours, mask = appearance(index)
            for target in export_frame(
                    os.path.join(root, folder, f"{frame:06d}"), fmt, vertices, uvs, faces_v,
                    faces_vt, texture=texture, colours=colours, texture_mask=mask,
                    header=f"d3dfacs {sequence.sequence_id} frame {frame} ({item.step})"):
                rows.append(_manifest_row(sequence, stage, item.step,
                                          os.path.relpath(target, root), target, source,
                                          frame=frame, frame_index=index))
            bar.update(int(np.asarray(vertices).nbytes))
    return rows


def _manifest_row(sequence, stage: Stage, step: str, relative: str, target: str, source: str,
                  frame=None, frame_index=None) -> dict:
    return {"sequence_id": sequence.sequence_id, "subject": sequence.subject,
            "combo": sequence.combo, "frame": frame, "frame_index": frame_index,
            "path": relative.replace(os.sep, "/"), "sha256": sha256_file(target),
            "bytes": os.path.getsize(target), "stage": stage.text, "step": step,
            "source_array_path": source}


def write_files(parent, stage: Stage, selection: pd.DataFrame, items: list[Item],
                record: Mapping, partial: Path, fmt: str, progress: bool
                ) -> tuple[pd.DataFrame, int]:
    """Write the planned prefixes as ``npz`` or meshes into ``partial``, with
    ``manifest.csv`` and ``lineage.json``. Returns ``(manifest, arrays)``."""
    groups = by_sequence(items)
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
    n_arrays = 0
    with byte_bar(total, f"materialise {stage.text} as {fmt}", progress) as bar:
        for done, sequence in enumerate(selection.itertuples(), start=1):
            mine = groups.get(sequence.sequence_id, [])
            if fmt == "npz":
                relative = confined("", sequence.subject, f"{sequence.folder}.npz")
                target = os.path.join(partial, relative)
                os.makedirs(os.path.dirname(target), exist_ok=True)
                arrays = npz_arrays[sequence.sequence_id]
                write_npz_streaming(target, arrays, bar)
                n_arrays += len(arrays)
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
    return manifest, n_arrays


def read_manifest(folder) -> pd.DataFrame:
    """The ``manifest.csv`` of a file-format subset (frames as nullable ints)."""
    path = Path(folder) / "manifest.csv"
    try:
        return pd.read_csv(path, dtype={"frame": "Int64", "frame_index": "Int64",
                                        "sha256": str, "path": str})
    except FileNotFoundError:
        raise StoreError(f"{path}: no manifest; not a materialised file folder") from None


__all__ = ["MANIFEST_COLUMNS", "read_manifest", "write_files"]
