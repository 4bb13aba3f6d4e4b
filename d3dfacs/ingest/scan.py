"""Scanning a RAW tree: its sequences, frames and coding, and its layout problems.

Nothing is read but folder listings, the coding sheet and the subject
table; each sound sequence becomes a :class:`SequenceSpec` (the task that
ingests it, :mod:`.task`), each unsound one is quarantined with its
``ingest_errors`` rows.
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import pandas as pd

from ..errors import FacsParseError, InputError, ParameterError
from ..facs import parse_facs
from .paths import _relative, _unsafe_name, escapes, printable_name
from .problems import _error_row, _from_input_error
from .subjects import read_subjects


DEFAULT_PATTERN = r"(?P<stem>.+)_(?P<frame>\d+)\.(?P<ext>[A-Za-z0-9]+)"
FORMATS = ("obj", "flame-ply")
RESERVED_DIRS = {"annotations", "groundtruth"}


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


def _require_corpus(raw) -> None:
    """A missing or empty RAW folder is a mistake (a mistyped path), not an empty corpus."""
    path = Path(raw)
    if not path.is_dir():
        raise InputError("not a folder" if path.exists() else "no such folder", path)
    if not any(p.is_dir() and not p.name.startswith(".") for p in path.iterdir()):
        raise InputError("holds no subject folders: nothing to ingest", path)
