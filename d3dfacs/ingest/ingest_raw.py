"""Ingest a D3DFACS-format RAW tree into a store.

One task per sequence reads that sequence's files (through the project's
readers), validates them, and writes its arrays under a fresh prefix
``sequences/<subject>/<folder>/raw/<version_key>``; the coordinator alone
writes the catalogue, in batches, so a kill loses at most one batch and a
rerun resumes. Bad input never stops the run: each problem becomes a row of
``ingest_errors`` and its sequence is quarantined (left out of
``sequences``), everything else is ingested.

RAW layout (see ``schemas/store.md``)::

    RAW/<Subject>/<folder>/<folder>_<NNN>.obj | .bmp | .ply
    RAW/facs_coding.csv
    RAW/subjects.csv                      (else the packaged subject table)
    RAW/annotations/<Subject>/<folder>/<folder>_<NNN>.pts
    RAW/groundtruth/<Subject>/<folder>/<folder>_<NNN>.npz

Here the coordinator (:func:`ingest`): it scans RAW (:mod:`.scan`), runs
one task per sequence (:mod:`.task`) on the executor the cost model picks,
and commits the results in batches (:mod:`.commit`) with the merged
subjects table (:mod:`.subjects`).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import pandas as pd

from ..errors import ParameterError
from ..runtime.parallel import Choice, FrameCost, choose_for_frames
from ..runtime.pool import run_tasks
from ..runtime.progress import progress_bar
from ..store import Store
from ..store import schema as catalogue
from .commit import _Batch, _commit
from .scan import SequenceSpec, _require_corpus, scan
from .task import SequenceResult, ingest_sequence


@dataclass
class IngestReport:
    """What an ingest run did.

    Attributes
    ----------
    store_url : str
    found : int
        Sequence folders in RAW.
    ingested, unchanged, quarantined : list of str
        Sequence ids written, skipped (content hash as catalogued), and
        left out because of errors.
    frames : int
        Frames read and written this run.
    bytes_read : int
        Source bytes read by the tasks that wrote arrays.
    seconds : float
    errors : pandas.DataFrame
        The ``ingest_errors`` rows of this run (errors and warnings).
    catalog_version : int
    """

    store_url: str
    found: int = 0
    ingested: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    quarantined: list[str] = field(default_factory=list)
    frames: int = 0
    bytes_read: int = 0
    seconds: float = 0.0
    executor: str = ""
    errors: pd.DataFrame = field(default_factory=lambda: catalogue.empty_table("ingest_errors").to_pandas())
    catalog_version: int = 0

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    @property
    def mb_per_s(self) -> float:
        return self.bytes_read / 1e6 / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> str:
        """The printed report: counts, then one line per error or warning."""
        lines = [
            f"store {self.store_url} (catalogue version {self.catalog_version})",
            f"sequences: {self.found} found, {len(self.ingested)} ingested, "
            f"{len(self.unchanged)} unchanged, {len(self.quarantined)} quarantined",
            f"frames: {self.frames} in {self.seconds:.1f} s ({self.frames_per_s:.1f} frames/s, "
            f"{self.mb_per_s:.1f} MB/s)" + (f"; ran {self.executor}" if self.executor else ""),
        ]
        if len(self.errors):
            n_errors = int((self.errors["severity"] == "error").sum())
            lines.append(f"problems: {n_errors} error(s), {len(self.errors) - n_errors} warning(s)")
            for row in self.errors.itertuples():
                lines.append("  " + format_error(row._asdict()))
        return "\n".join(lines)


def format_error(row: dict) -> str:
    """``severity [stage] path:line: reason`` for one ``ingest_errors`` row."""
    where = row.get("path") or "<corpus>"
    line, byte = row.get("line"), row.get("byte")
    if line is not None and not pd.isna(line):
        where += f":{int(line)}"
    elif byte is not None and not pd.isna(byte):
        where += f" (byte {int(byte)})"
    return one_line(f"{row['severity']:7s} [{row['stage']}] {where}: {row['reason']}")


def one_line(text: str) -> str:
    """``text`` with control characters (a newline in a file name) escaped,
    so that one error stays one line."""
    return "".join(c if c == "\t" or (ord(c) >= 32 and ord(c) != 127)
                   else repr(c)[1:-1] for c in str(text))


def ingest(raw: "str | os.PathLike", store_url: "str | os.PathLike", *, format: str = "obj",
           with_groundtruth: bool = False, workers: int | None = None, progress: bool = True,
           name_pattern: str | None = None, storage_options: dict | None = None,
           batch_size: int = 8, batch_seconds: float = 10.0,
           lock_timeout: float = 3600.0, on_lock_wait=None) -> IngestReport:
    """Ingest a RAW tree into a store (created if needed); idempotent and resumable.

    Parameters
    ----------
    raw : path
        The RAW folder (layout in the module docstring).
    store_url : str or path
        A folder or fsspec URL.
    format : {"obj", "flame-ply"}
        ``obj``: OBJ meshes + BMP textures. ``flame-ply``: FLAME-topology
        PLY meshes in metres, stored in mm under ``registered/flame``.
    with_groundtruth : bool
        Also store ``RAW/groundtruth`` arrays.
    workers : int, optional
        Processes; each task reads and writes one sequence. ``<= 1`` runs in
        this process; ``None`` (the default) runs in process when the corpus
        is too small to repay starting a pool, else on 2 processes
        (:mod:`d3dfacs.runtime.parallel`).
    progress : bool
        Show a tqdm bar (sequences, frames/s).
    name_pattern : str, optional
        Regex for file names with a ``frame`` group (and optionally
        ``ext``); default ``<anything>_<digits>.<ext>``.
    storage_options : dict, optional
        fsspec options of the store.
    batch_size, batch_seconds
        Commit the catalogue after this many finished sequences or seconds.
    lock_timeout : float
        Seconds to wait for another writer (``ingest``, ``run``, ``check
        --repair``) holding the store's writer lock, ``STORE/.run.lock``.
    on_lock_wait : callable, optional
        Called with the holder's description if the lock is taken.

    Returns
    -------
    IngestReport

    Raises
    ------
    StoreError
        If the writer lock is still held after ``lock_timeout`` (naming the holder).
    """
    started = time.perf_counter()
    if (workers is not None and workers < 0) or batch_size < 1:
        raise ParameterError("workers must be >= 0 and batch_size >= 1")
    _require_corpus(raw)  # before a store is created: a mistyped RAW must leave nothing
    store = Store.create(store_url, storage_options=storage_options, exist_ok=True)
    # One writer at a time: a concurrent ingest would plan against a
    # catalogue the other is changing (and merge its subjects table into a stale one).
    with store.run_lock(timeout=lock_timeout, on_wait=on_lock_wait):
        store.refresh()
        return _ingest_locked(store, raw, started, format=format,
                              with_groundtruth=with_groundtruth, workers=workers,
                              progress=progress, name_pattern=name_pattern,
                              storage_options=storage_options, batch_size=batch_size,
                              batch_seconds=batch_seconds)


def _ingest_locked(store: Store, raw, started: float, *, format, with_groundtruth, workers,
                   progress, name_pattern, storage_options, batch_size,
                   batch_seconds) -> IngestReport:
    specs, scan_errors, subject_info, scan_quarantined = scan(
        raw, format=format, with_groundtruth=with_groundtruth, name_pattern=name_pattern,
        store_url=store.url, storage_options=storage_options)
    catalogued = store.table("sequences")
    hashes = dict(zip(catalogued["sequence_id"], catalogued["content_hash"]))
    prefixes = dict(zip(catalogued["sequence_id"], catalogued["array_prefix"]))
    for spec in specs:
        spec.catalogued_hash = hashes.get(spec.sequence_id)
        spec.catalogued_prefix = prefixes.get(spec.sequence_id)
    report = IngestReport(store.url, found=len(specs) + len(scan_quarantined))
    report.quarantined += scan_quarantined
    view = catalogued.set_index("sequence_id")[["subject", "n_frames"]].copy()
    # A scanned sequence's warnings (gaps, coding) are committed with its
    # result; corpus-level problems and layout quarantines with the first commit.
    spec_ids = {spec.sequence_id for spec in specs}
    early: dict[str, list[dict]] = {}
    for row in scan_errors:
        if row["sequence_id"] in spec_ids:
            early.setdefault(row["sequence_id"], []).append(row)
    batch = _Batch()
    batch.errors += [row for row in scan_errors if row["sequence_id"] not in spec_ids]
    batch.touched += scan_quarantined
    batch.clear_global = True
    all_errors = list(batch.errors)
    for sequence_id in scan_quarantined:
        view = view.drop(index=sequence_id, errors="ignore")
    last_commit = time.monotonic()
    bar = progress_bar("ingest", total=len(specs), enabled=progress)
    choice = _choose_executor(specs, workers)
    report.executor = choice.describe()
    try:
        for result in run_tasks(ingest_sequence, specs, choice):
            bar.update(1)
            _account(report, result)
            result.errors = early.get(result.sequence_id, []) + result.errors
            all_errors += result.errors
            batch.add(result)
            if result.status == "ingested":
                view.loc[result.sequence_id] = [result.sequence["subject"], result.sequence["n_frames"]]
            elif result.status == "quarantined":
                view = view.drop(index=result.sequence_id, errors="ignore")
            elapsed = max(time.perf_counter() - started, 1e-9)
            bar.set_postfix_str(f"{report.frames / elapsed:.1f} frames/s")
            if len(batch.touched) >= batch_size or time.monotonic() - last_commit >= batch_seconds:
                report.catalog_version = _commit(store, batch, subject_info, view) or report.catalog_version
                batch, last_commit = _Batch(), time.monotonic()
        report.catalog_version = _commit(store, batch, subject_info, view, final=True) \
            or store.catalog_version
    finally:
        bar.close()
    report.seconds = time.perf_counter() - started
    report.errors = catalogue.conform("ingest_errors", all_errors).to_pandas() if all_errors \
        else report.errors
    return report


def _account(report: IngestReport, result: SequenceResult) -> None:
    if result.status == "ingested":
        report.ingested.append(result.sequence_id)
        report.frames += result.n_frames
        report.bytes_read += result.bytes_read
    elif result.status == "unchanged":
        report.unchanged.append(result.sequence_id)
    else:
        report.quarantined.append(result.sequence_id)


#: Measured in-process ingest cost of a frame: a part whatever its size
#: (catalogue rows, checksums of small files) and a part per MB of source
#: files (OBJ + BMP).
INGEST_FRAME_COST = FrameCost(fixed_s=0.005, per_unit_s=0.03)


def _choose_executor(specs: list[SequenceSpec], workers: int | None) -> Choice:
    """In process or a pool (:func:`d3dfacs.runtime.parallel.choose`), from the
    first frame's file sizes; unchanged sequences are counted as work too
    (their files are hashed), which errs toward a pool."""
    if not specs:
        return Choice(False, 1, "nothing to ingest")
    first = specs[0].frames[0] if specs[0].frames else None
    frame_mb = 0.0
    for name in ((first.mesh, first.texture) if first else ()):
        try:
            frame_mb += os.path.getsize(os.path.join(specs[0].raw, name)) / 1e6 if name else 0.0
        except OSError:
            pass
    return choose_for_frames([len(spec.frames) for spec in specs], frame_mb,
                             INGEST_FRAME_COST, workers)
