"""One sequence read, validated and written: the task a worker runs.

A task checksums a sequence's files, skips it when its content hash is the
catalogued one, else reads every frame through the project's readers and
writes the arrays under a fresh prefix. It returns the catalogue rows to
commit (:class:`SequenceResult`) and never writes the catalogue itself.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, StoreError
from ..facs import parse_facs
from ..store import Store
from ..store import schema as catalogue
from ..store.fingerprint import sha256_file
from .paths import _relative, escapes
from .problems import _error_row, _from_input_error
from .scan import SequenceSpec


#: Bump when the arrays written for the same sources change meaning.
LAYOUT_VERSION = 1
METRES_TO_MM = 1000.0
TEXTURE_DIMS = ("frame", "v", "u", "rgb")
BMP_WIDTH_BYTE = 18  # offset of the width field in a BMP info header
TEXTURE_BLOCK_BYTES = 32 << 20  # texture frames buffered per write (8 at 1024x1280)


@dataclass
class SequenceResult:
    sequence_id: str
    status: str             # ingested | unchanged | quarantined
    sequence: dict | None = None
    frames: list[dict] = field(default_factory=list)
    au_codes: list[dict] = field(default_factory=list)
    annotations: list[dict] = field(default_factory=list)
    errors: list[dict] = field(default_factory=list)
    n_frames: int = 0
    bytes_read: int = 0


def _sha256(path: Path) -> tuple[str, int]:
    """The file's SHA-256 (the package's one file hash) and its size in bytes."""
    return sha256_file(path), os.path.getsize(path)


def content_hash(spec: SequenceSpec, checksums: dict[str, str]) -> str:
    """SHA-256 over a sequence's file checksums, its coding and the ingest options."""
    document = {
        "layout": LAYOUT_VERSION, "format": spec.format, "groundtruth": spec.with_groundtruth,
        "combo": spec.combo, "source": spec.source, "peak": spec.peak_frame,
        "frames": [[f.frame, checksums[f.mesh], checksums.get(f.texture or ""),
                    checksums.get(f.groundtruth or "")] for f in spec.frames],
        "annotations": [[frame, checksums[path]] for frame, path in spec.annotations],
    }
    return hashlib.sha256(json.dumps(document, sort_keys=True).encode()).hexdigest()


def ingest_sequence(spec: SequenceSpec) -> SequenceResult:
    """Read, validate and write one sequence's arrays (a task; never commits).

    Returns a :class:`SequenceResult` with the catalogue rows to commit, or
    ``status="quarantined"`` with error rows. Never raises for bad input.
    """
    raw = Path(spec.raw)
    sequence_id = spec.sequence_id
    result = SequenceResult(sequence_id, "quarantined")
    checksums: dict[str, str] = {}
    sizes = 0
    try:
        paths = [f.mesh for f in spec.frames] + [f.texture for f in spec.frames if f.texture] \
            + [f.groundtruth for f in spec.frames if f.groundtruth] + [p for _, p in spec.annotations]
        for rel in paths:
            target = escapes(raw / rel, raw)
            if target is not None:
                result.errors.append(_error_row(
                    f"path leads outside the RAW tree (to {target}); not read", "layout",
                    path=str(rel), sequence_id=sequence_id))
                return result
            checksums[rel], size = _sha256(raw / rel)
            sizes += size
    except OSError as error:
        result.errors.append(_error_row(f"cannot read: {error.strerror or error}", "layout",
                                        path=_relative(error.filename, spec.raw),
                                        sequence_id=sequence_id))
        return result
    key = content_hash(spec, checksums)
    store = _task_store(spec.store_url, spec.storage_options)
    # Unchanged only if the stored arrays are still the ones written: a
    # damaged prefix (a deleted chunk, a flipped bit) is written afresh.
    if spec.catalogued_hash == key and spec.catalogued_prefix \
            and store.prefix_damage(spec.catalogued_prefix) is None:
        return SequenceResult(sequence_id, "unchanged")
    # Never the prefix of an older version: a reader may still be on it.
    prefix = store.fresh_array_prefix(sequence_id, "raw", key[:16])
    try:
        rows = _write_sequence(store, spec, prefix, checksums)
    except InputError as error:
        stage = _stage_of(error, spec)
        result.errors.append(_from_input_error(error, stage, spec.raw, sequence_id))
        _discard(store, prefix)
        return result
    except ImportError:
        raise  # a broken installation, not bad input
    except Exception as error:  # noqa: BLE001 - one bad sequence must not stop the run
        result.errors.append(_error_row(f"{type(error).__name__}: {error}", "write",
                                        path=sequence_id, sequence_id=sequence_id))
        _discard(store, prefix)
        return result
    combo = parse_facs(spec.combo)
    frame_numbers = [f.frame for f in spec.frames]
    result.status = "ingested"
    result.sequence = catalogue.sequence_record(
        spec.subject, spec.folder, combo, frame_numbers=frame_numbers,
        array_prefix=prefix, content_hash=key, source=spec.source,
        peak_frame=spec.peak_frame, format=spec.format)
    result.frames, result.annotations = rows
    result.au_codes = catalogue.au_code_rows(sequence_id, combo)
    result.n_frames, result.bytes_read = len(frame_numbers), sizes
    return result


