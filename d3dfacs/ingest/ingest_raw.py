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
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from datetime import datetime, timezone
from importlib import resources
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc

from ..store import schema as catalogue
from ..errors import D3dfacsError, FacsParseError, InputError, ParameterError, StoreError
from ..facs import parse_facs
from ..runtime.parallel import Choice, choose
from ..store import Store

#: Bump when the arrays written for the same sources change meaning.
LAYOUT_VERSION = 1
DEFAULT_PATTERN = r"(?P<stem>.+)_(?P<frame>\d+)\.(?P<ext>[A-Za-z0-9]+)"
FORMATS = ("obj", "flame-ply")
RESERVED_DIRS = {"annotations", "groundtruth"}
METRES_TO_MM = 1000.0
TEXTURE_DIMS = ("frame", "v", "u", "rgb")
BMP_WIDTH_BYTE = 18  # offset of the width field in a BMP info header
TEXTURE_BLOCK_BYTES = 32 << 20  # texture frames buffered per write (8 at 1024x1280)


# -- results ------------------------------------------------------------------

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


@dataclass
class FrameFiles:
    frame: int
    mesh: str               # relative to RAW
    texture: str | None     # relative to RAW (None for flame-ply)
    groundtruth: str | None = None


@dataclass
class SequenceSpec:
    """Everything one task needs to ingest one sequence (picklable)."""

    subject: str
    folder: str
    combo: str              # canonical FACS string
    source: str             # coding_sheet | folder
    peak_frame: int | None
    frames: list[FrameFiles]
    annotations: list[tuple[int, str]]
    raw: str
    store_url: str
    storage_options: dict | None
    format: str = "obj"
    with_groundtruth: bool = False
    catalogued_hash: str | None = None
    catalogued_prefix: str | None = None

    @property
    def sequence_id(self) -> str:
        return f"{self.subject}/{self.folder}"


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


def _error_row(reason: str, stage: str, *, path: str | None = None, line=None, byte=None,
               sequence_id: str | None = None, severity: str = "error") -> dict:
    return {"path": path, "line": line, "byte": byte, "sequence_id": sequence_id,
            "reason": reason, "stage": stage, "severity": severity,
            "at": datetime.now(timezone.utc)}


def _from_input_error(error: InputError, stage: str, raw: str, sequence_id: str | None,
                      severity: str = "error") -> dict:
    return _error_row(error.reason, stage, path=_relative(error.source, raw),
                      line=error.line, byte=error.byte, sequence_id=sequence_id,
                      severity=severity)


def _relative(path: str | None, raw: str) -> str | None:
    if path is None:
        return None
    try:
        return Path(path).resolve().relative_to(Path(raw).resolve()).as_posix()
    except ValueError:
        return str(path)


# -- scanning RAW -------------------------------------------------------------------

def compile_pattern(name_pattern: str | None) -> re.Pattern:
    """The file-name regex; it must have a ``frame`` group (``ext`` optional)."""
    text = name_pattern or DEFAULT_PATTERN
    try:
        pattern = re.compile(text)
    except re.error as error:
        raise ParameterError(f"--pattern {text!r}: not a regular expression: {error}") from None
    if "frame" not in pattern.groupindex:
        raise ParameterError(f"--pattern {text!r}: needs a named group (?P<frame>\\d+)")
    return pattern


MAX_FRAME = 2 ** 31 - 1  # the catalogue's frame columns are int32


def _match(pattern: re.Pattern, name: str) -> tuple[int | None, str] | None:
    """``(frame, ext)`` of a matching file name (``frame`` None when the
    digits are not a frame number the catalogue can hold), else None."""
    match = pattern.fullmatch(name)
    if match is None:
        return None
    text = match.group("frame") or ""
    ext = (match.groupdict().get("ext") or name.rsplit(".", 1)[-1]).lower()
    # Compare lengths first: int() of a 5000-digit string is refused (or slow).
    digits = text.lstrip("0")
    if not (text.isascii() and text.isdigit()) or len(digits) > len(str(MAX_FRAME)) \
            or int(text) > MAX_FRAME:
        return None, ext
    return int(text), ext


