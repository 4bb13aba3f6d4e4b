"""Ingest: a D3DFACS-format tree validated file by file into a store.

:mod:`.ingest_raw` coordinates (:func:`ingest`); :mod:`.scan` checks the
RAW tree, :mod:`.task` reads and writes one sequence, :mod:`.subjects`
reads and merges the subjects table, :mod:`.commit` writes the catalogue;
:mod:`.paths` and :mod:`.problems` are the safe paths and the
``ingest_errors`` rows they share.
"""
from .ingest_raw import INGEST_FRAME_COST, IngestReport, format_error, ingest
from .paths import escapes, printable_name
from .scan import (DEFAULT_PATTERN, FORMATS, MAX_FRAME, RESERVED_DIRS, FrameFiles, SequenceSpec,
                   compile_pattern, scan)
from .subjects import PACKAGED_SUBJECTS, SUBJECT_FIELDS, read_subjects
from .task import (BMP_WIDTH_BYTE, LAYOUT_VERSION, METRES_TO_MM, TEXTURE_BLOCK_BYTES,
                   TEXTURE_DIMS, SequenceResult, content_hash, ingest_sequence)

__all__ = ["BMP_WIDTH_BYTE", "DEFAULT_PATTERN", "FORMATS", "INGEST_FRAME_COST", "LAYOUT_VERSION",
           "MAX_FRAME", "METRES_TO_MM", "PACKAGED_SUBJECTS", "RESERVED_DIRS", "SUBJECT_FIELDS",
           "TEXTURE_BLOCK_BYTES", "TEXTURE_DIMS", "FrameFiles", "IngestReport", "SequenceResult",
           "SequenceSpec", "compile_pattern", "content_hash", "escapes", "format_error", "ingest",
           "ingest_sequence", "printable_name", "read_subjects", "scan"]