_TASK_STORES: dict[str, Store] = {}


def _task_store(url: str, storage_options: dict | None) -> Store:
    """The worker process's handle on the store, refreshed to the current version.

    Opening (and validating) once per process rather than per task: a task
    only reads ``CURRENT`` and the tables that changed since.
    """
    store = _TASK_STORES.get(url)
    if store is None:
        store = _TASK_STORES[url] = Store.open(url, storage_options=storage_options, mode="r+")
    return store.refresh()


def _stage_of(error: InputError, spec: SequenceSpec) -> str:
    source = (error.source or "").lower()
    if source.endswith(".bmp"):
        return "texture"
    if source.endswith(".pts"):
        return "annotation"
    if source.endswith(".npz"):
        return "groundtruth"
    return "mesh"


def _discard(store: Store, prefix: str) -> None:
    # Leftovers would also go at the next gc; a prefix that a catalogue
    # version names is never erased (discard_prefix refuses it).
    try:
        store.discard_prefix(prefix)
    except StoreError:
        pass


def _write_sequence(store: Store, spec: SequenceSpec, prefix: str,
                    checksums: dict[str, str]) -> tuple[list[dict], list[dict]]:
    raw = Path(spec.raw)
    group = store.begin_prefix(prefix, {
        "sequence_id": spec.sequence_id, "step": "raw", "format": spec.format,
        "combo": spec.combo, "layout_version": LAYOUT_VERSION})
    frame_numbers = np.array([f.frame for f in spec.frames], dtype=np.int32)
    arrays: dict[str, tuple[np.ndarray, tuple, dict]] = {
        "frames": (frame_numbers, ("frame",), {"doc": "frame numbers from the file names"})}
    if spec.format == "flame-ply":
        frame_rows = _write_flame(store, group, spec, raw, checksums, arrays)
    else:
        frame_rows = _write_obj(store, group, spec, raw, checksums, arrays)
    if spec.with_groundtruth:
        _read_groundtruth(spec, raw, arrays, [r["n_vertices"] for r in frame_rows])
    annotation_rows = _read_annotations(spec, raw, arrays)
    store.put_arrays(prefix, arrays)
    store.finish_prefix(group)
    return frame_rows, annotation_rows