def printable_name(path: "str | os.PathLike") -> str | None:
    """``None`` if a file name is valid UTF-8, else the name with its
    undecodable bytes escaped (``\\xff``), for reporting."""
    text = os.fspath(path)
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return os.fsencode(text).decode("utf-8", "backslashreplace")
    return None


def _unsafe_name(name: str) -> str | None:
    """Why a subject or sequence folder name cannot be a catalogue name
    (a backslash, a control character such as a newline), or None."""
    bad = sorted({c for c in name if c == "\\" or ord(c) < 32 or ord(c) == 127})
    if not bad:
        return None
    shown = ", ".join(repr(c) for c in bad)
    return (f"folder name holds {shown}: names become file names in exports and must be "
            "plain (no backslash or control characters); skipped, rename it to ingest it")


def escapes(path: Path, raw: Path) -> Path | None:
    """Where ``path`` really is, if that is outside the RAW tree ``raw``
    (through a symlink, ``..`` or an absolute path), else ``None``."""
    try:
        real = Path(os.path.realpath(path))
        real.relative_to(os.path.realpath(raw))
    except ValueError:
        return real
    return None


def _files_by_frame(folder: Path, pattern: re.Pattern, exts: set[str],
                    raw: Path | None = None, escaped: list | None = None,
                    rejected: list | None = None) -> tuple[dict, list]:
    """``{ext: {frame: path}}`` of the files of one folder, and duplicate clashes.

    With ``raw``, matching files that resolve outside it (symlinks out of
    the tree) are left out and appended to ``escaped`` as ``(path, target)``.
    Files whose name is not UTF-8, or whose frame number does not fit the
    catalogue, are left out and appended to ``rejected`` as ``(name, reason)``.
    One pass over the folder: O(files), whatever the frame numbers.
    """
    found: dict[str, dict[int, Path]] = {ext: {} for ext in exts}
    clashes = []
    if not folder.is_dir():
        return found, clashes
    target = None if raw is None else escapes(folder, raw)
    if target is not None:
        if escaped is not None:
            escaped.append((folder, target))
        return found, clashes
    for path in sorted(folder.iterdir()):
        bad_name = printable_name(path.name)
        if bad_name is not None:
            if rejected is not None:
                rejected.append((bad_name, "file name is not UTF-8; skipped"))
            continue
        matched = _match(pattern, path.name)
        if matched is None or matched[1] not in exts:
            continue
        if matched[0] is None:
            if rejected is not None:
                rejected.append((path.name, f"frame number is not ASCII digits in 0..{MAX_FRAME}; "
                                            "skipped"))
            continue
        if raw is not None:
            target = escapes(path, raw)
            if target is not None:
                if escaped is not None:
                    escaped.append((path, target))
                continue
        if not path.is_file():
            continue
        frame, ext = matched
        if frame in found[ext]:
            clashes.append((found[ext][frame], path, frame))
            continue
        found[ext][frame] = path
    return found, clashes


#: Where subjects come from when a RAW has no ``subjects.csv``.
PACKAGED_SUBJECTS = "d3dfacs.catalog/d3dfacs_subjects.csv"
SUBJECT_FIELDS = ("facs_expert", "sex", "age")


