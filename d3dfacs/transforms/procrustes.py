"""Step 5, ``procrustes``: generalised Procrustes analysis over every
registered frame of the selection, removing head pose (rigid by default,
similarity optional). Beyond the paper, the fit is robust: vertices that
deform (the jaw, the mouth) are left out of the pose fit so that expression
is not mistaken for head rotation (``rigid_fraction``; see
:func:`d3dfacs.geometry.procrustes.robust_procrustes`). Per sequence it stores the aligned meshes, the pose
removed from each frame and the RMS residual in mm before and after; for the
selection, the Procrustes mean shape."""
from __future__ import annotations

import numpy as np

from ..geometry.pca import concatenated_blocks
from ..geometry.procrustes import remove_pose, robust_procrustes
from ..runtime.progress import progress_bar
from ..store.codecs import default_compressor
from .base import (AggregateTransform, OutputSpec, Param, frame_block_chunks, frame_blocks,
                   whole_array_chunks)
from ..names import DEFAULT_METHOD, STEP2_METHODS as METHODS, meshes_step, procrustes_step


def _gpa_reads_bound(n_blocks: int, max_iter: int, reweight_iter: int = 2) -> int:
    """Most blocks :func:`robust_procrustes` reads: per GPA up to ``max_iter``
    passes, a final one and a first block; per reweighting a residual pass."""
    fits = 1 + reweight_iter
    return n_blocks * (fits * (max_iter + 1) + reweight_iter) + fits


def _counting(blocks, bar):
    """``blocks`` (a block reader) that counts each block read on ``bar``."""
    def read():
        for block in blocks():
            bar.update(1)
            yield block
    return read


class Procrustes(AggregateTransform):
    def step_name(self, params):
        return procrustes_step(params["method"])

    def input_steps(self, params):
        return (meshes_step(params["method"]),)

    def compute_all(self, store, inputs, outputs, group, params, progress=False):
        step = meshes_step(params["method"])
        meshes = [i.array(step, "vertices_mm") for i in inputs]
        blocks = concatenated_blocks(meshes)
        # The passes until convergence are not known ahead: the bar counts to
        # the most there can be, and ends at the blocks actually read.
        n_blocks = getattr(blocks, "n_blocks", None)
        with progress_bar("procrustes: fit", unit="block", enabled=progress,
                          total=None if n_blocks is None else
                          _gpa_reads_bound(n_blocks, params["max_iter"])) as bar:
            gpa, weights = robust_procrustes(_counting(blocks, bar), scaling=params["scaling"],
                                             max_iter=params["max_iter"],
                                             rigid_fraction=params["rigid_fraction"])
            bar.total = bar.n
        summaries, start = [], 0
        for source, sink, array in progress_bar("procrustes: write", unit="seq",
                                                enabled=progress,
                                                iterable=list(zip(inputs, outputs, meshes))):
            n = array.shape[0]
            poses = gpa.poses[start:start + n]
            aligned = sink.create("vertices_mm", array.shape)
            for block in frame_blocks(n):
                aligned[block] = remove_pose(np.asarray(array[block], np.float64), poses[block])
            sink.create("pose", poses.shape)[...] = poses
            before, after = gpa.rms_before_mm[start:start + n], gpa.rms_after_mm[start:start + n]
            sink.create("rms_before_mm", before.shape)[...] = before
            sink.create("rms_after_mm", after.shape)[...] = after
            for name in ("faces", "uv_grid", "colours", "neutral_index"):
                values = source.array(step, name)[...]
                sink.create(name, values.shape)[...] = values
            summaries.append({"n_frames": int(n), "rms_before_mm": float(np.mean(before)),
                              "rms_after_mm": float(np.mean(after))})
            start += n
        # The store's codec chain (ending with crc32c), as every stored array.
        group.create_array("mean_mm", data=gpa.mean_mm.astype(np.float32),
                           dimension_names=("vertex", "xyz"), chunks=gpa.mean_mm.shape,
                           compressors=default_compressor(np.float32, ("vertex", "xyz")),
                           attributes={"units": "mm"})
        group.create_array("vertex_weight", data=weights.astype(np.float32),
                           dimension_names=("vertex",), chunks=weights.shape,
                           compressors=default_compressor(np.float32, ("vertex",)),
                           attributes={"units": "1"})
        overall = {"n_frames": int(start), "n_iterations": int(gpa.n_iterations),
                   "converged": bool(gpa.converged),
                   "rms_before_mm": float(np.mean(gpa.rms_before_mm)),
                   "rms_after_mm": float(np.mean(gpa.rms_after_mm))}
        return summaries, overall




TRANSFORM = Procrustes(
    # 3: mean_mm, vertex_weight with crc32c; 4: the pose says its units (rotation 1, translation mm)
    name="procrustes", version="4",
    description="Remove head pose from the registered meshes by generalised Procrustes analysis.",
    params=(
        Param("method", str, DEFAULT_METHOD, choices=METHODS, help="whose registered meshes"),
        Param("scaling", bool, False, help="similarity (with scale) instead of rigid"),
        Param("max_iter", int, 20, minimum=1, maximum=200),
        Param("rigid_fraction", float, 0.3, minimum=0.01, maximum=1.0,
              help="fit the pose on this share of the most rigid vertices (1: plain GPA)"),
    ),
    writes=(
        OutputSpec("vertices_mm", "float32", ("frame", "vertex", "xyz"), "mm", frame_block_chunks),
        OutputSpec("pose", "float64", ("frame", "row", "col"),
                   "4x4 rigid pose: rotation dimensionless, translation column in mm",
                   whole_array_chunks),
        OutputSpec("rms_before_mm", "float64", ("frame",), "mm", whole_array_chunks),
        OutputSpec("rms_after_mm", "float64", ("frame",), "mm", whole_array_chunks),
        OutputSpec("faces", "int32", ("face", "corner"), "", whole_array_chunks),
        OutputSpec("uv_grid", "float32", ("vertex", "st"), "", whole_array_chunks),
        OutputSpec("colours", "uint8", ("frame", "vertex", "rgb"), "", frame_block_chunks),
        OutputSpec("neutral_index", "int32", ("one",), "", whole_array_chunks),
    ),
    extra={"order": 8, "step_prefix": "procrustes_"})