def _write_obj(store, group, spec, raw, checksums, arrays) -> list[dict]:
    from ..io.bmp import read_bmp
    from ..io.obj import read_obj
    vertices, uvs, faces_v, faces_vt, rows = [], [], [], [], []
    texture = None
    first_shape = None
    pending: list[np.ndarray] = []  # texture frames not yet written
    written = 0
    for index, files in enumerate(spec.frames):
        mesh_path = raw / files.mesh
        mesh = read_obj(mesh_path, source=files.mesh)
        fv = np.asarray(mesh.faces_v, dtype=np.int32)
        fvt = fv if mesh.faces_vt is None else np.asarray(mesh.faces_vt, dtype=np.int32)
        image = read_bmp(raw / files.texture, source=files.texture,
                         expected_shape=None if first_shape is None else first_shape[:2])
        if first_shape is None:
            first_shape = image.shape
            texture = store.create_array(group, "texture", (len(spec.frames),) + image.shape,
                                         np.uint8, TEXTURE_DIMS,
                                         {"units": "sRGB 8-bit", "colour_order": "RGB",
                                          "doc": "cylindrical UV texture, rows = v (top first)"})
        elif image.shape != first_shape:
            raise InputError(f"texture is {image.shape[1]}x{image.shape[0]} (WxH) but the "
                             f"sequence's first frame is {first_shape[1]}x{first_shape[0]}",
                             files.texture, byte=BMP_WIDTH_BYTE)
        pending.append(image)
        if len(pending) * image.nbytes >= TEXTURE_BLOCK_BYTES:
            # Block writes: one zarr round trip per block, not per frame.
            texture[written:written + len(pending)] = np.stack(pending)
            written, pending = written + len(pending), []
        vertices.append(np.asarray(mesh.vertices, dtype=np.float32))
        uvs.append(np.asarray(mesh.uvs, dtype=np.float32).reshape(-1, 2))
        faces_v.append(fv)
        faces_vt.append(fvt)
        rows.append({"sequence_id": spec.sequence_id, "frame": files.frame, "frame_index": index,
                     "obj_path": files.mesh, "bmp_path": files.texture,
                     "n_vertices": len(mesh.vertices), "n_uvs": len(uvs[-1]), "n_faces": len(fv),
                     "obj_sha256": checksums[files.mesh], "bmp_sha256": checksums[files.texture],
                     "is_peak": files.frame == spec.peak_frame})
    if pending:
        texture[written:written + len(pending)] = np.stack(pending)
    ragged = {"vertex": vertices, "uv": uvs, "face": faces_v}
    arrays["vertices_mm"] = (np.concatenate(vertices), ("vertex", "xyz"), {"units": "mm"})
    arrays["uvs"] = (np.concatenate(uvs), ("uv", "st"),
                     {"units": "1", "doc": "OBJ (s, t) in [0, 1], t upward"})
    arrays["faces_v"] = (np.concatenate(faces_v), ("face", "corner"),
                         {"doc": "0-based vertex indices, local to the frame"})
    arrays["faces_vt"] = (np.concatenate(faces_vt), ("face", "corner"),
                          {"doc": "0-based uv indices, local to the frame"})
    for label, parts in ragged.items():
        offsets = np.zeros(len(parts) + 1, dtype=np.int64)
        offsets[1:] = np.cumsum([len(p) for p in parts])
        arrays[f"{label}_offsets"] = (offsets, ("frame_plus_one",),
                                      {"doc": f"rows of frame i are [{label}_offsets[i], "
                                              f"{label}_offsets[i+1])"})
    return rows


def _write_flame(store, group, spec, raw, checksums, arrays) -> list[dict]:
    from ..io.ply import read_ply
    stacked, rows, faces = [], [], None
    for index, files in enumerate(spec.frames):
        path = raw / files.mesh
        mesh = read_ply(path, source=files.mesh)
        mesh_faces = np.asarray(mesh.faces, dtype=np.int32)
        if faces is None:
            faces = mesh_faces
        elif len(mesh.vertices) != len(stacked[0]) or not np.array_equal(mesh_faces, faces):
            raise InputError(f"topology differs from the sequence's first frame "
                             f"({len(mesh.vertices)} vertices/{len(mesh_faces)} faces vs "
                             f"{len(stacked[0])}/{len(faces)}); a FLAME sequence has one "
                             "topology", files.mesh)
        stacked.append((np.asarray(mesh.vertices, dtype=np.float64) * METRES_TO_MM).astype(np.float32))
        rows.append({"sequence_id": spec.sequence_id, "frame": files.frame, "frame_index": index,
                     "obj_path": files.mesh, "bmp_path": None, "n_vertices": len(mesh.vertices),
                     "n_uvs": 0, "n_faces": len(mesh_faces), "obj_sha256": checksums[files.mesh],
                     "bmp_sha256": None, "is_peak": files.frame == spec.peak_frame})
    arrays["registered/flame/vertices_mm"] = (np.stack(stacked), ("frame", "vertex", "xyz"),
                                              {"units": "mm", "source_units": "m"})
    arrays["registered/flame/faces"] = (faces, ("face", "corner"), {"doc": "0-based, FLAME topology"})
    return rows