def read_subjects(raw: Path) -> tuple[pd.DataFrame, list[dict]]:
    """``RAW/subjects.csv`` (``subject,facs_expert,sex,age``), else the packaged table.

    Returns
    -------
    (DataFrame[subject, facs_expert, sex, age], list of ingest_errors rows)
    """
    path = raw / "subjects.csv"
    errors: list[dict] = []
    linked_out = escapes(path, raw) if path.exists() else None
    if linked_out is not None:
        errors.append(_error_row(f"links outside the RAW tree (to {linked_out}); not read, "
                                 "using the packaged table", "subjects", path="subjects.csv"))
    text = None
    if path.exists() and linked_out is None:
        data = path.read_bytes()
        try:
            source, text = "subjects.csv", data.decode("utf-8-sig")
        except UnicodeDecodeError as error:
            errors.append(_error_row(f"not UTF-8 (byte 0x{data[error.start]:02x}); not read, "
                                     "using the packaged table; save it as UTF-8", "subjects",
                                     path="subjects.csv", byte=error.start))
    if text is None:
        source = PACKAGED_SUBJECTS
        text = resources.files("d3dfacs.catalog").joinpath("d3dfacs_subjects.csv").read_text()
    rows = []
    reader = csv.DictReader(io.StringIO(text))
    if not reader.fieldnames or "subject" not in reader.fieldnames:
        errors.append(_error_row("no 'subject' column in the header", "subjects", path=source, line=1))
        frame = pd.DataFrame(columns=["subject", "facs_expert", "sex", "age"])
        frame.attrs["source"] = source
        return frame, errors
    for line, record in enumerate(reader, start=2):
        name = (record.get("subject") or "").strip()
        if not name:
            errors.append(_error_row("empty subject name", "subjects", path=source, line=line))
            continue
        expert_text = (record.get("facs_expert") or "").strip().lower()
        expert = {"true": True, "1": True, "yes": True, "false": False, "0": False,
                  "no": False, "": None}.get(expert_text, "bad")
        if expert == "bad":
            errors.append(_error_row(f"facs_expert {record.get('facs_expert')!r} is not "
                                     "true/false", "subjects", path=source, line=line))
            expert = None
        age_text = (record.get("age") or "").strip()
        age = None
        if age_text:
            if age_text.isdigit():
                age = int(age_text)
            else:
                errors.append(_error_row(f"age {age_text!r} is not a whole number",
                                         "subjects", path=source, line=line))
        rows.append({"subject": name, "facs_expert": expert,
                     "sex": (record.get("sex") or "").strip() or None, "age": age})
    frame = pd.DataFrame(rows, columns=["subject", "facs_expert", "sex", "age"])
    frame.attrs["source"] = source  # the packaged table only fills gaps (_subjects_table)
    return frame, errors


def _read_coding(raw: Path) -> tuple[dict, list[dict], dict]:
    """Coding sheet: ``{(subject, folder): (FacsCombo, peak)}``, error rows, and
    ``{(subject, folder): [error rows]}`` for bad rows whose sequence is known."""
    path = raw / "facs_coding.csv"
    if not path.exists():
        return {}, [], {}
    target = escapes(path, raw)
    if target is not None:
        return {}, [_error_row(f"links outside the RAW tree (to {target}); not read",
                               "coding_sheet", path="facs_coding.csv")], {}
    from ..io.coding_sheet import read_coding_sheet
    try:
        table, problems = read_coding_sheet(path)
    except InputError as error:  # unreadable header: sequences keep their folder codes
        row = _from_input_error(error, "coding_sheet", str(raw), None)
        row["path"] = "facs_coding.csv"
        row["reason"] += "; the coding sheet is ignored, folder names give the codes"
        return {}, [row], {}
    coded = {(record.subject, record.sequence): (parse_facs(record.combo), int(record.peak_frame))
             for record in table.itertuples(index=False)}
    errors, bad_rows = [], {}
    for problem in problems:
        row = _from_input_error(problem, "coding_sheet", str(raw), None)
        row["path"] = "facs_coding.csv"
        if getattr(problem, "sequence_key", None) is not None:
            row["sequence_id"] = "/".join(problem.sequence_key)
            bad_rows.setdefault(problem.sequence_key, []).append(row)
        errors.append(row)
    return coded, errors, bad_rows


