"""Materialise: the sequences a query selects, at one pipeline stage,
written where the next tool opens them directly (the job's entry point).

``format="store"``
    A new d3dfacs store (``Store.open`` reads it; queries and transforms run
    on it) holding the catalogue rows of those sequences, the ``derived``
    rows the stage needs (fingerprints kept) and the arrays they point to,
    under the same paths (:mod:`.to_store`). It records its parent store and
    the query that made it (:func:`parent_of`, :mod:`.lineage`).
``format="npz"`` / ``"obj"`` / ``"ply"`` / ``"glb"``
    Plain files with a ``manifest.csv`` and a ``lineage.json``
    (:mod:`.to_files`; meshes with their appearance,
    :mod:`d3dfacs.materialise.mesh_export`).

This module only orders the steps, each in its own module: parse the stage
(:mod:`.stages`), select and check readiness (:mod:`.select`), compute what
is missing (:mod:`.compute`), plan the copy (:mod:`.plan`), write it.
Everything is written into a sibling ``OUT.partial-<token>`` renamed to
``OUT`` only when complete (:func:`d3dfacs.runtime.outdir.staged_out`), so a
half-materialised subset is never left behind. ``schemas/materialise.md``
describes the layouts.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from ..errors import ParameterError
from ..names import RAW as RAW_STEP
from ..runtime.outdir import check_out, staged_out
from .compute import compute_missing
# lineage is also imported here because d3dfacs.cli.lineage reads it from this module.
from .lineage import lineage, lineage_record  # noqa: F401 (lineage: see above)
from .plan import plan_items
from .select import MissingStepsError, missing_message, missing_outputs, open_parent, query_of
from .stages import parse_stage
from .to_files import write_files
from .to_store import write_store

FORMATS = ("store", "npz", "obj", "ply", "glb")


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


def _check_out(out, parent, overwrite: bool) -> Path:
    """A local target that is not the parent store, inside it or above it."""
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
    parent = open_parent(store)
    target = _check_out(out, parent, overwrite)
    query = query_of(where, any_of, none_of, subject)
    selection = parent.sequences(**query)
    if selection.empty:
        raise ParameterError(f"{parent.url}: no sequences match {json.dumps(query)}")

    computed: list[str] = []
    missing = missing_outputs(parent, parsed, selection)
    if not missing.empty:
        if not compute:
            raise MissingStepsError(missing_message(parent, parsed, missing), missing)
        computed = compute_missing(parent, parsed, selection, executor=executor, workers=workers,
                            progress=progress)
        selection = parent.sequences(**query)
        missing = missing_outputs(parent, parsed, selection)
        if not missing.empty:
            raise MissingStepsError(missing_message(parent, parsed, missing)
                                    + "\n(after computing: see the errors above)", missing)

    items, derived_rows = plan_items(parent, parsed, selection)
    steps = sorted({i.step for i in items}, key=[RAW_STEP, *parsed.steps,
                                                 *parsed.optional_steps].index)
    record = lineage_record(parent, query, parsed, format, selection["sequence_id"], steps,
                             computed)
    report = MaterialiseReport(str(target), format, parsed.text,
                               list(selection["sequence_id"]), steps, record, computed=computed)
    with staged_out(target, overwrite=overwrite) as partial:
        if format == "store":
            report.files, report.arrays = write_store(parent, parsed, selection, items,
                                                      derived_rows, record, partial, progress)
        else:
            report.manifest, report.arrays = write_files(parent, parsed, selection, items,
                                                         record, partial, format, progress)
            report.files = len(report.manifest)
    report.bytes_written = _folder_bytes(target)
    report.seconds = time.perf_counter() - started
    return report


def _folder_bytes(path: Path) -> int:
    """Bytes of every file under ``path``."""
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


__all__ = ["FORMATS", "MaterialiseReport", "materialise"]