def _read_groundtruth(spec, raw, arrays, n_vertices) -> None:
    parts: dict[str, list[np.ndarray]] = {k: [] for k in (
        "canonical_mm", "canonical_param", "landmarks_px", "landmarks_mm", "head_pose")}
    try:  # optional: the cross-subject correspondence (d3dfacs.synth.correspondence)
        with np.load(raw / spec.frames[0].groundtruth) as first:
            parts.update({"anatomical_mm": []} if "anatomical_mm" in first.files else {})
    except (OSError, ValueError, IndexError):
        pass  # the loop below reports an unreadable file
    for files, n in zip(spec.frames, n_vertices):
        try:
            with np.load(raw / files.groundtruth) as data:
                for name in parts:
                    parts[name].append(np.asarray(data[name]))
        except (OSError, ValueError, KeyError) as error:
            raise InputError(f"unreadable ground truth: {error}", files.groundtruth) from None
        if len(parts["canonical_mm"][-1]) != n:
            raise InputError(f"canonical_mm has {len(parts['canonical_mm'][-1])} rows, the "
                             f"mesh {n} vertices", files.groundtruth)
    if spec.format == "flame-ply":  # one topology: (frame, vertex, ...) like the meshes
        arrays["groundtruth/canonical_mm"] = (np.stack(parts["canonical_mm"]).astype(np.float32),
                                              ("frame", "vertex", "xyz"), {"units": "mm"})
        arrays["groundtruth/canonical_param"] = (np.stack(parts["canonical_param"]).astype(np.float32),
                                                 ("frame", "vertex", "param"), {})
    else:
        arrays["groundtruth/canonical_mm"] = (np.concatenate(parts["canonical_mm"]).astype(np.float32),
                                              ("vertex", "xyz"), {"units": "mm", "ragged_by": "vertex_offsets"})
        arrays["groundtruth/canonical_param"] = (np.concatenate(parts["canonical_param"]).astype(np.float32),
                                                 ("vertex", "param"), {"ragged_by": "vertex_offsets"})
    if "anatomical_mm" in parts:
        stack = np.stack if spec.format == "flame-ply" else np.concatenate
        arrays["groundtruth/anatomical_mm"] = (
            stack(parts["anatomical_mm"]).astype(np.float32),
            arrays["groundtruth/canonical_mm"][1], arrays["groundtruth/canonical_mm"][2])
    arrays["groundtruth/landmarks_px"] = (np.stack(parts["landmarks_px"]).astype(np.float32),
                                          ("frame", "landmark", "xy"), {"units": "px"})
    arrays["groundtruth/landmarks_mm"] = (np.stack(parts["landmarks_mm"]).astype(np.float32),
                                          ("frame", "landmark", "xyz"), {"units": "mm"})
    arrays["groundtruth/head_pose"] = (np.stack(parts["head_pose"]).astype(np.float64),
                                       ("frame", "row", "col"), {"units": "mm (translation)"})


def _pts_origin(raw) -> int:
    """The ``.pts`` convention of a RAW tree: IBUG 1-based, except synthetic
    corpora of raw-corpus version 1, which wrote 0-based pixels."""
    manifest = raw / "groundtruth" / "manifest.json"
    try:
        record = json.loads(manifest.read_text())
    except (OSError, ValueError):
        return 1
    old = record.get("generator") == "d3dfacs.synth" and record.get("format_version") == 1
    return 0 if old else 1


def _read_annotations(spec, raw, arrays) -> list[dict]:
    from ..io.landmarks import read_pts
    points, frames, rows = [], [], []
    origin = _pts_origin(raw) if spec.annotations else 1
    for frame, rel in spec.annotations:
        landmarks = np.asarray(read_pts(raw / rel, source=rel, origin=origin), dtype=np.float32)
        points.append(landmarks)
        frames.append(frame)
        rows.append({"sequence_id": spec.sequence_id, "frame": frame, "path": rel,
                     "n_points": len(landmarks)})
    if points:
        if len({p.shape for p in points}) > 1:
            raise InputError("annotation files have different numbers of points",
                             spec.annotations[-1][1])
        arrays["annotations/landmarks_px"] = (np.stack(points), ("annotated_frame", "landmark", "xy"),
                                              {"units": "px"})
        arrays["annotations/frames"] = (np.asarray(frames, dtype=np.int32), ("annotated_frame",), {})
    return rows