def scan(raw: "str | os.PathLike", *, format: str = "obj", with_groundtruth: bool = False,
         name_pattern: str | None = None, store_url: str = "",
         storage_options: dict | None = None) -> tuple[list[SequenceSpec], list[dict], pd.DataFrame, list[str]]:
    """Find the sequences of a RAW tree and check its layout.

    Returns
    -------
    specs : list of SequenceSpec
        Sequences whose layout is sound, in ``sequence_id`` order.
    errors : list of dict
        ``ingest_errors`` rows found while scanning (warnings included).
    subjects : pandas.DataFrame
        The subject table read (``subject, facs_expert, sex, age``).
    quarantined : list of str
        Sequence ids left out by a layout problem.
    """
    if format not in FORMATS:
        raise ParameterError(f"format must be one of {', '.join(FORMATS)}, not {format!r}")
    raw = Path(raw)
    if not raw.is_dir():
        raise ParameterError(f"RAW folder {str(raw)!r} does not exist")
    pattern = compile_pattern(name_pattern)
    subjects, errors = read_subjects(raw)
    coded, coding_errors, bad_rows = _read_coding(raw)
    errors += coding_errors
    specs, quarantined, seen = [], [], set()
    mesh_ext = "ply" if format == "flame-ply" else "obj"
    exts = {mesh_ext} | ({"bmp"} if format == "obj" else set())
    folders = sorted(p for p in raw.iterdir() if p.is_dir() and p.name not in RESERVED_DIRS)
    subject_dirs = [p for p in folders if not p.name.startswith((".", "_"))]
    errors += [_error_row("folder name starts with '.' or '_' (hidden or private): not read "
                          "as a subject; rename it to ingest it", "layout",
                          path=printable_name(p.name) or p.name, severity="warning")
               for p in folders if p.name.startswith((".", "_"))]
    known_subjects = set(subjects["subject"])
    for subject_dir in subject_dirs:
        subject = subject_dir.name
        if printable_name(subject) is not None:
            errors.append(_error_row("subject folder name is not UTF-8; skipped", "layout",
                                     path=printable_name(subject)))
            continue
        if _unsafe_name(subject):
            errors.append(_error_row(_unsafe_name(subject), "layout", path=subject))
            continue
        target = escapes(subject_dir, raw)
        if target is not None:  # never list, let alone read, what is outside RAW
            errors.append(_error_row(f"subject folder links outside the RAW tree (to {target}); "
                                     "skipped", "layout", path=subject))
            continue
        if subject not in known_subjects:
            errors.append(_error_row(f"subject {subject!r} is not in the subject table",
                                     "subjects", path=subject, severity="warning"))
        for folder_dir in sorted(p for p in subject_dir.iterdir() if p.is_dir()):
            folder = folder_dir.name
            if printable_name(folder) is not None:
                errors.append(_error_row("sequence folder name is not UTF-8; skipped", "layout",
                                         path=f"{subject}/{printable_name(folder)}"))
                continue
            sequence_id = f"{subject}/{folder}"
            seen.add((subject, folder))
            if _unsafe_name(folder):
                errors.append(_error_row(_unsafe_name(folder), "layout", path=sequence_id,
                                         sequence_id=sequence_id))
                quarantined.append(sequence_id)
                continue
            problems: list[dict] = []
            target = escapes(folder_dir, raw)
            if target is not None:
                errors.append(_error_row(f"sequence folder links outside the RAW tree (to "
                                         f"{target}); skipped", "layout", path=sequence_id,
                                         sequence_id=sequence_id))
                quarantined.append(sequence_id)
                continue
            escaped: list[tuple[Path, Path]] = []
            try:
                folder_combo = parse_facs(folder, source=sequence_id)
            except FacsParseError as error:
                problems.append(_error_row(f"folder name is not an AU combination: {error.reason}",
                                           "layout", path=sequence_id, sequence_id=sequence_id))
                folder_combo = None
            rejected: list[tuple[str, str]] = []
            files, clashes = _files_by_frame(folder_dir, pattern, exts, raw, escaped, rejected)
            errors += [_error_row(reason, "layout", path=f"{sequence_id}/{name}",
                                  sequence_id=sequence_id, severity="warning")
                       for name, reason in rejected]
            for first, second, frame in clashes:
                problems.append(_error_row(
                    f"frame {frame} appears twice ({first.name} and {second.name})", "layout",
                    path=_relative(str(second), str(raw)), sequence_id=sequence_id))
            meshes, textures = files[mesh_ext], files.get("bmp", {})
            frame_numbers = sorted(set(meshes) | set(textures))
            if not frame_numbers:
                problems.append(_error_row(f"no {mesh_ext.upper()} frames whose names match "
                                           f"{pattern.pattern!r}", "layout", path=sequence_id,
                                           sequence_id=sequence_id))
            for frame in frame_numbers:
                if frame not in meshes:
                    expected = textures[frame].with_suffix("." + mesh_ext)
                    problems.append(_error_row(f"frame {frame} has a texture but no mesh",
                                               "mesh", path=_relative(str(expected), str(raw)),
                                               sequence_id=sequence_id))
                elif format == "obj" and frame not in textures:
                    expected = meshes[frame].with_suffix(".bmp")
                    problems.append(_error_row(f"frame {frame} has no texture (missing BMP)",
                                               "texture", path=_relative(str(expected), str(raw)),
                                               sequence_id=sequence_id))
            groundtruth: dict[int, Path] = {}
            if with_groundtruth:
                gt_files, _ = _files_by_frame(raw / "groundtruth" / subject / folder, pattern,
                                              {"npz"}, raw, escaped)
                groundtruth = gt_files["npz"]
                for frame in frame_numbers:
                    if frame not in groundtruth:
                        problems.append(_error_row(
                            f"frame {frame} has no ground-truth .npz", "groundtruth",
                            path=f"groundtruth/{sequence_id}", sequence_id=sequence_id))
            problems += _escape_rows(escaped, raw, sequence_id)
            escaped.clear()
            key = (subject, folder)
            if key in bad_rows and key not in coded:
                # No good row to fall back on: the sequence's coding is unknown.
                for row in bad_rows[key]:
                    problems.append(row)
                    errors.remove(row)
            combo, source, peak = folder_combo, "folder", None
            if key in coded:
                combo, peak = coded[key]
                source = "coding_sheet"
                if folder_combo is not None and combo.numbers != folder_combo.numbers:
                    errors.append(_error_row(
                        f"coding sheet says {combo.canonical}, folder says {folder}; "
                        "using the coding sheet", "coding", path="facs_coding.csv",
                        sequence_id=sequence_id, severity="warning"))
            if peak is not None and frame_numbers and peak not in frame_numbers:
                errors.append(_error_row(
                    f"peak frame {peak} is not one of the frames {frame_numbers[0]}.."
                    f"{frame_numbers[-1]}", "coding", path="facs_coding.csv",
                    sequence_id=sequence_id, severity="warning"))
            if problems or combo is None:
                errors += problems
                quarantined.append(sequence_id)
                continue
            if np.any(np.diff(frame_numbers) != 1):
                errors.append(_error_row(
                    f"frame numbers skip {_gaps(frame_numbers)}; sequence ingested with "
                    f"{len(frame_numbers)} frames", "gap", path=sequence_id,
                    sequence_id=sequence_id, severity="warning"))
            annotation_files, _ = _files_by_frame(raw / "annotations" / subject / folder,
                                                  pattern, {"pts"}, raw, escaped)
            if escaped:  # an annotation link out of the tree spoils the sequence too
                errors += _escape_rows(escaped, raw, sequence_id)
                quarantined.append(sequence_id)
                continue
            specs.append(SequenceSpec(
                subject=subject, folder=folder, combo=combo.canonical, source=source,
                peak_frame=peak,
                frames=[FrameFiles(frame, _relative(str(meshes[frame]), str(raw)),
                                   _relative(str(textures[frame]), str(raw)) if format == "obj" else None,
                                   _relative(str(groundtruth[frame]), str(raw)) if with_groundtruth else None)
                        for frame in frame_numbers],
                annotations=[(frame, _relative(str(p), str(raw)))
                             for frame, p in sorted(annotation_files["pts"].items())],
                raw=str(raw), store_url=store_url, storage_options=storage_options,
                format=format, with_groundtruth=with_groundtruth))
    for key in sorted(set(coded) - seen):
        errors.append(_error_row(f"coded sequence {key[0]}/{key[1]} has no folder", "coding",
                                 path="facs_coding.csv", severity="warning"))
    return specs, errors, subjects, quarantined


def _escape_rows(escaped: list[tuple[Path, Path]], raw: Path, sequence_id: str) -> list[dict]:
    return [_error_row(f"links outside the RAW tree (to {target}); not read", "layout",
                       path=os.path.relpath(path, raw), sequence_id=sequence_id)
            for path, target in escaped]


def _gaps(frames: Sequence[int], limit: int = 20) -> str:
    """The missing frame numbers between sorted ``frames``, as ranges
    (``4, 7-9``): O(len(frames)) whatever the numbers (never a set of
    every number in between)."""
    parts = [str(a + 1) if b - a == 2 else f"{a + 1}-{b - 1}"
             for a, b in zip(frames, frames[1:]) if b - a > 1]
    more = f" and {len(parts) - limit} more gap(s)" if len(parts) > limit else ""
    return ", ".join(parts[:limit]) + more


# -- one sequence (runs in a worker) ---------------------------------------------------

def _sha256(path: Path) -> tuple[str, int]:
    digest = hashlib.sha256()
    size = 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            digest.update(block)
            size += len(block)
    return digest.hexdigest(), size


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


def _read_annotations(spec, raw, arrays) -> list[dict]:
    from ..io.landmarks import read_pts
    points, frames, rows = [], [], []
    for frame, rel in spec.annotations:
        landmarks = np.asarray(read_pts(raw / rel, source=rel), dtype=np.float32)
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


# -- the coordinator -------------------------------------------------------------------

def _require_corpus(raw) -> None:
    """A missing or empty RAW folder is a mistake (a mistyped path), not an empty corpus."""
    path = Path(raw)
    if not path.is_dir():
        raise InputError("not a folder" if path.exists() else "no such folder", path)
    if not any(p.is_dir() and not p.name.startswith(".") for p in path.iterdir()):
        raise InputError("holds no subject folders: nothing to ingest", path)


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
    bar = _progress(len(specs), progress)
    choice = _choose_executor(specs, workers)
    report.executor = choice.describe()
    try:
        for result in _run(specs, choice):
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


@dataclass
class _Batch:
    sequences: list[dict] = field(default_factory=list)
    frames: list[dict] = field(default_factory=list)
    au_codes: list[dict] = field(default_factory=list)
    annotations: list[dict] = field(default_factory=list)
    errors: list[dict] = field(default_factory=list)
    touched: list[str] = field(default_factory=list)
    unchanged: list[str] = field(default_factory=list)
    clear_global: bool = False

    def add(self, result: SequenceResult) -> None:
        self.errors += result.errors
        if result.status == "unchanged":
            # Its rows stay; only its warnings are rewritten (same content).
            self.unchanged.append(result.sequence_id)
            return
        self.touched.append(result.sequence_id)
        if result.status == "ingested":
            self.sequences.append(result.sequence)
            self.frames += result.frames
            self.au_codes += result.au_codes
            self.annotations += result.annotations


def _commit(store: Store, batch: _Batch, subject_info: pd.DataFrame, view: pd.DataFrame,
            final: bool = False) -> int | None:
    if not batch.touched and not batch.unchanged and not batch.clear_global and not final:
        return None
    touched = sorted(set(batch.touched))
    by_id = ("sequence_id", touched)
    # conform gives an empty list the table's exact (empty) schema
    updates = {name: catalogue.conform(name, rows) for name, rows in (
        ("sequences", batch.sequences), ("frames", batch.frames), ("au_codes", batch.au_codes),
        ("annotations", batch.annotations), ("ingest_errors", batch.errors))}
    updates["subjects"] = _subjects_table(subject_info, view, store.table("subjects"))
    # typed, so that an empty batch filters on an empty string set, not a null one
    error_filter = pc.field("sequence_id").isin(
        pa.array(sorted(set(touched) | set(batch.unchanged)), type=pa.string()))
    if batch.clear_global:
        error_filter = error_filter | pc.field("sequence_id").is_null()
    where = {"sequences": by_id, "frames": by_id, "au_codes": by_id, "annotations": by_id,
             "ingest_errors": error_filter}
    if not touched:
        for name in ("sequences", "frames", "au_codes", "annotations"):
            del updates[name]
        if _same_rows(store.refresh().arrow_table("ingest_errors").filter(error_filter),
                      updates["ingest_errors"]) and _same_rows(
                store.arrow_table("subjects"), catalogue.conform("subjects", updates["subjects"])):
            return None  # a rerun over unchanged files: no new catalogue version
    message = f"ingest: {len(batch.sequences)} sequence(s), {len(touched) - len(batch.sequences)} quarantined"
    return store.commit(updates, replace_rows_where=where, message=message)


def _same_rows(current: "pa.Table", new: "pa.Table") -> bool:
    """Equal as sets of rows, ignoring timestamps."""
    drop = [c for c in ("at", "ingested_at") if c in current.column_names]
    a = current.drop_columns(drop).to_pandas()
    b = new.drop_columns(drop).to_pandas()
    if len(a) != len(b):
        return False
    key = list(a.columns)
    a = a.astype(str).sort_values(key).reset_index(drop=True)
    b = b.astype(str).sort_values(key).reset_index(drop=True)
    return a.equals(b)


def _subjects_table(info: pd.DataFrame, view: pd.DataFrame,
                    current: pd.DataFrame | None = None) -> pd.DataFrame:
    """The subjects table after this ingest, merged into the store's ``current`` one.

    Every subject the store has, this RAW's subject table names, or a
    catalogued sequence belongs to gets a row. The facs_expert/sex/age of a
    subject that this RAW's own ``subjects.csv`` lists are taken from it;
    the packaged table (a RAW without ``subjects.csv``) only fills values
    the store does not have; every other row keeps its values and its
    ``subject_id`` (issue 26: a second RAW once set other subjects' to
    null). New subjects get the next ids, in name order. ``n_sequences`` and
    ``n_frames`` are counted from ``view`` (every catalogued sequence).
    """
    fields = list(SUBJECT_FIELDS)
    if current is None or current.empty:
        current = pd.DataFrame(columns=["subject_id", "subject", *fields])
    current = current.drop_duplicates("subject", keep="last").set_index("subject")
    only_gaps = info.attrs.get("source") == PACKAGED_SUBJECTS
    info = info.drop_duplicates("subject", keep="last").set_index("subject")
    names = sorted(set(current.index) | set(info.index) | set(view["subject"]))
    counts = view.groupby("subject")["n_frames"].agg(["count", "sum"])
    ids = {name: int(current.at[name, "subject_id"]) for name in current.index
           if pd.notna(current.at[name, "subject_id"])}
    next_id = max(ids.values(), default=-1) + 1
    rows = []
    for name in names:
        if name not in ids:
            ids[name], next_id = next_id, next_id + 1
        values = {f: _value(current, name, f) for f in fields}
        if name in info.index:
            given = {f: _value(info, name, f) for f in fields}
            values = ({f: given[f] if values[f] is None else values[f] for f in fields}
                      if only_gaps else given)
        rows.append({
            "subject_id": ids[name], "subject": name, **values,
            "n_sequences": int(counts.at[name, "count"]) if name in counts.index else 0,
            "n_frames": int(counts.at[name, "sum"]) if name in counts.index else 0})
    frame = pd.DataFrame(rows, columns=["subject_id", "subject", *fields,
                                        "n_sequences", "n_frames"])
    frame = frame.sort_values("subject_id", kind="stable").reset_index(drop=True)
    for column in fields:
        frame[column] = frame[column].astype(object).where(frame[column].notna(), None)
    return frame


def _value(table: pd.DataFrame, name: str, column: str):
    """``table.at[name, column]``, None where missing or null."""
    if name not in table.index or column not in table.columns:
        return None
    value = table.at[name, column]
    return None if pd.isna(value) else (value.item() if hasattr(value, "item") else value)


#: Measured in-process ingest cost per MB of source files (OBJ + BMP), and
#: per frame whatever its size (catalogue rows, checksums of small files).
INGEST_S_PER_MB = 0.03
INGEST_FIXED_FRAME_S = 0.005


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
    per_frame = INGEST_FIXED_FRAME_S + INGEST_S_PER_MB * frame_mb
    return choose([per_frame * max(len(spec.frames), 1) for spec in specs], workers)


def _run(specs: list[SequenceSpec], choice: Choice) -> Iterator[SequenceResult]:
    if not choice.processes:
        for spec in specs:
            yield ingest_sequence(spec)
        return
    workers = choice.workers
    # spawn: the coordinator has zarr's I/O thread running; forking it is unsafe.
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        pending = set()
        queue = list(specs)
        # Keep the pool fed without queueing every task up front (bounded memory).
        while queue or pending:
            while queue and len(pending) < 2 * workers:
                pending.add(pool.submit(ingest_sequence, queue.pop(0)))
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                yield future.result()


def _progress(total: int, enabled: bool):
    from tqdm.auto import tqdm
    return tqdm(total=total, desc="ingest", unit="seq", disable=not enabled or total == 0,
                dynamic_ncols=True)
